//! The live stream's unit tests: the VMC pose path, a live stream against the offline bake,
//! early decisions on a stall and a scratch shared between streams.

use super::*;
use crate::core::signal::FilterKind;
use crate::offline::bake::{bake, BakeOptions, OutRate};

/// The VMC fast path reads the same pose as the channel walk, for unit, non-unit, zero
/// and non-finite quaternions; a skeleton in another layout does not take it.
#[test]
fn vmc_pose_path_equals_channel_walk() {
    let names: Vec<String> = (0..6).map(|i| format!("B{i}")).collect();
    let sk = crate::protocol::vmc::skeleton(&names);
    assert!(sk.is_vmc_layout());
    let quats = [
        [0.0, 0.0, 0.0, 1.0],
        [0.1, 0.2, 0.3, 0.927_361_8],
        [1.0, 2.0, 3.0, 4.0],
        [0.0, 0.0, 0.0, 0.0],
        [f64::NAN, 0.0, 0.0, 1.0],
        [0.5, -0.5, 0.5, -0.5],
    ];
    let mut v = Vec::new();
    for (i, q) in quats.iter().enumerate() {
        v.extend_from_slice(&[i as f64 * 0.1, -0.2, 0.3]);
        v.extend_from_slice(q);
    }
    let (mut a, mut b) = (Pose::default(), Pose::default());
    sk.pose_into(&v, &mut a);
    sk.pose_into_vmc(&v, &mut b);
    assert_eq!(a.translations, b.translations);
    let bits = |p: &Pose| -> Vec<[u64; 4]> {
        p.rotations
            .iter()
            .map(|q| q.to_array().map(f64::to_bits))
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    let m = crate::testing::cmu_take();
    assert!(!m.skeleton.is_vmc_layout());
}

/// A live stream fed frame by frame writes exactly what the offline bake writes with the
/// same (causal, delayed) settings.
#[test]
fn live_stream_equals_offline_bake() {
    let m = crate::testing::cmu_take();
    let mut cfg = PipelineConfig::default();
    cfg.keys.filter = FilterKind::Causal;
    cfg.output_delay_s = Some(0.6);
    let offline = bake(
        &m,
        &BakeOptions {
            pipeline: cfg.clone(),
            out: OutRate::Source,
        },
    )
    .unwrap();
    let mut s = StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
    let n = m.skeleton.channel_count();
    assert_eq!(s.channels(), n);
    let (mut frames, mut values) = (Vec::new(), Vec::new());
    let mut drawings = Vec::new();
    let mut held = 0;
    let mut take = |limited: &[(usize, Limited)], values: &mut Vec<f64>| {
        for (j, l) in limited {
            held += usize::from(*l == Limited::Held);
            frames.push(*j);
            l.append_to(values, n);
        }
    };
    for f in 0..m.frames() {
        let step = s.push(m.frame(f));
        drawings.extend_from_slice(&step.events.drawings);
        take(&step.limited, &mut values);
    }
    let step = s.finish();
    drawings.extend_from_slice(&step.events.drawings);
    take(&step.limited, &mut values);
    assert_eq!(drawings, offline.drawings);
    assert_eq!(frames.len(), m.frames());
    for (&j, vals) in frames.iter().zip(values.chunks(n)) {
        assert_eq!(vals, offline.motion.frame(j), "frame {j}");
    }
    // Most frames hold the drawing before them (120 fps on a 12 fps grid or slower).
    assert!(held * 10 > m.frames() * 8, "{held} of {} held", m.frames());
}

/// Materializes limited frames: (frame indices, values back to back).
fn collect(into: &mut (Vec<usize>, Vec<f64>), limited: &[(usize, Limited)], n: usize) {
    for (j, l) in limited {
        into.0.push(*j);
        l.append_to(&mut into.1, n);
    }
}

/// A stream that stalls gets the frames that fall due decided with what arrived, as if
/// it had ended there: exactly what a take cut at the stall bakes to. When frames come
/// again it carries on from them as if nothing had been decided early: every later
/// frame as the uninterrupted stream gives it, none handed out twice, none missing, and
/// every drawing reported once.
#[test]
fn an_early_decision_shows_the_cut_take_and_the_stream_carries_on() {
    let m = crate::testing::cmu_take();
    let cfg = PipelineConfig {
        output_delay_s: Some(0.25),
        ..PipelineConfig::default()
    };
    let n = m.skeleton.channel_count();
    let new = || StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
    // Uninterrupted.
    let mut whole = (Vec::new(), Vec::new());
    let mut whole_drawings = Vec::new();
    let mut s = new();
    for f in 0..m.frames() {
        let st = s.push(m.frame(f));
        whole_drawings.extend_from_slice(&st.events.drawings);
        collect(&mut whole, &st.limited, n);
    }
    let st = s.finish();
    whole_drawings.extend_from_slice(&st.events.drawings);
    collect(&mut whole, &st.limited, n);
    for cut in [m.frames() / 3, m.frames() / 2 + 7] {
        // The take cut at the stall, ended there.
        let mut cut_out = (Vec::new(), Vec::new());
        let mut c = new();
        for f in 0..cut {
            let st = c.push(m.frame(f));
            collect(&mut cut_out, &st.limited, n);
        }
        collect(&mut cut_out, &c.finish().limited, n);
        // The stalled stream: frames up to the cut, then decided early in two steps (as
        // the deadline passes them), then the rest of the take.
        let mut got = (Vec::new(), Vec::new());
        let mut drawings = Vec::new();
        let mut s = new();
        for f in 0..cut {
            let st = s.push(m.frame(f));
            drawings.extend_from_slice(&st.events.drawings);
            collect(&mut got, &st.limited, n);
        }
        let pending = s.next_out();
        assert!(pending + 5 < cut, "frames wait for lookahead at the cut");
        let half = pending + (cut - pending) / 2;
        for end in [half, cut + 10] {
            let st = s.decide_early(end);
            assert!(st.events.joint_events.is_empty());
            drawings.extend_from_slice(&st.events.drawings);
            collect(&mut got, &st.limited, n);
        }
        assert_eq!(
            s.next_out(),
            cut,
            "decided up to the last frame that arrived"
        );
        assert!(s.decide_early(cut + 10).limited.is_empty(), "nothing twice");
        // Up to the cut: the cut take, frame for frame.
        assert_eq!(got.0, (0..cut).collect::<Vec<_>>());
        assert_eq!(got, cut_out, "cut at {cut}");
        // Frames resume: from the cut on, the uninterrupted stream's frames.
        for f in cut..m.frames() {
            let st = s.push(m.frame(f));
            drawings.extend_from_slice(&st.events.drawings);
            collect(&mut got, &st.limited, n);
        }
        let st = s.finish();
        drawings.extend_from_slice(&st.events.drawings);
        collect(&mut got, &st.limited, n);
        assert_eq!(got.0, (0..m.frames()).collect::<Vec<_>>(), "cut at {cut}");
        assert_eq!(got.1[cut * n..], whole.1[cut * n..], "cut at {cut}");
        // Every drawing reported once, in order.
        let mut g: Vec<(usize, u64)> = drawings.iter().map(|d| (d.part, d.grid_frame)).collect();
        let before = g.len();
        g.dedup();
        assert_eq!(g.len(), before, "no drawing reported twice");
        assert!(g.windows(2).all(|w| w[0].1 < w[1].1), "in order");
        assert!(!g.is_empty());
    }
}

/// Two streams fed in turn through one shared scratch give, frame by frame, the steps
/// each gives alone through its own: what a push leaves in the scratch is never read by
/// the next (this fails if any state that outlives a push is moved into the scratch).
#[test]
fn a_shared_scratch_changes_no_step() {
    let m = crate::testing::cmu_take();
    let cfg = PipelineConfig {
        output_delay_s: Some(0.6),
        ..PipelineConfig::default()
    };
    let new = || StreamCore::new(m.skeleton.clone(), m.frame_time, &cfg).unwrap();
    let (mut alone, mut shared) = ([new(), new()], [new(), new()]);
    let mut scratch = Scratch::default();
    // The second stream plays the take backwards: the two poses differ on every frame.
    let frame = |s: usize, f: usize| m.frame(if s == 0 { f } else { m.frames() - 1 - f });
    let (mut drawings, mut limited) = (0, 0);
    for f in 0..m.frames() {
        for s in 0..2 {
            let a = alone[s].push(frame(s, f));
            let (ad, al) = (a.events.drawings.clone(), a.limited.clone());
            let b = shared[s].push_with(frame(s, f), &mut scratch);
            assert_eq!(ad, b.events.drawings, "stream {s}, frame {f}");
            assert_eq!(al, b.limited, "stream {s}, frame {f}");
            drawings += ad.len();
            limited += al.len();
        }
    }
    for s in 0..2 {
        let a = alone[s].finish();
        let (ad, al) = (a.events.drawings.clone(), a.limited.clone());
        let b = shared[s].finish();
        assert_eq!((ad, al), (b.events.drawings.clone(), b.limited.clone()));
    }
    assert!(
        drawings > 20 && limited > m.frames(),
        "{drawings} drawings, {limited} frames"
    );
}
