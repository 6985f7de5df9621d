//! Poses at a time, and the frames the drawings make — shared by the offline bake and the live
//! stream so the two cannot drift apart.
//!
//! Owns: [`FrameSource`] (frames by index: a whole [`Motion`](crate::bvh::Motion) or the live
//! pose history), [`values_at`] (the pose at a source time: the frame itself within 1e-9 of
//! a frame, else rotations slerped and translations lerped with Euler angles unwrapped
//! toward the earlier frame, so curves stay continuous in a DCC), and [`HeldDrawings`] (per
//! part, the drawing on screen at a grid frame, composed into one output frame).
//!
//! Pure: no I/O, no clocks.

use std::collections::VecDeque;
use std::ops::Range;

use crate::core::pipeline::Parts;
use crate::core::skeleton::{Pose, Skeleton};

/// Frames of channel values, by source frame index.
pub trait FrameSource {
    /// The frame indices that can be read (empty when there are none).
    fn available(&self) -> Range<usize>;
    /// Frame `k`'s channel values into `out` (cleared first); `k` is clamped to
    /// [`available`](FrameSource::available).
    fn frame_into(&self, k: usize, out: &mut Vec<f64>);
}

/// Reusable buffers for [`values_at`]: the two frames around a time and their poses.
#[derive(Debug, Default, Clone)]
pub struct SampleScratch {
    a: Vec<f64>,
    b: Vec<f64>,
    poses: [Pose; 3],
}

/// Channel values of `src` at source time `t` (seconds): the frame itself when `t` is within
/// 1e-9 frames of one, else `frac` of the way between the two frames around it (see
/// [`interpolate_values`]). Times outside what `src` holds read its first or last frame.
pub fn values_at(
    src: &impl FrameSource,
    sk: &Skeleton,
    frame_time: f64,
    t: f64,
    out: &mut Vec<f64>,
    scratch: &mut SampleScratch,
) {
    let r = src.available();
    if r.is_empty() {
        out.clear();
        return;
    }
    let x = (t / frame_time).max(0.0);
    let i = x.floor() as usize;
    let frac = x - i as f64;
    if frac < 1e-9 || i + 1 >= r.end || i < r.start {
        src.frame_into(i, out);
        return;
    }
    if frac > 1.0 - 1e-9 {
        src.frame_into(i + 1, out);
        return;
    }
    src.frame_into(i, &mut scratch.a);
    src.frame_into(i + 1, &mut scratch.b);
    interpolate_into(sk, &scratch.a, &scratch.b, frac, out, &mut scratch.poses);
}

/// Channel values `frac` of the way from frame values `a` to `b`: rotations slerped,
/// translations lerped, angles unwrapped toward `a`.
pub fn interpolate_values(sk: &Skeleton, a: &[f64], b: &[f64], frac: f64, out: &mut Vec<f64>) {
    interpolate_into(sk, a, b, frac, out, &mut Default::default());
}

/// [`interpolate_values`] in `poses`' storage (a live stream composes a drawing between two
/// frames several times a second: three poses allocated and grown for each cost more than
/// their arithmetic's share).
fn interpolate_into(
    sk: &Skeleton,
    a: &[f64],
    b: &[f64],
    frac: f64,
    out: &mut Vec<f64>,
    poses: &mut [Pose; 3],
) {
    let [pa, pb, p] = poses;
    sk.pose_into(a, pa);
    sk.pose_into(b, pb);
    pa.lerp(pb, frac, p);
    sk.values_from_pose(p, Some(a), out);
}

/// Per part, the drawings not yet superseded, as (grid frame, channel values of the whole
/// skeleton) in grid order; the first is the one on screen.
#[derive(Debug, Clone)]
pub struct HeldDrawings {
    per_part: Vec<VecDeque<(u64, Vec<f64>)>>,
    /// Counts every change of what some part shows (its first drawing): while it stands
    /// still, [`HeldDrawings::compose`] writes the same values as last time.
    changes: u64,
}

impl HeldDrawings {
    pub fn new(parts: usize) -> HeldDrawings {
        HeldDrawings {
            per_part: vec![VecDeque::new(); parts],
            changes: 0,
        }
    }

    /// Adds part `part`'s drawing for grid frame `grid_frame`.
    pub fn push(&mut self, part: usize, grid_frame: u64, values: Vec<f64>) {
        let list = &mut self.per_part[part];
        if list.is_empty() {
            self.changes += 1;
        }
        list.push_back((grid_frame, values));
    }

    /// Puts each part's drawings in grid order (stable), for drawings pushed out of order.
    pub fn sort(&mut self) {
        self.changes += 1;
        for list in self.per_part.iter_mut() {
            list.make_contiguous().sort_by_key(|x| x.0);
        }
    }

    /// Drops the drawings superseded at grid frame `g`: each part keeps the last drawing at
    /// or before `g` (or its first, if none is yet due) and those after.
    pub fn advance_to(&mut self, g: u64) {
        for list in self.per_part.iter_mut() {
            while list.len() > 1 && list[1].0 <= g {
                list.pop_front();
                self.changes += 1;
            }
        }
    }

    /// How many times what some part shows has changed (see [`HeldDrawings::changes`]'s
    /// field): equal counts around two [`compose`](HeldDrawings::compose) calls mean equal
    /// output.
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// Appends one output frame: each joint's channels from the drawing its part holds, zeros
    /// before a part's first drawing.
    pub fn compose(&self, sk: &Skeleton, parts: &Parts, out: &mut Vec<f64>) {
        let start = out.len();
        for (ji, joint) in sk.joints.iter().enumerate() {
            let r = joint.first_channel..joint.first_channel + joint.channels.len();
            debug_assert_eq!(
                out.len() - start,
                r.start,
                "joints' channels are in joint order"
            );
            match self.per_part[parts.of_joint[ji]].front() {
                Some((_, src)) => out.extend_from_slice(&src[r]),
                None => out.resize(start + r.end, 0.0),
            }
        }
    }
}
