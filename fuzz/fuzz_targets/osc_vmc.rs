//! Fuzzes the OSC walker and the VMC assembler: never a panic, frames only of finite values.
#![no_main]
use koma::protocol::vmc::{Assembled, Assembler};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut asm = Assembler::new(64);
    asm.datagram(data, usize::MAX, &mut |e| match e {
        Assembled::Frame(a) => {
            assert!(a.pos.iter().all(|p| p.is_finite()));
            assert!(a.rot.iter().all(|q| q.is_finite()));
        }
        Assembled::Message { message, .. } => {
            let _ = message.args().count();
        }
        _ => {}
    });
    asm.flush(&mut |_| {});
});
