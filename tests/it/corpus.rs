//! Every real capture of the shared corpus: parse, round trip, keys, sweep trends, and the
//! koma rule's behaviour across capture rates.

use koma::bvh::{self, Motion, WriteOptions};
use koma::core::detect::Rule;
use koma::core::keys::KeyParams;
use koma::core::signal::{FilterKind, Span};
use koma::offline::analysis::analyze;

use crate::common::{bundled, corpus, load};

#[test]
fn every_file_parses_with_the_frames_present() {
    crate::need_corpus!();
    let want = [
        ("assimp_Boxing_Toes.bvh", 3070, 21),
        ("bandai_dataset-1_dance-short_normal_001.bvh", 1901, 22),
        ("bandai_dataset-1_dash_chimpira_001.bvh", 69, 22),
        ("bandai_dataset-1_kick_normal_001.bvh", 358, 22),
        ("bandai_dataset-1_punch_normal_001.bvh", 224, 22),
        ("bandai_dataset-1_run_happy_001.bvh", 140, 22),
        ("bandai_dataset-1_slash_normal_001.bvh", 402, 22),
        ("bandai_dataset-1_walk_feminine_001.bvh", 277, 22),
        ("bvhtoolbox_test_mocapbank.bvh", 455, 19),
        ("cmu_01_01.bvh", 2752, 31),
        ("cmu_131_01.bvh", 994, 31),
        ("pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh", 1064, 23),
    ];
    let files = corpus();
    assert_eq!(files.len(), want.len());
    for (name, frames, joints) in want {
        let m = load(name);
        assert_eq!(m.frames(), frames, "{name}");
        assert_eq!(m.skeleton.rotating_joints().len(), joints, "{name}");
        // Only Boxing_Toes has a header that disagrees with its lines.
        assert_eq!(
            m.warnings.len(),
            usize::from(name == "assimp_Boxing_Toes.bvh"),
            "{name}: {:?}",
            m.warnings
        );
    }
}

#[test]
fn mixed_rotation_orders_are_kept_per_joint() {
    let m = load("cmu_131_01.bvh");
    let order = |n: &str| {
        let j = &m.skeleton.joints[m.skeleton.find(n).unwrap()];
        j.channels
            .iter()
            .map(|c| c.name())
            .collect::<Vec<_>>()
            .join(" ")
    };
    assert_eq!(order("LeftElbow"), "Zrotation Xrotation Yrotation");
    assert_eq!(order("LeftKnee"), "Zrotation Yrotation Xrotation");
}

fn round_trip(m: &Motion, opts: WriteOptions) -> Motion {
    let mut buf = Vec::new();
    bvh::write(&mut buf, m, opts).unwrap();
    bvh::parse_bytes(&buf, "round-trip.bvh").unwrap()
}

#[test]
fn every_file_round_trips() {
    crate::need_corpus!();
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        let back = round_trip(&m, WriteOptions::default());
        assert_eq!(back.skeleton, m.skeleton, "{}", path.display());
        assert_eq!(back.frame_time, m.frame_time);
        assert_eq!(
            back.values,
            m.values,
            "{}: shortest text reads back exactly",
            path.display()
        );
        assert!(back.warnings.is_empty());
        let six = round_trip(&m, WriteOptions { decimals: Some(6) });
        assert_eq!(six.skeleton, m.skeleton);
        for (a, b) in six.values.iter().zip(&m.values) {
            assert!(
                (a - b).abs() <= 5e-7 + 1e-12 * b.abs(),
                "{}: {a} vs {b}",
                path.display()
            );
        }
    }
}

#[test]
fn every_file_gets_keys_and_koma_extras_only_filter() {
    crate::need_corpus!();
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        assert!(
            analyze(&m, &KeyParams::default(), None).total_keys() > 0,
            "{}",
            path.display()
        );
        // With the same window and lookahead and no settle keys, the koma rule keeps a
        // subset of the paper's keys.
        let koma = analyze(
            &m,
            &KeyParams {
                settle: false,
                ..KeyParams::default()
            },
            None,
        );
        let same = KeyParams {
            rule: Rule::Paper,
            window: Some(KeyParams::default().window_or_default()),
            lookahead: Some(KeyParams::default().lookahead_or_default()),
            ..KeyParams::default()
        };
        let paper = analyze(&m, &same, None);
        assert!(koma.total_keys() < paper.total_keys(), "{}", path.display());
        for (jp, jk) in paper.joints.iter().zip(&koma.joints) {
            assert!(jk.keys.windows(2).all(|w| w[0] < w[1]));
            assert!(
                jk.keys.iter().all(|k| jp.keys.contains(k)),
                "{} {}",
                path.display(),
                jk.name
            );
            assert!(
                jk.walls.iter().all(|k| jp.walls.contains(k)),
                "{} {}",
                path.display(),
                jk.name
            );
            assert!(jk.keys.iter().all(|&k| k < m.frames()));
        }
    }
}

fn rate_per_moving_joint(m: &Motion, p: &KeyParams) -> f64 {
    let a = analyze(m, p, None);
    let secs = m.frames() as f64 * m.frame_time;
    let mut rates: Vec<f64> = a
        .joints
        .iter()
        .filter(|j| !j.keys.is_empty())
        .map(|j| j.keys.len() as f64 / secs)
        .collect();
    rates.sort_by(|a, b| a.partial_cmp(b).unwrap());
    rates[rates.len() / 2]
}

#[test]
fn koma_rule_gives_animator_rates_and_paper_rule_over_detects() {
    crate::need_corpus!();
    // Files with ordinary, sustained motion (not the mostly-still crouch or the slow slash).
    for name in [
        "assimp_Boxing_Toes.bvh",
        "cmu_01_01.bvh",
        "cmu_131_01.bvh",
        "pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh",
        "bandai_dataset-1_dance-short_normal_001.bvh",
        "bandai_dataset-1_kick_normal_001.bvh",
        "bandai_dataset-1_run_happy_001.bvh",
        "bandai_dataset-1_walk_feminine_001.bvh",
    ] {
        let m = load(name);
        let koma = rate_per_moving_joint(&m, &KeyParams::default());
        assert!(
            (0.7..=3.0).contains(&koma),
            "{name}: koma rule {koma:.2} keys/s per moving joint"
        );
        if m.fps() > 90.0 {
            let paper = rate_per_moving_joint(&m, &KeyParams::paper());
            assert!(
                paper > 1.5 * koma,
                "{name}: paper {paper:.2} vs koma {koma:.2}"
            );
        }
    }
}

/// Every 4th frame of a 120 fps capture is the same motion at 30 fps.
fn decimate(m: &Motion, step: usize) -> Motion {
    let n = m.skeleton.channel_count();
    let mut values = Vec::new();
    for f in (0..m.frames()).step_by(step) {
        values.extend_from_slice(&m.values[f * n..(f + 1) * n]);
    }
    Motion {
        skeleton: m.skeleton.clone(),
        frame_time: m.frame_time * step as f64,
        values,
        warnings: Vec::new(),
        precision: m.precision,
    }
}

#[test]
fn durations_behave_alike_across_capture_rates() {
    let m120 = load("cmu_01_01.bvh");
    let m30 = decimate(&m120, 4);
    let count = |m: &Motion, p: &KeyParams| analyze(m, p, None).total_keys() as f64;
    let koma = count(&m120, &KeyParams::default()) / count(&m30, &KeyParams::default());
    let paper = count(&m120, &KeyParams::paper()) / count(&m30, &KeyParams::paper());
    assert!(
        (0.75..=1.33).contains(&koma),
        "koma rule 120/30 fps key ratio {koma:.2}"
    );
    assert!(
        paper > 2.0,
        "frame-count settings differ across rates: {paper:.2}"
    );
}

#[test]
fn sweep_counts_fall_as_window_and_lookahead_grow() {
    crate::need_corpus!();
    let (mut ok, mut all) = (0, 0);
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        let count = |w: usize, k: usize| {
            let p = KeyParams {
                rule: Rule::Paper,
                window: Some(Span::Frames(w)),
                lookahead: Some(Span::Frames(k)),
                ..KeyParams::default()
            };
            analyze(&m, &p, None).total_keys()
        };
        let t: Vec<Vec<usize>> = [10, 20, 30]
            .iter()
            .map(|&w| vec![count(w, 5), count(w, 10)])
            .collect();
        for row in &t {
            all += 1;
            ok += usize::from(row[1] <= row[0]);
        }
        for pair in t.windows(2) {
            for (wider, narrower) in pair[1].iter().zip(&pair[0]) {
                all += 1;
                ok += usize::from(wider <= narrower);
            }
        }
    }
    assert!(
        ok * 10 >= all * 9,
        "counts fell in only {ok} of {all} steps"
    );
}

#[test]
fn causal_filter_keys_are_reported_where_the_motion_is() {
    crate::need_corpus!();
    let m = load("assimp_Boxing_Toes.bvh");
    let centred = analyze(&m, &KeyParams::default(), None);
    for filter in [FilterKind::Causal, FilterKind::Butter] {
        let live = analyze(
            &m,
            &KeyParams {
                filter,
                ..KeyParams::default()
            },
            None,
        );
        let mut offsets: Vec<i64> = Vec::new();
        for (c, l) in centred.joints.iter().zip(&live.joints) {
            for &k in &c.keys {
                if let Some(&n) = l.keys.iter().min_by_key(|&&x| x.abs_diff(k)) {
                    if n.abs_diff(k) <= 10 {
                        offsets.push(n as i64 - k as i64);
                    }
                }
            }
        }
        offsets.sort_unstable();
        let median = offsets[offsets.len() / 2];
        assert!(
            median.abs() <= 2,
            "{filter:?}: median offset {median} frames over {} keys",
            offsets.len()
        );
    }
}

#[test]
fn bundled_capture_is_the_corpus_file() {
    let a = bvh::read_file(bundled()).unwrap();
    let b = load("cmu_131_01.bvh");
    assert_eq!(
        a,
        Motion {
            warnings: a.warnings.clone(),
            ..b
        }
    );
}

#[test]
fn settle_keys_mark_where_a_swing_stops() {
    // tests/fixtures/swing.bvh: swings 0.5–1.2 s and 2.0–2.6 s at 30 fps, still between.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/swing.bvh");
    let m = bvh::read_file(path).unwrap();
    let a = analyze(&m, &KeyParams::default(), None);
    let shoulder = a.joints.iter().find(|j| j.name == "Shoulder").unwrap();
    let want = [15, 36, 60, 78];
    assert_eq!(shoulder.keys.len(), 4, "{:?}", shoulder.keys);
    for (k, w) in shoulder.keys.iter().zip(want) {
        assert!(
            k.abs_diff(w) <= 4,
            "key {k} should be near {w}: {:?}",
            shoulder.keys
        );
    }
    let no_settle = analyze(
        &m,
        &KeyParams {
            settle: false,
            ..KeyParams::default()
        },
        None,
    );
    let s2 = no_settle
        .joints
        .iter()
        .find(|j| j.name == "Shoulder")
        .unwrap();
    assert_eq!(
        s2.keys.len(),
        2,
        "only the starts without settle keys: {:?}",
        s2.keys
    );
    // The paper's rule cannot key a stop into a perfectly still hold.
    let paper = analyze(&m, &KeyParams::paper(), None);
    let s3 = paper.joints.iter().find(|j| j.name == "Shoulder").unwrap();
    assert!(
        s3.keys
            .iter()
            .all(|k| k.abs_diff(36) > 4 && k.abs_diff(78) > 4),
        "{:?}",
        s3.keys
    );
}
