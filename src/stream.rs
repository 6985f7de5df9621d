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

use std::collections::VecDeque;

use anyhow::Result;
use ringbuf::storage::Heap;
use ringbuf::traits::{Consumer, RingBuffer};
use ringbuf::LocalRb;

use crate::pipeline::{Output, Parts, Pipeline, PipelineConfig};
use crate::skeleton::{Pose, Skeleton};
use crate::timing::Grid;

/// Recent frames' channel values.
pub struct History {
    ring: LocalRb<Heap<f64>>,
    channels: usize,
    /// Index of the oldest frame held.
    first: usize,
    len: usize,
    cap: usize,
}

impl History {
    pub fn new(channels: usize, cap_frames: usize) -> History {
        let cap = cap_frames.max(2);
        History {
            ring: LocalRb::new((channels * cap).max(1)),
            channels,
            first: 0,
            len: 0,
            cap,
        }
    }

    pub fn push(&mut self, values: &[f64]) {
        if self.len == self.cap {
            self.ring.skip(self.channels);
            self.first += 1;
            self.len -= 1;
        }
        self.ring.push_slice_overwrite(values);
        self.len += 1;
    }

    /// Frames pushed so far.
    pub fn end(&self) -> usize {
        self.first + self.len
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        let k = k.clamp(self.first, self.end().saturating_sub(1));
        let (a, b) = self.ring.as_slices();
        let base = (k - self.first) * self.channels;
        out.clear();
        out.extend((base..base + self.channels).map(|j| {
            if j < a.len() {
                a[j]
            } else {
                b[j - a.len()]
            }
        }));
    }

    /// Values at source time `t`: the frame when `t` is on one, else slerp/lerp between the
    /// two around it (clamped to what the ring still holds).
    pub fn sample(
        &self,
        sk: &Skeleton,
        frame_time: f64,
        t: f64,
        out: &mut Vec<f64>,
        scratch: &mut (Vec<f64>, Vec<f64>),
    ) {
        if self.len == 0 {
            out.clear();
            return;
        }
        let x = (t / frame_time).max(0.0);
        let i = x.floor() as usize;
        let frac = x - i as f64;
        if frac < 1e-9 || i + 1 >= self.end() || i < self.first {
            self.frame_into(if frac > 1.0 - 1e-9 { i + 1 } else { i }, out);
            return;
        }
        self.frame_into(i, &mut scratch.0);
        self.frame_into(i + 1, &mut scratch.1);
        crate::bake::interpolate_values(sk, &scratch.0, &scratch.1, frac, out);
    }
}

/// What one frame produced.
#[derive(Debug, Default)]
pub struct Step {
    pub events: Output,
    /// Limited frames now complete: (source frame index, values in the skeleton's layout).
    pub limited: Vec<(usize, Vec<f64>)>,
}

/// One stream.
pub struct StreamCore {
    pub skeleton: Skeleton,
    pub frame_time: f64,
    pipeline: Pipeline,
    history: History,
    /// Per part: drawings not yet superseded for the limited output, (grid frame, values).
    drawings: Vec<VecDeque<(u64, Vec<f64>)>>,
    grid: Grid,
    limited_next: usize,
    pose: Pose,
    scratch: (Vec<f64>, Vec<f64>),
    step: Step,
    finished: bool,
}

impl StreamCore {
    pub fn new(skeleton: Skeleton, frame_time: f64, cfg: &PipelineConfig) -> Result<StreamCore> {
        let pipeline = Pipeline::new(&skeleton, frame_time, cfg)?;
        // The ring covers the output delay and the pipeline's own latency, plus two seconds
        // of look-back for inbetweens between keys far apart.
        let delay_frames = cfg.output_delay_s.unwrap_or(0.0) / frame_time;
        let cap = delay_frames.ceil() as usize
            + pipeline.latency_frames()
            + (2.0 / frame_time).ceil() as usize;
        let n = skeleton.channel_count();
        Ok(StreamCore {
            drawings: vec![VecDeque::new(); pipeline.parts().len()],
            grid: Grid {
                fps: pipeline.grid_fps(),
                on: 1,
            },
            history: History::new(n, cap),
            pipeline,
            skeleton,
            frame_time,
            limited_next: 0,
            pose: Pose::default(),
            scratch: (Vec::new(), Vec::new()),
            step: Step::default(),
            finished: false,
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

    pub fn frames_in(&self) -> usize {
        self.history.end()
    }

    /// Feeds the next frame's channel values.
    pub fn push(&mut self, values: &[f64]) -> &mut Step {
        self.step.events.clear();
        self.step.limited.clear();
        self.history.push(values);
        self.skeleton.pose_into(values, &mut self.pose);
        self.pipeline
            .push(&self.skeleton, &self.pose, &mut self.step.events);
        self.after();
        &mut self.step
    }

    /// The stream ended: everything left is decided and emitted.
    pub fn finish(&mut self) -> &mut Step {
        self.step.events.clear();
        self.step.limited.clear();
        if !self.finished {
            self.finished = true;
            self.pipeline.finish(&mut self.step.events);
            self.after();
        }
        &mut self.step
    }

    fn after(&mut self) {
        let mut vals = Vec::new();
        for d in &self.step.events.drawings {
            self.history.sample(
                &self.skeleton,
                self.frame_time,
                d.source_time,
                &mut vals,
                &mut self.scratch,
            );
            self.drawings[d.part].push_back((d.grid_frame, std::mem::take(&mut vals)));
        }
        let decided = self.pipeline.undecided_grid();
        while self.limited_next < self.history.end() {
            let j = self.limited_next;
            let g = self.grid.floor(j as f64 * self.frame_time);
            if g >= decided {
                break;
            }
            let mut out = vec![0.0; self.skeleton.channel_count()];
            let parts = self.pipeline.parts();
            for (p, list) in self.drawings.iter_mut().enumerate() {
                while list.len() > 1 && list[1].0 <= g {
                    list.pop_front();
                }
                let Some((_, src)) = list.front() else {
                    continue;
                };
                for (ji, joint) in self.skeleton.joints.iter().enumerate() {
                    if parts.of_joint[ji] != p {
                        continue;
                    }
                    let r = joint.first_channel..joint.first_channel + joint.channels.len();
                    out[r.clone()].copy_from_slice(&src[r]);
                }
            }
            self.step.limited.push((j, out));
            self.limited_next += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bake::{bake, BakeOptions, OutRate};
    use crate::signal::FilterKind;

    /// A live stream fed frame by frame writes exactly what the offline bake writes with the
    /// same (causal, delayed) settings.
    #[test]
    fn live_stream_equals_offline_bake() {
        let m = crate::bvh::read_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/cmu_131_01.bvh"
        ))
        .unwrap();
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
        let mut live = Vec::new();
        let mut drawings = Vec::new();
        for f in 0..m.frames() {
            let step = s.push(m.frame(f));
            drawings.extend_from_slice(&step.events.drawings);
            live.extend(step.limited.iter().cloned());
        }
        let step = s.finish();
        drawings.extend_from_slice(&step.events.drawings);
        live.extend(step.limited.iter().cloned());
        assert_eq!(drawings, offline.drawings);
        assert_eq!(live.len(), m.frames());
        for (j, vals) in &live {
            assert_eq!(vals.as_slice(), offline.motion.frame(*j), "frame {j}");
        }
    }
}
