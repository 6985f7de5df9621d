//! koma turns motion capture into Japanese-style limited animation: it finds the key poses
//! (genga) in a capture, places inbetweens (nakawari) with animator-controlled spacing
//! (tsume), and emits held poses on a twos/threes drawing grid.
//!
//! # Layout
//! - [`skeleton`]: joints, channel layout, poses, Euler ↔ quaternion, forward kinematics.
//! - [`bvh`]: reading and writing BVH files, with errors that name the line.
//! - [`signal`]: per-joint speed and the low-pass filters behind one small trait.
//! - [`detect`]: the streaming key/wall detector over a lookahead ring buffer.
//! - [`analysis`]: the offline driver that pushes a whole file through the core.
//! - [`plot`]: SVG figures of speed, keys and walls.
//! - [`cli`]: the `koma` command line (the binary is a thin wrapper).
//!
//! The core (`skeleton`, `bvh`, `signal`, `detect`, `analysis`) is synchronous and
//! deterministic, with no sockets and no clocks: time is data carried by frames.

pub mod analysis;
pub mod bake;
pub mod bvh;
pub mod cli;
pub mod config;
pub mod daemon;
pub mod demo;
pub mod detect;
pub mod faults;
pub mod native;
pub mod osc;
pub mod pipeline;
pub mod plot;
pub mod replay;
pub mod retarget;
pub mod signal;
pub mod skeleton;
pub mod stream;
pub mod timing;
pub mod vmc;
