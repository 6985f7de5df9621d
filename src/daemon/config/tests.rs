//! The configuration's unit tests: host names resolved, routing, the defaults' one home (an
//! empty file, `config/koma.toml` and [`Config::default`] agree), choices spelt as their
//! enums name them, and errors collected and named.

use super::*;
use crate::core::detect::Rule;
use crate::core::pipeline::PartKeySource;
use crate::core::signal::FilterKind;

/// A bind or target may name a host as `koma replay --to` does: `localhost:39541` is
/// 127.0.0.1:39541; a name that resolves to nothing is an error naming the key.
#[test]
fn localhost_binds_and_targets_resolve() {
    let c = Config::from_toml(
            "[[inputs]]\ntype = \"vmc\"\nbind = \"localhost:39641\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"LOCALHOST:39639\"\n",
        )
        .unwrap();
    assert_eq!(c.inputs[0].bind, "127.0.0.1:39641".parse().unwrap());
    let e = Config::from_toml("[[inputs]]\ntype = \"vmc\"\nbind = \"no-such-host.invalid:1\"\n")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bind") && e.contains("no-such-host.invalid"),
        "{e}"
    );
}

#[test]
fn the_two_performer_example_routes_each_input_to_its_own_avatar() {
    let c = Config::from_toml(include_str!("../../../config/two-performers.toml")).unwrap();
    assert_eq!(c.inputs.len(), 2);
    // outputs 0 and 1 are the avatars, 2 the events of both.
    assert!(c.routes(0, 0) && !c.routes(0, 1));
    assert!(!c.routes(1, 0) && c.routes(1, 1));
    assert!(c.routes(2, 0) && c.routes(2, 1));
}

/// Every default has one home: an empty file (or one with only comments) is exactly
/// the default configuration.
#[test]
fn an_empty_file_is_the_default_configuration() {
    assert_eq!(Config::from_toml("").unwrap(), Config::default_config());
    assert_eq!(
        Config::from_toml("# nothing said\n\n").unwrap(),
        Config::default()
    );
    // Each section left empty is its default too.
    let c = Config::from_toml("[pipeline]\n[limits]\n[control]\n[web]\n").unwrap();
    assert_eq!(c, Config::default());
}

/// `config/koma.toml` states the defaults: read, it is the default configuration; the
/// further outputs it shows commented out ("the values shown are their defaults") are,
/// uncommented, each its kind's default.
#[test]
fn the_shipped_file_agrees_with_the_defaults() {
    assert_eq!(Config::from_toml(DEFAULT_TOML).unwrap(), Config::default());
    let tail = &DEFAULT_TOML[DEFAULT_TOML.find("# Further outputs").unwrap()..];
    let shown: String = tail
        .lines()
        .filter_map(|l| l.strip_prefix("# "))
        .filter(|l| {
            *l == "[[outputs]]"
                || l.split_once(" = ")
                    .is_some_and(|(k, _)| k.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    let c = Config::from_toml(&shown).unwrap_or_else(|e| panic!("{e}\n{shown}"));
    let kinds: Vec<SinkKind> = c.outputs.iter().map(Sink::kind).collect();
    assert_eq!(kinds, [SinkKind::Events, SinkKind::Bvh, SinkKind::Jsonl]);
    for o in &c.outputs {
        assert_eq!(*o, Sink::new(o.kind()), "{shown}");
    }
}

/// A choice has one spelling, its enum's: the TOML reads it, errors list it, the log
/// and the serialized configuration write it.
#[test]
fn choices_are_spelt_as_their_enums_name_them() {
    fn same<T: clap::ValueEnum + Serialize>() {
        for v in T::value_variants() {
            let serde = serde_json::to_value(v).unwrap();
            assert_eq!(serde.as_str(), Some(word(v).as_str()));
        }
    }
    same::<Rule>();
    same::<FilterKind>();
    same::<crate::core::signal::SpeedKind>();
    same::<PartKeySource>();
    same::<InputKind>();
    same::<SendMode>();
    same::<Passthrough>();
    same::<SinkKind>();
    assert_eq!(InputKind::KomaOsc.to_string(), "koma");
    assert_eq!(SendMode::EveryFrame.to_string(), "every-frame");
    let e = Config::from_toml(
            "[pipeline]\nrule = \"strict\"\n[[inputs]]\nbind = \"127.0.0.1:1\"\n[[outputs]]\ntype = \"osc\"\n",
        )
        .unwrap_err();
    assert_eq!(
        e.0,
        [
            "pipeline.rule: expected one of paper, koma, found \"strict\"",
            "inputs[0].type: missing (one of vmc, koma)",
            "outputs[0].type: expected one of vmc, events, bvh, jsonl, found \"osc\"",
        ]
    );
}

#[test]
fn default_is_valid() {
    let c = Config::default_config();
    assert_eq!(c.inputs.len(), 2);
    assert_eq!(c.outputs.len(), 1);
    assert_eq!(c.pipeline.delay_ms, 125.0);
    assert_eq!(c.inputs[0].receive_buffer, settings::inputs::RECEIVE_BUFFER);
    // The receive buffer in KiB, within bounds.
    let c = Config::from_toml("[[inputs]]\ntype = \"vmc\"\nreceive_buffer_kib = 4096\n").unwrap();
    assert_eq!(c.inputs[0].receive_buffer, 4 << 20);
    let e = Config::from_toml("[[inputs]]\ntype = \"vmc\"\nreceive_buffer_kib = 1\n").unwrap_err();
    assert!(
        e.0[0].contains("inputs[0].receive_buffer_kib: expected 64 to"),
        "{:?}",
        e.0
    );
}

/// `control.allow` and an input's `allow` are read alike: IP addresses, each entry that
/// is not one named.
#[test]
fn allow_lists_take_ip_addresses_and_name_what_is_not_one() {
    let c = Config::from_toml(
            "[control]\nallow = [\"192.0.2.1\", \"::1\"]\n[[inputs]]\ntype = \"vmc\"\nallow = [\"10.0.0.2\"]\n",
        )
        .unwrap();
    let ip = |s: &str| s.parse::<IpAddr>().unwrap();
    assert_eq!(c.control.allow, vec![ip("192.0.2.1"), ip("::1")]);
    assert_eq!(c.inputs[0].allow, vec![ip("10.0.0.2")]);
    let e = Config::from_toml(
            "[control]\nallow = [\"192.0.2.1\", \"nobody\"]\n[[inputs]]\ntype = \"koma\"\nallow = [3]\n",
        )
        .unwrap_err();
    assert_eq!(
        e.0,
        vec![
            "control.allow[1]: not an IP address: \"nobody\"",
            "inputs[0].allow[0]: not an IP address: 3"
        ]
    );
}

/// A misspelt key is named with the key it was probably meant to be.
#[test]
fn an_unknown_key_near_a_known_one_says_did_you_mean() {
    let e =
        Config::from_toml("[pipeline]\ndelya = \"300ms\"\n[limits]\nmax_stream = 4\n").unwrap_err();
    let all = e.0.join("\n");
    assert!(
        all.contains("pipeline.delya: unknown key (did you mean `delay`?"),
        "{all}"
    );
    assert!(
        all.contains("limits.max_stream: unknown key (did you mean `max_streams`?"),
        "{all}"
    );
}

#[test]
fn errors_are_collected_and_named() {
    let e = Config::from_toml(
        r#"
            bogus = 1
            [pipeline]
            delay = 4
            colour = "red"
            [[outputs]]
            type = "vmc"
            [[outputs]]
            type = "vmc"
            target = "localhost:abc"
            "#,
    )
    .unwrap_err();
    let all = e.0.join("\n");
    assert!(all.contains("bogus: unknown key"), "{all}");
    assert!(
        all.contains("pipeline.colour: unknown key (expected"),
        "{all}"
    );
    assert!(
        all.contains("outputs[1].target: not a socket address: \"localhost:abc\""),
        "{all}"
    );
    assert!(
        all.contains("pipeline.delay: give the output delay as a duration"),
        "{all}"
    );
    assert_eq!(e.0.len(), 4, "{all}");
    // Keys from the joints need the filter, lookahead, gap and an exposure.
    let e =
        Config::from_toml("[pipeline]\npart_keys = \"joints\"\ndelay = \"250ms\"\n").unwrap_err();
    assert!(e.0[0].contains("less than the filter delay"), "{:?}", e.0);
    // Every stream keeps time at its own delay: D, or its rate's floor.
    let c = Config::default_config();
    assert_eq!(c.pipeline.delay_ms, settings::OUTPUT_DELAY_MS);
    for r in c.pipeline.per_rate() {
        assert!(r.stops.on_time, "{}", r.describe());
        assert!(
            r.delay_ms >= c.pipeline.delay_ms && r.delay_ms <= 250.0 + 1e-6,
            "{}",
            r.describe()
        );
        assert_eq!(
            r.raised,
            r.delay_ms > c.pipeline.delay_ms,
            "{}",
            r.describe()
        );
    }
}
