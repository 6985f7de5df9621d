//! `koma monitor`: what arrives on a UDP port, per sender — VMC frames per second, bones per
//! frame, datagrams and bytes per second, other and malformed messages — one line per sender
//! per second. Frames are assembled as the daemon assembles them ([`Assembler::datagram`]).
//! Silence is said too (every few seconds), and a summary ends the run — at `--seconds` or
//! on Ctrl-C, which stops it cleanly (exit 0, as `koma replay`).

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
    /// Since the start: datagrams, frames, bytes.
    totals: (u64, u64, u64),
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
        self.totals.0 += 1;
        self.totals.2 += bytes.len() as u64;
        let frames = &mut self.totals.1;
        asm.datagram(bytes, usize::MAX, &mut |e| match e {
            Assembled::Frame(a) => {
                seen.frames += 1;
                *frames += 1;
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

    /// The closing line: what arrived over `secs` seconds, from how many senders.
    pub fn summary(&self, secs: f64) -> String {
        let (d, f, b) = self.totals;
        if d == 0 {
            format!("summary: nothing arrived in {secs:.1} s")
        } else {
            format!(
                "summary: {d} datagrams, {f} VMC frames, {:.1} KB from {} sender{} in {secs:.1} s",
                b as f64 / 1000.0,
                self.senders.len(),
                if self.senders.len() == 1 { "" } else { "s" }
            )
        }
    }
}

/// Set by SIGINT/SIGTERM while [`run`] listens.
static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::Relaxed);
}

fn stop_on_signals() {
    #[cfg(unix)]
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// How often silence is said.
pub const QUIET_EVERY: Duration = Duration::from_secs(5);

/// Listens on `bind` (blocking) and writes a report to `out` every second, a line every
/// [`QUIET_EVERY`] while nothing arrives, and a summary at the end: when `seconds` have
/// passed, or on SIGINT/SIGTERM.
pub fn run(bind: SocketAddr, seconds: Option<f64>, out: &mut impl Write) -> Result<()> {
    stop_on_signals();
    let sock = std::net::UdpSocket::bind(bind).with_context(|| format!("binding {bind}"))?;
    eprintln!(
        "koma monitor: listening on {}; one line per sender per second",
        sock.local_addr()?
    );
    listen(sock, seconds, QUIET_EVERY, out)
}

/// [`run`] on a bound socket, saying silence every `quiet_every`.
pub fn listen(
    sock: std::net::UdpSocket,
    seconds: Option<f64>,
    quiet_every: Duration,
    out: &mut impl Write,
) -> Result<()> {
    use std::sync::atomic::Ordering::Relaxed;
    sock.set_read_timeout(Some(Duration::from_millis(100)))?;
    let bind = sock.local_addr()?;
    let mut monitor = Monitor::default();
    let mut buf = vec![0u8; MAX_DATAGRAM];
    let start = Instant::now();
    let mut tick = Instant::now();
    let mut heard = Instant::now();
    loop {
        if seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s) || STOP.load(Relaxed) {
            break;
        }
        if let Ok((n, from)) = sock.recv_from(&mut buf) {
            monitor.datagram(from, &buf[..n]);
            heard = Instant::now();
        }
        if tick.elapsed() >= Duration::from_secs(1) {
            let dt = tick.elapsed().as_secs_f64();
            tick = Instant::now();
            for line in monitor.report(dt) {
                writeln!(out, "{line}")?;
            }
        }
        if heard.elapsed() >= quiet_every {
            heard = Instant::now();
            writeln!(
                out,
                "nothing arrived on {bind} in the last {:.0} s (is the sender sending to this port?)",
                quiet_every.as_secs_f64()
            )?;
        }
    }
    writeln!(out, "{}", monitor.summary(start.elapsed().as_secs_f64()))?;
    Ok(())
}
