//! The offline driver of the key-frame core: a whole [`Motion`] pushed frame by frame through
//! [`SpeedMeter`] → [`crate::core::signal::Filter`] → [`crate::core::detect::Detector`] (through
//! [`JointKeyer`]), exactly as the live path pushes frames.
//!
//! Owns: [`analyze`] with its [`Analysis`] result (the settings are
//! [`KeyParams`], in the core).
//! Pure: no I/O, no clocks.

use serde::Serialize;

use crate::bvh::Motion;
use crate::core::detect::EventKind;
use crate::core::keys::{KeyParams, Resolved};
use crate::core::pipeline::JointKeyer;
use crate::core::signal::SpeedMeter;
use crate::core::skeleton::Pose;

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
    // Changes below the file's printed precision are not motion.
    let params = &KeyParams {
        precision: params.precision.or(motion.precision),
        ..params.clone()
    };
    let selected: Vec<usize> = match joints {
        Some(j) => j.to_vec(),
        None => sk.rotating_joints(),
    };
    let mut keyer = JointKeyer::new(sk, motion.frame_time, params, selected.clone());
    let mut raw_meter = curves.as_ref().map(|_| {
        SpeedMeter::new(sk, params.speed, motion.frame_time).with_precision(params.precision)
    });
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
