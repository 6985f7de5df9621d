//! The bake: key poses exact on the grid, drawing rate, spacing, parts, overrides, output.

use koma::bvh::{self, Motion, WriteOptions};
use koma::core::pipeline::{PartsFile, PipelineConfig, TimingEntry};
use koma::core::timing::{warp, DrawingKind, Inbetweens};
use koma::offline::bake::{bake, BakeOptions, Baked, OutRate};
use proptest::prelude::*;

use crate::common::{corpus, load};

fn manifest(p: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn parts_file() -> PartsFile {
    PartsFile::load(&manifest("config/parts.toml")).unwrap()
}

fn opts(on: u32, parts: bool) -> BakeOptions {
    BakeOptions {
        pipeline: PipelineConfig {
            on,
            parts: parts.then(parts_file),
            ..PipelineConfig::default()
        },
        out: OutRate::Source,
    }
}

/// Every part key has a key drawing within one grid frame of its time, and the output shows
/// that key's source pose, exactly, for that part's joints, from the drawing's grid frame on.
fn assert_keys_exact(m: &Motion, b: &Baked, label: &str) {
    let sk = &m.skeleton;
    let out = &b.motion;
    for k in &b.part_keys {
        let name = &b.parts.names[k.part];
        let d = b
            .drawings
            .iter()
            .find(|d| d.part == k.part && d.kind == DrawingKind::Key && d.source_time == k.time)
            .unwrap_or_else(|| {
                panic!(
                    "{label}: no drawing for the key of {name} at frame {}",
                    k.frame
                )
            });
        let tg = d.grid_frame as f64 / b.grid_fps;
        assert!(
            (tg - k.time).abs() <= 1.0 / b.grid_fps + 1e-9,
            "{label}: key of {name} at {:.3} s drawn at grid frame {} ({tg:.3} s)",
            k.time,
            d.grid_frame
        );
        // The first output frame on or after the drawing's grid time.
        let j = ((tg / out.frame_time) - 1e-9).ceil() as usize;
        if j >= out.frames() {
            continue;
        }
        let src = m.frame(k.frame);
        for &ji in &b.parts.joints(k.part) {
            let r = sk.joints[ji].first_channel
                ..sk.joints[ji].first_channel + sk.joints[ji].channels.len();
            assert_eq!(
                &out.frame(j)[r.clone()],
                &src[r],
                "{label}: key of {name} at frame {}: joint {} at output frame {j}",
                k.frame,
                sk.joints[ji].name
            );
        }
    }
}

#[test]
fn every_key_pose_appears_exactly_on_every_corpus_file() {
    crate::need_corpus!();
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        for (on, parts) in [(3, false), (2, false), (3, true)] {
            let b = bake(&m, &opts(on, parts)).unwrap();
            assert!(!b.part_keys.is_empty(), "{}", path.display());
            assert_keys_exact(&m, &b, &format!("{} on {on} parts {parts}", path.display()));
            // Every key became a key drawing.
            let key_drawings = b
                .drawings
                .iter()
                .filter(|d| d.kind == DrawingKind::Key)
                .count();
            assert_eq!(key_drawings, b.part_keys.len(), "{}", path.display());
        }
    }
}

#[test]
fn drawing_rate_is_about_grid_over_exposure() {
    crate::need_corpus!();
    for path in corpus() {
        let m = bvh::read_file(&path).unwrap();
        for on in [2u32, 3] {
            let b = bake(&m, &opts(on, false)).unwrap();
            let r = b.report(&m, "x");
            // On threes 5–13 drawings/s (8 a second, plus the stops that crowd in); on
            // twos 12 ± 25 %.
            let (lo, hi) = if on == 3 { (5.0, 13.0) } else { (9.0, 15.0) };
            assert!(
                (lo..=hi).contains(&r.drawings_per_second),
                "{} on {on}: {:.2} drawings/s, want {lo}–{hi}",
                path.display(),
                r.drawings_per_second
            );
        }
    }
}

#[test]
fn drawings_change_only_on_grid_frames() {
    crate::need_corpus!();
    let m = load("assimp_Boxing_Toes.bvh");
    let b = bake(&m, &opts(3, true)).unwrap();
    let out = &b.motion;
    let grid = |j: usize| ((j as f64 * out.frame_time) * 24.0 + 1e-9).floor() as u64;
    for j in 1..out.frames() {
        if out.frame(j) != out.frame(j - 1) {
            assert!(
                grid(j) > grid(j - 1),
                "pose changed inside grid frame {} at output frame {j}",
                grid(j)
            );
        }
    }
}

#[test]
fn parts_get_their_own_exposure() {
    crate::need_corpus!();
    let m = load("assimp_Boxing_Toes.bvh");
    let b = bake(&m, &opts(3, true)).unwrap();
    let r = b.report(&m, "x");
    let names: Vec<&str> = r.parts.iter().map(|p| p.part.as_str()).collect();
    assert_eq!(names, ["head", "arms", "legs", "torso"]);
    for p in &r.parts {
        let (lo, hi) = if p.on == 3 { (5.0, 13.0) } else { (9.0, 15.0) };
        assert!(
            (lo..=hi).contains(&p.drawings_per_second),
            "{}: {:.2}/s",
            p.part,
            p.drawings_per_second
        );
    }
    let sk = &m.skeleton;
    let part_of = |n: &str| b.parts.names[b.parts.of_joint[sk.find(n).unwrap()]].clone();
    assert_eq!(part_of("LeftWrist"), "arms");
    assert_eq!(part_of("Head"), "head");
    assert_eq!(part_of("RightKnee"), "legs");
    assert_eq!(part_of("Hips"), "torso");
    // Each part's channels change only when that part has a drawing.
    let grid = |j: usize| ((j as f64 * b.motion.frame_time) * 24.0 + 1e-9).floor() as u64;
    for (pi, name) in b.parts.names.iter().enumerate() {
        let frames: std::collections::HashSet<u64> = b
            .drawings
            .iter()
            .filter(|d| d.part == pi)
            .map(|d| d.grid_frame)
            .collect();
        let chans: Vec<usize> = b
            .parts
            .joints(pi)
            .iter()
            .flat_map(|&j| {
                sk.joints[j].first_channel..sk.joints[j].first_channel + sk.joints[j].channels.len()
            })
            .collect();
        for j in 1..b.motion.frames() {
            let changed = chans
                .iter()
                .any(|&c| b.motion.frame(j)[c] != b.motion.frame(j - 1)[c]);
            if changed {
                assert!(
                    frames.contains(&grid(j)),
                    "part {name} changed at grid frame {} without a drawing",
                    grid(j)
                );
            }
        }
    }
}

#[test]
fn output_reads_back_at_source_and_grid_rate() {
    crate::need_corpus!();
    let dir = tempfile::tempdir().unwrap();
    for name in ["cmu_131_01.bvh", "bandai_dataset-1_kick_normal_001.bvh"] {
        let m = load(name);
        for out in [OutRate::Source, OutRate::Fps(24.0)] {
            let b = bake(
                &m,
                &BakeOptions {
                    out,
                    ..opts(3, false)
                },
            )
            .unwrap();
            let p = dir.path().join("out.bvh");
            bvh::write_file(&p, &b.motion, WriteOptions { decimals: Some(6) }).unwrap();
            let back = bvh::read_file(&p).unwrap();
            assert_eq!(
                back.skeleton, m.skeleton,
                "{name}: same hierarchy and channel layout"
            );
            assert!(back.warnings.is_empty());
            match out {
                OutRate::Source => {
                    assert_eq!(back.frames(), m.frames());
                    assert_eq!(back.frame_time, m.frame_time);
                }
                OutRate::Fps(_) => {
                    let secs = (m.frames() - 1) as f64 * m.frame_time;
                    assert_eq!(back.frames(), (secs * 24.0 + 1e-9).floor() as usize + 1);
                    assert!((back.frame_time - 1.0 / 24.0).abs() < 1e-6);
                }
            }
            for (a, b) in back.values.iter().zip(&b.motion.values) {
                assert!((a - b).abs() <= 5e-7 + 1e-12 * b.abs());
            }
        }
    }
}

#[test]
fn koma_is_exact_at_key_poses_where_naive_stepping_is_not() {
    crate::need_corpus!();
    for name in [
        "assimp_Boxing_Toes.bvh",
        "bandai_dataset-1_kick_normal_001.bvh",
        "cmu_01_01.bvh",
    ] {
        let m = load(name);
        let b = bake(&m, &opts(3, false)).unwrap();
        let r = b.report(&m, name);
        assert!(r.key_pose_error.keys > 10);
        assert!(
            r.key_pose_error.max_position_error < 1e-9,
            "{name}: {:?}",
            r.key_pose_error
        );
        // Keys sit where the body stops, so naive stepping is near them too — but not on
        // them.
        assert!(
            r.naive_key_pose_error.mean_position_error > 0.003 * r.naive_key_pose_error.body_extent,
            "{name}: {:?}",
            r.naive_key_pose_error
        );
    }
}

#[test]
fn counted_inbetweens_sit_between_keys() {
    let m = load("cmu_131_01.bvh");
    for n in [1u32, 2, 3] {
        let mut o = opts(3, false);
        o.pipeline.inbetweens = Inbetweens::Count(n);
        let b = bake(&m, &o).unwrap();
        let mut d = b.drawings.clone();
        d.sort_by_key(|d| d.grid_frame);
        let mut run = 0;
        let mut full_runs = 0;
        for x in &d {
            match x.kind {
                DrawingKind::Inbetween => run += 1,
                _ => {
                    assert!(run <= n, "more than {n} inbetweens between keys");
                    full_runs += usize::from(run == n);
                    run = 0;
                }
            }
        }
        assert!(full_runs > 0);
        assert_keys_exact(&m, &b, "counted");
    }
}

#[test]
fn weight_zero_is_even_and_weight_one_bunches_toward_keys() {
    crate::need_corpus!();
    let m = load("bandai_dataset-1_kick_normal_001.bvh");
    let mean_offset = |ease: f64| {
        let mut o = opts(3, false);
        o.pipeline.ease = ease;
        let b = bake(&m, &o).unwrap();
        let mut d = b.drawings.clone();
        d.sort_by_key(|d| d.grid_frame);
        // Distance of each inbetween's source time from its even-spacing place, as a
        // fraction of the span between the drawings around it that are not inbetweens.
        let anchors: Vec<_> = d
            .iter()
            .filter(|x| x.kind != DrawingKind::Inbetween)
            .collect();
        let mut sum = 0.0;
        let mut n = 0;
        // Between keys close enough that the ease spans the whole interval.
        for w in anchors.windows(2) {
            let (a, z) = (w[0], w[1]);
            if z.source_time - a.source_time > 2.0 * koma::core::timing::EASE_REACH_S {
                continue;
            }
            for x in d.iter().filter(|x| {
                x.kind == DrawingKind::Inbetween
                    && x.grid_frame > a.grid_frame
                    && x.grid_frame < z.grid_frame
            }) {
                let u = (x.grid_frame - a.grid_frame) as f64 / (z.grid_frame - a.grid_frame) as f64;
                let f = (x.source_time - a.source_time) / (z.source_time - a.source_time);
                sum += (f - u).abs();
                n += 1;
            }
        }
        sum / n as f64
    };
    let even = mean_offset(0.0);
    let eased = mean_offset(1.0);
    assert!(even < 0.02, "weight 0 should be even spacing: {even}");
    assert!(
        eased > 0.05,
        "weight 1 should bunch the inbetweens: {eased}"
    );
}

#[test]
fn timing_file_forces_and_holds_a_key() {
    let m = load("cmu_131_01.bvh");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("timing.json");
    std::fs::write(
        &path,
        r#"[{"frame": 500, "hold": 12}, {"frame": 200, "weight": 0.0}]"#,
    )
    .unwrap();
    let mut o = opts(3, false);
    o.pipeline.timing = TimingEntry::load(&path).unwrap();
    let b = bake(&m, &o).unwrap();
    let forced = b.part_keys.iter().find(|k| k.forced).expect("a forced key");
    assert_eq!(forced.frame, 500);
    let d = b
        .drawings
        .iter()
        .find(|d| d.kind == DrawingKind::Key && (d.source_time - 500.0 * m.frame_time).abs() < 1e-9)
        .unwrap();
    assert!(
        !b.drawings
            .iter()
            .any(|x| x.grid_frame > d.grid_frame && x.grid_frame < d.grid_frame + 12),
        "held 12 grid frames"
    );
    assert_keys_exact(&m, &b, "forced");
    std::fs::write(&path, r#"[{"frame": 5, "weight": 3}]"#).unwrap();
    let e = TimingEntry::load(&path).unwrap_err().to_string();
    assert!(e.contains("[0].weight: expected 0 to 1"), "{e}");
}

#[test]
fn golden_swing_bake() {
    // A small hand-made fixture and its baked output, checked in (tools/make_fixtures.py
    // makes the input; the output was inspected: keys at the swings' starts and stops).
    let m = bvh::read_file(manifest("tests/fixtures/swing.bvh")).unwrap();
    let b = bake(
        &m,
        &BakeOptions {
            out: OutRate::Fps(24.0),
            ..opts(3, false)
        },
    )
    .unwrap();
    let mut got = Vec::new();
    bvh::write(&mut got, &b.motion, WriteOptions { decimals: Some(6) }).unwrap();
    let got = String::from_utf8(got).unwrap();
    let summary: Vec<String> = {
        let mut d = b.drawings.clone();
        d.sort_by_key(|d| d.grid_frame);
        d.iter()
            .map(|d| format!("{} {:?} {:.4}", d.grid_frame, d.kind, d.source_time))
            .collect()
    };
    let golden = manifest("tests/fixtures/swing.baked24.bvh");
    let golden_d = manifest("tests/fixtures/swing.drawings.txt");
    if std::env::var_os("KOMA_BLESS").is_some() {
        std::fs::write(&golden, &got).unwrap();
        std::fs::write(&golden_d, summary.join("\n") + "\n").unwrap();
    }
    let want_d = std::fs::read_to_string(&golden_d).unwrap();
    assert_eq!(
        summary.join("\n") + "\n",
        want_d,
        "drawings differ from {}",
        golden_d.display()
    );
    assert_eq!(
        got,
        std::fs::read_to_string(&golden).unwrap(),
        "output differs from {}",
        golden.display()
    );
}

proptest! {
    #[test]
    fn warp_is_monotone_reaches_both_keys_and_splits_at_walls(
        c in 0.05..0.95f64, wa in 0.0..1.0f64, wb in 0.0..1.0f64, u1 in 0.0..1.0f64, u2 in 0.0..1.0f64
    ) {
        let (lo, hi) = if u1 <= u2 { (u1, u2) } else { (u2, u1) };
        prop_assert!(warp(lo, c, wa, wb) <= warp(hi, c, wa, wb) + 1e-12);
        prop_assert_eq!(warp(0.0, c, wa, wb), 0.0);
        prop_assert!((warp(1.0, c, wa, wb) - 1.0).abs() < 1e-12);
        prop_assert!((warp(u1, c, 0.0, 0.0) - u1).abs() < 1e-12, "weight 0 is even spacing");
        // Before the split only the first key's weight matters, after it only the second's.
        if u1 < c {
            prop_assert_eq!(warp(u1, c, wa, wb), warp(u1, c, wa, 1.0 - wb));
            prop_assert!(warp(u1, c, wa, wb) <= u1 + 1e-12, "pulled toward the first key");
        } else if u1 > c {
            prop_assert_eq!(warp(u1, c, wa, wb), warp(u1, c, 1.0 - wa, wb));
            prop_assert!(warp(u1, c, wa, wb) >= u1 - 1e-12, "pulled toward the second key");
        }
    }
}
