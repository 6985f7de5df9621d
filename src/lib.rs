//! koma turns motion capture into Japanese-style limited animation: it finds the key poses
//! (genga) in a capture, places inbetweens (nakawari) with animator-controlled spacing
//! (tsume), and emits held poses on a twos/threes drawing grid.
//!
//! # Layout
//! Each folder is a layer; a layer uses the ones above it in this list, never those below.
//! - [`core`]: the kernel — synchronous, deterministic, no sockets, no clocks, no files
//!   (time is data carried by frames): skeleton, signal, detection, key parameters, timing,
//!   the per-performer pipeline and a live stream's core.
//! - [`bvh`]: the BVH file format (reader with errors that name the line, writer) and the
//!   retargeting of a BVH skeleton to the Unity humanoid.
//! - [`protocol`]: sans-io wire formats — bytes in, values out: OSC, VMC, koma's own OSC
//!   messages and the live control messages.
//! - [`offline`]: drivers over a whole file: key analysis, the bake and its report, SVG plots.
//! - [`daemon`]: the tokio edge: its TOML configuration, sockets, input sessions, stream
//!   lifecycle, the output bus and its sinks, live control, counters.
//! - [`tools`]: stand-ins for hardware: a BVH file replayed as a live sender, the demo, a
//!   fault injector.
//! - [`runtime`]: the tokio runtime, tracing and signal handling shared by the command line
//!   and the demo.
//! - [`cli`]: the `koma` command line, one file per command group (the binary is a thin
//!   wrapper).

pub mod bvh;
pub mod cli;
pub mod core;
pub mod daemon;
pub mod offline;
pub mod protocol;
pub mod runtime;
pub mod tools;
