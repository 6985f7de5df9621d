//! The previs page's output: takes raw and limited frames, speeds, keys, walls and drawings
//! from the [bus](crate::daemon::bus) like any output (its own bounded queue), keeps the
//! latest of each stream, and 60 times a second publishes what is new as one
//! `previs` tick per stream to the [hub](crate::daemon::previs::server::Hub).
//!
//! Decimation: a page draws at most 60 frames a second, so only the newest limited pose of a
//! tick (with the raw pose of the same source frame) is encoded, whatever the stream's rate;
//! the strip's data (speeds, events) is sent whole, it is small. Forward kinematics and JSON
//! are done here, at the tick rate, never on the input's path; with no page open nothing is
//! encoded at all, and the bus sends this output no raw frames or speeds (its gate, set by
//! the [hub](crate::daemon::previs::server::Hub)), so the inputs copy and compute nothing for it.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::DVec3;
use tokio::sync::mpsc;

use crate::core::skeleton::{Pose, Skeleton};
use crate::daemon::bus::OutEvent;
use crate::daemon::metrics::Counters;
use crate::daemon::previs::server::Hub;
use crate::protocol::previs::{
    self, kind_letter, Figure, PoseMsg, SpeedRows, Stats, StreamInfo, Tick, STEPS_PER_EXTENT,
};

/// Ticks a second (a page's frame rate).
pub const TICKS_PER_S: f64 = 60.0;
/// How often the live figures go out.
const STATS_EVERY: Duration = Duration::from_millis(500);
/// Raw frames kept to pair with the limited frame of the same source time, at most, seconds
/// (the limited side is D plus the pipeline's latency behind; frames older than the newest
/// limited one are let go at once, and with no page open only the newest is kept).
const RAW_KEEP_S: f64 = 2.0;

/// What the page is told of the pipeline (as the daemon started; live changes to D are not
/// followed).
#[derive(Debug, Clone, Copy)]
pub struct WebView {
    pub grid_fps: f64,
    pub delay_ms: f64,
}

struct Shown {
    id: u32,
    skeleton: Arc<Skeleton>,
    figure: Figure,
    frame_time: f64,
    parts: Arc<[Arc<str>]>,
    /// Set from the first raw frame (the stream is announced then).
    q: Option<f64>,
    raw: VecDeque<(usize, Arc<[f64]>)>,
    lim: Option<(usize, Arc<[f64]>)>,
    lim_new: bool,
    raw_new: bool,
    tick: Tick,
    frames_in: u64,
    drawings: u64,
    stats_at: Option<Instant>,
}

impl Shown {
    fn part(&self, name: &str) -> u16 {
        self.parts.iter().position(|p| &**p == name).unwrap_or(0) as u16
    }
}

/// Runs until every input has closed the bus.
pub(crate) async fn web_output(
    mut rx: mpsc::Receiver<OutEvent>,
    hub: Arc<Hub>,
    counters: Arc<Counters>,
    view: WebView,
) {
    let mut streams: HashMap<Arc<str>, Shown> = HashMap::new();
    let mut next_id = 0u32;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / TICKS_PER_S));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut pose = Pose::default();
    let mut pos: Vec<DVec3> = Vec::new();
    // Whether a page is open, as of the last tick.
    let mut pages = hub.has_pages();
    loop {
        tokio::select! {
            ev = rx.recv() => match ev {
                Some(ev) => take(ev, &mut streams, &mut next_id, &hub, &counters, view, pages),
                None => break,
            },
            _ = tick.tick() => {
                pages = hub.has_pages();
                for s in streams.values_mut() {
                    if let Some(msg) = tick_of(s, pages, &counters, view, &mut pose, &mut pos) {
                        hub.publish(msg, &counters);
                    }
                }
            }
        }
    }
    for (_, s) in streams.drain() {
        hub.stream_ended(s.id, previs::end_message(s.id, "daemon stopped"), &counters);
    }
}

fn take(
    ev: OutEvent,
    streams: &mut HashMap<Arc<str>, Shown>,
    next_id: &mut u32,
    hub: &Hub,
    counters: &Counters,
    view: WebView,
    pages: bool,
) {
    match ev {
        OutEvent::StreamStart {
            stream,
            skeleton,
            frame_time,
            parts,
        } => {
            if let Some(old) = streams.remove(&stream) {
                hub.stream_ended(old.id, previs::end_message(old.id, "restarted"), counters);
            }
            let figure = Figure::of(&skeleton);
            streams.insert(
                stream,
                Shown {
                    id: *next_id,
                    skeleton,
                    figure,
                    frame_time,
                    parts,
                    q: None,
                    raw: VecDeque::new(),
                    lim: None,
                    lim_new: false,
                    raw_new: false,
                    tick: Tick::default(),
                    frames_in: 0,
                    drawings: 0,
                    stats_at: None,
                },
            );
            *next_id += 1;
        }
        OutEvent::StreamEnd { stream, reason } => {
            if let Some(s) = streams.remove(&stream) {
                if s.q.is_some() {
                    hub.stream_ended(s.id, previs::end_message(s.id, reason), counters);
                }
            }
        }
        OutEvent::Raw {
            stream,
            frame,
            values,
        } => {
            let Some(s) = streams.get_mut(&stream) else {
                return;
            };
            if values.len() != s.skeleton.channel_count() {
                return;
            }
            if s.q.is_none() {
                let extent = s.figure.extent(&s.skeleton.pose(&values));
                let q = STEPS_PER_EXTENT / extent;
                s.q = Some(q);
                let mut info = StreamInfo::new(s.id, &stream, &s.skeleton, &s.figure);
                info.fps = 1.0 / s.frame_time;
                info.grid_fps = view.grid_fps;
                info.delay_ms = view.delay_ms;
                info.parts = s.parts.iter().map(|p| &**p).collect();
                info.q = q;
                hub.stream_started(s.id, previs::stream_message(&info), counters);
            }
            s.frames_in = s.frames_in.max(frame as u64 + 1);
            let keep = if pages {
                ((RAW_KEEP_S / s.frame_time) as usize).max(64)
            } else {
                1
            };
            while s.raw.len() >= keep {
                s.raw.pop_front();
            }
            s.raw.push_back((frame, values));
            s.raw_new = true;
        }
        OutEvent::Limited {
            stream,
            frame,
            values,
            ..
        } => {
            if let Some(s) = streams.get_mut(&stream) {
                // Limited frames come in order: older raw frames are not needed again.
                while s.raw.len() > 1 && s.raw.front().is_some_and(|r| r.0 < frame) {
                    s.raw.pop_front();
                }
                s.lim = Some((frame, values));
                s.lim_new = true;
            }
        }
        OutEvent::Speeds {
            stream,
            first_frame,
            speeds,
        } => {
            if let Some(s) = streams.get_mut(&stream) {
                let n = s.parts.len().max(1);
                s.tick.speeds.push(SpeedRows::new(first_frame, n, &speeds));
            }
        }
        OutEvent::Key {
            stream,
            part,
            source_time,
            ..
        } => {
            if let Some(s) = streams.get_mut(&stream) {
                let f = (source_time / s.frame_time).round() as usize;
                let p = s.part(&part);
                s.tick.keys.push((p, f));
            }
        }
        OutEvent::Wall {
            stream,
            part,
            source_time,
            ..
        } => {
            if let Some(s) = streams.get_mut(&stream) {
                let f = (source_time / s.frame_time).round() as usize;
                let p = s.part(&part);
                s.tick.walls.push((p, f));
            }
        }
        OutEvent::Drawing {
            stream,
            part,
            kind,
            grid_frame,
            source_time,
        } => {
            if let Some(s) = streams.get_mut(&stream) {
                s.drawings += 1;
                let f = (source_time / s.frame_time).round() as usize;
                let p = s.part(&part);
                s.tick.drawings.push((p, grid_frame, kind_letter(kind), f));
            }
        }
        OutEvent::Passthrough { .. } => {}
    }
}

/// This tick's message for `s`, if it has anything new and a page is open.
fn tick_of(
    s: &mut Shown,
    pages: bool,
    counters: &Counters,
    view: WebView,
    pose: &mut Pose,
    pos: &mut Vec<DVec3>,
) -> Option<String> {
    let q = s.q?;
    if !pages {
        // Nobody looks: forget what is pending, encode nothing.
        s.tick = Tick::default();
        s.lim_new = false;
        s.raw_new = false;
        return None;
    }
    let mut encode = |values: &[f64], f: usize| {
        s.skeleton.pose_into(values, pose);
        s.figure.positions(pose, pos);
        let mut p = Vec::with_capacity(pos.len() * 3);
        previs::quantize(pos, q, &mut p);
        PoseMsg { f, p }
    };
    let mut t = std::mem::take(&mut s.tick);
    t.id = s.id;
    if s.lim_new {
        if let Some((f, v)) = &s.lim {
            t.lim = Some(encode(v, *f));
            // The raw pose of the same source frame: one instant, two figures.
            let first = s.raw.front().map_or(0, |r| r.0);
            let raw = f
                .checked_sub(first)
                .and_then(|k| s.raw.get(k))
                .filter(|r| r.0 == *f)
                .or_else(|| s.raw.iter().rev().find(|r| r.0 <= *f));
            if let Some((rf, rv)) = raw {
                t.raw = Some(encode(rv, *rf));
            }
        }
    } else if s.raw_new && s.lim.is_none() {
        // Before the first limited frame (the delay), the capture alone.
        if let Some((f, v)) = s.raw.back() {
            t.raw = Some(encode(v, *f));
        }
    }
    s.lim_new = false;
    s.raw_new = false;
    let now = Instant::now();
    if s.stats_at
        .is_none_or(|at| now.duration_since(at) >= STATS_EVERY)
    {
        s.stats_at = Some(now);
        let secs = s.frames_in as f64 * s.frame_time;
        t.stats = Some(Stats {
            frames_in: s.frames_in,
            drawings: s.drawings,
            drawings_per_s: if secs > 0.0 {
                s.drawings as f64 / secs
            } else {
                0.0
            },
            delay_ms: view.delay_ms,
            latency_p50_us: counters.latency_quantile_us(0.5),
            frames_lost: counters.frames_lost.load(Relaxed),
            web_dropped: counters.web_dropped.load(Relaxed),
        });
    }
    (!t.is_empty()).then(|| previs::tick_message(&t))
}
