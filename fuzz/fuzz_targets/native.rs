//! Fuzzes the koma native decoder: messages, skeleton text and frame values.
#![no_main]
use koma::protocol::native::{decode, parse_hierarchy, read_values, NativeMsg};
use koma::protocol::osc::{walk, Message, Visitor};
use libfuzzer_sys::fuzz_target;

struct V;

impl<'a> Visitor<'a> for V {
    fn message(&mut self, m: Message<'a>) {
        match decode(&m) {
            Ok(NativeMsg::Skeleton { hierarchy, .. }) => {
                let _ = parse_hierarchy(hierarchy, "fuzz");
            }
            Ok(NativeMsg::Frame { values, .. }) => {
                let mut out = Vec::new();
                if read_values(values, values.len() / 8, &mut out) {
                    assert!(out.iter().all(|v| v.is_finite()));
                }
            }
            _ => {}
        }
    }
    fn malformed(&mut self, _: &'static str) {}
}

fuzz_target!(|data: &[u8]| {
    walk(data, &mut V);
});
