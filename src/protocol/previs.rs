//! The previs page's messages, sans-io: what koma sends the browser (live over a WebSocket,
//! offline embedded in a `bake --html` page) and the page itself (embedded in the binary).
//!
//! Every message is one JSON object with a `type`:
//! - `stream`: a stream starts — its number, name, frame rate, grid rate, D, joint names,
//!   each joint's parent on the figure (`-1` for none), part names, and `q`, the scale of
//!   positions (a position is sent as `round(x · q)`, integers: `q` is 1000 per body
//!   extent, so a figure is drawn to 0.1 % of its size in a few bytes a coordinate);
//! - `tick`: what is new for one stream since its last tick — the limited pose of source
//!   frame `f` and the raw pose of that same frame (one instant, side by side), part
//!   speeds per filtered frame, keys, walls, drawings, and now and then the live figures;
//! - `end`: a stream ended.
//!
//! Poses go as world positions (forward kinematics here, not in the page). A VMC stream's
//! skeleton is flat (every bone under its root, positions local to the bone's humanoid
//! parent): [`Figure`] puts the Unity humanoid hierarchy back by bone name so it draws as a
//! body. Nothing here knows sockets or clocks.

use glam::{DMat4, DVec3};
use serde::Serialize;

use crate::core::pipeline::Pipeline;
use crate::core::skeleton::{Pose, Skeleton};
use crate::core::timing::DrawingKind;

/// The page (`web/index.html`): the live page as served; the offline writer inlines the
/// script and the data.
pub const INDEX_HTML: &str = include_str!("../../web/index.html");
/// The viewer (`web/viewer.js`): plain JavaScript on a 2D canvas, no library.
pub const VIEWER_JS: &str = include_str!("../../web/viewer.js");

/// Positions are sent as integers: this many per body extent.
pub const STEPS_PER_EXTENT: f64 = 1000.0;

/// How a stream's joints are drawn: each joint's parent on the figure, and an order in which
/// every parent comes before its children.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub parents: Vec<Option<usize>>,
    order: Vec<usize>,
}

/// Unity humanoid bones and the bones their VMC positions are relative to, nearest first
/// (a sender without `UpperChest` parents `Neck` to `Chest`).
const HUMANOID: &[(&str, &[&str])] = &[
    ("Hips", &["Root"]),
    ("Spine", &["Hips"]),
    ("Chest", &["Spine", "Hips"]),
    ("UpperChest", &["Chest", "Spine"]),
    ("Neck", &["UpperChest", "Chest", "Spine"]),
    ("Head", &["Neck", "UpperChest", "Chest"]),
    ("LeftEye", &["Head"]),
    ("RightEye", &["Head"]),
    ("Jaw", &["Head"]),
    ("LeftShoulder", &["UpperChest", "Chest", "Spine"]),
    ("RightShoulder", &["UpperChest", "Chest", "Spine"]),
    ("LeftUpperArm", &["LeftShoulder", "UpperChest", "Chest"]),
    ("RightUpperArm", &["RightShoulder", "UpperChest", "Chest"]),
    ("LeftLowerArm", &["LeftUpperArm"]),
    ("RightLowerArm", &["RightUpperArm"]),
    ("LeftHand", &["LeftLowerArm"]),
    ("RightHand", &["RightLowerArm"]),
    ("LeftUpperLeg", &["Hips"]),
    ("RightUpperLeg", &["Hips"]),
    ("LeftLowerLeg", &["LeftUpperLeg"]),
    ("RightLowerLeg", &["RightUpperLeg"]),
    ("LeftFoot", &["LeftLowerLeg"]),
    ("RightFoot", &["RightLowerLeg"]),
    ("LeftToes", &["LeftFoot"]),
    ("RightToes", &["RightFoot"]),
];

/// A finger bone's parent: the previous segment, or the hand.
fn finger_parent(name: &str) -> Option<String> {
    let (side, rest) = name
        .strip_prefix("Left")
        .map(|r| ("Left", r))
        .or_else(|| name.strip_prefix("Right").map(|r| ("Right", r)))?;
    for f in ["Thumb", "Index", "Middle", "Ring", "Little"] {
        if let Some(seg) = rest.strip_prefix(f) {
            return match seg {
                "Proximal" => Some(format!("{side}Hand")),
                "Intermediate" => Some(format!("{side}{f}Proximal")),
                "Distal" => Some(format!("{side}{f}Intermediate")),
                _ => None,
            };
        }
    }
    None
}

impl Figure {
    /// The skeleton's own hierarchy, or for a flat one (every joint under joint 0) the
    /// humanoid hierarchy by bone name where the names are Unity's.
    pub fn of(sk: &Skeleton) -> Figure {
        let n = sk.joints.len();
        let flat = n > 2 && sk.joints.iter().skip(1).all(|j| j.parent == Some(0));
        let mut parents: Vec<Option<usize>> = sk.joints.iter().map(|j| j.parent).collect();
        if flat && sk.find("Hips").is_some() {
            for (i, j) in sk.joints.iter().enumerate().skip(1) {
                let found = HUMANOID
                    .iter()
                    .find(|(b, _)| *b == j.name)
                    .and_then(|(_, ps)| ps.iter().find_map(|p| sk.find(p)))
                    .or_else(|| finger_parent(&j.name).and_then(|p| sk.find(&p)));
                if let Some(p) = found {
                    parents[i] = Some(p);
                }
            }
        }
        // Parents before children (a VMC sender names bones in any order); a cycle, which a
        // name table cannot make but a bad one could, falls back to the root.
        let mut order = Vec::with_capacity(n);
        let mut placed = vec![false; n];
        while order.len() < n {
            let before = order.len();
            for i in 0..n {
                if !placed[i] && parents[i].is_none_or(|p| placed[p]) {
                    placed[i] = true;
                    order.push(i);
                }
            }
            if order.len() == before {
                let i = (0..n).find(|&i| !placed[i]).expect("one is left");
                parents[i] = None;
            }
        }
        Figure { parents, order }
    }

    /// World positions of every joint (skeleton order) for `pose`.
    pub fn positions(&self, pose: &Pose, out: &mut Vec<DVec3>) {
        let n = self.parents.len();
        let mut mats = vec![DMat4::IDENTITY; n];
        out.clear();
        out.resize(n, DVec3::ZERO);
        for &i in &self.order {
            let local = DMat4::from_rotation_translation(pose.rotations[i], pose.translations[i]);
            mats[i] = match self.parents[i] {
                Some(p) => mats[p] * local,
                None => local,
            };
            out[i] = mats[i].w_axis.truncate();
        }
    }

    /// The figure's size: the largest distance between the root and a joint in `pose`
    /// (at least a small positive number, so a scale from it is finite).
    pub fn extent(&self, pose: &Pose) -> f64 {
        let mut p = Vec::new();
        self.positions(pose, &mut p);
        let root = p.first().copied().unwrap_or(DVec3::ZERO);
        p.iter().map(|x| (*x - root).length()).fold(1e-6, f64::max)
    }
}

/// Each part's speed (the mean of its joints' filtered speeds) for the rows the pipeline's
/// keyer filtered in its last push or finish: (first source frame, rows × parts), `None`
/// when it filtered none.
pub fn part_speeds(pipeline: &Pipeline) -> Option<(usize, Vec<f32>)> {
    let keyer = pipeline.keyer();
    let (first, rows) = keyer.filtered();
    let lanes = keyer.joints();
    if rows.is_empty() || lanes.is_empty() {
        return None;
    }
    let parts = pipeline.parts();
    let n = parts.len();
    let mut count = vec![0usize; n];
    for &j in lanes {
        count[parts.of_joint[j]] += 1;
    }
    let mut out = vec![0f32; rows.len() / lanes.len() * n];
    for (r, row) in rows.chunks_exact(lanes.len()).enumerate() {
        for (&j, &x) in lanes.iter().zip(row) {
            let p = parts.of_joint[j];
            out[r * n + p] += (x / count[p] as f64) as f32;
        }
    }
    Some((first, out))
}

/// Positions as the page gets them: `round(x · q)` per coordinate, appended to `out`.
pub fn quantize(positions: &[DVec3], q: f64, out: &mut Vec<i32>) {
    for p in positions {
        for x in [p.x, p.y, p.z] {
            out.push((x * q).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32);
        }
    }
}

/// A stream's description (`type: "stream"`).
#[derive(Debug, Clone, Serialize)]
pub struct StreamInfo<'a> {
    pub id: u32,
    pub name: &'a str,
    pub fps: f64,
    pub grid_fps: f64,
    pub delay_ms: f64,
    pub joints: Vec<&'a str>,
    /// Each joint's parent on the figure, `-1` for none.
    pub parents: Vec<i32>,
    pub parts: Vec<&'a str>,
    /// Positions are `round(x · q)`.
    pub q: f64,
    /// Whether this is a recording to scrub (`bake --html`) rather than live.
    pub offline: bool,
}

impl<'a> StreamInfo<'a> {
    /// The description of a stream with `sk`, drawn as `figure`, positions scaled by `q`.
    pub fn new(id: u32, name: &'a str, sk: &'a Skeleton, figure: &Figure) -> StreamInfo<'a> {
        StreamInfo {
            id,
            name,
            fps: 0.0,
            grid_fps: 0.0,
            delay_ms: 0.0,
            joints: sk.joints.iter().map(|j| j.name.as_str()).collect(),
            parents: figure
                .parents
                .iter()
                .map(|p| p.map_or(-1, |p| p as i32))
                .collect(),
            parts: Vec::new(),
            q: 1.0,
            offline: false,
        }
    }
}

/// One pose: its source frame and quantized positions.
#[derive(Debug, Clone, Serialize, Default)]
pub struct PoseMsg {
    pub f: usize,
    pub p: Vec<i32>,
}

/// The live figures of one stream.
#[derive(Debug, Clone, Serialize, Default, PartialEq)]
pub struct Stats {
    pub frames_in: u64,
    pub drawings: u64,
    pub drawings_per_s: f64,
    pub delay_ms: f64,
    /// Daemon-wide (all streams): latency p50 from arrival to VMC send, µs, when any.
    pub latency_p50_us: Option<u64>,
    pub frames_lost: u64,
    /// Messages the pages could not take (all pages).
    pub web_dropped: u64,
}

/// A drawing's kind as one letter: `f`irst, `k`ey, `i`nbetween, `l`ast.
pub fn kind_letter(k: DrawingKind) -> &'static str {
    match k {
        DrawingKind::First => "f",
        DrawingKind::Key => "k",
        DrawingKind::Inbetween => "i",
        DrawingKind::Last => "l",
    }
}

/// What is new for one stream (`type: "tick"`). Events are small arrays:
/// keys and walls `[part, source frame]`, drawings `[part, grid frame, kind letter,
/// source frame]`, speeds `{f: first source frame, n: parts, v: rows × parts}` (rad/s ×
/// 1000, integers).
#[derive(Debug, Clone, Serialize, Default)]
pub struct Tick {
    pub id: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub raw: Option<PoseMsg>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lim: Option<PoseMsg>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub speeds: Vec<SpeedRows>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub keys: Vec<(u16, usize)>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<(u16, usize)>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub drawings: Vec<(u16, u64, &'static str, usize)>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stats: Option<Stats>,
}

impl Tick {
    pub fn is_empty(&self) -> bool {
        self.raw.is_none()
            && self.lim.is_none()
            && self.speeds.is_empty()
            && self.keys.is_empty()
            && self.walls.is_empty()
            && self.drawings.is_empty()
            && self.stats.is_none()
    }
}

/// Part speeds of consecutive source frames from `f`: `v` is rows × `n`, mrad/s.
#[derive(Debug, Clone, Serialize, Default, PartialEq)]
pub struct SpeedRows {
    pub f: usize,
    pub n: usize,
    pub v: Vec<i32>,
}

impl SpeedRows {
    pub fn new(first_frame: usize, parts: usize, speeds: &[f32]) -> SpeedRows {
        SpeedRows {
            f: first_frame,
            n: parts,
            v: speeds
                .iter()
                .map(|x| (f64::from(*x) * 1000.0).round() as i32)
                .collect(),
        }
    }
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "lowercase")]
enum Message<'a> {
    Stream(&'a StreamInfo<'a>),
    Tick(&'a Tick),
    End { id: u32, reason: &'a str },
}

pub fn stream_message(info: &StreamInfo) -> String {
    serde_json::to_string(&Message::Stream(info)).expect("serializes")
}

pub fn tick_message(t: &Tick) -> String {
    serde_json::to_string(&Message::Tick(t)).expect("serializes")
}

pub fn end_message(id: u32, reason: &str) -> String {
    serde_json::to_string(&Message::End { id, reason }).expect("serializes")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::skeleton::{Channel, Joint};
    use serde_json::{json, Value};

    fn joint(name: &str, parent: Option<usize>, offset: [f64; 3], first: usize) -> Joint {
        Joint {
            name: name.into(),
            parent,
            offset: DVec3::from_array(offset),
            channels: vec![Channel::Zrotation, Channel::Xrotation, Channel::Yrotation],
            first_channel: first,
            end_site: None,
        }
    }

    fn arm() -> Skeleton {
        Skeleton {
            joints: vec![
                joint("Hips", None, [0.0, 0.0, 0.0], 0),
                joint("Shoulder", Some(0), [0.0, 10.0, 0.0], 3),
                joint("Hand", Some(1), [5.0, 0.0, 0.0], 6),
            ],
        }
    }

    #[test]
    fn a_stream_message_names_joints_parents_and_scale() {
        let sk = arm();
        let fig = Figure::of(&sk);
        let mut info = StreamInfo::new(3, "alice", &sk, &fig);
        info.fps = 120.0;
        info.parts = vec!["body"];
        info.q = 2.5;
        let v: Value = serde_json::from_str(&stream_message(&info)).unwrap();
        assert_eq!(v["type"], "stream");
        assert_eq!(v["id"], 3);
        assert_eq!(v["name"], "alice");
        assert_eq!(v["joints"], json!(["Hips", "Shoulder", "Hand"]));
        assert_eq!(v["parents"], json!([-1, 0, 1]));
        assert_eq!(v["parts"], json!(["body"]));
        assert_eq!(v["q"], 2.5);
        assert_eq!(v["offline"], false);
    }

    #[test]
    fn a_tick_carries_only_what_is_new_in_small_arrays() {
        let t = Tick {
            id: 1,
            lim: Some(PoseMsg {
                f: 40,
                p: vec![1, -2, 3],
            }),
            keys: vec![(0, 38)],
            drawings: vec![(2, 9, kind_letter(DrawingKind::Inbetween), 37)],
            speeds: vec![SpeedRows::new(36, 2, &[0.5, 1.25, 0.0, -0.0004])],
            ..Tick::default()
        };
        assert!(!t.is_empty());
        assert!(Tick::default().is_empty());
        let text = tick_message(&t);
        assert_eq!(
            text,
            r#"{"type":"tick","id":1,"lim":{"f":40,"p":[1,-2,3]},"speeds":[{"f":36,"n":2,"v":[500,1250,0,0]}],"keys":[[0,38]],"drawings":[[2,9,"i",37]]}"#
        );
        let v: Value = serde_json::from_str(&end_message(1, "ended")).unwrap();
        assert_eq!(v, json!({"type": "end", "id": 1, "reason": "ended"}));
    }

    #[test]
    fn positions_are_forward_kinematics_quantized() {
        let sk = arm();
        let fig = Figure::of(&sk);
        // Shoulder turned 90° about Z: the hand's +X offset points to +Y.
        let mut v = vec![0.0; 9];
        v[3] = 90.0;
        let pose = sk.pose(&v);
        let mut p = Vec::new();
        fig.positions(&pose, &mut p);
        let mut q = Vec::new();
        quantize(&p, 10.0, &mut q);
        assert_eq!(q, vec![0, 0, 0, 0, 100, 0, 0, 150, 0]);
        assert!((fig.extent(&pose) - 15.0).abs() < 1e-9);
        // The same as the skeleton's own forward kinematics for a hierarchy in file order.
        let mut w = Vec::new();
        sk.world_positions(&pose, &mut w);
        assert!(w.iter().zip(&p).all(|(a, b)| (*a - *b).length() < 1e-9));
    }

    #[test]
    fn a_flat_vmc_skeleton_gets_the_humanoid_hierarchy_back() {
        // Bones in a sender's order (children first), every one under Root, as
        // `vmc::skeleton` builds them; positions local to the humanoid parent.
        let names: Vec<String> = [
            "Root",
            "LeftHand",
            "LeftLowerArm",
            "LeftUpperArm",
            "Chest",
            "Spine",
            "Hips",
            "LeftIndexProximal",
            "Tail",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let sk = crate::protocol::vmc::skeleton(&names);
        let fig = Figure::of(&sk);
        let parent = |n: &str| fig.parents[sk.find(n).unwrap()].map(|p| sk.joints[p].name.as_str());
        assert_eq!(parent("Hips"), Some("Root"));
        assert_eq!(parent("Spine"), Some("Hips"));
        assert_eq!(parent("Chest"), Some("Spine"));
        // No shoulder, no upper chest: the upper arm hangs from the chest.
        assert_eq!(parent("LeftUpperArm"), Some("Chest"));
        assert_eq!(parent("LeftHand"), Some("LeftLowerArm"));
        assert_eq!(parent("LeftIndexProximal"), Some("LeftHand"));
        // A bone koma does not know stays under the root.
        assert_eq!(parent("Tail"), Some("Root"));
        // Each bone 1 up from its parent: the hand is 6 up (Root→Hips→Spine→Chest→Upper→
        // Lower→Hand), though it comes first in the sender's order.
        let mut v = Vec::new();
        for _ in &names {
            v.extend_from_slice(&[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        }
        let pose = sk.pose(&v);
        let mut p = Vec::new();
        fig.positions(&pose, &mut p);
        assert!((p[sk.find("LeftHand").unwrap()].y - 7.0).abs() < 1e-9);
        assert!((p[sk.find("Hips").unwrap()].y - 2.0).abs() < 1e-9);
    }

    #[test]
    fn quantizing_rounds_and_saturates() {
        let mut out = Vec::new();
        quantize(
            &[DVec3::new(0.04, -0.06, 1e12), DVec3::new(-1e12, 0.5, -0.5)],
            10.0,
            &mut out,
        );
        assert_eq!(out, vec![0, -1, i32::MAX, i32::MIN, 5, -5]);
    }
}
