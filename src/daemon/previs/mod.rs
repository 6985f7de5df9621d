//! The previs page: a browser view of the capture and its limited animation side by side.
//!
//! Owns its two halves: [`server`] (HTTP and a WebSocket per page, each page behind its own
//! bounded queue) and [`output`] (the daemon output that turns the bus's events into the
//! page's ticks, behind a bounded queue like every other output).

pub mod output;
pub mod server;
