//! koma turns motion capture into Japanese-style limited animation: it finds the key poses
//! (genga) in a capture, places inbetweens (nakawari) with animator-controlled spacing
//! (tsume), and emits held poses on a twos/threes drawing grid.
//!
//! # Layout
//! The core — synchronous, deterministic, no sockets and no clocks (time is data carried by
//! frames):
//! - [`skeleton`]: joints, channel layout, poses, Euler ↔ quaternion, forward kinematics.
//! - [`bvh`]: reading and writing BVH files, with errors that name the line.
//! - [`signal`]: per-joint speed and the low-pass filters behind one small trait.
//! - [`detect`]: the streaming key/wall detector over a lookahead ring buffer.
//! - [`timing`]: the drawing grid, spacing (tsume) and the streaming slot planner.
//! - [`pipeline`]: one performer's state machine — frames in; joint keys, part keys and
//!   drawings out — with per-part animation and timing overrides.
//! - [`stream`]: a live stream's core — pose history and the limited output, frame by frame.
//! - [`analysis`], [`bake`]: the offline drivers (keys of a file; a file baked to limited
//!   animation, its report and the comparison with naive stepping).
//! - [`retarget`]: BVH → Unity humanoid (bone maps, coordinates, T-pose-relative rotations).
//!
//! The edge — protocols and I/O:
//! - [`osc`]: allocation-free OSC reader/writer and the `UdpFramed` codec; [`vmc`] and
//!   [`native`]: the VMC protocol and koma's own addresses.
//! - [`config`]: the daemon's configuration, validated as a whole.
//! - [`daemon`]: tokio wiring of inputs → streams → outputs, bounded queues, shutdown.
//! - [`replay`], [`demo`]: a BVH file as a paced live stream; the no-hardware demo.
//! - [`faults`]: a deterministic fault injector for tests and the soak tool.
//! - [`plot`]: SVG figures; [`cli`]: the `koma` command line (the binary is a thin wrapper).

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
pub mod score;
pub mod signal;
pub mod skeleton;
pub mod stops;
pub mod stream;
pub mod timing;
pub mod vmc;
