//! Property tests: the joint keyer's lane bank (`core::lanes`) gives, bit for bit, what one
//! `MovingAverage`/`Biquad` and one `Detector` per lane give — the same filtered values,
//! the same events in the same order, on every push and after `finish`.

use koma::core::detect::{DetectParams, Detector, Event};
use koma::core::lanes::{JointEvent, Lanes};
use koma::core::signal::{AnyFilter, Filter, FilterKind, FilterSpec};
use proptest::prelude::*;

/// One lane as the keyer kept it before the bank: its own filter and detector.
struct OldLane {
    filter: AnyFilter,
    lag: usize,
    detector: Detector,
    pushed: usize,
    events: Vec<Event>,
}

/// The keyer's lanes before the bank, step for step.
struct Old {
    lanes: Vec<OldLane>,
}

impl Old {
    fn new(spec: FilterSpec, p: DetectParams, n: usize) -> Old {
        let lanes = (0..n)
            .map(|_| OldLane {
                lag: spec.build().lag(),
                filter: spec.build(),
                detector: Detector::new(p),
                pushed: 0,
                events: Vec::new(),
            })
            .collect();
        Old { lanes }
    }

    fn drain(&mut self, out: &mut Vec<JointEvent>) {
        for (li, lane) in self.lanes.iter_mut().enumerate() {
            for e in lane.events.drain(..) {
                out.push(JointEvent {
                    lane: li,
                    kind: e.kind,
                    frame: e.frame,
                });
            }
        }
    }

    fn push(&mut self, x: &[f64], filtered: &mut Vec<f64>, out: &mut Vec<JointEvent>) -> bool {
        let mut any = false;
        for (lane, &x) in self.lanes.iter_mut().zip(x) {
            let y = lane.filter.push(x);
            if lane.pushed >= lane.lag {
                filtered.push(y);
                lane.detector.push(y, &mut lane.events);
                any = true;
            }
            lane.pushed += 1;
        }
        self.drain(out);
        any
    }

    fn finish(&mut self, filtered: &mut Vec<f64>, out: &mut Vec<JointEvent>) -> usize {
        let mut rows = 0;
        loop {
            let mut any = false;
            let start = filtered.len();
            for lane in self.lanes.iter_mut() {
                if let Some(y) = lane.filter.flush() {
                    filtered.push(y);
                    lane.detector.push(y, &mut lane.events);
                    any = true;
                }
            }
            if !any {
                filtered.truncate(start);
                break;
            }
            rows += 1;
        }
        for lane in self.lanes.iter_mut() {
            lane.detector.finish(&mut lane.events);
        }
        self.drain(out);
        rows
    }
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn params() -> impl Strategy<Value = DetectParams> {
    (
        0usize..16,
        prop_oneof![Just(0.0), Just(0.01), 0.0..0.5f64],
        prop_oneof![Just(0.0), 0.0..1.0f64],
        prop_oneof![Just(0.0), 0.0..0.5f64],
        prop_oneof![Just(0usize), 0usize..30],
        prop_oneof![Just(0.0), 0.0..1.0f64, 0.9..1.0f64],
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

fn spec() -> impl Strategy<Value = FilterSpec> {
    (
        prop_oneof![
            Just(FilterKind::Centered),
            Just(FilterKind::Causal),
            Just(FilterKind::Butter),
            Just(FilterKind::None),
        ],
        prop_oneof![0usize..6, 0usize..45],
    )
        .prop_map(|(kind, window_frames)| FilterSpec {
            kind,
            window_frames,
        })
}

/// One speed: noise, plateaus and exact ties, zeros of both signs, values far apart (a
/// running sum that drifts) and, where `nan`, NaN.
fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => 0.0..5.0f64,
        2 => (0u8..4).prop_map(|v| f64::from(v) * 0.5),
        2 => Just(0.0),
        1 => Just(-0.0),
        1 => 0.0..1e9f64,
        1 => 0.0..1e-9f64,
        1 => Just(f64::NAN),
    ]
}

/// Rows of `lanes` speeds; a row may repeat the one before (a hold). A few lanes, or past 64
/// (the detector bank takes its lanes 64 at a time).
fn rows() -> impl Strategy<Value = (usize, Vec<Vec<f64>>)> {
    (prop_oneof![4 => 0usize..7, 1 => 60usize..70], any::<bool>()).prop_flat_map(|(n, nan)| {
        let row = (prop::collection::vec(value(), n), any::<bool>());
        prop::collection::vec(row, 0..220).prop_map(move |rs| {
            let mut out: Vec<Vec<f64>> = Vec::with_capacity(rs.len());
            for (mut r, repeat) in rs {
                if repeat {
                    if let Some(prev) = out.last() {
                        r.clone_from(prev);
                    }
                }
                if !nan {
                    r.iter_mut().filter(|v| v.is_nan()).for_each(|v| *v = 1.0);
                }
                out.push(r);
            }
            (n, out)
        })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(600))]

    #[test]
    fn bank_equals_one_filter_and_detector_per_lane(
        (n, rows) in rows(),
        spec in spec(),
        p in params(),
    ) {
        let mut old = Old::new(spec, p, n);
        let mut bank = Lanes::new(spec, p, n);
        prop_assert_eq!(bank.lag(), old.lanes.first().map_or(0, |l| l.lag));
        let (mut fo, mut fb, mut eo, mut eb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (i, row) in rows.iter().enumerate() {
            fo.clear();
            fb.clear();
            eo.clear();
            eb.clear();
            let a = old.push(row, &mut fo, &mut eo);
            let b = bank.push(row, &mut fb, &mut eb);
            prop_assert_eq!(a, b, "row {}: produced", i);
            prop_assert_eq!(bits(&fo), bits(&fb), "row {}: filtered", i);
            prop_assert_eq!(&eo, &eb, "row {}: events", i);
        }
        fo.clear();
        fb.clear();
        eo.clear();
        eb.clear();
        let a = old.finish(&mut fo, &mut eo);
        let b = bank.finish(&mut fb, &mut eb);
        prop_assert_eq!(a, b, "finish: rows");
        prop_assert_eq!(bits(&fo), bits(&fb), "finish: filtered");
        prop_assert_eq!(&eo, &eb, "finish: events");
    }
}

/// A centred window flushes several rows at the end, and every lane's events of the whole
/// flush come out together, in lane order — as one detector per lane drained in turn.
#[test]
fn finish_keeps_events_lane_by_lane() {
    let spec = FilterSpec {
        kind: FilterKind::Centered,
        window_frames: 5,
    };
    let p = DetectParams::paper(2, 0.0);
    let (mut old, mut bank) = (Old::new(spec, p, 3), Lanes::new(spec, p, 3));
    // Each lane dips (a key) and peaks (a wall) inside the last frames the flush decides.
    let curve = [5.0, 5.0, 5.0, 4.0, 1.0, 0.0, 3.0, 9.0, 9.5, 2.0, 1.0];
    let (mut f, mut e) = (Vec::new(), Vec::new());
    for (i, _) in curve.iter().enumerate() {
        let row: Vec<f64> = (0..3).map(|l| curve[(i + l) % curve.len()]).collect();
        old.push(&row, &mut f, &mut e);
        bank.push(&row, &mut f, &mut e);
    }
    let (mut fo, mut fb, mut eo, mut eb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    assert_eq!(old.finish(&mut fo, &mut eo), 2);
    assert_eq!(bank.finish(&mut fb, &mut eb), 2);
    assert_eq!(bits(&fo), bits(&fb));
    assert!(
        eo.len() >= 2 && eo.windows(2).any(|w| w[0].lane != w[1].lane),
        "the flush decides events of several lanes: {eo:?}"
    );
    assert!(eo.windows(2).all(|w| w[0].lane <= w[1].lane));
    assert_eq!(eo, eb);
}
