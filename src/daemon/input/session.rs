//! One performer's stream in the daemon, from its first frame to its end: the sender's wire
//! state (VMC frame assembly and warm-up, or koma's sequence numbers), its
//! [`StreamCore`], the arrival clock that makes sends due, and the events each frame turns
//! into on the bus.

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::core::detect::EventKind;
use crate::core::pipeline::PipelineConfig;
use crate::core::skeleton::Skeleton;
use crate::core::stream::{Limited, Precision, StreamCore};
use crate::core::timing::Grid;
use crate::daemon::bus::{Bus, OutEvent};
use crate::daemon::input::churn::SkeletonChanges;
use crate::daemon::rate::PerSecond;
use crate::protocol::vmc::{self, Assembler};

/// What a stream keeps of its sender's protocol between datagrams.
// Most streams are VMC: boxing its assembler would add a pointer chase to every datagram.
#[allow(clippy::large_enum_variant)]
pub(crate) enum SenderState {
    /// VMC: the frame assembler, the first frames (buffered to measure the sender's frame
    /// rate), and the joints the stream's skeleton was built with.
    Vmc {
        asm: Assembler,
        warmup: Vec<WarmupFrame>,
        joints: usize,
        /// The last frame's `/VMC/Ext/T` and arrival, to see frames lost on the way.
        last: Option<(Option<f32>, Instant)>,
        /// A humanoid stream's joint order (see [`vmc::humanoid`]): frames arrive in the
        /// sender's order and are put in the skeleton's; `None` for a flat skeleton.
        order: Option<Vec<usize>>,
        /// The reordered frame.
        reordered: Vec<f64>,
        /// The input's `skeleton` (names and parents), tried before the humanoid one.
        hierarchy: Option<Arc<vmc::NamedHierarchy>>,
        /// The input's `bones`: the sender's names renamed before the hierarchy is chosen.
        bones: Arc<std::collections::BTreeMap<String, String>>,
    },
    /// koma's own messages: the skeleton's hierarchy text and the sequence number expected
    /// next.
    /// Only the address the stream started from ([`Stream::origin`]) may end the stream or
    /// change its skeleton.
    KomaOsc {
        hierarchy: String,
        next_seq: Option<i32>,
        /// A far jump forward not yet believed: the sequence expected after it and how many
        /// frames have followed it in order.
        suspect: Option<(i32, u8)>,
    },
}

/// What a koma frame's sequence number says, compared with wrapping (serial-number)
/// arithmetic so a sender that starts anywhere, or passes the i32 wrap, is in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SeqVerdict {
    /// The next one, or `lost` after a gap.
    InOrder { lost: u32 },
    /// Older than expected (reordered or duplicated).
    Old,
    /// Far behind: the sender restarted.
    Restart,
    /// Far ahead: believed only once a few frames follow it in order.
    Suspicious,
}

/// A jump back of more than this is a restarted sender.
pub(crate) const SEQ_RESTART_BACK: i32 = 100;
/// A jump forward of more than this (frames: 10 s at 100 fps) is suspicious…
pub(crate) const SEQ_FAR_AHEAD: i32 = 1000;
/// …until this many frames have followed it in order.
pub(crate) const SEQ_BELIEVE: u8 = 3;

pub(crate) fn seq_verdict(want: i32, seq: i32) -> SeqVerdict {
    let d = seq.wrapping_sub(want);
    if d < -SEQ_RESTART_BACK {
        SeqVerdict::Restart
    } else if d < 0 {
        SeqVerdict::Old
    } else if d > SEQ_FAR_AHEAD {
        SeqVerdict::Suspicious
    } else {
        SeqVerdict::InOrder { lost: d as u32 }
    }
}

/// One performer's stream in an input task.
pub(crate) struct Stream {
    pub(crate) id: Arc<str>,
    /// The address the stream's first datagram came from.
    pub(crate) origin: SocketAddr,
    pub(crate) sender: SenderState,
    pub(crate) core: Option<StreamCore>,
    pub(crate) skeleton: Arc<Skeleton>,
    pub(crate) part_names: Vec<Arc<str>>,
    pub(crate) joint_names: Vec<Arc<str>>,
    pub(crate) pcfg: PipelineConfig,
    pub(crate) last_seen: Instant,
    /// When the stream took its slot, and when it last delivered a whole frame: what
    /// admission (`admission::admission_victim`) judges a squatter by.
    pub(crate) created: Instant,
    pub(crate) last_frame: Option<Instant>,
    /// New skeletons this second (koma streams; carried to the stream a change starts).
    pub(crate) skeleton_changes: SkeletonChanges,
    pub(crate) last_limited: Option<Arc<[f64]>>,
    /// When the last limited frame was queued to go out (frames are paced from it).
    pub(crate) last_due: Option<Instant>,
    /// The last frame received (held through short gaps).
    pub(crate) last_input: Option<Vec<f64>>,
    /// Estimated arrival instant of frame 0: follows the earliest `arrival − k·frame_time`
    /// down at once and up slowly, so one delayed datagram does not move it but a sender's
    /// clock drift does.
    pub(crate) t0: Option<Instant>,
    pub(crate) frames_in: u64,
    pub(crate) drawings: u64,
    pub(crate) malformed: u64,
    /// What this sender may pass through: [`PASSTHROUGH_DATAGRAMS_PER_S`] datagrams and
    /// [`PASSTHROUGH_BYTES_PER_S`] bytes a second.
    pub(crate) passthrough: PerSecond<2>,
    /// Refused for bringing more values a second than `[limits] max_values_per_s`: its
    /// frames are dropped until it ends.
    pub(crate) too_fast: bool,
}

/// Pass-through a sender may send a second: what a face tracker's blend shapes need at
/// 100 fps many times over, far below a flood.
pub(crate) const PASSTHROUGH_BYTES_PER_S: usize = 1 << 20;
pub(crate) const PASSTHROUGH_DATAGRAMS_PER_S: usize = 1000;

pub(crate) fn new_stream(
    id: &str,
    origin: SocketAddr,
    sender: SenderState,
    pcfg: PipelineConfig,
    now: Instant,
) -> Stream {
    Stream {
        id: Arc::from(id),
        origin,
        sender,
        core: None,
        skeleton: Arc::new(Skeleton::default()),
        part_names: Vec::new(),
        joint_names: Vec::new(),
        pcfg,
        last_seen: now,
        created: now,
        last_frame: None,
        skeleton_changes: SkeletonChanges::new(now),
        last_limited: None,
        last_due: None,
        last_input: None,
        t0: None,
        frames_in: 0,
        drawings: 0,
        malformed: 0,
        passthrough: PerSecond::new([PASSTHROUGH_DATAGRAMS_PER_S, PASSTHROUGH_BYTES_PER_S], now),
        too_fast: false,
    }
}

/// Starts `s`'s pipeline on `sk` at `frame_time`, unless the stream brings more than
/// `max_values_per_s` values a second (channels × frame rate): then it is refused, counted
/// and logged, and its frames are dropped (every window of the pipeline is so many frames,
/// so this bounds the stream's memory at any declared rate).
pub(crate) fn start_core(
    s: &mut Stream,
    sk: Skeleton,
    frame_time: f64,
    max_values_per_s: f64,
    bus: &Bus,
) {
    let values_per_s = sk.channel_count() as f64 / frame_time;
    if values_per_s > max_values_per_s {
        bus.counters.streams_too_fast.fetch_add(1, Relaxed);
        tracing::warn!(stream = %s.id, sender = %s.origin, channels = sk.channel_count(), fps = 1.0 / frame_time, values_per_s, limit = max_values_per_s, "stream refused: more values a second (channels x frame rate) than [limits] max_values_per_s; its frames are dropped");
        s.skeleton = Arc::new(sk);
        s.too_fast = true;
        return;
    }
    // VMC values are f32 on the wire: the history keeps them so, exactly.
    let precision = match s.sender {
        SenderState::Vmc { .. } => Precision::F32,
        SenderState::KomaOsc { .. } => Precision::F64,
    };
    match StreamCore::with_precision(sk.clone(), frame_time, &s.pcfg, precision) {
        Ok(core) => {
            if let Some(kept_s) = core.history_kept_s() {
                tracing::warn!(stream = %s.id, kept_ms = kept_s * 1e3, channels = sk.channel_count(), fps = 1.0 / frame_time, "pose history capped at 1 MiB: holds longer than what it keeps show the oldest pose kept");
            }
            s.part_names = core
                .parts()
                .names
                .iter()
                .map(|n| Arc::from(n.as_str()))
                .collect();
            s.joint_names = sk
                .joints
                .iter()
                .map(|j| Arc::from(j.name.as_str()))
                .collect();
            s.skeleton = Arc::new(sk);
            s.core = Some(core);
            s.last_limited = None;
            bus.counters.streams_started.fetch_add(1, Relaxed);
            bus.send(OutEvent::StreamStart {
                stream: s.id.clone(),
                skeleton: s.skeleton.clone(),
                frame_time,
                parts: Arc::from(s.part_names.as_slice()),
            });
            tracing::info!(stream = %s.id, joints = s.skeleton.joints.len(), fps = 1.0 / frame_time, "stream started");
            if let Some(parts) = &s.pcfg.parts {
                for p in crate::core::pipeline::Parts::problems(parts, &s.skeleton) {
                    tracing::warn!(stream = %s.id, "parts: {p}");
                }
            }
            let (asked, runs) = (
                s.pcfg.output_delay_s.unwrap_or(0.0),
                s.core
                    .as_ref()
                    .and_then(|c| c.pipeline().output_delay_s())
                    .unwrap_or(0.0),
            );
            if runs > asked + 1e-9 {
                bus.counters.streams_delay_raised.fetch_add(1, Relaxed);
                tracing::info!(stream = %s.id, fps = 1.0 / frame_time, delay_ms = asked * 1e3, runs_at_ms = runs * 1e3, "the stream runs at its rate's floor, longer than D: the stop finder needs that long at this rate");
            }
        }
        Err(e) => tracing::warn!(stream = %s.id, error = %e, "cannot start the stream's pipeline"),
    }
}

/// How far past a stream's clock the pacing of its frames (half a frame apart at least)
/// may put one: more than a catch-up after a short stall ([`CLOCK_RESTART`] restarts the
/// clock for longer ones), so only a sender much faster than its declared rate reaches it.
pub(crate) const PACED_AHEAD_MAX: Duration = Duration::from_millis(250);

/// A VMC frame held while the sender's frame rate is measured: when it arrived, the sender's
/// `/VMC/Ext/T` for it, its values.
pub(crate) type WarmupFrame = (Instant, Option<f32>, Vec<f64>);

/// A frame this much later than the stream's clock expects restarts the clock at its arrival
/// (a sender that paused, frames lost on the way). Less is jitter or drift, followed slowly;
/// a shorter stall leaves frames decided after they were due, which the pacing in [`emit`]
/// spreads out.
pub(crate) const CLOCK_RESTART: Duration = Duration::from_millis(100);

/// Frames measured before a VMC stream starts, at most: a quarter second at 100 fps, long
/// enough for the interval to be within a fraction of a percent (and snapped). The
/// measurement ends sooner when the next frame would come after the first one is due (they
/// keep their arrival times, and a stream's delay at the shipped D is 160–170 ms): see
/// [`warmup_done`].
pub(crate) const WARMUP_FRAMES: usize = 24;

/// Frames measured before a VMC stream starts, at least (a pair of frames four apart, as
/// [`vmc::estimate_frame_time`] takes them).
pub(crate) const WARMUP_MIN_FRAMES: usize = 5;

/// Whether the frames held so far measure the sender's rate well enough: [`WARMUP_FRAMES`]
/// of them, or (with at least [`WARMUP_MIN_FRAMES`]) the next frame would arrive after the
/// first one is due — its arrival plus the delay a stream at the rate measured so far runs
/// at — so the first frames go out on time (the sender's `/VMC/Ext/T`, when sent, measures
/// the rate exactly from a few frames; arrivals alone, to within the network's jitter).
pub(crate) fn warmup_done(warmup: &[WarmupFrame], pcfg: &PipelineConfig) -> bool {
    if warmup.len() >= WARMUP_FRAMES {
        return true;
    }
    if warmup.len() < WARMUP_MIN_FRAMES {
        return false;
    }
    let (arrivals, sender) = warmup_times(warmup);
    let ft = vmc::estimate_frame_time(&arrivals, &sender);
    let due = crate::core::pipeline::stream_delay_s(pcfg, ft).unwrap_or(0.0);
    arrivals.last().copied().unwrap_or(0.0) + ft >= due
}

/// The warm-up frames' arrivals (seconds after the first) and sender times.
fn warmup_times(warmup: &[WarmupFrame]) -> (Vec<f64>, Vec<Option<f32>>) {
    let first = warmup.first().map(|w| w.0);
    let arrivals = warmup
        .iter()
        .map(|w| first.map_or(0.0, |f| w.0.duration_since(f).as_secs_f64()))
        .collect();
    (arrivals, warmup.iter().map(|w| w.1).collect())
}

/// A VMC frame: the first few are buffered to measure the sender's frame rate.
/// Returns the values' buffer when it was not kept (for the caller to reuse).
pub(crate) fn vmc_frame(
    s: &mut Stream,
    joints: usize,
    values: Vec<f64>,
    now: Instant,
    sender_time: Option<f32>,
    max_values_per_s: f64,
    bus: &Bus,
) -> Option<Vec<f64>> {
    let SenderState::Vmc { joints: built, .. } = &mut s.sender else {
        return Some(values);
    };
    if s.too_fast {
        // (Not a whole frame for admission: a refused stream's slot can be taken.)
        return Some(values);
    }
    s.last_frame = Some(now);
    if s.core.is_some() && joints != *built {
        // New bones appeared: a new skeleton for this stream.
        bus.counters.skeleton_changes.fetch_add(1, Relaxed);
        finish_core(s, bus);
        // Ended as it was started, so started = ended + streams running.
        bus.counters.streams_ended.fetch_add(1, Relaxed);
        bus.send(OutEvent::StreamEnd {
            stream: s.id.clone(),
            reason: "skeleton changed",
        });
        s.core = None;
    }
    let SenderState::Vmc { warmup, .. } = &mut s.sender else {
        return Some(values);
    };
    if s.core.is_none() {
        warmup.push((now, sender_time, values));
        if warmup_done(warmup, &s.pcfg) {
            let w = std::mem::take(warmup);
            build_vmc_core(s, w, joints, max_values_per_s, bus);
        }
        return None;
    }
    let _ = warmup;
    count_vmc_gap(s, sender_time, now, bus);
    push_vmc(s, &values, Some(now), bus);
    Some(values)
}

/// VMC has no sequence numbers: frames lost on the way show as a step of the sender's
/// `/VMC/Ext/T` of more than a frame (or, without it, an arrival gap of more than 2.5
/// frames); a step back, or none, is a reordered or repeated frame.
fn count_vmc_gap(s: &mut Stream, sender_time: Option<f32>, now: Instant, bus: &Bus) {
    let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
    let SenderState::Vmc { last, .. } = &mut s.sender else {
        return;
    };
    if let Some((t_prev, at_prev)) = *last {
        let frames = match (sender_time, t_prev) {
            (Some(t), Some(p)) => Some((t - p) as f64 / ft),
            _ => {
                let f = now.duration_since(at_prev).as_secs_f64() / ft;
                (f > 2.5).then_some(f)
            }
        };
        match frames {
            // A step back or none: a reordered or repeated frame (only the sender's times
            // tell; arrivals always move on).
            Some(f) if f < 0.5 && sender_time.is_some() => {
                bus.counters.frames_out_of_order.fetch_add(1, Relaxed);
            }
            Some(f) if f > 1.5 => {
                // Bounded: a pause of the sender is not a million frames lost.
                let lost = (f.round() as u64).saturating_sub(1).min(1000);
                bus.counters.frames_lost.fetch_add(lost, Relaxed);
            }
            _ => {}
        }
    }
    *last = Some((sender_time, now));
}

pub(crate) fn build_vmc_core(
    s: &mut Stream,
    warmup: Vec<WarmupFrame>,
    joints: usize,
    max_values_per_s: f64,
    bus: &Bus,
) {
    let SenderState::Vmc {
        asm,
        joints: built,
        order,
        hierarchy,
        bones,
        ..
    } = &mut s.sender
    else {
        return;
    };
    let (arrivals, sender) = warmup_times(&warmup);
    let ft = vmc::estimate_frame_time(&arrivals, &sender);
    // The bones the assembler knew when the last warm-up frame ended (names only grow).
    *built = joints;
    // The input's own hierarchy (`skeleton = "file.bvh"`) if the stream's names are in it,
    // else Unity's for humanoid names, with the first frame's local positions as offsets;
    // other names the flat skeleton.
    let renamed: Vec<String>;
    let names = if bones.is_empty() {
        &asm.names[..joints]
    } else {
        renamed = asm.names[..joints]
            .iter()
            .enumerate()
            // (Joint 0 is the root object, never renamed.)
            .map(|(i, n)| match bones.get(n) {
                Some(to) if i > 0 => to.clone(),
                _ => n.clone(),
            })
            .collect();
        &renamed[..]
    };
    let first = warmup.first().map(|w| &w.2[..]);
    let named = hierarchy
        .as_deref()
        .and_then(|t| vmc::named_hierarchy(names, first, t));
    let (sk, humanoid_order) = match named.or_else(|| vmc::humanoid(names, first)) {
        Some((sk, o)) => (sk, Some(o)),
        None => (vmc::skeleton(names), None),
    };
    *order = humanoid_order;
    let n = sk.channel_count();
    start_core(s, sk, ft, max_values_per_s, bus);
    for (arrived, _, mut v) in warmup {
        // Frames from before a bone appeared lack its channels: hold them at rest.
        while v.len() < n {
            v.extend_from_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        }
        v.truncate(n);
        // With their arrival times they go out on the stream's clock, not in a burst.
        push_vmc(s, &v, Some(arrived), bus);
    }
}

/// A VMC frame (in the sender's joint order) into the stream, in its skeleton's order.
fn push_vmc(s: &mut Stream, values: &[f64], arrived: Option<Instant>, bus: &Bus) {
    let SenderState::Vmc {
        order: Some(order),
        reordered,
        ..
    } = &mut s.sender
    else {
        return push_frame(s, values, arrived, bus);
    };
    if values.len() != order.len() * crate::core::skeleton::POSITION_QUAT.len() {
        bus.counters.malformed.fetch_add(1, Relaxed);
        return;
    }
    let mut v = std::mem::take(reordered);
    vmc::reorder(values, order, &mut v);
    push_frame(s, &v, arrived, bus);
    if let SenderState::Vmc { reordered, .. } = &mut s.sender {
        *reordered = v;
    }
}

/// The pipeline's time (`Counters::pipeline_ns`) is measured on one frame in this many.
const PIPELINE_SAMPLE: u64 = 8;

pub(crate) fn push_frame(s: &mut Stream, values: &[f64], arrived: Option<Instant>, bus: &Bus) {
    let Some(core) = s.core.as_mut() else { return };
    if values.len() != core.channels() {
        bus.counters.malformed.fetch_add(1, Relaxed);
        return;
    }
    s.frames_in += 1;
    bus.local.frames_in.add(1);
    if matches!(s.sender, SenderState::KomaOsc { .. }) {
        match s.last_input.as_mut() {
            Some(v) => v.copy_from_slice(values),
            None => s.last_input = Some(values.to_vec()),
        }
    }
    if bus.wants_raw() {
        bus.send(OutEvent::Raw {
            stream: s.id.clone(),
            frame: core.frames_in(),
            values: Arc::from(values),
        });
    }
    if let Some(a) = arrived {
        let k = core.frames_in() as f64;
        let ft = core.frame_time;
        if let Some(cand) = a.checked_sub(Duration::from_secs_f64(k * ft)) {
            s.t0 = Some(match s.t0 {
                None => cand,
                Some(t0) if cand < t0 => cand,
                // The sender stalled (or frames were lost on the way): the clock restarts
                // here, so what follows is due D after it arrived again rather than at once.
                Some(t0) if cand > t0 + CLOCK_RESTART => cand,
                Some(t0) => t0 + (cand - t0) / 100,
            });
        }
    }
    // Timed on one frame in PIPELINE_SAMPLE (a clock read costs as much as a tenth of
    // decoding a frame), counted as that many.
    let timed = s
        .frames_in
        .is_multiple_of(PIPELINE_SAMPLE)
        .then(Instant::now);
    let taken = take_step(core.push_with(values, &mut bus.scratch.borrow_mut()));
    if let Some(t) = timed {
        bus.local
            .pipeline_ns
            .add(t.elapsed().as_nanos() as u64 * PIPELINE_SAMPLE);
    }
    if bus.wants_analysis() {
        send_speeds(s, bus);
    }
    emit(s, taken, arrived, bus);
}

pub(crate) fn finish_core(s: &mut Stream, bus: &Bus) {
    let Some(core) = s.core.as_mut() else { return };
    let taken = take_step(core.finish());
    if bus.wants_analysis() {
        send_speeds(s, bus);
    }
    emit(s, taken, None, bus);
}

/// How often an input worker looks for limited frames that fell due before their lookahead
/// came (see [`decide_due`]): a stalled or stopped stream's next frame goes out at most this
/// late, the ones after it on time.
pub(crate) const DEADLINE_TICK: Duration = Duration::from_millis(20);

/// Decide on deadline: when the next limited frame of the stream is due (its source time
/// plus D on the stream's clock) and has not been decided — the sender stalled or stopped,
/// so its lookahead has not come — the frames due before the next look are decided with
/// what has arrived, as if the take ended there ([`StreamCore::decide_early`]), and go out
/// on time. The output shows the performer's last pose about D after their last frame
/// instead of holding until the idle timeout; frames that come again carry on from there.
pub(crate) fn decide_due(s: &mut Stream, now: Instant, bus: &Bus) -> bool {
    let (Some(core), Some(t0)) = (s.core.as_mut(), s.t0) else {
        return false;
    };
    let next = core.next_out();
    if next >= core.frames_in() {
        return false;
    }
    let (ft, delay) = (
        core.frame_time,
        core.pipeline().output_delay_s().unwrap_or(0.0),
    );
    let due = t0 + Duration::from_secs_f64(next as f64 * ft + delay);
    if now < due {
        return false;
    }
    // Every frame due before the next look.
    let until = (now + DEADLINE_TICK)
        .saturating_duration_since(t0)
        .as_secs_f64()
        - delay;
    let end = ((until / ft).floor().max(0.0) as usize + 1).max(next + 1);
    let taken = take_step(core.decide_early(end));
    bus.local.decided_early.add(taken.limited.len() as u64);
    emit(s, taken, None, bus);
    true
}

/// Each part's speed for the rows the keyer filtered in the last step (the previs page).
fn send_speeds(s: &Stream, bus: &Bus) {
    let Some(core) = s.core.as_ref() else { return };
    if let Some((first_frame, speeds)) = crate::protocol::previs::part_speeds(core.pipeline()) {
        bus.send(OutEvent::Speeds {
            stream: s.id.clone(),
            first_frame,
            speeds: Arc::from(speeds),
        });
    }
}

/// What one step of the stream core produced, moved out of it.
pub(crate) struct StepEvents {
    drawings: Vec<crate::core::timing::Drawing>,
    keys: Vec<crate::core::pipeline::JointEvent>,
    limited: Vec<(usize, Limited)>,
}

/// Moves what a step produced out of the stream core (no copies on the per-frame path).
pub(crate) fn take_step(step: &mut crate::core::stream::Step) -> StepEvents {
    StepEvents {
        drawings: std::mem::take(&mut step.events.drawings),
        keys: step
            .events
            .joint_events
            .iter()
            .filter(|e| matches!(e.kind, EventKind::Key | EventKind::Wall))
            .copied()
            .collect(),
        limited: std::mem::take(&mut step.limited),
    }
}

pub(crate) fn emit(s: &mut Stream, t: StepEvents, arrived: Option<Instant>, bus: &Bus) {
    let Some(core) = s.core.as_ref() else { return };
    let ft = core.frame_time;
    // The stream's own delay (D, or longer where its rate needs it).
    let delay = core.pipeline().output_delay_s().unwrap_or(0.0);
    for d in &t.drawings {
        s.drawings += 1;
        bus.local.drawings_out.add(1);
        bus.send(OutEvent::Drawing {
            stream: s.id.clone(),
            part: s.part_names[d.part].clone(),
            kind: d.kind,
            grid_frame: d.grid_frame,
            source_time: d.source_time,
        });
    }
    let joints = core.pipeline().keyer().joints();
    for k in &t.keys {
        let j = joints[k.lane];
        let part = s.part_names[core.parts().of_joint[j]].clone();
        let (stream, joint) = (s.id.clone(), s.joint_names[j].clone());
        let source_time = k.frame as f64 * ft;
        if k.kind == EventKind::Key {
            bus.local.keys_out.add(1);
            bus.send(OutEvent::Key {
                stream,
                part,
                joint,
                source_time,
            });
        } else if bus.wants_analysis() {
            bus.send(OutEvent::Wall {
                stream,
                part,
                joint,
                source_time,
            });
        }
    }
    let grid = Grid {
        fps: s.pcfg.grid_fps,
        on: 1,
    };
    let now = Instant::now();
    let first_src = t.limited.first().map_or(0.0, |(f, _)| *f as f64 * ft);
    let t0 = s.t0;
    // On the stream's clock: its start + source time + D. At the end of a stream (no
    // arrival: an idle timeout, a restart) what was left plays out at the stream's own rate
    // from now — or on its clock, if that is later — never in a burst.
    let at = |secs: f64| -> Option<Instant> {
        let clock = t0.map(|t0| t0 + Duration::from_secs_f64(secs.max(0.0) + delay));
        match arrived {
            Some(_) => clock,
            None => {
                let paced = now + Duration::from_secs_f64((secs - first_src).max(0.0));
                Some(clock.map_or(paced, |c| c.max(paced)))
            }
        }
    };
    // Frames of one stream go out in order and at least half a frame apart: one decided
    // after it was due (the clock behind its sender after a short stall, or a decision that
    // took longer than D) goes at once, the next ones catch up at twice the rate — never in
    // a burst.
    let half = Duration::from_secs_f64(ft / 2.0);
    for (frame, l) in t.limited {
        // A held frame (most frames) is the last one's values: its Arc is shared again.
        // New values are compared before they are shared (a new drawing may look the same).
        let (values, changed) = match (l, &s.last_limited) {
            (Limited::Held, Some(last)) => (last.clone(), false),
            // A core's first limited frame always has values, and every one passes here.
            (Limited::Held, None) => continue,
            (Limited::Values(buf), last) => {
                let changed = last.as_ref().is_none_or(|p| **p != *buf);
                let values: Arc<[f64]> = match (last, changed) {
                    (Some(last), false) => last.clone(),
                    _ => Arc::from(&buf[..]),
                };
                if let Some(core) = s.core.as_mut() {
                    core.recycle(buf);
                }
                (values, changed)
            }
        };
        s.last_limited = Some(values.clone());
        let src = frame as f64 * ft;
        let grid_t = grid.time(grid.floor(src)).min(src);
        // …but never more than PACED_AHEAD_MAX past the stream's clock: a sender faster
        // than twice the rate it declared would push its frames ever further ahead, and the
        // outputs' schedules would hold them all (its frames go at its own pace instead).
        let due = at(src).map(|d| {
            s.last_due
                .map_or(d, |l| d.max(l + half).min(d.max(now) + PACED_AHEAD_MAX))
        });
        // A frame already late goes now: the next is paced from now.
        s.last_due = due.map(|d| d.max(now)).or(s.last_due);
        bus.send(OutEvent::Limited {
            stream: s.id.clone(),
            frame,
            values,
            changed,
            skeleton: s.skeleton.clone(),
            vmc_layout: s.core.as_ref().is_some_and(StreamCore::vmc_layout),
            arrived,
            due,
            due_grid: at(grid_t),
        });
    }
}

#[cfg(test)]
mod seq_tests {
    use super::*;

    #[test]
    fn sequences_compare_across_the_wrap_and_far_jumps_are_suspect() {
        assert_eq!(seq_verdict(5, 5), SeqVerdict::InOrder { lost: 0 });
        assert_eq!(seq_verdict(5, 8), SeqVerdict::InOrder { lost: 3 });
        assert_eq!(
            seq_verdict(i32::MAX.wrapping_add(1), i32::MIN),
            SeqVerdict::InOrder { lost: 0 }
        );
        assert_eq!(
            seq_verdict(i32::MAX, i32::MIN),
            SeqVerdict::InOrder { lost: 1 }
        );
        assert_eq!(
            seq_verdict(-2_000_000_000, -1_999_999_999),
            SeqVerdict::InOrder { lost: 1 }
        );
        assert_eq!(seq_verdict(i32::MIN, i32::MAX), SeqVerdict::Old);
        assert_eq!(seq_verdict(500, 300), SeqVerdict::Restart);
        assert_eq!(seq_verdict(-5, 2_000_000_000), SeqVerdict::Suspicious);
        assert_eq!(seq_verdict(10, 1_010), SeqVerdict::InOrder { lost: 1000 });
    }
}
