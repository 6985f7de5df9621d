//! The kernel: synchronous, deterministic, no sockets, no clocks and no files (time is data
//! carried by frames). Nothing here depends on a driver (`offline`, `daemon`, `cli`).
//!
//! - [`skeleton`]: joints, channel layout, poses, Euler ↔ quaternion, forward kinematics.
//! - [`signal`]: per-joint speed and the low-pass filters behind one small trait.
//! - [`turns`]: every joint's turn from one frame to the next, four at a time where the
//!   CPU allows, bit for bit the scalar one.
//! - [`extremes`]: where a part's path turns (the far end of a punch, a foot at contact):
//!   the limb points' path in the heading frame, the finder's corner and the judge's turn.
//! - [`detect`]: the streaming key/wall detector over a lookahead ring buffer.
//! - [`lanes`]: the joint keyer's lanes as one bank — every joint's filter and detector
//!   state struct-of-arrays, so a frame touches a few contiguous rows.
//! - [`joint_keyer`]: the paper's per-joint keyer (speed → filter → detector) for a set of joints.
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
//! [`Hints`] are where a stream's next frame will read and write, noted after its last one
//! and asked into cache ([`Hints::prefetch`]) before the next: with a thousand streams their state
//! is never in cache when a frame comes.

pub mod detect;
pub mod extremes;
pub mod joint_keyer;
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

/// A cache line's size on the targets koma runs on.
const LINE: usize = 64;

#[inline]
fn prefetch_lines(start: usize, lines: usize) {
    #[cfg(target_arch = "x86_64")]
    for i in 0..lines {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
        // SAFETY: a prefetch never faults and changes no memory, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T1>((start + i * LINE) as *const i8) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (start, lines);
}

/// Where a stream's next frame will read and write, noted while its state is at hand (just
/// after its last frame): [`Hints::prefetch`] asks it all into cache without following a
/// pointer of the state's own. With a thousand streams, asking a stream's state for the
/// next datagram by walking it (a map, its struct, the vectors it points to, theirs) waited
/// on one cold line after another, ~9 % of the machine at 1000 performers (`perf`,
/// docs/perf/2026-12-21.md); the notes are one short contiguous list.
///
/// A note is an address: stale ones (a vector grown since, a stream gone) only cost a
/// useless hint, never a fault or a wrong result.
#[derive(Debug, Default, Clone)]
pub struct Hints {
    /// Each a run of lines: its first line's address (low 48 bits) and how many (high 16).
    runs: Vec<u64>,
}

impl Hints {
    /// Forgets every note (before noting a stream's next frame afresh).
    pub fn clear(&mut self) {
        self.runs.clear();
    }

    pub fn is_empty(&self) -> bool {
        self.runs.is_empty()
    }

    /// Notes the lines `s` spans (up to 65,535 of them; none for an empty slice or one past
    /// the 48-bit addresses of user space).
    pub fn note<T>(&mut self, s: &[T]) {
        self.note_at(s.as_ptr(), s.len());
    }

    /// Notes the lines `n` values of `T` from `p` would span: an address only, never read
    /// (the room a vector reserved but has not filled, say).
    pub fn note_at<T>(&mut self, p: *const T, n: usize) {
        let bytes = n.saturating_mul(std::mem::size_of::<T>());
        let start = p as usize & !(LINE - 1);
        if bytes == 0 || start as u64 >> 48 != 0 {
            return;
        }
        let lines = (p as usize)
            .saturating_add(bytes)
            .saturating_sub(start)
            .div_ceil(LINE);
        self.runs
            .push(start as u64 | (lines.min(0xffff) as u64) << 48);
    }

    /// Notes the lines `x` spans.
    pub fn note_value<T>(&mut self, x: &T) {
        self.note(std::slice::from_ref(x));
    }

    /// Notes a ring's two ends (its oldest and newest elements' lines), where a stream pushes
    /// and pops.
    pub fn note_ends<T>(&mut self, q: &std::collections::VecDeque<T>) {
        for x in [q.front(), q.back()].into_iter().flatten() {
            self.note_value(x);
        }
    }

    /// Asks the CPU to bring every noted line into cache, so a later read or write does not
    /// wait for memory. A hint only: no effect on what any code computes; nothing on targets
    /// without a prefetch instruction.
    ///
    /// The hint is T1 (the second-level cache and out): the next stream's state is asked for
    /// a whole frame ahead, ~300 lines, and with T0 it pushed the frame being handled out of
    /// the first level (measured: the input path at 1000 senders 10.5–13.9 µs a frame with
    /// T0, 9.5–13.4 with T1, docs/perf/2026-12-21.md).
    #[inline]
    pub fn prefetch(&self) {
        for &r in &self.runs {
            prefetch_lines((r & ((1 << 48) - 1)) as usize, (r >> 48) as usize);
        }
    }

    /// The noted runs: first line's address and line count.
    pub fn runs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.runs
            .iter()
            .map(|&r| ((r & ((1 << 48) - 1)) as usize, (r >> 48) as usize))
    }

    /// Whether every line of the `bytes` from address `a` is noted (the tests' question).
    #[cfg(test)]
    pub(crate) fn covers(&self, a: usize, bytes: usize) -> bool {
        (a & !(LINE - 1)..a + bytes).step_by(LINE).all(|line| {
            self.runs()
                .any(|(start, n)| (start..start + LINE * n).contains(&line))
        })
    }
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
        let mut h = super::Hints::default();
        h.note::<u8>(&[]);
        h.note(&v[..1]);
        h.note(&v[3..997]);
        h.note(&[[0f64; 3]; 7]);
        h.prefetch();
        assert_eq!(v, (0..1000).collect::<Vec<u64>>());
    }

    /// Notes are the lines a slice spans — its first line to its last, whatever its
    /// alignment — one run a slice; a ring's ends are its oldest and newest elements' lines;
    /// nothing for empty slices or rings; asking the lines in changes nothing.
    #[test]
    fn hints_note_the_lines_a_slice_spans() {
        let v: Vec<u8> = (0..=255).cycle().take(1000).collect();
        let line = |p: *const u8| p as usize & !63;
        let mut h = super::Hints::default();
        h.note::<u8>(&[]);
        assert!(h.is_empty());
        h.note(&v[..1]);
        h.note(&v[3..997]);
        // 2 bytes across a line's end: two lines.
        let cross = 64 - (v.as_ptr() as usize % 64) + 63;
        h.note(&v[cross..cross + 2]);
        let runs: Vec<(usize, usize)> = h.runs().collect();
        let span = |a: usize, b: usize| (line(&v[b - 1]) - line(&v[a])) / 64 + 1;
        assert_eq!(
            runs,
            [
                (line(&v[0]), 1),
                (line(&v[3]), span(3, 997)),
                (line(&v[cross]), 2)
            ]
        );
        let mut q: std::collections::VecDeque<f64> = std::collections::VecDeque::with_capacity(8);
        h.clear();
        h.note_ends(&q);
        assert!(h.is_empty());
        for x in 1..=20 {
            q.push_back(x as f64);
            if q.len() > 6 {
                q.pop_front();
            }
        }
        h.note_ends(&q);
        let ends = [q.front().unwrap(), q.back().unwrap()];
        let want: Vec<(usize, usize)> = ends
            .iter()
            .map(|x| {
                let p = *x as *const f64 as usize;
                (p & !63, (p + 8 - (p & !63)).div_ceil(64))
            })
            .collect();
        assert_eq!(h.runs().collect::<Vec<_>>(), want);
        h.prefetch();
        assert_eq!(q, [15.0, 16.0, 17.0, 18.0, 19.0, 20.0]);
        assert_eq!(v, (0..=255).cycle().take(1000).collect::<Vec<u8>>());
    }
}
