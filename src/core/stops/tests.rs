//! The stop finder's unit tests: the batch rule on hand-made curves, the streaming finder
//! held to it (random curves), the centred mean, and the part meter given the speeds.

use super::*;
use proptest::prelude::*;

fn stream(y: &[f64], rule: StopRule) -> Vec<usize> {
    let mut f = StopFinder::new(rule);
    let mut out = Vec::new();
    for &v in y {
        f.push(v, &mut out);
    }
    f.finish(&mut out);
    out.sort_unstable();
    out
}

/// A 25 % dip, 0.1 floor, 10 % of a fast-decaying peak, four frames each way.
fn test_rule() -> StopRule {
    StopRule {
        min_dip: 0.25,
        min_rise: 0.1,
        rise_frac: 0.1,
        decay: 0.9,
        reach_frames: 4,
    }
}

/// Two parts: the skeleton's first half of joints and the rest.
fn halves(sk: &Skeleton) -> Vec<Vec<usize>> {
    let n = sk.joints.len();
    vec![(0..n / 2).collect(), (n / 2..n).collect()]
}

/// Given the joints' rotation speeds the meter measures what it measures computing them
/// itself (it then keeps no previous rotations), and a caller that stops giving them
/// starts it again rather than reading rotations it did not keep.
#[test]
fn the_part_meter_given_speeds_measures_the_same() {
    let m = crate::testing::cmu_take();
    let sk = &m.skeleton;
    let parts = halves(sk);
    let mut own = PartMeter::new(sk, m.frame_time, &parts);
    let mut given = PartMeter::new(sk, m.frame_time, &parts);
    let (mut a, mut b) = (vec![[0.0; 2]; 2], vec![[0.0; 2]; 2]);
    let (mut pose, mut prev) = (Pose::default(), Pose::default());
    for f in 0..60 {
        sk.pose_into(m.frame(f), &mut pose);
        let speeds: Vec<f64> = (0..sk.joints.len())
            .map(|j| match f {
                0 => 0.0,
                _ => rotation_angle(prev.rotations[j], pose.rotations[j]) / m.frame_time,
            })
            .collect();
        let had = own.push(sk, &pose, None, &mut a);
        assert_eq!(had, f > 0);
        match f {
            // Given for 40 frames, then not: frame 40 starts again, 41 on measure alike.
            0..40 => {
                assert_eq!(given.push(sk, &pose, Some(&speeds), &mut b), had);
                assert!(given.stale == (f > 0));
            }
            40 => assert!(!given.push(sk, &pose, None, &mut b)),
            _ => assert!(given.push(sk, &pose, None, &mut b)),
        }
        if had && f != 40 {
            for p in 0..2 {
                assert!(
                    (a[p][0] - b[p][0]).abs() <= 1e-9 * a[p][0].abs().max(1.0),
                    "frame {f} part {p}: {a:?} {b:?}"
                );
                assert_eq!(a[p][1].to_bits(), b[p][1].to_bits());
            }
        }
        std::mem::swap(&mut prev, &mut pose);
    }
    assert!(a.iter().any(|r| r[0] > 0.0));
}

#[test]
fn a_dip_between_two_moves_is_a_stop() {
    let y = [5.0, 4.0, 3.0, 1.0, 0.5, 1.0, 3.0, 5.0, 6.0];
    let rule = test_rule();
    assert_eq!(stops_batch(&y, &rule), vec![4]);
    assert_eq!(stream(&y, rule), vec![4]);
    // Too shallow: 4.0 is not 25 % below 5.0.
    let y = [5.0, 4.5, 4.0, 4.5, 5.0];
    assert!(stops_batch(&y, &rule).is_empty());
}

#[test]
fn still_curve_has_no_stop() {
    let rule = test_rule();
    assert!(stops_batch(&[0.0; 50], &rule).is_empty());
    assert!(stream(&[0.0; 50], rule).is_empty());
}

#[test]
fn a_move_stops_where_it_settles_and_starts_where_it_leaves() {
    let rule = test_rule();
    // Moving, at rest from frame 3 to 9, moving again.
    let y = [
        3.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0,
    ];
    assert_eq!(stops_batch(&y, &rule), vec![3, 9]);
    assert_eq!(stream(&y, rule), vec![3, 9]);
}

#[test]
fn centred_mean_streams_the_batch_values() {
    let x: Vec<f64> = (0..40).map(|i| ((i * 7919) % 13) as f64 * 0.1).collect();
    for w in [1, 3, 5, 11] {
        let got = smooth(&x, w);
        assert_eq!(got.len(), x.len());
        let h = w / 2;
        for (t, g) in got.iter().enumerate() {
            let (lo, hi) = (t.saturating_sub(h), (t + h + 1).min(x.len()));
            let want = x[lo..hi].iter().sum::<f64>() / (hi - lo) as f64;
            assert!((g - want).abs() < 1e-12, "w={w} t={t}: {g} vs {want}");
        }
    }
    // A still stretch is exactly still.
    let y = smooth(&[1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 3);
    assert_eq!(&y[3..7], &[0.0; 4]);
}

proptest! {
    #[test]
    fn streaming_equals_batch(
        y in prop::collection::vec(0u8..8, 0..200),
        reach in 1usize..12,
        dip in 0.0f64..0.9,
        frac in 0.0f64..0.5,
    ) {
        let y: Vec<f64> = y.into_iter().map(f64::from).collect();
        let rule = StopRule { min_dip: dip, min_rise: 0.5, rise_frac: frac, decay: 0.8, reach_frames: reach };
        prop_assert_eq!(stream(&y, rule), stops_batch(&y, &rule));
    }
}

/// After every push of a real take, the keyer's notes cover what its next push reads in
/// each curve: its open candidates (when any is open) and the two ends of its rings.
#[test]
fn the_keyers_notes_cover_its_open_candidates() {
    let m = crate::testing::cmu_take();
    let sk = &m.skeleton;
    let parts = halves(sk);
    let mut k = StopKeyer::new(sk, m.frame_time, &parts, 0.3);
    let mut pose = Pose::default();
    let (mut out, mut notes) = (Vec::new(), crate::core::Hints::default());
    let mut seen_open = 0;
    for f in 0..m.frames().min(600) {
        sk.pose_into(m.frame(f), &mut pose);
        k.push(sk, &pose, None, &mut out);
        notes.clear();
        k.hints(&mut notes);
        for c in &k.curves {
            let open = &c.finder.open;
            if !open.is_empty() {
                seen_open += 1;
                let bytes = std::mem::size_of_val(&open[..]);
                assert!(notes.covers(open.as_ptr() as usize, bytes), "frame {f}");
            }
            for x in [c.finder.recent.front(), c.finder.recent.back()]
                .into_iter()
                .flatten()
            {
                assert!(notes.covers(x as *const f64 as usize, 8), "frame {f}");
            }
        }
    }
    assert!(
        seen_open > 100,
        "candidates were open on {seen_open} curve-frames"
    );
    assert!(!out.is_empty());
}
