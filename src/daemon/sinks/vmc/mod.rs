//! The VMC output's thread: poses released at their due time from a heap, the spin budget
//! that keeps it punctual without burning a core, and the encoder filling one batch of
//! datagrams per wake-up, sent with one `sendmmsg` on a blocking socket.

pub(crate) mod doorbell;
pub(crate) mod queue;

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::{Quat, Vec3};

use crate::core::skeleton::Pose;
use crate::daemon::bus::{OutEvent, OutTx};
use crate::daemon::config::{Passthrough, SendMode};
use crate::daemon::metrics::Counters;
use crate::daemon::net::SendBatch;
use crate::daemon::sinks::vmc::doorbell::{Doorbell, Ringer};
use crate::protocol::vmc;

/// How long before a due send the VMC sender stops sleeping and spins: a sleeping (virtual)
/// CPU can take longer than that to wake.
pub(crate) const SPIN_AHEAD: Duration = Duration::from_micros(150);

/// The queue inputs hand a VMC sender its events on, and the doorbell the sender sleeps on
/// (`koma run` and the input-path bench queue alike).
pub(crate) fn sender_queue(
    tx: crate::daemon::sinks::vmc::queue::Sender<OutEvent>,
    passthrough: Passthrough,
) -> (OutTx, Arc<Doorbell>) {
    let bell = Doorbell::new(SPIN_AHEAD);
    let tx = OutTx::Rung {
        tx,
        ringer: Ringer(bell.clone()),
        sync_passthrough: passthrough == Passthrough::Sync,
    };
    (tx, bell)
}

/// Spinning is rationed to this share of one core (refilled with wall time, at most
/// `SPIN_BURST` banked); past it the sender sleeps to the deadline itself. Every-frame output
/// of 100 streams would otherwise spin most of the time.
pub(crate) const SPIN_SHARE: f64 = 0.1;
pub(crate) const SPIN_BURST: Duration = Duration::from_millis(20);

pub(crate) struct SpinBudget {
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

/// Each stream's [`Hold`], by stream id (a send looks its stream up twice: with a thousand
/// streams a list searched by comparing ids was most of this thread's time).
type Holds = std::collections::HashMap<Arc<str>, Hold>;

/// A stream's last pose and when to re-send it (every-frame mode).
struct Hold {
    period: Duration,
    last: Option<OutEvent>,
    next: Instant,
    /// When a pose of this stream last went out: the next goes at least half a period
    /// later, so a late wake-up never sends a burst.
    sent: Option<Instant>,
    /// The sequence number of the stream's latest pose taken: an older one that the pacing
    /// would hold past [`SUPERSEDED_AFTER`] is dropped, the newer one going instead.
    latest: u64,
}

/// A pose the pacing would send this long after its due time, with a newer pose of its
/// stream waiting, is dropped (counted in `output_dropped`): only a sender much faster than
/// its declared rate gets here, and its older poses would otherwise pile up without end.
const SUPERSEDED_AFTER: Duration = Duration::from_millis(250);

/// Encoded datagrams are sent once a wake-up's batch holds this many bytes, not all at
/// once at its end (a wake-up after a stall, or the end of the run, may have many due).
const BATCH_BYTES: usize = 1 << 20;

/// When `d` may go: its due time, or half a period after its stream's last pose if that is
/// later (`None` for what is not a stream's pose).
fn paced_at(holds: &Holds, d: &ScheduledSend) -> Option<Instant> {
    let OutEvent::Limited { stream, .. } = &d.ev else {
        return None;
    };
    let h = holds.get(stream)?;
    h.sent.map(|s| d.at.max(s + h.period / 2))
}

/// Whether a newer pose of `d`'s stream has been taken since `d`.
fn superseded(holds: &Holds, d: &ScheduledSend) -> bool {
    let OutEvent::Limited { stream, .. } = &d.ev else {
        return false;
    };
    holds.get(stream).is_some_and(|h| h.latest > d.seq)
}

/// A pose is being sent: it is the stream's held pose from now on, re-sent one and a half
/// periods after its due time unless the next one comes first.
fn hold_after(holds: &mut Holds, d: &ScheduledSend) {
    if let OutEvent::Limited { stream, .. } = &d.ev {
        if let Some(h) = holds.get_mut(stream) {
            let mut ev = d.ev.clone();
            if let OutEvent::Limited { arrived, .. } = &mut ev {
                // A re-send is not a pose becoming ready: no latency sample.
                *arrived = None;
            }
            h.last = Some(ev);
            h.next = d.at.max(Instant::now()) + h.period.mul_f64(1.5);
        }
    }
}

/// A stream's pose went out at `at`.
fn mark_sent(holds: &mut Holds, ev: &OutEvent, at: Instant) {
    if let OutEvent::Limited { stream, .. } = ev {
        if let Some(h) = holds.get_mut(stream) {
            h.sent = Some(at);
        }
    }
}

/// One send waiting for its time.
pub(crate) struct ScheduledSend {
    at: Instant,
    /// When it was due before any pacing moved it (`at` then).
    due: Instant,
    seq: u64,
    ev: OutEvent,
}

impl PartialEq for ScheduledSend {
    fn eq(&self, o: &Self) -> bool {
        (self.at, self.seq) == (o.at, o.seq)
    }
}
impl Eq for ScheduledSend {}
impl PartialOrd for ScheduledSend {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for ScheduledSend {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // Earliest first out of a max-heap.
        (o.at, o.seq).cmp(&(self.at, self.seq))
    }
}

/// The VMC output's own thread. Poses are released at their due time (decided a little ahead
/// by the pipeline) from a heap ordered by due time, so streams interleave correctly. It
/// keeps time itself rather than on tokio's timer, which ticks in whole milliseconds: it
/// sleeps on its [`Doorbell`] (a futex wait to the nanosecond, woken early only for an event
/// due before it would wake anyway) with the thread's timer slack cut from the default
/// 50 µs, and sends on a blocking socket: every datagram due at one wake-up (all streams'
/// poses) in one `sendmmsg`. Each wake-up takes everything queued first, in queue order.
#[allow(clippy::too_many_arguments)]
pub(crate) fn vmc_sender(
    rx: crate::daemon::sinks::vmc::queue::Receiver<OutEvent>,
    bell: &Doorbell,
    sock: std::net::UdpSocket,
    target: SocketAddr,
    bundle_bytes: usize,
    mode: SendMode,
    passthrough: Passthrough,
    counters: Arc<Counters>,
) {
    use crate::daemon::sinks::vmc::queue::TryRecvError;
    bell.attach();
    set_timer_slack_ns(1_000);
    let class = raise_priority();
    tracing::debug!(target = %target, priority = class, "VMC sender thread");
    let mut w = VmcWriter::new();
    let mut q = Schedule::new(mode, passthrough, target, rx.capacity());
    let mut open = true;
    let mut spin = SpinBudget::new();
    while open || !q.heap.is_empty() {
        // Everything queued since the last wake-up, in order (a stream's end after its
        // poses), before anything is sent — at most a queue's worth, so that inputs queuing
        // as fast as this takes cannot keep it from sending (the rest is taken next time
        // round: the wait below returns at once while the queue holds anything).
        let mut budget = rx.capacity();
        while open && budget > 0 {
            budget -= 1;
            match rx.try_recv() {
                Ok(ev) => q.take(ev),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => open = false,
            }
        }
        if q.dropped > 0 {
            counters
                .output_dropped
                .fetch_add(std::mem::take(&mut q.dropped), Relaxed);
        }
        if q.late > 0 {
            counters
                .vmc_late_poses
                .fetch_add(std::mem::take(&mut q.late), Relaxed);
        }
        // Woken up to SPIN_AHEAD before the next due send: spin the rest (while the budget
        // lasts).
        if let Some(at) = q.heap.peek().map(|d| d.at) {
            let now = Instant::now();
            if open && at > now && at - now <= SPIN_AHEAD && spin.take(now, at - now) {
                while Instant::now() < at {
                    std::hint::spin_loop();
                }
            }
        }
        let now = Instant::now();
        // Everything due now is encoded into one batch and leaves in one `sendmmsg`.
        q.release(now, open, |d| {
            w.queue(d, bundle_bytes);
            if w.batch.bytes() >= BATCH_BYTES {
                w.flush(&sock, target, &counters);
            }
        });
        let holds = &mut q.holds;
        // (Only every-frame mode holds poses to re-send.)
        if open && mode == SendMode::EveryFrame {
            for h in holds.values_mut().filter(|h| h.next <= now) {
                if let Some(ev) = h.last.clone() {
                    h.sent = Some(now);
                    q.seq += 1;
                    w.queue(
                        ScheduledSend {
                            at: now,
                            due: now,
                            seq: q.seq,
                            ev,
                        },
                        bundle_bytes,
                    );
                    counters.vmc_held_resends.fetch_add(1, Relaxed);
                }
                h.next = now + h.period;
            }
        }
        w.flush(&sock, target, &counters);
        if !open {
            continue;
        }
        let hold_at = (mode == SendMode::EveryFrame)
            .then(|| {
                q.holds
                    .values()
                    .filter(|h| h.last.is_some())
                    .map(|h| h.next)
                    .min()
            })
            .flatten();
        let next_at = match (q.heap.peek().map(|d| d.at), hold_at) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        let wake = match next_at {
            Some(at) if spin.can() => Some(at.checked_sub(SPIN_AHEAD).unwrap_or(at)),
            at => at,
        };
        bell.wait(wake, || !rx.is_empty());
    }
}

/// The sender's queue of sends and what it knows of the streams.
struct Schedule {
    heap: std::collections::BinaryHeap<ScheduledSend>,
    seq: u64,
    /// Every-frame mode: each stream's last pose, re-sent at its rate while nothing new is
    /// due (a performer who stops or stalls stays on screen until the stream ends).
    holds: Holds,
    /// A VMC marionette expects one performer: said once if more than one plays here.
    playing: Vec<Arc<str>>,
    warned: bool,
    mode: SendMode,
    passthrough: Passthrough,
    target: SocketAddr,
    /// Live poses taken since the last count that were already due (see
    /// `Counters::vmc_late_poses`).
    late: u64,
    /// At most this many sends wait in `heap` (the output's queue length): what is taken
    /// beyond it is dropped, counted in `dropped` (then `output_dropped`) and said once.
    cap: usize,
    dropped: u64,
    said_full: bool,
}

impl Schedule {
    /// Nothing queued, no stream known yet.
    fn new(mode: SendMode, passthrough: Passthrough, target: SocketAddr, cap: usize) -> Schedule {
        Schedule {
            cap: cap.max(1),
            dropped: 0,
            said_full: false,
            heap: std::collections::BinaryHeap::new(),
            seq: 0,
            holds: Holds::new(),
            playing: Vec::new(),
            warned: false,
            mode,
            passthrough,
            target,
            late: 0,
        }
    }

    /// Hands `send` every send due at `now` (everything, once the queue has closed), in due
    /// order. Never two poses of one stream within half a period: after a late wake-up the
    /// poses due meanwhile go out half a period apart, catching up — and one that would so
    /// go more than [`SUPERSEDED_AFTER`] late while a newer pose of its stream waits is
    /// dropped (counted) instead.
    fn release(&mut self, now: Instant, open: bool, mut send: impl FnMut(ScheduledSend)) {
        let holds = &mut self.holds;
        while self.heap.peek().is_some_and(|d| d.at <= now || !open) {
            let mut d = self.heap.pop().expect("peeked");
            if let Some(at) = paced_at(holds, &d).filter(|&at| open && at > now) {
                if at > d.due + SUPERSEDED_AFTER && superseded(holds, &d) {
                    self.dropped += 1;
                    continue;
                }
                d.at = at;
                self.heap.push(d);
                continue;
            }
            if self.mode == SendMode::EveryFrame {
                hold_after(holds, &d);
            }
            mark_sent(holds, &d.ev, Instant::now());
            send(d);
        }
    }

    /// Takes one queued event: a send into the heap at its time, a stream's start or end
    /// into the bookkeeping.
    fn take(&mut self, ev: OutEvent) {
        let at = match &ev {
            OutEvent::Limited {
                changed,
                due,
                due_grid,
                arrived,
                ..
            } => {
                // (In change mode `send_out` queues changed poses only.)
                debug_assert!(self.mode != SendMode::Change || *changed);
                let d = if self.mode == SendMode::Change {
                    *due_grid
                } else {
                    *due
                };
                // Decided after it was due: it goes at once (paced), late on the grid.
                if let (Some(a), Some(d)) = (arrived, d) {
                    self.late += u64::from(*a > d);
                }
                d.unwrap_or_else(Instant::now)
            }
            OutEvent::StreamStart {
                stream, frame_time, ..
            } => {
                self.holds.insert(
                    stream.clone(),
                    Hold {
                        period: Duration::from_secs_f64(frame_time.clamp(1e-3, 1.0)),
                        last: None,
                        next: Instant::now(),
                        sent: None,
                        latest: 0,
                    },
                );
                self.playing.push(stream.clone());
                if self.playing.len() > 1 && !self.warned {
                    self.warned = true;
                    tracing::warn!(
                        target = %self.target,
                        streams = ?self.playing,
                        "a VMC output receives more than one performer (their poses interleave); route one input to it with `from`"
                    );
                }
                return;
            }
            OutEvent::StreamEnd { stream, .. } => {
                self.holds.remove(stream);
                self.playing.retain(|s| s != stream);
                return;
            }
            OutEvent::Passthrough { due, .. } => match self.passthrough {
                Passthrough::Sync => *due,
                _ => Instant::now(),
            },
            _ => return,
        };
        if self.heap.len() >= self.cap {
            // Sends due later than the queue's worth ahead: a sender far faster than its
            // declared rate (the input's pacing keeps others within 250 ms of their clock).
            self.dropped += 1;
            if !self.said_full {
                self.said_full = true;
                tracing::warn!(target = %self.target, waiting = self.heap.len(), "a VMC output's schedule is full (a sender much faster than its declared rate?): poses dropped, counted in output_dropped");
            }
            return;
        }
        self.seq += 1;
        if let OutEvent::Limited { stream, .. } = &ev {
            if let Some(h) = self.holds.get_mut(stream) {
                h.latest = self.seq;
            }
        }
        self.heap.push(ScheduledSend {
            at,
            due: at,
            seq: self.seq,
            ev,
        });
    }
}

/// Asks for this thread to run first when it wakes: on a busy machine a due send otherwise
/// waits behind the input workers for a scheduler slice (milliseconds). Linux: the real-time
/// class at its lowest priority (`SCHED_FIFO` 1: it preempts ordinary threads at once when
/// its deadline comes, and yields to every other real-time thread), allowed to root, with
/// CAP_SYS_NICE or an `RLIMIT_RTPRIO` grant; failing that nice −10 (CAP_SYS_NICE); failing
/// that the default, said once at debug level. Safe to hold: the thread sleeps between
/// sends, does bounded work per wake-up and spins at most a tenth of a core
/// ([`SPIN_SHARE`]), and Linux keeps 5 % of every second for ordinary threads regardless.
/// Returns the class it got.
pub(crate) fn raise_priority() -> &'static str {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setscheduler reads one sched_param from a live local; gettid and
    // setpriority take plain integers. All affect only this thread.
    unsafe {
        let p = libc::sched_param { sched_priority: 1 };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0 {
            return "real-time (SCHED_FIFO 1)";
        }
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        if libc::setpriority(libc::PRIO_PROCESS, tid, -10) == 0 {
            return "nice -10";
        }
        tracing::debug!("VMC sender thread keeps the default priority (no CAP_SYS_NICE)");
    }
    "default"
}

/// Asks Linux to wake this thread's timed sleeps within `ns` of their deadline (the default
/// slack is 50 µs). Elsewhere a no-op.
pub(crate) fn set_timer_slack_ns(ns: u64) {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and only affects this thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = ns;
}

pub(crate) struct VmcWriter {
    enc: vmc::Encoder,
    start: Instant,
    /// The pose being encoded (reused: nothing is allocated per send).
    pose: Pose,
    pos: Vec<Vec3>,
    rot: Vec<Quat>,
    /// Datagrams encoded since the last flush.
    batch: SendBatch,
    /// Poses in the batch that carry a latency sample: (arrived, due).
    samples: Vec<(Instant, Instant)>,
    /// Encode time since the last flush.
    encode: Duration,
    /// Whether a failed send has been logged (once per output).
    error_logged: bool,
}

impl VmcWriter {
    pub(crate) fn new() -> VmcWriter {
        VmcWriter {
            enc: vmc::Encoder::default(),
            start: Instant::now(),
            pose: Pose::default(),
            pos: Vec::new(),
            rot: Vec::new(),
            batch: SendBatch::default(),
            samples: Vec::new(),
            encode: Duration::ZERO,
            error_logged: false,
        }
    }

    /// Encodes one send into the batch.
    fn queue(&mut self, d: ScheduledSend, bundle_bytes: usize) {
        let t = Instant::now();
        match d.ev {
            OutEvent::Limited {
                values,
                skeleton,
                vmc_layout,
                arrived,
                ..
            } => {
                // The joints' names are read from the skeleton as they are written: with
                // many streams each send is another stream's skeleton, and copying its names
                // out was a string allocation a joint.
                skeleton.pose_into_known(&values, vmc_layout, &mut self.pose);
                let pose = &self.pose;
                self.pos.clear();
                self.rot.clear();
                self.pos
                    .extend(pose.translations.iter().map(|t| t.as_vec3()));
                self.rot.extend(pose.rotations.iter().map(|q| q.as_quat()));
                let ts = self.start.elapsed().as_secs_f32();
                let batch = &mut self.batch;
                let joints = &skeleton.joints;
                self.enc.encode_named(
                    joints.len(),
                    &|i| &joints[i].name,
                    &self.pos,
                    &self.rot,
                    ts,
                    bundle_bytes,
                    &mut |x| batch.push(x),
                );
                if let Some(a) = arrived {
                    self.samples.push((a, d.at));
                }
            }
            OutEvent::Passthrough { bytes, .. } => self.batch.push(&bytes),
            _ => {}
        }
        self.encode += t.elapsed();
    }

    /// Sends the batch; counts what was sent and refused, and the latency of each pose in it
    /// (koma's own share: from when the pose could go — arrived and due — to sent).
    fn flush(&mut self, sock: &std::net::UdpSocket, target: SocketAddr, counters: &Counters) {
        if self.batch.is_empty() {
            return;
        }
        let t = Instant::now();
        let out = self.batch.flush(sock, target);
        counters.datagrams_sent.fetch_add(out.sent, Relaxed);
        counters.output_errors.fetch_add(out.errors, Relaxed);
        counters.output_no_buffer.fetch_add(out.no_buffer, Relaxed);
        if let Some(errno) = out.first_error {
            crate::daemon::net::log_send_error(
                &mut self.error_logged,
                target,
                &std::io::Error::from_raw_os_error(errno),
            );
        }
        let done = Instant::now();
        for (arrived, due) in self.samples.drain(..) {
            counters.record_latency(done.saturating_duration_since(arrived.max(due)));
            let off = if done > due { done - due } else { due - done };
            counters.record_jitter(off);
        }
        let spent = self.encode + (done - t);
        self.encode = Duration::ZERO;
        counters
            .vmc_out_ns
            .fetch_add(spent.as_nanos() as u64, Relaxed);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A live pose handed over after its send time counts as late, against the grid
    /// frame's time in change mode and the source frame's otherwise; one on time, one not
    /// live (no arrival: a stream's end played out) and a stream's start do not.
    #[test]
    fn poses_handed_over_after_they_were_due_are_counted_late() {
        let now = Instant::now();
        let ms = Duration::from_millis;
        let pose = |arrived: Option<Instant>, due: Instant, due_grid: Instant| OutEvent::Limited {
            stream: Arc::from("s"),
            frame: 0,
            values: Arc::from(&[][..]),
            changed: true,
            skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
            vmc_layout: false,
            arrived,
            due: Some(due),
            due_grid: Some(due_grid),
        };
        for mode in [SendMode::Change, SendMode::EveryFrame] {
            let mut q = Schedule::new(mode, Passthrough::Off, "127.0.0.1:9".parse().unwrap(), 64);
            q.take(OutEvent::StreamStart {
                stream: Arc::from("s"),
                frame_time: 0.01,
                skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
                parts: Arc::from(&[][..]),
            });
            // Due later than it arrived: on time.
            q.take(pose(Some(now), now + ms(200), now + ms(150)));
            assert_eq!(q.late, 0, "{mode:?}");
            // Arrived after both times.
            q.take(pose(Some(now + ms(300)), now + ms(200), now + ms(150)));
            assert_eq!(q.late, 1, "{mode:?}");
            // Arrived between the grid frame's time and its own: late only on the grid.
            q.take(pose(Some(now + ms(180)), now + ms(200), now + ms(150)));
            let grid_late = u64::from(mode == SendMode::Change);
            assert_eq!(q.late, 1 + grid_late, "{mode:?}");
            // Not live.
            q.take(pose(None, now, now));
            assert_eq!(q.late, 1 + grid_late, "{mode:?}");
            assert_eq!(q.heap.len(), 4, "{mode:?}: every pose is queued to send");
        }
    }

    /// The sender thread's class is what the scheduler then reports for it: real time
    /// where allowed (root in CI), else nice −10, else the default.
    #[test]
    #[cfg(target_os = "linux")]
    fn the_sender_thread_gets_the_class_it_reports() {
        let (class, policy, nice) = std::thread::spawn(|| {
            let class = super::raise_priority();
            // SAFETY: plain integer calls about this thread.
            unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                (
                    class,
                    libc::sched_getscheduler(0),
                    libc::getpriority(libc::PRIO_PROCESS, tid),
                )
            }
        })
        .join()
        .unwrap();
        match class {
            "real-time (SCHED_FIFO 1)" => assert_eq!(policy, libc::SCHED_FIFO),
            "nice -10" => assert_eq!((policy, nice), (libc::SCHED_OTHER, -10)),
            _ => assert_eq!(policy, libc::SCHED_OTHER),
        }
    }

    /// Issue 33: a stream whose poses come far faster than its declared rate (a flood, or a
    /// sender 20 times faster than it says) cannot pile them up in the schedule: the pacing
    /// keeps half a period between its sends, and a pose that would go more than
    /// `SUPERSEDED_AFTER` late while a newer one waits is dropped (counted), the newest kept;
    /// and the schedule never holds more than its cap (the rest dropped and counted).
    #[test]
    fn a_flood_of_poses_is_superseded_not_queued() {
        let now = Instant::now();
        let past = now - Duration::from_secs(2);
        let pose = |due: Instant| OutEvent::Limited {
            stream: Arc::from("s"),
            frame: 0,
            values: Arc::from(&[][..]),
            changed: true,
            skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
            vmc_layout: false,
            arrived: None,
            due: Some(due),
            due_grid: Some(due),
        };
        let start = OutEvent::StreamStart {
            stream: Arc::from("s"),
            frame_time: 0.01,
            skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
            parts: Arc::from(&[][..]),
        };
        let mut q = Schedule::new(
            SendMode::EveryFrame,
            Passthrough::Off,
            "127.0.0.1:9".parse().unwrap(),
            1000,
        );
        q.take(start.clone());
        // 100 poses due half a millisecond apart, two seconds ago (a 10 ms stream).
        for i in 0..100u32 {
            q.take(pose(past + Duration::from_micros(500) * i));
        }
        let mut sent = Vec::new();
        q.release(Instant::now(), true, |d| sent.push(d.seq));
        assert_eq!(sent.len(), 1, "one pose now, the next half a period later");
        assert_eq!(q.dropped, 98, "the ones between, superseded");
        assert_eq!(q.heap.len(), 1, "the newest waits for its turn");
        let newest = q.heap.peek().unwrap().seq;
        assert_eq!(newest, q.seq);

        // The cap: what is taken beyond it is dropped and counted.
        let mut q = Schedule::new(
            SendMode::EveryFrame,
            Passthrough::Off,
            "127.0.0.1:9".parse().unwrap(),
            10,
        );
        q.take(start);
        for _ in 0..15 {
            q.take(pose(now + Duration::from_secs(1)));
        }
        assert_eq!((q.heap.len(), q.dropped), (10, 5));
    }
}
