//! The offline driver of the key-frame core: a whole [`Motion`] pushed frame by frame through
//! [`SpeedMeter`] → [`crate::core::signal::Filter`] → [`crate::core::detect::Detector`] (through
//! [`JointKeyer`]), exactly as the live path pushes frames.
//!
//! Owns: [`KeyParams`] (what a user sets, in frames or durations) and their resolution into
//! per-stream frames ([`Resolved`]), and [`analyze`] with its [`Analysis`] result.
//! Pure: no I/O, no clocks.

use serde::Serialize;

use crate::bvh::Motion;
use crate::core::detect::{DetectParams, EventKind, Rule};
use crate::core::pipeline::JointKeyer;
use crate::core::signal::{FilterKind, FilterSpec, Span, SpeedKind, SpeedMeter};
use crate::core::skeleton::Pose;

/// Key-detection settings as a user gives them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyParams {
    pub rule: Rule,
    /// Filter window; `None` = the rule's default (paper: 20 frames; koma: 200 ms).
    pub window: Option<Span>,
    /// Lookahead K; `None` = the rule's default (paper: 10 frames; koma: 150 ms).
    pub lookahead: Option<Span>,
    pub filter: FilterKind,
    pub speed: SpeedKind,
    pub eps: f64,
    /// Koma rule: minimum rise within the lookahead (rad/s for rotation speed).
    pub min_rise: f64,
    /// Koma rule: minimum rise as a fraction of the joint's recent peak speed.
    pub rise_frac: f64,
    /// Koma rule: minimum gap between two keys of one joint.
    pub min_gap: Span,
    /// Koma rule: also key where a motion settles into a hold.
    pub settle: bool,
}

impl Default for KeyParams {
    fn default() -> Self {
        KeyParams {
            rule: Rule::Koma,
            window: None,
            lookahead: None,
            filter: FilterKind::Centered,
            speed: SpeedKind::Rotation,
            eps: 0.0,
            min_rise: 0.2,
            rise_frac: 0.1,
            min_gap: Span::Millis(250.0),
            settle: true,
        }
    }
}

/// Settings resolved for one stream's frame time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Resolved {
    pub window_frames: usize,
    pub filter: FilterKind,
    pub detect: DetectParams,
    /// Frames the reported key lies before the filtered curve's (rounded group delay).
    pub delay_comp_frames: usize,
}

impl KeyParams {
    pub fn paper() -> KeyParams {
        KeyParams {
            rule: Rule::Paper,
            ..KeyParams::default()
        }
    }

    pub fn window_or_default(&self) -> Span {
        self.window.unwrap_or(match self.rule {
            Rule::Paper => Span::Frames(20),
            Rule::Koma => Span::Millis(200.0),
        })
    }

    pub fn lookahead_or_default(&self) -> Span {
        self.lookahead.unwrap_or(match self.rule {
            Rule::Paper => Span::Frames(10),
            Rule::Koma => Span::Millis(150.0),
        })
    }

    pub fn resolve(&self, frame_time: f64) -> Resolved {
        let window_frames = self.window_or_default().frames(frame_time, 1);
        let lookahead = self.lookahead_or_default().frames(frame_time, 1);
        let detect = match self.rule {
            Rule::Paper => DetectParams::paper(lookahead, self.eps),
            Rule::Koma => DetectParams {
                lookahead,
                eps: self.eps,
                min_rise: self.min_rise,
                rise_frac: self.rise_frac,
                min_gap: self.min_gap.frames(frame_time, 0),
                envelope_decay: (-frame_time / 1.0).exp(),
                settle: self.settle,
            },
        };
        let spec = FilterSpec {
            kind: self.filter,
            window_frames,
        };
        Resolved {
            window_frames,
            filter: self.filter,
            detect,
            delay_comp_frames: spec.group_delay().round() as usize,
        }
    }
}

/// One joint's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointKeys {
    pub name: String,
    /// Index in the skeleton.
    #[serde(skip)]
    pub joint: usize,
    pub keys: Vec<usize>,
    pub walls: Vec<usize>,
}

/// Keys and walls of every joint that has rotation channels, in file order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Analysis {
    pub frames: usize,
    pub frame_time: f64,
    pub resolved: Resolved,
    pub joints: Vec<JointKeys>,
}

impl Analysis {
    pub fn total_keys(&self) -> usize {
        self.joints.iter().map(|j| j.keys.len()).sum()
    }
    pub fn total_walls(&self) -> usize {
        self.joints.iter().map(|j| j.walls.len()).sum()
    }
    /// Every frame that is a key of some joint, ascending.
    pub fn union_keys(&self) -> Vec<usize> {
        let mut u: Vec<usize> = self
            .joints
            .iter()
            .flat_map(|j| j.keys.iter().copied())
            .collect();
        u.sort_unstable();
        u.dedup();
        u
    }
}

/// Per-joint curves for plotting: raw and filtered speed (aligned to frames).
pub struct Curves {
    pub raw: Vec<f64>,
    pub filtered: Vec<f64>,
}

/// Runs the core over a whole motion. `joints` limits which joints are analysed (indices
/// into the skeleton); `None` = every joint with rotation channels.
pub fn analyze(motion: &Motion, params: &KeyParams, joints: Option<&[usize]>) -> Analysis {
    run(motion, params, joints, None)
}

/// Like [`analyze`] for one joint, keeping its raw and filtered speed.
pub fn analyze_with_curves(
    motion: &Motion,
    params: &KeyParams,
    joint: usize,
) -> (Analysis, Curves) {
    let mut curves = Curves {
        raw: Vec::with_capacity(motion.frames()),
        filtered: Vec::with_capacity(motion.frames()),
    };
    let a = run(motion, params, Some(&[joint]), Some(&mut curves));
    (a, curves)
}

fn run(
    motion: &Motion,
    params: &KeyParams,
    joints: Option<&[usize]>,
    mut curves: Option<&mut Curves>,
) -> Analysis {
    let sk = &motion.skeleton;
    let selected: Vec<usize> = match joints {
        Some(j) => j.to_vec(),
        None => sk.rotating_joints(),
    };
    let mut keyer = JointKeyer::new(sk, motion.frame_time, params, selected.clone());
    let mut raw_meter = curves
        .as_ref()
        .map(|_| SpeedMeter::new(sk, params.speed, motion.frame_time));
    let mut events = Vec::new();
    let mut pose = Pose::default();
    let frames = motion.frames();
    let keep_curves = |keyer: &JointKeyer, curves: &mut Option<&mut Curves>| {
        if let Some(c) = curves.as_deref_mut() {
            let (_, rows) = keyer.filtered();
            c.filtered
                .extend(rows.iter().step_by(selected.len().max(1)));
        }
    };
    for f in 0..frames {
        sk.pose_into(motion.frame(f), &mut pose);
        keyer.push(sk, &pose, &mut events);
        keep_curves(&keyer, &mut curves);
        if let (Some(m), Some(c)) = (raw_meter.as_mut(), curves.as_deref_mut()) {
            let ready = m.push(sk, &pose);
            for _ in 0..ready {
                c.raw.push(m.speeds()[selected[0]]);
            }
        }
    }
    keyer.finish(&mut events);
    keep_curves(&keyer, &mut curves);
    if let (Some(m), Some(c)) = (raw_meter.as_mut(), curves) {
        if m.finish() == 1 {
            c.raw.push(0.0);
        }
    }
    let joints = selected
        .iter()
        .enumerate()
        .map(|(lane, &joint)| {
            let pick = |kind: EventKind| {
                let mut v: Vec<usize> = events
                    .iter()
                    .filter(|e| e.lane == lane && e.kind == kind)
                    .map(|e| e.frame)
                    .collect();
                v.sort_unstable();
                v.dedup();
                v
            };
            JointKeys {
                name: sk.joints[joint].name.clone(),
                joint,
                keys: pick(EventKind::Key),
                walls: pick(EventKind::Wall),
            }
        })
        .collect();
    Analysis {
        frames,
        frame_time: motion.frame_time,
        resolved: *keyer.resolved(),
        joints,
    }
}
