//! `koma score`: how well a limited animation shows the poses that matter, against naive
//! stepping of the same source at the same exposure.
//!
//! Owns: [`score`] and its result [`Score`]. For every part (default: the whole body), in
//! both [`View`]s and at every scale of [`SCALES_S`], the source's stops are found with
//! [`stops_batch`]; at each stop the error is that of the best limited pose shown within one
//! film frame (1 / grid fps) of it — the mean joint-angle difference (rotation view, degrees)
//! or the mean distance of the joints' positions relative to the reference joint (shape view,
//! % of the body's rest extent). Naive stepping (the source sampled every `on`-th grid frame
//! and held) is measured the same way; the ratio of the mean errors is 1 for naive and 0 when
//! every stop is shown exactly. Also: drawings per second and the mean error over every
//! frame, for both.
//!
//! **Extremes** (a third view, whole body): the limb points' path (head, hands, elbows,
//! knees, feet relative to the pelvis in the body's heading frame, in body heights; see
//! [`crate::core::extremes`]) turns at its extremes — found by the judge's reading
//! ([`turns_batch`]: where the direction of the pose path changes by at least 45° over
//! ±50, ±100 and ±200 ms, the 100/200/400 ms scales, while the body moves); at each the error
//! is the mean distance of the limb points of the best limited pose shown within one film
//! frame, in % of body height, and its ratio against naive stepping's as for the stops.
//!
//! Works on any limited animation of the same hierarchy and frame count — made by koma, by
//! Blender's Stepped modifier or by hand. Pure: no I/O.

use serde::{Deserialize, Serialize};

use crate::bvh::Motion;
use crate::core::extremes::{half_frames, turns_batch, PathSolver, EXTREME_SCALES_S};
use crate::core::pipeline::{Parts, PartsFile};
use crate::core::skeleton::{rotation_angle, Pose, Skeleton};
use crate::core::stops::{
    scale_frames, smooth, stops_batch, BodyShape, PartMeter, ShapeSolver, StopRule, View, SCALES_S,
};
use crate::core::timing::Grid;

/// Why two takes cannot be compared.
#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("the limited animation has {limited} frames, the source {source_frames}: they must be the same take at the same rate (bake with --out-fps source)")]
    FrameCount {
        source_frames: usize,
        limited: usize,
    },
    #[error("the limited animation's hierarchy differs from the source's ({0})")]
    Hierarchy(String),
    #[error("--on: expected 1 to 8, found {0}")]
    Exposure(u32),
}

/// What to compare against.
#[derive(Debug, Clone)]
pub struct ScoreOptions {
    pub grid_fps: f64,
    /// Naive stepping's exposure (parts with their own exposure use theirs).
    pub on: u32,
    pub parts: Option<PartsFile>,
    /// Which reading of "the path turns" finds the extremes the third view rates.
    pub extremes_reading: ExtremeReading,
}

impl Default for ScoreOptions {
    fn default() -> Self {
        ScoreOptions {
            grid_fps: 24.0,
            on: 3,
            parts: None,
            extremes_reading: ExtremeReading::default(),
        }
    }
}

/// How the extremes view finds the source's extremes (`koma score --extremes-reading`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ExtremeReading {
    /// Where the whole pose vector's direction turns by 45° or more (the view's definition).
    #[default]
    PoseTurns,
    /// Where any one limb point's own path turns by 60° or more (a check: keys tuned to the
    /// whole pose miss a lone hand's turn).
    PointTurns,
    /// Where a limb point's coordinate stands 3 % of body height out of both window ends
    /// (a check: the far end of a punch, a foot at its most forward).
    Reversals,
}

impl ExtremeReading {
    fn find(self, path: &[Vec<glam::DVec3>], half: usize) -> Vec<usize> {
        use crate::core::extremes::{point_turns_batch, reversals_batch};
        match self {
            ExtremeReading::PoseTurns => turns_batch(path, half),
            ExtremeReading::PointTurns => point_turns_batch(path, half),
            ExtremeReading::Reversals => reversals_batch(path, half),
        }
    }
}

/// Errors of one view: joint angles (degrees) or joint positions (% of rest extent).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ViewErrors {
    pub rotation_deg: f64,
    pub shape_pct: f64,
}

/// One view at one scale.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ScaleScore {
    pub view: View,
    pub scale_ms: f64,
    /// Stops found (over every part).
    pub stops: usize,
    /// Mean error at the stops, the limited animation's and naive stepping's (degrees for the
    /// rotation view, % of the rest extent for the shape view).
    pub error: f64,
    pub naive_error: f64,
    /// `error / naive_error` (1 = naive, 0 = every stop shown exactly).
    pub ratio: f64,
}

/// The extremes at one scale.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExtremeScale {
    pub scale_ms: f64,
    /// Extremes found in the source.
    pub extremes: usize,
    /// Mean error at the extremes (% of body height), the limited animation's and naive
    /// stepping's.
    pub error: f64,
    pub naive_error: f64,
    /// `error / naive_error` (1 = naive, 0 = every extreme shown exactly).
    pub ratio: f64,
}

/// The extremes view: where the body's path turns.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Extremes {
    /// Which reading found the extremes.
    #[serde(default)]
    pub reading: ExtremeReading,
    /// The limb points the path is made of.
    pub points: Vec<String>,
    pub scales: Vec<ExtremeScale>,
    /// Mean of the scales' ratios (those with extremes); `None` when the source has none.
    pub ratio: Option<f64>,
    pub extremes_per_second: f64,
}

/// The score of one limited animation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Score {
    pub frames: usize,
    pub seconds: f64,
    pub parts: Vec<String>,
    pub grid_fps: f64,
    pub on: u32,
    pub scales: Vec<ScaleScore>,
    /// Mean of the ratios over views and scales (those with stops); `None` when the source
    /// has no stop to judge (not "every stop exact").
    pub ratio: Option<f64>,
    /// The extremes view.
    pub extremes: Extremes,
    pub stops_per_second: f64,
    pub drawings_per_second: f64,
    pub naive_drawings_per_second: f64,
    /// Mean error over every frame.
    pub mean_error: ViewErrors,
    pub naive_mean_error: ViewErrors,
}

/// Per frame: local rotations and the body's shape.
struct Frames {
    rot: Vec<Vec<glam::DQuat>>,
    shape: Vec<BodyShape>,
    /// The channel values (naive stepping's, for the extremes view; empty otherwise).
    values: Vec<Vec<f64>>,
}

fn frames_of(sk: &Skeleton, values: impl Iterator<Item = Vec<f64>>) -> Frames {
    let mut solver = ShapeSolver::new(sk);
    let (mut rot, mut shape) = (Vec::new(), Vec::new());
    let mut pose = Pose::default();
    for v in values {
        sk.pose_into(&v, &mut pose);
        let mut s = BodyShape::default();
        solver.shape(sk, &pose, &mut s);
        rot.push(pose.rotations.clone());
        shape.push(s);
    }
    Frames {
        rot,
        shape,
        values: Vec::new(),
    }
}

/// One part's joints: all (shape view) and those with rotation channels (rotation view).
struct PartJoints {
    all: Vec<usize>,
    rot: Vec<usize>,
}

fn error(a: &Frames, i: usize, b: &Frames, j: usize, p: &PartJoints) -> [f64; 2] {
    let r = if p.rot.is_empty() {
        0.0
    } else {
        p.rot
            .iter()
            .map(|&k| rotation_angle(a.rot[i][k], b.rot[j][k]).to_degrees())
            .sum::<f64>()
            / p.rot.len() as f64
    };
    let s = if p.all.is_empty() {
        0.0
    } else {
        p.all
            .iter()
            .map(|&k| (a.shape[i].rel[k] - b.shape[j].rel[k]).length() * 100.0)
            .sum::<f64>()
            / p.all.len() as f64
    };
    [r, s]
}

fn same_hierarchy(a: &Skeleton, b: &Skeleton) -> Result<(), ScoreError> {
    if a.joints.len() != b.joints.len() {
        return Err(ScoreError::Hierarchy(format!(
            "{} joints against {}",
            b.joints.len(),
            a.joints.len()
        )));
    }
    for (x, y) in a.joints.iter().zip(&b.joints) {
        if x.name != y.name || x.parent != y.parent || x.channels != y.channels {
            return Err(ScoreError::Hierarchy(format!("joint {}", y.name)));
        }
    }
    Ok(())
}

/// Scores `limited` against `source` and against naive stepping of `source`.
pub fn score(source: &Motion, limited: &Motion, opts: &ScoreOptions) -> Result<Score, ScoreError> {
    if !(1..=8).contains(&opts.on) {
        return Err(ScoreError::Exposure(opts.on));
    }
    let n = source.frames();
    if limited.frames() != n {
        return Err(ScoreError::FrameCount {
            source_frames: n,
            limited: limited.frames(),
        });
    }
    same_hierarchy(&source.skeleton, &limited.skeleton)?;
    let sk = &source.skeleton;
    let ft = source.frame_time;
    let parts = match &opts.parts {
        Some(f) => Parts::resolve(f, sk, opts.on),
        None => Parts::whole(sk, opts.on),
    };
    let joints: Vec<PartJoints> = (0..parts.len())
        .map(|p| {
            let all = parts.joints(p);
            let rot = all
                .iter()
                .copied()
                .filter(|&j| sk.joints[j].has_rotation())
                .collect();
            PartJoints { all, rot }
        })
        .collect();
    let seconds = n.saturating_sub(1) as f64 * ft;
    let src = frames_of(sk, (0..n).map(|i| source.frame(i).to_vec()));
    let out = frames_of(sk, (0..n).map(|i| limited.frame(i).to_vec()));
    // Naive stepping per exposure: the source sampled at every exposure's start.
    let mut naive: Vec<(u32, Frames)> = Vec::new();
    let mut buf = Vec::new();
    for &on in &parts.on {
        if naive.iter().any(|(o, _)| *o == on) {
            continue;
        }
        let grid = Grid {
            fps: opts.grid_fps,
            on,
        };
        let count = (seconds / grid.exposure_s() + 1e-9).floor() as usize + 1;
        let values: Vec<Vec<f64>> = (0..count)
            .map(|s| {
                source.values_at(s as f64 * grid.exposure_s(), &mut buf);
                buf.clone()
            })
            .collect();
        let mut f = frames_of(sk, values.iter().cloned());
        f.values = values;
        naive.push((on, f));
    }
    let naive_of = |p: usize| -> &Frames {
        &naive
            .iter()
            .find(|(o, _)| *o == parts.on[p])
            .expect("every exposure sampled")
            .1
    };
    let naive_index = |p: usize, j: usize| -> usize {
        let grid = Grid {
            fps: opts.grid_fps,
            on: parts.on[p],
        };
        ((j as f64 * ft) / grid.exposure_s() + 1e-9).floor() as usize
    };

    // Raw per-frame speed of every part in both views (speed[0] = speed[1]).
    let part_lists: Vec<Vec<usize>> = joints.iter().map(|p| p.all.clone()).collect();
    let mut meter = PartMeter::new(sk, ft, &part_lists);
    let mut speeds = vec![vec![Vec::new(); 2]; parts.len()];
    let mut row = vec![[0.0; 2]; parts.len()];
    let mut pose = Pose::default();
    for i in 0..n {
        sk.pose_into(source.frame(i), &mut pose);
        if meter.push(sk, &pose, None, &mut row) {
            for (p, r) in row.iter().enumerate() {
                for v in 0..2 {
                    if speeds[p][v].is_empty() {
                        speeds[p][v].push(r[v]);
                    }
                    speeds[p][v].push(r[v]);
                }
            }
        }
    }

    let film = 1.0 / opts.grid_fps + 1e-9;
    let reach = (film / ft).floor() as usize;
    let mut scales = Vec::new();
    let mut total_stops = 0;
    for (vi, view) in View::ALL.into_iter().enumerate() {
        for &scale in &SCALES_S {
            let w = scale_frames(scale, ft);
            let (mut count, mut err, mut nerr) = (0usize, 0.0, 0.0);
            for (p, pj) in joints.iter().enumerate() {
                let y = smooth(&speeds[p][vi], w);
                let rule = StopRule::new(
                    view,
                    match view {
                        View::Rotation => pj.rot.len(),
                        View::Shape => pj.all.len(),
                    },
                    ft,
                );
                let nf = naive_of(p);
                for i in stops_batch(&y, &rule) {
                    let window = i.saturating_sub(reach)..(i + reach + 1).min(n);
                    let best = window
                        .clone()
                        .map(|j| error(&src, i, &out, j, pj)[vi])
                        .fold(f64::INFINITY, f64::min);
                    let nbest = window
                        .map(|j| error(&src, i, nf, naive_index(p, j), pj)[vi])
                        .fold(f64::INFINITY, f64::min);
                    count += 1;
                    err += best;
                    nerr += nbest;
                }
            }
            if view == View::Rotation && scale == SCALES_S[0] {
                total_stops = count;
            }
            let c = count.max(1) as f64;
            scales.push(ScaleScore {
                view,
                scale_ms: (scale * 1000.0).round(),
                stops: count,
                error: err / c,
                naive_error: nerr / c,
                ratio: if nerr > 0.0 { err / nerr } else { 0.0 },
            });
        }
    }
    let ratio = mean_ratio(
        scales
            .iter()
            .filter(|s| s.stops > 0 && s.naive_error > 0.0)
            .map(|s| s.ratio),
    );
    let extremes = extremes_view(
        sk,
        source,
        limited,
        &naive[0].1,
        |j| naive_index(0, j),
        reach,
        opts.extremes_reading,
    );

    // Mean error over every frame, and drawings per second (pose changes per part).
    let (mut me, mut ne) = ([0.0; 2], [0.0; 2]);
    let mut changes = 0usize;
    let mut naive_changes = 0usize;
    for (p, pj) in joints.iter().enumerate() {
        let nf = naive_of(p);
        for j in 0..n {
            let e = error(&src, j, &out, j, pj);
            let f = error(&src, j, nf, naive_index(p, j), pj);
            for v in 0..2 {
                me[v] += e[v];
                ne[v] += f[v];
            }
            if j == 0 || part_changed(sk, &pj.all, limited.frame(j - 1), limited.frame(j)) {
                changes += 1;
            }
        }
        naive_changes += naive_index(p, n.saturating_sub(1)) + 1;
    }
    let denom = (n * parts.len()).max(1) as f64;
    let per_s = |c: usize| c as f64 / parts.len().max(1) as f64 / seconds.max(ft);
    Ok(Score {
        frames: n,
        seconds,
        parts: parts.names.clone(),
        grid_fps: opts.grid_fps,
        on: opts.on,
        scales,
        ratio,
        extremes,
        stops_per_second: total_stops as f64 / parts.len().max(1) as f64 / seconds.max(ft),
        drawings_per_second: per_s(changes),
        naive_drawings_per_second: per_s(naive_changes),
        mean_error: ViewErrors {
            rotation_deg: me[0] / denom,
            shape_pct: me[1] / denom,
        },
        naive_mean_error: ViewErrors {
            rotation_deg: ne[0] / denom,
            shape_pct: ne[1] / denom,
        },
    })
}

/// The extremes view of `limited` and of naive stepping (`naive`, with `naive_index` the
/// naive frame shown at a source frame) against `source`'s extremes.
fn extremes_view(
    sk: &Skeleton,
    source: &Motion,
    limited: &Motion,
    naive: &Frames,
    naive_index: impl Fn(usize) -> usize,
    reach: usize,
    reading: ExtremeReading,
) -> Extremes {
    let n = source.frames();
    let ft = source.frame_time;
    let mut solver = PathSolver::new(sk);
    let mut pose = Pose::default();
    let mut path_of = |values: &mut dyn Iterator<Item = Vec<f64>>| -> Vec<Vec<glam::DVec3>> {
        values
            .map(|v| {
                sk.pose_into(&v, &mut pose);
                let mut out = Vec::new();
                solver.path(sk, &pose, &mut out);
                out
            })
            .collect()
    };
    let src = path_of(&mut (0..n).map(|i| source.frame(i).to_vec()));
    let out = path_of(&mut (0..n).map(|i| limited.frame(i).to_vec()));
    let nv = path_of(&mut naive.values.iter().cloned());
    let dist = |a: &[glam::DVec3], b: &[glam::DVec3]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x - *y).length())
            .sum::<f64>()
            / a.len().max(1) as f64
            * 100.0
    };
    let mut scales = Vec::new();
    let mut first = 0;
    for &scale in &EXTREME_SCALES_S {
        let found = reading.find(&src, half_frames(scale, ft));
        if scales.is_empty() {
            first = found.len();
        }
        let (mut err, mut nerr) = (0.0, 0.0);
        for &i in &found {
            let window = i.saturating_sub(reach)..(i + reach + 1).min(n);
            err += window
                .clone()
                .map(|j| dist(&src[i], &out[j]))
                .fold(f64::INFINITY, f64::min);
            nerr += window
                .map(|j| dist(&src[i], &nv[naive_index(j)]))
                .fold(f64::INFINITY, f64::min);
        }
        let c = found.len().max(1) as f64;
        scales.push(ExtremeScale {
            scale_ms: (scale * 1000.0).round(),
            extremes: found.len(),
            error: err / c,
            naive_error: nerr / c,
            ratio: if nerr > 0.0 { err / nerr } else { 0.0 },
        });
    }
    let seconds = n.saturating_sub(1) as f64 * ft;
    Extremes {
        reading,
        points: solver
            .points()
            .iter()
            .map(|&j| sk.joints[j].name.clone())
            .collect(),
        ratio: mean_ratio(
            scales
                .iter()
                .filter(|s| s.extremes > 0 && s.naive_error > 0.0)
                .map(|s| s.ratio),
        ),
        scales,
        extremes_per_second: first as f64 / seconds.max(ft),
    }
}

/// The mean of the rated scales' ratios; `None` when no scale was rated.
pub fn mean_ratio(ratios: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = ratios.fold((0.0, 0usize), |(s, n), r| (s + r, n + 1));
    (n > 0).then(|| sum / n as f64)
}

fn part_changed(sk: &Skeleton, joints: &[usize], a: &[f64], b: &[f64]) -> bool {
    joints.iter().any(|&j| {
        let jt = &sk.joints[j];
        let r = jt.first_channel..jt.first_channel + jt.channels.len();
        a[r.clone()] != b[r]
    })
}

impl Score {
    /// The table `koma score` prints.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let r = self
            .ratio
            .map_or("n/a (no stops)".to_string(), |r| format!("{r:.3}"));
        let e = self
            .extremes
            .ratio
            .map_or("n/a (no extremes)".to_string(), |r| format!("{r:.3}"));
        s.push_str(&format!(
            "{:.2} s, {} frames; stop ratio {r}, extremes ratio {e} (1 = naive stepping, 0 = every one exact)\n",
            self.seconds, self.frames
        ));
        s.push_str("  view      scale  stops   error   naive   ratio\n");
        for x in &self.scales {
            let unit = match x.view {
                View::Rotation => "°",
                View::Shape => "%",
            };
            s.push_str(&format!(
                "  {:<8} {:>4.0}ms {:>6} {:>6.2}{unit} {:>6.2}{unit} {:>7.3}\n",
                x.view.name(),
                x.scale_ms,
                x.stops,
                x.error,
                x.naive_error,
                x.ratio
            ));
        }
        for x in &self.extremes.scales {
            s.push_str(&format!(
                "  {:<8} {:>4.0}ms {:>6} {:>6.2}% {:>6.2}% {:>7.3}\n",
                "extremes", x.scale_ms, x.extremes, x.error, x.naive_error, x.ratio
            ));
        }
        s.push_str(&format!(
            "  drawings/s {:.2} (naive {:.2}); mean error {:.2}° / {:.2}% (naive {:.2}° / {:.2}%)\n",
            self.drawings_per_second,
            self.naive_drawings_per_second,
            self.mean_error.rotation_deg,
            self.mean_error.shape_pct,
            self.naive_mean_error.rotation_deg,
            self.naive_mean_error.shape_pct
        ));
        s
    }
}
