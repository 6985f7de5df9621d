//! One live stream's core, without sockets or clocks: frames (channel values) in; events and
//! the limited animation, frame by frame, out. The daemon owns one per performer; tests and
//! the offline bake can drive it the same way.
//!
//! Owns: the stream's pose history ([`History`], its own module: a ring of recent frames, so
//! drawings can show the pose at a source time in the past), the drawings each part is
//! holding, and the limited output aligned to the source frames: limited frame `j` is
//! emitted once every part's drawing for the grid frame holding `j`'s time is decided, so it
//! equals what `koma bake` writes. The unit tests are in `tests.rs` (the history's own, in
//! its module).
//!
//! Invariants: memory is bounded by the settings (delay, window, lookahead), not by how long
//! the stream runs.

mod history;
#[cfg(test)]
mod tests;

pub use history::{History, Precision};

use crate::core::pipeline::{Output, Parts, Pipeline, PipelineConfig, PipelineError};
use crate::core::sampling::{values_at, HeldDrawings, SampleScratch};
use crate::core::skeleton::{Pose, Skeleton};
use crate::core::timing::Grid;

/// What one frame produced.
#[derive(Clone, Debug, Default)]
pub struct Step {
    pub events: Output,
    /// Limited frames now complete, in order: (source frame index, the frame).
    pub limited: Vec<(usize, Limited)>,
}

/// One limited frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Limited {
    /// Its channel values, in the skeleton's layout.
    Values(Vec<f64>),
    /// Exactly the values of the limited frame before it (no part's drawing changed, as on
    /// most frames of a drawing held on twos or threes): not composed again.
    Held,
}

impl Limited {
    /// Appends this frame to frames of `channels` values laid out back to back in `out` (a
    /// held frame repeats the last one there).
    pub fn append_to(&self, out: &mut Vec<f64>, channels: usize) {
        match self {
            Limited::Values(v) => out.extend_from_slice(v),
            Limited::Held => {
                let start = out.len().saturating_sub(channels);
                out.extend_from_within(start..);
            }
        }
    }
}

/// Limited-frame buffers a stream keeps for reuse (a step hands out one or two).
const SPARE_BUFFERS: usize = 4;

/// How far before a drawing's grid time its source pose may lie and still be held.
pub const LOOKBACK_S: f64 = 1.0;

/// The most bytes a stream's pose history may hold (its rows of channel values when full):
/// sized in frames alone, a stream declaring 1e-4 s frames with 1,536 channels took 150 MB.
/// 1 MiB holds the delay and [`LOOKBACK_S`] whole for 55 joints of 6 channels at 400 Hz
/// in f64 (f32 VMC senders: twice that), and 256 joints at 100 Hz; beyond, the oldest frames
/// go first (a long hold shows the oldest pose kept, see [`StreamCore::history_kept_s`]).
pub const MAX_HISTORY_BYTES: usize = 1 << 20;

/// What one push writes and reads again within the same push, and never after: lent by the
/// caller ([`StreamCore::push_with`]), so that the streams one worker handles in turn share
/// it. With a thousand streams in turn a pose each (56 joints: 3 KB, ~50 cache lines) was
/// written from cold on every frame; shared, it stays in cache.
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    pose: Pose,
    /// Where a drawing's pose is sampled from the history.
    sample: SampleScratch,
}

/// One stream.
#[derive(Clone)]
pub struct StreamCore {
    pub skeleton: Skeleton,
    pub frame_time: f64,
    pipeline: Pipeline,
    history: History,
    /// Frames the history would keep without [`MAX_HISTORY_BYTES`].
    history_wanted: usize,
    /// Per part: drawings not yet superseded for the limited output.
    drawings: HeldDrawings,
    grid: Grid,
    limited_next: usize,
    /// The scratch [`StreamCore::push`] lends itself (callers of `push_with` bring theirs).
    own: Scratch,
    step: Step,
    finished: bool,
    /// Every joint in the VMC layout: poses are read without a channel walk.
    vmc_layout: bool,
    /// Buffers of limited frames handed back by the caller ([`StreamCore::recycle`]), so a
    /// live stream allocates none per frame.
    spare: Vec<Vec<f64>>,
    /// `drawings.changes()` when the last limited frame was composed, if one was.
    composed_at: Option<u64>,
    /// Limited frames before this were handed out ahead of their lookahead
    /// ([`StreamCore::decide_early`]); the stream's own decisions for them are not handed
    /// out again.
    shown: usize,
}

impl StreamCore {
    /// Channel values a frame carries ([`Skeleton::channel_count`], kept: counting walks
    /// every joint's record, which at a thousand streams is out of cache on every frame).
    pub fn channels(&self) -> usize {
        self.history.channels
    }

    pub fn new(
        skeleton: Skeleton,
        frame_time: f64,
        cfg: &PipelineConfig,
    ) -> Result<StreamCore, PipelineError> {
        StreamCore::with_precision(skeleton, frame_time, cfg, Precision::F64)
    }

    /// A stream whose history keeps values at `precision` (f32 for VMC senders, whose
    /// values are f32 to begin with).
    pub fn with_precision(
        skeleton: Skeleton,
        frame_time: f64,
        cfg: &PipelineConfig,
        precision: Precision,
    ) -> Result<StreamCore, PipelineError> {
        let pipeline = Pipeline::new(&skeleton, frame_time, cfg)?;
        // A drawing is decided once the source is the delay (or, if longer, the pipeline's
        // own latency) past its grid time, and its source pose lies at most 0.385 of its key
        // interval before that grid time (an eased inbetween, ease 1; 0.25 at the default
        // 0.5). `LOOKBACK_S` of look-back so holds key intervals up to 2.6 s (4 s at the
        // default ease) exactly; longer ones show the oldest frame held.
        let delay_frames = (pipeline.output_delay_s().unwrap_or(0.0) / frame_time).ceil() as usize;
        let wanted = delay_frames.max(pipeline.latency_frames())
            + (LOOKBACK_S / frame_time).ceil() as usize
            + 2;
        let n = skeleton.channel_count();
        let each = match precision {
            Precision::F64 => 8,
            Precision::F32 => 4,
        };
        // In bytes, with a cap: the frames the rate wants, as many as MAX_HISTORY_BYTES holds.
        let cap = wanted.min((MAX_HISTORY_BYTES / (n.max(1) * each)).max(2));
        let skeleton_vmc = skeleton.is_vmc_layout();
        Ok(StreamCore {
            drawings: HeldDrawings::new(pipeline.parts().len()),
            grid: Grid {
                fps: pipeline.grid_fps(),
                on: 1,
            },
            history: History::new(n, cap, precision),
            history_wanted: wanted,
            pipeline,
            skeleton,
            frame_time,
            limited_next: 0,
            own: Scratch::default(),
            step: Step::default(),
            finished: false,
            vmc_layout: skeleton_vmc,
            spare: Vec::new(),
            composed_at: None,
            shown: 0,
        })
    }

    pub fn parts(&self) -> &Parts {
        self.pipeline.parts()
    }

    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    pub fn pipeline_mut(&mut self) -> &mut Pipeline {
        &mut self.pipeline
    }

    /// Bytes the pose history holds when full (the bulk of a stream's memory).
    pub fn history_bytes(&self) -> usize {
        self.history.capacity_bytes()
    }

    /// Seconds of frames the history keeps, when [`MAX_HISTORY_BYTES`] made it shorter than
    /// the delay and [`LOOKBACK_S`] want (`None`: all of it is kept).
    pub fn history_kept_s(&self) -> Option<f64> {
        (self.history.cap < self.history_wanted)
            .then_some(self.history.cap as f64 * self.frame_time)
    }

    pub fn frames_in(&self) -> usize {
        self.history.end()
    }

    /// Hands a limited frame's buffer back (one of [`Step::limited`]'s, moved out) for the
    /// next limited frame to reuse; a few are kept.
    pub fn recycle(&mut self, v: Vec<f64>) {
        if self.spare.len() < SPARE_BUFFERS {
            self.spare.push(v);
        }
    }

    /// Notes the state the next [`StreamCore::push`] touches — its pose history row, the
    /// speed meter, the joint lanes, the parts' stop finders — for a caller to ask into
    /// cache before the next frame (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        self.history.hints(h);
        self.pipeline.hints(h);
    }

    /// Whether the skeleton has the live VMC layout (frames are read by
    /// [`Skeleton::pose_into_vmc`]).
    pub fn vmc_layout(&self) -> bool {
        self.vmc_layout
    }

    /// Feeds the next frame's channel values.
    pub fn push(&mut self, values: &[f64]) -> &mut Step {
        let mut own = std::mem::take(&mut self.own);
        self.feed(values, &mut own);
        self.own = own;
        &mut self.step
    }

    /// [`StreamCore::push`] with the caller's scratch (any, shared by any number of
    /// streams: what it holds before and after a push means nothing). The same frames give
    /// the same steps either way.
    pub fn push_with(&mut self, values: &[f64], scratch: &mut Scratch) -> &mut Step {
        self.feed(values, scratch);
        &mut self.step
    }

    fn feed(&mut self, values: &[f64], scratch: &mut Scratch) {
        self.step.events.clear();
        self.step.limited.clear();
        self.history.push(values);
        let pose = &mut scratch.pose;
        self.skeleton.pose_into_known(values, self.vmc_layout, pose);
        self.pipeline
            .push(&self.skeleton, pose, &mut self.step.events);
        self.after(&mut scratch.sample);
    }

    /// The stream ended: everything left is decided and emitted.
    pub fn finish(&mut self) -> &mut Step {
        self.step.events.clear();
        self.step.limited.clear();
        if !self.finished {
            self.finished = true;
            self.pipeline.finish(&mut self.step.events);
            let mut own = std::mem::take(&mut self.own);
            self.after(&mut own.sample);
            self.own = own;
        }
        &mut self.step
    }

    fn after(&mut self, sample: &mut SampleScratch) {
        self.compose_limited(sample);
        // Drawings first shown by an early decision are not reported twice (they were
        // composed above all the same: later frames hold them).
        if self.shown > 0 {
            let last = self.grid.floor((self.shown - 1) as f64 * self.frame_time);
            self.step.events.drawings.retain(|d| d.grid_frame > last);
        }
    }

    /// The first source frame whose limited frame has not been handed out.
    pub fn next_out(&self) -> usize {
        self.limited_next.max(self.shown)
    }

    /// Decides now, with the frames that have arrived, the limited frames before `end` (a
    /// source frame index, at most [`StreamCore::frames_in`]) that are not out yet: as if
    /// the stream had ended after its last frame. For a drawing that falls due while its
    /// lookahead is still missing (the sender stalled or stopped): the output shows the
    /// last poses on time instead of freezing until the stream times out. The stream
    /// itself is untouched and carries on if frames come again; its own later decisions
    /// for the frames handed out here are not handed out again (the first frame after them
    /// is composed whole, never [`Limited::Held`] against a frame it did not hand out).
    /// The step holds these frames and the drawings first shown in them (no joint events).
    pub fn decide_early(&mut self, end: usize) -> &mut Step {
        self.step.events.clear();
        self.step.limited.clear();
        let start = self.next_out();
        let end = end.min(self.history.end());
        if self.finished || start >= end {
            return &mut self.step;
        }
        // What the stream would hand out if it ended now (no buffers of the stream's own
        // are lent to the probe).
        let mut probe = self.clone();
        probe.step = Step::default();
        probe.spare = Vec::new();
        // Its first frame composed whole, so every frame of it has values to repeat.
        probe.composed_at = None;
        probe.finish();
        let shown_grid =
            |n: usize| (n > 0).then(|| self.grid.floor((n - 1) as f64 * self.frame_time));
        let (before, through) = (shown_grid(start), shown_grid(end));
        self.step.events.drawings = std::mem::take(&mut probe.step.events.drawings)
            .into_iter()
            .filter(|d| {
                before.is_none_or(|b| d.grid_frame > b)
                    && through.is_some_and(|t| d.grid_frame <= t)
            })
            .collect();
        // The probe's frames from the stream's own next frame on: the first handed out here
        // whole (a held frame repeats the probe's last composed frame, which may be one the
        // stream does not hand out).
        let mut last = None;
        for (j, l) in &probe.step.limited {
            if let Limited::Values(v) = l {
                last = Some(v);
            }
            if (start..end).contains(j) {
                let l = match (l, self.step.limited.is_empty(), last) {
                    (Limited::Held, true, Some(v)) => Limited::Values(v.clone()),
                    _ => l.clone(),
                };
                self.step.limited.push((*j, l));
            }
        }
        self.shown = end;
        &mut self.step
    }

    fn compose_limited(&mut self, sample: &mut SampleScratch) {
        let channels = self.history.channels;
        for d in &self.step.events.drawings {
            // Sized once (filled from empty, it grew by doubling for every drawing).
            let mut vals = Vec::with_capacity(channels);
            values_at(
                &self.history,
                &self.skeleton,
                self.frame_time,
                d.source_time,
                &mut vals,
                sample,
            );
            self.drawings.push(d.part, d.grid_frame, vals);
        }
        let decided = self.pipeline.undecided_grid();
        while self.limited_next < self.history.end() {
            let j = self.limited_next;
            let g = self.grid.floor(j as f64 * self.frame_time);
            if g >= decided {
                break;
            }
            self.drawings.advance_to(g);
            if j < self.shown {
                // Handed out early: not again; the next frame handed out is composed.
                self.composed_at = None;
                self.limited_next += 1;
                continue;
            }
            let changes = self.drawings.changes();
            if self.composed_at == Some(changes) {
                self.step.limited.push((j, Limited::Held));
            } else {
                let mut out = self
                    .spare
                    .pop()
                    .unwrap_or_else(|| Vec::with_capacity(self.skeleton.channel_count()));
                out.clear();
                self.drawings
                    .compose(&self.skeleton, self.pipeline.parts(), &mut out);
                self.composed_at = Some(changes);
                self.step.limited.push((j, Limited::Values(out)));
            }
            self.limited_next += 1;
        }
    }
}
