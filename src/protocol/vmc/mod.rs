//! The VMC protocol (Virtual Motion Capture, OSC over UDP): turning a sender's messages into
//! frames, and held poses back into VMC bundles.
//!
//! Owns: the VMC addresses koma reads and writes, [`Assembler`] (one sender's datagrams →
//! frames, through [`Assembler::datagram`]), the VMC stream's [`skeleton`]
//! and [`Encoder`] (a pose → datagrams of at most N bytes, `/VMC/Ext/T` and
//! `/VMC/Ext/OK` last, as VRM4U and others commit a frame on seeing them).
//!
//! Frame boundaries: a sender that uses `/VMC/Ext/T` or `/VMC/Ext/OK` (the reference sender
//! splits a 55-bone frame into several ≤ 1200-byte bundles and ends with them) has its frames
//! end there; a sender that never does has each top-level bundle be a frame. Bone names are
//! not restricted to Unity's HumanBodyBones: any name is a joint of that stream. Unity
//! coordinates are kept as sent (left-handed, Y up, metres, quaternion x y z w).

use std::collections::HashMap;

use glam::{Quat, Vec3};

use crate::core::skeleton::{Joint, Skeleton, POSITION_QUAT, UNIT_QUAT_TOLERANCE};
use crate::protocol::osc::{
    be_floats, strip_wire, walk_known, KnownHead, Message, Visitor, Writer,
};

pub const ROOT_POS: &str = "/VMC/Ext/Root/Pos";
pub const BONE_POS: &str = "/VMC/Ext/Bone/Pos";
pub const TIME: &str = "/VMC/Ext/T";

/// The longest bone name taken (bytes); a longer one is malformed. Humanoid bone names are
/// under 30 bytes; with the joint limit this bounds a stream's names (256 × 128 = 32 KiB).
pub const MAX_NAME_BYTES: usize = 128;

/// Frame rates senders run at: an estimate within [`RATE_SNAP`] of one is taken as it.
pub const COMMON_RATES: [f64; 13] = [
    24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 72.0, 90.0, 100.0, 120.0, 144.0, 200.0, 240.0,
];

/// How close (relative) an estimated rate must be to a common one to be snapped to it.
pub const RATE_SNAP: f64 = 0.015;

/// A sender's frame time from its first frames: from its own `/VMC/Ext/T` times when it sends
/// them for every frame (its clock, not the network's), otherwise from the arrival times
/// (seconds on any monotonic clock) — the median of the slopes between every two frames at
/// least four apart (Theil–Sen), leaving out pairs more than 20 % off the median interval (a
/// stall between them) — then snapped to a [`COMMON_RATES`] rate within [`RATE_SNAP`], and
/// kept within 15–240 fps. One frame sent or received a few ms late (the first one, say,
/// behind a sender's start-up) moves only the pairs it is in, a minority, so not the
/// estimate; the mean over the span moved with either end.
pub fn estimate_frame_time(arrivals_s: &[f64], sender_s: &[Option<f32>]) -> f64 {
    let median = |mut d: Vec<f64>| -> Option<f64> {
        d.sort_by(f64::total_cmp);
        d.get(d.len() / 2).copied()
    };
    let robust = |t: &[f64]| -> Option<f64> {
        let m = median(
            t.windows(2)
                .map(|w| w[1] - w[0])
                .filter(|d| *d > 0.0)
                .collect(),
        )?;
        let n = t.len();
        let min_apart = 4.min(n - 1);
        let mut slopes = Vec::new();
        for i in 0..n {
            for j in i + min_apart..n {
                let s = (t[j] - t[i]) / (j - i) as f64;
                if (s - m).abs() <= 0.2 * m {
                    slopes.push(s);
                }
            }
        }
        median(slopes).or(Some(m))
    };
    let sender: Option<Vec<f64>> = sender_s.iter().map(|t| t.map(f64::from)).collect();
    let sender_ok = sender
        .as_ref()
        .filter(|t| t.len() >= 2 && t.windows(2).all(|w| w[1] > w[0]));
    let ft = sender_ok
        .and_then(|t| robust(t))
        .or_else(|| robust(arrivals_s))
        .unwrap_or(1.0 / 60.0);
    let fps = 1.0 / ft;
    let fps = COMMON_RATES
        .iter()
        .copied()
        .find(|r| ((fps - r) / r).abs() <= RATE_SNAP)
        .unwrap_or(fps);
    (1.0 / fps).clamp(1.0 / 240.0, 1.0 / 15.0)
}
pub const OK: &str = "/VMC/Ext/OK";

/// What one message meant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handled {
    /// A bone or root transform, stored.
    Transform,
    /// A frame terminator (`/VMC/Ext/T`, `/VMC/Ext/OK`) or a bundle end.
    Boundary,
    /// Another VMC message: pass it through.
    Other,
    /// Right address, wrong arguments: ignored and counted.
    Malformed,
    /// The joint limit refused a new bone name.
    TooManyJoints,
    /// Not VMC at all.
    Unknown,
}

/// One sender's frame in the making. Joint 0 is the root (`/VMC/Ext/Root/Pos`).
#[derive(Debug, Clone)]
pub struct Assembler {
    index: HashMap<String, usize>,
    pub names: Vec<String>,
    pub pos: Vec<Vec3>,
    pub rot: Vec<Quat>,
    /// Joints seen since the last frame end.
    touched: usize,
    mode: Mode,
    /// A bundle closed while the mode was unknown: it ends the frame if the next message
    /// starts a new one (a root transform).
    pending_end: bool,
    confirmed_bundle_frames: u32,
    max_joints: usize,
    /// The joint expected next: senders send their bones in the same order every frame, so
    /// one string compare usually replaces the hash lookup.
    next_guess: usize,
    /// The sender's own time (`/VMC/Ext/T`, seconds) of the frame that ended last, if it
    /// sends one.
    pub sender_time: Option<f32>,
    /// Every joint's name as an OSC string on the wire, back to back (`names[i]` is
    /// `wire[wire_at[i]..wire_at[i + 1]]`), so the expected next bone is recognised by one
    /// compare of the message's bytes, in one contiguous run for the whole frame.
    wire: Vec<u8>,
    wire_at: Vec<u32>,
    /// Bone transforms taken by [`Assembler::expected_bone`] (the tests check the fast path
    /// ran, not only that it agrees).
    #[cfg(test)]
    fast_taken: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Not yet known whether frames end with bundles or with terminators.
    Unknown,
    /// Every top-level bundle is a frame.
    Bundles,
    /// Frames end with `/VMC/Ext/T` or `/VMC/Ext/OK`.
    Terminators,
}

impl Assembler {
    pub fn new(max_joints: usize) -> Assembler {
        Assembler {
            index: HashMap::new(),
            names: vec!["Root".to_string()],
            pos: vec![Vec3::ZERO],
            rot: vec![Quat::IDENTITY],
            touched: 0,
            mode: Mode::Unknown,
            pending_end: false,
            confirmed_bundle_frames: 0,
            max_joints: max_joints.max(1),
            next_guess: 1,
            sender_time: None,
            wire: b"Root\0\0\0\0".to_vec(),
            wire_at: vec![0, 8],
            #[cfg(test)]
            fast_taken: 0,
        }
    }

    /// A bone's position and rotation as received. A quaternion that is unit to f32
    /// precision (as senders send them) is kept bit for bit, so a key drawing sent on shows
    /// exactly the received values; only one visibly off unit is normalised. (Dividing every
    /// quaternion by its f32 length moved about a quarter of the components by one ULP.)
    ///
    /// The checks are folded without short cuts, so they compile to a few compares of
    /// every value at once instead of a branch each (it was ~75 instructions a bone).
    #[inline(always)]
    fn transform(f: [f32; 7]) -> Option<(Vec3, Quat)> {
        let finite = f.iter().fold(true, |ok, v| ok & v.is_finite());
        let near = f[..3].iter().fold(true, |ok, v| ok & (v.abs() <= 1e6));
        // In f64, so the test itself adds no rounding; summed in order from the first
        // component (as `Iterator::sum` from -0.0 did: the same bits).
        let [x, y, z, w] = [f[3], f[4], f[5], f[6]].map(f64::from);
        let len2 = x * x + y * y + z * z + w * w;
        if !(finite & near & (len2 > 1e-12) & len2.is_finite()) {
            return None;
        }
        let q = Quat::from_xyzw(f[3], f[4], f[5], f[6]);
        let q = if (len2 - 1.0).abs() < UNIT_QUAT_TOLERANCE {
            q
        } else {
            q / (len2.sqrt() as f32)
        };
        Some((Vec3::new(f[0], f[1], f[2]), q))
    }

    /// Handles one message of this sender; `on_frame` sees the assembled frame whenever one
    /// ends (before this message's values are stored, when this message starts the next).
    pub fn message(&mut self, m: &Message, on_frame: &mut dyn FnMut(&Assembler)) -> Handled {
        // Split by one of TRANSFORM_HEADS, the address and tags are known already.
        let (is_root, is_bone) = match m.known {
            Some(BONE_HEAD) => (false, true),
            Some(ROOT_HEAD) => (true, false),
            _ => match m.addr {
                ROOT_POS => (true, false),
                BONE_POS => (false, true),
                _ => (false, false),
            },
        };
        match m.addr {
            _ if is_root || is_bone => {
                if m.known.is_none() && !m.tags.starts_with("sfffffff") {
                    return Handled::Malformed;
                }
                // The bone expected next (senders keep their order), by one compare of its
                // wire bytes; else read the name.
                let guess = is_bone
                    .then(|| self.wire_name(self.next_guess))
                    .flatten()
                    .and_then(|w| m.floats_after::<7>(w));
                let (name, f) = match guess {
                    Some(f) => (None, f),
                    None => match m.str_and_floats::<7>() {
                        Some((name, f)) => (Some(name), f),
                        None => return Handled::Malformed,
                    },
                };
                let Some((p, q)) = Self::transform(f) else {
                    return Handled::Malformed;
                };
                if self.pending_end {
                    self.pending_end = false;
                    if is_root {
                        // The previous bundle was a whole frame.
                        self.confirmed_bundle_frames += 1;
                        if self.confirmed_bundle_frames >= 2 {
                            self.mode = Mode::Bundles;
                        }
                        self.end(on_frame);
                    }
                }
                let i = if is_root {
                    0
                } else if let Some(name) = name {
                    // Not the expected next bone by its bytes: by name (every bone's is in
                    // `index`), or a new bone.
                    match self.index.get(name) {
                        Some(&i) => i,
                        None => {
                            if self.names.len() >= self.max_joints {
                                return Handled::TooManyJoints;
                            }
                            // Memory is bounded by the limits: joints × this.
                            if name.len() > MAX_NAME_BYTES {
                                return Handled::Malformed;
                            }
                            let i = self.names.len();
                            self.index.insert(name.to_string(), i);
                            self.names.push(name.to_string());
                            Writer::new(&mut self.wire).str(name);
                            self.wire_at.push(self.wire.len() as u32);
                            self.pos.push(Vec3::ZERO);
                            self.rot.push(Quat::IDENTITY);
                            i
                        }
                    }
                } else {
                    self.next_guess
                };
                self.store(i, p, q);
                Handled::Transform
            }
            TIME | OK => {
                if m.addr == TIME {
                    if let Some(Some(crate::protocol::osc::Arg::Float(t))) = m.args().next() {
                        self.sender_time = Some(t).filter(|t| t.is_finite());
                    }
                }
                self.mode = Mode::Terminators;
                self.pending_end = false;
                self.end(on_frame);
                Handled::Boundary
            }
            a if a.starts_with("/VMC/") => Handled::Other,
            _ => Handled::Unknown,
        }
    }

    /// The bone expected next, in the one form senders send it, read straight from the
    /// bundle element's bytes: [`BONE_WIRE`], the expected joint's name as it is on the wire,
    /// then seven floats that make a transform. Stores it as [`Assembler::message`] would
    /// and returns `true`; anything else returns `false` with nothing changed, and the
    /// element takes the general path (the walk, [`Message`], the name lookup), which for
    /// what this takes gives the same result (a test feeds both the same datagrams).
    /// Without it, building the `Message` and branching on it was most of the ~370
    /// instructions a bone transform cost.
    #[inline]
    fn expected_bone(&mut self, e: &[u8]) -> bool {
        let Some(e) = strip_wire(e, &BONE_WIRE) else {
            return false;
        };
        let Some(name) = self.wire_name(self.next_guess) else {
            return false;
        };
        let Some(f) = strip_wire(e, name).and_then(be_floats::<7>) else {
            return false;
        };
        let Some((p, q)) = Self::transform(f) else {
            return false;
        };
        // A bone (not a root) after a bundle that closed with the mode unknown: that bundle
        // did not end a frame (as in `message`).
        self.pending_end = false;
        self.store(self.next_guess, p, q);
        #[cfg(test)]
        {
            self.fast_taken += 1;
        }
        true
    }

    /// Joint `i`'s transform received: the bone after it is expected next. (Always inlined:
    /// as a call it cost ~12 instructions a bone more.)
    #[inline(always)]
    fn store(&mut self, i: usize, p: Vec3, q: Quat) {
        self.pos[i] = p;
        self.rot[i] = q;
        self.next_guess = i + 1;
        self.touched += 1;
    }

    /// Notes what decoding the next frame touches: the names it compares and the transforms
    /// it writes (see [`crate::core::Hints`]).
    pub fn hints(&self, h: &mut crate::core::Hints) {
        h.note(&self.wire);
        h.note(&self.wire_at);
        h.note(&self.pos);
        h.note(&self.rot);
    }

    /// Joint `i`'s name as an OSC string on the wire.
    fn wire_name(&self, i: usize) -> Option<&[u8]> {
        let (a, b) = (*self.wire_at.get(i)?, *self.wire_at.get(i + 1)?);
        self.wire.get(a as usize..b as usize)
    }

    /// A top-level bundle closed.
    pub fn bundle_end(&mut self, on_frame: &mut dyn FnMut(&Assembler)) -> Handled {
        match self.mode {
            Mode::Terminators => {}
            Mode::Bundles => self.end(on_frame),
            Mode::Unknown => self.pending_end = self.touched > 0,
        }
        Handled::Boundary
    }

    /// The sender went quiet or the stream ends: a frame still pending is complete.
    pub fn flush(&mut self, on_frame: &mut dyn FnMut(&Assembler)) {
        if self.pending_end {
            self.pending_end = false;
            self.end(on_frame);
        }
    }

    fn end(&mut self, on_frame: &mut dyn FnMut(&Assembler)) {
        if self.touched > 0 {
            self.touched = 0;
            on_frame(self);
        }
    }
}

/// The bone transforms' addresses and type tags, split by one compare: [`BONE_HEAD`],
/// [`ROOT_HEAD`] (only from the walk of [`Assembler::datagram`]).
static TRANSFORM_HEADS: std::sync::LazyLock<[KnownHead; 2]> = std::sync::LazyLock::new(|| {
    [
        KnownHead::new(BONE_POS, "sfffffff"),
        KnownHead::new(ROOT_POS, "sfffffff"),
    ]
});
const BONE_HEAD: usize = 0;
const ROOT_HEAD: usize = 1;

/// A bone transform's address and type tags as they are on the wire: `/VMC/Ext/Bone/Pos`
/// and `,sfffffff`, each NUL-terminated and padded to four bytes (what
/// `TRANSFORM_HEADS[BONE_HEAD]` holds, as a constant the compiler compares in place).
const BONE_WIRE: [u8; 32] = *b"/VMC/Ext/Bone/Pos\0\0\0,sfffffff\0\0\0";

/// What [`Assembler::datagram`] saw, in datagram order.
#[derive(Debug)]
pub enum Assembled<'a, 's> {
    /// A frame ended: the assembler holds it (see [`Assembler::frame_values`]). Reported
    /// before the message that ended it.
    Frame(&'s Assembler),
    /// One message within the datagram's message limit other than a bone transform (those
    /// only go into the frame), and what it meant.
    Message {
        handled: Handled,
        message: Message<'a>,
    },
    /// A message beyond the limit: dropped unread.
    OverLimit,
    /// The OSC framing is broken here (the rest of that element is skipped).
    Malformed(&'static str),
}

impl Assembler {
    /// The one entry point for a sender's datagram: walks it (allocation-free), feeds every
    /// message and top-level bundle end to the assembler and reports, in order, each frame
    /// that ends, each message that is not a bone transform, and what was dropped or
    /// malformed. At most `max_messages`
    /// messages are read.
    pub fn datagram<'a>(
        &mut self,
        bytes: &'a [u8],
        max_messages: usize,
        on: &mut dyn for<'s> FnMut(Assembled<'a, 's>),
    ) {
        self.datagram_with::<true>(bytes, max_messages, on)
    }

    /// [`Assembler::datagram`]; `FAST` takes the expected bone in one pass
    /// ([`Assembler::expected_bone`]), without it every message takes the general path (the
    /// tests hold the two equal).
    fn datagram_with<'a, const FAST: bool>(
        &mut self,
        bytes: &'a [u8],
        max_messages: usize,
        on: &mut dyn for<'s> FnMut(Assembled<'a, 's>),
    ) {
        // A visitor of its own (not `walk_limited`'s callback): the walk is generic over
        // it, so the per-message path is one inlined call, not two dynamic ones.
        struct Feed<'x, 'a, const FAST: bool> {
            asm: &'x mut Assembler,
            on: &'x mut dyn for<'s> FnMut(Assembled<'a, 's>),
            messages: usize,
            max_messages: usize,
        }
        impl<'a, const FAST: bool> Visitor<'a> for Feed<'_, 'a, FAST> {
            #[inline]
            fn element(&mut self, e: &'a [u8]) -> bool {
                // Within the message limit only (a message over it is reported, not read).
                if FAST && self.messages < self.max_messages && self.asm.expected_bone(e) {
                    self.messages += 1;
                    true
                } else {
                    false
                }
            }
            #[inline]
            fn message(&mut self, m: Message<'a>) {
                self.messages += 1;
                if self.messages > self.max_messages {
                    (self.on)(Assembled::OverLimit);
                    return;
                }
                let on = &mut *self.on;
                let handled = self.asm.message(&m, &mut |a| on(Assembled::Frame(a)));
                if handled != Handled::Transform {
                    on(Assembled::Message {
                        handled,
                        message: m,
                    });
                }
            }
            fn bundle_end(&mut self, depth: usize) {
                if depth == 0 {
                    let on = &mut *self.on;
                    self.asm.bundle_end(&mut |a| on(Assembled::Frame(a)));
                }
            }
            fn malformed(&mut self, why: &'static str) {
                (self.on)(Assembled::Malformed(why));
            }
        }
        walk_known(
            bytes,
            &mut Feed::<FAST> {
                asm: self,
                on,
                messages: 0,
                max_messages,
            },
            &TRANSFORM_HEADS[..],
        );
    }

    /// The assembled frame as channel values of [`skeleton`]: per bone, position and
    /// quaternion as received (f32 widened, so nothing is lost and no trigonometry is spent).
    pub fn frame_values(&self, out: &mut Vec<f64>) {
        // Overwritten in place, a bone at a time: a buffer of an earlier frame (as the input
        // reuses them) already has the length, so `resize` does nothing. An `extend` per bone
        // checked the capacity each time (~5 instructions a value, callgrind).
        out.resize(
            self.pos.len().min(self.rot.len()) * POSITION_QUAT.len(),
            0.0,
        );
        for ((v, p), q) in out
            .chunks_exact_mut(POSITION_QUAT.len())
            .zip(&self.pos)
            .zip(&self.rot)
        {
            v.copy_from_slice(&[
                p.x as f64, p.y as f64, p.z as f64, q.x as f64, q.y as f64, q.z as f64, q.w as f64,
            ]);
        }
    }
}

/// A VMC stream's joints when its names are not humanoid (see [`humanoid`]): "Root" with
/// every bone as its child, each carrying its position
/// and its quaternion as received ([`POSITION_QUAT`]); recordings write the quaternions as
/// ZXY Euler angles.
pub fn skeleton(names: &[String]) -> Skeleton {
    Skeleton {
        joints: names
            .iter()
            .enumerate()
            .map(|(i, n)| Joint {
                name: n.clone(),
                parent: if i == 0 { None } else { Some(0) },
                offset: glam::DVec3::ZERO,
                channels: POSITION_QUAT.to_vec(),
                first_channel: i * POSITION_QUAT.len(),
                end_site: None,
            })
            .collect(),
    }
}

/// Unity's HumanBodyBones (all 55) with their parents when every bone is present, parents
/// before children. An avatar without a bone (UpperChest, Shoulders, Toes and fingers are
/// optional in Unity) has its children under the nearest ancestor it does have, which is
/// also the transform senders send their local positions against.
pub const HUMANOID: [(&str, Option<&str>); 55] = [
    ("Hips", None),
    ("Spine", Some("Hips")),
    ("Chest", Some("Spine")),
    ("UpperChest", Some("Chest")),
    ("Neck", Some("UpperChest")),
    ("Head", Some("Neck")),
    ("LeftEye", Some("Head")),
    ("RightEye", Some("Head")),
    ("Jaw", Some("Head")),
    ("LeftUpperLeg", Some("Hips")),
    ("LeftLowerLeg", Some("LeftUpperLeg")),
    ("LeftFoot", Some("LeftLowerLeg")),
    ("LeftToes", Some("LeftFoot")),
    ("RightUpperLeg", Some("Hips")),
    ("RightLowerLeg", Some("RightUpperLeg")),
    ("RightFoot", Some("RightLowerLeg")),
    ("RightToes", Some("RightFoot")),
    ("LeftShoulder", Some("UpperChest")),
    ("LeftUpperArm", Some("LeftShoulder")),
    ("LeftLowerArm", Some("LeftUpperArm")),
    ("LeftHand", Some("LeftLowerArm")),
    ("RightShoulder", Some("UpperChest")),
    ("RightUpperArm", Some("RightShoulder")),
    ("RightLowerArm", Some("RightUpperArm")),
    ("RightHand", Some("RightLowerArm")),
    ("LeftThumbProximal", Some("LeftHand")),
    ("LeftThumbIntermediate", Some("LeftThumbProximal")),
    ("LeftThumbDistal", Some("LeftThumbIntermediate")),
    ("LeftIndexProximal", Some("LeftHand")),
    ("LeftIndexIntermediate", Some("LeftIndexProximal")),
    ("LeftIndexDistal", Some("LeftIndexIntermediate")),
    ("LeftMiddleProximal", Some("LeftHand")),
    ("LeftMiddleIntermediate", Some("LeftMiddleProximal")),
    ("LeftMiddleDistal", Some("LeftMiddleIntermediate")),
    ("LeftRingProximal", Some("LeftHand")),
    ("LeftRingIntermediate", Some("LeftRingProximal")),
    ("LeftRingDistal", Some("LeftRingIntermediate")),
    ("LeftLittleProximal", Some("LeftHand")),
    ("LeftLittleIntermediate", Some("LeftLittleProximal")),
    ("LeftLittleDistal", Some("LeftLittleIntermediate")),
    ("RightThumbProximal", Some("RightHand")),
    ("RightThumbIntermediate", Some("RightThumbProximal")),
    ("RightThumbDistal", Some("RightThumbIntermediate")),
    ("RightIndexProximal", Some("RightHand")),
    ("RightIndexIntermediate", Some("RightIndexProximal")),
    ("RightIndexDistal", Some("RightIndexIntermediate")),
    ("RightMiddleProximal", Some("RightHand")),
    ("RightMiddleIntermediate", Some("RightMiddleProximal")),
    ("RightMiddleDistal", Some("RightMiddleIntermediate")),
    ("RightRingProximal", Some("RightHand")),
    ("RightRingIntermediate", Some("RightRingProximal")),
    ("RightRingDistal", Some("RightRingIntermediate")),
    ("RightLittleProximal", Some("RightHand")),
    ("RightLittleIntermediate", Some("RightLittleProximal")),
    ("RightLittleDistal", Some("RightLittleIntermediate")),
];

/// A humanoid VMC stream's skeleton: `names` (joint 0 the root object, then the bones in
/// the order they arrive) as a hierarchy — the root, then the HumanBodyBones present, each
/// under its nearest present ancestor (Hips under the root), depth first as BVH writes a
/// hierarchy, then any other name under the root — with the first frame's local positions (`first`, in
/// `names` order, [`POSITION_QUAT`] per joint) as offsets. Returns it with the order: joint
/// `j` of the skeleton is joint `order[j]` of `names`. `None` when the stream is not
/// humanoid (no `Hips`): it keeps the flat [`skeleton`].
pub fn humanoid(names: &[String], first: Option<&[f64]>) -> Option<(Skeleton, Vec<usize>)> {
    names
        .iter()
        .skip(1)
        .any(|n| n == "Hips")
        .then(|| hierarchy(names, first, &HUMANOID))
}

/// A hierarchy by name: (bone, parent bone) for each bone, parents first (a BVH file's
/// joints: an input's `skeleton`).
pub type NamedHierarchy = Vec<(String, Option<String>)>;

/// [`humanoid`] with another hierarchy: `table` lists bones as (name, parent name), parents
/// first (a BVH file's joints, an input's `skeleton`). The bones of `names` found in it go
/// under their nearest present ancestor, depth first; the others under the root. `None`
/// when no bone of `names` is in it.
pub fn named_hierarchy(
    names: &[String],
    first: Option<&[f64]>,
    table: &[(String, Option<String>)],
) -> Option<(Skeleton, Vec<usize>)> {
    let table: Vec<(&str, Option<&str>)> = table
        .iter()
        .map(|(n, p)| (n.as_str(), p.as_deref()))
        .collect();
    names
        .iter()
        .skip(1)
        .any(|n| table.iter().any(|t| t.0 == n))
        .then(|| hierarchy(names, first, &table))
}

fn hierarchy(
    names: &[String],
    first: Option<&[f64]>,
    table: &[(&str, Option<&str>)],
) -> (Skeleton, Vec<usize>) {
    let at = |n: &str| names.iter().skip(1).position(|x| x == n).map(|i| i + 1);
    // Each present bone's nearest present ancestor (`None`: the root).
    let up = |n: &str| table.iter().find(|b| b.0 == n).and_then(|b| b.1);
    let parent_name = |name: &str| -> Option<&str> {
        let mut p = up(name);
        // (At most the table's length: a table with a cycle ends.)
        for _ in 0..=table.len() {
            let Some(pn) = p else { break };
            if at(pn).is_some() {
                return Some(pn);
            }
            p = up(pn);
        }
        None
    };
    // Depth first from the root, children in the table's order: the order a BVH hierarchy
    // is written and read in, so a recording's joints are the stream's joints.
    fn visit<'a>(
        parent: Option<&'a str>,
        present: &[(&'a str, Option<&'a str>, usize)],
        order: &mut Vec<usize>,
    ) {
        for &(bone, p, old) in present {
            if p == parent && !order.contains(&old) {
                order.push(old);
                visit(Some(bone), present, order);
            }
        }
    }
    let present: Vec<(&str, Option<&str>, usize)> = table
        .iter()
        .filter_map(|&(bone, _)| at(bone).map(|i| (bone, parent_name(bone), i)))
        .collect();
    let mut order = vec![0];
    visit(None, &present, &mut order);
    let others: Vec<usize> = (1..names.len()).filter(|i| !order.contains(i)).collect();
    order.extend(others);
    let new_index = |old: usize| order.iter().position(|&o| o == old);
    let parent_of = |name: &str| -> usize {
        parent_name(name)
            .and_then(at)
            .and_then(new_index)
            .unwrap_or(0)
    };
    let w = POSITION_QUAT.len();
    let joints = order
        .iter()
        .enumerate()
        .map(|(j, &old)| {
            let offset = first
                .and_then(|v| v.get(old * w..old * w + 3))
                .map_or(glam::DVec3::ZERO, |p| glam::DVec3::new(p[0], p[1], p[2]));
            Joint {
                name: names[old].clone(),
                parent: (j > 0).then(|| parent_of(&names[old])),
                offset,
                channels: POSITION_QUAT.to_vec(),
                first_channel: j * w,
                end_site: None,
            }
        })
        .collect();
    (Skeleton { joints }, order)
}

/// A frame's values in `names` order put into a [`humanoid`] skeleton's order.
pub fn reorder(values: &[f64], order: &[usize], out: &mut Vec<f64>) {
    let w = POSITION_QUAT.len();
    out.clear();
    for &old in order {
        out.extend_from_slice(&values[old * w..old * w + w]);
    }
}

fn write_transform(w: &mut Writer, addr: &str, name: &str, p: Vec3, q: Quat) {
    w.str(addr);
    w.str(",sfffffff");
    w.str(name);
    for v in [p.x, p.y, p.z, q.x, q.y, q.z, q.w] {
        w.f32(v);
    }
}

/// Encodes poses as VMC, reusing its buffers (nothing is allocated per frame).
#[derive(Debug, Default)]
pub struct Encoder {
    scratch: Vec<u8>,
    msg: Vec<u8>,
}

impl Encoder {
    /// Encodes a pose into datagrams, calling `send` for each: `/VMC/Ext/Root/Pos`, one
    /// `/VMC/Ext/Bone/Pos` per bone (joint 0 is the root), then `/VMC/Ext/T` (seconds) and
    /// `/VMC/Ext/OK 1`. With `bundle_bytes` > 0 the messages are packed into bundles of at
    /// most that many bytes; with 0 each message is its own datagram.
    pub fn encode(
        &mut self,
        names: &[String],
        pos: &[Vec3],
        rot: &[Quat],
        time_s: f32,
        bundle_bytes: usize,
        send: &mut dyn FnMut(&[u8]),
    ) {
        self.encode_named(
            names.len(),
            &|i| &names[i],
            pos,
            rot,
            time_s,
            bundle_bytes,
            send,
        )
    }

    /// [`Encoder::encode`] with the `names` joints' names read through `name` (a skeleton's
    /// joints, without copying them out first).
    #[allow(clippy::too_many_arguments)]
    pub fn encode_named<'n>(
        &mut self,
        names: usize,
        name: &dyn Fn(usize) -> &'n str,
        pos: &[Vec3],
        rot: &[Quat],
        time_s: f32,
        bundle_bytes: usize,
        send: &mut dyn FnMut(&[u8]),
    ) {
        let (scratch, msg) = (&mut self.scratch, &mut self.msg);
        scratch.clear();
        let mut count = 0usize;
        let n = names.min(pos.len()).min(rot.len());
        for i in 0..n + 2 {
            msg.clear();
            {
                let mut w = Writer::new(msg);
                if i == 0 {
                    write_transform(&mut w, ROOT_POS, name(0), pos[0], rot[0]);
                } else if i < n {
                    write_transform(&mut w, BONE_POS, name(i), pos[i], rot[i]);
                } else if i == n {
                    w.str(TIME);
                    w.str(",f");
                    w.f32(time_s);
                } else {
                    w.str(OK);
                    w.str(",i");
                    w.i32(1);
                }
            }
            if bundle_bytes == 0 {
                send(msg);
                continue;
            }
            if count > 0 && scratch.len() + 4 + msg.len() > bundle_bytes {
                send(scratch);
                scratch.clear();
                count = 0;
            }
            if count == 0 {
                Writer::new(scratch).bundle_start();
            }
            let mut w = Writer::new(scratch);
            let at = w.element_start();
            w.buf.extend_from_slice(msg);
            w.element_end(at);
            count += 1;
        }
        if count > 0 {
            send(scratch);
        }
    }
}

/// Wraps raw messages (passed-through VMC traffic) into one bundle.
pub fn bundle_raw(messages: &[&[u8]], out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    w.bundle_start();
    for m in messages {
        let at = w.element_start();
        w.buf.extend_from_slice(m);
        w.element_end(at);
    }
}

#[cfg(test)]
mod tests;
