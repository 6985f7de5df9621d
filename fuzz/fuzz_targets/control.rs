//! Fuzzes the live control parser: any datagram, and every value it accepts within bounds.
#![no_main]
use koma::core::signal::Span;
use koma::protocol::control::{parse_datagram, ControlCmd, Request};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for r in parse_datagram(data) {
        if let Ok(Request::Set(cmd)) = r {
            match cmd {
                ControlCmd::Window { span, .. } | ControlCmd::Lookahead { span, .. } => match span {
                    Span::Millis(ms) => assert!(ms > 0.0 && ms <= 2000.0),
                    Span::Frames(n) => assert!((1..=480).contains(&n)),
                },
                ControlCmd::Exposure { on, .. } => assert!((1..=8).contains(&on)),
                ControlCmd::Ease { weight, .. } => assert!((0.0..=1.0).contains(&weight)),
                ControlCmd::Rule { .. } => {}
            }
        }
    }
});
