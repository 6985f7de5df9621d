//! koma's integration tests: one test binary, a module per area.

mod bake;
mod batch;
mod blender;
mod cli;
mod common;
mod corpus;
mod daemon;
mod detect_props;
mod expected;
mod extremes;
mod faults;
mod firstday;
mod gltf;
mod gltf_tools;
mod hostile;
mod hostile_daemon;
mod interop;
mod lanes;
mod layout;
mod live;
mod malformed;
mod retarget;
mod robust;
mod scale;
mod stops;
mod web;
