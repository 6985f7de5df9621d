//! A live stream's pose history: a ring of its recent frames' channel values, so a drawing
//! can show the pose at a source time in the past. Only channels that have changed since the
//! stream's first frame take room per frame, at the stream's [`Precision`]; every frame held
//! reads back exactly as pushed. One [`FrameSource`] to the sampler, like a whole motion.

use std::ops::Range;

use crate::core::sampling::FrameSource;

/// How the history stores values. VMC senders send f32, so their frames are kept as f32 —
/// exactly, in half the memory; everything else keeps f64.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F64,
    F32,
}

/// The ring's values: one flat buffer of `cap` rows of the varying channels, at the ring's
/// precision. Row `k % cap` holds frame `k`; a frame is written once, straight from the
/// pushed values, and read back as one contiguous row. Until the ring is full its buffer
/// holds only the rows written (room for the rest reserved, not filled): a new stream's
/// memory is touched as its frames come, not all at its start.
#[derive(Clone)]
enum Store {
    F64(Vec<f64>),
    F32(Vec<f32>),
}

impl Store {
    fn new(precision: Precision, n: usize) -> Store {
        match precision {
            Precision::F64 => Store::F64(vec![0.0; n]),
            Precision::F32 => Store::F32(vec![0.0; n]),
        }
    }

    /// An empty buffer with room for `n` values.
    fn with_capacity(precision: Precision, n: usize) -> Store {
        match precision {
            Precision::F64 => Store::F64(Vec::with_capacity(n)),
            Precision::F32 => Store::F32(Vec::with_capacity(n)),
        }
    }

    fn precision(&self) -> Precision {
        match self {
            Store::F64(..) => Precision::F64,
            Store::F32(..) => Precision::F32,
        }
    }

    /// A value's bits as this store keeps it (the comparison that decides "changed").
    #[inline]
    fn bits(precision: Precision, x: f64) -> u64 {
        match precision {
            Precision::F64 => x.to_bits(),
            Precision::F32 => (x as f32).to_bits() as u64,
        }
    }

    /// Writes `values[c]` for each of `channels` into the row at `base`: over a row held, or
    /// appended when `base` is the buffer's end (the ring still filling).
    #[inline]
    fn write(&mut self, base: usize, values: &[f64], channels: &[Channel]) {
        match self {
            Store::F64(r) if base == r.len() => {
                r.extend(channels.iter().map(|&c| values[c as usize]));
            }
            Store::F32(r) if base == r.len() => {
                r.extend(channels.iter().map(|&c| values[c as usize] as f32));
            }
            Store::F64(r) => {
                let row = &mut r[base..base + channels.len()];
                for (x, &c) in row.iter_mut().zip(channels) {
                    *x = values[c as usize];
                }
            }
            Store::F32(r) => {
                let row = &mut r[base..base + channels.len()];
                for (x, &c) in row.iter_mut().zip(channels) {
                    *x = values[c as usize] as f32;
                }
            }
        }
    }

    /// `out[channels[j]] = row[j]` for the row at `base`.
    #[inline]
    fn read(&self, base: usize, channels: &[Channel], out: &mut [f64]) {
        match self {
            Store::F64(r) => {
                for (&x, &c) in r[base..base + channels.len()].iter().zip(channels) {
                    out[c as usize] = x;
                }
            }
            Store::F32(r) => {
                for (&x, &c) in r[base..base + channels.len()].iter().zip(channels) {
                    out[c as usize] = x as f64;
                }
            }
        }
    }
}

/// A channel's index in a frame, as the history's index lists keep it (half a `usize`: the
/// lists are read on every frame of every stream).
type Channel = u32;

/// Recent frames' channel values. Only channels that have changed since the stream's first
/// frame are kept per frame; the rest are kept once. (A VMC sender sends every bone's local
/// position each frame, but they are its fixed bone offsets: 3 of a bone's 7 values.)
/// When a channel first changes, the ring is rebuilt one channel wider, the frames before
/// holding its first value — so every frame held reads back exactly as pushed.
#[derive(Clone)]
pub struct History {
    ring: Store,
    pub(super) channels: usize,
    /// Channels stored per frame, ascending.
    varying: Vec<Channel>,
    /// The others, ascending.
    constant: Vec<Channel>,
    /// The bits of each `constant` channel's first value as stored (same order), so a push
    /// tells "unchanged" by comparing integers.
    constant_bits: Vec<u64>,
    /// Every channel's value in the first frame (the value of a channel not varying).
    fixed: Vec<f64>,
    /// Index of the oldest frame held.
    first: usize,
    len: usize,
    pub(super) cap: usize,
}

impl History {
    pub fn new(channels: usize, cap_frames: usize, precision: Precision) -> History {
        History {
            ring: Store::new(precision, 0),
            channels,
            varying: Vec::new(),
            constant: (0..channels)
                .map(|c| Channel::try_from(c).expect("a frame of under 2³² channels"))
                .collect(),
            constant_bits: Vec::new(),
            fixed: Vec::new(),
            first: 0,
            len: 0,
            cap: cap_frames.max(2),
        }
    }

    /// Notes what the next push touches (see [`crate::core::Hints`]): the row it writes is
    /// noted where it will be, in the room a filling ring reserved too.
    pub fn hints(&self, h: &mut crate::core::Hints) {
        h.note(&self.constant);
        h.note(&self.constant_bits);
        h.note(&self.varying);
        let w = self.varying.len();
        let at = (self.end() % self.cap) * w;
        match &self.ring {
            Store::F64(r) if at + w <= r.capacity() => h.note_at(r.as_ptr().wrapping_add(at), w),
            Store::F32(r) if at + w <= r.capacity() => h.note_at(r.as_ptr().wrapping_add(at), w),
            _ => {}
        }
    }

    /// Appends one frame (`channels` values; the stream checks the count).
    pub fn push(&mut self, values: &[f64]) {
        debug_assert_eq!(values.len(), self.channels);
        let precision = self.ring.precision();
        if self.fixed.is_empty() {
            self.fixed = values.to_vec();
            self.constant_bits = self
                .constant
                .iter()
                .map(|&c| Store::bits(precision, values[c as usize]))
                .collect();
        }
        // Held-once channels that changed, compared as stored, bit for bit (usually none).
        let changed = self
            .constant
            .iter()
            .zip(&self.constant_bits)
            .any(|(&c, &b)| Store::bits(precision, values[c as usize]) != b);
        if changed {
            let newly: Vec<Channel> = self
                .constant
                .iter()
                .zip(&self.constant_bits)
                .filter(|&(&c, &b)| Store::bits(precision, values[c as usize]) != b)
                .map(|(&c, _)| c)
                .collect();
            self.widen(&newly);
        }
        if self.len == self.cap {
            self.first += 1;
            self.len -= 1;
        }
        let k = self.end();
        let w = self.varying.len();
        self.ring.write((k % self.cap) * w, values, &self.varying);
        self.len += 1;
    }

    /// Makes `newly` varying: a wider ring, every held frame copied over.
    fn widen(&mut self, newly: &[Channel]) {
        let mut varying = self.varying.clone();
        varying.extend_from_slice(newly);
        varying.sort_unstable();
        // A ring still filling holds frames 0..end in rows 0..end, copied in order (so
        // appended); a full one, every row.
        let n = varying.len() * self.cap;
        let mut ring = if self.len == self.cap {
            Store::new(self.ring.precision(), n)
        } else {
            Store::with_capacity(self.ring.precision(), n)
        };
        let mut full = Vec::new();
        for k in self.first..self.end() {
            self.frame_into(k, &mut full);
            ring.write((k % self.cap) * varying.len(), &full, &varying);
        }
        (self.constant, self.constant_bits) = self
            .constant
            .iter()
            .zip(&self.constant_bits)
            .filter(|&(c, _)| !newly.contains(c))
            .map(|(&c, &b)| (c, b))
            .unzip();
        self.varying = varying;
        self.ring = ring;
    }

    /// Bytes of values the ring holds when full.
    pub fn capacity_bytes(&self) -> usize {
        let each = match self.ring.precision() {
            Precision::F64 => 8,
            Precision::F32 => 4,
        };
        self.cap * self.varying.len() * each + self.fixed.len() * 8
    }

    /// Frames pushed so far.
    pub fn end(&self) -> usize {
        self.first + self.len
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        let k = k.clamp(self.first, self.end().saturating_sub(1));
        out.clear();
        out.extend_from_slice(&self.fixed);
        let w = self.varying.len();
        self.ring.read((k % self.cap) * w, &self.varying, out);
    }
}

impl FrameSource for History {
    fn available(&self) -> Range<usize> {
        self.first..self.end()
    }

    fn frame_into(&self, k: usize, out: &mut Vec<f64>) {
        History::frame_into(self, k, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::sampling::{values_at, SampleScratch};

    /// Both precisions hold the same frames through the ring's wrap — f32 exactly when the
    /// values are f32 to begin with — while channels start changing at different frames
    /// (some never): every frame held reads back as pushed, and only changing channels
    /// take room per frame.
    #[test]
    fn history_reads_back_every_frame_as_pushed() {
        let ch = 7;
        let cap = 5;
        let mut h64 = History::new(ch, cap, Precision::F64);
        let mut h32 = History::new(ch, cap, Precision::F32);
        // Channel c is constant until frame 3·c, then changes every frame; channel 6 never.
        let frame = |k: usize| -> Vec<f64> {
            (0..ch)
                .map(|c| {
                    if c == 6 || k < 3 * c {
                        c as f64 * 0.25
                    } else {
                        ((k * ch + c) as f32 * 0.37).sin() as f64
                    }
                })
                .collect()
        };
        for k in 0..23 {
            h64.push(&frame(k));
            h32.push(&frame(k));
            for back in 0..cap.min(k + 1) {
                let (mut a, mut b) = (Vec::new(), Vec::new());
                h64.frame_into(k - back, &mut a);
                h32.frame_into(k - back, &mut b);
                assert_eq!(a, frame(k - back), "f64, frame {} at {k}", k - back);
                assert_eq!(b, frame(k - back), "f32, frame {} at {k}", k - back);
            }
        }
        // Six channels vary; the seventh is held once.
        assert_eq!(h64.varying.len(), 6);
        assert_eq!(h32.capacity_bytes(), cap * 6 * 4 + ch * 8);
        assert_eq!(h64.capacity_bytes(), cap * 6 * 8 + ch * 8);
    }

    /// A new stream's history touches its memory as frames come: until the ring is full its
    /// buffer holds the rows written and only reserves the rest (so a thousand streams
    /// starting together do not each write a zeroed ring of 1.8 s of frames at their start),
    /// and it reads back every frame as pushed while it fills, widens and wraps.
    #[test]
    fn a_filling_history_holds_only_the_rows_written() {
        let (ch, cap) = (4, 50);
        let mut h = History::new(ch, cap, Precision::F32);
        let held = |h: &History| match &h.ring {
            Store::F32(r) => (r.len(), r.capacity()),
            Store::F64(r) => (r.len(), r.capacity()),
        };
        // Channels 0 and 1 change from the second frame, channel 2 from the 30th, 3 never.
        let frame = |k: usize| -> Vec<f64> {
            vec![
                k as f64,
                (k as f32 * 0.3).sin() as f64,
                if k < 30 { 0.5 } else { k as f64 * 0.25 },
                2.0,
            ]
        };
        for k in 0..120 {
            h.push(&frame(k));
            let w = h.varying.len();
            let (len, capacity) = held(&h);
            assert_eq!(len, (k + 1).min(cap) * w, "rows held after frame {k}");
            assert!(
                capacity >= cap * w,
                "room for the whole ring after frame {k}"
            );
            for back in 0..cap.min(k + 1) {
                let mut v = Vec::new();
                h.frame_into(k - back, &mut v);
                assert_eq!(v, frame(k - back), "frame {} at {k}", k - back);
            }
        }
        assert_eq!(h.varying.len(), 3);
    }

    /// The notes taken after a push cover every line the next push writes in the ring
    /// (while the ring fills, in the room it reserved; once full, over the oldest row) and
    /// the lists it reads, at either precision; a push that widens the ring moves it (the
    /// notes are only hints) and the next notes follow.
    #[test]
    fn hints_cover_the_row_the_next_push_writes() {
        for precision in [Precision::F32, Precision::F64] {
            let (ch, cap) = (6, 20);
            let mut h = History::new(ch, cap, precision);
            let frame = |k: usize| -> Vec<f64> {
                let c = |x: f64, from: usize| if k < from { 0.5 } else { x };
                vec![
                    k as f64,
                    c(k as f64 * 0.3, 1),
                    c(-(k as f64), 9),
                    2.0,
                    1.0,
                    0.0,
                ]
            };
            let mut notes = crate::core::Hints::default();
            for k in 0..70 {
                let w_before = h.varying.len();
                h.push(&frame(k));
                let w = h.varying.len();
                if k > 0 && w == w_before {
                    let (at, each) = (
                        (k % cap) * w,
                        if precision == Precision::F64 { 8 } else { 4 },
                    );
                    let row = match &h.ring {
                        Store::F64(r) => r[at..at + w].as_ptr() as usize,
                        Store::F32(r) => r[at..at + w].as_ptr() as usize,
                    };
                    assert!(
                        notes.covers(row, w * each),
                        "{precision:?}: row of frame {k}"
                    );
                    let lists = [
                        (h.varying.as_ptr() as usize, 4 * w),
                        (h.constant.as_ptr() as usize, 4 * h.constant.len()),
                        (h.constant_bits.as_ptr() as usize, 8 * h.constant_bits.len()),
                    ];
                    for (a, bytes) in lists {
                        assert!(notes.covers(a, bytes), "{precision:?}: lists at {k}");
                    }
                }
                notes.clear();
                h.hints(&mut notes);
            }
            assert_eq!(h.varying.len(), 3);
        }
    }

    /// The live history and a whole motion are one frame source to the one sampler: the
    /// same pose at every time the history still holds, on frames, between them and within
    /// a hair of a frame.
    #[test]
    fn history_and_motion_sample_alike() {
        let m = crate::testing::cmu_take();
        let n = 40;
        let mut h = History::new(m.skeleton.channel_count(), n, Precision::F64);
        for f in 0..n {
            h.push(m.frame(f));
        }
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let mut scratch = SampleScratch::default();
        for k in 0..(n - 1) * 4 {
            for eps in [0.0, 1e-12, -1e-12] {
                let t = (k as f64 / 4.0 + eps) * m.frame_time;
                m.values_at(t, &mut a);
                values_at(&h, &m.skeleton, m.frame_time, t, &mut b, &mut scratch);
                assert_eq!(a, b, "t = {t}");
            }
        }
    }
}
