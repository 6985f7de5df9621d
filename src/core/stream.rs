//! One live stream's core, without sockets or clocks: frames (channel values) in; events and
//! the limited animation, frame by frame, out. The daemon owns one per performer; tests and
//! the offline bake can drive it the same way.
//!
//! Owns: the pose history (a ring of recent frames, so drawings can show the pose at a
//! source time in the past), the drawings each part is holding, and the limited output
//! aligned to the source frames: limited frame `j` is emitted once every part's drawing for
//! the grid frame holding `j`'s time is decided, so it equals what `koma bake` writes.
//!
//! Invariants: memory is bounded by the settings (delay, window, lookahead), not by how long
//! the stream runs.

use std::ops::Range;

use crate::core::pipeline::{Output, Parts, Pipeline, PipelineConfig, PipelineError};
use crate::core::sampling::{values_at, FrameSource, HeldDrawings, SampleScratch};
use crate::core::skeleton::{Pose, Skeleton};
use crate::core::timing::Grid;

/// How the history stores values. VMC senders send f32, so their frames are kept as f32 —
/// exactly, in half the memory; everything else keeps f64.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F64,
    F32,
}

/// The ring's values: one flat buffer of `cap` rows of the varying channels, at the ring's
/// precision. Row `k % cap` holds frame `k`; a frame is written once, straight from the
/// pushed values, and read back as one contiguous row. Until the ring is full its buffer
/// holds only the rows written (room for the rest reserved, not filled): a new stream's
/// memory is touched as its frames come, not all at its start.
#[derive(Clone)]
enum Store {
    F64(Vec<f64>),
    F32(Vec<f32>),
}

impl Store {
    fn new(precision: Precision, n: usize) -> Store {
        match precision {
            Precision::F64 => Store::F64(vec![0.0; n]),
            Precision::F32 => Store::F32(vec![0.0; n]),
        }
    }

    /// An empty buffer with room for `n` values.
    fn with_capacity(precision: Precision, n: usize) -> Store {
        match precision {
            Precision::F64 => Store::F64(Vec::with_capacity(n)),
            Precision::F32 => Store::F32(Vec::with_capacity(n)),
        }
    }

    fn precision(&self) -> Precision {
        match self {
            Store::F64(..) => Precision::F64,
            Store::F32(..) => Precision::F32,
        }
    }

    /// A value's bits as this store keeps it (the comparison that decides "changed").
    #[inline]
    fn bits(precision: Precision, x: f64) -> u64 {
        match precision {
            Precision::F64 => x.to_bits(),
            Precision::F32 => (x as f32).to_bits() as u64,
        }
    }

    /// Writes `values[c]` for each of `channels` into the row at `base`: over a row held, or
    /// appended when `base` is the buffer's end (the ring still filling).
    #[inline]
    fn write(&mut self, base: usize, values: &[f64], channels: &[Channel]) {
        match self {
            Store::F64(r) if base == r.len() => {
                r.extend(channels.iter().map(|&c| values[c as usize]));
            }
            Store::F32(r) if base == r.len() => {
                r.extend(channels.iter().map(|&c| values[c as usize] as f32));
            }
            Store::F64(r) => {
                let row = &mut r[base..base + channels.len()];
                for (x, &c) in row.iter_mut().zip(channels) {
                    *x = values[c as usize];
                }
            }
            Store::F32(r) => {
                let row = &mut r[base..base + channels.len()];
                for (x, &c) in row.iter_mut().zip(channels) {
                    *x = values[c as usize] as f32;
                }
            }
        }
    }

    /// `out[channels[j]] = row[j]` for the row at `base`.
    #[inline]
    fn read(&self, base: usize, channels: &[Channel], out: &mut [f64]) {
        match self {
            Store::F64(r) => {
                for (&x, &c) in r[base..base + channels.len()].iter().zip(channels) {
                    out[c as usize] = x;
                }
            }
            Store::F32(r) => {
                for (&x, &c) in r[base..base + channels.len()].iter().zip(channels) {
                    out[c as usize] = x as f64;
                }
            }
        }
    }
}

/// A channel's index in a frame, as the history's index lists keep it (half a `usize`: the
/// lists are read on every frame of every stream).
type Channel = u32;

/// Recent frames' channel values. Only channels that have changed since the stream's first
/// frame are kept per frame; the rest are kept once. (A VMC sender sends every bone's local
/// position each frame, but they are its fixed bone offsets: 3 of a bone's 7 values.)
/// When a channel first changes, the ring is rebuilt one channel wider, the frames before
/// holding its first value — so every frame held reads back exactly as pushed.
#[derive(Clone)]
pub struct History {
    ring: Store,
    channels: usize,
    /// Channels stored per frame, ascending.
    varying: Vec<Channel>,
    /// The others, ascending.
    constant: Vec<Channel>,
    /// The bits of each `constant` channel's first value as stored (same order), so a push
    /// tells "unchanged" by comparing integers.
    constant_bits: Vec<u64>,
    /// Every channel's value in the first frame (the value of a channel not varying).
    fixed: Vec<f64>,
    /// Index of the oldest frame held.
    first: usize,
    len: usize,
    cap: usize,
}

impl History {
    pub fn new(channels: usize, cap_frames: usize, precision: Precision) -> History {
        History {
            ring: Store::new(precision, 0),
            channels,
            varying: Vec::new(),
            constant: (0..channels)
                .map(|c| Channel::try_from(c).expect("a frame of under 2³² channels"))
                .collect(),
            constant_bits: Vec::new(),
            fixed: Vec::new(),
            first: 0,
            len: 0,
            cap: cap_frames.max(2),
        }
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]): the row it writes is
    /// noted where it will be, in the room a filling ring reserved too.
    pub fn hints(&self, h: &mut crate::core::Hints) {
        h.note(&self.constant);
        h.note(&self.constant_bits);
        h.note(&self.varying);
        let w = self.varying.len();
        let at = (self.end() % self.cap) * w;
        match &self.ring {
            Store::F64(r) if at + w <= r.capacity() => h.note_at(r.as_ptr().wrapping_add(at), w),
            Store::F32(r) if at + w <= r.capacity() => h.note_at(r.as_ptr().wrapping_add(at), w),
            _ => {}
        }
    }

    /// Appends one frame (`channels` values; the stream checks the count).
    pub fn push(&mut self, values: &[f64]) {
        debug_assert_eq!(values.len(), self.channels);
        let precision = self.ring.precision();
        if self.fixed.is_empty() {
            self.fixed = values.to_vec();
            self.constant_bits = self
                .constant
                .iter()
                .map(|&c| Store::bits(precision, values[c as usize]))
                .collect();
        }
        // Held-once channels that changed, compared as stored, bit for bit (usually none).
        let changed = self
            .constant
            .iter()
            .zip(&self.constant_bits)
            .any(|(&c, &b)| Store::bits(precision, values[c as usize]) != b);
        if changed {
            let newly: Vec<Channel> = self
                .constant
                .iter()
                .zip(&self.constant_bits)
                .filter(|&(&c, &b)| Store::bits(precision, values[c as usize]) != b)
                .map(|(&c, _)| c)
                .collect();
            self.widen(&newly);
        }
        if self.len == self.cap {
            self.first += 1;
            self.len -= 1;
        }
        let k = self.end();
        let w = self.varying.len();
        self.ring.write((k % self.cap) * w, values, &self.varying);
        self.len += 1;
    }

    /// Makes `newly` varying: a wider ring, every held frame copied over.
    fn widen(&mut self, newly: &[Channel]) {
        let mut varying = self.varying.clone();
        varying.extend_from_slice(newly);
        varying.sort_unstable();
        // A ring still filling holds frames 0..end in rows 0..end, copied in order (so
        // appended); a full one, every row.
        let n = varying.len() * self.cap;
        let mut ring = if self.len == self.cap {
            Store::new(self.ring.precision(), n)
        } else {
            Store::with_capacity(self.ring.precision(), n)
        };
        let mut full = Vec::new();
        for k in self.first..self.end() {
            self.frame_into(k, &mut full);
            ring.write((k % self.cap) * varying.len(), &full, &varying);
        }
        (self.constant, self.constant_bits) = self
            .constant
            .iter()
            .zip(&self.constant_bits)
            .filter(|&(c, _)| !newly.contains(c))
            .map(|(&c, &b)| (c, b))
            .unzip();
        self.varying = varying;
        self.ring = ring;
    }

    /// Bytes of values the ring holds when full.
    pub fn capacity_bytes(&self) -> usize {
        let each = match self.ring.precision() {
            Precision::F64 => 8,
            Precision::F32 => 4,
        };
        self.cap * self.varying.len() * each + self.fixed.len() * 8
    }

    /// Frames pushed so far.
    pub fn end(&self) -> usize {
        self.first + self.len
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        let k = k.clamp(self.first, self.end().saturating_sub(1));
        out.clear();
        out.extend_from_slice(&self.fixed);
        let w = self.varying.len();
        self.ring.read((k % self.cap) * w, &self.varying, out);
    }
}

impl FrameSource for History {
    fn available(&self) -> Range<usize> {
        self.first..self.end()
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        History::frame_into(self, k, out)
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::signal::FilterKind;
    use crate::offline::bake::{bake, BakeOptions, OutRate};

    /// Both precisions hold the same frames through the ring's wrap — f32 exactly when the
    /// values are f32 to begin with — while channels start changing at different frames
    /// (some never): every frame held reads back as pushed, and only changing channels
    /// take room per frame.
    #[test]
    fn history_reads_back_every_frame_as_pushed() {
        let ch = 7;
        let cap = 5;
        let mut h64 = History::new(ch, cap, Precision::F64);
        let mut h32 = History::new(ch, cap, Precision::F32);
        // Channel c is constant until frame 3·c, then changes every frame; channel 6 never.
        let frame = |k: usize| -> Vec<f64> {
            (0..ch)
                .map(|c| {
                    if c == 6 || k < 3 * c {
                        c as f64 * 0.25
                    } else {
                        ((k * ch + c) as f32 * 0.37).sin() as f64
                    }
                })
                .collect()
        };
        for k in 0..23 {
            h64.push(&frame(k));
            h32.push(&frame(k));
            for back in 0..cap.min(k + 1) {
                let (mut a, mut b) = (Vec::new(), Vec::new());
                h64.frame_into(k - back, &mut a);
                h32.frame_into(k - back, &mut b);
                assert_eq!(a, frame(k - back), "f64, frame {} at {k}", k - back);
                assert_eq!(b, frame(k - back), "f32, frame {} at {k}", k - back);
            }
        }
        // Six channels vary; the seventh is held once.
        assert_eq!(h64.varying.len(), 6);
        assert_eq!(h32.capacity_bytes(), cap * 6 * 4 + ch * 8);
        assert_eq!(h64.capacity_bytes(), cap * 6 * 8 + ch * 8);
    }

    /// A new stream's history touches its memory as frames come: until the ring is full its
    /// buffer holds the rows written and only reserves the rest (so a thousand streams
    /// starting together do not each write a zeroed ring of 1.8 s of frames at their start),
    /// and it reads back every frame as pushed while it fills, widens and wraps.
    #[test]
    fn a_filling_history_holds_only_the_rows_written() {
        let (ch, cap) = (4, 50);
        let mut h = History::new(ch, cap, Precision::F32);
        let held = |h: &History| match &h.ring {
            Store::F32(r) => (r.len(), r.capacity()),
            Store::F64(r) => (r.len(), r.capacity()),
        };
        // Channels 0 and 1 change from the second frame, channel 2 from the 30th, 3 never.
        let frame = |k: usize| -> Vec<f64> {
            vec![
                k as f64,
                (k as f32 * 0.3).sin() as f64,
                if k < 30 { 0.5 } else { k as f64 * 0.25 },
                2.0,
            ]
        };
        for k in 0..120 {
            h.push(&frame(k));
            let w = h.varying.len();
            let (len, capacity) = held(&h);
            assert_eq!(len, (k + 1).min(cap) * w, "rows held after frame {k}");
            assert!(
                capacity >= cap * w,
                "room for the whole ring after frame {k}"
            );
            for back in 0..cap.min(k + 1) {
                let mut v = Vec::new();
                h.frame_into(k - back, &mut v);
                assert_eq!(v, frame(k - back), "frame {} at {k}", k - back);
            }
        }
        assert_eq!(h.varying.len(), 3);
    }

    /// The notes taken after a push cover every line the next push writes in the ring
    /// (while the ring fills, in the room it reserved; once full, over the oldest row) and
    /// the lists it reads, at either precision; a push that widens the ring moves it (the
    /// notes are only hints) and the next notes follow.
    #[test]
    fn hints_cover_the_row_the_next_push_writes() {
        for precision in [Precision::F32, Precision::F64] {
            let (ch, cap) = (6, 20);
            let mut h = History::new(ch, cap, precision);
            let frame = |k: usize| -> Vec<f64> {
                let c = |x: f64, from: usize| if k < from { 0.5 } else { x };
                vec![
                    k as f64,
                    c(k as f64 * 0.3, 1),
                    c(-(k as f64), 9),
                    2.0,
                    1.0,
                    0.0,
                ]
            };
            let mut notes = crate::core::Hints::default();
            for k in 0..70 {
                let w_before = h.varying.len();
                h.push(&frame(k));
                let w = h.varying.len();
                if k > 0 && w == w_before {
                    let (at, each) = (
                        (k % cap) * w,
                        if precision == Precision::F64 { 8 } else { 4 },
                    );
                    let row = match &h.ring {
                        Store::F64(r) => r[at..at + w].as_ptr() as usize,
                        Store::F32(r) => r[at..at + w].as_ptr() as usize,
                    };
                    assert!(
                        notes.covers(row, w * each),
                        "{precision:?}: row of frame {k}"
                    );
                    let lists = [
                        (h.varying.as_ptr() as usize, 4 * w),
                        (h.constant.as_ptr() as usize, 4 * h.constant.len()),
                        (h.constant_bits.as_ptr() as usize, 8 * h.constant_bits.len()),
                    ];
                    for (a, bytes) in lists {
                        assert!(notes.covers(a, bytes), "{precision:?}: lists at {k}");
                    }
                }
                notes.clear();
                h.hints(&mut notes);
            }
            assert_eq!(h.varying.len(), 3);
        }
    }

    /// The VMC fast path reads the same pose as the channel walk, for unit, non-unit, zero
    /// and non-finite quaternions; a skeleton in another layout does not take it.
    #[test]
    fn vmc_pose_path_equals_channel_walk() {
        let names: Vec<String> = (0..6).map(|i| format!("B{i}")).collect();
        let sk = crate::protocol::vmc::skeleton(&names);
        assert!(sk.is_vmc_layout());
        let quats = [
            [0.0, 0.0, 0.0, 1.0],
            [0.1, 0.2, 0.3, 0.927_361_8],
            [1.0, 2.0, 3.0, 4.0],
            [0.0, 0.0, 0.0, 0.0],
            [f64::NAN, 0.0, 0.0, 1.0],
            [0.5, -0.5, 0.5, -0.5],
        ];
        let mut v = Vec::new();
        for (i, q) in quats.iter().enumerate() {
            v.extend_from_slice(&[i as f64 * 0.1, -0.2, 0.3]);
            v.extend_from_slice(q);
        }
        let (mut a, mut b) = (Pose::default(), Pose::default());
        sk.pose_into(&v, &mut a);
        sk.pose_into_vmc(&v, &mut b);
        assert_eq!(a.translations, b.translations);
        let bits = |p: &Pose| -> Vec<[u64; 4]> {
            p.rotations
                .iter()
                .map(|q| q.to_array().map(f64::to_bits))
                .collect()
        };
        assert_eq!(bits(&a), bits(&b));
        let m = crate::core::cmu_take();
        assert!(!m.skeleton.is_vmc_layout());
    }

    /// The live history and a whole motion are one frame source to the one sampler: the
    /// same pose at every time the history still holds, on frames, between them and within
    /// a hair of a frame.
    #[test]
    fn history_and_motion_sample_alike() {
        let m = crate::core::cmu_take();
        let n = 40;
        let mut h = History::new(m.skeleton.channel_count(), n, Precision::F64);
        for f in 0..n {
            h.push(m.frame(f));
        }
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let mut scratch = SampleScratch::default();
        for k in 0..(n - 1) * 4 {
            for eps in [0.0, 1e-12, -1e-12] {
                let t = (k as f64 / 4.0 + eps) * m.frame_time;
                m.values_at(t, &mut a);
                values_at(&h, &m.skeleton, m.frame_time, t, &mut b, &mut scratch);
                assert_eq!(a, b, "t = {t}");
            }
        }
    }

    /// A live stream fed frame by frame writes exactly what the offline bake writes with the
    /// same (causal, delayed) settings.
    #[test]
    fn live_stream_equals_offline_bake() {
        let m = crate::core::cmu_take();
        let mut cfg = PipelineConfig::default();
        cfg.keys.filter = FilterKind::Causal;
        cfg.output_delay_s = Some(0.6);
        let offline = bake(
            &m,
            &BakeOptions {
                pipeline: cfg.clone(),
                out: OutRate::Source,
            },
        )
        .unwrap();
        let mut s = StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
        let n = m.skeleton.channel_count();
        assert_eq!(s.channels(), n);
        let (mut frames, mut values) = (Vec::new(), Vec::new());
        let mut drawings = Vec::new();
        let mut held = 0;
        let mut take = |limited: &[(usize, Limited)], values: &mut Vec<f64>| {
            for (j, l) in limited {
                held += usize::from(*l == Limited::Held);
                frames.push(*j);
                l.append_to(values, n);
            }
        };
        for f in 0..m.frames() {
            let step = s.push(m.frame(f));
            drawings.extend_from_slice(&step.events.drawings);
            take(&step.limited, &mut values);
        }
        let step = s.finish();
        drawings.extend_from_slice(&step.events.drawings);
        take(&step.limited, &mut values);
        assert_eq!(drawings, offline.drawings);
        assert_eq!(frames.len(), m.frames());
        for (&j, vals) in frames.iter().zip(values.chunks(n)) {
            assert_eq!(vals, offline.motion.frame(j), "frame {j}");
        }
        // Most frames hold the drawing before them (120 fps on a 12 fps grid or slower).
        assert!(held * 10 > m.frames() * 8, "{held} of {} held", m.frames());
    }

    /// Materializes limited frames: (frame indices, values back to back).
    fn collect(into: &mut (Vec<usize>, Vec<f64>), limited: &[(usize, Limited)], n: usize) {
        for (j, l) in limited {
            into.0.push(*j);
            l.append_to(&mut into.1, n);
        }
    }

    /// A stream that stalls gets the frames that fall due decided with what arrived, as if
    /// it had ended there: exactly what a take cut at the stall bakes to. When frames come
    /// again it carries on from them as if nothing had been decided early: every later
    /// frame as the uninterrupted stream gives it, none handed out twice, none missing, and
    /// every drawing reported once.
    #[test]
    fn an_early_decision_shows_the_cut_take_and_the_stream_carries_on() {
        let m = crate::core::cmu_take();
        let cfg = PipelineConfig {
            output_delay_s: Some(0.25),
            ..PipelineConfig::default()
        };
        let n = m.skeleton.channel_count();
        let new = || StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
        // Uninterrupted.
        let mut whole = (Vec::new(), Vec::new());
        let mut whole_drawings = Vec::new();
        let mut s = new();
        for f in 0..m.frames() {
            let st = s.push(m.frame(f));
            whole_drawings.extend_from_slice(&st.events.drawings);
            collect(&mut whole, &st.limited, n);
        }
        let st = s.finish();
        whole_drawings.extend_from_slice(&st.events.drawings);
        collect(&mut whole, &st.limited, n);
        for cut in [m.frames() / 3, m.frames() / 2 + 7] {
            // The take cut at the stall, ended there.
            let mut cut_out = (Vec::new(), Vec::new());
            let mut c = new();
            for f in 0..cut {
                let st = c.push(m.frame(f));
                collect(&mut cut_out, &st.limited, n);
            }
            collect(&mut cut_out, &c.finish().limited, n);
            // The stalled stream: frames up to the cut, then decided early in two steps (as
            // the deadline passes them), then the rest of the take.
            let mut got = (Vec::new(), Vec::new());
            let mut drawings = Vec::new();
            let mut s = new();
            for f in 0..cut {
                let st = s.push(m.frame(f));
                drawings.extend_from_slice(&st.events.drawings);
                collect(&mut got, &st.limited, n);
            }
            let pending = s.next_out();
            assert!(pending + 5 < cut, "frames wait for lookahead at the cut");
            let half = pending + (cut - pending) / 2;
            for end in [half, cut + 10] {
                let st = s.decide_early(end);
                assert!(st.events.joint_events.is_empty());
                drawings.extend_from_slice(&st.events.drawings);
                collect(&mut got, &st.limited, n);
            }
            assert_eq!(
                s.next_out(),
                cut,
                "decided up to the last frame that arrived"
            );
            assert!(s.decide_early(cut + 10).limited.is_empty(), "nothing twice");
            // Up to the cut: the cut take, frame for frame.
            assert_eq!(got.0, (0..cut).collect::<Vec<_>>());
            assert_eq!(got, cut_out, "cut at {cut}");
            // Frames resume: from the cut on, the uninterrupted stream's frames.
            for f in cut..m.frames() {
                let st = s.push(m.frame(f));
                drawings.extend_from_slice(&st.events.drawings);
                collect(&mut got, &st.limited, n);
            }
            let st = s.finish();
            drawings.extend_from_slice(&st.events.drawings);
            collect(&mut got, &st.limited, n);
            assert_eq!(got.0, (0..m.frames()).collect::<Vec<_>>(), "cut at {cut}");
            assert_eq!(got.1[cut * n..], whole.1[cut * n..], "cut at {cut}");
            // Every drawing reported once, in order.
            let mut g: Vec<(usize, u64)> =
                drawings.iter().map(|d| (d.part, d.grid_frame)).collect();
            let before = g.len();
            g.dedup();
            assert_eq!(g.len(), before, "no drawing reported twice");
            assert!(g.windows(2).all(|w| w[0].1 < w[1].1), "in order");
            assert!(!g.is_empty());
        }
    }

    /// Two streams fed in turn through one shared scratch give, frame by frame, the steps
    /// each gives alone through its own: what a push leaves in the scratch is never read by
    /// the next (this fails if any state that outlives a push is moved into the scratch).
    #[test]
    fn a_shared_scratch_changes_no_step() {
        let m = crate::core::cmu_take();
        let cfg = PipelineConfig {
            output_delay_s: Some(0.6),
            ..PipelineConfig::default()
        };
        let new = || StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
        let (mut alone, mut shared) = ([new(), new()], [new(), new()]);
        let mut scratch = Scratch::default();
        // The second stream plays the take backwards: the two poses differ on every frame.
        let frame = |s: usize, f: usize| m.frame(if s == 0 { f } else { m.frames() - 1 - f });
        let (mut drawings, mut limited) = (0, 0);
        for f in 0..m.frames() {
            for s in 0..2 {
                let a = alone[s].push(frame(s, f));
                let (ad, al) = (a.events.drawings.clone(), a.limited.clone());
                let b = shared[s].push_with(frame(s, f), &mut scratch);
                assert_eq!(ad, b.events.drawings, "stream {s}, frame {f}");
                assert_eq!(al, b.limited, "stream {s}, frame {f}");
                drawings += ad.len();
                limited += al.len();
            }
        }
        for s in 0..2 {
            let a = alone[s].finish();
            let (ad, al) = (a.events.drawings.clone(), a.limited.clone());
            let b = shared[s].finish();
            assert_eq!((ad, al), (b.events.drawings.clone(), b.limited.clone()));
        }
        assert!(
            drawings > 20 && limited > m.frames(),
            "{drawings} drawings, {limited} frames"
        );
    }
}
