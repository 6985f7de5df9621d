//! Any input gives a value or an error, never a panic: property tests over the OSC/VMC and
//! koma_osc decoders (the BVH reader's are in `detect_props`), a differential check of
//! the allocation-free OSC reader against rosc, and the fuzz regressions.

use koma::protocol::koma_osc;
use koma::protocol::osc::{walk, Arg, Message, Visitor};
use koma::protocol::vmc::Assembler;
use proptest::prelude::*;

struct All(Assembler, usize);

impl<'a> Visitor<'a> for All {
    fn message(&mut self, m: Message<'a>) {
        self.1 += m.args().count();
        let _ = koma_osc::decode(&m);
        self.0.message(&m, &mut |a| {
            assert!(a.pos.iter().all(|p| p.is_finite()) && a.rot.iter().all(|q| q.is_finite()));
        });
    }
    fn bundle_end(&mut self, depth: usize) {
        if depth == 0 {
            self.0.bundle_end(&mut |_| {});
        }
    }
    fn malformed(&mut self, _: &'static str) {}
}

fn every_decoder(data: &[u8]) {
    let mut v = All(Assembler::new(64), 0);
    walk(data, &mut v);
    let _ = koma::bvh::parse_bytes(data, "input");
    // Live control: every value it accepts is within the bounds.
    for r in koma::protocol::control::parse_datagram(data) {
        if let Ok(koma::protocol::control::Request::Set(cmd)) = r {
            use koma::core::signal::Span;
            use koma::protocol::control::ControlCmd;
            match cmd {
                ControlCmd::Window { span, .. } | ControlCmd::Lookahead { span, .. } => {
                    match span {
                        Span::Millis(ms) => assert!(ms > 0.0 && ms <= 2000.0, "{ms}"),
                        Span::Frames(n) => assert!((1..=480).contains(&n), "{n}"),
                    }
                }
                ControlCmd::Exposure { on, .. } => assert!((1..=8).contains(&on)),
                ControlCmd::Ease { weight, .. } => assert!((0.0..=1.0).contains(&weight)),
                ControlCmd::Rule { .. } => {}
            }
        }
    }
}

#[test]
fn fuzz_regressions_stay_fixed() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        every_decoder(&std::fs::read(&p).unwrap());
        n += 1;
    }
    assert!(n >= 4);
    let e = koma::bvh::parse_bytes(
        &std::fs::read(dir.join("bvh-huge-channel-count.bvh")).unwrap(),
        "x.bvh",
    )
    .unwrap_err();
    assert!(e.to_string().contains("channel count from 0 to 6"), "{e}");
    // Extreme headers (issue 33): each a clear error naming the file and line, as the file
    // commands read them; whatever reads, bakes without a panic.
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if !name.starts_with("bvh-") {
            continue;
        }
        match koma::bvh::read_file(&p) {
            Ok(m) => {
                let _ = koma::offline::bake::bake(&m, &Default::default());
            }
            Err(e) => {
                let e = e.to_string();
                assert!(e.starts_with(&format!("{}:", p.display())), "{e}");
                let want = if name.starts_with("bvh-frame-time-") {
                    "s is outside 0.0001–1 s"
                } else if name == "bvh-zero-frames.bvh" {
                    ":12: no frames (Frames: 0 and no frame lines)"
                } else if name == "bvh-overlong-frame-line.bvh" {
                    ":14: frame 0 has more than 6 values"
                } else {
                    ":"
                };
                assert!(e.contains(want), "{name}: {e}");
            }
        }
    }
}

fn osc_arg() -> impl Strategy<Value = rosc::OscType> {
    prop_oneof![
        any::<i32>().prop_map(rosc::OscType::Int),
        any::<f32>().prop_map(rosc::OscType::Float),
        "[a-zA-Z0-9 /_]{0,12}".prop_map(rosc::OscType::String),
        any::<i64>().prop_map(rosc::OscType::Long),
        any::<f64>().prop_map(rosc::OscType::Double),
        any::<bool>().prop_map(rosc::OscType::Bool),
        Just(rosc::OscType::Nil),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    #[test]
    fn random_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..600)) {
        every_decoder(&data);
        let mut b = b"#bundle\0\0\0\0\0\0\0\0\x01".to_vec();
        b.extend_from_slice(&(data.len() as u32).to_be_bytes());
        b.extend_from_slice(&data);
        every_decoder(&b);
    }

    #[test]
    fn the_fast_reader_agrees_with_rosc(addr in "/[a-zA-Z]{1,8}(/[a-zA-Z]{1,8}){0,3}", args in prop::collection::vec(osc_arg(), 0..10)) {
        let msg = rosc::OscMessage { addr: addr.clone(), args: args.clone() };
        let bytes = rosc::encoder::encode(&rosc::OscPacket::Message(msg)).unwrap();
        let m = koma::protocol::osc::parse_message(&bytes).unwrap();
        prop_assert_eq!(m.addr, addr.as_str());
        let mut got = Vec::new();
        prop_assert!(m.args_into(&mut got));
        prop_assert_eq!(got.len(), args.len());
        for (g, w) in got.iter().zip(&args) {
            let same = match (g, w) {
                (Arg::Int(a), rosc::OscType::Int(b)) => a == b,
                (Arg::Float(a), rosc::OscType::Float(b)) => a.to_bits() == b.to_bits(),
                (Arg::Str(a), rosc::OscType::String(b)) => a == b,
                (Arg::Long(a), rosc::OscType::Long(b)) => a == b,
                (Arg::Double(a), rosc::OscType::Double(b)) => a.to_bits() == b.to_bits(),
                (Arg::Bool(a), rosc::OscType::Bool(b)) => a == b,
                (Arg::Nil, rosc::OscType::Nil) => true,
                _ => false,
            };
            prop_assert!(same, "{:?} vs {:?}", g, w);
        }
    }

    #[test]
    fn mangled_vmc_and_koma_messages_never_panic(cut in 0usize..200, flip in 0usize..200, byte in any::<u8>()) {
        let mut enc = koma::protocol::vmc::Encoder::default();
        let names: Vec<String> = (0..6).map(|i| format!("B{i}")).collect();
        let pos = vec![glam::Vec3::ONE; 6];
        let rot = vec![glam::Quat::IDENTITY; 6];
        let mut dgrams = Vec::new();
        enc.encode(&names, &pos, &rot, 0.5, 65000, &mut |d| dgrams.push(d.to_vec()));
        let mut buf = Vec::new();
        koma_osc::encode_frame(&mut buf, "s", 1, 0.1, &[1.0, 2.0, 3.0]);
        dgrams.push(buf.clone());
        koma_osc::encode_skeleton(&mut buf, "s", 0.01, "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n}");
        dgrams.push(buf);
        for mut d in dgrams {
            if flip < d.len() { d[flip] = byte; }
            d.truncate(d.len().saturating_sub(cut));
            every_decoder(&d);
        }
    }
}
