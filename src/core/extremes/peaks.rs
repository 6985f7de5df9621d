//! Prominent peaks of a curve (a corner or turn reading over time): the rule that makes a
//! peak an extreme ([`PeakRule`]), the streaming finder ([`PeakFinder`], read as the stop
//! finder reads a bottom, on the negated curve) and its batch form ([`peaks_batch`]).

use std::collections::VecDeque;

use super::{
    Reading, ENVELOPE_S, JUDGE_MIN_TURN_RAD, MIN_CORNER_BH, PEAK_DROP, PEAK_FRAC, TURN_DROP,
};
use crate::core::stops::{is_stop, side, Side};

/// What makes a peak of a corner or turn curve an extreme.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeakRule {
    /// Each side must fall to `value · (1 − drop)` before anything higher…
    pub drop: f64,
    /// …the peak must be at least this…
    pub floor: f64,
    /// …and this fraction of the curve's recent peak (an envelope decaying by `decay` a frame).
    pub frac: f64,
    pub decay: f64,
    /// How far each side is searched, in frames.
    pub reach_frames: usize,
}

impl PeakRule {
    /// The corner rule for a scale whose chord spans `half` frames each side.
    pub fn new(half: usize, frame_time: f64) -> PeakRule {
        PeakRule::of(Reading::Corner, half, frame_time)
    }

    /// The rule for `reading` at a scale whose chord spans `half` frames each side: corners
    /// against their recent peak (how far limbs go varies with the move), turns against
    /// [`JUDGE_MIN_TURN_RAD`] alone (an angle means the same in any move).
    pub fn of(reading: Reading, half: usize, frame_time: f64) -> PeakRule {
        let (drop, floor, frac) = match reading {
            Reading::Corner => (PEAK_DROP, MIN_CORNER_BH, PEAK_FRAC),
            Reading::Turn => (TURN_DROP, JUDGE_MIN_TURN_RAD, 0.0),
        };
        PeakRule {
            drop,
            floor,
            frac,
            decay: (-frame_time / ENVELOPE_S).exp(),
            reach_frames: 2 * half + 1,
        }
    }

    fn qualifies(&self, v: f64, env: f64) -> bool {
        v >= self.floor && v >= self.frac * env
    }
}

/// One side of a top `v`, read as the stop finder reads a bottom's on the negated curve
/// (negation is exact): `Rises` = falls to `need` before anything higher, `Lower` = something
/// higher comes first, `Flat` = neither within the values.
fn fall(values: impl Iterator<Item = f64>, v: f64, need: f64) -> Side {
    side(values.map(|x| -x), -v, -need)
}

/// Peaks of a whole curve by `rule` (the finder's rule, batch form: what [`PeakFinder`]
/// reports when its lookahead covers the reach).
pub fn peaks_batch(y: &[f64], rule: &PeakRule) -> Vec<usize> {
    let mut f = PeakFinder::new(*rule, rule.reach_frames);
    let mut out = Vec::new();
    for &v in y {
        f.push(v, &mut out);
    }
    f.finish(&mut out);
    out.sort_unstable();
    out
}

#[derive(Debug, Clone, Copy)]
struct Open {
    frame: usize,
    value: f64,
    need: f64,
    left: Side,
}

/// Prominent peaks of a curve as a stream: a peak is reported once its right side has
/// fallen enough, or stayed below it for the finder's lookahead.
#[derive(Debug, Clone)]
pub struct PeakFinder {
    rule: PeakRule,
    lookahead: usize,
    pub(super) recent: VecDeque<f64>,
    base: usize,
    open: Vec<Open>,
    env: f64,
}

impl PeakFinder {
    pub fn new(rule: PeakRule, lookahead: usize) -> PeakFinder {
        PeakFinder {
            lookahead: lookahead.clamp(1, rule.reach_frames.max(1)),
            rule,
            recent: VecDeque::with_capacity(rule.reach_frames + 2),
            base: 0,
            open: Vec::new(),
            env: 0.0,
        }
    }

    pub fn latency_frames(&self) -> usize {
        self.lookahead
    }

    /// Feeds the next value; appends the frames of peaks now confirmed.
    pub fn push(&mut self, y: f64, out: &mut Vec<usize>) {
        let i = self.base + self.recent.len();
        let lookahead = self.lookahead;
        self.open.retain(|c| {
            let right = if y > c.value {
                Side::Lower
            } else if y <= c.need {
                Side::Rises
            } else if i - c.frame >= lookahead {
                Side::Flat
            } else {
                return true;
            };
            if is_stop(c.left, right) {
                out.push(c.frame);
            }
            false
        });
        let len = self.recent.len();
        if len >= 2 {
            let (a, v) = (self.recent[len - 2], self.recent[len - 1]);
            // A top: strictly above its left neighbour, not below its right one.
            if v > a && v >= y && self.rule.qualifies(v, self.env) {
                let need = v * (1.0 - self.rule.drop);
                let lo = (len - 1).saturating_sub(self.rule.reach_frames);
                let left = fall(self.recent.range(lo..len - 1).rev().copied(), v, need);
                if left != Side::Lower {
                    let frame = i - 1;
                    if y <= need {
                        if is_stop(left, Side::Rises) {
                            out.push(frame);
                        }
                    } else {
                        self.open.push(Open {
                            frame,
                            value: v,
                            need,
                            left,
                        });
                    }
                }
            }
        }
        self.env = y.max(self.env * self.rule.decay);
        self.recent.push_back(y);
        if self.recent.len() > self.rule.reach_frames + 1 {
            self.recent.pop_front();
            self.base += 1;
        }
    }

    /// The curve ended: open peaks have a flat right side.
    pub fn finish(&mut self, out: &mut Vec<usize>) {
        for c in self.open.drain(..) {
            if is_stop(c.left, Side::Flat) {
                out.push(c.frame);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_streaming_finder_is_the_batch_rule() {
        let mut r = crate::core::XorShift(7);
        let y: Vec<f64> = (0..600)
            .map(|i| ((i as f64) * 0.21).sin().abs() * 0.05 + r.unit() * 0.004)
            .collect();
        let rule = PeakRule::new(5, 0.01);
        let batch = peaks_batch(&y, &rule);
        assert!(batch.len() > 20, "{}", batch.len());
        for &b in &batch {
            let lo = b.saturating_sub(rule.reach_frames);
            assert!(y[lo..b].iter().all(|&x| x <= y[b]), "{b}");
        }
    }
}
