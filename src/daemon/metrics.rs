//! The daemon's counters: one [`Counters`] shared by every task (relaxed atomics, never a
//! lock), log-bucket histograms of latency and send-time error, and their quantiles. Also
//! answered on `/koma/status`.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Duration;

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
    /// Datagrams the kernel dropped at the inputs' sockets before koma read them (a
    /// receive buffer full: the workers fell behind a burst; see `receive_buffer_kib`),
    /// read from the sockets every 100 ms.
    pub kernel_dropped: AtomicU64,
    pub malformed: AtomicU64,
    pub unknown_address: AtomicU64,
    pub denied_senders: AtomicU64,
    pub frames_in: AtomicU64,
    pub frames_lost: AtomicU64,
    pub frames_out_of_order: AtomicU64,
    /// koma frames far ahead of their stream's sequence, not (yet) believed.
    pub frames_suspicious: AtomicU64,
    /// `/koma/end` or a new skeleton for a stream from another address than it started
    /// from, ignored.
    pub foreign_sender: AtomicU64,
    /// Pass-through datagrams over a sender's budget, dropped.
    pub passthrough_dropped: AtomicU64,
    pub frames_without_skeleton: AtomicU64,
    pub drawings_out: AtomicU64,
    pub keys_out: AtomicU64,
    pub streams_started: AtomicU64,
    pub streams_ended: AtomicU64,
    pub streams_timed_out: AtomicU64,
    pub streams_refused: AtomicU64,
    /// Streams that gave their slot to a newcomer after delivering no whole frame for
    /// `session::EVICT_AFTER` (squatters, or stalled senders
    /// when the table is full).
    pub streams_evicted: AtomicU64,
    pub joints_refused: AtomicU64,
    pub messages_over_limit: AtomicU64,
    pub oversize_datagrams: AtomicU64,
    pub skeleton_changes: AtomicU64,
    /// New skeletons for a koma stream sooner than a second after its last one, ignored.
    pub skeleton_changes_refused: AtomicU64,
    pub output_dropped: AtomicU64,
    /// Stream starts and ends an output's queue had no room for even in the slots kept for
    /// them (counted in `output_dropped` too).
    pub lifecycle_dropped: AtomicU64,
    /// Output sends that failed (other than for want of buffer space).
    pub output_errors: AtomicU64,
    /// Output datagrams the kernel refused for want of buffer space (`ENOBUFS`, `EAGAIN`).
    pub output_no_buffer: AtomicU64,
    pub datagrams_sent: AtomicU64,
    /// Held poses re-sent by every-frame VMC outputs while a stream sends nothing new.
    pub vmc_held_resends: AtomicU64,
    /// Live poses a VMC output was handed after they were due (the datagram that decided
    /// one arrived later than D after the pose's source time, on its stream's clock): each
    /// goes at once, late on the grid. The stop lookahead takes nearly all of D (all but 0–20
    /// ms, measured), so some now and then are a sender's network jitter. Many: the inputs are
    /// behind their senders (their socket queues growing; see `kernel_dropped`), or the
    /// senders behind their own schedule.
    pub vmc_late_poses: AtomicU64,
    /// Limited frames decided on deadline: their lookahead had not come when they fell due
    /// (the sender stalled or stopped), so they were decided with what had arrived.
    pub frames_decided_early: AtomicU64,
    /// Streams whose rate needs a longer delay than the configured D (24–30 fps at
    /// D = 125 ms): each runs at its own smallest delay (logged once per stream).
    pub streams_delay_raised: AtomicU64,
    pub control_applied: AtomicU64,
    pub control_rejected: AtomicU64,
    pub recorder_errors: AtomicU64,
    /// Previs pages opened, messages sent to them, and messages a page could not take
    /// (its queue full: dropped).
    pub web_pages: AtomicU64,
    pub web_sent: AtomicU64,
    pub web_dropped: AtomicU64,
    /// Requests to the page refused: another host or site (DNS rebinding, another origin),
    /// more pages or connections than `[web] max_pages` / `max_connections`.
    pub web_refused: AtomicU64,
    /// Page connections closed: a request head slower than `[web] header_timeout`, nothing
    /// moving for `idle_timeout`, a page sending more than it may (it is read-only).
    pub web_closed: AtomicU64,
    /// Datagrams from one of this daemon's own output sockets (an output aimed at one of
    /// its inputs), dropped.
    pub own_output_dropped: AtomicU64,
    /// Recordings closed because too many were open (their stream's end never came).
    pub recordings_closed_early: AtomicU64,
    /// Where the daemon's time goes, ns of wall clock: handling input datagrams (each
    /// receive batch timed whole: OSC decode and frame assembly, the pipeline included),
    /// the pipeline alone (stream cores; timed on one frame in eight and counted eightfold),
    /// and the VMC outputs' encode-and-send.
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
            kernel_dropped,
            malformed,
            unknown_address,
            denied_senders,
            frames_in,
            frames_lost,
            frames_out_of_order,
            frames_suspicious,
            foreign_sender,
            passthrough_dropped,
            frames_without_skeleton,
            drawings_out,
            keys_out,
            streams_started,
            streams_ended,
            streams_timed_out,
            streams_refused,
            streams_evicted,
            joints_refused,
            messages_over_limit,
            oversize_datagrams,
            skeleton_changes,
            skeleton_changes_refused,
            output_dropped,
            lifecycle_dropped,
            output_errors,
            output_no_buffer,
            datagrams_sent,
            vmc_held_resends,
            vmc_late_poses,
            frames_decided_early,
            streams_delay_raised,
            control_applied,
            control_rejected,
            recorder_errors,
            web_pages,
            web_sent,
            web_dropped,
            web_refused,
            web_closed,
            own_output_dropped,
            recordings_closed_early,
            input_ns,
            pipeline_ns,
            vmc_out_ns
        )
    }

    pub(crate) fn record_latency(&self, d: Duration) {
        let us = (d.as_micros() as u64).max(1);
        self.latency_us[latency_bucket(us)].fetch_add(1, Relaxed);
    }

    pub(crate) fn record_jitter(&self, d: Duration) {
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
