//! One performer's state machine: `push(frame) → events` — per-joint keys, part keys and
//! drawings — with no sockets and no clocks. The offline commands and the live daemon are
//! two drivers of this one type.
//!
//! Owns: the part-key merge — from the parts' stops and extremes (each a key at its own
//! frame; an extreme within half a film frame of a stop is that stop's key), or from the
//! joints' keys ([`JointKeyer`], its own module; those within one exposure become one part key,
//! at the frame where the part as a whole moves slowest) — per-part animation ([`Parts`],
//! 部分アニメ), timing overrides, and [`Pipeline`].
//!
//! Invariants: every buffer is bounded by the settings (window, lookahead, gap, exposure),
//! never by the stream's length; source time is `frame index × frame_time`.

use std::collections::VecDeque;

/// Settings a pipeline cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error("grid fps must be positive, got {0}")]
    GridFps(f64),
    #[error("{0}: {1}")]
    Setting(&'static str, settings::SettingError),
}
use serde::Serialize;

use crate::core::detect::EventKind;
use crate::core::extremes::{Extreme, ExtremeKeyer};
use crate::core::keys::KeyParams;
use crate::core::settings;
use crate::core::skeleton::{Pose, Skeleton};
use crate::core::stops::{Stop, StopKeyer, View, REACH_S};
use crate::core::timing::{Drawing, Grid, Inbetweens, PlanKey, Planner};

pub use crate::core::joint_keyer::JointKeyer;
pub use crate::core::lanes::JointEvent;
pub use crate::core::parts::{name_matches, PartSpec, Parts, PartsFile, TimingEntry};

/// Live: drawings are decided at least this long (seconds, and at least a source frame)
/// before they are due (`t + delay`), so a sender can release them at their exact time even
/// when the input frame that decides them comes a little late (a scheduler hiccup, the
/// network's jitter). Without it a drawing is decided by the frame due with it, and one
/// late frame leaves it to the deadline ([`crate::core::stream::StreamCore::decide_early`]).
pub const DECISION_LEAD_S: f64 = 0.015;

/// [`DECISION_LEAD_S`] in whole source frames at `frame_time`, at least one.
pub fn decision_lead_frames(frame_time: f64) -> usize {
    ((DECISION_LEAD_S / frame_time - 1e-9).ceil() as usize).max(1)
}

/// Where a part's keys come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PartKeySource {
    /// The part's stops (the stop finder, `core::stops`): prominent minima of how fast the part moves,
    /// in both views, at every scale from 50 to 200 ms, each keyed at its own frame.
    #[default]
    Stops,
    /// Its joints' keys merged within one exposure, at the frame where the part is slowest
    /// (the paper's per-joint keys as raw material; koma before the stop finder).
    Joints,
}

/// A part that has turned less than this (radians, mean over its joints) since its last key
/// shows the same drawing: a stop there is not a new key (0.006°: a hold, give or take the
/// file's printed precision).
pub const SAME_POSE_RAD: f64 = 1e-4;

/// An extreme crowded into the exposure slot of the key before it still gets a drawing when
/// the part's limb points have moved this far from that key's pose (body heights, mean over
/// the points: 4 %): showing the key's drawing there would miss the extreme by more than
/// naive stepping typically does (0.3–6 % at the corpus takes' extremes, mostly 1–2 %).
pub const CROWDED_EXTREME_BH: f64 = 0.04;

/// Stops of one part within this (seconds) of each other are one key: the same stop seen
/// at several scales or in both views, a frame or two apart at 100–120 fps.
pub const STOP_MERGE_S: f64 = 0.015;

/// Live, part keys from stops: at most how many source frames after a limited frame is due
/// (its source time) the pipeline hands it out, at `frame_time` and a stop lookahead of
/// `lookahead` frames — the slowest scale's half window and the lookahead (after frame `n`
/// every stop up to `n − half − lookahead` is known: `StopKeyer::horizon`), and the lead
/// drawings are decided by before they are due ([`decision_lead_frames`]). Nothing else
/// waits: a group of stops is keyed once its first member is known (`merge_stops`), and a
/// grid frame is decided once the keys up to its own time are (`Planner::advance`), so the
/// grid adds nothing.
pub fn live_stop_lag_frames(frame_time: f64, lookahead: usize) -> usize {
    let scales = &crate::core::stops::SCALES_S;
    let half = crate::core::stops::scale_frames(scales[scales.len() - 1], frame_time) / 2;
    half + lookahead + decision_lead_frames(frame_time)
}

/// The longest stop lookahead (frames, at least 1) with which every drawing is handed out by
/// the time it is due at output delay `delay_s` (see [`live_stop_lag_frames`]).
pub fn live_stop_lookahead_frames(delay_s: f64, frame_time: f64) -> usize {
    live_stops(delay_s, frame_time).lookahead
}

/// How the live stop finder runs within an output delay at one capture rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveStops {
    /// Its lookahead, frames.
    pub lookahead: usize,
    /// Whether every drawing is decided by the time it is due (the delay is at least the
    /// rate's [`live_floor_s`]).
    pub on_time: bool,
}

/// The live stop finder at output delay `delay_s` and `frame_time`: every scale, and what is
/// left of the delay as lookahead (at least a frame).
pub fn live_stops(delay_s: f64, frame_time: f64) -> LiveStops {
    let budget = (delay_s / frame_time + 1e-9).floor() as usize;
    let fixed = live_stop_lag_frames(frame_time, 0);
    LiveStops {
        lookahead: budget.saturating_sub(fixed).max(1),
        on_time: fixed + live_min_lookahead_frames(frame_time) <= budget,
    }
}

/// The shortest stop lookahead a live stream runs with: a minimum flat for this long counts
/// as a stop. Shorter, the finder takes far more shallow minima for stops (measured at
/// 100–120 fps with one frame: 25 % more drawings, worse at the stops); the slower scales
/// (150, 200 ms) are kept too, since without them the stops are much worse (see the
/// README's live section).
pub const LIVE_MIN_LOOKAHEAD_S: f64 = 0.05;

/// [`LIVE_MIN_LOOKAHEAD_S`] in whole frames at `frame_time`, at least one.
pub fn live_min_lookahead_frames(frame_time: f64) -> usize {
    ((LIVE_MIN_LOOKAHEAD_S / frame_time + 1e-9).floor() as usize).max(1)
}

/// The smallest output delay (seconds) at which a stream at `frame_time` has every drawing
/// decided by the time it is due, with every stop scale and [`LIVE_MIN_LOOKAHEAD_S`] of
/// lookahead: live, a stream runs at D or at this, whichever is longer.
pub fn live_floor_s(frame_time: f64) -> f64 {
    live_stop_lag_frames(frame_time, live_min_lookahead_frames(frame_time)) as f64 * frame_time
}

/// The delay a live stream at `frame_time` runs at with `cfg`: its output delay, or with the
/// parts' keys from stops the rate's [`live_floor_s`] where that is longer (with the joints'
/// keys the configuration checks D covers them); `None` offline.
pub fn stream_delay_s(cfg: &PipelineConfig, frame_time: f64) -> Option<f64> {
    match cfg.part_keys {
        PartKeySource::Stops => cfg.output_delay_s.map(|d| d.max(live_floor_s(frame_time))),
        PartKeySource::Joints => cfg.output_delay_s,
    }
}

/// Everything a pipeline needs besides the skeleton.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// Where part keys come from.
    pub part_keys: PartKeySource,
    /// How long after a stop the finder waits for the speed to rise (at most
    /// [`REACH_S`]; live, what the delay allows).
    pub stop_lookahead_s: f64,
    pub keys: KeyParams,
    pub grid_fps: f64,
    pub on: u32,
    pub inbetweens: Inbetweens,
    /// Default spacing weight of every key.
    pub ease: f64,
    /// Key the parts' extremes too (where their path turns), beside their stops.
    pub extremes: bool,
    pub parts: Option<PartsFile>,
    pub timing: Vec<TimingEntry>,
    /// Live: drawings for source time `t` are decided once the source reaches `t + delay`
    /// (so inbetweens can ease toward a next key already known). `None` = offline: decided
    /// at `finish`, every key known.
    pub output_delay_s: Option<f64>,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            part_keys: PartKeySource::Stops,
            stop_lookahead_s: REACH_S,
            keys: KeyParams::default(),
            grid_fps: settings::GRID_FPS,
            on: settings::EXPOSURE,
            inbetweens: Inbetweens::Auto,
            ease: settings::EASE,
            extremes: true,
            parts: None,
            timing: Vec::new(),
            output_delay_s: None,
        }
    }
}

/// A key of a whole part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PartKey {
    pub part: usize,
    pub frame: usize,
    pub time: f64,
    pub weight: f64,
    pub forced: bool,
}

/// What a push produced.
#[derive(Debug, Clone, Default)]
pub struct Output {
    pub joint_events: Vec<JointEvent>,
    pub part_keys: Vec<PartKey>,
    pub drawings: Vec<Drawing>,
}

impl Output {
    pub fn clear(&mut self) {
        self.joint_events.clear();
        self.part_keys.clear();
        self.drawings.clear();
    }
}

#[derive(Clone)]
struct PartState {
    /// Lanes (indices into the keyer's joints) of this part.
    lanes: Vec<usize>,
    exposure_frames: usize,
    pending: Vec<usize>,
    /// Stops and extremes not yet keyed, by frame: (frame, cause, scale).
    stops: Vec<(usize, Cause, usize)>,
    /// How far the part had travelled at its last key (see [`StopKeyer::travelled`]).
    last_key_travel: Option<f64>,
    walls: Vec<(usize, f64)>,
    last_key: Option<usize>,
    forced: Vec<(usize, u64)>,
    weights: Vec<(usize, f64)>,
    planner: Planner,
    /// Stops up to this frame belong to the last group decided: one found after it was
    /// decided (a coarser scale, reported later) is part of it, not a key of its own.
    grouped_until: Option<usize>,
}

impl PartState {
    /// A stop or extreme found, in frame order; one within the last group decided is part
    /// of it (`grouped_until`) and dropped.
    fn add_stop(&mut self, frame: usize, cause: Cause, scale: usize) {
        if self.grouped_until.is_some_and(|g| frame <= g) {
            return;
        }
        let at = self.stops.partition_point(|x| x.0 <= frame);
        self.stops.insert(at, (frame, cause, scale));
    }
}

/// One performer: frames in, drawings out.
#[derive(Clone)]
pub struct Pipeline {
    keyer: JointKeyer,
    /// Part keys from stops (`None`: from the joints' keys).
    stop_keyer: Option<StopKeyer>,
    stop_buf: Vec<Stop>,
    /// Part keys at extremes too (with the stops).
    extreme_keyer: Option<ExtremeKeyer>,
    extreme_buf: Vec<Extreme>,
    /// An extreme within this many frames of a stop is shown by the stop's drawing.
    extreme_merge_frames: usize,
    merge_frames: usize,
    parts: Parts,
    states: Vec<PartState>,
    frame_time: f64,
    ease: f64,
    output_delay_s: Option<f64>,
    /// Part speed (sum of the part's joints' filtered speed) by filtered index, per part;
    /// `speed_base` is the filtered index of the front.
    speeds: Vec<VecDeque<f64>>,
    speed_base: usize,
    /// [`decision_lead_frames`] at this stream's rate.
    lead_frames: usize,
    events: Vec<JointEvent>,
}

impl Pipeline {
    pub fn new(
        skeleton: &Skeleton,
        frame_time: f64,
        cfg: &PipelineConfig,
    ) -> Result<Pipeline, PipelineError> {
        if !(cfg.grid_fps > 0.0 && cfg.grid_fps.is_finite()) {
            return Err(PipelineError::GridFps(cfg.grid_fps));
        }
        settings::exposure(cfg.on as f64).map_err(|e| PipelineError::Setting("exposure", e))?;
        settings::ease(cfg.ease).map_err(|e| PipelineError::Setting("ease", e))?;
        // Live, keys from stops: never below what this rate needs for every drawing to be
        // decided in time.
        let output_delay_s = stream_delay_s(cfg, frame_time);
        let joints = skeleton.rotating_joints();
        let keyer = JointKeyer::new(skeleton, frame_time, &cfg.keys, joints.clone());
        let parts = match &cfg.parts {
            Some(f) => Parts::resolve(f, skeleton, cfg.on),
            None => Parts::whole(skeleton, cfg.on),
        };
        let mut states = Vec::new();
        for p in 0..parts.len() {
            let lanes: Vec<usize> = (0..joints.len())
                .filter(|&l| parts.of_joint[joints[l]] == p)
                .collect();
            let grid = Grid {
                fps: cfg.grid_fps,
                on: parts.on[p],
            };
            let exposure_frames = ((grid.exposure_s() / frame_time).round() as usize).max(1);
            let applies = |e: &TimingEntry| e.part.as_ref().is_none_or(|n| *n == parts.names[p]);
            let mut forced: Vec<(usize, u64)> = cfg
                .timing
                .iter()
                .filter(|e| applies(e))
                .filter_map(|e| e.hold.map(|h| (e.frame, h)))
                .collect();
            forced.sort_unstable();
            let weights = cfg
                .timing
                .iter()
                .filter(|e| applies(e))
                .filter_map(|e| e.weight.map(|w| (e.frame, w)))
                .collect();
            states.push(PartState {
                lanes,
                exposure_frames,
                pending: Vec::new(),
                stops: Vec::new(),
                last_key_travel: None,
                walls: Vec::new(),
                last_key: None,
                forced,
                weights,
                planner: Planner::new(p, grid, cfg.inbetweens, cfg.ease),
                grouped_until: None,
            });
        }
        let r = keyer.resolved();
        let max_exposure = states.iter().map(|s| s.exposure_frames).max().unwrap_or(1);
        let speed_cap =
            max_exposure + r.detect.lookahead + r.detect.min_gap + r.delay_comp_frames + 8;
        let stop_keyer = match cfg.part_keys {
            PartKeySource::Stops => {
                let lists: Vec<Vec<usize>> = (0..parts.len()).map(|p| parts.joints(p)).collect();
                // Live, the lookahead also fits the delay in whole frames at this stream's
                // rate (the settings' seconds leave out the frames the bookkeeping takes).
                let lookahead_s = match output_delay_s {
                    Some(d) => cfg
                        .stop_lookahead_s
                        .min(live_stops(d, frame_time).lookahead as f64 * frame_time),
                    None => cfg.stop_lookahead_s,
                };
                Some(StopKeyer::new(skeleton, frame_time, &lists, lookahead_s))
            }
            PartKeySource::Joints => None,
        };
        let extreme_merge_frames = ((0.5 / cfg.grid_fps) / frame_time).round() as usize;
        // Live, extremes are found within the stops' latency.
        // (Not on a flat skeleton, a VMC stream of unknown names: its limb points have no
        // places relative to one another, as for the shape view.)
        let extreme_keyer = stop_keyer
            .as_ref()
            .filter(|_| cfg.extremes && crate::core::stops::has_shape(skeleton))
            .map(|k| {
                let room = match output_delay_s {
                    Some(_) => k.latency_frames(),
                    None => usize::MAX,
                };
                let lists: Vec<Vec<usize>> = (0..parts.len()).map(|p| parts.joints(p)).collect();
                ExtremeKeyer::new(skeleton, frame_time, &lists, room)
            });
        Ok(Pipeline {
            stop_keyer,
            stop_buf: Vec::new(),
            extreme_keyer,
            extreme_buf: Vec::new(),
            extreme_merge_frames,
            merge_frames: merge_frames(frame_time),
            speeds: vec![VecDeque::with_capacity(speed_cap); parts.len()],
            keyer,
            parts,
            states,
            frame_time,
            ease: cfg.ease,
            output_delay_s,
            speed_base: 0,
            lead_frames: decision_lead_frames(frame_time),
            events: Vec::new(),
        })
    }

    pub fn parts(&self) -> &Parts {
        &self.parts
    }

    pub fn keyer(&self) -> &JointKeyer {
        &self.keyer
    }

    pub fn frame_time(&self) -> f64 {
        self.frame_time
    }

    /// Live, the output delay this stream runs at: the configured one, or this rate's
    /// [`live_floor_s`] if that is longer; `None` offline.
    pub fn output_delay_s(&self) -> Option<f64> {
        self.output_delay_s
    }

    /// The first grid frame (on the finest grid of the parts) for which some part's drawing
    /// is not decided yet.
    pub fn undecided_grid(&self) -> u64 {
        self.states
            .iter()
            .map(|s| s.planner.undecided())
            .min()
            .unwrap_or(u64::MAX)
    }

    pub fn grid_fps(&self) -> f64 {
        self.states.first().map_or(24.0, |s| s.planner.grid().fps)
    }

    /// Source frames between a frame's arrival and the moment every drawing up to it is
    /// decided (keys final plus half an exposure of the slowest part).
    pub fn latency_frames(&self) -> usize {
        let max_exp = self
            .states
            .iter()
            .map(|s| s.exposure_frames)
            .max()
            .unwrap_or(1);
        let stops = self
            .stop_keyer
            .as_ref()
            .map_or(0, |k| k.latency_frames() + self.merge_frames);
        self.keyer.latency_frames().max(stops) + max_exp
    }

    /// Live control: a new exposure for a part (or every part), from the next undecided grid frame.
    pub fn set_exposure(&mut self, part: Option<usize>, on: u32) {
        for (i, s) in self.states.iter_mut().enumerate() {
            if part.is_none_or(|p| p == i) {
                s.planner.set_exposure(on);
                s.exposure_frames =
                    ((s.planner.grid().exposure_s() / self.frame_time).round() as usize).max(1);
            }
        }
    }

    /// Live control: the default spacing weight for keys found from now on.
    pub fn set_ease(&mut self, w: f64) {
        self.ease = w.clamp(0.0, 1.0);
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        self.keyer.hints(h);
        if let Some(k) = &self.stop_keyer {
            k.hints(h);
        }
        if let Some(k) = &self.extreme_keyer {
            k.hints(h);
        }
        h.note(&self.states);
        for (s, q) in self.states.iter().zip(&self.speeds) {
            h.note(&s.lanes);
            h.note_ends(q);
        }
    }

    /// Feeds the next frame's pose.
    pub fn push(&mut self, skeleton: &Skeleton, pose: &Pose, out: &mut Output) {
        self.events.clear();
        self.keyer.push(skeleton, pose, &mut self.events);
        self.stop_buf.clear();
        if let Some(k) = &mut self.stop_keyer {
            k.push(
                skeleton,
                pose,
                self.keyer.rotation_speeds(),
                &mut self.stop_buf,
            );
        }
        self.extreme_buf.clear();
        if let Some(k) = &mut self.extreme_keyer {
            // The stop keyer's forward kinematics of this pose, not computed twice.
            let world = self.stop_keyer.as_ref().and_then(|s| s.world());
            k.push(skeleton, pose, world, &mut self.extreme_buf);
        }
        self.after_keyer(out, false);
    }

    /// The stream ended: flushes everything, down to the last drawing.
    pub fn finish(&mut self, out: &mut Output) {
        self.events.clear();
        self.keyer.finish(&mut self.events);
        self.stop_buf.clear();
        if let Some(k) = &mut self.stop_keyer {
            k.finish(&mut self.stop_buf);
        }
        self.extreme_buf.clear();
        if let Some(k) = &mut self.extreme_keyer {
            k.finish(&mut self.extreme_buf);
        }
        self.after_keyer(out, true);
        let frames = self.keyer.frames_in();
        if frames > 0 {
            let last_t = (frames - 1) as f64 * self.frame_time;
            for s in self.states.iter_mut() {
                s.planner.finish(last_t, &mut out.drawings);
            }
        }
    }

    fn after_keyer(&mut self, out: &mut Output, finishing: bool) {
        // Part speeds for the new filtered rows.
        let (first, rows) = self.keyer.filtered();
        let n = self.keyer.joints().len().max(1);
        for (ri, row) in rows.chunks(n).enumerate() {
            debug_assert_eq!(
                first + ri,
                self.speed_base + self.speeds.first().map_or(0, |q| q.len())
            );
            for (p, s) in self.states.iter().enumerate() {
                let v: f64 = s.lanes.iter().map(|&l| row[l]).sum();
                self.speeds[p].push_back(v);
            }
        }
        let comp = self.keyer.resolved().delay_comp_frames;
        // Route joint events to parts.
        for e in &self.events {
            let joint = self.keyer.joints()[e.lane];
            let p = self.parts.of_joint[joint];
            match e.kind {
                EventKind::Key if self.stop_keyer.is_some() => {}
                EventKind::Key => {
                    let pend = &mut self.states[p].pending;
                    let at = pend.partition_point(|&f| f <= e.frame);
                    pend.insert(at, e.frame);
                }
                EventKind::Wall => {
                    let sp = speed_at(&self.speeds[p], self.speed_base, e.frame + comp);
                    self.states[p].walls.push((e.frame, sp));
                }
            }
        }
        out.joint_events.extend_from_slice(&self.events);
        let found = self
            .stop_buf
            .iter()
            .map(|st| (st.part, st.frame, Cause::Stop(st.view), st.scale))
            .chain(
                self.extreme_buf
                    .iter()
                    .map(|e| (e.part, e.frame, Cause::Extreme, e.scale)),
            );
        for (part, frame, cause, scale) in found {
            self.states[part].add_stop(frame, cause, scale);
        }
        // Keys from stops wait for nothing else: the walls (from the joints) known by then
        // split the spacing, later ones are not waited for.
        let horizon = match &self.stop_keyer {
            Some(k) => match (
                k.horizon(),
                self.extreme_keyer.as_ref().map(|e| e.horizon()),
            ) {
                (h, None) => h,
                (Some(a), Some(Some(b))) => Some(a.min(b)),
                _ => None,
            },
            None => self.keyer.horizon(),
        };
        for p in 0..self.states.len() {
            if self.stop_keyer.is_some() {
                self.merge_stops(p, horizon, finishing, out);
            } else {
                self.merge_part(p, horizon, finishing, out);
            }
        }
        // Planners: keys are final up to the horizon.
        let frames = self.keyer.frames_in();
        if let (false, true, Some(delay)) = (finishing, frames > 0, self.output_delay_s) {
            // Decide the drawings a lead before they are due, so a sender can release them
            // at their exact time rather than on the next input frame.
            let now = (frames - 1) as f64 * self.frame_time - delay
                + self.lead_frames as f64 * self.frame_time;
            for s in self.states.iter_mut() {
                // Part keys are final up to the horizon, except where a cluster is still
                // open: its key can land anywhere from its first joint key on.
                let open = [
                    s.pending.first(),
                    s.stops.first().map(|x| &x.0),
                    s.forced.first().map(|f| &f.0),
                ]
                .into_iter()
                .flatten()
                .min()
                .copied();
                let known = match (horizon, open) {
                    (None, _) => -1.0,
                    (Some(h), None) => h as f64 * self.frame_time,
                    (Some(h), Some(f0)) => (h as f64).min(f0 as f64 - 1.0) * self.frame_time,
                };
                s.planner.advance(known, now, &mut out.drawings);
            }
        }
        // Trim part-speed history: events not yet seen lie after the horizon, and pending
        // keys are consumed within one exposure of it, so this stays bounded.
        if let Some(h) = horizon.filter(|&h| h != usize::MAX) {
            let oldest = self
                .states
                .iter()
                .filter_map(|s| s.pending.first().copied())
                .min()
                .unwrap_or(h + 1)
                .min(h + 1);
            let len = self.speeds.first().map_or(0, |q| q.len());
            let drop = (oldest + comp).saturating_sub(self.speed_base).min(len);
            for q in self.speeds.iter_mut() {
                q.drain(..drop);
            }
            self.speed_base += drop;
        }
    }

    fn merge_part(&mut self, p: usize, horizon: Option<usize>, finishing: bool, out: &mut Output) {
        let Some(h) = horizon else { return };
        let comp = self.keyer.resolved().delay_comp_frames;
        loop {
            let s = &mut self.states[p];
            // Forced keys (timing holds) join the stream once the horizon passes them.
            let next_forced = s.forced.first().copied();
            let f0 = match (s.pending.first().copied(), next_forced) {
                (Some(a), Some((b, _))) => a.min(b),
                (Some(a), None) => a,
                (None, Some((b, _))) => b,
                (None, None) => return,
            };
            let x = s.exposure_frames;
            let mut end = f0 + x;
            // A forced hold absorbs the joints' keys inside it.
            if let Some((f, hold)) = s.forced.first().copied().filter(|&(f, _)| f <= end) {
                let hold_s = hold as f64 / s.planner.grid().fps;
                end = end.max(f + (hold_s / self.frame_time).ceil() as usize);
            }
            if !finishing && end > h {
                return;
            }
            let cluster_end = s
                .pending
                .iter()
                .copied()
                .filter(|&f| f <= end)
                .max()
                .unwrap_or(f0);
            let forced_here = s.forced.iter().copied().find(|&(f, _)| f <= end);
            let (frame, hold, forced) = match forced_here {
                Some((f, hold)) => (f, hold, true),
                None => {
                    // The frame in the cluster's span where the part moves slowest.
                    let q = &self.speeds[p];
                    let best = (f0..=cluster_end)
                        .min_by(|&a, &b| {
                            speed_at(q, self.speed_base, a + comp).total_cmp(&speed_at(
                                q,
                                self.speed_base,
                                b + comp,
                            ))
                        })
                        .unwrap_or(f0);
                    (best, 0, false)
                }
            };
            let s = &mut self.states[p];
            s.pending.retain(|&f| f > end);
            s.forced.retain(|&(f, _)| f > end);
            self.emit_key(p, frame, hold, forced, out);
        }
    }

    /// Part keys from the part's stops, each at its own frame: stops within
    /// [`STOP_MERGE_S`] of the first of a group (the same stop seen at several scales or in
    /// both views) are one key, at the frame its finest scale found — where the part is
    /// actually slowest. A forced hold takes precedence and absorbs the stops inside it.
    fn merge_stops(&mut self, p: usize, horizon: Option<usize>, finishing: bool, out: &mut Output) {
        let Some(h) = horizon else { return };
        let tol = self.merge_frames;
        let ext_tol = self.extreme_merge_frames;
        loop {
            let s = &mut self.states[p];
            // A group that opens with an extreme waits for a stop within half a film frame.
            let group_end = s.stops.first().map(|&(f0, c, _)| match c {
                Cause::Extreme => f0 + tol.max(ext_tol),
                Cause::Stop(_) => f0 + tol,
            });
            let forced = s
                .forced
                .first()
                .copied()
                .filter(|&(f, _)| group_end.is_none_or(|e| f <= e));
            if let Some((f, hold)) = forced {
                let hold_s = hold as f64 / s.planner.grid().fps;
                let end = f + (hold_s / self.frame_time).ceil() as usize;
                if !finishing && end > h {
                    return;
                }
                s.stops.retain(|x| x.0 > end);
                s.forced.remove(0);
                s.last_key_travel = self.stop_keyer.as_ref().and_then(|k| k.travelled(p, f));
                self.emit_key(p, f, hold, true, out);
                continue;
            }
            let Some(end) = group_end else { return };
            // Decided once every stop up to its first member is known, with the members
            // found by then; one found later within the merge is absorbed (`grouped_until`).
            // The finest scales, which a group's key prefers, are reported first (their
            // windows are shortest), so waiting for the merge would change the key's frame
            // only between stops of one scale a frame apart, and would delay every drawing
            // by the merge (live: 15 ms and a frame). A group that opens with an extreme
            // takes the stops already found within its wider reach.
            let f0 = s.stops[0].0;
            if !finishing && f0 > h {
                return;
            }
            s.grouped_until = Some(f0 + tol);
            let n = s.stops.partition_point(|x| x.0 <= end);
            let (frame, cause) = s.stops[..n]
                .iter()
                .min_by_key(|x| (x.1 == Cause::Extreme, x.2, x.1.rank(), x.0))
                .map(|x| (x.0, x.1))
                .expect("a group holds its first stop");
            s.stops.drain(..n);
            // An extreme just after a key is shown by that key's drawing; one whose slot a
            // stop already found just after it will take is left to that stop.
            if cause == Cause::Extreme {
                let grid = s.planner.grid();
                let slot =
                    |f: usize| grid.replaced_slot(grid.key_frame(f as f64 * self.frame_time));
                let stop_after = s.stops.iter().any(|x| {
                    matches!(x.1, Cause::Stop(_))
                        && x.0 <= frame + s.exposure_frames
                        && slot(x.0) == slot(frame)
                });
                if stop_after || s.last_key.is_some_and(|l| frame <= l + ext_tol) {
                    continue;
                }
            }

            // A stop crowded onto the drawings of the one before (both within a grid frame)
            // is shown by that one's drawing, and so is one the part has not moved from
            // since (the two ends of a hold seen at several scales).
            let travel = self.stop_keyer.as_ref().and_then(|k| k.travelled(p, frame));
            let moved = match (s.last_key_travel, travel) {
                (Some(a), Some(b)) => (b - a).abs() >= SAME_POSE_RAD,
                _ => true,
            };
            let end = finishing
                .then(|| self.keyer.frames_in().saturating_sub(1) as f64 * self.frame_time);
            // An extreme that would share an exposure slot with the key before it is left
            // to that key's drawing, unless the part has moved far from it since
            // ([`CROWDED_EXTREME_BH`]) and a later inbetween can make room for it (the
            // planner owes no drawing yet): the rate stays the exposure's.
            let t = frame as f64 * self.frame_time;
            let room = cause != Cause::Extreme
                || s.planner.slot_free(t)
                || s.planner.can_owe()
                    && s.last_key
                        .and_then(|l| self.extreme_keyer.as_ref()?.moved(p, l, frame))
                        .is_some_and(|m| m >= CROWDED_EXTREME_BH);
            if moved && room && s.planner.fits(t, end) {
                s.last_key_travel = travel;
                self.emit_key(p, frame, 0, false, out);
            }
        }
    }

    /// Tells part `p`'s planner a key at `frame` (skipped unless after its last key).
    fn emit_key(&mut self, p: usize, frame: usize, hold: u64, forced: bool, out: &mut Output) {
        let x = self.states[p].exposure_frames;
        {
            let s = &mut self.states[p];
            if s.last_key.is_some_and(|l| frame <= l) {
                return;
            }
            let weight = s
                .weights
                .iter()
                .filter(|(f, _)| f.abs_diff(frame) <= x)
                .min_by_key(|(f, _)| f.abs_diff(frame))
                .map_or(self.ease, |&(_, w)| w);
            let prev = s.last_key.unwrap_or(0);
            let wall = s
                .walls
                .iter()
                .filter(|&&(f, _)| f > prev && f < frame)
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|&(f, _)| f as f64 * self.frame_time);
            s.walls.retain(|&(f, _)| f > frame);
            s.last_key = Some(frame);
            let time = frame as f64 * self.frame_time;
            s.planner.push_key(PlanKey {
                time,
                weight,
                hold,
                wall_before: wall,
            });
            out.part_keys.push(PartKey {
                part: p,
                frame,
                time,
                weight,
                forced,
            });
        }
    }
}

/// Frames within which stops are one key ([`STOP_MERGE_S`]).
fn merge_frames(frame_time: f64) -> usize {
    (STOP_MERGE_S / frame_time).round() as usize
}

/// Why a part is keyed at a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cause {
    Stop(View),
    Extreme,
}

impl Cause {
    /// Stops before extremes where both are one key (a stop is where the part is slowest).
    fn rank(self) -> usize {
        match self {
            Cause::Stop(v) => v as usize,
            Cause::Extreme => 2,
        }
    }
}

fn speed_at(q: &VecDeque<f64>, base: usize, idx: usize) -> f64 {
    match idx.checked_sub(base) {
        Some(i) if i < q.len() => q[i],
        Some(_) => q.back().copied().unwrap_or(f64::INFINITY),
        None => q.front().copied().unwrap_or(f64::INFINITY),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A group of stops is keyed once its first member is known, without waiting out the
    /// merge (live, that wait was part of every stream's delay); a member reported later
    /// within the merge (a coarser scale) is part of the group, not a key of its own; a stop
    /// past the merge is a key.
    #[test]
    fn a_stop_group_is_keyed_at_once_and_absorbs_its_late_members() {
        let m = crate::testing::cmu_take();
        let cfg = PipelineConfig {
            output_delay_s: Some(0.125),
            ..PipelineConfig::default()
        };
        let mut p = Pipeline::new(&m.skeleton, 0.01, &cfg).unwrap();
        // (At 100 fps the merge is 2 frames.)
        assert_eq!(p.merge_frames, 2);
        let mut out = Output::default();
        let stop = |f: usize, scale: usize| (f, Cause::Stop(View::Rotation), scale);
        let keys = |out: &Output| out.part_keys.iter().map(|k| k.frame).collect::<Vec<_>>();
        // The finest scale's stop at frame 10, known up to frame 10: keyed now.
        let (f, c, sc) = stop(10, 0);
        p.states[0].add_stop(f, c, sc);
        p.merge_stops(0, Some(10), false, &mut out);
        assert_eq!(keys(&out), [10], "keyed once its first member is known");
        // The same stop at the slowest scale, a frame later, reported later: absorbed.
        let (f, c, sc) = stop(11, 3);
        p.states[0].add_stop(f, c, sc);
        p.merge_stops(0, Some(20), false, &mut out);
        assert_eq!(keys(&out), [10], "a late member of the group is not a key");
        assert!(p.states[0].stops.is_empty());
        // A stop past the merge is a key of its own; not before the horizon reaches it.
        let (f, c, sc) = stop(14, 0);
        p.states[0].add_stop(f, c, sc);
        p.merge_stops(0, Some(13), false, &mut out);
        assert_eq!(keys(&out), [10]);
        p.merge_stops(0, Some(14), false, &mut out);
        assert_eq!(keys(&out), [10, 14]);
    }
}
