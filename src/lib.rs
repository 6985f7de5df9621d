//! koma turns motion capture into Japanese-style limited animation: it finds the key poses
//! (genga) in a capture, places inbetweens (nakawari) with animator-controlled spacing
//! (tsume), and emits held poses on a twos/threes drawing grid.
//!
//! # Layout
//! Each folder is a layer; a layer uses only the layers listed before it (the core uses
//! nothing else of koma).
//! - [`core`]: the kernel — synchronous, deterministic, no sockets, no clocks, no files
//!   (time is data carried by frames): skeleton, signal, detection, key parameters,
//!   settings (defaults and checks), timing, the per-performer pipeline, sampling, and a live
//!   stream's core.
//! - [`files`]: the files the commands name — one bounded reader (regular files only, at most
//!   2 GiB) and one writer (a temporary renamed into place; a device or FIFO written in place).
//! - [`bvh`]: the BVH file format (reader with errors that name the line, writer) and the
//!   retargeting of a BVH skeleton to the Unity humanoid.
//! - [`protocol`]: sans-io wire formats — bytes in, values out: OSC, VMC (the frame
//!   assembler), koma's own OSC messages, and the live control messages.
//! - [`offline`]: drivers over a whole file: key analysis, the bake and its report, the score,
//!   the batch bake of a library on a pool of workers, SVG plots.
//! - [`daemon`]: the tokio edge: its TOML configuration, the datagram codec, input tasks,
//!   stream lifecycle, the output bus and its sinks (VMC, events, JSON lines, recorder),
//!   live control, counters.
//! - [`runtime`]: the tokio runtime, tracing and signal handling, shared by the command line
//!   and the demo.
//! - [`peers`]: the daemon's peers without hardware: replay (a BVH file as a live sender),
//!   monitor (a receiver that counts), faults (a hostile network), the demo.
//! - [`cli`]: the `koma` command line, one file per command group (the binary is a thin
//!   wrapper).

pub mod bvh;
pub mod cli;
pub mod core;
pub mod daemon;
pub mod files;
pub mod offline;
pub mod peers;
pub mod protocol;
pub mod runtime;
#[cfg(test)]
mod testing;
