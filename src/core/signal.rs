//! Speed from poses, and the low-pass filters that smooth it.
//!
//! Owns: [`SpeedKind`] and the streaming [`SpeedMeter`] (per-joint speed at every frame),
//! the [`Filter`] trait and its implementations — moving average centred (offline, zero
//! phase) and causal (live), and a 2nd-order Butterworth low-pass (live, less lag) — and
//! [`Span`], a length given in frames or as a duration.
//!
//! Invariants: filters validate their parameters once ([`FilterSpec::build`]); `push` cannot
//! fail and never allocates. A filter's output at push index `s` is its estimate for frame
//! `s - lag()`; its output curve trails the motion by `group_delay()` frames, which the
//! detector subtracts so keys are reported where the motion happened. No clocks: time is
//! the frame index and the frame time.

use std::fmt;
use std::ops::Range;
use std::str::FromStr;

use glam::{DQuat, DVec3};
use serde::Serialize;

use crate::core::skeleton::{Pose, Skeleton};
use crate::core::turns::{turn, turns};

/// A length in frames (`20`) or as a duration (`200ms`, `0.2s`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Span {
    Frames(usize),
    Millis(f64),
}

impl Span {
    /// The length in frames at `frame_time` seconds per frame (at least `min`).
    pub fn frames(self, frame_time: f64, min: usize) -> usize {
        match self {
            Span::Frames(n) => n.max(min),
            Span::Millis(ms) => ((ms / 1000.0 / frame_time).round() as usize).max(min),
        }
    }
}

impl fmt::Display for Span {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Span::Frames(n) => write!(f, "{n}"),
            Span::Millis(ms) => write!(f, "{ms}ms"),
        }
    }
}

impl FromStr for Span {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        let bad = || format!("expected frames (20) or a duration (200ms, 0.2s), found '{s}'");
        let ms = if let Some(v) = s.strip_suffix("ms") {
            v.trim().parse::<f64>().map_err(|_| bad())?
        } else if let Some(v) = s.strip_suffix('s') {
            v.trim().parse::<f64>().map_err(|_| bad())? * 1000.0
        } else {
            return s.parse::<usize>().map(Span::Frames).map_err(|_| bad());
        };
        if ms.is_finite() && ms >= 0.0 {
            Ok(Span::Millis(ms))
        } else {
            Err(bad())
        }
    }
}

/// What "speed" means for a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SpeedKind {
    /// Geodesic angular speed of the local rotation, rad/s (the paper's).
    #[default]
    Rotation,
    /// World-space speed of the joint from forward kinematics, file units per second.
    Position,
    /// `(rotation + position / extent) / 2`, where `extent` is the rest pose's largest
    /// root-to-joint distance: rad/s and body-extents/s weighted equally.
    Combined,
}

/// Computes per-joint speed frame by frame.
///
/// `speed[t] = angle(q[t-1]⁻¹ q[t]) / frame_time` for t ≥ 1 and `speed[0] = speed[1]`, so
/// [`SpeedMeter::push`] returns how many frames of speed it produced: 0 for the first frame,
/// 2 for the second (frame 0 and 1), 1 after that.
#[derive(Clone)]
pub struct SpeedMeter {
    kind: SpeedKind,
    frame_time: f64,
    extent: f64,
    prev_rot: Vec<DQuat>,
    prev_pos: Vec<DVec3>,
    pos: Vec<DVec3>,
    speeds: Vec<f64>,
    seen: usize,
    /// Turns from one frame to the next up to this (radians) are rounding, not motion.
    min_step: f64,
}

impl SpeedMeter {
    /// Values printed to a step of `precision` degrees (see
    /// [`KeyParams::precision`](crate::core::keys::KeyParams::precision)): a turn no larger
    /// than rounding each of three Euler angles by up to one step can make (√3 steps) reads
    /// as speed 0.
    pub fn with_precision(mut self, precision: Option<f64>) -> SpeedMeter {
        self.min_step = precision.map_or(0.0, |q| 3f64.sqrt() * q.to_radians() * (1.0 + 1e-9));
        self
    }

    pub fn new(skeleton: &Skeleton, kind: SpeedKind, frame_time: f64) -> SpeedMeter {
        let n = skeleton.joints.len();
        SpeedMeter {
            kind,
            frame_time,
            extent: skeleton.rest_extent().max(1e-9),
            prev_rot: vec![DQuat::IDENTITY; n],
            prev_pos: vec![DVec3::ZERO; n],
            pos: Vec::with_capacity(n),
            speeds: vec![0.0; n],
            seen: 0,
            min_step: 0.0,
        }
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        h.note(&self.prev_rot);
        h.note(&self.speeds);
    }

    /// Feeds one pose; returns how many frames of speed are now ready in [`Self::speeds`].
    pub fn push(&mut self, skeleton: &Skeleton, pose: &Pose) -> usize {
        let need_pos = self.kind != SpeedKind::Rotation;
        if need_pos {
            skeleton.world_positions(pose, &mut self.pos);
        }
        if self.seen > 0 {
            let inv_dt = 1.0 / self.frame_time;
            let n = self.speeds.len();
            let (prev, rot, speeds) = (&self.prev_rot[..n], &pose.rotations[..n], &mut self.speeds);
            let (pos, prev_pos) = (&self.pos, &self.prev_pos);
            match self.kind {
                SpeedKind::Rotation => turns(prev, rot, self.min_step, inv_dt, speeds),
                SpeedKind::Position => {
                    for i in 0..n {
                        speeds[i] = (pos[i] - prev_pos[i]).length() * inv_dt;
                    }
                }
                SpeedKind::Combined => {
                    for i in 0..n {
                        let r = turn(prev[i], rot[i], self.min_step) * inv_dt;
                        let p = (pos[i] - prev_pos[i]).length() * inv_dt;
                        speeds[i] = 0.5 * (r + p / self.extent);
                    }
                }
            }
        }
        self.prev_rot.copy_from_slice(&pose.rotations);
        if need_pos {
            self.prev_pos.copy_from_slice(&self.pos);
        }
        self.seen += 1;
        match self.seen {
            1 => 0,
            2 => 2,
            _ => 1,
        }
    }

    /// Speeds of the latest frame, one per joint (skeleton order).
    pub fn speeds(&self) -> &[f64] {
        &self.speeds
    }

    /// For a one-frame stream: the speed of its only frame (0), so every frame has one.
    pub fn finish(&mut self) -> usize {
        if self.seen == 1 {
            self.speeds.iter_mut().for_each(|s| *s = 0.0);
            1
        } else {
            0
        }
    }
}

/// A streaming low-pass filter on one signal.
pub trait Filter: Send {
    /// Feeds `x[s]`; returns the estimate for frame `s - lag()` (meaningless while
    /// `s < lag()`).
    fn push(&mut self, x: f64) -> f64;
    /// Frames between an input and the output for the same frame.
    fn lag(&self) -> usize;
    /// How far, in frames, the output curve trails the input (at low frequency).
    fn group_delay(&self) -> f64;
    /// After the last input: the estimate for the next pending frame, while there is one.
    fn flush(&mut self) -> Option<f64> {
        None
    }
}

/// Which filter, with its parameters in frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FilterKind {
    /// Moving average, `h = (N-1)/2` frames before and `N-1-h` after; zero phase, offline.
    #[default]
    Centered,
    /// Moving average of the frame and the N-1 before it; delay (N-1)/2 frames.
    Causal,
    /// 2nd-order Butterworth low-pass with its cutoff at the N-frame average's first null
    /// (fs/N); delay ≈ 0.225·N frames, under half the causal average's.
    Butter,
    /// No smoothing.
    None,
}

/// A validated filter configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterSpec {
    pub kind: FilterKind,
    pub window_frames: usize,
}

impl FilterSpec {
    pub fn build(&self) -> AnyFilter {
        let n = self.window_frames.max(1);
        match self.kind {
            FilterKind::Centered => AnyFilter::Average(MovingAverage::centered(n)),
            FilterKind::Causal => AnyFilter::Average(MovingAverage::causal(n)),
            FilterKind::Butter => {
                AnyFilter::Biquad(Biquad::butterworth_lowpass(1.0 / n.max(3) as f64))
            }
            FilterKind::None => AnyFilter::Average(MovingAverage::causal(1)),
        }
    }

    /// Delay of the filtered curve, in frames.
    pub fn group_delay(&self) -> f64 {
        self.build().group_delay()
    }

    pub fn lag(&self) -> usize {
        self.build().lag()
    }
}

/// Moving average over a window of `n` frames placed `after` frames ahead of the output
/// frame (0 = causal, `n-1-(n-1)/2` = centred). Truncated at both ends: the mean of the
/// frames that exist.
///
/// The joint keyer runs all its joints' averages as one bank
/// ([`crate::core::lanes::AverageBank`]), held bit for bit equal to this one.
#[derive(Clone)]
pub struct MovingAverage {
    ring: Box<[f64]>,
    /// Index of the next slot to write.
    head: usize,
    /// Values currently in the window.
    len: usize,
    sum: f64,
    after: usize,
    before: usize,
    pushes: usize,
    /// Frame the next flushed output is for.
    flush_frame: usize,
    since_resum: usize,
}

impl MovingAverage {
    pub fn causal(n: usize) -> MovingAverage {
        Self::with_split(n, 0)
    }

    pub fn centered(n: usize) -> MovingAverage {
        let n = n.max(1);
        let h = (n - 1) / 2;
        Self::with_split(n, n - 1 - h)
    }

    fn with_split(n: usize, after: usize) -> MovingAverage {
        let n = n.max(1);
        MovingAverage {
            ring: vec![0.0; n].into_boxed_slice(),
            head: 0,
            len: 0,
            sum: 0.0,
            after,
            before: n - 1 - after,
            pushes: 0,
            flush_frame: 0,
            since_resum: 0,
        }
    }

    /// The window, in frames.
    pub fn window(&self) -> usize {
        self.ring.len()
    }

    fn mean(&self) -> f64 {
        self.sum / self.len as f64
    }

    fn oldest(&self) -> usize {
        (self.head + self.ring.len() - self.len) % self.ring.len()
    }

    fn resum(&mut self) {
        // Oldest to newest, as a plain sum over the window would add them.
        let start = self.oldest();
        let (a, b) = ring_runs(&self.ring[start..], &self.ring[..start], 0..self.len);
        self.sum = a.iter().chain(b).sum();
        self.since_resum = 0;
    }
}

impl Filter for MovingAverage {
    fn push(&mut self, x: f64) -> f64 {
        let cap = self.ring.len();
        if self.len == cap {
            self.sum -= self.ring[self.head];
        } else {
            self.len += 1;
        }
        self.ring[self.head] = x;
        self.sum += x;
        self.head += 1;
        if self.head == cap {
            self.head = 0;
        }
        self.pushes += 1;
        self.flush_frame = self.pushes.saturating_sub(self.after);
        // A running sum drifts; re-add the window once per lap to keep it exact.
        self.since_resum += 1;
        if self.since_resum >= cap {
            self.resum();
        }
        self.mean()
    }

    fn lag(&self) -> usize {
        self.after
    }

    fn group_delay(&self) -> f64 {
        if self.after == 0 {
            (self.ring.len() - 1) as f64 / 2.0
        } else {
            0.0
        }
    }

    fn flush(&mut self) -> Option<f64> {
        if self.after == 0 || self.flush_frame >= self.pushes {
            return None;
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
        if self.len == 0 {
            None
        } else {
            Some(self.mean())
        }
    }
}

/// A biquad (Direct Form II transposed) with coefficients validated up front.
#[derive(Clone)]
pub struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
    s1: f64,
    s2: f64,
    primed: bool,
}

impl Biquad {
    /// Butterworth low-pass (Q = 1/√2, bilinear transform, RBJ cookbook) with the cutoff
    /// given as a fraction of the sample rate; clamped into (0, 0.45).
    pub fn butterworth_lowpass(cutoff_over_fs: f64) -> Biquad {
        let f = cutoff_over_fs.clamp(1e-4, 0.45);
        let w0 = 2.0 * std::f64::consts::PI * f;
        let (sin, cos) = w0.sin_cos();
        let alpha = sin / (2.0 * std::f64::consts::FRAC_1_SQRT_2);
        let a0 = 1.0 + alpha;
        let b1 = (1.0 - cos) / a0;
        Biquad {
            b: [b1 / 2.0, b1, b1 / 2.0],
            a: [-2.0 * cos / a0, (1.0 - alpha) / a0],
            s1: 0.0,
            s2: 0.0,
            primed: false,
        }
    }
}

impl Filter for Biquad {
    fn push(&mut self, x: f64) -> f64 {
        if !self.primed {
            // Start in the steady state for x, not from rest at zero.
            self.s1 = (1.0 - self.b[0]) * x;
            self.s2 = (self.b[2] - self.a[1]) * x;
            self.primed = true;
        }
        let y = self.b[0] * x + self.s1;
        self.s1 = self.b[1] * x - self.a[0] * y + self.s2;
        self.s2 = self.b[2] * x - self.a[1] * y;
        y
    }

    fn lag(&self) -> usize {
        0
    }

    /// Group delay at DC from the coefficients: Σk·b_k/Σb_k − Σk·a_k/Σa_k.
    fn group_delay(&self) -> f64 {
        let sb = self.b[0] + self.b[1] + self.b[2];
        let sa = 1.0 + self.a[0] + self.a[1];
        (self.b[1] + 2.0 * self.b[2]) / sb - (self.a[0] + 2.0 * self.a[1]) / sa
    }
}

/// Positions `range` of the sequence `a` then `b` — a ring buffer read from its oldest value
/// (`ring[oldest..]`, `ring[..oldest]`) — as at most two contiguous runs.
pub fn ring_runs<'r, T>(a: &'r [T], b: &'r [T], range: Range<usize>) -> (&'r [T], &'r [T]) {
    let (s, e, la) = (range.start, range.end, a.len());
    (&a[s.min(la)..e.min(la)], &b[s.max(la) - la..e.max(la) - la])
}

/// Any of koma's filters, dispatched statically (one per joint lane, stored inline; the
/// per-frame push is the inner loop of the pipeline).
#[derive(Clone)]
pub enum AnyFilter {
    Average(MovingAverage),
    Biquad(Biquad),
}

impl Filter for AnyFilter {
    #[inline]
    fn push(&mut self, x: f64) -> f64 {
        match self {
            AnyFilter::Average(f) => f.push(x),
            AnyFilter::Biquad(f) => f.push(x),
        }
    }
    #[inline]
    fn lag(&self) -> usize {
        match self {
            AnyFilter::Average(f) => f.lag(),
            AnyFilter::Biquad(f) => f.lag(),
        }
    }
    fn group_delay(&self) -> f64 {
        match self {
            AnyFilter::Average(f) => f.group_delay(),
            AnyFilter::Biquad(f) => f.group_delay(),
        }
    }
    fn flush(&mut self) -> Option<f64> {
        match self {
            AnyFilter::Average(f) => f.flush(),
            AnyFilter::Biquad(f) => f.flush(),
        }
    }
}

/// Runs a filter over a whole signal, aligned: `out[t]` is the estimate for frame `t`.
pub fn filter_all(filter: &mut dyn Filter, x: &[f64]) -> Vec<f64> {
    let lag = filter.lag();
    let mut out = Vec::with_capacity(x.len());
    for (s, &v) in x.iter().enumerate() {
        let y = filter.push(v);
        if s >= lag {
            out.push(y);
        }
    }
    while out.len() < x.len() {
        match filter.flush() {
            Some(y) => out.push(y),
            None => break,
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, written plainly.
    fn centred_reference(x: &[f64], n: usize) -> Vec<f64> {
        let h = (n - 1) / 2;
        (0..x.len())
            .map(|t| {
                let lo = t.saturating_sub(h);
                let hi = (t + n - 1 - h).min(x.len() - 1);
                x[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
            })
            .collect()
    }

    #[test]
    fn centred_matches_definition() {
        let x: Vec<f64> = (0..57)
            .map(|i| ((i * 37) % 11) as f64 * 0.3 + i as f64)
            .collect();
        for n in [1, 2, 3, 4, 5, 10, 20, 30, 80] {
            let got = filter_all(&mut MovingAverage::centered(n), &x);
            let want = centred_reference(&x, n);
            assert_eq!(got.len(), want.len(), "n={n}");
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-9, "n={n}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn causal_is_trailing_mean() {
        let x: Vec<f64> = (0..30).map(|i| (i * i % 7) as f64).collect();
        let got = filter_all(&mut MovingAverage::causal(4), &x);
        for t in 0..x.len() {
            let lo = t.saturating_sub(3);
            let want = x[lo..=t].iter().sum::<f64>() / (t - lo + 1) as f64;
            assert!((got[t] - want).abs() < 1e-12);
        }
        assert_eq!(MovingAverage::causal(21).group_delay(), 10.0);
    }

    #[test]
    fn butterworth_has_unit_dc_gain_and_less_delay() {
        let mut f = Biquad::butterworth_lowpass(1.0 / 20.0);
        let mut y = 0.0;
        for _ in 0..500 {
            y = f.push(3.0);
        }
        assert!((y - 3.0).abs() < 1e-9);
        let d = f.group_delay();
        assert!(d > 3.0 && d < 6.0, "{d}");
        assert!(d < MovingAverage::causal(20).group_delay());
    }

    #[test]
    fn span_parses() {
        assert_eq!("20".parse::<Span>().unwrap(), Span::Frames(20));
        assert_eq!("200ms".parse::<Span>().unwrap(), Span::Millis(200.0));
        assert_eq!("0.2s".parse::<Span>().unwrap(), Span::Millis(200.0));
        assert!("abc".parse::<Span>().is_err());
        assert_eq!(Span::Millis(200.0).frames(0.01, 1), 20);
        assert_eq!(Span::Millis(200.0).frames(1.0 / 30.0, 1), 6);
    }
}
