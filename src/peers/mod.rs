//! The daemon's peers, without hardware: a sender, a receiver, a hostile network and the
//! demo that wires them up — for the command line, the tests and the soak tool.
//!
//! - [`replay`]: a BVH file as a paced live stream (koma's OSC messages or VMC).
//! - [`demo`]: the no-hardware demo — daemon, replay and bake in one command.
//! - [`monitor`]: what arrives on a UDP port, per sender (a VMC monitor).
//! - [`faults`]: a deterministic fault injector (loss, duplication, reordering, bursts).

pub mod demo;
pub mod faults;
pub mod monitor;
pub mod replay;
