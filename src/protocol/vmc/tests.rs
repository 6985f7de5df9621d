//! The VMC protocol's unit tests: frame assembly (koma's encoder's frames whole and split,
//! reordered bones, rosc's encoding, malformed messages), the expected-bone fast path held to
//! the general path, the transform check and frame-rate estimation.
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
    let mut rng = crate::core::XorShift(0x9e37_79b9_7f4a_7c15);
    let mut next = || rng.unit() * 2.0 - 1.0;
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
    let mut rng = crate::core::XorShift(0x1234_5678_9abc_def0);
    let mut jitter = || (rng.unit() - 0.5) * 0.004;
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
    let mut rng = crate::core::XorShift(0x853c_49e6_748f_ea9b);
    let mut next = || rng.next_u64();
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
    let mut rng = crate::core::XorShift(0x2545_f491_4f6c_dd1d);
    let mut rnd = move |n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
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

/// A frame's values are its transforms whatever buffer they are written into: empty, one of
/// an earlier frame (same length, other values), longer or shorter.
#[test]
fn frame_values_overwrite_any_buffer() {
    let (names, pos, rot) = pose(56);
    let mut dgrams: Vec<Vec<u8>> = Vec::new();
    Encoder::default().encode(&names, &pos, &rot, 1.5, 65000, &mut |d| {
        dgrams.push(d.to_vec())
    });
    let mut asm = Assembler::new(256);
    for _ in 0..3 {
        feed(&mut asm, &dgrams[0]);
    }
    let want: Vec<f64> = asm
        .pos
        .iter()
        .zip(&asm.rot)
        .flat_map(|(p, q)| [p.x, p.y, p.z, q.x, q.y, q.z, q.w].map(f64::from))
        .collect();
    assert_eq!(want.len(), 56 * 7);
    for mut out in [
        Vec::new(),
        vec![f64::NAN; 56 * 7],
        vec![7.0; 56 * 7 + 5],
        vec![-1.0; 3],
    ] {
        asm.frame_values(&mut out);
        assert_eq!(
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
}
