//! The paper's keyer for a set of joints: speed → filter → detector, one frame at a time.
//!
//! Owns [`JointKeyer`]: the joints are the lanes of one [`Lanes`] bank (all lanes move
//! together); it reports each joint's key and wall frames at their delay-compensated frame,
//! and the filtered speeds the pipeline's part merge reads.

use crate::core::keys::{KeyParams, Resolved};
use crate::core::lanes::{JointEvent, Lanes};
use crate::core::signal::{FilterSpec, SpeedKind, SpeedMeter};
use crate::core::skeleton::{Pose, Skeleton};

/// Speed → filter → detector for a set of joints, one frame at a time: the joints are the
/// lanes of one [`Lanes`] bank (all lanes move together).
#[derive(Clone)]
pub struct JointKeyer {
    joints: Vec<usize>,
    lanes: Lanes,
    /// The speeds of the lanes' joints, gathered for one push (unless `run` says they are
    /// already one slice of the meter's).
    row: Vec<f64>,
    /// The lanes' joints when they are consecutive (every bone of a VMC skeleton but its
    /// root): their speeds go to the lanes straight from the meter, not through `row`.
    run: Option<std::ops::Range<usize>>,
    meter: SpeedMeter,
    speed_kind: SpeedKind,
    resolved: Resolved,
    /// Filtered speeds produced by the last push: `rows × joints`, the first row for
    /// filtered index `first_row`.
    filtered: Vec<f64>,
    first_row: usize,
    /// Filtered values produced so far (per lane; all lanes move together).
    produced: usize,
    frames_in: usize,
    finished: bool,
}

impl JointKeyer {
    pub fn new(
        skeleton: &Skeleton,
        frame_time: f64,
        params: &KeyParams,
        joints: Vec<usize>,
    ) -> JointKeyer {
        let resolved = params.resolve(frame_time);
        let spec = FilterSpec {
            kind: resolved.filter,
            window_frames: resolved.window_frames,
        };
        let run = joints
            .windows(2)
            .all(|w| w[1] == w[0] + 1)
            .then(|| joints.first().map(|&a| a..a + joints.len()))
            .flatten();
        JointKeyer {
            lanes: Lanes::new(spec, resolved.detect, joints.len()),
            run,
            row: Vec::with_capacity(joints.len()),
            meter: SpeedMeter::new(skeleton, params.speed, frame_time)
                .with_precision(params.precision),
            speed_kind: params.speed,
            resolved,
            joints,
            filtered: Vec::new(),
            first_row: 0,
            produced: 0,
            frames_in: 0,
            finished: false,
        }
    }

    pub fn joints(&self) -> &[usize] {
        &self.joints
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        self.meter.hints(h);
        self.lanes.hints(h);
        if self.run.is_none() {
            h.note(&self.row);
        }
    }

    pub fn resolved(&self) -> &Resolved {
        &self.resolved
    }

    /// Every joint's rotation speed on the last frame pushed (skeleton order), when this
    /// keyer measures rotation speed.
    pub fn rotation_speeds(&self) -> Option<&[f64]> {
        (self.speed_kind == SpeedKind::Rotation).then(|| self.meter.speeds())
    }

    /// Frames pushed so far.
    pub fn frames_in(&self) -> usize {
        self.frames_in
    }

    /// Filtered rows from the last push or finish: (first filtered index, rows × joints).
    pub fn filtered(&self) -> (usize, &[f64]) {
        (self.first_row, &self.filtered)
    }

    /// Source frames up to which (inclusive) every event is final; `None` before any.
    pub fn horizon(&self) -> Option<usize> {
        if self.finished {
            return Some(usize::MAX);
        }
        let d = &self.resolved.detect;
        let behind = d.lookahead + d.min_gap + self.resolved.delay_comp_frames + 1;
        self.produced.checked_sub(behind)
    }

    /// Source-frame delay from a frame's arrival until its events are final.
    pub fn latency_frames(&self) -> usize {
        let d = &self.resolved.detect;
        self.lanes.lag() + d.lookahead + d.min_gap + self.resolved.delay_comp_frames
    }

    /// Feeds one pose; appends final-or-not events (each exactly once) to `out`.
    pub fn push(&mut self, skeleton: &Skeleton, pose: &Pose, out: &mut Vec<JointEvent>) {
        self.filtered.clear();
        self.first_row = self.produced;
        self.frames_in += 1;
        let ready = self.meter.push(skeleton, pose);
        for _ in 0..ready {
            self.feed_speeds(false, out);
        }
    }

    /// One row of speeds (the meter's, or zeros) through the lanes; its events go to `out`
    /// lane by lane, in lane order.
    fn feed_speeds(&mut self, zero: bool, out: &mut Vec<JointEvent>) {
        let first = out.len();
        let row = match (&self.run, zero) {
            (Some(r), false) => &self.meter.speeds()[r.clone()],
            _ => {
                self.row.clear();
                if zero {
                    self.row.resize(self.joints.len(), 0.0);
                } else {
                    let speeds = self.meter.speeds();
                    self.row.extend(self.joints.iter().map(|&j| speeds[j]));
                }
                &self.row[..]
            }
        };
        if self.lanes.push(row, &mut self.filtered, out) {
            self.produced += 1;
        }
        self.compensate(&mut out[first..]);
    }

    /// Events at the filtered signal's frame → at the source frame.
    fn compensate(&self, events: &mut [JointEvent]) {
        let comp = self.resolved.delay_comp_frames;
        for e in events {
            e.frame = e.frame.saturating_sub(comp);
        }
    }

    /// The stream ended: flushes filters and detectors.
    pub fn finish(&mut self, out: &mut Vec<JointEvent>) {
        if self.finished {
            return;
        }
        self.filtered.clear();
        self.first_row = self.produced;
        if self.meter.finish() == 1 {
            self.feed_speeds(true, out);
        }
        let first = out.len();
        self.produced += self.lanes.finish(&mut self.filtered, out);
        self.compensate(&mut out[first..]);
        self.finished = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Consecutive joints go to the lanes straight from the meter's speeds; the same
    /// joints gathered one by one (as any other list is) give the same events and filtered
    /// rows, frame by frame and at the end (fails if the slice is off by one or the
    /// end-of-stream zero row takes the wrong path).
    #[test]
    fn consecutive_joints_are_keyed_as_gathered_ones() {
        let m = crate::testing::cmu_take();
        let sk = &m.skeleton;
        let joints: Vec<usize> = (1..sk.joints.len()).collect();
        let params = KeyParams::default();
        let mut sliced = JointKeyer::new(sk, m.frame_time, &params, joints.clone());
        assert_eq!(sliced.run, Some(1..sk.joints.len()));
        let mut gathered = JointKeyer::new(sk, m.frame_time, &params, joints);
        gathered.run = None;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let mut pose = Pose::default();
        for f in 0..m.frames() {
            sk.pose_into(m.frame(f), &mut pose);
            sliced.push(sk, &pose, &mut a);
            gathered.push(sk, &pose, &mut b);
            assert_eq!(sliced.filtered(), gathered.filtered(), "frame {f}");
        }
        sliced.finish(&mut a);
        gathered.finish(&mut b);
        assert_eq!(sliced.filtered(), gathered.filtered());
        assert_eq!(a, b);
        assert!(a.len() > 10, "{} events", a.len());
        // A list with a gap is gathered.
        let gap = JointKeyer::new(sk, m.frame_time, &params, vec![1, 2, 4]);
        assert_eq!(gap.run, None);
    }
}
