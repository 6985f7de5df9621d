//! Fuzzes the OSC walker and the VMC assembler: never a panic, frames only of finite values.
#![no_main]
use koma::protocol::osc::{walk, Message, Visitor};
use koma::protocol::vmc::Assembler;
use libfuzzer_sys::fuzz_target;

struct V(Assembler);

impl<'a> Visitor<'a> for V {
    fn message(&mut self, m: Message<'a>) {
        let _ = m.args().count();
        self.0.message(&m, &mut |a| {
            assert!(a.pos.iter().all(|p| p.is_finite()));
            assert!(a.rot.iter().all(|q| q.is_finite()));
        });
    }
    fn bundle_end(&mut self, depth: usize) {
        if depth == 0 {
            self.0.bundle_end(&mut |_| {});
        }
    }
    fn malformed(&mut self, _: &'static str) {}
}

fuzz_target!(|data: &[u8]| {
    let mut v = V(Assembler::new(64));
    walk(data, &mut v);
    v.0.flush(&mut |_| {});
});
