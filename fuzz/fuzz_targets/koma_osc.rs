//! Fuzzes the decoder of koma's own OSC messages: messages, skeleton text and frame values.
#![no_main]
use koma::protocol::koma_osc::{datagram, parse_hierarchy, read_values, Decoded, KomaMsg};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    datagram(data, usize::MAX, &mut |d| match d {
        Decoded::Message(KomaMsg::Skeleton { hierarchy, .. }) => {
            let _ = parse_hierarchy(hierarchy, "fuzz");
        }
        Decoded::Message(KomaMsg::Frame { values, .. }) => {
            let mut out = Vec::new();
            if read_values(values, values.len() / 8, &mut out) {
                assert!(out.iter().all(|v| v.is_finite()));
            }
        }
        _ => {}
    });
});
