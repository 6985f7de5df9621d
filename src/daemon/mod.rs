//! The live daemon: tokio wiring of UDP inputs → one [`StreamCore`] per performer → outputs.
//!
//! Owns: sockets, tasks, queues, counters and shutdown. Layout:
//! - one task per input socket (`UdpFramed` + [`DatagramCodec`]: the datagram is consumed
//!   whole, then walked without allocating). The task owns its streams outright — no locks on
//!   the hot path — and runs their pipelines inline;
//! - one task per network output (VMC poses, koma events, JSON lines) behind a bounded queue;
//!   the BVH recorder is a thread behind a crossbeam channel (file I/O blocks). A full queue
//!   drops the event and counts it: a slow or dead output never stalls an input;
//! - a control task for live parameter changes, broadcast to the input tasks;
//! - [`run`] takes already-bound sockets and a cancellation token, so tests bind port 0 and
//!   pass them in; on cancel every stream is finished (pipelines flushed, recordings closed)
//!   and every task drained before `run` returns.

pub mod config;

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use bytes::Bytes;
use futures_util::StreamExt;
use glam::{Quat, Vec3};
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tokio_util::udp::UdpFramed;

use crate::core::detect::EventKind;
use crate::core::pipeline::{PartsFile, PipelineConfig};
use crate::core::signal::Span;
use crate::core::skeleton::{Joint, Skeleton, POSITION_QUAT};
use crate::core::stream::{Precision, StreamCore};
use crate::core::timing::DrawingKind;
use crate::daemon::config::{Config, Input, InputKind, Output, SendMode};
use crate::protocol::native::{self, NativeMsg};
use crate::protocol::osc::{self, walk, DatagramCodec, Message, Visitor};
use crate::protocol::vmc::{self, Assembler, Handled};

/// Counts per log bucket (see [`Counters::latency_us`]).
#[derive(Debug)]
pub struct Histogram(pub Vec<AtomicU64>);

impl Default for Histogram {
    fn default() -> Self {
        Histogram((0..96).map(|_| AtomicU64::new(0)).collect())
    }
}

impl std::ops::Deref for Histogram {
    type Target = [AtomicU64];
    fn deref(&self) -> &[AtomicU64] {
        &self.0
    }
}

/// Daemon-wide counters (also answered on `/koma/status`).
#[derive(Debug, Default)]
pub struct Counters {
    pub datagrams: AtomicU64,
    pub bytes: AtomicU64,
    pub malformed: AtomicU64,
    pub unknown_address: AtomicU64,
    pub denied_senders: AtomicU64,
    pub frames_in: AtomicU64,
    pub frames_lost: AtomicU64,
    pub frames_out_of_order: AtomicU64,
    pub frames_without_skeleton: AtomicU64,
    pub drawings_out: AtomicU64,
    pub keys_out: AtomicU64,
    pub streams_started: AtomicU64,
    pub streams_ended: AtomicU64,
    pub streams_timed_out: AtomicU64,
    pub streams_refused: AtomicU64,
    pub joints_refused: AtomicU64,
    pub messages_over_limit: AtomicU64,
    pub oversize_datagrams: AtomicU64,
    pub skeleton_changes: AtomicU64,
    pub output_dropped: AtomicU64,
    pub output_errors: AtomicU64,
    pub datagrams_sent: AtomicU64,
    pub control_applied: AtomicU64,
    pub control_rejected: AtomicU64,
    pub recorder_errors: AtomicU64,
    /// Where the daemon's time goes, ns: handling input datagrams (OSC decode and frame
    /// assembly, the pipeline included), the pipeline alone (stream cores), and the VMC
    /// outputs' encode-and-send.
    pub input_ns: AtomicU64,
    pub pipeline_ns: AtomicU64,
    pub vmc_out_ns: AtomicU64,
    /// Time from a datagram's arrival to the send of the VMC pose it completed, µs: a
    /// log histogram with four buckets per power of two (±12 % resolution).
    pub latency_us: Histogram,
    /// How far each live VMC send was from its ideal time (stream start + source time of its
    /// grid frame + D), early or late, µs, same buckets.
    pub jitter_us: Histogram,
}

impl Counters {
    pub fn snapshot(&self) -> Vec<(&'static str, u64)> {
        macro_rules! all {
            ($($f:ident),*) => { vec![$((stringify!($f), self.$f.load(Relaxed))),*] };
        }
        all!(
            datagrams,
            bytes,
            malformed,
            unknown_address,
            denied_senders,
            frames_in,
            frames_lost,
            frames_out_of_order,
            frames_without_skeleton,
            drawings_out,
            keys_out,
            streams_started,
            streams_ended,
            streams_timed_out,
            streams_refused,
            joints_refused,
            messages_over_limit,
            oversize_datagrams,
            skeleton_changes,
            output_dropped,
            output_errors,
            datagrams_sent,
            control_applied,
            control_rejected,
            recorder_errors,
            input_ns,
            pipeline_ns,
            vmc_out_ns
        )
    }

    fn record_latency(&self, d: Duration) {
        let us = (d.as_micros() as u64).max(1);
        self.latency_us[latency_bucket(us)].fetch_add(1, Relaxed);
    }

    fn record_jitter(&self, d: Duration) {
        let us = (d.as_micros() as u64).max(1);
        self.jitter_us[latency_bucket(us)].fetch_add(1, Relaxed);
    }

    /// The latency quantile `q` (0..1) as the upper edge of its bucket, µs.
    pub fn latency_quantile_us(&self, q: f64) -> Option<u64> {
        quantile(&self.latency_us, q)
    }

    /// The quantile `q` of send-time error against the ideal grid (early or late), µs.
    pub fn jitter_quantile_us(&self, q: f64) -> Option<u64> {
        quantile(&self.jitter_us, q)
    }
}

fn quantile(h: &Histogram, q: f64) -> Option<u64> {
    let counts: Vec<u64> = h.iter().map(|c| c.load(Relaxed)).collect();
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return None;
    }
    let want = ((q * total as f64).ceil() as u64).max(1);
    let mut acc = 0;
    for (k, c) in counts.iter().enumerate() {
        acc += c;
        if acc >= want {
            return Some(bucket_upper_us(k));
        }
    }
    None
}

fn latency_bucket(us: u64) -> usize {
    let e = 63 - us.leading_zeros() as usize;
    let sub = if e >= 2 {
        ((us >> (e - 2)) & 3) as usize
    } else {
        0
    };
    (4 * e + sub).min(95)
}

fn bucket_upper_us(k: usize) -> u64 {
    let (e, sub) = (k / 4, (k % 4) as u64);
    if e >= 2 {
        (4 + sub + 1) << (e - 2)
    } else {
        2u64 << e
    }
}

/// What inputs hand to outputs.
#[derive(Debug, Clone)]
pub enum OutEvent {
    StreamStart {
        stream: Arc<str>,
        skeleton: Arc<Skeleton>,
        frame_time: f64,
    },
    StreamEnd {
        stream: Arc<str>,
        reason: &'static str,
    },
    /// One input frame, as received (for raw recordings).
    Raw {
        stream: Arc<str>,
        values: Arc<[f64]>,
    },
    /// One frame of the limited animation (held drawings), aligned to source frame `frame`.
    Limited {
        stream: Arc<str>,
        frame: usize,
        values: Arc<[f64]>,
        changed: bool,
        skeleton: Arc<Skeleton>,
        /// Arrival of the datagram that completed this frame (`None` for the end-of-stream
        /// flush, which is not live).
        arrived: Option<Instant>,
        /// When this frame is due on the wire: the stream's start + its source time + D
        /// (`due`), and the same for the grid frame holding it (`due_grid`, when its drawing
        /// first shows). `None` when not live.
        due: Option<Instant>,
        due_grid: Option<Instant>,
    },
    Drawing {
        stream: Arc<str>,
        part: Arc<str>,
        kind: DrawingKind,
        grid_frame: u64,
        source_time: f64,
    },
    Key {
        stream: Arc<str>,
        part: Arc<str>,
        joint: Arc<str>,
        source_time: f64,
    },
    /// A VMC message that is not a bone transform, passed through unchanged.
    Passthrough(Bytes),
}

#[derive(Clone)]
struct OutHandle {
    tx: OutTx,
    poses: bool,
    /// Poses only when the held pose changed (a VMC output in `send = "change"` mode): the
    /// others are not queued at all, so its thread wakes only for what it sends.
    changes_only: bool,
    passthrough: bool,
    events: bool,
    raw: bool,
    limited: bool,
}

impl OutHandle {
    /// An output that wants nothing yet: set what it takes with struct update syntax.
    fn new(tx: OutTx) -> OutHandle {
        OutHandle {
            tx,
            poses: false,
            changes_only: false,
            passthrough: false,
            events: false,
            raw: false,
            limited: false,
        }
    }
}

#[derive(Clone)]
enum OutTx {
    Async(mpsc::Sender<OutEvent>),
    Thread(crossbeam_channel::Sender<OutEvent>),
}

/// Live control, broadcast to every input.
#[derive(Debug, Clone)]
pub enum ControlCmd {
    Exposure {
        stream: Option<String>,
        part: Option<String>,
        on: u32,
    },
    Ease {
        stream: Option<String>,
        weight: f64,
    },
    Window {
        stream: Option<String>,
        span: Span,
    },
    Lookahead {
        stream: Option<String>,
        span: Span,
    },
    Rule {
        stream: Option<String>,
        rule: crate::core::detect::Rule,
    },
}

/// Sockets bound before the daemon starts (tests bind port 0 and pass them in).
pub struct Sockets {
    pub inputs: Vec<std::net::UdpSocket>,
    pub control: Option<std::net::UdpSocket>,
}

/// Binds a non-blocking UDP socket with a large receive buffer (8 MiB requested).
pub fn bind_udp(addr: SocketAddr) -> Result<std::net::UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))?;
    // A burst of 55-bone frames from many senders must not overflow the kernel's queue.
    let _ = s.set_recv_buffer_size(8 << 20);
    s.bind(&addr.into())
        .with_context(|| format!("binding {addr}"))?;
    s.set_nonblocking(true)?;
    Ok(s.into())
}

/// Binds every socket the configuration names; warns about non-loopback binds.
pub fn bind(cfg: &Config) -> Result<Sockets> {
    let mut inputs = Vec::new();
    for (i, inp) in cfg.inputs.iter().enumerate() {
        if !inp.bind.ip().is_loopback() {
            tracing::warn!(input = i, bind = %inp.bind, "input bound beyond loopback: any host that can reach it can drive koma");
        }
        inputs.push(bind_udp(inp.bind).with_context(|| format!("inputs[{i}]"))?);
    }
    let control = if cfg.control.enabled {
        if !cfg.control.bind.ip().is_loopback() {
            tracing::warn!(bind = %cfg.control.bind, "control port bound beyond loopback");
        }
        Some(bind_udp(cfg.control.bind).context("control")?)
    } else {
        None
    };
    Ok(Sockets { inputs, control })
}

/// Runs the daemon until `shutdown` is cancelled; returns its counters.
pub async fn run(
    cfg: Config,
    sockets: Sockets,
    shutdown: CancellationToken,
) -> Result<Arc<Counters>> {
    run_with(cfg, sockets, shutdown, Arc::new(Counters::default())).await
}

/// [`run`] with counters the caller can watch while it runs.
pub async fn run_with(
    cfg: Config,
    sockets: Sockets,
    shutdown: CancellationToken,
    counters: Arc<Counters>,
) -> Result<Arc<Counters>> {
    let tracker = TaskTracker::new();
    let mut pcfg = cfg.pipeline.pipeline_config();
    if let Some(p) = &cfg.pipeline.parts {
        pcfg.parts = Some(PartsFile::load(p)?);
    }
    let mut outs = Vec::new();
    // Threads of the outputs that block (recorders) or keep time (VMC senders).
    let mut threads = Vec::new();
    for o in &cfg.outputs {
        match o.clone() {
            Output::Vmc {
                target,
                bundle_bytes,
                send,
                passthrough,
            } => {
                let (tx, rx) = crossbeam_channel::bounded(cfg.limits.queue.max(1));
                let sock = std::net::UdpSocket::bind(local_for(target))?;
                let c = counters.clone();
                threads.push(
                    std::thread::Builder::new()
                        .name("koma-vmc-out".into())
                        .spawn(move || vmc_sender(rx, sock, target, bundle_bytes, send, c))?,
                );
                outs.push(OutHandle {
                    poses: true,
                    changes_only: send == SendMode::Change,
                    passthrough,
                    ..OutHandle::new(OutTx::Thread(tx))
                });
            }
            Output::Events { target } => {
                let (tx, rx) = mpsc::channel(cfg.limits.queue);
                let sock = UdpSocket::bind(local_for(target)).await?;
                tracker.spawn(events_output(rx, sock, target, counters.clone()));
                outs.push(OutHandle {
                    events: true,
                    ..OutHandle::new(OutTx::Async(tx))
                });
            }
            Output::Jsonl { path } => {
                let (tx, rx) = mpsc::channel(cfg.limits.queue);
                tracker.spawn(jsonl_output(rx, path, counters.clone()));
                outs.push(OutHandle {
                    events: true,
                    ..OutHandle::new(OutTx::Async(tx))
                });
            }
            Output::Bvh { dir, raw, limited } => {
                let (tx, rx) = crossbeam_channel::bounded(cfg.limits.queue.max(1024));
                let c = counters.clone();
                threads.push(std::thread::spawn(move || recorder(rx, dir, c)));
                outs.push(OutHandle {
                    raw,
                    limited,
                    ..OutHandle::new(OutTx::Thread(tx))
                });
            }
        }
    }
    let outs = Arc::new(outs);
    let (ctl_tx, _) = broadcast::channel(64);
    for (i, sock) in sockets.inputs.into_iter().enumerate() {
        sock.set_nonblocking(true)?;
        let sock = UdpSocket::from_std(sock)?;
        let input = cfg.inputs.get(i).cloned().unwrap_or(Input {
            kind: InputKind::Vmc,
            bind: sock.local_addr()?,
            allow: vec![],
        });
        let task = InputTask {
            input,
            limits: cfg.limits.clone(),
            pcfg: pcfg.clone(),
            outs: outs.clone(),
            counters: counters.clone(),
            streams: HashMap::new(),
            refused_logged: false,
            limit_logged: [false; 4],
        };
        tracker.spawn(task.run(sock, ctl_tx.subscribe(), shutdown.clone()));
    }
    if let Some(sock) = sockets.control {
        sock.set_nonblocking(true)?;
        let sock = UdpSocket::from_std(sock)?;
        tracker.spawn(control_task(
            sock,
            ctl_tx.clone(),
            counters.clone(),
            shutdown.clone(),
        ));
    }
    drop(ctl_tx);
    drop(outs);
    tracker.close();
    tracker.wait().await;
    for t in threads {
        let _ = t.join();
    }
    Ok(counters)
}

fn local_for(target: SocketAddr) -> SocketAddr {
    match target.ip() {
        IpAddr::V4(ip) if ip.is_loopback() => "127.0.0.1:0".parse().unwrap(),
        IpAddr::V4(_) => "0.0.0.0:0".parse().unwrap(),
        IpAddr::V6(ip) if ip.is_loopback() => "[::1]:0".parse().unwrap(),
        IpAddr::V6(_) => "[::]:0".parse().unwrap(),
    }
}

fn send_out(outs: &[OutHandle], counters: &Counters, ev: OutEvent) {
    let wants = |o: &OutHandle| match &ev {
        OutEvent::StreamStart { .. } | OutEvent::StreamEnd { .. } => true,
        OutEvent::Raw { .. } => o.raw,
        OutEvent::Limited { changed, .. } => {
            (o.poses && (*changed || !o.changes_only)) || o.limited
        }
        OutEvent::Drawing { .. } | OutEvent::Key { .. } => o.events,
        OutEvent::Passthrough(_) => o.passthrough,
    };
    for o in outs.iter().filter(|o| wants(o)) {
        let ok = match &o.tx {
            OutTx::Async(tx) => match tx.try_send(ev.clone()) {
                Ok(()) => true,
                Err(mpsc::error::TrySendError::Full(_)) => false,
                Err(mpsc::error::TrySendError::Closed(_)) => true,
            },
            OutTx::Thread(tx) => !matches!(
                tx.try_send(ev.clone()),
                Err(crossbeam_channel::TrySendError::Full(_))
            ),
        };
        if !ok {
            counters.output_dropped.fetch_add(1, Relaxed);
        }
    }
}

/// A VMC stream's joints: "Root" with every bone as its child, each carrying its position
/// and its quaternion as received ([`POSITION_QUAT`]); recordings write the quaternions as
/// ZXY Euler angles.
pub fn vmc_skeleton(names: &[String]) -> Skeleton {
    Skeleton {
        joints: names
            .iter()
            .enumerate()
            .map(|(i, n)| Joint {
                name: n.clone(),
                parent: if i == 0 { None } else { Some(0) },
                offset: glam::DVec3::ZERO,
                channels: POSITION_QUAT.to_vec(),
                first_channel: i * POSITION_QUAT.len(),
                end_site: None,
            })
            .collect(),
    }
}

/// The assembled frame as (joints, channel values of the VMC skeleton).
fn assembled(a: &Assembler) -> (usize, Vec<f64>) {
    let mut v = Vec::with_capacity(a.names.len() * POSITION_QUAT.len());
    vmc_values(a, &mut v);
    (a.names.len(), v)
}

/// The bones as channel values of [`vmc_skeleton`]: position and quaternion as received
/// (f32 widened, so nothing is lost and no trigonometry is spent).
fn vmc_values(asm: &Assembler, out: &mut Vec<f64>) {
    out.clear();
    for (p, q) in asm.pos.iter().zip(&asm.rot) {
        out.extend_from_slice(&[
            p.x as f64, p.y as f64, p.z as f64, q.x as f64, q.y as f64, q.z as f64, q.w as f64,
        ]);
    }
}

enum Kind {
    Vmc {
        asm: Assembler,
        warmup: Vec<(Instant, Vec<f64>)>,
        joints: usize,
    },
    Koma {
        hierarchy: String,
        next_seq: Option<i32>,
    },
}

struct Stream {
    id: Arc<str>,
    kind: Kind,
    core: Option<StreamCore>,
    skeleton: Arc<Skeleton>,
    part_names: Vec<Arc<str>>,
    joint_names: Vec<Arc<str>>,
    pcfg: PipelineConfig,
    last_seen: Instant,
    last_limited: Option<Arc<[f64]>>,
    /// The last frame received (held through short gaps).
    last_input: Option<Vec<f64>>,
    /// Estimated arrival instant of frame 0: follows the earliest `arrival − k·frame_time`
    /// down at once and up slowly, so one delayed datagram does not move it but a sender's
    /// clock drift does.
    t0: Option<Instant>,
    frames_in: u64,
    drawings: u64,
    malformed: u64,
}

struct InputTask {
    input: Input,
    limits: crate::daemon::config::Limits,
    pcfg: PipelineConfig,
    outs: Arc<Vec<OutHandle>>,
    counters: Arc<Counters>,
    streams: HashMap<String, Stream>,
    refused_logged: bool,
    /// Which limits have been logged (each is logged once, counted always).
    limit_logged: [bool; 4],
}

impl InputTask {
    async fn run(
        mut self,
        sock: UdpSocket,
        mut ctl: broadcast::Receiver<ControlCmd>,
        shutdown: CancellationToken,
    ) {
        let mut framed = UdpFramed::new(sock, DatagramCodec);
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        let mut last_report = Instant::now();
        let mut control_closed = false;
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => break,
                r = framed.next() => match r {
                    Some(Ok((osc::Datagram(bytes), from))) => self.datagram(bytes, from, Instant::now()),
                    Some(Err(e)) => {
                        self.counters.malformed.fetch_add(1, Relaxed);
                        tracing::trace!(error = %e, "receive error");
                    }
                    None => break,
                },
                // With no control task the channel is closed: stop polling it (a closed
                // broadcast receiver is always ready and would spin this loop).
                c = ctl.recv(), if !control_closed => match c {
                    Ok(c) => self.control(c),
                    Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => control_closed = true,
                },
                _ = tick.tick() => {
                    self.expire(Instant::now());
                    if last_report.elapsed() >= Duration::from_secs(5) {
                        last_report = Instant::now();
                        for s in self.streams.values() {
                            tracing::info!(stream = %s.id, frames_in = s.frames_in, drawings_out = s.drawings, malformed = s.malformed, "stream counters");
                        }
                    }
                }
            }
        }
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        for id in ids {
            self.end_stream(&id, "shutdown");
        }
    }

    fn datagram(&mut self, bytes: Bytes, from: SocketAddr, now: Instant) {
        self.counters.datagrams.fetch_add(1, Relaxed);
        self.counters.bytes.fetch_add(bytes.len() as u64, Relaxed);
        if !self.input.allow.is_empty() && !self.input.allow.contains(&from.ip()) {
            self.counters.denied_senders.fetch_add(1, Relaxed);
            return;
        }
        if bytes.is_empty() {
            self.counters.malformed.fetch_add(1, Relaxed);
            return;
        }
        if bytes.len() > self.limits.max_datagram {
            self.counters.oversize_datagrams.fetch_add(1, Relaxed);
            self.log_once(
                1,
                "datagram larger than limits.max_datagram dropped (logged once)",
            );
            return;
        }
        let t = Instant::now();
        match self.input.kind {
            InputKind::Vmc => self.vmc_datagram(&bytes, from, now),
            InputKind::Koma => self.koma_datagram(&bytes, from, now),
        }
        self.counters
            .input_ns
            .fetch_add(t.elapsed().as_nanos() as u64, Relaxed);
    }

    fn log_once(&mut self, which: usize, what: &'static str) {
        if !self.limit_logged[which] {
            self.limit_logged[which] = true;
            tracing::warn!(input = %self.input.bind, "{what}");
        }
    }

    fn admit(&mut self, key: &str) -> bool {
        if self.streams.contains_key(key) {
            return true;
        }
        if self.streams.len() >= self.limits.max_streams {
            self.counters.streams_refused.fetch_add(1, Relaxed);
            if !self.refused_logged {
                self.refused_logged = true;
                tracing::warn!(
                    limit = self.limits.max_streams,
                    sender = key,
                    "stream limit reached; refusing new streams (logged once)"
                );
            }
            return false;
        }
        true
    }

    fn vmc_datagram(&mut self, bytes: &Bytes, from: SocketAddr, now: Instant) {
        let key = from.to_string();
        if !self.admit(&key) {
            return;
        }
        let max_joints = self.limits.max_joints;
        let pcfg = &self.pcfg;
        let stream = self.streams.entry(key.clone()).or_insert_with(|| {
            new_stream(
                &key,
                Kind::Vmc {
                    asm: Assembler::new(max_joints),
                    warmup: Vec::new(),
                    joints: 0,
                },
                pcfg.clone(),
            )
        });
        stream.last_seen = now;
        struct V<'s> {
            stream: &'s mut Stream,
            outs: &'s [OutHandle],
            counters: &'s Counters,
            bytes: &'s Bytes,
            now: Instant,
            messages: usize,
            max_messages: usize,
        }
        impl<'a, 's> Visitor<'a> for V<'s> {
            fn message(&mut self, m: Message<'a>) {
                self.messages += 1;
                if self.messages > self.max_messages {
                    self.counters.messages_over_limit.fetch_add(1, Relaxed);
                    return;
                }
                let Kind::Vmc { asm, .. } = &mut self.stream.kind else {
                    return;
                };
                let mut frame = None;
                let h = asm.message(&m, &mut |a| frame = Some(assembled(a)));
                if let Some((n, v)) = frame {
                    vmc_frame(self.stream, n, v, self.now, self.outs, self.counters);
                }
                match h {
                    Handled::Malformed => {
                        self.counters.malformed.fetch_add(1, Relaxed);
                        self.stream.malformed += 1;
                    }
                    Handled::TooManyJoints => {
                        self.counters.joints_refused.fetch_add(1, Relaxed);
                    }
                    Handled::Unknown => {
                        self.counters.unknown_address.fetch_add(1, Relaxed);
                    }
                    Handled::Other => send_out(
                        self.outs,
                        self.counters,
                        OutEvent::Passthrough(self.bytes.slice_ref(m.raw)),
                    ),
                    Handled::Transform | Handled::Boundary => {}
                }
            }
            fn bundle_end(&mut self, depth: usize) {
                if depth != 0 {
                    return;
                }
                let Kind::Vmc { asm, .. } = &mut self.stream.kind else {
                    return;
                };
                let mut frame = None;
                asm.bundle_end(&mut |a| frame = Some(assembled(a)));
                if let Some((n, v)) = frame {
                    vmc_frame(self.stream, n, v, self.now, self.outs, self.counters);
                }
            }
            fn malformed(&mut self, _why: &'static str) {
                self.counters.malformed.fetch_add(1, Relaxed);
                self.stream.malformed += 1;
            }
        }
        let mut v = V {
            stream,
            outs: &self.outs,
            counters: &self.counters,
            bytes,
            now,
            messages: 0,
            max_messages: self.limits.max_messages,
        };
        walk(bytes, &mut v);
        let over = v.messages > v.max_messages;
        if over {
            self.log_once(
                2,
                "messages beyond limits.max_messages in one datagram dropped (logged once)",
            );
        }
        if self.counters.joints_refused.load(Relaxed) > 0 {
            self.log_once(3, "bones beyond limits.max_joints refused (logged once)");
        }
    }

    fn koma_datagram(&mut self, bytes: &Bytes, from: SocketAddr, now: Instant) {
        struct V<'s> {
            task: &'s mut InputTask,
            from: SocketAddr,
            now: Instant,
            values: Vec<f64>,
            messages: usize,
        }
        impl<'a, 's> Visitor<'a> for V<'s> {
            fn message(&mut self, m: Message<'a>) {
                self.messages += 1;
                if self.messages > self.task.limits.max_messages {
                    self.task.counters.messages_over_limit.fetch_add(1, Relaxed);
                    self.task.log_once(
                        2,
                        "messages beyond limits.max_messages in one datagram dropped (logged once)",
                    );
                    return;
                }
                match native::decode(&m) {
                    Ok(msg) => self
                        .task
                        .koma_message(msg, self.from, self.now, &mut self.values),
                    Err(native::NativeError::UnknownAddress) => {
                        self.task.counters.unknown_address.fetch_add(1, Relaxed);
                    }
                    Err(native::NativeError::WrongTypes) => {
                        self.task.counters.malformed.fetch_add(1, Relaxed);
                    }
                }
            }
            fn malformed(&mut self, _why: &'static str) {
                self.task.counters.malformed.fetch_add(1, Relaxed);
            }
        }
        let mut v = V {
            task: self,
            from,
            now,
            values: Vec::new(),
            messages: 0,
        };
        walk(bytes, &mut v);
    }

    fn koma_message(
        &mut self,
        msg: NativeMsg,
        from: SocketAddr,
        now: Instant,
        values: &mut Vec<f64>,
    ) {
        match msg {
            NativeMsg::Skeleton {
                stream,
                frame_time,
                hierarchy,
            } => {
                if !(1e-4..=1.0).contains(&frame_time) {
                    self.counters.malformed.fetch_add(1, Relaxed);
                    return;
                }
                if let Some(s) = self.streams.get(stream) {
                    if matches!(&s.kind, Kind::Koma { hierarchy: h, .. } if h == hierarchy) {
                        return;
                    }
                    // A new skeleton mid-stream: finish the old one, start again.
                    self.counters.skeleton_changes.fetch_add(1, Relaxed);
                    self.end_stream(stream, "skeleton changed");
                }
                if !self.admit(stream) {
                    return;
                }
                let sk =
                    match native::parse_hierarchy(hierarchy, &format!("{from} stream {stream}")) {
                        Ok(sk) if sk.joints.len() <= self.limits.max_joints => sk,
                        Ok(_) => {
                            self.counters.joints_refused.fetch_add(1, Relaxed);
                            return;
                        }
                        Err(e) => {
                            self.counters.malformed.fetch_add(1, Relaxed);
                            tracing::debug!(error = %e, "bad skeleton message");
                            return;
                        }
                    };
                let mut s = new_stream(
                    stream,
                    Kind::Koma {
                        hierarchy: hierarchy.to_string(),
                        next_seq: None,
                    },
                    self.pcfg.clone(),
                );
                s.last_seen = now;
                start_core(&mut s, sk, frame_time, &self.outs, &self.counters);
                self.streams.insert(stream.to_string(), s);
            }
            NativeMsg::Frame {
                stream,
                seq,
                values: blob,
                ..
            } => {
                let Some(s) = self.streams.get_mut(stream) else {
                    self.counters.frames_without_skeleton.fetch_add(1, Relaxed);
                    return;
                };
                s.last_seen = now;
                let n = s.skeleton.channel_count();
                if !native::read_values(blob, n, values) {
                    self.counters.malformed.fetch_add(1, Relaxed);
                    s.malformed += 1;
                    return;
                }
                let Kind::Koma { next_seq, .. } = &mut s.kind else {
                    return;
                };
                if let Some(want) = *next_seq {
                    if seq < want {
                        if want - seq > 100 {
                            // The sender restarted: a new take on the same skeleton.
                            let id = s.id.to_string();
                            let sk = (*s.skeleton).clone();
                            let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                            let kind = Kind::Koma {
                                hierarchy: match &s.kind {
                                    Kind::Koma { hierarchy, .. } => hierarchy.clone(),
                                    _ => String::new(),
                                },
                                next_seq: None,
                            };
                            self.end_stream(&id, "sender restarted");
                            let mut s2 = new_stream(&id, kind, self.pcfg.clone());
                            s2.last_seen = now;
                            start_core(&mut s2, sk, ft, &self.outs, &self.counters);
                            self.streams.insert(id.clone(), s2);
                            let s = self.streams.get_mut(&id).expect("just inserted");
                            if let Kind::Koma { next_seq, .. } = &mut s.kind {
                                *next_seq = Some(seq.wrapping_add(1));
                            }
                            push_frame(s, values, Some(now), &self.outs, &self.counters);
                            return;
                        }
                        self.counters.frames_out_of_order.fetch_add(1, Relaxed);
                        return;
                    }
                    let lost = (seq as i64 - want as i64) as u64;
                    if lost > 0 {
                        self.counters.frames_lost.fetch_add(lost, Relaxed);
                        // Hold the last pose through a short gap so the stream's timeline
                        // (frame index × frame time) stays true; a long one is not filled.
                        let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                        let fill = (lost as usize).min(((0.5 / ft).ceil() as usize).max(30));
                        if let Some(last) = s.last_input.clone() {
                            for _ in 0..fill {
                                push_frame(s, &last, None, &self.outs, &self.counters);
                            }
                        }
                    }
                }
                let Kind::Koma { next_seq, .. } = &mut s.kind else {
                    return;
                };
                *next_seq = Some(seq.wrapping_add(1));
                push_frame(s, values, Some(now), &self.outs, &self.counters);
            }
            NativeMsg::End { stream } => {
                if self.streams.contains_key(stream) {
                    self.end_stream(stream, "end of stream");
                }
            }
        }
    }

    fn expire(&mut self, now: Instant) {
        let timeout = Duration::from_secs_f64(self.limits.idle_timeout_ms / 1000.0);
        let idle: Vec<String> = self
            .streams
            .iter()
            .filter(|(_, s)| now.duration_since(s.last_seen) > timeout)
            .map(|(k, _)| k.clone())
            .collect();
        for id in idle {
            self.counters.streams_timed_out.fetch_add(1, Relaxed);
            self.end_stream(&id, "idle timeout");
        }
    }

    fn end_stream(&mut self, id: &str, reason: &'static str) {
        let Some(mut s) = self.streams.remove(id) else {
            return;
        };
        if let Kind::Vmc { asm, .. } = &mut s.kind {
            let mut frame = None;
            asm.flush(&mut |a| frame = Some(assembled(a)));
            if let Some((n, v)) = frame {
                vmc_frame(&mut s, n, v, Instant::now(), &self.outs, &self.counters);
            }
        }
        if let Kind::Vmc { warmup, .. } = &mut s.kind {
            if s.core.is_none() && !warmup.is_empty() {
                let w = std::mem::take(warmup);
                build_vmc_core(&mut s, w, &self.outs, &self.counters);
            }
        }
        finish_core(&mut s, &self.outs, &self.counters);
        if s.core.is_some() || s.frames_in > 0 {
            self.counters.streams_ended.fetch_add(1, Relaxed);
            send_out(
                &self.outs,
                &self.counters,
                OutEvent::StreamEnd {
                    stream: s.id.clone(),
                    reason,
                },
            );
        }
        tracing::info!(stream = %s.id, reason, frames_in = s.frames_in, drawings_out = s.drawings, "stream ended");
    }

    fn control(&mut self, c: ControlCmd) {
        let matches =
            |sel: &Option<String>, id: &str| sel.as_deref().is_none_or(|x| x == "*" || x == id);
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        for id in ids {
            let Some(s) = self.streams.get_mut(&id) else {
                continue;
            };
            let mut rebuild = false;
            match &c {
                ControlCmd::Exposure { stream, part, on } if matches(stream, &id) => {
                    s.pcfg.on = *on;
                    if let Some(core) = s.core.as_mut() {
                        let p = part
                            .as_ref()
                            .and_then(|n| core.parts().names.iter().position(|x| x == n));
                        if part.is_some() && p.is_none() {
                            continue;
                        }
                        core.pipeline_mut().set_exposure(p, *on);
                    }
                }
                ControlCmd::Ease { stream, weight } if matches(stream, &id) => {
                    s.pcfg.ease = *weight;
                    if let Some(core) = s.core.as_mut() {
                        core.pipeline_mut().set_ease(*weight);
                    }
                }
                ControlCmd::Window { stream, span } if matches(stream, &id) => {
                    s.pcfg.keys.window = Some(*span);
                    rebuild = true;
                }
                ControlCmd::Lookahead { stream, span } if matches(stream, &id) => {
                    s.pcfg.keys.lookahead = Some(*span);
                    rebuild = true;
                }
                ControlCmd::Rule { stream, rule } if matches(stream, &id) => {
                    s.pcfg.keys.rule = *rule;
                    rebuild = true;
                }
                _ => {}
            }
            if rebuild && s.core.is_some() {
                // Detection settings shape the filter and lookahead: restart the pipeline
                // (the drawings so far stay sent).
                finish_core(s, &self.outs, &self.counters);
                let sk = (*s.skeleton).clone();
                let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                s.core = None;
                start_core(s, sk, ft, &self.outs, &self.counters);
            }
        }
        // New streams take the new defaults too.
        match c {
            ControlCmd::Exposure {
                stream: None,
                part: None,
                on,
            } => self.pcfg.on = on,
            ControlCmd::Ease {
                stream: None,
                weight,
            } => self.pcfg.ease = weight,
            ControlCmd::Window { stream: None, span } => self.pcfg.keys.window = Some(span),
            ControlCmd::Lookahead { stream: None, span } => self.pcfg.keys.lookahead = Some(span),
            ControlCmd::Rule { stream: None, rule } => self.pcfg.keys.rule = rule,
            _ => {}
        }
    }
}

fn new_stream(id: &str, kind: Kind, pcfg: PipelineConfig) -> Stream {
    Stream {
        id: Arc::from(id),
        kind,
        core: None,
        skeleton: Arc::new(Skeleton::default()),
        part_names: Vec::new(),
        joint_names: Vec::new(),
        pcfg,
        last_seen: Instant::now(),
        last_limited: None,
        last_input: None,
        t0: None,
        frames_in: 0,
        drawings: 0,
        malformed: 0,
    }
}

fn start_core(
    s: &mut Stream,
    sk: Skeleton,
    frame_time: f64,
    outs: &[OutHandle],
    counters: &Counters,
) {
    // VMC values are f32 on the wire: the history keeps them so, exactly.
    let precision = match s.kind {
        Kind::Vmc { .. } => Precision::F32,
        Kind::Koma { .. } => Precision::F64,
    };
    match StreamCore::with_precision(sk.clone(), frame_time, &s.pcfg, precision) {
        Ok(core) => {
            s.part_names = core
                .parts()
                .names
                .iter()
                .map(|n| Arc::from(n.as_str()))
                .collect();
            s.joint_names = sk
                .joints
                .iter()
                .map(|j| Arc::from(j.name.as_str()))
                .collect();
            s.skeleton = Arc::new(sk);
            s.core = Some(core);
            s.last_limited = None;
            counters.streams_started.fetch_add(1, Relaxed);
            send_out(
                outs,
                counters,
                OutEvent::StreamStart {
                    stream: s.id.clone(),
                    skeleton: s.skeleton.clone(),
                    frame_time,
                },
            );
            tracing::info!(stream = %s.id, joints = s.skeleton.joints.len(), fps = 1.0 / frame_time, "stream started");
        }
        Err(e) => tracing::warn!(stream = %s.id, error = %e, "cannot start the stream's pipeline"),
    }
}

/// A VMC frame: the first few are buffered to measure the sender's frame rate.
fn vmc_frame(
    s: &mut Stream,
    joints: usize,
    values: Vec<f64>,
    now: Instant,
    outs: &[OutHandle],
    counters: &Counters,
) {
    const WARMUP: usize = 8;
    let Kind::Vmc { joints: built, .. } = &mut s.kind else {
        return;
    };
    if s.core.is_some() && joints != *built {
        // New bones appeared: a new skeleton for this stream.
        counters.skeleton_changes.fetch_add(1, Relaxed);
        finish_core(s, outs, counters);
        send_out(
            outs,
            counters,
            OutEvent::StreamEnd {
                stream: s.id.clone(),
                reason: "skeleton changed",
            },
        );
        s.core = None;
    }
    let Kind::Vmc { warmup, .. } = &mut s.kind else {
        return;
    };
    if s.core.is_none() {
        warmup.push((now, values));
        if warmup.len() >= WARMUP {
            let w = std::mem::take(warmup);
            build_vmc_core(s, w, outs, counters);
        }
        return;
    }
    let _ = warmup;
    push_frame(s, &values, Some(now), outs, counters);
}

fn build_vmc_core(
    s: &mut Stream,
    warmup: Vec<(Instant, Vec<f64>)>,
    outs: &[OutHandle],
    counters: &Counters,
) {
    let Kind::Vmc { asm, joints, .. } = &mut s.kind else {
        return;
    };
    let mut dts: Vec<f64> = warmup
        .windows(2)
        .map(|w| w[1].0.duration_since(w[0].0).as_secs_f64())
        .filter(|d| *d > 0.0)
        .collect();
    dts.sort_by(|a, b| a.total_cmp(b));
    let ft = dts
        .get(dts.len() / 2)
        .copied()
        .unwrap_or(1.0 / 60.0)
        .clamp(1.0 / 240.0, 1.0 / 15.0);
    *joints = asm.names.len();
    let sk = vmc_skeleton(&asm.names);
    let n = sk.channel_count();
    start_core(s, sk, ft, outs, counters);
    for (_, mut v) in warmup {
        // Frames from before a bone appeared lack its channels: hold them at rest.
        while v.len() < n {
            v.extend_from_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        }
        v.truncate(n);
        // Warm-up frames waited for the rate estimate: not live latency.
        push_frame(s, &v, None, outs, counters);
    }
}

fn push_frame(
    s: &mut Stream,
    values: &[f64],
    arrived: Option<Instant>,
    outs: &[OutHandle],
    counters: &Counters,
) {
    let Some(core) = s.core.as_mut() else { return };
    if values.len() != core.skeleton.channel_count() {
        counters.malformed.fetch_add(1, Relaxed);
        return;
    }
    s.frames_in += 1;
    counters.frames_in.fetch_add(1, Relaxed);
    if matches!(s.kind, Kind::Koma { .. }) {
        match s.last_input.as_mut() {
            Some(v) => v.copy_from_slice(values),
            None => s.last_input = Some(values.to_vec()),
        }
    }
    if outs.iter().any(|o| o.raw) {
        send_out(
            outs,
            counters,
            OutEvent::Raw {
                stream: s.id.clone(),
                values: Arc::from(values),
            },
        );
    }
    if let Some(a) = arrived {
        let k = core.frames_in() as f64;
        let ft = core.frame_time;
        if let Some(cand) = a.checked_sub(Duration::from_secs_f64(k * ft)) {
            s.t0 = Some(match s.t0 {
                None => cand,
                Some(t0) if cand < t0 => cand,
                Some(t0) => t0 + (cand - t0) / 100,
            });
        }
    }
    let t = Instant::now();
    let taken = step_take(core.push(values));
    counters
        .pipeline_ns
        .fetch_add(t.elapsed().as_nanos() as u64, Relaxed);
    emit(s, taken, arrived, outs, counters);
}

fn finish_core(s: &mut Stream, outs: &[OutHandle], counters: &Counters) {
    let Some(core) = s.core.as_mut() else { return };
    let taken = step_take(core.finish());
    emit(s, taken, None, outs, counters);
}

struct Taken {
    drawings: Vec<crate::core::timing::Drawing>,
    keys: Vec<crate::core::pipeline::JointEvent>,
    limited: Vec<(usize, Vec<f64>)>,
}

/// Moves what a step produced out of the stream core (no copies on the per-frame path).
fn step_take(step: &mut crate::core::stream::Step) -> Taken {
    Taken {
        drawings: std::mem::take(&mut step.events.drawings),
        keys: step
            .events
            .joint_events
            .iter()
            .filter(|e| e.kind == EventKind::Key)
            .copied()
            .collect(),
        limited: std::mem::take(&mut step.limited),
    }
}

fn emit(
    s: &mut Stream,
    t: Taken,
    arrived: Option<Instant>,
    outs: &[OutHandle],
    counters: &Counters,
) {
    let Some(core) = s.core.as_ref() else { return };
    let ft = core.frame_time;
    for d in &t.drawings {
        s.drawings += 1;
        counters.drawings_out.fetch_add(1, Relaxed);
        send_out(
            outs,
            counters,
            OutEvent::Drawing {
                stream: s.id.clone(),
                part: s.part_names[d.part].clone(),
                kind: d.kind,
                grid_frame: d.grid_frame,
                source_time: d.source_time,
            },
        );
    }
    let joints = core.pipeline().keyer().joints();
    for k in &t.keys {
        counters.keys_out.fetch_add(1, Relaxed);
        let j = joints[k.lane];
        let part = core.parts().of_joint[j];
        send_out(
            outs,
            counters,
            OutEvent::Key {
                stream: s.id.clone(),
                part: s.part_names[part].clone(),
                joint: s.joint_names[j].clone(),
                source_time: k.frame as f64 * ft,
            },
        );
    }
    let delay = s.pcfg.output_delay_s.unwrap_or(0.0);
    let grid_fps = s.pcfg.grid_fps;
    for (frame, values) in t.limited {
        let values: Arc<[f64]> = Arc::from(values);
        let changed = s.last_limited.as_ref().is_none_or(|p| **p != *values);
        s.last_limited = Some(values.clone());
        let live = arrived.and(s.t0);
        let at = |secs: f64| live.map(|t0| t0 + Duration::from_secs_f64(secs.max(0.0) + delay));
        let src = frame as f64 * ft;
        let grid_t = ((src * grid_fps + 1e-9).floor() / grid_fps).min(src);
        send_out(
            outs,
            counters,
            OutEvent::Limited {
                stream: s.id.clone(),
                frame,
                values,
                changed,
                skeleton: s.skeleton.clone(),
                arrived,
                due: at(src),
                due_grid: at(grid_t),
            },
        );
    }
}

/// How long before a due send the VMC sender stops sleeping and spins: a sleeping (virtual)
/// CPU can take longer than that to wake.
const SPIN_AHEAD: Duration = Duration::from_micros(150);

/// Spinning is rationed to this share of one core (refilled with wall time, at most
/// `SPIN_BURST` banked); past it the sender sleeps to the deadline itself. Every-frame output
/// of 100 streams would otherwise spin most of the time.
const SPIN_SHARE: f64 = 0.1;
const SPIN_BURST: Duration = Duration::from_millis(20);

struct SpinBudget {
    left: Duration,
    last: Instant,
}

impl SpinBudget {
    fn new() -> SpinBudget {
        SpinBudget {
            left: SPIN_BURST,
            last: Instant::now(),
        }
    }

    /// Whether a spin of `d` is allowed now (and if so, it is spent).
    fn take(&mut self, now: Instant, d: Duration) -> bool {
        self.left = (self.left + (now - self.last).mul_f64(SPIN_SHARE)).min(SPIN_BURST);
        self.last = now;
        if self.left >= d {
            self.left -= d;
            true
        } else {
            false
        }
    }

    fn can(&self) -> bool {
        self.left >= SPIN_AHEAD
    }
}

/// One send waiting for its time.
struct Due {
    at: Instant,
    seq: u64,
    ev: OutEvent,
}

impl PartialEq for Due {
    fn eq(&self, o: &Self) -> bool {
        (self.at, self.seq) == (o.at, o.seq)
    }
}
impl Eq for Due {}
impl PartialOrd for Due {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Due {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // Earliest first out of a max-heap.
        (o.at, o.seq).cmp(&(self.at, self.seq))
    }
}

/// The VMC output's own thread. Poses are released at their due time (decided a little ahead
/// by the pipeline) from a heap ordered by due time, so streams interleave correctly. It
/// keeps time itself rather than on tokio's timer, which ticks in whole milliseconds: it
/// sleeps in the channel's `recv_deadline` (a futex wait to the nanosecond) with the
/// thread's timer slack cut from the default 50 µs, and sends on a blocking socket, each
/// datagram straight from the encoder's buffer.
fn vmc_sender(
    rx: crossbeam_channel::Receiver<OutEvent>,
    sock: std::net::UdpSocket,
    target: SocketAddr,
    bundle_bytes: usize,
    mode: SendMode,
    counters: Arc<Counters>,
) {
    use crossbeam_channel::RecvTimeoutError;
    set_timer_slack_ns(1_000);
    raise_priority();
    let mut w = VmcWriter {
        enc: vmc::Encoder::default(),
        start: Instant::now(),
        skeleton: None,
        names: Vec::new(),
        pos: Vec::new(),
        rot: Vec::new(),
    };
    let mut heap = std::collections::BinaryHeap::<Due>::new();
    let mut seq = 0u64;
    let mut open = true;
    let mut spin = SpinBudget::new();
    while open || !heap.is_empty() {
        // Sleep to SPIN_AHEAD before the next due send, then spin the rest (while the
        // budget lasts).
        if let Some(at) = heap.peek().map(|d| d.at) {
            let now = Instant::now();
            if open && at > now && at - now <= SPIN_AHEAD && spin.take(now, at - now) {
                while Instant::now() < at {
                    std::hint::spin_loop();
                }
            }
        }
        let now = Instant::now();
        while heap.peek().is_some_and(|d| d.at <= now || !open) {
            let d = heap.pop().expect("peeked");
            w.send(d, &sock, target, bundle_bytes, &counters);
        }
        if !open {
            continue;
        }
        let got = match heap.peek() {
            Some(d) if spin.can() => rx.recv_deadline(d.at.checked_sub(SPIN_AHEAD).unwrap_or(d.at)),
            Some(d) => rx.recv_deadline(d.at),
            None => rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
        };
        let ev = match got {
            Ok(ev) => ev,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => {
                open = false;
                continue;
            }
        };
        let at = match &ev {
            OutEvent::Limited {
                changed,
                due,
                due_grid,
                ..
            } => {
                // (In change mode `send_out` queues changed poses only.)
                debug_assert!(mode != SendMode::Change || *changed);
                let d = if mode == SendMode::Change {
                    *due_grid
                } else {
                    *due
                };
                d.unwrap_or_else(Instant::now)
            }
            OutEvent::Passthrough(_) => Instant::now(),
            _ => continue,
        };
        seq += 1;
        heap.push(Due { at, seq, ev });
    }
}

/// Asks for this thread to run first when it wakes: on a busy machine a due send otherwise
/// waits behind the input workers for a scheduler slice (milliseconds). Linux: nice −10 for
/// this thread (allowed to root or with CAP_SYS_NICE; otherwise it stays at the default and
/// says so once at debug level). The thread sleeps between sends and does bounded work.
fn raise_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take plain integers and affect only this thread.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, tid, -10) != 0 {
            tracing::debug!("VMC sender thread keeps the default priority (no CAP_SYS_NICE)");
        }
    }
}

/// Asks Linux to wake this thread's timed sleeps within `ns` of their deadline (the default
/// slack is 50 µs). Elsewhere a no-op.
fn set_timer_slack_ns(ns: u64) {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and only affects this thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = ns;
}

struct VmcWriter {
    enc: vmc::Encoder,
    start: Instant,
    /// The skeleton `names` was filled from (so names are copied once per stream, not per
    /// frame).
    skeleton: Option<Arc<Skeleton>>,
    names: Vec<String>,
    pos: Vec<Vec3>,
    rot: Vec<Quat>,
}

impl VmcWriter {
    fn send(
        &mut self,
        d: Due,
        sock: &std::net::UdpSocket,
        target: SocketAddr,
        bundle_bytes: usize,
        counters: &Counters,
    ) {
        let t = Instant::now();
        let send = |x: &[u8]| match sock.send_to(x, target) {
            Ok(_) => counters.datagrams_sent.fetch_add(1, Relaxed),
            Err(_) => counters.output_errors.fetch_add(1, Relaxed),
        };
        match d.ev {
            OutEvent::Limited {
                values,
                skeleton,
                arrived,
                ..
            } => {
                let pose = skeleton.pose(&values);
                if !self
                    .skeleton
                    .as_ref()
                    .is_some_and(|s| Arc::ptr_eq(s, &skeleton))
                {
                    self.names.clear();
                    self.names
                        .extend(skeleton.joints.iter().map(|j| j.name.clone()));
                    self.skeleton = Some(skeleton);
                }
                self.pos.clear();
                self.rot.clear();
                self.pos
                    .extend(pose.translations.iter().map(|t| t.as_vec3()));
                self.rot.extend(pose.rotations.iter().map(|q| q.as_quat()));
                let t = self.start.elapsed().as_secs_f32();
                self.enc.encode(
                    &self.names,
                    &self.pos,
                    &self.rot,
                    t,
                    bundle_bytes,
                    &mut |x| {
                        send(x);
                    },
                );
                if let Some(a) = arrived {
                    // koma's own share: from when the pose could go (arrived and due) to sent.
                    let done = Instant::now();
                    counters.record_latency(done.saturating_duration_since(a.max(d.at)));
                    let off = if done > d.at {
                        done - d.at
                    } else {
                        d.at - done
                    };
                    counters.record_jitter(off);
                }
            }
            OutEvent::Passthrough(b) => {
                send(&b);
            }
            _ => {}
        }
        counters
            .vmc_out_ns
            .fetch_add(t.elapsed().as_nanos() as u64, Relaxed);
    }
}

async fn events_output(
    mut rx: mpsc::Receiver<OutEvent>,
    sock: UdpSocket,
    target: SocketAddr,
    counters: Arc<Counters>,
) {
    use rosc::{OscMessage, OscPacket, OscType};
    let mut buf = Vec::new();
    while let Some(ev) = rx.recv().await {
        let p = match ev {
            OutEvent::Drawing {
                stream,
                part,
                kind,
                grid_frame,
                source_time,
            } => OscMessage {
                addr: native::DRAWING.into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(part.to_string()),
                    OscType::String(kind_name(kind).into()),
                    OscType::Int(grid_frame as i32),
                    OscType::Double(source_time),
                ],
            },
            OutEvent::Key {
                stream,
                part,
                joint,
                source_time,
            } => OscMessage {
                addr: native::KEY.into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(part.to_string()),
                    OscType::String(joint.to_string()),
                    OscType::Double(source_time),
                ],
            },
            OutEvent::StreamEnd { stream, reason } => OscMessage {
                addr: "/koma/stream/end".into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(reason.into()),
                ],
            },
            _ => continue,
        };
        osc::encode_rosc(&OscPacket::Message(p), &mut buf);
        match sock.send_to(&buf, target).await {
            Ok(_) => counters.datagrams_sent.fetch_add(1, Relaxed),
            Err(_) => counters.output_errors.fetch_add(1, Relaxed),
        };
    }
}

fn kind_name(k: DrawingKind) -> &'static str {
    match k {
        DrawingKind::First => "first",
        DrawingKind::Key => "key",
        DrawingKind::Inbetween => "inbetween",
        DrawingKind::Last => "last",
    }
}

#[derive(Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum JsonEvent<'a> {
    StreamStart {
        stream: &'a str,
        joints: usize,
        fps: f64,
    },
    StreamEnd {
        stream: &'a str,
        reason: &'a str,
    },
    Drawing {
        stream: &'a str,
        part: &'a str,
        kind: DrawingKind,
        grid_frame: u64,
        source_time: f64,
    },
    Key {
        stream: &'a str,
        part: &'a str,
        joint: &'a str,
        source_time: f64,
    },
}

async fn jsonl_output(mut rx: mpsc::Receiver<OutEvent>, path: String, counters: Arc<Counters>) {
    use tokio::io::AsyncWriteExt;
    let mut w: Box<dyn tokio::io::AsyncWrite + Unpin + Send> = if path == "-" {
        Box::new(tokio::io::stdout())
    } else {
        match tokio::fs::File::create(&path).await {
            Ok(f) => Box::new(f),
            Err(e) => {
                tracing::error!(path, error = %e, "cannot open the JSON-lines output");
                counters.output_errors.fetch_add(1, Relaxed);
                while rx.recv().await.is_some() {}
                return;
            }
        }
    };
    let mut line = Vec::new();
    while let Some(ev) = rx.recv().await {
        let j = match &ev {
            OutEvent::StreamStart {
                stream,
                skeleton,
                frame_time,
            } => JsonEvent::StreamStart {
                stream,
                joints: skeleton.joints.len(),
                fps: 1.0 / frame_time,
            },
            OutEvent::StreamEnd { stream, reason } => JsonEvent::StreamEnd { stream, reason },
            OutEvent::Drawing {
                stream,
                part,
                kind,
                grid_frame,
                source_time,
            } => JsonEvent::Drawing {
                stream,
                part,
                kind: *kind,
                grid_frame: *grid_frame,
                source_time: *source_time,
            },
            OutEvent::Key {
                stream,
                part,
                joint,
                source_time,
            } => JsonEvent::Key {
                stream,
                part,
                joint,
                source_time: *source_time,
            },
            _ => continue,
        };
        line.clear();
        if serde_json::to_writer(&mut line, &j).is_ok() {
            line.push(b'\n');
            if w.write_all(&line).await.is_err() {
                counters.output_errors.fetch_add(1, Relaxed);
            }
        }
        if rx.is_empty() {
            let _ = w.flush().await;
        }
    }
    let _ = w.flush().await;
}

/// One BVH file being recorded. The header carries a fixed-width frame count patched in
/// place as frames land, and frames are written whole lines at a time, so the file is a
/// valid BVH of every frame written even if koma is killed (at worst the count trails the
/// lines, which BVH readers — koma's too — accept).
struct Recording {
    path: PathBuf,
    /// For a skeleton with quaternion joints: it, and the one written (those joints as
    /// Euler angles), and a converted frame.
    to_euler: Option<(Skeleton, Skeleton, Vec<f64>)>,
    file: Option<std::fs::File>,
    count_at: u64,
    frames: usize,
    buf: Vec<u8>,
    line: String,
    /// File length and frame count after the last successful flush.
    committed_len: u64,
    committed_frames: usize,
    /// Tests: pretend the disk fills up at this file length.
    disk_limit: Option<u64>,
}

const COUNT_WIDTH: usize = 12;

impl Recording {
    fn create(path: PathBuf, sk: &Skeleton, frame_time: f64) -> std::io::Result<Recording> {
        use std::io::Write;
        let to_euler = sk
            .has_quat()
            .then(|| (sk.clone(), sk.bvh_layout(), Vec::new()));
        let mut head = Vec::new();
        let written = to_euler.as_ref().map_or(sk, |(_, bvh, _)| bvh);
        crate::bvh::write_header(&mut head, written, 0, frame_time)?;
        let text = String::from_utf8_lossy(&head).to_string();
        let at = text
            .find("Frames: ")
            .map(|i| i + "Frames: ".len())
            .unwrap_or(0);
        let fixed = format!(
            "{}{:<w$}{}",
            &text[..at],
            0,
            &text[text[at..].find('\n').map_or(text.len(), |i| at + i)..],
            w = COUNT_WIDTH
        );
        let mut f = std::fs::File::create(&path)?;
        f.write_all(fixed.as_bytes())?;
        Ok(Recording {
            path,
            to_euler,
            file: Some(f),
            count_at: at as u64,
            frames: 0,
            buf: Vec::new(),
            line: String::new(),
            committed_len: fixed.len() as u64,
            committed_frames: 0,
            disk_limit: None,
        })
    }

    fn push(&mut self, values: &[f64], counters: &Counters) {
        let values = match &mut self.to_euler {
            Some((sk, bvh, converted)) => {
                sk.bvh_values(bvh, values, converted);
                &converted[..]
            }
            None => values,
        };
        crate::bvh::format_frame(
            &mut self.line,
            values,
            crate::bvh::WriteOptions { decimals: Some(6) },
        );
        self.buf.extend_from_slice(self.line.as_bytes());
        self.frames += 1;
        if self.buf.len() > 64 * 1024 {
            self.flush(counters);
        }
    }

    fn flush(&mut self, counters: &Counters) {
        use std::io::{Seek, SeekFrom, Write};
        let Some(f) = self.file.as_mut() else {
            self.buf.clear();
            return;
        };
        let limit = self.disk_limit;
        let (buf, committed_len, count_at, frames) =
            (&self.buf, self.committed_len, self.count_at, self.frames);
        let r = (|| -> std::io::Result<()> {
            if let Some(limit) = limit {
                if committed_len + buf.len() as u64 > limit {
                    let room = limit.saturating_sub(committed_len) as usize;
                    f.write_all(&buf[..room.min(buf.len())])?;
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::StorageFull,
                        "No space left on device (simulated)",
                    ));
                }
            }
            f.write_all(buf)?;
            f.seek(SeekFrom::Start(count_at))?;
            f.write_all(format!("{:<w$}", frames, w = COUNT_WIDTH).as_bytes())?;
            f.seek(SeekFrom::End(0))?;
            Ok(())
        })();
        match r {
            Ok(()) => {
                self.committed_len += self.buf.len() as u64;
                self.committed_frames = self.frames;
            }
            Err(e) => {
                // A full disk or a lost device: cut the file back to the last whole frame,
                // set the count to the frames on disk, and stop writing this file.
                counters.recorder_errors.fetch_add(1, Relaxed);
                tracing::error!(path = %self.path.display(), error = %e, frames = self.committed_frames, "recording stopped");
                let _ = f.set_len(self.committed_len);
                let _ = f.seek(SeekFrom::Start(self.count_at));
                let _ = f.write_all(
                    format!("{:<w$}", self.committed_frames, w = COUNT_WIDTH).as_bytes(),
                );
                let _ = f.sync_all();
                self.file = None;
                self.frames = self.committed_frames;
            }
        }
        self.buf.clear();
    }

    fn finish(mut self, counters: &Counters) {
        self.flush(counters);
        if let Some(f) = self.file.take() {
            let _ = f.sync_all();
        }
        tracing::info!(path = %self.path.display(), frames = self.frames, "recording finished");
    }
}

fn close_pair(a: Option<Recording>, b: Option<Recording>, counters: &Counters) {
    for r in [a, b].into_iter().flatten() {
        r.finish(counters);
    }
}

fn sanitize(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn recorder(rx: crossbeam_channel::Receiver<OutEvent>, dir: PathBuf, counters: Arc<Counters>) {
    let _ = std::fs::create_dir_all(&dir);
    let mut files: HashMap<Arc<str>, (Option<Recording>, Option<Recording>)> = HashMap::new();
    let mut takes: HashMap<Arc<str>, usize> = HashMap::new();
    for ev in rx.iter() {
        match ev {
            OutEvent::StreamStart {
                stream,
                skeleton,
                frame_time,
            } => {
                if let Some((a, b)) = files.remove(&stream) {
                    close_pair(a, b, &counters);
                }
                let n = takes.entry(stream.clone()).or_insert(0);
                *n += 1;
                let base = format!("{}-{}", sanitize(&stream), n);
                let open = |suffix: &str| match Recording::create(
                    dir.join(format!("{base}.{suffix}.bvh")),
                    &skeleton,
                    frame_time,
                ) {
                    Ok(r) => Some(r),
                    Err(e) => {
                        counters.recorder_errors.fetch_add(1, Relaxed);
                        tracing::error!(dir = %dir.display(), error = %e, "cannot create a recording");
                        None
                    }
                };
                files.insert(stream, (open("raw"), open("limited")));
            }
            OutEvent::Raw { stream, values } => {
                if let Some((Some(r), _)) = files.get_mut(&stream) {
                    r.push(&values, &counters);
                }
            }
            OutEvent::Limited { stream, values, .. } => {
                if let Some((_, Some(r))) = files.get_mut(&stream) {
                    r.push(&values, &counters);
                }
            }
            OutEvent::StreamEnd { stream, .. } => {
                if let Some((a, b)) = files.remove(&stream) {
                    close_pair(a, b, &counters);
                }
            }
            _ => {}
        }
    }
    for (_, (a, b)) in files {
        close_pair(a, b, &counters);
    }
}

/// Parses one control message into a command (or a status request).
pub fn parse_control(m: &Message) -> Result<Option<ControlCmd>, String> {
    let mut args = Vec::new();
    if !m.args_into(&mut args) {
        return Err("malformed arguments".into());
    }
    use osc::Arg;
    fn stream_and<'x>(args: &[osc::Arg<'x>]) -> (Option<String>, Vec<osc::Arg<'x>>) {
        match args.first() {
            Some(Arg::Str(s)) if args.len() >= 2 => (Some(s.to_string()), args[1..].to_vec()),
            _ => (None, args.to_vec()),
        }
    }
    let span = |a: &Arg| -> Result<Span, String> {
        match a {
            Arg::Int(i) if *i > 0 => Ok(Span::Frames(*i as usize)),
            Arg::Str(s) => s.parse::<Span>(),
            _ => Err("expected frames (int) or a duration (\"200ms\")".into()),
        }
    };
    match m.addr {
        "/koma/status" => Ok(None),
        "/koma/set/exposure" => {
            let (stream, rest) = stream_and(&args);
            let on = match rest.first() {
                Some(Arg::Int(i)) if (1..=8).contains(i) => *i as u32,
                Some(Arg::Float(f)) if (1.0..=8.0).contains(f) && f.fract() == 0.0 => *f as u32,
                _ => return Err("exposure: expected an int from 1 to 8".into()),
            };
            let part = match rest.get(1) {
                Some(Arg::Str(p)) => Some(p.to_string()),
                None => None,
                _ => return Err("exposure: the part must be a string".into()),
            };
            Ok(Some(ControlCmd::Exposure { stream, part, on }))
        }
        "/koma/set/ease" => {
            let (stream, rest) = stream_and(&args);
            match rest.first() {
                Some(Arg::Float(f)) if (0.0..=1.0).contains(f) => Ok(Some(ControlCmd::Ease {
                    stream,
                    weight: *f as f64,
                })),
                Some(Arg::Double(f)) if (0.0..=1.0).contains(f) => {
                    Ok(Some(ControlCmd::Ease { stream, weight: *f }))
                }
                _ => Err("ease: expected a float from 0 to 1".into()),
            }
        }
        "/koma/set/window" | "/koma/set/lookahead" => {
            let (stream, rest) = stream_and(&args);
            let s = span(rest.first().ok_or("expected a value")?)?;
            if matches!(s, Span::Millis(ms) if ms <= 0.0) {
                return Err("must be positive".into());
            }
            Ok(Some(if m.addr.ends_with("window") {
                ControlCmd::Window { stream, span: s }
            } else {
                ControlCmd::Lookahead { stream, span: s }
            }))
        }
        "/koma/set/rule" => {
            let (stream, rest) = stream_and(&args);
            let rule = match rest.first() {
                Some(Arg::Str("koma")) => crate::core::detect::Rule::Koma,
                Some(Arg::Str("paper")) => crate::core::detect::Rule::Paper,
                _ => return Err("rule: expected \"koma\" or \"paper\"".into()),
            };
            Ok(Some(ControlCmd::Rule { stream, rule }))
        }
        _ => Err("unknown control address".into()),
    }
}

async fn control_task(
    sock: UdpSocket,
    tx: broadcast::Sender<ControlCmd>,
    counters: Arc<Counters>,
    shutdown: CancellationToken,
) {
    let mut buf = vec![0u8; osc::MAX_DATAGRAM];
    let mut reply = Vec::new();
    loop {
        let (n, from) = tokio::select! {
            _ = shutdown.cancelled() => break,
            r = sock.recv_from(&mut buf) => match r { Ok(x) => x, Err(_) => continue },
        };
        struct V(Vec<Result<Option<ControlCmd>, (String, String)>>);
        impl<'a> Visitor<'a> for V {
            fn message(&mut self, m: Message<'a>) {
                self.0
                    .push(parse_control(&m).map_err(|e| (m.addr.to_string(), e)));
            }
            fn malformed(&mut self, why: &'static str) {
                self.0.push(Err(("?".into(), why.into())));
            }
        }
        let mut v = V(Vec::new());
        walk(&buf[..n], &mut v);
        for r in v.0 {
            match r {
                Ok(Some(cmd)) => {
                    counters.control_applied.fetch_add(1, Relaxed);
                    tracing::info!(?cmd, from = %from, "control");
                    let _ = tx.send(cmd);
                }
                Ok(None) => {
                    // Status replies go only to loopback senders: never to an address learnt
                    // from the network beyond this machine.
                    if !from.ip().is_loopback() {
                        counters.control_rejected.fetch_add(1, Relaxed);
                        continue;
                    }
                    let mut args = Vec::new();
                    for (k, v) in counters.snapshot() {
                        args.push(rosc::OscType::String(k.into()));
                        args.push(rosc::OscType::Long(v as i64));
                    }
                    osc::encode_rosc(
                        &rosc::OscPacket::Message(rosc::OscMessage {
                            addr: "/koma/status/reply".into(),
                            args,
                        }),
                        &mut reply,
                    );
                    let _ = sock.send_to(&reply, from).await;
                }
                Err((addr, e)) => {
                    counters.control_rejected.fetch_add(1, Relaxed);
                    tracing::warn!(address = %addr, from = %from, error = %e, "control message rejected");
                }
            }
        }
    }
}

#[cfg(test)]
mod recording_tests {
    use super::*;

    fn cmu() -> crate::bvh::Motion {
        crate::bvh::read_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/cmu_131_01.bvh"
        ))
        .unwrap()
    }

    #[test]
    fn a_full_disk_leaves_a_valid_file_of_the_frames_written() {
        let dir = tempfile::tempdir().unwrap();
        let m = cmu();
        let path = dir.path().join("full.bvh");
        let mut r = Recording::create(path.clone(), &m.skeleton, m.frame_time).unwrap();
        r.disk_limit = Some(200_000);
        let counters = Counters::default();
        for f in 0..m.frames() {
            r.push(m.frame(f), &counters);
        }
        r.finish(&counters);
        assert_eq!(counters.recorder_errors.load(Relaxed), 1);
        let back = crate::bvh::read_file(&path).unwrap();
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        assert!(
            back.frames() > 100 && back.frames() < m.frames(),
            "{}",
            back.frames()
        );
        assert!(std::fs::metadata(&path).unwrap().len() <= 200_000);
        for f in 0..back.frames() {
            for (a, b) in back.frame(f).iter().zip(m.frame(f)) {
                assert!((a - b).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn an_unfinished_recording_is_still_valid() {
        // As after a kill: frames flushed so far are on disk and the count matches them.
        let dir = tempfile::tempdir().unwrap();
        let m = cmu();
        let path = dir.path().join("killed.bvh");
        let mut r = Recording::create(path.clone(), &m.skeleton, m.frame_time).unwrap();
        let counters = Counters::default();
        for f in 0..300 {
            r.push(m.frame(f), &counters);
        }
        std::mem::forget(r);
        let back = crate::bvh::read_file(&path).unwrap();
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        assert!(back.frames() > 0 && back.frames() <= 300);
    }
}

#[cfg(test)]
mod spin_tests {
    use super::*;

    /// The VMC sender spins at most `SPIN_SHARE` of the wall time, with `SPIN_BURST` banked.
    #[test]
    fn spinning_is_rationed() {
        let mut b = SpinBudget::new();
        let t0 = b.last;
        let us = Duration::from_micros;
        // The banked burst: 20 ms of spins at once, then no more.
        let mut spent = Duration::ZERO;
        while b.take(t0, us(150)) {
            spent += us(150);
        }
        assert!(spent <= SPIN_BURST && spent > SPIN_BURST - us(150));
        assert!(!b.can());
        // One second later: a tenth of it is spendable, never more than the burst.
        let t1 = t0 + Duration::from_secs(1);
        assert!(b.take(t1, SPIN_BURST));
        assert!(!b.take(t1, us(1)));
        let t2 = t1 + Duration::from_millis(1);
        assert!(b.take(t2, us(99)));
        assert!(!b.take(t2, us(2)));
    }
}
