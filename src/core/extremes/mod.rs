//! Where a part's path turns: its extremes — the far end of a punch, the top of a swing, a
//! foot at its most forward — the other poses an animator keys besides the stops, often at
//! full speed where speed has no minimum at all.
//!
//! Owns: the body's *limb points* ([`limb_points`]: head, hands, elbows, knees and feet,
//! found by name, else every joint), their path ([`PathSolver`]: positions relative to the
//! pelvis in the body's heading frame — rotated only by the pelvis's turn about the up axis
//! — in body heights), the time scales extremes are found at ([`EXTREME_SCALES_S`], the
//! width of the window a turn is judged over, 100–400 ms), and three readings of "the path
//! turns" over a chord from `t − h` to `t + h`:
//! - **corner** ([`corner`]): how far the path at `t` strays from the chord — per point the
//!   distance to the chord segment plus, per axis of the heading frame, how far the point
//!   pokes past both chord ends (a reversal of that coordinate) — the mean over the points;
//! - **turn** ([`turn`]): the angle between the whole pose vector's move into `t` and out of
//!   it, while the body moves at least [`JUDGE_MIN_MOVE_BH`];
//! - two more for checking only, each with its own thresholds: per-point turns
//!   ([`point_turns_batch`]: any one limb point's own path turns by 60°) and reversals
//!   ([`reversals_batch`]: a coordinate of a limb point stands out of both chord ends by 3 %
//!   of body height).
//!
//! The pipeline keys prominent peaks of both the corner and the turn curves ([`PeakRule`],
//! [`PeakFinder`], streaming like the stop finder; [`ExtremeKeyer`]): the corner weighs a
//! turn by how far the limbs go, the turn by how sharply the whole pose changes direction,
//! and neither alone holds up under the other readings. `koma score` judges with the turn
//! reading in batch form ([`turns_batch`]: local maxima of at least [`JUDGE_MIN_TURN_RAD`],
//! non-maximum suppression instead of prominence); the other two readings check that the
//! keying is not tuned to that one definition (`koma score --extremes-reading`).
//!
//! Here: the constants, the corner and the turn, and the keyer. In modules of their own:
//! `path` (the limb points, the body height and the [`PathSolver`]), `peaks` (the
//! [`PeakRule`] and [`PeakFinder`]) and `readings` (the batch readings that judge).
//!
//! Pure: no I/O, no clocks; source time is frame index × frame time.

use std::collections::VecDeque;

use glam::{DQuat, DVec3};

use crate::core::skeleton::{Pose, Skeleton};

mod path;
mod peaks;
mod readings;
pub use path::{body_height, limb_points, PathSolver};
pub use peaks::{peaks_batch, PeakFinder, PeakRule};
pub use readings::{point_turns_batch, reversals_batch, turns_batch};

/// Widths (seconds) of the windows over which a turn is judged: the chord spans half of it
/// on each side of the frame.
pub const EXTREME_SCALES_S: [f64; 3] = [0.1, 0.2, 0.4];

/// A corner peak must stand out of the valleys on both sides: fall by this fraction of
/// itself…
pub const PEAK_DROP: f64 = 0.3;

/// A turn peak must fall by this fraction of itself on both sides (and be at least
/// [`JUDGE_MIN_TURN_RAD`]): angles are already normalised, so a shallow dip between two
/// sharp turns separates them.
pub const TURN_DROP: f64 = 0.1;

/// …and reach this fraction of the curve's recent peak (decaying over [`ENVELOPE_S`]).
pub const PEAK_FRAC: f64 = 0.2;

/// The time constant (seconds) of that recent peak's decay.
pub const ENVELOPE_S: f64 = 1.5;

/// The smallest corner (body heights, per limb point) that counts: a still hold's jitter is
/// far below it.
pub const MIN_CORNER_BH: f64 = 0.002;

/// The fewest limb points a part needs for its extremes to be keyed.
pub const MIN_PART_POINTS: usize = 2;

/// The most a keyer's path ring may hold (bytes): a stream at a hostile rate keeps its
/// slowest scales only as far as they fit (a 400 ms chord at 10 kHz is 8,001 frames).
pub const MAX_PATH_BYTES: usize = 1 << 20;

/// The most limb points a keyer follows: a skeleton with no named limbs uses every joint,
/// and one of hundreds (a 512-joint stream) is keyed at its stops only.
pub const MAX_KEYER_POINTS: usize = 64;

/// How long (seconds) the path is kept after its chords need it, so the pipeline can ask how
/// far a part moved since its last key ([`ExtremeKeyer::moved`]).
pub const MOVED_HISTORY_S: f64 = 0.5;

/// The smallest direction change of the pose path that makes an extreme (the turn reading).
pub const JUDGE_MIN_TURN_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// The smallest displacement (body heights, RMS over the limb points, on the larger side of
/// the turn) for the body to count as moving there (the turn reading).
pub const JUDGE_MIN_MOVE_BH: f64 = 0.01;

/// Half a scale's window in frames (at least one).
pub fn half_frames(scale_s: f64, frame_time: f64) -> usize {
    ((scale_s * 0.5 / frame_time).round() as usize).max(1)
}
/// Distance from `x` to the segment `a`–`b`.
fn segment_distance(x: DVec3, a: DVec3, b: DVec3) -> f64 {
    let ab = b - a;
    let l2 = ab.length_squared();
    let t = if l2 > 0.0 {
        ((x - a).dot(ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (x - (a + ab * t)).length()
}

/// The finder's corner of the path at a frame, from each point before (`a`), at (`x`) and
/// after (`b`): per point, its distance to the chord plus how far each coordinate pokes
/// past both chord ends; the mean over the points (body heights).
pub fn corner(points: impl ExactSizeIterator<Item = (DVec3, DVec3, DVec3)>) -> f64 {
    let n = points.len().max(1) as f64;
    let mut s = 0.0;
    for (pa, px, pb) in points {
        s += segment_distance(px, pa, pb);
        for k in 0..3 {
            let (u, v, w) = (pa[k], px[k], pb[k]);
            s += (v - u).min(v - w).max(0.0) + (u - v).min(w - v).max(0.0);
        }
    }
    s / n
}

/// The turn of the whole pose path at a frame, from each point before (`a`), at (`x`) and
/// after (`b`): the angle (radians) between the pose vector's move into `x` and out of it;
/// 0 where the larger move is under [`JUDGE_MIN_MOVE_BH`] (RMS over the points).
pub fn turn(points: impl ExactSizeIterator<Item = (DVec3, DVec3, DVec3)>) -> f64 {
    let n = points.len().max(1) as f64;
    let (mut d1, mut d2, mut dot) = (0.0, 0.0, 0.0);
    for (pa, px, pb) in points {
        let (u, v) = (px - pa, pb - px);
        d1 += u.length_squared();
        d2 += v.length_squared();
        dot += u.dot(v);
    }
    let moved = (d1.max(d2) / n).sqrt();
    if moved < JUDGE_MIN_MOVE_BH || d1 <= 0.0 || d2 <= 0.0 {
        return 0.0;
    }
    (dot / (d1 * d2).sqrt()).clamp(-1.0, 1.0).acos()
}

/// Which curve a finder reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reading {
    /// [`corner`], body heights.
    Corner,
    /// [`turn`], radians.
    Turn,
}

impl Reading {
    fn value(self, points: impl ExactSizeIterator<Item = (DVec3, DVec3, DVec3)>) -> f64 {
        match self {
            Reading::Corner => corner(points),
            Reading::Turn => turn(points),
        }
    }
}

/// An extreme found by the [`ExtremeKeyer`]: which part, at which source frame, at which
/// scale (index into [`EXTREME_SCALES_S`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Extreme {
    pub part: usize,
    pub frame: usize,
    pub scale: usize,
}

#[derive(Clone)]
struct Curve {
    reading: Reading,
    part: usize,
    scale: usize,
    half: usize,
    finder: PeakFinder,
}

/// Every part's extremes at every scale that fits its latency, frame by frame: the limb
/// points' path → the corner and the turn at each frame once `half` frames after it are
/// known → a [`PeakFinder`] each.
#[derive(Clone)]
pub struct ExtremeKeyer {
    solver: PathSolver,
    /// Per part: indices into the solver's points.
    parts: Vec<Vec<usize>>,
    /// The last frames' paths (all points), newest last; `base` is the frame of the front.
    ring: VecDeque<Vec<DVec3>>,
    base: usize,
    curves: Vec<Curve>,
    frames_in: usize,
    lookahead_lag: usize,
    found: Vec<usize>,
    spare: Vec<DVec3>,
    finished: bool,
    /// Frames of path held: the chords' and [`MOVED_HISTORY_S`] more.
    keep: usize,
}

impl ExtremeKeyer {
    /// `parts[p]` = the joints of part `p`. `max_latency` (frames): a scale is kept only if
    /// its chord's half plus at least one frame of lookahead fits in it, and its lookahead is
    /// what is left (live: what the delay allows; offline `usize::MAX`).
    pub fn new(
        sk: &Skeleton,
        frame_time: f64,
        parts: &[Vec<usize>],
        max_latency: usize,
    ) -> ExtremeKeyer {
        let solver = PathSolver::new(sk);
        let part_points: Vec<Vec<usize>> = parts
            .iter()
            .map(|js| {
                (0..solver.points().len())
                    .filter(|&k| js.contains(&solver.points()[k]))
                    .collect()
            })
            .collect();
        let mut curves = Vec::new();
        // What one frame of path costs, and how many frames the ring may hold.
        let frame_bytes = solver.points().len().max(1) * std::mem::size_of::<DVec3>();
        let max_frames = MAX_PATH_BYTES / frame_bytes;
        let too_many = solver.points().len() > MAX_KEYER_POINTS;
        for (p, pts) in part_points.iter().enumerate() {
            // A pose path needs a pose: a part with one limb point (a head alone) turns at
            // every nod, and is keyed at its stops only.
            if pts.len() < MIN_PART_POINTS || too_many {
                continue;
            }
            for (si, &scale) in EXTREME_SCALES_S.iter().enumerate() {
                let half = half_frames(scale, frame_time);
                let Some(room) = max_latency.checked_sub(half + 1) else {
                    continue;
                };
                if room < 1 || 2 * half + 1 > max_frames {
                    continue;
                }
                for reading in [Reading::Corner, Reading::Turn] {
                    let rule = PeakRule::of(reading, half, frame_time);
                    curves.push(Curve {
                        reading,
                        part: p,
                        scale: si,
                        half,
                        finder: PeakFinder::new(rule, room.min(rule.reach_frames)),
                    });
                }
            }
        }
        let max_half = curves.iter().map(|c| c.half).max().unwrap_or(0);
        let history = (MOVED_HISTORY_S / frame_time).ceil() as usize;
        let keep = (2 * max_half + 1 + history).min(max_frames.max(2 * max_half + 1));
        let lookahead_lag = curves
            .iter()
            .map(|c| c.half + c.finder.latency_frames())
            .max()
            .unwrap_or(0);
        ExtremeKeyer {
            solver,
            parts: part_points,
            ring: VecDeque::with_capacity(keep + 1),
            base: 0,
            curves,
            frames_in: 0,
            lookahead_lag,
            found: Vec::new(),
            spare: Vec::new(),
            finished: false,
            keep,
        }
    }

    /// How far part `p`'s limb points are at frame `b` from their places at frame `a` (body
    /// heights, mean over the points); `None` when either frame is not held (older than
    /// [`MOVED_HISTORY_S`] behind the chords, or not yet seen).
    pub fn moved(&self, p: usize, a: usize, b: usize) -> Option<f64> {
        let at = |f: usize| f.checked_sub(self.base).and_then(|i| self.ring.get(i));
        let (x, y) = (at(a)?, at(b)?);
        let pts = self.parts.get(p).filter(|v| !v.is_empty())?;
        Some(pts.iter().map(|&k| (x[k] - y[k]).length()).sum::<f64>() / pts.len() as f64)
    }

    /// The frames of path the ring may hold, and the bytes that is (at most
    /// [`MAX_PATH_BYTES`]).
    pub fn ring_capacity(&self) -> (usize, usize) {
        let points = self.solver.points().len();
        (self.keep, self.keep * points * std::mem::size_of::<DVec3>())
    }

    /// How many (part, scale, reading) curves are followed.
    pub fn curves(&self) -> usize {
        self.curves.len()
    }

    /// Frames from an extreme until it is surely reported.
    pub fn latency_frames(&self) -> usize {
        self.lookahead_lag + 1
    }

    /// Source frames up to which (inclusive) every extreme has been reported; `None` before.
    pub fn horizon(&self) -> Option<usize> {
        if self.finished {
            return Some(usize::MAX);
        }
        // As the stops' (`StopKeyer::horizon`): an extreme at `t` is reported by the push
        // of frame `t + latency − 1`.
        self.frames_in.checked_sub(self.latency_frames())
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        h.note(&self.curves);
        for c in &self.curves {
            h.note_ends(&c.finder.recent);
        }
        if let Some(last) = self.ring.back() {
            h.note(last);
        }
    }

    /// Curve `ci`'s value at frame `t` with chord ends `t − half` and `t + half` clamped
    /// into the frames held up to `last`.
    fn value_at(&self, ci: usize, t: usize, last: usize) -> f64 {
        let c = &self.curves[ci];
        let at = |f: usize| &self.ring[f.clamp(self.base, last) - self.base];
        let (a, x, b) = (at(t.saturating_sub(c.half)), at(t), at(t + c.half));
        c.reading
            .value(self.parts[c.part].iter().map(|&k| (a[k], x[k], b[k])))
    }

    fn feed(&mut self, ci: usize, t: usize, last: usize, out: &mut Vec<Extreme>) {
        let p = self.curves[ci].part;
        let y = self.value_at(ci, t, last);
        self.found.clear();
        self.curves[ci].finder.push(y, &mut self.found);
        let scale = self.curves[ci].scale;
        out.extend(self.found.iter().map(|&frame| Extreme {
            part: p,
            frame,
            scale,
        }));
    }

    /// Feeds one pose — with its world transforms when the caller has them (the stop keyer's
    /// shape view computes them for the same pose), else computed here — and appends the
    /// extremes now confirmed (any order).
    pub fn push(
        &mut self,
        sk: &Skeleton,
        pose: &Pose,
        world: Option<(&[DVec3], &[DQuat])>,
        out: &mut Vec<Extreme>,
    ) {
        if self.curves.is_empty() {
            self.frames_in += 1;
            return;
        }
        let mut v = std::mem::take(&mut self.spare);
        match world {
            Some((w, r)) => self.solver.path_from(sk, w, r, &mut v),
            None => self.solver.path(sk, pose, &mut v),
        }
        self.ring.push_back(v);
        let i = self.frames_in;
        self.frames_in += 1;
        for ci in 0..self.curves.len() {
            let half = self.curves[ci].half;
            if let Some(t) = i.checked_sub(half) {
                self.feed(ci, t, i, out);
            }
        }
        while self.ring.len() > self.keep {
            if let Some(old) = self.ring.pop_front() {
                self.spare = old;
            }
            self.base += 1;
        }
    }

    /// The stream ended: the last frames' corners (chords clamped to the last frame), then
    /// the finders close.
    pub fn finish(&mut self, out: &mut Vec<Extreme>) {
        if self.finished {
            return;
        }
        self.finished = true;
        let Some(last) = self.frames_in.checked_sub(1) else {
            return;
        };
        for ci in 0..self.curves.len() {
            let half = self.curves[ci].half;
            let start = self.frames_in.saturating_sub(half);
            for t in start..self.frames_in {
                self.feed(ci, t, last, out);
            }
            self.found.clear();
            self.curves[ci].finder.finish(&mut self.found);
            let (p, scale) = (self.curves[ci].part, self.curves[ci].scale);
            out.extend(self.found.iter().map(|&frame| Extreme {
                part: p,
                frame,
                scale,
            }));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_is_bounded_at_any_rate_and_size() {
        // The bundled walk at 120 fps holds every scale and half a second more.
        let m = crate::testing::cmu_take();
        let sk = &m.skeleton;
        let all: Vec<usize> = (0..sk.joints.len()).collect();
        let k = ExtremeKeyer::new(sk, m.frame_time, std::slice::from_ref(&all), usize::MAX);
        assert_eq!(k.curves(), 2 * EXTREME_SCALES_S.len());
        let (frames, bytes) = k.ring_capacity();
        assert!(
            frames >= 2 * half_frames(0.4, m.frame_time) + 1 + 60,
            "{frames}"
        );
        assert!(bytes < 64 << 10, "{bytes}");
        // At 10 kHz the ring stays within its cap, keeping the scales that fit.
        let k = ExtremeKeyer::new(sk, 1e-4, std::slice::from_ref(&all), usize::MAX);
        let (_, bytes) = k.ring_capacity();
        assert!(bytes <= MAX_PATH_BYTES, "{bytes}");
        assert!(k.curves() >= 2, "{}", k.curves());
        // A skeleton of 512 unnamed joints in a chain: too many points to follow.
        let mut text = String::from("HIERARCHY\nROOT j0\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n");
        for i in 1..512 {
            text.push_str(&format!(
                "JOINT j{i}\n{{\n OFFSET 0 1 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
            ));
        }
        text.push_str("End Site\n{\n OFFSET 0 1 0\n}\n");
        for _ in 0..512 {
            text.push_str("}\n");
        }
        let values = vec!["0"; 6 + 3 * 511].join(" ");
        text.push_str(&format!(
            "MOTION\nFrames: 1\nFrame Time: 0.0001\n{values}\n"
        ));
        let big = crate::bvh::parse(&text, "chain.bvh").unwrap();
        let all: Vec<usize> = (0..big.skeleton.joints.len()).collect();
        let k = ExtremeKeyer::new(&big.skeleton, 1e-4, &[all], usize::MAX);
        assert_eq!(k.curves(), 0);
        assert!(k.ring_capacity().1 <= MAX_PATH_BYTES);
    }

    #[test]
    fn a_straight_path_has_no_corner_a_reversal_has() {
        let p = |x: f64| DVec3::new(x, 0.0, 0.0);
        let one = |a, x, b| corner(std::iter::once((a, x, b)));
        assert_eq!(one(p(0.0), p(0.2), p(1.0)), 0.0);
        // Out to 1 and back to 0.4: the chord ends both behind the turn.
        let c = one(p(0.4), p(1.0), p(0.4));
        assert!((c - 1.2).abs() < 1e-12, "{c}");
        // A right angle: distance to the chord plus no reversal.
        let c = one(DVec3::ZERO, p(1.0), DVec3::new(1.0, 1.0, 0.0));
        assert!((c - 0.5f64.sqrt()).abs() < 1e-12, "{c}");
    }
}
