//! `koma monitor`: what arrives on a UDP port, per sender — VMC frames per second, bones per
//! frame, datagrams and bytes per second, other and malformed messages — one line per sender
//! per second. Frames are assembled as the daemon assembles them ([`Assembler::datagram`]).

use std::collections::BTreeMap;
use std::io::Write;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::protocol::osc::MAX_DATAGRAM;
use crate::protocol::vmc::{Assembled, Assembler, Handled};

/// What one sender sent since the last report.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct SenderStats {
    pub frames: u64,
    pub datagrams: u64,
    pub bytes: u64,
    /// Bones per frame (the root not counted), as of the last frame.
    pub bones: usize,
    /// Messages that are not bone transforms (other VMC messages, or not VMC).
    pub other: u64,
    pub malformed: u64,
}

/// Every sender heard so far, each with its own frame assembler.
#[derive(Default)]
pub struct Monitor {
    senders: BTreeMap<SocketAddr, (Assembler, SenderStats)>,
}

impl Monitor {
    /// One datagram from `from`.
    pub fn datagram(&mut self, from: SocketAddr, bytes: &[u8]) {
        let (asm, seen) = self
            .senders
            .entry(from)
            .or_insert_with(|| (Assembler::new(4096), SenderStats::default()));
        seen.datagrams += 1;
        seen.bytes += bytes.len() as u64;
        asm.datagram(bytes, usize::MAX, &mut |e| match e {
            Assembled::Frame(a) => {
                seen.frames += 1;
                seen.bones = a.names.len() - 1;
            }
            Assembled::Message {
                handled: Handled::Other | Handled::Unknown,
                ..
            } => seen.other += 1,
            Assembled::Malformed(_) => seen.malformed += 1,
            _ => {}
        });
    }

    /// One line per sender heard since the last report, rates over `dt` seconds; the counts
    /// start again (bones per frame is kept).
    pub fn report(&mut self, dt: f64) -> Vec<String> {
        let mut lines = Vec::new();
        for (from, (_, s)) in self.senders.iter_mut() {
            if s.datagrams == 0 {
                continue;
            }
            lines.push(format!(
                "{from}: {:6.1} frames/s  {:3} bones  {:6.1} datagrams/s  {:8.1} KB/s  other {}  malformed {}",
                s.frames as f64 / dt,
                s.bones,
                s.datagrams as f64 / dt,
                s.bytes as f64 / dt / 1000.0,
                s.other,
                s.malformed
            ));
            *s = SenderStats {
                bones: s.bones,
                ..SenderStats::default()
            };
        }
        lines
    }
}

/// Listens on `bind` (blocking) and writes a report to `out` every second, until `seconds`
/// have passed (or forever).
pub fn run(bind: SocketAddr, seconds: Option<f64>, out: &mut impl Write) -> Result<()> {
    let sock = std::net::UdpSocket::bind(bind).with_context(|| format!("binding {bind}"))?;
    sock.set_read_timeout(Some(Duration::from_millis(100)))?;
    eprintln!("koma monitor: listening on {bind}; one line per sender per second");
    let mut monitor = Monitor::default();
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let start = Instant::now();
    let mut tick = Instant::now();
    loop {
        if seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s) {
            break;
        }
        if let Ok((n, from)) = sock.recv_from(&mut buf) {
            monitor.datagram(from, &buf[..n]);
        }
        if tick.elapsed() >= Duration::from_secs(1) {
            let dt = tick.elapsed().as_secs_f64();
            tick = Instant::now();
            for line in monitor.report(dt) {
                writeln!(out, "{line}")?;
            }
        }
    }
    Ok(())
}
