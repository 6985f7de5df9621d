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

/// Declares [`Counters`] from one list of counters, each with its doc: the struct's fields
/// and [`Counters::snapshot`]'s names both follow from it, so adding a counter is one line.
macro_rules! counters {
    ($($(#[$doc:meta])* $name:ident,)*) => {
        /// Daemon-wide counters (also answered on `/koma/status`).
        #[derive(Debug, Default)]
        pub struct Counters {
            $($(#[$doc])* pub $name: AtomicU64,)*
            /// Time from a datagram's arrival to the send of the VMC pose it completed, µs: a
            /// log histogram with four buckets per power of two (±12 % resolution).
            pub latency_us: Histogram,
            /// How far each live VMC send was from its ideal time (stream start + source
            /// time of its grid frame + D), early or late, µs, same buckets.
            pub jitter_us: Histogram,
        }

        impl Counters {
            /// Every counter (the histograms aside) by name, in the order listed.
            pub fn snapshot(&self) -> Vec<(&'static str, u64)> {
                vec![$((stringify!($name), self.$name.load(Relaxed))),*]
            }
        }
    };
}

counters! {
    datagrams,
    bytes,
    /// Datagrams the kernel dropped at the inputs' sockets before koma read them (a
    /// receive buffer full: the workers fell behind a burst; see `receive_buffer_kib`),
    /// read from the sockets every 100 ms.
    kernel_dropped,
    malformed,
    unknown_address,
    denied_senders,
    frames_in,
    frames_lost,
    frames_out_of_order,
    /// koma frames far ahead of their stream's sequence, not (yet) believed.
    frames_suspicious,
    /// `/koma/end` or a new skeleton for a stream from another address than it started
    /// from, ignored.
    foreign_sender,
    /// Pass-through datagrams over a sender's budget, dropped.
    passthrough_dropped,
    frames_without_skeleton,
    drawings_out,
    keys_out,
    streams_started,
    streams_ended,
    streams_timed_out,
    streams_refused,
    /// Streams that gave their slot to a newcomer after delivering no whole frame for
    /// `input::admission::EVICT_AFTER` (squatters, or stalled senders
    /// when the table is full).
    streams_evicted,
    joints_refused,
    messages_over_limit,
    oversize_datagrams,
    skeleton_changes,
    /// New skeletons for a koma stream sooner than a second after its last one, ignored.
    skeleton_changes_refused,
    output_dropped,
    /// Stream starts and ends an output's queue had no room for even in the slots kept for
    /// them (counted in `output_dropped` too).
    lifecycle_dropped,
    /// Output sends that failed (other than for want of buffer space).
    output_errors,
    /// Output datagrams the kernel refused for want of buffer space (`ENOBUFS`, `EAGAIN`).
    output_no_buffer,
    datagrams_sent,
    /// Held poses re-sent by every-frame VMC outputs while a stream sends nothing new.
    vmc_held_resends,
    /// Live poses a VMC output was handed after they were due (the datagram that decided
    /// one arrived later than D after the pose's source time, on its stream's clock): each
    /// goes at once, late on the grid. The stop lookahead takes nearly all of D (all but 0–20
    /// ms, measured), so some now and then are a sender's network jitter. Many: the inputs are
    /// behind their senders (their socket queues growing; see `kernel_dropped`), or the
    /// senders behind their own schedule.
    vmc_late_poses,
    /// Limited frames decided on deadline: their lookahead had not come when they fell due
    /// (the sender stalled or stopped), so they were decided with what had arrived.
    frames_decided_early,
    /// Streams whose rate needs a longer delay than the configured D (every common rate at
    /// the shipped 125 ms: their floors are 160–170 ms): each runs at its own smallest delay
    /// (logged once per stream).
    streams_delay_raised,
    /// Streams refused because they bring more values a second (channels × frame rate)
    /// than `[limits] max_values_per_s` (logged once per stream); their frames are dropped.
    streams_too_fast,
    control_applied,
    control_rejected,
    recorder_errors,
    /// Previs pages opened, messages sent to them, and messages a page could not take
    /// (its queue full: dropped).
    web_pages,
    web_sent,
    web_dropped,
    /// Requests to the page refused: another host or site (DNS rebinding, another origin),
    /// more pages or connections than `[web] max_pages` / `max_connections`.
    web_refused,
    /// Page connections closed: a request head slower than `[web] header_timeout`, nothing
    /// moving for `idle_timeout`, a page sending more than it may (it is read-only).
    web_closed,
    /// Datagrams from one of this daemon's own output sockets (an output aimed at one of
    /// its inputs), dropped.
    own_output_dropped,
    /// Recordings closed because too many were open (their stream's end never came).
    recordings_closed_early,
    /// Where the daemon's time goes, ns of wall clock: handling input datagrams (each
    /// receive batch timed whole: OSC decode and frame assembly, the pipeline included),
    /// the pipeline alone (stream cores; timed on one frame in eight and counted eightfold),
    /// and the VMC outputs' encode-and-send.
    input_ns,
    pipeline_ns,
    vmc_out_ns,
}

impl Counters {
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
