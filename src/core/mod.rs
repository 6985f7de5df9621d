//! The kernel: synchronous, deterministic, no sockets, no clocks and no files (time is data
//! carried by frames). Nothing here depends on a driver (`offline`, `daemon`, `cli`).
//!
//! - [`skeleton`]: joints, channel layout, poses, Euler ↔ quaternion, forward kinematics.
//! - [`signal`]: per-joint speed and the low-pass filters behind one small trait.
//! - [`turns`]: every joint's turn from one frame to the next, four at a time where the
//!   CPU allows, bit for bit the scalar one.
//! - [`detect`]: the streaming key/wall detector over a lookahead ring buffer.
//! - [`lanes`]: the joint keyer's lanes as one bank — every joint's filter and detector
//!   state struct-of-arrays, so a frame touches a few contiguous rows.
//! - [`keys`]: key-detection settings and their resolution for one stream's frame time.
//! - [`parts`]: which joints move together (部分アニメ) and per-key timing overrides.
//! - [`timing`]: the drawing grid, spacing (tsume) and the streaming slot planner.
//! - [`pipeline`]: one performer's state machine — frames in; joint keys, part keys and
//!   drawings out — with per-part animation and timing overrides.
//! - [`sampling`]: the pose at a source time over any frame source, and the frames that
//!   held drawings make (one implementation for the bake and the live stream).
//! - [`settings`]: every default as a named constant and the one check of each bounded
//!   value (for the command line, the TOML configuration and live control).
//! - [`stops`]: where a part stops — two views, four time scales, the batch rule (the judge
//!   of `koma score`) and the streaming finder the pipeline keys on.
//! - [`stream`]: a live stream's core — pose history and the limited output, frame by frame.
//!
//! [`prefetch`] is a hint a stream's state gives the CPU before its next frame: with a
//! thousand streams their state is never in cache when a frame comes.

pub mod detect;
pub mod keys;
pub mod lanes;
pub mod parts;
pub mod pipeline;
pub mod sampling;
pub mod settings;
pub mod signal;
pub mod skeleton;
pub mod stops;
pub mod stream;
pub mod timing;
pub mod turns;

/// Asks the CPU to bring `s` into cache (every 64-byte line of it), so a later read or write
/// does not wait for memory. A hint only: no effect on what any code computes; nothing on
/// targets without a prefetch instruction.
///
/// The hint is T1 (the second-level cache and out): the next stream's state is asked for a
/// whole frame ahead, ~200 lines, and with T0 it pushed the frame being handled out of the
/// first level (measured: the input path at 1000 senders 10.5–13.9 µs a frame with T0,
/// 9.5–13.4 with T1, README "Performance").
#[inline]
pub fn prefetch<T>(s: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
        let p = s.as_ptr() as *const i8;
        let bytes = std::mem::size_of_val(s);
        let mut o = 0;
        while o < bytes {
            // SAFETY: a prefetch never faults and changes no memory; the address is within
            // (or one line short of the end of) a live slice.
            unsafe { _mm_prefetch::<_MM_HINT_T1>(p.wrapping_add(o)) };
            o += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = s;
}

/// [`prefetch`] of a ring's two ends (its oldest and newest elements' lines), where a
/// stream pushes and pops.
#[inline]
pub fn prefetch_ends<T>(q: &std::collections::VecDeque<T>) {
    for x in [q.front(), q.back()].into_iter().flatten() {
        prefetch(std::slice::from_ref(x));
    }
}

/// The unit tests' real capture: the bundled CMU take (tests/data/cmu_131_01.bvh).
#[cfg(test)]
pub(crate) fn cmu_take() -> crate::bvh::Motion {
    crate::bvh::read_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/cmu_131_01.bvh"
    ))
    .unwrap()
}

/// The unit tests' random numbers: xorshift64 (13, 7, 17), the same sequence for a seed on
/// every run and machine.
#[cfg(test)]
pub(crate) struct XorShift(pub u64);

#[cfg(test)]
impl XorShift {
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// Uniform in [0, 1), 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    /// A hint on any slice — empty, shorter than a line, not line-aligned, of any element
    /// type — neither faults nor changes it.
    #[test]
    fn prefetch_is_a_hint_on_any_slice() {
        let v: Vec<u64> = (0..1000).collect();
        super::prefetch::<u8>(&[]);
        super::prefetch(&v[..1]);
        super::prefetch(&v[3..997]);
        super::prefetch(&[[0f64; 3]; 7]);
        assert_eq!(v, (0..1000).collect::<Vec<u64>>());
        // A ring's ends: empty, one element, and wrapped around its buffer.
        let mut q: std::collections::VecDeque<f64> = std::collections::VecDeque::with_capacity(8);
        super::prefetch_ends(&q);
        q.push_back(1.0);
        super::prefetch_ends(&q);
        for x in 2..=20 {
            q.push_back(x as f64);
            if q.len() > 6 {
                q.pop_front();
            }
        }
        super::prefetch_ends(&q);
        assert_eq!(q, [15.0, 16.0, 17.0, 18.0, 19.0, 20.0]);
    }
}
