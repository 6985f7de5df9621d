//! One task per input socket (an input's workers each have one): datagrams in, a
//! `recvmmsg` batch at a time (checks by sender and size, decoding of VMC or koma's own
//! messages, per-datagram limits), the streams it owns outright (no locks on the hot path;
//! only a new or ending stream touches the input's shared admission count), idle expiry,
//! and live control applied to its streams. Beside it: `admission` (which sender may hold
//! a stream slot), `session` (one stream's lifecycle), `koma` (koma's own messages),
//! `churn` (how often a koma stream may change its skeleton) and [`workers`] (the socket
//! group).

pub(super) mod admission;
mod churn;
pub mod session;
pub mod workers;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::net::UdpSocket;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::core::pipeline::PipelineConfig;
use crate::core::skeleton::POSITION_QUAT;
use crate::daemon::bus::{Bus, OutEvent};
use crate::daemon::config::{Input, InputKind};
use crate::daemon::input::admission::{Admission, Admit, Gate};
use crate::daemon::input::churn::SkeletonChanges;
use crate::daemon::input::session::*;
use crate::daemon::net::BatchReceiver;
use crate::protocol::control::ControlCmd;
use crate::protocol::vmc::{Assembled, Assembler, Handled};

pub(crate) struct InputTask {
    pub(crate) input: Input,
    pub(crate) limits: crate::daemon::config::Limits,
    pub(crate) pcfg: PipelineConfig,
    pub(crate) bus: Bus,
    /// By id. A VMC stream's key is the same allocation as its entry in [`InputTask::vmc_ids`]
    /// (its address as text), so finding a datagram's stream reads one cold line for the
    /// key's text, not two.
    pub(crate) streams: HashMap<Arc<str>, Stream>,
    /// This worker's side of the input's stream admission (the count its workers share).
    pub(crate) admission: Gate,
    /// This task's index among the input's workers.
    pub(crate) worker: usize,
    /// Which limits have been logged (each is logged once, counted always): 4 is the wrong
    /// protocol's warning, 5 this daemon's own output come back.
    pub(crate) limit_logged: [bool; 6],
    /// The addresses this daemon's outputs send from: what arrives from one of them is its
    /// own output aimed back at it (a self-loop), dropped and counted.
    pub(crate) own_outputs: Arc<[SocketAddr]>,
    /// koma streams ended lately, by id: their skeleton-change budgets, so that an end and a
    /// new skeleton counts as a change (bounded; see `koma::ENDED_BUDGETS`).
    pub(crate) ended_budgets: HashMap<Arc<str>, SkeletonChanges>,
    /// What a VMC datagram hands on after its walk (kept to reuse its buffer).
    pub(crate) vmc_pending: Vec<VmcPending>,
    /// Frame-value buffers handed back once a frame went through, reused by the next.
    pub(crate) spare_values: Vec<Vec<f64>>,
    /// VMC senders by address: their stream ids (see [`InputTask::vmc_id`]) and where their
    /// next datagram's handling reads and writes (see [`InputTask::prefetch_stream`]).
    pub(crate) vmc_ids: HashMap<SocketAddr, VmcSender>,
    /// A stream ended since the allocator last gave freed memory back.
    pub(crate) trim_due: bool,
    /// What the kernel has dropped at this worker's socket, counted as it grows.
    pub(crate) kernel_drops: crate::daemon::input::workers::KernelDrops,
    /// The input's `bones`, shared by its VMC streams.
    pub(crate) bones: Arc<std::collections::BTreeMap<String, String>>,
}

/// A VMC sender's stream id and the notes of what its next datagram touches.
pub(crate) struct VmcSender {
    id: Arc<str>,
    hints: crate::core::Hints,
}

impl VmcSender {
    /// Lines the notes ask into cache.
    pub(crate) fn noted_lines(&self) -> usize {
        self.hints.runs().map(|(_, n)| n).sum()
    }
}

/// Notes, for [`InputTask::prefetch_stream`], what `stream`'s next datagram will touch (just
/// after its last, while the stream is in cache): the stream itself, the text of its key `id`
/// (hashed and compared to find it), its assembler and core.
fn note_stream(h: &mut crate::core::Hints, stream: &Stream, id: &str) {
    h.clear();
    h.note_value(stream);
    h.note(id.as_bytes());
    if let SenderState::Vmc { asm, .. } = &stream.sender {
        asm.hints(h);
    }
    if let Some(core) = &stream.core {
        core.hints(h);
    }
}

impl InputTask {
    /// Worker `worker` of `input`, its streams' pipeline `pcfg`, sending on `bus`, sharing
    /// the input's `admission` count; no streams yet.
    pub(crate) fn new(
        input: Input,
        limits: crate::daemon::config::Limits,
        pcfg: PipelineConfig,
        bus: Bus,
        admission: Arc<Admission>,
        worker: usize,
    ) -> InputTask {
        let admission = Gate::new(admission, worker, input.bind, &limits);
        InputTask {
            bones: Arc::new(input.bones.clone()),
            input,
            limits,
            pcfg,
            bus,
            streams: HashMap::new(),
            admission,
            worker,
            limit_logged: [false; 6],
            own_outputs: Arc::new([]),
            ended_budgets: HashMap::new(),
            vmc_pending: Vec::new(),
            spare_values: Vec::new(),
            vmc_ids: HashMap::new(),
            trim_due: false,
            kernel_drops: Default::default(),
        }
    }

    pub(crate) async fn run(
        mut self,
        sock: UdpSocket,
        mut ctl: broadcast::Receiver<ControlCmd>,
        shutdown: CancellationToken,
    ) {
        let mut rx = match BatchReceiver::new(&sock) {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(input = %self.input.bind, error = %e, "input socket refused batched receive");
                return;
            }
        };
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        let mut deadlines = tokio::time::interval(session::DEADLINE_TICK);
        deadlines.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last_report = Instant::now();
        let mut last_trim = Instant::now();
        let mut control_closed = false;
        loop {
            // Whether this wake-up took its whole ration of batches (more are queued).
            let mut rationed = false;
            tokio::select! {
                _ = shutdown.cancelled() => break,
                r = sock.readable() => {
                    if r.is_err() {
                        break;
                    }
                    // Drain what is queued, a batch (`recvmmsg`) at a time; a bounded number
                    // of batches per wake-up so control and expiry are not starved.
                    rationed = true;
                    for _ in 0..MAX_BATCHES_PER_WAKE {
                        match rx.recv(&sock) {
                            Ok(0) => {
                                rationed = false;
                                break;
                            }
                            Ok(_) => {
                                let now = Instant::now();
                                self.batch(rx.datagrams(), now);
                                // The batch's handling, timed once for all its datagrams.
                                self.bus.local.input_ns.add(now.elapsed().as_nanos() as u64);
                            }
                            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                                rationed = false;
                                break;
                            }
                            Err(e) => {
                                self.bus.counters.malformed.fetch_add(1, Relaxed);
                                tracing::trace!(error = %e, "receive error");
                                rationed = false;
                                break;
                            }
                        }
                    }
                },
                // With no control task the channel is closed: stop polling it (a closed
                // broadcast receiver is always ready and would spin this loop).
                c = ctl.recv(), if !control_closed => match c {
                    Ok(c) => self.control(c),
                    Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => control_closed = true,
                },
                _ = deadlines.tick() => self.decide_due(Instant::now()),
                _ = tick.tick() => {
                    self.kernel_drops.count(&sock, &self.bus.counters, &self.input, self.worker);
                    self.expire(Instant::now());
                    self.share_admission(Instant::now());
                    if self.trim_due && last_trim.elapsed() >= Duration::from_secs(1) {
                        self.trim_due = false;
                        last_trim = Instant::now();
                        release_freed_memory();
                    }
                    if last_report.elapsed() >= Duration::from_secs(5) {
                        last_report = Instant::now();
                        for s in self.streams.values() {
                            tracing::info!(stream = %s.id, frames_in = s.frames_in, drawings_out = s.drawings, malformed = s.malformed, "stream counters");
                        }
                    }
                }
            }
            // What this wake-up counted (its receive batches, a tick or a control command),
            // shared once.
            self.bus.flush();
            if rationed {
                // The socket is still readable, so the next `select!` would be ready at once
                // and this task would not give its thread back for tokio's whole cooperative
                // budget (128 wake-ups, tens of thousands of datagrams): under a flood the
                // other tasks on this thread (control, the previs page, events outputs)
                // would wait half a second.
                tokio::task::yield_now().await;
            }
        }
        let ids: Vec<Arc<str>> = self.streams.keys().cloned().collect();
        for id in ids {
            self.end_stream(&id, "shutdown");
        }
        self.bus.flush();
    }

    /// One receive batch, in arrival order.
    pub(crate) fn batch<'d>(
        &mut self,
        datagrams: impl Iterator<Item = (&'d [u8], SocketAddr)>,
        now: Instant,
    ) {
        // The next datagram's stream state is asked into cache while this one is handled:
        // with a thousand streams none is in cache when its frame comes, and a frame's
        // handling (several µs) is time enough for the memory to answer, where the decode of
        // the stream's own datagram (~1 µs, and the first thing to touch the assembler) is not.
        let mut datagrams = datagrams.peekable();
        if let Some(&(_, from)) = datagrams.peek() {
            self.prefetch_stream(from);
        }
        while let Some((d, from)) = datagrams.next() {
            if let Some(&(_, next)) = datagrams.peek() {
                self.prefetch_stream(next);
            }
            self.datagram(d, from, now);
        }
    }

    /// Asks into cache what handling a datagram from `from` touches: its VMC stream, its
    /// id's text, its assembler and core, as noted after the sender's last datagram
    /// ([`note_stream`]). A hint: nothing is created, looked up for good or changed.
    fn prefetch_stream(&self, from: SocketAddr) {
        if self.input.kind != InputKind::Vmc {
            return;
        }
        if let Some(v) = self.vmc_ids.get(&from) {
            v.hints.prefetch();
        }
    }

    pub(crate) fn datagram(&mut self, bytes: impl AsRef<[u8]>, from: SocketAddr, now: Instant) {
        let bytes = bytes.as_ref();
        self.bus.local.datagrams.add(1);
        self.bus.local.bytes.add(bytes.len() as u64);
        if !self.input.allow.is_empty() && !self.input.allow.contains(&from.ip()) {
            self.bus.counters.denied_senders.fetch_add(1, Relaxed);
            return;
        }
        if self.own_outputs.contains(&from) {
            self.bus.counters.own_output_dropped.fetch_add(1, Relaxed);
            self.log_once(
                5,
                "datagrams from this daemon's own output arrive on this input (an output aimed at it) and are dropped (logged once; counted in own_output_dropped)",
            );
            return;
        }
        if bytes.is_empty() {
            self.bus.counters.malformed.fetch_add(1, Relaxed);
            return;
        }
        if bytes.len() > self.limits.max_datagram {
            self.bus.counters.oversize_datagrams.fetch_add(1, Relaxed);
            self.log_once(
                1,
                "datagram larger than limits.max_datagram dropped (logged once)",
            );
            return;
        }
        match self.input.kind {
            InputKind::Vmc => self.vmc_datagram(bytes, from, now),
            InputKind::KomaOsc => self.koma_datagram(bytes, from, now),
        }
    }

    fn log_once(&mut self, which: usize, what: &'static str) {
        if !self.limit_logged[which] {
            self.limit_logged[which] = true;
            tracing::warn!(input = %self.input.bind, "{what}");
        }
    }

    /// Whether a datagram for stream `key` from `from` may have a slot ([`Gate::admit`]);
    /// a stream of this worker's evicted for it is ended here.
    fn admit(&mut self, key: &str, from: SocketAddr, now: Instant) -> bool {
        match self
            .admission
            .admit(&self.streams, key, from, now, &self.bus.counters)
        {
            Admit::Yes => true,
            Admit::No => false,
            Admit::Evict(victim) => {
                self.end_stream(&victim, "evicted");
                true
            }
        }
    }

    /// A VMC sender's stream id: its address as text (formatted once per address; the
    /// cache is bounded and emptied when full, so a flood of addresses only costs their
    /// formatting again).
    fn vmc_id(&mut self, from: SocketAddr) -> Arc<str> {
        if let Some(v) = self.vmc_ids.get(&from) {
            return v.id.clone();
        }
        let id: Arc<str> = Arc::from(from.to_string());
        if self.vmc_ids.len() >= 2 * self.limits.max_streams.max(64) {
            self.vmc_ids.clear();
        }
        let hints = Default::default();
        self.vmc_ids.insert(
            from,
            VmcSender {
                id: id.clone(),
                hints,
            },
        );
        id
    }

    fn vmc_datagram(&mut self, bytes: &[u8], from: SocketAddr, now: Instant) {
        let id = self.vmc_id(from);
        let key = &*id;
        let max_joints = self.limits.max_joints;
        if !self.streams.contains_key(key) {
            if !self.admit(key, from, now) {
                return;
            }
            let pcfg = &self.pcfg;
            let s = new_stream(
                key,
                from,
                SenderState::Vmc {
                    asm: Assembler::new(max_joints),
                    warmup: Vec::new(),
                    joints: 0,
                    last: None,
                    order: None,
                    reordered: Vec::new(),
                    hierarchy: self.input.hierarchy.clone(),
                    bones: self.bones.clone(),
                },
                pcfg.clone(),
                now,
            );
            self.insert_stream(id.clone(), s);
        }
        let stream = self.streams.get_mut(key).expect("admitted above");
        stream.last_seen = now;
        let SenderState::Vmc { asm, .. } = &mut stream.sender else {
            return;
        };
        // Frames and pass-through, in datagram order, go out once the walk is done: the
        // assembler lives in the stream they go to.
        let mut pending = std::mem::take(&mut self.vmc_pending);
        let spare = &mut self.spare_values;
        let (counters, mut malformed, mut over) = (&*self.bus.counters, 0, false);
        let mut koma_here = false;
        asm.datagram(bytes, self.limits.max_messages, &mut |e| match e {
            Assembled::Frame(a) => {
                let mut v = spare
                    .pop()
                    .unwrap_or_else(|| Vec::with_capacity(a.names.len() * POSITION_QUAT.len()));
                a.frame_values(&mut v);
                pending.push(VmcPending::Frame(a.names.len(), v, a.sender_time));
            }
            Assembled::Message { handled, message } => match handled {
                Handled::Malformed => malformed += 1,
                Handled::TooManyJoints => {
                    counters.joints_refused.fetch_add(1, Relaxed);
                }
                Handled::Unknown => {
                    counters.unknown_address.fetch_add(1, Relaxed);
                    koma_here |= message.addr.starts_with("/koma/");
                }
                Handled::Other => {
                    pending.push(VmcPending::Passthrough(Bytes::copy_from_slice(message.raw)))
                }
                Handled::Transform | Handled::Boundary => {}
            },
            Assembled::OverLimit => {
                counters.messages_over_limit.fetch_add(1, Relaxed);
                over = true;
            }
            Assembled::Malformed(_) => malformed += 1,
        });
        if malformed > 0 {
            counters.malformed.fetch_add(malformed, Relaxed);
        }
        stream.malformed += malformed;
        // Pass-through keeps its bundling: the messages of one datagram leave as one bundle
        // (a single message as itself, byte for byte), never one datagram each.
        // The stream's delay; before its rate is known (no core yet), the longest any common
        // rate runs at, so pass-through is never ahead of the bones it goes with.
        let delay = match stream.core.as_ref() {
            Some(c) => c.pipeline().output_delay_s(),
            None => self.pcfg.output_delay_s.map(|d| {
                crate::protocol::vmc::COMMON_RATES
                    .iter()
                    .map(|&fps| crate::core::pipeline::live_floor_s(1.0 / fps))
                    .fold(d, f64::max)
            }),
        };
        let due = now + Duration::from_secs_f64(delay.unwrap_or(0.0));
        let mut through: Vec<Bytes> = Vec::new();
        let framed = stream.last_frame.is_some();
        for p in pending.drain(..) {
            match p {
                VmcPending::Frame(n, v, t) => {
                    if let Some(v) = vmc_frame(
                        stream,
                        n,
                        v,
                        now,
                        t,
                        self.limits.max_values_per_s,
                        &self.bus,
                    ) {
                        if self.spare_values.len() < SPARE_VALUE_BUFFERS {
                            self.spare_values.push(v);
                        }
                    }
                }
                VmcPending::Passthrough(b) => through.push(b),
            }
        }
        if !framed && stream.last_frame.is_some() {
            self.admission.first_frame(key);
        }
        for bytes in rebundle(&through) {
            if stream.passthrough.take_all(now, [1, bytes.len()]) {
                self.bus.send(OutEvent::Passthrough { bytes, due });
            } else {
                self.bus.counters.passthrough_dropped.fetch_add(1, Relaxed);
            }
        }
        if let Some(v) = self.vmc_ids.get_mut(&from) {
            note_stream(&mut v.hints, stream, &v.id);
        }
        self.vmc_pending = pending;
        if over {
            self.log_once(
                2,
                "messages beyond limits.max_messages in one datagram dropped (logged once)",
            );
        }
        if self.bus.counters.joints_refused.load(Relaxed) > 0 {
            self.log_once(3, "bones beyond limits.max_joints refused (logged once)");
        }
        if koma_here {
            self.log_once(
                4,
                "koma's own messages (/koma/...) arrive on this VMC input and are dropped: send them to a koma input (type = \"koma\", default 127.0.0.1:39543), or replay with --format vmc (logged once)",
            );
        }
    }

    /// Decides on deadline what fell due before its lookahead came, stream by stream
    /// ([`session::decide_due`]).
    pub(crate) fn decide_due(&mut self, now: Instant) {
        for s in self.streams.values_mut() {
            session::decide_due(s, now, &self.bus);
        }
    }

    fn expire(&mut self, now: Instant) {
        let timeout = Duration::from_secs_f64(self.limits.idle_timeout_ms / 1000.0);
        let idle: Vec<Arc<str>> = self
            .streams
            .iter()
            .filter(|(_, s)| now.duration_since(s.last_seen) > timeout)
            .map(|(k, _)| k.clone())
            .collect();
        for id in idle {
            // Only a stream that started can time out: a sender of pass-through alone (blend
            // shapes, no bones) never started one, so it neither ends nor times out.
            if self.end_stream(&id, "idle timeout") {
                self.bus.counters.streams_timed_out.fetch_add(1, Relaxed);
            }
        }
    }

    /// Ends the streams whose slots another worker took, and tells the others which of this
    /// worker's streams has gone longest without a frame ([`Gate::publish_stalled`]).
    fn share_admission(&mut self, now: Instant) {
        for key in self.admission.taken() {
            self.end_stream(&key, "evicted");
        }
        self.admission.publish_stalled(&self.streams, now);
    }

    /// A new stream takes its slot in this worker's table and the input's shared count.
    fn insert_stream(&mut self, key: Arc<str>, s: Stream) {
        self.admission.insert(&mut self.streams, key, s);
    }

    /// Ends a stream; whether it had started (and so counts as ended).
    fn end_stream(&mut self, id: &str, reason: &'static str) -> bool {
        let Some(mut s) = self.streams.remove(id) else {
            return false;
        };
        self.admission.remove(id, s.origin.ip());
        self.trim_due = true;
        if let SenderState::Vmc { asm, .. } = &mut s.sender {
            let mut frame = None;
            asm.flush(&mut |a| {
                let mut v = Vec::new();
                a.frame_values(&mut v);
                frame = Some((a.names.len(), v, a.sender_time));
            });
            if let Some((n, v, t)) = frame {
                let _ = vmc_frame(
                    &mut s,
                    n,
                    v,
                    Instant::now(),
                    t,
                    self.limits.max_values_per_s,
                    &self.bus,
                );
            }
        }
        if let SenderState::Vmc { warmup, asm, .. } = &mut s.sender {
            if s.core.is_none() && !warmup.is_empty() {
                let w = std::mem::take(warmup);
                let joints = asm.names.len();
                build_vmc_core(&mut s, w, joints, self.limits.max_values_per_s, &self.bus);
            }
        }
        finish_core(&mut s, &self.bus);
        let started = s.core.is_some();
        if started {
            self.bus.counters.streams_ended.fetch_add(1, Relaxed);
            self.bus.send(OutEvent::StreamEnd {
                stream: s.id.clone(),
                reason,
            });
        }
        tracing::info!(stream = %s.id, reason, frames_in = s.frames_in, drawings_out = s.drawings, "stream ended");
        started
    }

    fn control(&mut self, c: ControlCmd) {
        let ids: Vec<Arc<str>> = self.streams.keys().cloned().collect();
        for id in ids {
            let Some(s) = self.streams.get_mut(&id) else {
                continue;
            };
            let mut rebuild = false;
            match &c {
                ControlCmd::Exposure { part, on, .. } if c.applies_to(&id) => {
                    // One part's exposure stays that part's (a restart keeps the others').
                    if part.is_none() {
                        s.pcfg.on = *on;
                    }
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
                ControlCmd::Ease { weight, .. } if c.applies_to(&id) => {
                    s.pcfg.ease = *weight;
                    if let Some(core) = s.core.as_mut() {
                        core.pipeline_mut().set_ease(*weight);
                    }
                }
                ControlCmd::Window { span, .. } if c.applies_to(&id) => {
                    s.pcfg.keys.window = Some(*span);
                    rebuild = true;
                }
                ControlCmd::Lookahead { span, .. } if c.applies_to(&id) => {
                    s.pcfg.keys.lookahead = Some(*span);
                    rebuild = true;
                }
                ControlCmd::Rule { rule, .. } if c.applies_to(&id) => {
                    s.pcfg.keys.rule = *rule;
                    rebuild = true;
                }
                _ => {}
            }
            if rebuild && s.core.is_some() {
                // Detection settings shape the filter and lookahead: restart the pipeline
                // (the drawings so far stay sent).
                finish_core(s, &self.bus);
                let sk = (*s.skeleton).clone();
                let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                s.core = None;
                start_core(s, sk, ft, self.limits.max_values_per_s, &self.bus);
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

/// Pass-through messages of one datagram as datagrams to send: one message as itself, more
/// as OSC bundles of at most [`PASSTHROUGH_BUNDLE_BYTES`] (a message larger than that alone).
pub(crate) fn rebundle(messages: &[Bytes]) -> Vec<Bytes> {
    if messages.len() <= 1 {
        return messages.to_vec();
    }
    let mut out = Vec::new();
    let mut buf: Vec<u8> = Vec::new();
    for m in messages {
        if !buf.is_empty() && buf.len() + 4 + m.len() > PASSTHROUGH_BUNDLE_BYTES {
            out.push(Bytes::from(std::mem::take(&mut buf)));
        }
        let mut w = crate::protocol::osc::Writer::new(&mut buf);
        if w.buf.is_empty() {
            w.bundle_start();
        }
        let at = w.element_start();
        w.buf.extend_from_slice(m);
        w.element_end(at);
    }
    if !buf.is_empty() {
        out.push(Bytes::from(buf));
    }
    out
}

/// The largest bundle pass-through builds (bytes): what one UDP datagram carries on loopback
/// and most LANs without IP fragmentation trouble for the receivers seen.
pub(crate) const PASSTHROUGH_BUNDLE_BYTES: usize = 8192;

/// `recvmmsg` batches an input takes per wake-up before it looks at control and expiry.
const MAX_BATCHES_PER_WAKE: usize = 16;

/// Gives the memory of ended streams back to the system (glibc keeps freed memory in its
/// arenas otherwise: a flood of large skeletons would stay in the RSS after its senders left).
fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own free lists.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Frame-value buffers an input task keeps for reuse (a datagram usually carries one frame).
const SPARE_VALUE_BUFFERS: usize = 4;

/// What a VMC datagram hands on once its walk is done.
pub(crate) enum VmcPending {
    /// A frame: joints, channel values of the VMC skeleton.
    Frame(usize, Vec<f64>, Option<f32>),
    /// A VMC message that is not a bone transform.
    Passthrough(Bytes),
}

mod koma;

#[cfg(test)]
mod tests;
