//! koma's own OSC addresses: a lossless stream of any skeleton (for non-humanoid rigs and BVH
//! replay), end-of-stream, and the event messages koma sends.
//!
//! Owns: encoding and decoding of
//! - `/koma/skeleton s:stream d:frame_time s:hierarchy` — the BVH `HIERARCHY` section as text
//!   (joint names, parents, offsets, channel layout); senders repeat it about once a second so
//!   a receiver that starts late can join;
//! - `/koma/frame s:stream i:seq d:source_time b:values` — one frame's channel values in the
//!   skeleton's layout, as little-endian f64 (lossless);
//! - `/koma/end s:stream` — the stream is over (recordings are closed, pipelines flushed);
//! - `/koma/drawing s:stream s:part s:kind i:grid_frame d:source_time`,
//!   `/koma/key s:stream s:part s:joint d:source_time` and
//!   `/koma/stream/end s:stream s:reason` — events koma sends (encoded only).

use crate::bvh;
use crate::core::skeleton::Skeleton;
use crate::core::timing::DrawingKind;
use crate::protocol::osc::{walk_limited, Arg, Element, Message, Writer};

pub const SKELETON: &str = "/koma/skeleton";
pub const FRAME: &str = "/koma/frame";
pub const END: &str = "/koma/end";
pub const DRAWING: &str = "/koma/drawing";
pub const KEY: &str = "/koma/key";
pub const STREAM_END: &str = "/koma/stream/end";

/// A decoded koma message.
#[derive(Debug, Clone, PartialEq)]
pub enum KomaMsg<'a> {
    Skeleton {
        stream: &'a str,
        frame_time: f64,
        hierarchy: &'a str,
    },
    Frame {
        stream: &'a str,
        seq: i32,
        source_time: f64,
        values: &'a [u8],
    },
    End {
        stream: &'a str,
    },
}

/// Why a message was not a koma message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum KomaMsgError {
    #[error("not a koma address")]
    UnknownAddress,
    #[error("a koma address with the wrong argument types")]
    WrongTypes,
}

pub fn decode<'a>(m: &Message<'a>) -> Result<KomaMsg<'a>, KomaMsgError> {
    let mut it = m.args();
    let mut next = || it.next().flatten();
    match m.addr {
        SKELETON if m.tags == "sds" => match (next(), next(), next()) {
            (Some(Arg::Str(stream)), Some(Arg::Double(frame_time)), Some(Arg::Str(hierarchy))) => {
                Ok(KomaMsg::Skeleton {
                    stream,
                    frame_time,
                    hierarchy,
                })
            }
            _ => Err(KomaMsgError::WrongTypes),
        },
        FRAME if m.tags == "sidb" => match (next(), next(), next(), next()) {
            (
                Some(Arg::Str(stream)),
                Some(Arg::Int(seq)),
                Some(Arg::Double(source_time)),
                Some(Arg::Blob(values)),
            ) => Ok(KomaMsg::Frame {
                stream,
                seq,
                source_time,
                values,
            }),
            _ => Err(KomaMsgError::WrongTypes),
        },
        END if m.tags == "s" => match next() {
            Some(Arg::Str(stream)) => Ok(KomaMsg::End { stream }),
            _ => Err(KomaMsgError::WrongTypes),
        },
        SKELETON | FRAME | END => Err(KomaMsgError::WrongTypes),
        _ => Err(KomaMsgError::UnknownAddress),
    }
}

/// What [`datagram`] found, in datagram order.
#[derive(Debug)]
pub enum Decoded<'a> {
    Message(KomaMsg<'a>),
    /// A message that is not a koma message.
    Rejected(KomaMsgError),
    /// A message beyond the datagram's message limit: dropped unread.
    OverLimit,
    /// The OSC framing is broken here (the rest of that element is skipped).
    Malformed(&'static str),
}

/// Walks one datagram (allocation-free) and decodes at most `max_messages` messages.
pub fn datagram<'a>(bytes: &'a [u8], max_messages: usize, on: &mut dyn FnMut(Decoded<'a>)) {
    walk_limited(bytes, max_messages, &mut |e| match e {
        Element::Message(m) => on(match decode(&m) {
            Ok(msg) => Decoded::Message(msg),
            Err(e) => Decoded::Rejected(e),
        }),
        Element::BundleEnd(_) => {}
        Element::OverLimit => on(Decoded::OverLimit),
        Element::Malformed(why) => on(Decoded::Malformed(why)),
    });
}

/// Parses the hierarchy text of a skeleton message.
pub fn parse_hierarchy(
    text: &str,
    origin: &str,
    max_joints: usize,
) -> Result<Skeleton, bvh::BvhError> {
    let full = format!("{text}\nMOTION\nFrames: 0\nFrame Time: 1\n");
    let sk = bvh::parse_limited(&full, origin, max_joints).map(|m| m.skeleton)?;
    match sk.joints.iter().find(|j| j.name.len() > MAX_NAME_BYTES) {
        Some(j) => Err(bvh::BvhError::Syntax {
            file: origin.to_string(),
            line: 0,
            message: format!(
                "a joint name of {} bytes (at most {MAX_NAME_BYTES})",
                j.name.len()
            ),
        }),
        None => Ok(sk),
    }
}

/// Longest joint name a skeleton message may carry (bytes): the VMC bone name limit
/// ([`vmc::MAX_NAME_BYTES`](crate::protocol::vmc::MAX_NAME_BYTES)).
pub const MAX_NAME_BYTES: usize = crate::protocol::vmc::MAX_NAME_BYTES;

/// The HIERARCHY section of a skeleton, as the skeleton message carries it.
pub fn hierarchy_text(sk: &Skeleton) -> String {
    let mut v = Vec::new();
    let _ = bvh::write_header(&mut v, sk, 0, 1.0);
    let s = String::from_utf8_lossy(&v).to_string();
    s[..s.find("MOTION").unwrap_or(s.len())]
        .trim_end()
        .to_string()
}

/// Largest magnitude accepted for a channel value: positions beyond 1000 km or angles of a
/// million degrees are corrupt data, and would overflow downstream (f32 for VMC).
pub const MAX_VALUE: f64 = 1e6;

/// Reads little-endian f64 values from a frame blob into `out`; false if the length is off or
/// a value is NaN, infinite or beyond [`MAX_VALUE`].
pub fn read_values(blob: &[u8], expected: usize, out: &mut Vec<f64>) -> bool {
    out.clear();
    if blob.len() != expected * 8 {
        return false;
    }
    out.extend(
        blob.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))),
    );
    out.iter().all(|v| v.is_finite() && v.abs() <= MAX_VALUE)
}

pub fn encode_skeleton(buf: &mut Vec<u8>, stream: &str, frame_time: f64, hierarchy: &str) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(SKELETON);
    w.str(",sds");
    w.str(stream);
    w.f64(frame_time);
    w.str(hierarchy);
}

pub fn encode_frame(buf: &mut Vec<u8>, stream: &str, seq: i32, source_time: f64, values: &[f64]) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(FRAME);
    w.str(",sidb");
    w.str(stream);
    w.i32(seq);
    w.f64(source_time);
    w.i32((values.len() * 8) as i32);
    for v in values {
        w.buf.extend_from_slice(&v.to_le_bytes());
    }
}

pub fn encode_end(buf: &mut Vec<u8>, stream: &str) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(END);
    w.str(",s");
    w.str(stream);
}

/// A drawing's kind as `/koma/drawing` names it: `first`, `key`, `inbetween`, `last`.
pub fn drawing_kind(k: DrawingKind) -> &'static str {
    match k {
        DrawingKind::First => "first",
        DrawingKind::Key => "key",
        DrawingKind::Inbetween => "inbetween",
        DrawingKind::Last => "last",
    }
}

pub fn encode_drawing(
    buf: &mut Vec<u8>,
    stream: &str,
    part: &str,
    kind: DrawingKind,
    grid_frame: i32,
    source_time: f64,
) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(DRAWING);
    w.str(",sssid");
    w.str(stream);
    w.str(part);
    w.str(drawing_kind(kind));
    w.i32(grid_frame);
    w.f64(source_time);
}

pub fn encode_key(buf: &mut Vec<u8>, stream: &str, part: &str, joint: &str, source_time: f64) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(KEY);
    w.str(",sssd");
    w.str(stream);
    w.str(part);
    w.str(joint);
    w.f64(source_time);
}

pub fn encode_stream_end(buf: &mut Vec<u8>, stream: &str, reason: &str) {
    buf.clear();
    let mut w = Writer::new(buf);
    w.str(STREAM_END);
    w.str(",ss");
    w.str(stream);
    w.str(reason);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::osc::parse_message;

    /// The events koma sends, byte for byte what rosc encodes for the same messages (the
    /// events output encoded them with rosc before).
    #[test]
    fn events_match_rosc() {
        use rosc::{encoder::encode, OscMessage, OscPacket, OscType};
        let s = |x: &str| OscType::String(x.into());
        let rosc = |addr: &str, args| {
            encode(&OscPacket::Message(OscMessage {
                addr: addr.into(),
                args,
            }))
            .unwrap()
        };
        let mut buf = Vec::new();
        for (kind, name) in [
            (DrawingKind::First, "first"),
            (DrawingKind::Key, "key"),
            (DrawingKind::Inbetween, "inbetween"),
            (DrawingKind::Last, "last"),
        ] {
            encode_drawing(&mut buf, "take-1", "arms", kind, 42, 1.75);
            let want = vec![
                s("take-1"),
                s("arms"),
                s(name),
                OscType::Int(42),
                OscType::Double(1.75),
            ];
            assert_eq!(buf, rosc(DRAWING, want));
        }
        encode_key(&mut buf, "abc", "legs", "LeftFoot", 0.5);
        let want = vec![s("abc"), s("legs"), s("LeftFoot"), OscType::Double(0.5)];
        assert_eq!(buf, rosc(KEY, want));
        encode_stream_end(&mut buf, "abcd", "timeout");
        assert_eq!(buf, rosc(STREAM_END, vec![s("abcd"), s("timeout")]));
    }

    #[test]
    fn frame_round_trips_and_matches_rosc() {
        let mut buf = Vec::new();
        encode_frame(&mut buf, "take", 7, 0.25, &[1.0, -2.5, 1e-9]);
        let m = parse_message(&buf).unwrap();
        let KomaMsg::Frame {
            stream,
            seq,
            source_time,
            values,
        } = decode(&m).unwrap()
        else {
            panic!()
        };
        assert_eq!((stream, seq, source_time), ("take", 7, 0.25));
        let mut v = Vec::new();
        assert!(read_values(values, 3, &mut v));
        assert_eq!(v, vec![1.0, -2.5, 1e-9]);
        // Byte for byte what rosc encodes for the same message.
        let blob: Vec<u8> = [1.0f64, -2.5, 1e-9]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let p = rosc::OscPacket::Message(rosc::OscMessage {
            addr: FRAME.into(),
            args: vec![
                rosc::OscType::String("take".into()),
                rosc::OscType::Int(7),
                rosc::OscType::Double(0.25),
                rosc::OscType::Blob(blob),
            ],
        });
        assert_eq!(rosc::encoder::encode(&p).unwrap(), buf);
    }

    #[test]
    fn skeleton_round_trips() {
        let m = crate::bvh::parse(
            "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\nJOINT b\n{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 1 0\n}\n}\n}\nMOTION\nFrames: 0\nFrame Time: 0.01\n",
            "t",
        )
        .unwrap();
        let text = hierarchy_text(&m.skeleton);
        let mut buf = Vec::new();
        encode_skeleton(&mut buf, "s1", 0.01, &text);
        let msg = parse_message(&buf).unwrap();
        let KomaMsg::Skeleton {
            hierarchy,
            frame_time,
            ..
        } = decode(&msg).unwrap()
        else {
            panic!()
        };
        assert_eq!(frame_time, 0.01);
        assert_eq!(parse_hierarchy(hierarchy, "x", 4096).unwrap(), m.skeleton);
    }
}

#[cfg(test)]
mod limit_tests {
    use super::*;

    /// `depth` joints nested in one chain (each the child of the one before), `wide` more
    /// as children of the root.
    fn hierarchy(depth: usize, wide: usize) -> String {
        let mut t = String::from(
            "HIERARCHY\nROOT j0\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n",
        );
        for k in 1..wide {
            t += &format!(
                "JOINT w{k}\n{{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}}\n"
            );
        }
        for k in 1..depth {
            t += &format!(
                "JOINT j{k}\n{{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n"
            );
        }
        for _ in 0..depth {
            t += "}\n";
        }
        t
    }

    #[test]
    fn a_skeleton_message_is_parsed_against_the_limits_as_it_goes() {
        let text = hierarchy(1, 3000);
        let sk = parse_hierarchy(&text, "peer", 4096).unwrap();
        assert_eq!(sk.joints.len(), 3000);
        assert_eq!(sk.joints[2999].first_channel, 3 * 2999);
        // Past the limit it stops at the joint over it, naming it.
        let e = parse_hierarchy(&text, "peer", 10).unwrap_err().to_string();
        assert!(e.contains("more than 10 joints"), "{e}");
        assert!(e.starts_with("peer:"), "{e}");
        // A name over the VMC bound is refused.
        let long = format!(
            "HIERARCHY\nROOT {}\n{{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}}\n",
            "n".repeat(200)
        );
        let e = parse_hierarchy(&long, "peer", 4096)
            .unwrap_err()
            .to_string();
        assert!(e.contains("200 bytes"), "{e}");
    }

    #[test]
    fn a_deep_chain_does_not_overflow_a_worker_stack() {
        // The daemon parses on tokio worker threads (2 MiB stacks): the deepest skeleton the
        // format allows must fit.
        let text = hierarchy(crate::bvh::MAX_JOINTS, 1);
        let n = std::thread::Builder::new()
            .stack_size(2 << 20)
            .spawn(move || {
                let sk = parse_hierarchy(&text, "peer", 4096).unwrap();
                // Written back (as recordings do) and read again, the same skeleton.
                let back = parse_hierarchy(&hierarchy_text(&sk), "back", 4096).unwrap();
                assert_eq!(back, sk);
                sk.joints.len()
            })
            .unwrap()
            .join()
            .unwrap();
        assert_eq!(n, crate::bvh::MAX_JOINTS);
    }
}
