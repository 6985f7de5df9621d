//! The outputs, each behind its own bounded queue from the [bus](crate::daemon::bus):
//! - [`vmc`]: poses to a VMC receiver, released at their due time by a thread that keeps
//!   time itself;
//! - [`events`]: drawing and key events as koma's OSC messages;
//! - [`jsonl`]: the same events as JSON lines (a file or stdout);
//! - [`recorder`]: raw and limited BVH recordings, on a thread (file I/O blocks);
//! - the previs page's ticks: [`previs::output`](crate::daemon::previs::output).

use std::net::{IpAddr, SocketAddr};

pub mod events;
pub mod jsonl;
pub mod recorder;
pub mod vmc;

/// The local address to send to `target` from: loopback for loopback, any otherwise.
pub(crate) fn local_for(target: SocketAddr) -> SocketAddr {
    match target.ip() {
        IpAddr::V4(ip) if ip.is_loopback() => "127.0.0.1:0".parse().unwrap(),
        IpAddr::V4(_) => "0.0.0.0:0".parse().unwrap(),
        IpAddr::V6(ip) if ip.is_loopback() => "[::1]:0".parse().unwrap(),
        IpAddr::V6(_) => "[::]:0".parse().unwrap(),
    }
}
