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
use crate::protocol::osc::{walk_known, KnownHead, Message, Visitor, Writer};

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
    #[inline]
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
                self.pos[i] = p;
                self.rot[i] = q;
                self.next_guess = i + 1;
                self.touched += 1;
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
        if e.first_chunk::<32>() != Some(&BONE_WIRE) {
            return false;
        }
        let Some(name) = self.wire_name(self.next_guess) else {
            return false;
        };
        let Some(raw) = e[32..]
            .strip_prefix(name)
            .and_then(|r| r.first_chunk::<28>())
        else {
            return false;
        };
        let mut f = [0f32; 7];
        for (x, b) in f.iter_mut().zip(raw.chunks_exact(4)) {
            *x = f32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        }
        let Some((p, q)) = Self::transform(f) else {
            return false;
        };
        // A bone (not a root) after a bundle that closed with the mode unknown: that bundle
        // did not end a frame (as in `message`).
        self.pending_end = false;
        let i = self.next_guess;
        self.pos[i] = p;
        self.rot[i] = q;
        self.next_guess = i + 1;
        self.touched += 1;
        #[cfg(test)]
        {
            self.fast_taken += 1;
        }
        true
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
        out.clear();
        for (p, q) in self.pos.iter().zip(&self.rot) {
            out.extend_from_slice(&[
                p.x as f64, p.y as f64, p.z as f64, q.x as f64, q.y as f64, q.z as f64, q.w as f64,
            ]);
        }
    }
}

/// A VMC stream's joints: "Root" with every bone as its child, each carrying its position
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
        let (scratch, msg) = (&mut self.scratch, &mut self.msg);
        scratch.clear();
        let mut count = 0usize;
        let n = names.len().min(pos.len()).min(rot.len());
        for i in 0..n + 2 {
            msg.clear();
            {
                let mut w = Writer::new(msg);
                if i == 0 {
                    write_transform(&mut w, ROOT_POS, &names[0], pos[0], rot[0]);
                } else if i < n {
                    write_transform(&mut w, BONE_POS, &names[i], pos[i], rot[i]);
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
mod tests {
    use super::*;

    #[test]
    fn a_bone_name_beyond_the_limit_is_malformed() {
        let mut a = Assembler::new(256);
        let long = "B".repeat(MAX_NAME_BYTES + 1);
        let mut buf = Vec::new();
        let msg = |name: &str, buf: &mut Vec<u8>| {
            buf.clear();
            crate::protocol::osc::encode_rosc(
                &rosc::OscPacket::Message(rosc::OscMessage {
                    addr: BONE_POS.into(),
                    args: std::iter::once(rosc::OscType::String(name.into()))
                        .chain([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0].map(rosc::OscType::Float))
                        .collect(),
                }),
                buf,
            );
        };
        msg(&long, &mut buf);
        let m = crate::protocol::osc::parse_message(&buf).unwrap();
        assert_eq!(a.message(&m, &mut |_| {}), Handled::Malformed);
        msg("Hips", &mut buf);
        let m = crate::protocol::osc::parse_message(&buf).unwrap();
        assert_eq!(a.message(&m, &mut |_| {}), Handled::Transform);
        assert_eq!(a.names.len(), 2);
    }

    /// Issue 13, item 7: a sender's unit quaternions (rounded to f32 from f64, as any
    /// sender's are) are kept bit for bit, positions too; one visibly off unit is normalised.
    #[test]
    fn received_transforms_are_kept_bit_for_bit() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let (mut kept, mut would_move) = (0, 0);
        for _ in 0..2000 {
            let q = glam::DQuat::from_xyzw(next(), next(), next(), next()).normalize();
            let f = [
                next() as f32,
                next() as f32 * 2.0,
                next() as f32,
                q.x as f32,
                q.y as f32,
                q.z as f32,
                q.w as f32,
            ];
            let (p, r) = Assembler::transform(f).unwrap();
            let got = [p.x, p.y, p.z, r.x, r.y, r.z, r.w];
            assert_eq!(got.map(f32::to_bits), f.map(f32::to_bits), "{f:?}");
            kept += 1;
            // What the division by the f32 length did to the same values.
            let old = Quat::from_xyzw(f[3], f[4], f[5], f[6]);
            let old = old / old.length();
            would_move += (old.to_array() != [f[3], f[4], f[5], f[6]]) as usize;
        }
        assert_eq!(kept, 2000);
        assert!(
            would_move > 200,
            "the sample exercises the old loss: {would_move}"
        );
        // Far from unit (a sloppy sender): normalised.
        let (_, r) = Assembler::transform([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]).unwrap();
        assert_eq!(r, Quat::IDENTITY);
        assert!(Assembler::transform([0.0; 7]).is_none());
    }

    /// Arrivals jittered by up to ±2 ms (and one 6 ms late) at 30, 100 and 120 fps read as
    /// those rates exactly; the sender's own times win over arrivals; a stall is not a rate.
    #[test]
    fn frame_rate_from_jittered_arrivals_and_sender_times() {
        let mut seed = 0x1234_5678_9abc_def0u64;
        let mut jitter = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.004
        };
        for fps in [30.0, 100.0, 120.0] {
            let mut t: Vec<f64> = (0..24).map(|k| k as f64 / fps + jitter()).collect();
            t[10] += 0.006;
            let ft = estimate_frame_time(&t, &[None; 24]);
            assert_eq!(ft, 1.0 / fps, "{fps}");
        }
        // The first frame 3 ms late (behind the sender's start-up) and another 5 ms late, at
        // 120 fps: the mean over the span read 121.8 fps, outside the snap.
        for fps in [30.0, 100.0, 120.0] {
            let mut t: Vec<f64> = (0..24).map(|k| k as f64 / fps + jitter() / 4.0).collect();
            t[0] += 0.003;
            t[15] += 0.005;
            assert_eq!(
                estimate_frame_time(&t, &[None; 24]),
                1.0 / fps,
                "{fps}, first late"
            );
        }
        // Sender times at 100 fps while the network bunched the arrivals.
        let arrivals: Vec<f64> = (0..24).map(|k| (k / 4) as f64 * 0.04).collect();
        let sender: Vec<Option<f32>> = (0..24).map(|k| Some(3600.0 + k as f32 * 0.01)).collect();
        assert_eq!(estimate_frame_time(&arrivals, &sender), 0.01);
        // A 300 ms stall in the middle of 100 fps arrivals.
        let t: Vec<f64> = (0..24)
            .map(|k| k as f64 * 0.01 + if k > 12 { 0.3 } else { 0.0 })
            .collect();
        assert_eq!(estimate_frame_time(&t, &[None; 24]), 0.01);
        // An odd rate stays as measured.
        let t: Vec<f64> = (0..24).map(|k| k as f64 / 83.0).collect();
        assert!((1.0 / estimate_frame_time(&t, &[None; 24]) - 83.0).abs() < 1e-6);
    }

    /// Issue 16: [`Assembler::transform`] without short cuts decides and returns what the
    /// first version did, bit for bit, on random, special and boundary values.
    #[test]
    fn the_transform_check_is_unchanged() {
        fn reference(f: [f32; 7]) -> Option<(Vec3, Quat)> {
            if !f.iter().all(|v| v.is_finite()) {
                return None;
            }
            let q = Quat::from_xyzw(f[3], f[4], f[5], f[6]);
            let len2: f64 = f[3..].iter().map(|&v| v as f64 * v as f64).sum();
            if !(len2 > 1e-12 && len2.is_finite()) || f[..3].iter().any(|v| v.abs() > 1e6) {
                return None;
            }
            let q = if (len2 - 1.0).abs() < UNIT_QUAT_TOLERANCE {
                q
            } else {
                q / (len2.sqrt() as f32)
            };
            Some((Vec3::new(f[0], f[1], f[2]), q))
        }
        let bits = |r: Option<(Vec3, Quat)>| {
            r.map(|(p, q)| {
                (
                    p.to_array().map(f32::to_bits),
                    q.to_array().map(f32::to_bits),
                )
            })
        };
        let special = [
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            1e-7,
            1e6,
            -1e6,
            1.000_001e6,
            f32::MAX,
            f32::MIN_POSITIVE,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            std::f32::consts::FRAC_1_SQRT_2,
        ];
        let mut seed = 0x853c_49e6_748f_ea9bu64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let (mut some, mut none) = (0, 0);
        for _ in 0..200_000 {
            let mut f = [0f32; 7];
            for v in &mut f {
                let r = next();
                *v = match r % 4 {
                    0 => special[(r >> 8) as usize % special.len()],
                    1 => f32::from_bits((r >> 16) as u32),
                    _ => ((r >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) as f32,
                };
            }
            if next() % 2 == 0 {
                // A unit quaternion as a sender sends one, or just off unit.
                let q = Quat::from_xyzw(f[3], f[4], f[5], f[6]).normalize();
                let off = 1.0 + [0.0, 1e-7, 5e-7, 2e-6][(next() % 4) as usize];
                f[3..].copy_from_slice(&(q * off).to_array());
            }
            let got = bits(Assembler::transform(f));
            assert_eq!(got, bits(reference(f)), "{f:?}");
            if got.is_some() {
                some += 1
            } else {
                none += 1
            }
        }
        assert!(some > 50_000 && none > 50_000, "{some} {none}");
    }

    /// Issue 16: the expected bone read in one pass ([`Assembler::expected_bone`]) takes
    /// exactly what the general path would. Two assemblers, one with it and one without, are
    /// fed the same random datagrams — bones in order, reordered, new, over the joint limit,
    /// with a NaN, an infinity, a zero or an off-unit quaternion, a position out of range,
    /// truncated, an extra float, a wrong tag; roots, `/VMC/Ext/T` and `OK`, other VMC and
    /// foreign messages, garbage, nested bundles, single messages, message limits — and
    /// must report the same frames (bit for bit), the same messages in the same order and
    /// end in the same state.
    #[test]
    fn the_expected_bone_fast_path_is_the_general_path() {
        use rosc::{OscBundle, OscMessage, OscPacket, OscTime, OscType};
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move |n: usize| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % n.max(1) as u64) as usize
        };
        // Names of every padding length (1 to 8 bytes and longer).
        let names: Vec<String> = (0..14)
            .map(|i| match i % 7 {
                0 => format!("B{i}"),
                1 => format!("Bo{i}"),
                2 => format!("Bon{i}"),
                3 => format!("LeftHand{i}"),
                4 => format!("RightUpperLegTwist{i}"),
                5 => format!("{i}"),
                _ => format!("Bone{i:02}"),
            })
            .collect();
        let transform = |addr: &str, name: &str, f: Vec<f32>| {
            OscPacket::Message(OscMessage {
                addr: addr.into(),
                args: std::iter::once(OscType::String(name.into()))
                    .chain(f.into_iter().map(OscType::Float))
                    .collect(),
            })
        };
        let unit = |k: usize| {
            let q = Quat::from_rotation_y(k as f32 * 0.37).normalize();
            vec![0.1 * k as f32, 1.0, -0.5, q.x, q.y, q.z, q.w]
        };
        // Names, then every position and rotation bit for bit, then the sender's time.
        fn frame(a: &Assembler) -> String {
            let pos: Vec<_> = a
                .pos
                .iter()
                .map(|p| p.to_array().map(f32::to_bits))
                .collect();
            let rot: Vec<_> = a
                .rot
                .iter()
                .map(|q| q.to_array().map(f32::to_bits))
                .collect();
            let t = a.sender_time.map(f32::to_bits);
            format!("{:?} {pos:?} {rot:?} {t:?}", a.names)
        }
        let events = |asm: &mut Assembler, d: &[u8], max: usize, fast: bool| {
            let mut out: Vec<String> = Vec::new();
            let mut on = |e: Assembled| {
                out.push(match e {
                    Assembled::Frame(a) => format!("frame {}", frame(a)),
                    Assembled::Message { handled, message } => {
                        format!("{handled:?} {:?}", message.raw)
                    }
                    Assembled::OverLimit => "over".into(),
                    Assembled::Malformed(why) => why.into(),
                })
            };
            if fast {
                asm.datagram_with::<true>(d, max, &mut on);
            } else {
                asm.datagram_with::<false>(d, max, &mut on);
            }
            out
        };
        let state = |a: &Assembler| {
            format!(
                "{} {} {} {:?} {} {} {:?} {:?}",
                frame(a),
                a.touched,
                a.next_guess,
                a.mode,
                a.pending_end,
                a.confirmed_bundle_frames,
                a.wire,
                a.wire_at
            )
        };
        let (mut taken, mut frames, mut compared) = (0, 0, 0);
        for _ in 0..300 {
            let mut fast = Assembler::new([4, 8, 64][rnd(3)]);
            let mut general = fast.clone();
            let sender: Vec<String> = names[..3 + rnd(11)].to_vec();
            let terminators = rnd(2) == 0;
            let max = [usize::MAX, usize::MAX, 3, 12, 40][rnd(5)];
            // The tail of a frame held back to the next frame's first datagram (a sender
            // whose datagrams straddle frames).
            let mut carry: Vec<OscPacket> = Vec::new();
            for frame in 0..1 + rnd(8) {
                let mut elems = std::mem::take(&mut carry);
                elems.push(transform(ROOT_POS, "root", unit(frame)));
                for (k, name) in sender.iter().enumerate() {
                    let mut f = unit(k + frame);
                    let mut name = name.clone();
                    let mut addr = BONE_POS;
                    match rnd(40) {
                        0 => f[3 + rnd(4)] = f32::NAN,
                        1 => f[rnd(7)] = f32::INFINITY,
                        2 => f[3..].fill(0.0),
                        3 => f[6] *= 1.5,
                        4 => f[rnd(3)] = 2e6,
                        5 => {
                            f.pop();
                        }
                        6 => f.push(0.25),
                        7 => name = format!("New{}", rnd(5)),
                        8 => name = sender[rnd(sender.len())].clone(),
                        9 => addr = "/VMC/Ext/Bone/Pos2",
                        10 => {
                            elems.push(OscPacket::Message(OscMessage {
                                addr: BONE_POS.into(),
                                args: vec![OscType::String(name.clone()), OscType::Int(3)],
                            }));
                            continue;
                        }
                        11 => elems.push(OscPacket::Message(OscMessage {
                            addr: "/VMC/Ext/Blend/Val".into(),
                            args: vec![OscType::String("A".into()), OscType::Float(0.5)],
                        })),
                        12 => elems.push(OscPacket::Message(OscMessage {
                            addr: "/elsewhere".into(),
                            args: vec![],
                        })),
                        _ => {}
                    }
                    elems.push(transform(addr, &name, f));
                }
                if terminators {
                    elems.push(OscPacket::Message(OscMessage {
                        addr: TIME.into(),
                        args: vec![OscType::Float(frame as f32 * 0.01)],
                    }));
                    elems.push(OscPacket::Message(OscMessage {
                        addr: OK.into(),
                        args: vec![OscType::Int(1)],
                    }));
                }
                if rnd(5) == 0 {
                    carry = elems.split_off(rnd(elems.len()));
                }
                // Whole, split in two, nested, or one message a datagram.
                let bundle = |content: Vec<OscPacket>| {
                    OscPacket::Bundle(OscBundle {
                        timetag: OscTime::from((0, 1)),
                        content,
                    })
                };
                let packets: Vec<OscPacket> = match rnd(4) {
                    0 => vec![bundle(elems)],
                    1 => {
                        let at = rnd(elems.len());
                        let rest = elems.split_off(at);
                        vec![bundle(elems), bundle(rest)]
                    }
                    2 => {
                        let at = rnd(elems.len());
                        let inner = elems.split_off(at);
                        elems.push(bundle(inner));
                        vec![bundle(elems)]
                    }
                    _ => elems,
                };
                for p in &packets {
                    let mut d = Vec::new();
                    crate::protocol::osc::encode_rosc(p, &mut d);
                    if rnd(30) == 0 {
                        // A cut datagram (the walk reports the broken element).
                        d.truncate(d.len() - 1 - rnd(d.len() / 2));
                    }
                    let a = events(&mut fast, &d, max, true);
                    let b = events(&mut general, &d, max, false);
                    assert_eq!(a, b);
                    assert_eq!(state(&fast), state(&general));
                    frames += a.iter().filter(|e| e.starts_with("frame")).count();
                    compared += 1;
                }
            }
            let (mut a, mut b) = (0, 0);
            fast.flush(&mut |_| a += 1);
            general.flush(&mut |_| b += 1);
            assert_eq!((a, state(&fast)), (b, state(&general)));
            taken += fast.fast_taken;
            assert_eq!(general.fast_taken, 0);
        }
        // The fast path ran, and frames were compared.
        assert!(
            taken > 1000 && frames > 500 && compared > 1000,
            "{taken} {frames} {compared}"
        );
        // A sender's frames as koma's encoder (and the reference sender) write them: from the
        // second frame on, every bone takes the fast path.
        let (names, pos, rot) = pose(56);
        let mut asm = Assembler::new(256);
        for (k, limit) in [65000, 65000, 1200].into_iter().enumerate() {
            Encoder::default().encode(&names, &pos, &rot, 1.5, limit, &mut |d| {
                feed(&mut asm, d);
            });
            assert_eq!(asm.fast_taken, 55 * k, "frame {k}");
        }
    }

    /// Feeds one datagram; returns (frames ended, malformed elements).
    fn feed(asm: &mut Assembler, d: &[u8]) -> (usize, usize) {
        let (mut frames, mut malformed) = (0, 0);
        asm.datagram(d, usize::MAX, &mut |e| match e {
            Assembled::Frame(_) => frames += 1,
            Assembled::Malformed(_) => malformed += 1,
            _ => {}
        });
        (frames, malformed)
    }

    fn pose(n: usize) -> (Vec<String>, Vec<Vec3>, Vec<Quat>) {
        let names = (0..n)
            .map(|i| {
                if i == 0 {
                    "Root".to_string()
                } else {
                    format!("Bone{i}")
                }
            })
            .collect();
        let pos = (0..n).map(|i| Vec3::new(i as f32, 0.5, -1.0)).collect();
        let rot = (0..n)
            .map(|i| Quat::from_rotation_y(i as f32 * 0.01))
            .collect();
        (names, pos, rot)
    }

    #[test]
    fn a_55_bone_frame_arrives_whole_bundled_or_split() {
        let (names, pos, rot) = pose(56);
        for limit in [0usize, 1200, 65000] {
            let mut dgrams: Vec<Vec<u8>> = Vec::new();
            Encoder::default().encode(&names, &pos, &rot, 1.5, limit, &mut |d| {
                dgrams.push(d.to_vec())
            });
            if limit == 1200 {
                assert!(dgrams.len() > 3 && dgrams.iter().all(|d| d.len() <= 1200));
            }
            if limit == 65000 {
                assert_eq!(dgrams.len(), 1);
                assert!(dgrams[0].len() > 4000, "{}", dgrams[0].len());
            }
            let mut asm = Assembler::new(256);
            let mut f = (0, 0);
            // Three frames in a row, so a sender without terminators is learnt too.
            for _ in 0..3 {
                for d in &dgrams {
                    let (a, b) = feed(&mut asm, d);
                    f = (f.0 + a, f.1 + b);
                }
            }
            asm.flush(&mut |_| f.0 += 1);
            assert_eq!(
                f,
                (3, 0),
                "limit {limit}: three whole frames, nothing malformed"
            );
            assert_eq!(asm.names.len(), 56);
            assert_eq!(asm.names[55], "Bone55");
            assert!((asm.pos[3] - pos[3]).length() < 1e-6);
            assert!(asm.rot[10].abs_diff_eq(rot[10], 1e-6));
        }
    }

    /// Bones keep their joint slots whatever order a sender sends them in (the next-bone
    /// guess must fall back to the name index), and a truncated transform is malformed.
    #[test]
    fn bone_order_may_change_between_frames() {
        let (names, pos, rot) = pose(12);
        let mut asm = Assembler::new(64);
        let mut got = Vec::new();
        let orders: [Vec<usize>; 3] = [
            (0..12).collect(),
            std::iter::once(0).chain((1..12).rev()).collect(),
            vec![0, 5, 1, 11, 2, 3, 10, 4, 6, 9, 7, 8],
        ];
        for order in &orders {
            let pick = |v: &[Vec3]| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let n: Vec<String> = order.iter().map(|&i| names[i].clone()).collect();
            let r: Vec<Quat> = order.iter().map(|&i| rot[i]).collect();
            let mut dg = Vec::new();
            Encoder::default().encode(&n, &pick(&pos), &r, 0.0, 65000, &mut |d| dg = d.to_vec());
            assert_eq!(
                feed(&mut asm, &dg),
                (1, 0),
                "one whole frame (it ends at /VMC/Ext/T)"
            );
            got.push((asm.names.clone(), asm.pos.clone(), asm.rot.clone()));
        }
        assert_eq!(got.len(), 3);
        for (n, p, r) in &got {
            assert_eq!(n, &names);
            assert_eq!(p, &pos);
            for (a, b) in r.iter().zip(&rot) {
                assert!(a.abs_diff_eq(*b, 1e-6));
            }
        }
        let mut dg = Vec::new();
        Encoder::default().encode(&names[..2], &pos[..2], &rot[..2], 0.0, 0, &mut |d| {
            dg.push(d.to_vec())
        });
        let bone = dg
            .iter()
            .find(|d| d.starts_with(BONE_POS.as_bytes()))
            .unwrap();
        let m = crate::protocol::osc::parse_message(&bone[..bone.len() - 4]).unwrap();
        assert_eq!(asm.message(&m, &mut |_| {}), Handled::Malformed);
    }

    #[test]
    fn decodes_what_rosc_encodes_and_rejects_wrong_types() {
        use rosc::{OscMessage, OscPacket, OscType};
        let good = OscPacket::Message(OscMessage {
            addr: BONE_POS.into(),
            args: std::iter::once(OscType::String("Head".into()))
                .chain((0..7).map(|i| OscType::Float(if i == 6 { 1.0 } else { 0.0 })))
                .collect(),
        });
        let bad = OscPacket::Message(OscMessage {
            addr: BONE_POS.into(),
            args: vec![OscType::String("Head".into()), OscType::Int(3)],
        });
        let mut asm = Assembler::new(8);
        for (p, want) in [(good, Handled::Transform), (bad, Handled::Malformed)] {
            let bytes = rosc::encoder::encode(&p).unwrap();
            let m = crate::protocol::osc::parse_message(&bytes).unwrap();
            assert_eq!(asm.message(&m, &mut |_| {}), want);
        }
    }
}
