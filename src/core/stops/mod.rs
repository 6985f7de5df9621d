//! Where a part of the body stops: the poses that must be drawn.
//!
//! Owns: the two views of how fast a part moves ([`View`]: its joints' rotation, the paper's
//! speed; and its *shape*, joint positions by forward kinematics relative to the body's
//! reference joint, in that joint's rotating frame), the time scales a stop is judged at
//! ([`SCALES_S`], 50–200 ms: a quick move stops at 50 ms where a 200 ms filter sees nothing,
//! and the reverse), the definition of a stop ([`StopRule`]: a prominent local minimum of a
//! view's speed smoothed at one scale), its batch form [`stops_batch`] (the judge of
//! `koma score`) and its streaming form [`StopFinder`] (what the pipeline keys on, live and
//! offline). The two agree exactly when the finder's lookahead covers the rule's reach; a
//! property test holds them to it.
//!
//! Pure: no I/O, no clocks; source time is frame index × frame time.

use glam::{DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::core::skeleton::{rotation_angle, Pose, Skeleton};

/// The time scales (seconds of centred smoothing) at which stops are judged and found.
pub const SCALES_S: [f64; 4] = [0.05, 0.1, 0.15, 0.2];

/// How far (seconds) a stop's prominence looks on each side for the speed it rises to.
pub const REACH_S: f64 = 0.5;

/// A stop must dip at least this fraction below the lower of the peaks around it.
pub const MIN_DIP: f64 = 0.25;

/// …and the speed must rise from it by at least this fraction of the part's recent peak.
pub const RISE_FRAC: f64 = 0.15;

/// The time constant (seconds) of that recent peak's decay.
pub const ENVELOPE_S: f64 = 1.0;

/// How a part's motion is seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum View {
    /// Sum over the part's joints of their local angular speed (rad/s).
    Rotation,
    /// Sum over the part's joints of the speed of their position relative to the reference
    /// joint, in its frame (body extents/s).
    Shape,
}

impl View {
    pub const ALL: [View; 2] = [View::Rotation, View::Shape];

    pub fn name(self) -> &'static str {
        match self {
            View::Rotation => "rotation",
            View::Shape => "shape",
        }
    }
}

/// Smoothing width in frames for a scale: odd (so the centred window has a centre), ≥ 1.
pub fn scale_frames(scale_s: f64, frame_time: f64) -> usize {
    let w = (scale_s / frame_time).round().max(1.0) as usize;
    w | 1
}

/// The reference joint of the shape view: the body's pelvis. From the first joint with
/// position channels (the one that travels: Hips, root; else the first joint), down any
/// chain of only children to the first joint the body branches at — so a static
/// `joint_Root` or scene node above the Hips (Bandai's takes, Unity and Mixamo exports) is
/// not the reference, and walking is not shape change there. A body that never branches
/// (a single chain) keeps the first joint.
pub fn reference_joint(sk: &Skeleton) -> usize {
    let mut r = sk.joints.iter().position(|j| j.has_position()).unwrap_or(0);
    let children = |p: usize| {
        sk.joints
            .iter()
            .enumerate()
            .filter(move |(_, j)| j.parent == Some(p))
            .map(|(i, _)| i)
    };
    let start = r;
    for _ in 0..sk.joints.len() {
        let mut c = children(r);
        match (c.next(), c.next()) {
            (Some(only), None) => r = only,
            (Some(_), Some(_)) => return r,
            // A chain that never branches: its first joint stays the reference.
            _ => return start,
        }
    }
    start
}

/// Joint positions relative to the reference joint, in its frame, in body extents; and the
/// local rotations — what both views and the score's errors are measured on.
#[derive(Debug, Clone, Default)]
pub struct BodyShape {
    /// Per joint, `R_ref⁻¹ · (p_j − p_ref) / extent`.
    pub rel: Vec<DVec3>,
}

/// Computes [`BodyShape`]s from poses.
#[derive(Clone)]
pub struct ShapeSolver {
    reference: usize,
    inv_extent: f64,
    world: Vec<DVec3>,
    world_rot: Vec<DQuat>,
}

impl ShapeSolver {
    pub fn new(sk: &Skeleton) -> ShapeSolver {
        ShapeSolver {
            reference: reference_joint(sk),
            inv_extent: 1.0 / sk.rest_extent().max(1e-9),
            world: Vec::with_capacity(sk.joints.len()),
            world_rot: Vec::with_capacity(sk.joints.len()),
        }
    }

    /// The world positions and rotations of the pose last shaped.
    pub fn world(&self) -> (&[DVec3], &[DQuat]) {
        (&self.world, &self.world_rot)
    }

    /// Fills `out` with the shape of `pose`.
    pub fn shape(&mut self, sk: &Skeleton, pose: &Pose, out: &mut BodyShape) {
        sk.world_transforms(pose, &mut self.world, &mut self.world_rot);
        let (p0, q0) = (self.world[self.reference], self.world_rot[self.reference]);
        // One matrix for the inverse rotation and the scale: 15 flops a joint, not ~30.
        let m = DMat3::from_quat(q0.conjugate()) * self.inv_extent;
        out.rel.resize(self.world.len(), DVec3::ZERO);
        for (r, &p) in out.rel.iter_mut().zip(&self.world) {
            *r = m * (p - p0);
        }
    }
}

/// Whether a skeleton has a shape to see: a hierarchy deeper than a root with every other
/// joint its direct child. A VMC stream is such a flat skeleton (each bone's local transform
/// under a common root, its real parent unknown), where forward kinematics places nothing
/// and the shape view would only cost time.
pub fn has_shape(sk: &Skeleton) -> bool {
    sk.joints.len() <= 2 || sk.joints.iter().skip(1).any(|j| j.parent != Some(0))
}

/// Per-frame raw speed of one part in both views, frame by frame.
#[derive(Clone)]
pub struct PartMeter {
    /// Per part: its joints (all of them, for the shape view) and its rotating joints.
    parts: Vec<(Vec<usize>, Vec<usize>)>,
    /// Whether the shape view is measured (see [`has_shape`]); its speed is 0 otherwise.
    shape: bool,
    solver: ShapeSolver,
    prev: Option<(Vec<DQuat>, BodyShape)>,
    /// The previous rotations in `prev` were not kept (the last push was given the speeds).
    stale: bool,
    cur: BodyShape,
    inv_dt: f64,
}

impl PartMeter {
    /// `parts[p]` = the joints of part `p` (skeleton indices).
    pub fn new(sk: &Skeleton, frame_time: f64, parts: &[Vec<usize>]) -> PartMeter {
        PartMeter {
            parts: parts
                .iter()
                .map(|js| {
                    let rot = js
                        .iter()
                        .copied()
                        .filter(|&j| sk.joints[j].has_rotation())
                        .collect();
                    (js.clone(), rot)
                })
                .collect(),
            shape: has_shape(sk),
            solver: ShapeSolver::new(sk),
            prev: None,
            stale: false,
            cur: BodyShape::default(),
            inv_dt: 1.0 / frame_time,
        }
    }

    /// Feeds one pose; writes `[rotation, shape]` speed of every part into `out`
    /// (`out[p]`). The first frame has no speed: `false` and `out` untouched.
    ///
    /// `rotation_speeds`, when the caller has them (the joint keyer's, skeleton order), are
    /// each joint's `angle(q[t-1]⁻¹ q[t]) / frame_time` for this frame: the same values this
    /// meter would compute, not computed twice.
    pub fn push(
        &mut self,
        sk: &Skeleton,
        pose: &Pose,
        rotation_speeds: Option<&[f64]>,
        out: &mut [[f64; 2]],
    ) -> bool {
        if self.shape {
            self.solver.shape(sk, pose, &mut self.cur);
        }
        let inv_dt = self.inv_dt;
        let shape_on = self.shape;
        // Speeds given until now and not on this frame (no caller does that): the previous
        // rotations were not kept, so this frame starts again, as the first one.
        if self.stale && rotation_speeds.is_none() {
            self.prev = None;
            self.stale = false;
        }
        let had = match &mut self.prev {
            Some((rots, shape)) => {
                for (p, (all, rot)) in self.parts.iter().enumerate() {
                    let r: f64 = match rotation_speeds {
                        Some(v) => rot.iter().map(|&j| v[j]).sum(),
                        None => rot
                            .iter()
                            .map(|&j| rotation_angle(rots[j], pose.rotations[j]) * inv_dt)
                            .sum(),
                    };
                    let s: f64 = if shape_on {
                        all.iter()
                            .map(|&j| (self.cur.rel[j] - shape.rel[j]).length())
                            .sum()
                    } else {
                        0.0
                    };
                    out[p] = [r, s * inv_dt];
                }
                // Given the speeds, the previous rotations are not read: they are kept only
                // while the meter computes the speeds itself (saves writing every joint's
                // rotation a frame; `stale` says they were not kept).
                if rotation_speeds.is_none() {
                    rots.copy_from_slice(&pose.rotations);
                }
                self.stale = rotation_speeds.is_some();
                std::mem::swap(shape, &mut self.cur);
                true
            }
            None => {
                self.prev = Some((pose.rotations.clone(), std::mem::take(&mut self.cur)));
                false
            }
        };
        had
    }
}

/// What makes a local minimum of smoothed speed a stop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StopRule {
    /// The speed must rise, on both sides within `reach_frames`, to at least
    /// `value / (1 − min_dip)` (a dip of `min_dip` below the lower of the two peaks).
    pub min_dip: f64,
    /// …and by at least this much (the view's units): noise in a still hold is not a stop…
    pub min_rise: f64,
    /// …nor by less than this fraction of the curve's recent peak (an envelope that decays
    /// by `decay` per frame): a part's small wiggles between its real moves are not stops.
    pub rise_frac: f64,
    pub decay: f64,
    /// How far each side is searched, in frames.
    pub reach_frames: usize,
}

impl StopRule {
    /// The rule at a frame time, with a floor for the part's size (`joints` in it).
    pub fn new(view: View, joints: usize, frame_time: f64) -> StopRule {
        // 0.05 rad/s per joint (3°/s) or 0.005 extents/s per joint: far below any visible
        // motion, above the jitter left after the smallest smoothing.
        let per_joint = match view {
            View::Rotation => 0.05,
            View::Shape => 0.005,
        };
        StopRule {
            min_dip: MIN_DIP,
            min_rise: per_joint * joints.max(1) as f64,
            rise_frac: RISE_FRAC,
            decay: (-frame_time / ENVELOPE_S).exp(),
            reach_frames: ((REACH_S / frame_time).round() as usize).max(1),
        }
    }

    /// The speed a side must reach for a minimum of `v` to be a stop, with the curve's
    /// envelope `env` at the minimum.
    fn needed(&self, v: f64, env: f64) -> f64 {
        (v / (1.0 - self.min_dip)).max(v + self.min_rise.max(self.rise_frac * env))
    }

    /// The envelope after `y`, from the one before it.
    fn envelope(&self, before: f64, y: f64) -> f64 {
        y.max(before * self.decay)
    }
}

/// Centred mean of width `w` (odd), truncated at the ends: [`CentredMean`] run over the
/// whole curve, so the judge and the streaming finder see the same values bit for bit.
pub fn smooth(x: &[f64], w: usize) -> Vec<f64> {
    let mut m = CentredMean::new(w);
    let mut out: Vec<f64> = x.iter().filter_map(|&v| m.push(v)).collect();
    while let Some(y) = m.flush() {
        out.push(y);
    }
    out
}

/// A centred mean as a stream: `push(x[s])` returns the value for frame `s − w/2` once it
/// exists; `flush` the last ones. A running sum, re-added from scratch once per lap so it
/// cannot drift, and exactly 0 over a window of zeros: a still hold smooths to exactly 0 (a
/// residue would move a settle's minimum into the hold).
#[derive(Debug, Clone)]
pub struct CentredMean {
    half: usize,
    /// The last `2·half + 1` inputs, oldest first; `first` is the frame of the front.
    ring: std::collections::VecDeque<f64>,
    first: usize,
    pushed: usize,
    next_out: usize,
    /// Sum and count of nonzero values of `ring[lo..hi]`, the window last output.
    sum: f64,
    nonzero: usize,
    lo: usize,
    hi: usize,
    since_resum: usize,
}

impl CentredMean {
    pub fn new(w: usize) -> CentredMean {
        let half = w / 2;
        CentredMean {
            half,
            ring: std::collections::VecDeque::with_capacity(2 * half + 2),
            first: 0,
            pushed: 0,
            next_out: 0,
            sum: 0.0,
            nonzero: 0,
            lo: 0,
            hi: 0,
            since_resum: 0,
        }
    }

    /// Frames between an input and the output for the same frame.
    pub fn lag(&self) -> usize {
        self.half
    }

    fn at(&self, frame: usize) -> f64 {
        self.ring[frame - self.first]
    }

    /// The mean over frames `[t − half, t + half]` that exist, moving the window there.
    fn mean_for(&mut self, t: usize) -> f64 {
        let lo = t.saturating_sub(self.half);
        let hi = (t + self.half + 1).min(self.pushed);
        while self.hi < hi {
            let x = self.at(self.hi);
            self.sum += x;
            self.nonzero += usize::from(x != 0.0);
            self.hi += 1;
        }
        while self.lo < lo {
            let x = self.at(self.lo);
            self.sum -= x;
            self.nonzero -= usize::from(x != 0.0);
            self.lo += 1;
        }
        self.since_resum += 1;
        if self.since_resum > 2 * self.half {
            self.sum = (self.lo..self.hi).map(|k| self.at(k)).sum();
            self.since_resum = 0;
        }
        if self.nonzero == 0 {
            0.0
        } else {
            self.sum / (hi - lo) as f64
        }
    }

    pub fn push(&mut self, x: f64) -> Option<f64> {
        self.ring.push_back(x);
        self.pushed += 1;
        let out = (self.pushed > self.next_out + self.half).then(|| {
            let y = self.mean_for(self.next_out);
            self.next_out += 1;
            y
        });
        // Keep what the next window needs: from `next_out − half` on.
        while self.first < self.lo {
            self.ring.pop_front();
            self.first += 1;
        }
        out
    }

    pub fn flush(&mut self) -> Option<f64> {
        if self.next_out >= self.pushed {
            return None;
        }
        let y = self.mean_for(self.next_out);
        self.next_out += 1;
        Some(y)
    }
}

/// Whether `y[i]` is a bottom of the curve: a strict local minimum, or the first or the last
/// frame of a flat bottom (where a move settles into a hold, and where the next one starts).
fn is_bottom(before: f64, v: f64, after: f64) -> bool {
    (before > v && after >= v) || (before >= v && after > v)
}

/// How one side of a bottom `v` looks: `Rises` to the needed speed before anything lower;
/// `Flat`: nothing lower and not risen enough within the reach (or to the end of the
/// take); `Lower`: something lower comes first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Side {
    Rises,
    Flat,
    Lower,
}

pub(crate) fn side(values: impl Iterator<Item = f64>, v: f64, need: f64) -> Side {
    for x in values {
        if x < v {
            return Side::Lower;
        }
        if x >= need {
            return Side::Rises;
        }
    }
    Side::Flat
}

/// Both sides make a stop when one rises and the other rises or is flat: a dip between two
/// moves, a move that comes to rest (flat after), a move that starts from rest (flat before).
pub(crate) fn is_stop(left: Side, right: Side) -> bool {
    matches!(
        (left, right),
        (Side::Rises, Side::Rises) | (Side::Rises, Side::Flat) | (Side::Flat, Side::Rises)
    )
}

/// The stops of a smoothed speed curve: bottoms `i` (not the first or last frame) where,
/// looking `reach_frames` each way, one side rises to the rule's needed speed before anything
/// lower and the other does too or stays flat (nothing lower; to the take's end at most).
pub fn stops_batch(y: &[f64], rule: &StopRule) -> Vec<usize> {
    let n = y.len();
    let mut out = Vec::new();
    let mut env = Vec::with_capacity(n);
    for (i, &x) in y.iter().enumerate() {
        env.push(rule.envelope(if i == 0 { 0.0 } else { env[i - 1] }, x));
    }
    let r = rule.reach_frames;
    for i in 1..n.saturating_sub(1) {
        let v = y[i];
        if !is_bottom(y[i - 1], v, y[i + 1]) {
            continue;
        }
        let need = rule.needed(v, env[i]);
        let left = side(y[i.saturating_sub(r)..i].iter().rev().copied(), v, need);
        let right = side(y[i + 1..(i + 1 + r).min(n)].iter().copied(), v, need);
        if is_stop(left, right) {
            out.push(i);
        }
    }
    out
}

/// One candidate the finder is watching: a bottom whose right side is still open.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    frame: usize,
    value: f64,
    /// The speed that confirms it.
    need: f64,
    left: Side,
}

/// The streaming form of [`stops_batch`] for one curve: values in frame order; a stop is
/// reported once its right side has risen enough, or stayed flat for the finder's lookahead
/// (so its latency is bounded). Memory: a ring of `reach_frames` values.
#[derive(Debug, Clone)]
pub struct StopFinder {
    rule: StopRule,
    /// Frames after a candidate within which it is decided (≤ the rule's reach).
    lookahead: usize,
    /// The last `reach_frames + 1` values, oldest first; `base` is the frame of the front.
    recent: std::collections::VecDeque<f64>,
    base: usize,
    open: Vec<Candidate>,
    /// The envelope up to the newest value.
    env: f64,
}

impl StopFinder {
    pub fn new(rule: StopRule) -> StopFinder {
        Self::with_lookahead(rule, rule.reach_frames)
    }

    /// A finder that decides a candidate at most `lookahead` frames after it (live: what the
    /// delay allows; a right side flat for `lookahead` frames counts as flat). The same as
    /// [`stops_batch`] when `lookahead ≥ reach_frames`.
    pub fn with_lookahead(rule: StopRule, lookahead: usize) -> StopFinder {
        StopFinder {
            lookahead: lookahead.clamp(1, rule.reach_frames.max(1)),
            rule,
            recent: std::collections::VecDeque::with_capacity(rule.reach_frames + 2),
            base: 0,
            open: Vec::new(),
            env: 0.0,
        }
    }

    pub fn rule(&self) -> &StopRule {
        &self.rule
    }

    /// Frames after a stop before it is surely reported.
    pub fn latency_frames(&self) -> usize {
        self.lookahead
    }

    /// Feeds the next value; appends the frames of stops now confirmed to `out`.
    pub fn push(&mut self, y: f64, out: &mut Vec<usize>) {
        let i = self.base + self.recent.len();
        let lookahead = self.lookahead;
        // (Most frames of most curves have no candidate open: no call then.)
        if !self.open.is_empty() {
            self.open.retain(|c| {
                let right = if y < c.value {
                    Side::Lower
                } else if y >= c.need {
                    Side::Rises
                } else if i - c.frame == lookahead {
                    Side::Flat
                } else {
                    return true;
                };
                if is_stop(c.left, right) {
                    out.push(c.frame);
                }
                false
            });
        }
        // The newest value is a bottom now that its right neighbour is known.
        let len = self.recent.len();
        if len >= 2 {
            let (a, v) = (self.recent[len - 2], self.recent[len - 1]);
            if is_bottom(a, v, y) {
                let need = self.rule.needed(v, self.env);
                let lo = (len - 1).saturating_sub(self.rule.reach_frames);
                let left = side(self.recent.range(lo..len - 1).rev().copied(), v, need);
                if left != Side::Lower {
                    let c = Candidate {
                        frame: i - 1,
                        value: v,
                        need,
                        left,
                    };
                    let right = if y >= need {
                        Some(Side::Rises)
                    } else if lookahead == 1 {
                        Some(Side::Flat)
                    } else {
                        None
                    };
                    match right {
                        Some(r) if is_stop(left, r) => out.push(c.frame),
                        Some(_) => {}
                        None => self.open.push(c),
                    }
                }
            }
        }
        self.env = self.rule.envelope(self.env, y);
        self.recent.push_back(y);
        if self.recent.len() > self.rule.reach_frames + 1 {
            self.recent.pop_front();
            self.base += 1;
        }
    }

    /// The curve ended: open candidates have a flat right side (nothing lower to the end;
    /// the last frame itself is never a stop, as in [`stops_batch`]).
    pub fn finish(&mut self, out: &mut Vec<usize>) {
        for c in self.open.drain(..) {
            if is_stop(c.left, Side::Flat) {
                out.push(c.frame);
            }
        }
    }
}

/// A stop found by the [`StopKeyer`]: which part, at which source frame, seen in which view
/// at which scale (index into [`SCALES_S`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Stop {
    pub part: usize,
    pub frame: usize,
    pub view: View,
    pub scale: usize,
}

/// One smoothed curve of one part: view × scale.
#[derive(Clone)]
struct Curve {
    part: usize,
    view: View,
    scale: usize,
    filter: CentredMean,
    finder: StopFinder,
}

impl Curve {
    fn feed(&mut self, y: f64, found: &mut Vec<usize>, out: &mut Vec<Stop>) {
        found.clear();
        self.finder.push(y, found);
        self.report(found, out);
    }

    fn report(&self, found: &[usize], out: &mut Vec<Stop>) {
        out.extend(found.iter().map(|&frame| Stop {
            part: self.part,
            frame,
            view: self.view,
            scale: self.scale,
        }));
    }
}

/// Every part's stops, in both views at every scale, frame by frame: [`PartMeter`] → a
/// centred moving average per scale (exact: it waits half its window) → a [`StopFinder`].
/// Offline and live drive it the same way; only the finder's lookahead differs.
#[derive(Clone)]
pub struct StopKeyer {
    meter: PartMeter,
    /// Per part: the mean rotation its joints have travelled since the first frame (radians),
    /// for the frames from `travel_base` on (bounded by the latency).
    travel: Vec<std::collections::VecDeque<f64>>,
    travel_base: usize,
    rot_joints: Vec<usize>,
    frame_time: f64,
    curves: Vec<Curve>,
    row: Vec<[f64; 2]>,
    frames_in: usize,
    lookahead: usize,
    max_lag: usize,
    found: Vec<usize>,
    finished: bool,
}

impl StopKeyer {
    /// `parts[p]` = the joints of part `p`; `lookahead_s` = how long after a stop the speed
    /// may take to rise enough (≤ [`REACH_S`]; the judge's rule uses [`REACH_S`]).
    pub fn new(sk: &Skeleton, frame_time: f64, parts: &[Vec<usize>], lookahead_s: f64) -> Self {
        let lookahead = ((lookahead_s.min(REACH_S) / frame_time).round() as usize).max(1);
        let mut curves = Vec::new();
        let views: &[View] = if has_shape(sk) {
            &View::ALL
        } else {
            &[View::Rotation]
        };
        for (p, joints) in parts.iter().enumerate() {
            for &view in views {
                let rot = joints.iter().filter(|&&j| sk.joints[j].has_rotation());
                let n = match view {
                    View::Rotation => rot.count(),
                    View::Shape => joints.len(),
                };
                let rule = StopRule::new(view, n, frame_time);
                for (si, &scale) in SCALES_S.iter().enumerate() {
                    curves.push(Curve {
                        part: p,
                        view,
                        scale: si,
                        filter: CentredMean::new(scale_frames(scale, frame_time)),
                        finder: StopFinder::with_lookahead(rule, lookahead),
                    });
                }
            }
        }
        StopKeyer {
            travel: vec![std::collections::VecDeque::from([0.0]); parts.len()],
            travel_base: 0,
            rot_joints: parts
                .iter()
                .map(|js| js.iter().filter(|&&j| sk.joints[j].has_rotation()).count())
                .collect(),
            frame_time,
            meter: PartMeter::new(sk, frame_time, parts),
            max_lag: curves.iter().map(|c| c.filter.lag()).max().unwrap_or(0),
            curves,
            row: vec![[0.0; 2]; parts.len()],
            frames_in: 0,
            lookahead,
            found: Vec::new(),
            finished: false,
        }
    }

    /// Frames from a stop until it is surely reported.
    pub fn latency_frames(&self) -> usize {
        self.max_lag + self.lookahead + 1
    }

    /// The last pushed pose's world transforms, when the shape view computed them.
    pub fn world(&self) -> Option<(&[DVec3], &[DQuat])> {
        (self.meter.shape && self.frames_in > 0).then(|| self.meter.solver.world())
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]): the parts' joint
    /// lists, each curve, the ends of its rings and its open candidates, each part's travel.
    pub fn hints(&self, h: &mut crate::core::Hints) {
        for (all, rot) in &self.meter.parts {
            h.note(all);
            h.note(rot);
        }
        h.note(&self.curves);
        for c in &self.curves {
            h.note_ends(&c.filter.ring);
            h.note_ends(&c.finder.recent);
            // (Read by the next push when any is open: its sample sat on their first load.)
            h.note(&c.finder.open);
        }
        for t in &self.travel {
            h.note_ends(t);
        }
    }

    /// Source frames up to which (inclusive) every stop has been reported; `None` before.
    /// A stop at frame `s` is reported by the push of frame `s + latency − 1` (its curve's
    /// value for `s + lookahead` needs half a window past it), so after `n` frames every
    /// stop up to `n − latency` is known.
    pub fn horizon(&self) -> Option<usize> {
        if self.finished {
            return Some(usize::MAX);
        }
        self.frames_in.checked_sub(self.latency_frames())
    }

    /// The mean rotation (radians per joint) part `p` has travelled from the first frame to
    /// `frame`, while the frame is recent enough to be held.
    pub fn travelled(&self, p: usize, frame: usize) -> Option<f64> {
        let i = frame.checked_sub(self.travel_base)?;
        self.travel[p].get(i).copied()
    }

    /// Feeds one pose (with the joints' rotation speeds, if known: see [`PartMeter::push`]);
    /// appends the stops now confirmed (any order) to `out`.
    pub fn push(
        &mut self,
        sk: &Skeleton,
        pose: &Pose,
        rotation_speeds: Option<&[f64]>,
        out: &mut Vec<Stop>,
    ) {
        self.frames_in += 1;
        if !self.meter.push(sk, pose, rotation_speeds, &mut self.row) {
            return;
        }
        let cap = 2 * self.latency_frames() + 4;
        for (p, t) in self.travel.iter_mut().enumerate() {
            let last = t.back().copied().unwrap_or(0.0);
            let n = self.rot_joints[p].max(1) as f64;
            t.push_back(last + self.row[p][0] * self.frame_time / n);
            if t.len() > cap {
                t.pop_front();
                if p == 0 {
                    self.travel_base += 1;
                }
            }
        }
        // speed[0] = speed[1]: the second frame feeds two values.
        let times = if self.frames_in == 2 { 2 } else { 1 };
        for _ in 0..times {
            for c in self.curves.iter_mut() {
                let x = self.row[c.part][c.view as usize];
                if let Some(y) = c.filter.push(x) {
                    c.feed(y, &mut self.found, out);
                }
            }
        }
    }

    /// The stream ended: the filters' last values, then the finders close.
    pub fn finish(&mut self, out: &mut Vec<Stop>) {
        if self.finished {
            return;
        }
        for c in self.curves.iter_mut() {
            while let Some(y) = c.filter.flush() {
                c.feed(y, &mut self.found, out);
            }
            self.found.clear();
            c.finder.finish(&mut self.found);
            c.report(&self.found, out);
        }
        self.finished = true;
    }
}

#[cfg(test)]
mod tests;
