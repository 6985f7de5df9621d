//! Key drawings at the extremes — where the body's path turns — as well as at the stops:
//! `koma score`'s extremes view and the independent stop judge on every corpus file,
//! synthetic arcs whose extremes are known, live against offline, and the view's scale
//! (naive stepping 1, the source 0).

use koma::bvh::{self, Motion};
use koma::core::pipeline::{Parts, PipelineConfig};
use koma::core::timing::DrawingKind;
use koma::daemon::config::Config;
use koma::offline::bake::{bake, compose, naive_drawings, BakeOptions, OutRate};
use koma::offline::score::{score, ExtremeReading, ScoreOptions};
use proptest::prelude::*;

use crate::common::{bundled, corpus, have};

/// The independent stop judge's ratio of each corpus take's default bake before key drawings
/// at the extremes (`../shared/judges/stops.py`, measured on the bakes of 56256df): the stop
/// ratio may not regress by more than 0.05 on any take.
const JUDGE_BEFORE: [(&str, f64); 12] = [
    ("assimp_Boxing_Toes", 0.325),
    ("bandai_dataset-1_dance-short_normal_001", 0.35),
    ("bandai_dataset-1_dash_chimpira_001", 1.067),
    ("bandai_dataset-1_kick_normal_001", 0.732),
    ("bandai_dataset-1_punch_normal_001", 0.424),
    ("bandai_dataset-1_run_happy_001", 0.853),
    ("bandai_dataset-1_slash_normal_001", 0.243),
    ("bandai_dataset-1_walk_feminine_001", 0.931),
    ("bvhtoolbox_test_mocapbank", 0.246),
    ("cmu_01_01", 0.311),
    ("cmu_131_01", 0.272),
    ("pymo_AV_8Walk_Meredith_HVHA_Rep1", 0.286),
];

/// `koma score`'s stop ratio of each corpus take's default bake before key drawings at the
/// extremes (the bakes of 56256df, scored by today's `koma score`): it may not regress by more
/// than 0.05 on any take either.
const SCORE_BEFORE: [(&str, f64); 12] = [
    ("assimp_Boxing_Toes", 0.182),
    ("bandai_dataset-1_dance-short_normal_001", 0.220),
    ("bandai_dataset-1_dash_chimpira_001", 0.939),
    ("bandai_dataset-1_kick_normal_001", 0.143),
    ("bandai_dataset-1_punch_normal_001", 0.241),
    ("bandai_dataset-1_run_happy_001", 0.167),
    ("bandai_dataset-1_slash_normal_001", 0.274),
    ("bandai_dataset-1_walk_feminine_001", 0.718),
    ("bvhtoolbox_test_mocapbank", 0.000),
    ("cmu_01_01", 0.186),
    ("cmu_131_01", 0.122),
    ("pymo_AV_8Walk_Meredith_HVHA_Rep1", 0.102),
];

/// The judge's `stop_ratio` of `limited` against `source` (None when the judge or numpy and
/// scipy are missing and not required).
fn judge(source: &std::path::Path, limited: &std::path::Path) -> Option<f64> {
    let script = crate::common::shared_data().join("../judges/stops.py");
    let ok = script.exists()
        && have(
            "python3 with numpy and scipy (the stop judge)",
            std::process::Command::new("python3").args(["-c", "import numpy, scipy"]),
        );
    if !ok {
        return None;
    }
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(source)
        .arg(limited)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["stop_ratio"].as_f64()
}

/// Every corpus take's default bake is below naive stepping at the extremes and at the stops,
/// by `koma score` and by the independent judge; neither's stop ratio regresses by more than
/// 0.05 on any take; the drawing rate stays that of threes (5–13 a second on any
/// take, ≤ 10 on average); on average the extremes are at most half naive's error; and the
/// keying holds up under the two other readings of an extreme (per-point turns, reversals),
/// which it does not key on: below naive on average under both, on every take under
/// reversals. Live at the shipped delay: below naive at both on every take, the extremes at
/// most 0.55 of naive's error on average.
#[test]
fn every_corpus_take_is_keyed_at_its_extremes_and_its_stops() {
    crate::need_corpus!();
    let dir = std::env::temp_dir().join(format!("koma-extremes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (mut ext, mut rates, mut points, mut reversals) = (vec![], vec![], vec![], vec![]);
    let mut live_ext = vec![];
    let live_cfg: PipelineConfig = Config::default_config().pipeline.pipeline_config();
    for path in corpus() {
        let name = path.file_stem().unwrap().to_string_lossy().to_string();
        let m = bvh::read_file(&path).unwrap();
        let b = bake(&m, &BakeOptions::default()).unwrap();
        let s = score(&m, &b.motion, &ScoreOptions::default()).unwrap();
        let e = s
            .extremes
            .ratio
            .unwrap_or_else(|| panic!("{name}: no extremes"));
        assert!(e < 1.0, "{name}: extremes ratio {e:.3}");
        let other = |reading| {
            let opts = ScoreOptions {
                extremes_reading: reading,
                ..Default::default()
            };
            let s = score(&m, &b.motion, &opts).unwrap();
            assert_eq!(s.extremes.reading, reading);
            s.extremes
                .ratio
                .unwrap_or_else(|| panic!("{name}: none by {reading:?}"))
        };
        let rv = other(ExtremeReading::Reversals);
        assert!(rv < 1.0, "{name}: extremes ratio {rv:.3} by reversals");
        points.push(other(ExtremeReading::PointTurns));
        reversals.push(rv);
        let r = s.ratio.unwrap_or_else(|| panic!("{name}: no stops"));
        assert!(r <= 1.0, "{name}: stop ratio {r:.3}");
        if let Some(&(_, before)) = SCORE_BEFORE.iter().find(|(n, _)| *n == name) {
            assert!(
                r <= before + 0.05,
                "{name}: stop ratio {r:.3}, {before:.3} before"
            );
        }
        assert!(
            (5.0..=13.0).contains(&s.drawings_per_second),
            "{name}: {:.2} drawings/s",
            s.drawings_per_second
        );
        ext.push(e);
        rates.push(s.drawings_per_second);
        // Live at the shipped delay (the daemon's core, fed frame by frame): below naive at
        // the extremes and the stops on every take too.
        let live = crate::common::live_limited(&m, &live_cfg);
        let sl = score(&m, &live, &ScoreOptions::default()).unwrap();
        let le = sl.extremes.ratio.unwrap();
        assert!(le < 1.0, "{name}: live extremes ratio {le:.3}");
        let lr = sl.ratio.unwrap();
        assert!(lr <= 1.0, "{name}: live stop ratio {lr:.3}");
        live_ext.push(le);
        let out = dir.join(format!("{name}.bvh"));
        bvh::write_file(&out, &b.motion, Default::default()).unwrap();
        if let Some(j) = judge(&path, &out) {
            assert!(j <= 1.0, "{name}: the judge's stop ratio {j:.3}");
            if let Some(&(_, before)) = JUDGE_BEFORE.iter().find(|(n, _)| *n == name) {
                assert!(
                    j <= before + 0.05,
                    "{name}: the judge's stop ratio {j:.3}, {before:.3} before"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        mean(&ext) <= 0.5,
        "mean extremes ratio {:.3} ({ext:?})",
        mean(&ext)
    );
    assert!(
        mean(&live_ext) <= 0.55,
        "mean live extremes ratio {:.3} ({live_ext:?})",
        mean(&live_ext)
    );
    assert!(
        mean(&points) < 0.9 && mean(&reversals) < 0.7,
        "mean extremes ratio by per-point turns {:.3} ({points:?}), by reversals {:.3}",
        mean(&points),
        mean(&reversals)
    );
    assert!(
        mean(&rates) <= 10.0,
        "mean drawings/s {:.2} ({rates:?})",
        mean(&rates)
    );
}

/// A one-arm body (shoulder, elbow, hand) whose hand traces `path(t)` (shoulder angles in
/// degrees about Z and Y: the arm lies along X, so these swing it up and forward — a turn
/// about X would only twist it in place), `seconds` long: the motion.
fn traced(fps: f64, seconds: f64, path: impl Fn(f64) -> (f64, f64)) -> Motion {
    let head = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n JOINT LeftShoulder\n {\n  OFFSET 0 10 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  JOINT LeftForeArm\n  {\n   OFFSET 5 0 0\n   CHANNELS 3 Zrotation Xrotation Yrotation\n   JOINT LeftHand\n   {\n    OFFSET 5 0 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    End Site\n    {\n     OFFSET 2 0 0\n    }\n   }\n  }\n }\n}\n";
    let n = (seconds * fps).round() as usize;
    let mut text = format!("{head}MOTION\nFrames: {n}\nFrame Time: {}\n", 1.0 / fps);
    for i in 0..n {
        let (z, x) = path(i as f64 / fps);
        text.push_str(&format!("0 90 0 0 0 0 {z} 0 {x} 0 0 0 0 0 0\n"));
    }
    bvh::parse(&text, "arc.bvh").unwrap()
}

/// Whether a key drawing shows a source pose within one film frame of time `t`.
fn keyed_near(b: &koma::offline::bake::Baked, t: f64) -> bool {
    b.drawings
        .iter()
        .any(|d| d.kind == DrawingKind::Key && (d.source_time - t).abs() <= 1.0 / 24.0 + 1e-9)
}

/// Synthetic arcs with known extremes at 30, 100 and 120 fps: a hand swinging out and back
/// (its reversals), a circle (its top, bottom and sides: where each coordinate turns), and a
/// figure-eight (the ends of its lobes and the tops of its loops) each get a key drawing at
/// every extreme (within one film frame; the take's first and last half second aside).
#[test]
fn synthetic_arcs_get_a_key_at_every_extreme() {
    use std::f64::consts::PI;
    // Extremes 0.3 s apart at the closest (the figure-eight's), a little over two drawings on
    // threes: each can have a drawing of its own.
    let period = 2.4;
    let w = 2.0 * PI / period;
    type Path = Box<dyn Fn(f64) -> (f64, f64)>;
    let shapes: Vec<(&str, Path, Vec<f64>)> = vec![
        // Out and back: reversals where the sine peaks.
        (
            "swing",
            Box::new(move |t| (60.0 * (w * t).sin(), 0.0)),
            (0..12).map(|k| (0.25 + 0.5 * k as f64) * period).collect(),
        ),
        // A circle at constant speed: every quarter turn one coordinate reverses.
        (
            "circle",
            Box::new(move |t| (40.0 * (w * t).cos(), 40.0 * (w * t).sin())),
            (0..24).map(|k| 0.25 * k as f64 * period).collect(),
        ),
        // A figure-eight: the lobes' ends (Z extremes) and the loops' tops (X extremes).
        (
            "figure-eight",
            Box::new(move |t| (50.0 * (w * t).sin(), 30.0 * (2.0 * w * t).sin())),
            (0..12)
                .map(|k| (0.25 + 0.5 * k as f64) * period)
                .chain((0..24).map(|k| (0.125 + 0.25 * k as f64) * period))
                .collect(),
        ),
    ];
    for fps in [30.0, 100.0, 120.0] {
        for (name, path, extremes) in &shapes {
            let seconds = 3.0 * period;
            let m = traced(fps, seconds, path);
            let b = bake(&m, &BakeOptions::default()).unwrap();
            let missed: Vec<f64> = extremes
                .iter()
                .copied()
                .filter(|&t| t > 0.5 && t < seconds - 0.5)
                .filter(|&t| !keyed_near(&b, t))
                .collect();
            assert!(
                missed.is_empty(),
                "{name} at {fps} fps: no key within a film frame of the extremes at {missed:?} s"
            );
            let s = score(&m, &b.motion, &ScoreOptions::default()).unwrap();
            assert!(
                s.drawings_per_second <= 13.0,
                "{name} at {fps} fps: {:.2} drawings/s",
                s.drawings_per_second
            );
        }
    }
}

/// The live pipeline at the shipped delay keys extremes too: its extremes ratio is below
/// naive, within 1.25 × the offline bake's (+ 0.05), and below the same pipeline's without
/// them, on a corpus walk (cmu_01_01, 120 fps).
#[test]
fn live_extremes_score_near_the_offline_bake() {
    let m = crate::common::load("cmu_01_01.bvh");
    let cfg: PipelineConfig = Config::default_config().pipeline.pipeline_config();
    let offline = bake(&m, &BakeOptions::default()).unwrap();
    let live = crate::common::live_limited(&m, &cfg);
    let so = score(&m, &offline.motion, &ScoreOptions::default()).unwrap();
    let sl = score(&m, &live, &ScoreOptions::default()).unwrap();
    let (eo, el) = (so.extremes.ratio.unwrap(), sl.extremes.ratio.unwrap());
    assert!(el < 1.0, "live extremes ratio {el:.3}");
    assert!(
        el <= 1.25 * eo + 0.05,
        "live {el:.3} against offline {eo:.3}"
    );
    // Without the extremes keyed, the same live pipeline does worse there.
    let mut no = cfg.clone();
    no.extremes = false;
    let without = score(
        &m,
        &crate::common::live_limited(&m, &no),
        &ScoreOptions::default(),
    )
    .unwrap();
    assert!(
        el < without.extremes.ratio.unwrap(),
        "live with extremes {el:.3}, without {:.3}",
        without.extremes.ratio.unwrap()
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]
    /// In all three views naive stepping scores 1 against itself and the source 0, at any
    /// exposure and grid rate.
    #[test]
    fn naive_scores_one_and_the_source_zero_in_every_view(
        on in 2u32..=4,
        grid_fps in prop::sample::select(vec![24.0, 30.0]),
    ) {
        let m = bvh::read_file(bundled()).unwrap();
        let parts = Parts::whole(&m.skeleton, on);
        let seconds = (m.frames() - 1) as f64 * m.frame_time;
        let naive = compose(
            &m,
            &naive_drawings(&parts, grid_fps, seconds),
            &parts,
            grid_fps,
            OutRate::Source,
        );
        let opts = ScoreOptions {
            grid_fps,
            on,
            ..Default::default()
        };
        let s = score(&m, &naive, &opts).unwrap();
        let stop = s.ratio.unwrap();
        prop_assert!((stop - 1.0).abs() < 1e-9, "naive stops {stop}");
        for x in &s.scales {
            if x.stops > 0 && x.naive_error > 0.0 {
                prop_assert!((x.ratio - 1.0).abs() < 1e-9, "naive {:?} {}", x.view, x.ratio);
            }
        }
        let e = s.extremes.ratio.unwrap();
        prop_assert!((e - 1.0).abs() < 1e-9, "naive extremes {e}");
        let s = score(&m, &m, &opts).unwrap();
        prop_assert!(s.ratio.unwrap() < 1e-9);
        prop_assert!(s.extremes.ratio.unwrap() < 1e-9);
        prop_assert!(s.scales.iter().all(|x| x.error < 1e-9));
        prop_assert!(s.extremes.scales.iter().all(|x| x.error < 1e-9));
        // The other readings of an extreme are on the same scale.
        for reading in [ExtremeReading::PointTurns, ExtremeReading::Reversals] {
            let opts = ScoreOptions { extremes_reading: reading, ..opts.clone() };
            let n = score(&m, &naive, &opts).unwrap().extremes;
            prop_assert!(n.scales.iter().any(|x| x.extremes > 0), "{reading:?}");
            prop_assert!((n.ratio.unwrap() - 1.0).abs() < 1e-9, "naive {reading:?}");
            let z = score(&m, &m, &opts).unwrap().extremes;
            prop_assert!(z.ratio.unwrap() < 1e-9, "source {reading:?}");
        }
    }
}
