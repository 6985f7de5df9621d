//! Property tests: the streaming detector fed frame by frame equals the rule applied to the
//! whole array; filters and the parser never panic.

use koma::core::detect::{detect_batch, DetectParams, Detector, EventKind};
use proptest::prelude::*;

fn stream(y: &[f64], p: DetectParams) -> (Vec<usize>, Vec<usize>) {
    let mut d = Detector::new(p);
    let mut ev = Vec::new();
    for &v in y {
        d.push(v, &mut ev);
    }
    d.finish(&mut ev);
    let pick = |k| {
        let mut v: Vec<usize> = ev.iter().filter(|e| e.kind == k).map(|e| e.frame).collect();
        v.sort_unstable();
        v
    };
    (pick(EventKind::Key), pick(EventKind::Wall))
}

fn params() -> impl Strategy<Value = DetectParams> {
    (
        1usize..12,
        prop_oneof![Just(0.0), 0.0..0.3f64],
        0.0..1.0f64,
        0.0..0.3f64,
        0usize..15,
        0.9..1.0f64,
        any::<bool>(),
    )
        .prop_map(
            |(lookahead, eps, min_rise, rise_frac, min_gap, envelope_decay, settle)| DetectParams {
                lookahead,
                eps,
                min_rise,
                rise_frac,
                min_gap,
                envelope_decay,
                settle,
            },
        )
}

/// Speeds with plateaus (exact ties) as well as noise, as real filtered curves have.
fn signal() -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(prop_oneof![0.0..5.0f64, Just(1.0), Just(0.0)], 0..300)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn streaming_equals_batch(y in signal(), p in params()) {
        prop_assert_eq!(stream(&y, p), detect_batch(&y, &p));
    }

    #[test]
    fn paper_rule_streaming_equals_batch(y in signal(), k in 1usize..12) {
        let p = DetectParams::paper(k, 0.0);
        prop_assert_eq!(stream(&y, p), detect_batch(&y, &p));
    }

    #[test]
    fn parser_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let _ = koma::bvh::parse_bytes(&bytes, "fuzz.bvh");
    }

    #[test]
    fn parser_never_panics_on_mangled_bvh(cut in 0usize..3000, junk in "[ \\t\\r\\n{}A-Za-z0-9.:-]{0,20}") {
        let good = std::fs::read_to_string(crate::common::bundled()).unwrap();
        let mut s: String = good.chars().take(cut).collect();
        s.push_str(&junk);
        s.push_str(&good.chars().skip(cut + 5).take(2000).collect::<String>());
        let _ = koma::bvh::parse(&s, "fuzz.bvh");
    }
}
