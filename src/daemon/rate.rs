//! The daemon's one rate limiter, `PerSecond`: at most so much of each of a few kinds of
//! thing in each one-second window. Control rations pipeline restarts with it, a koma stream
//! its new skeletons (`input::churn::SkeletonChanges`), a VMC sender its pass-through
//! datagrams and bytes.

use std::time::{Duration, Instant};

/// At most `max[k]` of kind `k` in each one-second window (a window starts at the first take
/// a second or more after the last one started). A take counts against every kind at once and
/// goes through only if each has room for it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PerSecond<const N: usize = 1> {
    window_start: Instant,
    used: [usize; N],
    max: [usize; N],
}

impl<const N: usize> PerSecond<N> {
    /// A first window starting at `now`.
    pub(crate) fn new(max: [usize; N], now: Instant) -> PerSecond<N> {
        PerSecond {
            window_start: now,
            used: [0; N],
            max,
        }
    }

    /// Whether `amounts` (one per kind) may happen at `now`; if so they are taken.
    pub(crate) fn take_all(&mut self, now: Instant, amounts: [usize; N]) -> bool {
        if now.duration_since(self.window_start) >= Duration::from_secs(1) {
            *self = PerSecond::new(self.max, now);
        }
        let fits = (0..N).all(|k| self.used[k] + amounts[k] <= self.max[k]);
        if fits {
            for (used, a) in self.used.iter_mut().zip(amounts) {
                *used += a;
            }
        }
        fits
    }
}

impl PerSecond {
    /// Whether one more may happen at `now` (and takes it).
    pub(crate) fn take(&mut self, now: Instant) -> bool {
        self.take_all(now, [1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_most_max_a_second_then_a_new_window() {
        let t = Instant::now();
        let mut b = PerSecond::new([4], t);
        assert_eq!((0..100).filter(|_| b.take(t)).count(), 4);
        assert!(!b.take(t + Duration::from_millis(999)));
        assert!(b.take(t + Duration::from_secs(1)));
    }

    /// Two kinds (datagrams and bytes): a take that one kind has no room for is refused
    /// whole, and takes nothing of the other.
    #[test]
    fn every_kind_must_have_room() {
        let t = Instant::now();
        let mut b = PerSecond::new([3, 100], t);
        assert!(b.take_all(t, [1, 60]));
        assert!(!b.take_all(t, [1, 41]));
        assert!(b.take_all(t, [1, 40]));
        assert!(b.take_all(t, [1, 0]));
        assert!(!b.take_all(t, [1, 0]));
        assert!(b.take_all(t + Duration::from_secs(1), [1, 100]));
    }
}
