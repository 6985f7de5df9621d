//! The previs page: a browser view of the capture and its limited animation side by side.
//!
//! Owns its halves: [`server`] (HTTP and a WebSocket per page, each page behind its own
//! bounded queue), [`guard`] (which requests and how many connections it answers, and their
//! timeouts) and [`output`] (the daemon output that turns the bus's events into the page's
//! ticks, behind a bounded queue like every other output).

pub mod guard;
pub mod output;
pub mod server;
