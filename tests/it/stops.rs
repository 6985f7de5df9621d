//! Key poses at the stops: `koma score` as the judge, on every corpus file, on synthetic moves
//! whose stops are known, and live against offline.

use koma::bvh::{self, Motion};
use koma::core::pipeline::{Parts, PipelineConfig};
use koma::core::stream::StreamCore;
use koma::core::timing::DrawingKind;
use koma::daemon::config::Config;
use koma::offline::bake::{bake, naive_drawings, BakeOptions, OutRate};
use koma::offline::score::{score, ScoreOptions};
use proptest::prelude::*;

use crate::common::{bundled, corpus};

#[test]
fn default_bake_draws_the_stops_on_every_corpus_file() {
    crate::need_corpus!();
    let mut ratios = Vec::new();
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        let b = bake(&m, &BakeOptions::default()).unwrap();
        let s = score(&m, &b.motion, &ScoreOptions::default()).unwrap();
        let name = path.display();
        assert!(s.scales.iter().any(|x| x.stops > 0), "{name}: no stops");
        let ratio = s.ratio.unwrap_or_else(|| panic!("{name}: no stop rated"));
        assert!(ratio <= 1.0, "{name}: stop ratio {ratio:.3}");
        assert!(
            (5.0..=13.0).contains(&s.drawings_per_second),
            "{name}: {:.2} drawings/s",
            s.drawings_per_second
        );
        let (e, n) = (s.mean_error, s.naive_mean_error);
        assert!(
            e.rotation_deg <= 1.25 * n.rotation_deg && e.shape_pct <= 1.25 * n.shape_pct,
            "{name}: mean error {e:?} against naive {n:?}"
        );
        // The report carries the same score.
        let r = b.report(&m, "x");
        assert_eq!(r.score.as_ref().map(|x| x.ratio), Some(s.ratio), "{name}");
        ratios.push(ratio);
    }
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(mean <= 0.25, "mean stop ratio {mean:.3} ({ratios:?})");
}

/// Naive stepping scores 1 against itself, the source scores 0, and a take of another length
/// is refused with a sentence.
#[test]
fn the_judge_reads_naive_as_one_and_the_source_as_zero() {
    let m = bvh::read_file(bundled()).unwrap();
    let parts = Parts::whole(&m.skeleton, 3);
    let seconds = (m.frames() - 1) as f64 * m.frame_time;
    let naive = koma::offline::bake::compose(
        &m,
        &naive_drawings(&parts, 24.0, seconds),
        &parts,
        24.0,
        OutRate::Source,
    );
    let s = score(&m, &naive, &ScoreOptions::default()).unwrap();
    assert!(
        (s.ratio.unwrap() - 1.0).abs() < 1e-9,
        "naive: {:?}",
        s.ratio
    );
    assert!((s.drawings_per_second - s.naive_drawings_per_second).abs() < 0.2);
    let s = score(&m, &m, &ScoreOptions::default()).unwrap();
    assert!(s.ratio.unwrap() < 1e-9, "{:?}", s.ratio);
    assert!(s.mean_error.rotation_deg < 1e-9);
    let mut short = m.clone();
    short.values.truncate(short.values.len() / 2);
    let e = score(&m, &short, &ScoreOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("frames"), "{e}");
}

/// A two-joint arm making `moves` moves (durations in seconds, signed angles in degrees),
/// each from rest to rest (sin² velocity), with a one-frame hold between moves. Returns the
/// motion and the first frame of each interior stop.
fn arm(fps: f64, moves: &[(f64, f64)]) -> (Motion, Vec<usize>) {
    let head = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n JOINT Shoulder\n {\n  OFFSET 0 10 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  JOINT Elbow\n  {\n   OFFSET 5 0 0\n   CHANNELS 3 Zrotation Xrotation Yrotation\n   End Site\n   {\n    OFFSET 5 0 0\n   }\n  }\n }\n}\n";
    let mut angles = vec![0.0f64];
    let mut stops = Vec::new();
    let hold_before = (0.3 * fps) as usize;
    angles.extend(std::iter::repeat_n(0.0, hold_before));
    let mut at = 0.0;
    for (k, &(dur, amp)) in moves.iter().enumerate() {
        let n = (dur * fps).round() as usize;
        for i in 1..=n {
            let u = i as f64 / n as f64;
            // ∫ sin²(πu) du, normalised: rest to rest.
            let f = u - (2.0 * std::f64::consts::PI * u).sin() / (2.0 * std::f64::consts::PI);
            angles.push(at + amp * f);
        }
        at += amp;
        if k + 1 < moves.len() {
            stops.push(angles.len() - 1);
            angles.push(at);
        }
    }
    angles.extend(std::iter::repeat_n(at, hold_before));
    let mut text = format!(
        "{head}MOTION\nFrames: {}\nFrame Time: {}\n",
        angles.len(),
        1.0 / fps
    );
    for a in &angles {
        text.push_str(&format!("0 90 0 0 0 0 {a} 0 0 {} 0 0\n", a * 0.5));
    }
    (bvh::parse(&text, "arm.bvh").unwrap(), stops)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, max_global_rejects: 100_000, ..ProptestConfig::default() })]
    /// Every stop between two moves gets a key drawing showing its exact pose, at 30, 100 and
    /// 120 fps, for quick and slow moves.
    #[test]
    fn every_stop_of_a_synthetic_move_is_a_key_drawing(
        fps in prop::sample::select(vec![30.0, 100.0, 120.0]),
        moves in prop::collection::vec((0.3f64..1.0, 20.0f64..90.0, any::<bool>()), 2..5),
    ) {
        // Neighbouring moves within 1.5 × of each other in duration and in speed: a stop
        // between a slow move and one three times as quick has its smoothed minimum — where
        // the judge puts the stop too — further from the still frame than this tolerance.
        let moves: Vec<(f64, f64)> =
            moves.into_iter().map(|(d, a, neg)| (d, if neg { -a } else { a })).collect();
        let lopsided = moves.windows(2).any(|w| {
            let (s0, s1) = (w[0].1.abs() / w[0].0, w[1].1.abs() / w[1].0);
            w[0].0.max(w[1].0) > 1.5 * w[0].0.min(w[1].0) || s0.max(s1) > 1.5 * s0.min(s1)
        });
        prop_assume!(!lopsided);
        let (m, stops) = arm(fps, &moves);
        let b = bake(&m, &BakeOptions::default()).unwrap();
        // Within the finest scale's half window and a frame (50 ms smoothing): an asymmetric
        // stop (a slow move into a quick one) has its smoothed minimum — where the judge
        // sees it too — up to that far before the still frame.
        let half = koma::core::stops::scale_frames(koma::core::stops::SCALES_S[0], m.frame_time) / 2 + 1;
        for &f in &stops {
            // The stop pose is held on frames f and f + 1.
            let shown = b.drawings.iter().any(|d| {
                let sf = (d.source_time / m.frame_time).round() as usize;
                d.kind == DrawingKind::Key
                    && sf + half >= f
                    && sf <= f + 1 + half
                    && (d.source_time / m.frame_time - sf as f64).abs() < 1e-6
            });
            prop_assert!(shown, "{fps} fps, moves {moves:?}: no key at the stop at frame {f}");
        }
    }
}

/// The live pipeline at the shipped delay finds the same stops: its limited animation scores
/// within 1.2 × the offline bake's.
#[test]
fn live_stops_score_as_the_offline_bake() {
    let m = bvh::read_file(bundled()).unwrap();
    let cfg: PipelineConfig = Config::default_config().pipeline.pipeline_config();
    let offline = bake(&m, &BakeOptions::default()).unwrap();
    let live = crate::common::live_limited(&m, &cfg);
    let so = score(&m, &offline.motion, &ScoreOptions::default()).unwrap();
    let sl = score(&m, &live, &ScoreOptions::default()).unwrap();
    assert!(
        sl.ratio.unwrap() <= 1.2 * so.ratio.unwrap() + 0.02,
        "live {:?} against offline {:?}",
        sl.ratio,
        so.ratio
    );
    // (On threes plus the keys: 13.2 live at the shipped D, see `cli::demo_runs_…`.)
    assert!(
        (5.0..=14.0).contains(&sl.drawings_per_second),
        "{} drawings/s live, {} offline",
        sl.drawings_per_second,
        so.drawings_per_second
    );
}

/// Issue 13: every D keeps time at every common capture rate — each limited frame is decided
/// (handed out by the live pipeline) no later than it is due, t + the stream's delay — at the
/// shipped D, at one below every rate's floor (each stream then runs at its rate's floor,
/// issue 32) and at a longer one.
#[test]
fn live_drawings_are_decided_by_their_due_time() {
    crate::need_corpus!();
    let sections = Config::default_config().pipeline;
    let cmu = bvh::read_file(bundled()).unwrap();
    let decimate = |m: &Motion, step: usize| {
        let n = m.skeleton.channel_count();
        Motion {
            values: (0..m.frames())
                .step_by(step)
                .flat_map(|f| m.values[f * n..(f + 1) * n].to_vec())
                .collect(),
            frame_time: m.frame_time * step as f64,
            ..m.clone()
        }
    };
    // 120 fps and, decimated, 60, 40, 30 and 24 fps; a 100 fps and a 30 fps corpus take.
    let mut takes: Vec<(String, Motion)> = [1, 2, 3, 4, 5]
        .iter()
        .map(|&k| {
            (
                format!("cmu at {:.0} fps", 120.0 / k as f64),
                decimate(&cmu, k),
            )
        })
        .collect();
    for f in [
        "assimp_Boxing_Toes.bvh",
        "bandai_dataset-1_punch_normal_001.bvh",
    ] {
        takes.push((f.into(), crate::common::load(f)));
    }
    for delay_ms in [sections.delay_ms, 100.0, 350.0] {
        let mut sec = sections.clone();
        sec.delay_ms = delay_ms;
        let cfg = sec.pipeline_config();
        for (name, m) in &takes {
            let ft = m.frame_time;
            let mut s = StreamCore::new(m.skeleton.clone(), ft, &cfg).unwrap();
            // The stream's delay: D, or its rate's floor where that is longer.
            let d = s.pipeline().output_delay_s().unwrap();
            let floor = koma::core::pipeline::live_floor_s(ft);
            assert_eq!(d, (delay_ms / 1000.0).max(floor), "{name}");
            assert!(floor > 0.12 && floor <= 0.18, "{name}: floor {floor}");
            let mut worst = f64::MIN;
            for f in 0..m.frames() {
                for (j, _) in &s.push(m.frame(f)).limited {
                    // Handed out with frame f in: source time f·ft; due at j·ft + D.
                    worst = worst.max((f as f64 - *j as f64) * ft - d);
                }
            }
            assert!(
                worst <= 1e-9,
                "{name}, D = {delay_ms} ms: a frame decided {:.1} ms after it was due",
                worst * 1000.0
            );
        }
    }
}
