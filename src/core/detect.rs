//! Key-frame (genga) and wall-frame detection on one joint's filtered speed.
//!
//! Owns: [`Rule`], [`DetectParams`] (in frames) and the streaming [`Detector`] — one ring
//! buffer of `K + 2` filtered speeds; a frame is decided `K` frames after it arrives. The
//! offline path feeds it a whole file and the live path feeds it frame by frame, so the two
//! cannot drift apart. [`detect_batch`] restates the same rule over a whole array; the tests
//! hold the two equal. The joint keyer runs all its joints' detectors as one bank
//! ([`crate::core::lanes::DetectorBank`]), held bit for bit equal to this one.
//!
//! The rule, with `a[t] = y[t] − y[t−1]` and zero tolerance `e`:
//! - candidate key: `(a[t] < −e ∧ a[t+1] > e) ∨ (|a[t]| ≤ e ∧ a[t+1] > e) ∨ (a[t] < −e ∧ |a[t+1]| ≤ e)`;
//!   a key if `y[t+i] > y[t]` for every i in 1..=K;
//! - wall: `(a[t] > e ∧ a[t+1] < −e) ∨ (a[t] > e ∧ |a[t+1]| ≤ e)` and `y[t+i] < y[t]` for
//!   i in 1..=K.
//!
//! [`Rule::Koma`] adds, on top: a minimum rise (the speed must rise, within the lookahead, by
//! at least `max(min_rise, rise_frac · envelope)` where `envelope` is the joint's recent
//! peak speed, decaying with a 1 s time constant; walls must fall by as much), and a minimum
//! gap between two keys (or two walls) of one joint — of two close ones the slower key (the
//! faster wall) is kept, so a key is final `K + gap` frames after it happened.
//!
//! Frames are indices of the filtered signal; the caller subtracts the filter's delay.

use serde::Serialize;

use crate::core::signal::ring_runs;

/// Which detection rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Rule {
    /// The paper's rule exactly; every extra off.
    Paper,
    /// The paper's rule plus minimum rise and minimum gap: keys an animator would call keys.
    #[default]
    Koma,
}

/// Detection parameters, in frames of one stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DetectParams {
    /// K: frames after a key that must all be faster (≥ 1).
    pub lookahead: usize,
    /// Zero tolerance on acceleration (speed units per frame).
    pub eps: f64,
    /// Minimum rise (fall, for walls) within the lookahead, in speed units.
    pub min_rise: f64,
    /// Minimum rise as a fraction of the joint's recent peak speed.
    pub rise_frac: f64,
    /// Minimum frames between two keys (two walls) of one joint; 0 = off.
    pub min_gap: usize,
    /// Per-frame decay of the peak envelope (`exp(-frame_time / 1 s)`).
    pub envelope_decay: f64,
    /// Koma rule: also key the frame where a motion settles into a hold (decelerating into
    /// the lookahead's minimum, then flat), once per hold: after any key the joint must
    /// speed up by the minimum rise again before it can settle again.
    pub settle: bool,
}

impl DetectParams {
    /// The paper's rule: only K and e.
    pub fn paper(lookahead: usize, eps: f64) -> DetectParams {
        DetectParams {
            lookahead: lookahead.max(1),
            eps,
            min_rise: 0.0,
            rise_frac: 0.0,
            min_gap: 0,
            envelope_decay: 0.0,
            settle: false,
        }
    }

    /// Frames after an event happened until the detector has decided it.
    pub fn latency_frames(&self) -> usize {
        self.lookahead + self.min_gap
    }
}

/// Whether an event is a key or a wall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    Key,
    Wall,
}

/// One detected key or wall: frame index (of the filtered signal) and filtered speed there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Event {
    pub kind: EventKind,
    pub frame: usize,
    pub speed: f64,
}

/// The paper's key pattern on accelerations `a0 = a[t]`, `a1 = a[t+1]`: decelerating →
/// accelerating, constant → accelerating, decelerating → constant. Written as the rule
/// reads, not minimised.
#[allow(clippy::nonminimal_bool)]
#[inline]
pub fn key_shape(a0: f64, a1: f64, e: f64) -> bool {
    (a0 < -e && a1 > e) || (a0.abs() <= e && a1 > e) || (a0 < -e && a1.abs() <= e)
}

/// The wall pattern: accelerating → decelerating, accelerating → constant.
#[allow(clippy::nonminimal_bool)]
#[inline]
pub fn wall_shape(a0: f64, a1: f64, e: f64) -> bool {
    (a0 > e && a1 < -e) || (a0 > e && a1.abs() <= e)
}

/// Holds back an event until no slower (key) / faster (wall) one can replace it.
#[derive(Debug, Clone, Default)]
struct Gap {
    pending: Option<(usize, f64)>,
    last: Option<usize>,
}

impl Gap {
    /// Offers a new event at frame `t`; `better(a, b)` says `a` beats `b`.
    fn offer(
        &mut self,
        t: usize,
        y: f64,
        gap: usize,
        better: fn(f64, f64) -> bool,
        kind: EventKind,
        out: &mut Vec<Event>,
    ) {
        if gap == 0 {
            out.push(Event {
                kind,
                frame: t,
                speed: y,
            });
            return;
        }
        self.release(t, gap, kind, out);
        if let Some(last) = self.last {
            if t < last + gap {
                return;
            }
        }
        match self.pending {
            Some((_, py)) if !better(y, py) => {}
            _ => self.pending = Some((t, y)),
        }
    }

    /// Emits the pending event once frame `now` is a gap past it.
    fn release(&mut self, now: usize, gap: usize, kind: EventKind, out: &mut Vec<Event>) {
        if let Some((p, py)) = self.pending {
            if now >= p + gap {
                out.push(Event {
                    kind,
                    frame: p,
                    speed: py,
                });
                self.last = Some(p);
                self.pending = None;
            }
        }
    }

    fn finish(&mut self, kind: EventKind, out: &mut Vec<Event>) {
        if let Some((p, py)) = self.pending.take() {
            out.push(Event {
                kind,
                frame: p,
                speed: py,
            });
            self.last = Some(p);
        }
    }
}

/// The streaming detector for one joint.
pub struct Detector {
    p: DetectParams,
    /// The last `K + 2` values, y[t-1], y[t], …, y[t+K] once full; `head` is the oldest.
    ring: Box<[f64]>,
    head: usize,
    /// Index of the next value pushed.
    next: usize,
    envelope: f64,
    keys: Gap,
    walls: Gap,
    /// Settle keys are armed until a key is offered, and re-armed when the speed rises
    /// `need` above that key's speed.
    armed: bool,
    last_key_speed: f64,
}

impl Detector {
    pub fn new(p: DetectParams) -> Detector {
        let p = DetectParams {
            lookahead: p.lookahead.max(1),
            ..p
        };
        Detector {
            ring: vec![0.0; p.lookahead + 2].into_boxed_slice(),
            head: 0,
            p,
            next: 0,
            envelope: 0.0,
            keys: Gap::default(),
            walls: Gap::default(),
            armed: true,
            last_key_speed: 0.0,
        }
    }

    pub fn params(&self) -> &DetectParams {
        &self.p
    }

    /// Feeds filtered speed `y` of the next frame; appends decided events to `out`.
    pub fn push(&mut self, y: f64, out: &mut Vec<Event>) {
        // Overwrite the oldest slot; until the ring is full the oldest is slot 0.
        let cap = self.ring.len();
        if self.next < cap {
            self.ring[self.next] = y;
        } else {
            self.ring[self.head] = y;
            self.head = if self.head + 1 == cap {
                0
            } else {
                self.head + 1
            };
        }
        self.envelope = y.max(self.envelope * self.p.envelope_decay);
        self.next += 1;
        let k = self.p.lookahead;
        if self.next < k + 2 {
            return;
        }
        let t = self.next - 1 - k;
        let (ring, head) = (&self.ring, self.head);
        let at = |i: usize| {
            let j = head + i;
            ring[if j >= cap { j - cap } else { j }]
        };
        let (ym, y0, y1) = (at(0), at(1), at(2));
        let e = self.p.eps;
        let (a0, a1) = (y0 - ym, y1 - y0);
        let key_shape = key_shape(a0, a1, e);
        let wall_shape = wall_shape(a0, a1, e);
        let need = self.p.min_rise.max(self.p.rise_frac * self.envelope);
        if !self.armed && y0 >= self.last_key_speed + need {
            self.armed = true;
        }
        let maybe_settle = self.p.settle && self.armed && a0 < -e;
        if !(key_shape || wall_shape || maybe_settle) {
            self.keys.release(t, self.p.min_gap, EventKind::Key, out);
            self.walls.release(t, self.p.min_gap, EventKind::Wall, out);
            return;
        }
        // Scan y[t+1..=t+K] (ring positions 2..K+2, at most two contiguous runs) only as far
        // as some test is still open: `key` needs every value above y0, `settle` every value
        // in [y0, y0 + need), `wall` every value below y0. (NaN is skipped by all three, as
        // `f64::min`/`max` would skip it.) A test still open after the scan saw every value,
        // so its `lo`/`hi` are the run's.
        let (a, b) = ring_runs(&ring[head..], &ring[..head], 2..k + 2);
        let mut key_open = key_shape;
        let mut settle_open = maybe_settle && self.envelope - y0 >= need;
        let mut wall_open = wall_shape;
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for &v in a.iter().chain(b) {
            if !(key_open || settle_open || wall_open) {
                break;
            }
            lo = if v < lo { v } else { lo };
            hi = if v > hi { v } else { hi };
            key_open &= v > y0 || v.is_nan();
            settle_open &= !(v < y0 || v - y0 >= need);
            wall_open &= v < y0 || v.is_nan();
        }
        let key = key_open && hi - y0 >= need;
        let settle = !key && settle_open;
        if key || settle {
            self.armed = false;
            self.last_key_speed = y0;
            self.keys
                .offer(t, y0, self.p.min_gap, |a, b| a < b, EventKind::Key, out);
        }
        if wall_open && y0 - lo >= need {
            self.walls
                .offer(t, y0, self.p.min_gap, |a, b| a > b, EventKind::Wall, out);
        }
        self.keys.release(t, self.p.min_gap, EventKind::Key, out);
        self.walls.release(t, self.p.min_gap, EventKind::Wall, out);
    }

    /// At the end of the stream: emits what the gap was holding back.
    pub fn finish(&mut self, out: &mut Vec<Event>) {
        self.keys.finish(EventKind::Key, out);
        self.walls.finish(EventKind::Wall, out);
    }

    /// Forgets everything (a stream restart).
    pub fn reset(&mut self) {
        self.head = 0;
        self.next = 0;
        self.envelope = 0.0;
        self.keys = Gap::default();
        self.walls = Gap::default();
        self.armed = true;
        self.last_key_speed = 0.0;
    }
}

/// The same rule over a whole array, written as the definition reads. Returns (keys, walls).
pub fn detect_batch(y: &[f64], p: &DetectParams) -> (Vec<usize>, Vec<usize>) {
    let k = p.lookahead.max(1);
    let e = p.eps;
    let mut env = vec![0.0; y.len()];
    let mut acc = 0.0f64;
    for (i, &v) in y.iter().enumerate() {
        acc = v.max(acc * p.envelope_decay);
        env[i] = acc;
    }
    let mut key_cands = Vec::new();
    let mut wall_cands = Vec::new();
    let (mut armed, mut last_key_speed) = (true, 0.0);
    for t in 1..y.len() {
        if t + k >= y.len() {
            break;
        }
        let (a0, a1) = (y[t] - y[t - 1], y[t + 1] - y[t]);
        let ahead = &y[t + 1..=t + k];
        let need = p.min_rise.max(p.rise_frac * env[t + k]);
        let lo = ahead.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = ahead.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        if !armed && y[t] >= last_key_speed + need {
            armed = true;
        }
        let key = key_shape(a0, a1, e) && lo > y[t] && hi - y[t] >= need;
        let settle = p.settle
            && armed
            && !key
            && a0 < -e
            && lo >= y[t]
            && hi - y[t] < need
            && env[t + k] - y[t] >= need;
        if key || settle {
            armed = false;
            last_key_speed = y[t];
            key_cands.push(t);
        }
        if wall_shape(a0, a1, e) && hi < y[t] && y[t] - lo >= need {
            wall_cands.push(t);
        }
    }
    let thin = |c: Vec<usize>, slower_wins: bool| -> Vec<usize> {
        if p.min_gap == 0 {
            return c;
        }
        // Walk the candidates: a pending one is replaced by a better one inside its gap,
        // and nothing closer than the gap to the last kept one survives.
        let mut kept: Vec<usize> = Vec::new();
        let mut pending: Option<usize> = None;
        for t in c {
            if let Some(pd) = pending {
                if t >= pd + p.min_gap {
                    kept.push(pd);
                    pending = None;
                }
            }
            if kept.last().is_some_and(|&l| t < l + p.min_gap) {
                continue;
            }
            pending = match pending {
                Some(pd) => {
                    let better = if slower_wins {
                        y[t] < y[pd]
                    } else {
                        y[t] > y[pd]
                    };
                    Some(if better { t } else { pd })
                }
                None => Some(t),
            };
        }
        kept.extend(pending);
        kept
    };
    (thin(key_cands, true), thin(wall_cands, false))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(y: &[f64], p: DetectParams) -> (Vec<usize>, Vec<usize>) {
        let mut d = Detector::new(p);
        let mut ev = Vec::new();
        for &v in y {
            d.push(v, &mut ev);
        }
        d.finish(&mut ev);
        let keys = ev
            .iter()
            .filter(|e| e.kind == EventKind::Key)
            .map(|e| e.frame)
            .collect();
        let walls = ev
            .iter()
            .filter(|e| e.kind == EventKind::Wall)
            .map(|e| e.frame)
            .collect();
        (keys, walls)
    }

    #[test]
    fn finds_a_minimum_and_a_peak() {
        // Slows to a stop at 3, speeds up to a peak at 8, slows again.
        let y = [
            5.0, 4.0, 2.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.5, 1.2,
        ];
        let (k, w) = stream(&y, DetectParams::paper(3, 0.0));
        assert_eq!(k, vec![3]);
        assert_eq!(w, vec![8]);
    }

    #[test]
    fn persistence_rejects_a_short_dip() {
        let y = [5.0, 4.0, 3.0, 4.0, 2.9, 5.0, 6.0, 7.0];
        let (k, _) = stream(&y, DetectParams::paper(3, 0.0));
        assert_eq!(k, vec![4]);
    }

    #[test]
    fn gap_keeps_the_slower_key() {
        let y = [
            5.0, 3.0, 1.0, 3.0, 4.0, 5.0, 0.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0,
        ];
        let mut p = DetectParams::paper(2, 0.0);
        p.min_gap = 6;
        let (k, _) = stream(&y, p);
        assert_eq!(k, vec![6]);
        assert_eq!(detect_batch(&y, &p).0, vec![6]);
    }
}
