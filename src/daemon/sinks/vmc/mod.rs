//! The VMC output's thread: poses released at their due time from its schedule
//! (`schedule`: the heap of sends, each stream's pacing and held pose), the spin budget that
//! keeps it punctual without burning a core, and the encoder filling one batch of datagrams
//! per wake-up, sent with one `sendmmsg` on a blocking socket.

mod schedule;

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::{Quat, Vec3};

use crate::core::skeleton::Pose;
use crate::daemon::bus::doorbell::{Doorbell, Ringer};
use crate::daemon::bus::{OutEvent, OutTx};
use crate::daemon::config::{Passthrough, SendMode};
use crate::daemon::metrics::Counters;
use crate::daemon::net::SendBatch;
use crate::daemon::sinks::vmc::schedule::{Schedule, ScheduledSend};
use crate::protocol::vmc;

/// How long before a due send the VMC sender stops sleeping and spins: a sleeping (virtual)
/// CPU can take longer than that to wake.
pub(crate) const SPIN_AHEAD: Duration = Duration::from_micros(150);

/// The queue inputs hand a VMC sender its events on, and the doorbell the sender sleeps on
/// (`koma run` and the input-path bench queue alike).
pub(crate) fn sender_queue(
    tx: crate::daemon::bus::queue::Sender<OutEvent>,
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

/// Encoded datagrams are sent once a wake-up's batch holds this many bytes, not all at
/// once at its end (a wake-up after a stall, or the end of the run, may have many due).
const BATCH_BYTES: usize = 1 << 20;

/// The VMC output's own thread. Poses are released at their due time (decided a little ahead
/// by the pipeline) from a heap ordered by due time, so streams interleave correctly. It
/// keeps time itself rather than on tokio's timer, which ticks in whole milliseconds: it
/// sleeps on its [`Doorbell`] (a futex wait to the nanosecond, woken early only for an event
/// due before it would wake anyway) with the thread's timer slack cut from the default
/// 50 µs, and sends on a blocking socket: every datagram due at one wake-up (all streams'
/// poses) in one `sendmmsg`. Each wake-up takes everything queued first, in queue order.
#[allow(clippy::too_many_arguments)]
pub(crate) fn vmc_sender(
    rx: crate::daemon::bus::queue::Receiver<OutEvent>,
    bell: &Doorbell,
    sock: std::net::UdpSocket,
    target: SocketAddr,
    bundle_bytes: usize,
    mode: SendMode,
    passthrough: Passthrough,
    counters: Arc<Counters>,
) {
    use crate::daemon::bus::queue::TryRecvError;
    bell.attach();
    set_timer_slack_ns(1_000);
    let class = raise_priority();
    tracing::debug!(target = %target, priority = class, "VMC sender thread");
    let mut w = VmcWriter::new();
    let mut q = Schedule::new(mode, passthrough, target, rx.capacity());
    let mut open = true;
    let mut spin = SpinBudget::new();
    while open || !q.is_empty() {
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
        let dropped = q.take_dropped();
        if dropped > 0 {
            counters.output_dropped.fetch_add(dropped, Relaxed);
        }
        let late = q.take_late();
        if late > 0 {
            counters.vmc_late_poses.fetch_add(late, Relaxed);
        }
        // Woken up to SPIN_AHEAD before the next due send: spin the rest (while the budget
        // lasts).
        if let Some(at) = q.next_due() {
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
        // (Only every-frame mode holds poses to re-send.)
        if open {
            q.resend_held(now, |d| {
                w.queue(d, bundle_bytes);
                counters.vmc_held_resends.fetch_add(1, Relaxed);
            });
        }
        w.flush(&sock, target, &counters);
        if !open {
            continue;
        }
        let hold_at = q.next_resend();
        let next_at = match (q.next_due(), hold_at) {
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

#[cfg(all(test, target_os = "linux"))]
mod tests {
    /// The sender thread's class is what the scheduler then reports for it: real time
    /// where allowed (root in CI), else nice −10, else the default.
    #[test]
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
}
