//! Wire formats, sans-io: bytes in, values out, and values in, bytes out. No sockets and no
//! tasks here; the daemon and the peers do the I/O.
//!
//! - [`osc`]: the allocation-free OSC reader and writer.
//! - [`vmc`]: the VMC protocol (bone transforms assembled into frames; the encoder).
//! - [`control`]: the live control messages.
//! - [`koma_osc`]: koma's own OSC messages, `/koma/...` (any skeleton, lossless; events).
//! - [`previs`]: the previs page's JSON messages and the page itself.

pub mod control;
pub mod koma_osc;
pub mod osc;
pub mod previs;
pub mod vmc;
