//! The offline bake: a whole capture pushed through [`Pipeline`] and written back as limited
//! animation — held drawings on the grid, every key pose exact — plus its report and the
//! comparison with naive stepping.
//!
//! Owns: [`bake`], [`compose`] (the output motion, from the drawings through
//! [`HeldDrawings`]; poses sampled by [`values_at`](crate::core::sampling::values_at)),
//! [`Report`], and [`KeyPoseError`].

use std::collections::BTreeMap;

use anyhow::Result;
use glam::DVec3;
use serde::Serialize;

use crate::bvh::Motion;
use crate::core::pipeline::{Output, PartKey, Parts, Pipeline, PipelineConfig, TimingEntry};
use crate::core::sampling::HeldDrawings;
use crate::core::skeleton::{rotation_angle, Pose};
use crate::core::timing::{Drawing, DrawingKind, Grid};

/// Output frame rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum OutRate {
    /// The source frame rate and frame count: held poses repeated (lines up in a DCC).
    Source,
    /// Any rate, for example 24: one frame per grid frame.
    Fps(f64),
}

#[derive(Debug, Clone)]
pub struct BakeOptions {
    pub pipeline: PipelineConfig,
    pub out: OutRate,
}

/// How a bake is written: six decimals (the single-file bake and the batch write the same
/// bytes).
pub const WRITE_OPTIONS: crate::bvh::WriteOptions = crate::bvh::WriteOptions { decimals: Some(6) };

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions {
            pipeline: PipelineConfig::default(),
            out: OutRate::Source,
        }
    }
}

/// The result of a bake.
pub struct Baked {
    pub motion: Motion,
    pub drawings: Vec<Drawing>,
    pub part_keys: Vec<PartKey>,
    pub parts: Parts,
    /// The parts file the parts came from (so the report scores each part).
    pub parts_file: Option<crate::core::pipeline::PartsFile>,
    pub grid_fps: f64,
    pub source_seconds: f64,
}

/// Runs the pipeline over every frame and composes the output motion.
pub fn bake(m: &Motion, opts: &BakeOptions) -> Result<Baked> {
    if m.frames() == 0 {
        // `bvh::read_file` refuses such a file, naming its line; a motion built otherwise
        // is refused here rather than panicking below.
        anyhow::bail!("the motion has no frames: nothing to bake");
    }
    let sk = &m.skeleton;
    // Changes below the file's printed precision are not motion.
    let mut pcfg = opts.pipeline.clone();
    pcfg.keys.precision = pcfg.keys.precision.or(m.precision);
    let mut pipe = Pipeline::new(sk, m.frame_time, &pcfg)?;
    TimingEntry::check_all(
        &opts.pipeline.timing,
        pipe.parts(),
        opts.pipeline.parts.is_some(),
        m.frames(),
    )?;
    let mut out = Output::default();
    let mut drawings = Vec::new();
    let mut part_keys = Vec::new();
    let mut pose = Pose::default();
    for f in 0..m.frames() {
        sk.pose_into(m.frame(f), &mut pose);
        out.clear();
        pipe.push(sk, &pose, &mut out);
        drawings.extend_from_slice(&out.drawings);
        part_keys.extend_from_slice(&out.part_keys);
    }
    out.clear();
    pipe.finish(&mut out);
    drawings.extend_from_slice(&out.drawings);
    part_keys.extend_from_slice(&out.part_keys);
    let parts = pipe.parts().clone();
    let grid_fps = opts.pipeline.grid_fps;
    let motion = compose(m, &drawings, &parts, grid_fps, opts.out);
    Ok(Baked {
        motion,
        drawings,
        part_keys,
        parts,
        parts_file: opts.pipeline.parts.clone(),
        grid_fps,
        source_seconds: m.frames().saturating_sub(1) as f64 * m.frame_time,
    })
}

/// The output motion: at each output frame, every part shows its latest drawing.
pub fn compose(
    m: &Motion,
    drawings: &[Drawing],
    parts: &Parts,
    grid_fps: f64,
    rate: OutRate,
) -> Motion {
    let sk = &m.skeleton;
    let grid = Grid {
        fps: grid_fps,
        on: 1,
    };
    let last_t = m.frames().saturating_sub(1) as f64 * m.frame_time;
    let (frame_time, frames) = match rate {
        OutRate::Source => (m.frame_time, m.frames()),
        OutRate::Fps(_) if m.frames() == 0 => (m.frame_time, 0),
        OutRate::Fps(fps) => (1.0 / fps, (last_t * fps + 1e-9).floor() as usize + 1),
    };
    // Per part: its drawings in grid order, each with its channel values computed once.
    let mut held = HeldDrawings::new(parts.len());
    for d in drawings {
        let mut buf = Vec::new();
        m.values_at(d.source_time, &mut buf);
        held.push(d.part, d.grid_frame, buf);
    }
    held.sort();
    let mut values = Vec::with_capacity(frames * sk.channel_count());
    for j in 0..frames {
        held.advance_to(grid.floor(j as f64 * frame_time));
        held.compose(sk, parts, &mut values);
    }
    Motion {
        skeleton: sk.clone(),
        frame_time,
        values,
        warnings: Vec::new(),
        precision: None,
    }
}

/// One drawing in the report.
#[derive(Debug, Clone, Serialize)]
pub struct ReportDrawing {
    pub part: String,
    pub grid_frame: u64,
    pub source_time: f64,
    pub source_frame: f64,
    pub kind: DrawingKind,
    /// Grid frames until the part's next drawing (to the end of the take for the last).
    pub hold: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PartSummary {
    pub part: String,
    pub on: u32,
    pub drawings: usize,
    pub keys: usize,
    pub drawings_per_second: f64,
    pub hold_histogram: BTreeMap<u64, usize>,
}

/// How far the shown poses are from the source's key poses.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct KeyPoseError {
    /// Keys measured.
    pub keys: usize,
    /// Mean over keys of the mean joint world-position error, in file units.
    pub mean_position_error: f64,
    /// The worst key's mean joint world-position error, in file units.
    pub max_position_error: f64,
    /// Mean over keys of the mean joint rotation error, degrees.
    pub mean_rotation_error_deg: f64,
    /// The rest pose's extent (file units), to read the errors against.
    pub body_extent: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub file: String,
    pub grid_fps: f64,
    pub source_seconds: f64,
    pub parts: Vec<PartSummary>,
    pub drawings_per_second: f64,
    pub hold_histogram: BTreeMap<u64, usize>,
    /// koma's output against the key poses: the best drawing within ±1 grid frame of each key.
    pub key_pose_error: KeyPoseError,
    /// Naive stepping (sample and hold every `on`-th grid frame) measured the same way.
    pub naive_key_pose_error: KeyPoseError,
    /// `koma score` of what was written (when written at the source's rate).
    pub score: Option<crate::offline::score::Score>,
    pub drawings: Vec<ReportDrawing>,
}

impl Baked {
    /// How `koma score` rates this bake: its grid, its first part's exposure, its parts.
    pub fn score_options(&self) -> crate::offline::score::ScoreOptions {
        crate::offline::score::ScoreOptions {
            grid_fps: self.grid_fps,
            on: self.parts.on.first().copied().unwrap_or(3),
            parts: self.parts_file.clone(),
            ..Default::default()
        }
    }

    /// The report, its score that of the baked motion (when at the source's rate).
    pub fn report(&self, source: &Motion, file: &str) -> Report {
        let score = (self.motion.frames() == source.frames())
            .then(|| crate::offline::score::score(source, &self.motion, &self.score_options()).ok())
            .flatten();
        self.report_scored(source, file, score)
    }

    /// The report with a score already computed (the batch scores what it wrote, read back).
    pub fn report_scored(
        &self,
        source: &Motion,
        file: &str,
        score: Option<crate::offline::score::Score>,
    ) -> Report {
        let grid = Grid {
            fps: self.grid_fps,
            on: 1,
        };
        let end_g = grid.floor(self.source_seconds) + 1;
        // A drawing is on screen for at least one grid frame: rates are per the longer of the
        // file and one grid frame, so a 1-frame file is 1 drawing in 1/24 s, not in 0 s.
        let shown_s = self.source_seconds.max(1.0 / self.grid_fps);
        let mut drawings = Vec::new();
        let mut parts = Vec::new();
        let mut all_hist = BTreeMap::new();
        for p in 0..self.parts.len() {
            let mut mine: Vec<&Drawing> = self.drawings.iter().filter(|d| d.part == p).collect();
            mine.sort_by_key(|d| d.grid_frame);
            let mut hist = BTreeMap::new();
            for (i, d) in mine.iter().enumerate() {
                let next = mine.get(i + 1).map_or(end_g, |n| n.grid_frame);
                let hold = next.saturating_sub(d.grid_frame).max(1);
                *hist.entry(hold).or_insert(0) += 1;
                *all_hist.entry(hold).or_insert(0) += 1;
                drawings.push(ReportDrawing {
                    part: self.parts.names[p].clone(),
                    grid_frame: d.grid_frame,
                    source_time: d.source_time,
                    source_frame: d.source_time / source.frame_time,
                    kind: d.kind,
                    hold,
                });
            }
            parts.push(PartSummary {
                part: self.parts.names[p].clone(),
                on: self.parts.on[p],
                drawings: mine.len(),
                keys: mine.iter().filter(|d| d.kind == DrawingKind::Key).count(),
                drawings_per_second: mine.len() as f64 / shown_s,
                hold_histogram: hist,
            });
        }
        let total: usize = parts.iter().map(|p| p.drawings).sum();
        let naive = naive_drawings(&self.parts, self.grid_fps, self.source_seconds);
        Report {
            file: file.to_string(),
            grid_fps: self.grid_fps,
            source_seconds: self.source_seconds,
            drawings_per_second: total as f64 / self.parts.len().max(1) as f64 / shown_s,
            hold_histogram: all_hist,
            key_pose_error: key_pose_error(
                source,
                &self.part_keys,
                &self.drawings,
                &self.parts,
                self.grid_fps,
            ),
            naive_key_pose_error: key_pose_error(
                source,
                &self.part_keys,
                &naive,
                &self.parts,
                self.grid_fps,
            ),
            score,
            parts,
            drawings,
        }
    }
}

/// Naive stepping: every part shows the source pose at every `on`-th grid frame.
pub fn naive_drawings(parts: &Parts, grid_fps: f64, seconds: f64) -> Vec<Drawing> {
    let mut v = Vec::new();
    for p in 0..parts.len() {
        let grid = Grid {
            fps: grid_fps,
            on: parts.on[p],
        };
        let mut g = 0;
        while grid.time(g) <= seconds + 1e-9 {
            v.push(Drawing {
                part: p,
                grid_frame: g,
                source_time: grid.time(g),
                kind: if g == 0 {
                    DrawingKind::First
                } else {
                    DrawingKind::Inbetween
                },
            });
            g += grid.on as u64;
        }
    }
    v
}

/// For each part key: the drawing of that part within ±1 grid frame of the key's time whose
/// pose is closest to the key pose (the part's joints, world positions and rotations).
pub fn key_pose_error(
    m: &Motion,
    keys: &[PartKey],
    drawings: &[Drawing],
    parts: &Parts,
    grid_fps: f64,
) -> KeyPoseError {
    let sk = &m.skeleton;
    let grid = Grid {
        fps: grid_fps,
        on: 1,
    };
    let mut world_key = Vec::new();
    let (mut sum_pos, mut max_pos, mut sum_rot, mut count) = (0.0, 0.0f64, 0.0, 0usize);
    for k in keys {
        let joints = parts.joints(k.part);
        if joints.is_empty() || k.frame >= m.frames() {
            continue;
        }
        let key_pose = sk.pose(m.frame(k.frame));
        sk.world_positions(&key_pose, &mut world_key);
        let gk = grid.key_frame(k.time) as i64;
        let mut best: Option<(f64, f64)> = None;
        for d in drawings
            .iter()
            .filter(|d| d.part == k.part && (d.grid_frame as i64 - gk).abs() <= 1)
        {
            let (pos, rot) = drawing_error(m, d.source_time, &key_pose, &world_key, &joints);
            if best.is_none_or(|(bp, _)| pos < bp) {
                best = Some((pos, rot));
            }
        }
        // No drawing near the key at all: what is on screen then is the measure.
        let (pos, rot) = best.unwrap_or_else(|| {
            on_screen_error(m, k, drawings, &joints, grid_fps, &key_pose, &world_key)
        });
        sum_pos += pos;
        sum_rot += rot;
        max_pos = max_pos.max(pos);
        count += 1;
    }
    let c = count.max(1) as f64;
    KeyPoseError {
        keys: count,
        mean_position_error: sum_pos / c,
        max_position_error: max_pos,
        mean_rotation_error_deg: sum_rot / c,
        body_extent: sk.rest_extent(),
    }
}

fn on_screen_error(
    m: &Motion,
    k: &PartKey,
    drawings: &[Drawing],
    joints: &[usize],
    grid_fps: f64,
    key_pose: &Pose,
    world_key: &[DVec3],
) -> (f64, f64) {
    let g = Grid {
        fps: grid_fps,
        on: 1,
    }
    .floor(k.time);
    drawings
        .iter()
        .filter(|d| d.part == k.part && d.grid_frame <= g)
        .max_by_key(|d| d.grid_frame)
        .map_or((0.0, 0.0), |d| {
            drawing_error(m, d.source_time, key_pose, world_key, joints)
        })
}

/// How far the pose at `source_time` is from a key pose, over `joints`: mean world-position
/// distance (file units) and mean rotation angle (degrees).
fn drawing_error(
    m: &Motion,
    source_time: f64,
    key_pose: &Pose,
    world_key: &[DVec3],
    joints: &[usize],
) -> (f64, f64) {
    let sk = &m.skeleton;
    let mut vals = Vec::new();
    m.values_at(source_time, &mut vals);
    let pose = sk.pose(&vals);
    let mut world = Vec::new();
    sk.world_positions(&pose, &mut world);
    let n = joints.len() as f64;
    let pos = joints
        .iter()
        .map(|&j| (world[j] - world_key[j]).length())
        .sum::<f64>()
        / n;
    let rot = joints
        .iter()
        .map(|&j| rotation_angle(pose.rotations[j], key_pose.rotations[j]).to_degrees())
        .sum::<f64>()
        / n;
    (pos, rot)
}
