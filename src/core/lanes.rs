//! The joint keyer's lanes as one bank: every joint's filter and detector state laid out
//! struct-of-arrays, so one frame touches a few contiguous rows rather than two rings and a
//! struct per joint (the per-stream cost with a thousand performers, issue 16).
//!
//! Owns: [`Lanes`] (the two banks driven together, as the
//! [`JointKeyer`](crate::core::joint_keyer::JointKeyer) feeds them), [`FilterBank`] (moving averages sharing their window bookkeeping, one running sum
//! per lane and one ring `[slot][lane]`; other filters lane by lane) and [`DetectorBank`]
//! (one ring `[slot][lane]` of `K + 2` filtered rows, the parameters once, per lane only the
//! envelope, the settle arming and the two gaps).
//!
//! Invariants: all lanes move together (the same pushes), and each lane's results are bit
//! for bit those of its own [`MovingAverage`](crate::core::signal::MovingAverage) and
//! [`Detector`](crate::core::detect::Detector): the same float operations in the same order
//! (the running sum, the once-per-lap re-sum oldest to newest, the detector's scan and its
//! NaN handling); `tests/it/lanes.rs` holds them equal. Pushes never allocate beyond the
//! caller's output vectors.

use serde::Serialize;

use crate::core::detect::{key_shape, wall_shape, DetectParams, EventKind};
use crate::core::signal::{AnyFilter, Filter, FilterSpec};

/// A key or wall of one lane (joint). The bank gives the frame of the filtered signal; the
/// [`JointKeyer`](crate::core::joint_keyer::JointKeyer) reports it at its (delay-compensated)
/// source frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct JointEvent {
    /// Index into [`JointKeyer::joints`](crate::core::joint_keyer::JointKeyer::joints).
    pub lane: usize,
    pub kind: EventKind,
    pub frame: usize,
}

/// A bank of lanes: speed rows in, filtered rows and events out.
#[derive(Clone)]
pub struct Lanes {
    lanes: usize,
    filters: FilterBank,
    detectors: DetectorBank,
    /// `filters.lag()` (0 without lanes), constant.
    lag: usize,
    /// Rows pushed into the filters.
    pushed: usize,
}

impl Lanes {
    pub fn new(spec: FilterSpec, detect: DetectParams, lanes: usize) -> Lanes {
        let filters = FilterBank::new(spec, lanes);
        Lanes {
            lanes,
            lag: if lanes == 0 { 0 } else { filters.lag() },
            filters,
            detectors: DetectorBank::new(detect, lanes),
            pushed: 0,
        }
    }

    /// Frames between a row in and the filtered row for the same frame.
    pub fn lag(&self) -> usize {
        self.lag
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        if let FilterBank::Average(b) = &self.filters {
            let n = b.lanes;
            h.note(b.ring.get(b.head * n..(b.head + 1) * n).unwrap_or(&[]));
            h.note(&b.sums);
        }
        let d = &self.detectors;
        let n = d.lanes;
        // The row written (the oldest, once full) and the two after it, which the rule reads.
        for r in 0..3 {
            let row = (d.head + r) % d.cap.max(1);
            h.note(d.ring.get(row * n..(row + 1) * n).unwrap_or(&[]));
        }
        h.note(&d.envelope);
        h.note(&d.rearm);
        h.note(&d.due);
    }

    /// Feeds one row of speeds (one per lane). Once past the filters' lag, appends the
    /// filtered row to `filtered`, the events it decides to `out` (lane by lane, in lane
    /// order; frames of the filtered signal) and returns true.
    pub fn push(&mut self, x: &[f64], filtered: &mut Vec<f64>, out: &mut Vec<JointEvent>) -> bool {
        if self.lanes == 0 {
            return false;
        }
        let start = filtered.len();
        self.filters.push(x, filtered);
        let produced = self.pushed >= self.lag;
        if produced {
            self.detectors.push(&filtered[start..], out);
        } else {
            filtered.truncate(start);
        }
        self.pushed += 1;
        produced
    }

    /// After the last row: appends the rows the filters still hold (centred filters) to
    /// `filtered` and returns how many; their events and what the gaps held back go to
    /// `out` lane by lane (each lane's events of the whole flush together, in lane order).
    pub fn finish(&mut self, filtered: &mut Vec<f64>, out: &mut Vec<JointEvent>) -> usize {
        let first = out.len();
        let mut rows = 0;
        loop {
            let start = filtered.len();
            if !self.filters.flush(filtered) {
                filtered.truncate(start);
                break;
            }
            self.detectors.push(&filtered[start..], out);
            rows += 1;
        }
        self.detectors.finish(out);
        // Stable: each lane's events keep their order.
        out[first..].sort_by_key(|e| e.lane);
        rows
    }
}

/// The lanes' filters.
#[derive(Clone)]
pub enum FilterBank {
    /// Moving averages (centred, causal, none), as one bank.
    Average(AverageBank),
    /// Any other filter (the Butterworth), one per lane.
    PerLane(Vec<AnyFilter>),
}

impl FilterBank {
    /// `lanes` filters of `spec`.
    pub fn new(spec: FilterSpec, lanes: usize) -> FilterBank {
        match spec.build() {
            AnyFilter::Average(m) => {
                FilterBank::Average(AverageBank::new(m.window(), m.lag(), lanes))
            }
            AnyFilter::Biquad(_) => FilterBank::PerLane((0..lanes).map(|_| spec.build()).collect()),
        }
    }

    /// Frames between an input and the output for the same frame (as [`Filter::lag`]).
    pub fn lag(&self) -> usize {
        match self {
            FilterBank::Average(b) => b.after,
            FilterBank::PerLane(f) => f.first().map_or(0, |f| f.lag()),
        }
    }

    /// Feeds one row `x` (one value per lane); appends each lane's output to `y`.
    #[inline]
    pub fn push(&mut self, x: &[f64], y: &mut Vec<f64>) {
        match self {
            FilterBank::Average(b) => b.push(x, y),
            FilterBank::PerLane(f) => y.extend(f.iter_mut().zip(x).map(|(f, &x)| f.push(x))),
        }
    }

    /// After the last input: appends the next pending row to `y`, while there is one.
    pub fn flush(&mut self, y: &mut Vec<f64>) -> bool {
        match self {
            FilterBank::Average(b) => b.flush(y),
            FilterBank::PerLane(f) => {
                let start = y.len();
                y.extend(f.iter_mut().filter_map(|f| f.flush()));
                debug_assert!(y.len() == start || y.len() == start + f.len());
                y.len() > start
            }
        }
    }
}

/// Moving averages over a window of `cap` frames placed `after` frames ahead of the output
/// frame, for `lanes` lanes fed together (see [`MovingAverage`](crate::core::signal::MovingAverage),
/// whose bookkeeping this keeps once).
#[derive(Clone)]
pub struct AverageBank {
    lanes: usize,
    cap: usize,
    /// `cap` rows of `lanes` values; `head` is the next row written.
    ring: Vec<f64>,
    sums: Vec<f64>,
    head: usize,
    /// Values currently in each lane's window.
    len: usize,
    after: usize,
    before: usize,
    pushes: usize,
    /// Frame the next flushed output is for.
    flush_frame: usize,
    since_resum: usize,
}

impl AverageBank {
    pub fn new(window: usize, after: usize, lanes: usize) -> AverageBank {
        let cap = window.max(1);
        AverageBank {
            lanes,
            cap,
            ring: vec![0.0; cap * lanes],
            sums: vec![0.0; lanes],
            head: 0,
            len: 0,
            after,
            before: cap - 1 - after,
            pushes: 0,
            flush_frame: 0,
            since_resum: 0,
        }
    }

    fn push(&mut self, x: &[f64], y: &mut Vec<f64>) {
        let n = self.lanes;
        debug_assert_eq!(x.len(), n);
        let full = self.len == self.cap;
        if !full {
            self.len += 1;
        }
        let row = &mut self.ring[self.head * n..(self.head + 1) * n];
        if full {
            for ((s, r), &x) in self.sums.iter_mut().zip(row.iter_mut()).zip(x) {
                *s -= *r;
                *r = x;
                *s += x;
            }
        } else {
            for ((s, r), &x) in self.sums.iter_mut().zip(row.iter_mut()).zip(x) {
                *r = x;
                *s += x;
            }
        }
        self.head += 1;
        if self.head == self.cap {
            self.head = 0;
        }
        self.pushes += 1;
        self.flush_frame = self.pushes.saturating_sub(self.after);
        // A running sum drifts; re-add the window once per lap to keep it exact.
        self.since_resum += 1;
        if self.since_resum >= self.cap {
            self.resum();
        }
        self.means(y);
    }

    fn means(&self, y: &mut Vec<f64>) {
        let len = self.len as f64;
        y.extend(self.sums.iter().map(|&s| s / len));
    }

    /// Every lane's sum re-added oldest to newest, as `Iterator::sum` over its window would
    /// (the same start value, the same order).
    fn resum(&mut self) {
        let n = self.lanes;
        let start: f64 = std::iter::empty::<f64>().sum();
        self.sums.iter_mut().for_each(|s| *s = start);
        let oldest = (self.head + self.cap - self.len) % self.cap;
        for i in 0..self.len {
            let slot = (oldest + i) % self.cap;
            for (s, &v) in self
                .sums
                .iter_mut()
                .zip(&self.ring[slot * n..(slot + 1) * n])
            {
                *s += v;
            }
        }
        self.since_resum = 0;
    }

    fn flush(&mut self, y: &mut Vec<f64>) -> bool {
        if self.after == 0 || self.flush_frame >= self.pushes {
            return false;
        }
        // The window for frame t is [t - before, end]: drop what fell out of it.
        let t = self.flush_frame;
        let first = t.saturating_sub(self.before);
        let oldest_frame = self.pushes - self.len;
        let drop = first.saturating_sub(oldest_frame).min(self.len);
        if drop > 0 {
            self.len -= drop;
            self.resum();
        }
        self.flush_frame += 1;
        if self.len == 0 || self.lanes == 0 {
            false
        } else {
            self.means(y);
            true
        }
    }
}

/// No frame: an empty [`Gap`] slot.
const NONE: usize = usize::MAX;

/// Holds back an event until no slower (key) / faster (wall) one can replace it — the
/// detector's gap, with `NONE` for an empty frame (24 bytes instead of 40).
#[derive(Debug, Clone, Copy)]
struct Gap {
    pending: usize,
    pending_speed: f64,
    last: usize,
}

impl Gap {
    const EMPTY: Gap = Gap {
        pending: NONE,
        pending_speed: 0.0,
        last: NONE,
    };

    /// Offers a new event at frame `t`; `better(a, b)` says `a` beats `b`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn offer(
        &mut self,
        t: usize,
        y: f64,
        gap: usize,
        better: fn(f64, f64) -> bool,
        kind: EventKind,
        lane: usize,
        out: &mut Vec<JointEvent>,
    ) {
        if gap == 0 {
            out.push(JointEvent {
                lane,
                kind,
                frame: t,
            });
            return;
        }
        self.release(t, gap, kind, lane, out);
        if self.last != NONE && t < self.last + gap {
            return;
        }
        if self.pending == NONE || better(y, self.pending_speed) {
            self.pending = t;
            self.pending_speed = y;
        }
    }

    /// Emits the pending event once frame `now` is a gap past it.
    #[inline]
    fn release(
        &mut self,
        now: usize,
        gap: usize,
        kind: EventKind,
        lane: usize,
        out: &mut Vec<JointEvent>,
    ) {
        if self.pending != NONE && now >= self.pending + gap {
            out.push(JointEvent {
                lane,
                kind,
                frame: self.pending,
            });
            self.last = self.pending;
            self.pending = NONE;
        }
    }

    /// The frame from which [`Gap::release`] emits the pending event (`NONE`: none pending).
    fn due(&self, gap: usize) -> usize {
        if self.pending == NONE {
            NONE
        } else {
            self.pending + gap
        }
    }

    fn finish(&mut self, kind: EventKind, lane: usize, out: &mut Vec<JointEvent>) {
        if self.pending != NONE {
            out.push(JointEvent {
                lane,
                kind,
                frame: self.pending,
            });
            self.last = self.pending;
            self.pending = NONE;
        }
    }
}

/// The streaming detectors of `lanes` lanes fed together (see
/// [`Detector`](crate::core::detect::Detector), the rule and its reference). Per lane only
/// the mutable state, split by how often a frame touches it: every frame reads and writes
/// `envelope`, `rearm` and `due` (three contiguous arrays); the gaps only when an event is
/// offered or due.
#[derive(Clone)]
pub struct DetectorBank {
    p: DetectParams,
    lanes: usize,
    /// `K + 2` rows of `lanes` filtered values, y[t-1], y[t], …, y[t+K] once full; `head`
    /// is the oldest row.
    ring: Vec<f64>,
    cap: usize,
    head: usize,
    /// Index of the next row pushed.
    next: usize,
    /// Each lane's recent peak speed.
    envelope: Vec<f64>,
    /// Settle keys are armed until a key is offered, and re-armed when the speed rises
    /// `need` above that key's speed: that speed while disarmed, NaN while armed (a key's
    /// speed is never NaN: every test that makes one fails on NaN).
    rearm: Vec<f64>,
    /// The first frame at which either gap releases its pending event (`NONE`: neither holds one).
    due: Vec<usize>,
    /// Each lane's key gap and wall gap.
    gaps: Vec<[Gap; 2]>,
}

impl DetectorBank {
    pub fn new(p: DetectParams, lanes: usize) -> DetectorBank {
        let p = DetectParams {
            lookahead: p.lookahead.max(1),
            ..p
        };
        let cap = p.lookahead + 2;
        DetectorBank {
            p,
            lanes,
            ring: vec![0.0; cap * lanes],
            cap,
            head: 0,
            next: 0,
            envelope: vec![0.0; lanes],
            rearm: vec![f64::NAN; lanes],
            due: vec![NONE; lanes],
            gaps: vec![[Gap::EMPTY; 2]; lanes],
        }
    }

    /// Feeds the next frame's filtered row (one value per lane); appends decided events to
    /// `out`, lane by lane in lane order (each lane's in its detector's order).
    pub fn push(&mut self, y: &[f64], out: &mut Vec<JointEvent>) {
        let (n, cap) = (self.lanes, self.cap);
        debug_assert_eq!(y.len(), n);
        // Overwrite the oldest row; until the ring is full the oldest is row 0.
        let slot = if self.next < cap {
            self.next
        } else {
            let s = self.head;
            self.head = if self.head + 1 == cap {
                0
            } else {
                self.head + 1
            };
            s
        };
        self.ring[slot * n..(slot + 1) * n].copy_from_slice(y);
        let decay = self.p.envelope_decay;
        for (env, &v) in self.envelope.iter_mut().zip(y) {
            *env = v.max(*env * decay);
        }
        self.next += 1;
        let k = self.p.lookahead;
        if self.next < k + 2 {
            return;
        }
        let t = self.next - 1 - k;
        let head = self.head;
        let row = |i: usize| {
            let j = head + i;
            let r = if j >= cap { j - cap } else { j };
            r * n
        };
        let ring = &self.ring[..];
        let (ym, y0, y1) = (
            &ring[row(0)..row(0) + n],
            &ring[row(1)..row(1) + n],
            &ring[row(2)..row(2) + n],
        );
        let (e, gap) = (self.p.eps, self.p.min_gap);
        for l in 0..n {
            let (ym, y0, y1) = (ym[l], y0[l], y1[l]);
            let (a0, a1) = (y0 - ym, y1 - y0);
            let key_shape = key_shape(a0, a1, e);
            let wall_shape = wall_shape(a0, a1, e);
            let envelope = self.envelope[l];
            let need = self.p.min_rise.max(self.p.rise_frac * envelope);
            // Disarmed (not NaN) and risen enough: armed again.
            if y0 >= self.rearm[l] + need {
                self.rearm[l] = f64::NAN;
            }
            let maybe_settle = self.p.settle && self.rearm[l].is_nan() && a0 < -e;
            let mut offered = false;
            if key_shape || wall_shape || maybe_settle {
                // Scan y[t+1..=t+K] (rows 2..K+2) only as far as some test is still open:
                // `key` needs every value above y0, `settle` every value in [y0, y0 + need),
                // `wall` every value below y0. (NaN is skipped by all three, as
                // `f64::min`/`max` would skip it.) A test still open after the scan saw
                // every value, so its `lo`/`hi` are the run's.
                let mut key_open = key_shape;
                let mut settle_open = maybe_settle && envelope - y0 >= need;
                let mut wall_open = wall_shape;
                let mut lo = f64::INFINITY;
                let mut hi = f64::NEG_INFINITY;
                for i in 2..k + 2 {
                    if !(key_open || settle_open || wall_open) {
                        break;
                    }
                    let v = ring[row(i) + l];
                    lo = if v < lo { v } else { lo };
                    hi = if v > hi { v } else { hi };
                    key_open &= v > y0 || v.is_nan();
                    settle_open &= !(v < y0 || v - y0 >= need);
                    wall_open &= v < y0 || v.is_nan();
                }
                let key = key_open && hi - y0 >= need;
                let settle = !key && settle_open;
                let [keys, walls] = &mut self.gaps[l];
                if key || settle {
                    debug_assert!(!y0.is_nan());
                    self.rearm[l] = y0;
                    keys.offer(t, y0, gap, |a, b| a < b, EventKind::Key, l, out);
                    offered = true;
                }
                if wall_open && y0 - lo >= need {
                    walls.offer(t, y0, gap, |a, b| a > b, EventKind::Wall, l, out);
                    offered = true;
                }
            }
            if offered || t >= self.due[l] {
                let [keys, walls] = &mut self.gaps[l];
                keys.release(t, gap, EventKind::Key, l, out);
                walls.release(t, gap, EventKind::Wall, l, out);
                self.due[l] = keys.due(gap).min(walls.due(gap));
            }
        }
    }

    /// At the end of the stream: emits what the gaps were holding back, lane by lane (each
    /// lane's key, then its wall).
    pub fn finish(&mut self, out: &mut Vec<JointEvent>) {
        for (l, [keys, walls]) in self.gaps.iter_mut().enumerate() {
            keys.finish(EventKind::Key, l, out);
            walls.finish(EventKind::Wall, l, out);
        }
        self.due.iter_mut().for_each(|d| *d = NONE);
    }
}
