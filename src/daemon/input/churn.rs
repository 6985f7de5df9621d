//! How often a koma stream may change its skeleton or start again ([`SkeletonChanges`]):
//! each is a new take (and a pair of recordings), so a sender flipping skeletons or
//! sequence numbers makes its first few takes and no more.

use std::time::{Duration, Instant};

use crate::daemon::rate::PerSecond;

/// New skeletons a koma stream may have in a second (more are refused).
pub(crate) const SKELETON_CHANGES_PER_S: usize = 4;

/// A sender that went over [`SKELETON_CHANGES_PER_S`] has its changes refused until it has
/// asked for one skeleton this long.
pub(crate) const CHURN_QUIET: Duration = Duration::from_secs(1);

/// A koma stream's new skeletons (each a new take, and a pair of recordings): at most
/// [`SKELETON_CHANGES_PER_S`] in a second. A sender over that is churning: every change is
/// refused until it has asked for the same skeleton for [`CHURN_QUIET`] (a sender that
/// flips skeletons every frame makes the first few takes and no more, however long it
/// goes on; a per-second budget alone let it make four takes a second forever). Carried from
/// a stream to the one its change starts, and kept a while for a stream id that ended (an
/// end and a new skeleton is a change too).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SkeletonChanges {
    window: PerSecond,
    churning: bool,
    /// The skeleton last asked for (a hash of its text) and since when.
    wanted: u64,
    wanted_since: Instant,
}

impl SkeletonChanges {
    pub(crate) fn new(now: Instant) -> SkeletonChanges {
        SkeletonChanges {
            window: PerSecond::new([SKELETON_CHANGES_PER_S], now),
            churning: false,
            wanted: 0,
            wanted_since: now,
        }
    }

    /// The sender asked for `hierarchy` at `now` (its stream's own, or another): a sender
    /// flipping between two skeletons keeps changing what it asks for even though every
    /// other message names the skeleton it has.
    pub(crate) fn asked(&mut self, hierarchy: &str, now: Instant) {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        hierarchy.hash(&mut h);
        let wanted = h.finish();
        if wanted != self.wanted {
            self.wanted = wanted;
            self.wanted_since = now;
        }
    }

    /// Whether the stream may start again on its skeleton at `now` (its sequence numbers
    /// went back: a new take, as a change is). A refused restart keeps the sender churning:
    /// it must stop restarting for [`CHURN_QUIET`] before the next is taken.
    pub(crate) fn restart(&mut self, now: Instant) -> bool {
        if self.churning && now.saturating_duration_since(self.wanted_since) < CHURN_QUIET {
            self.wanted_since = now;
            return false;
        }
        self.churning = false;
        self.wanted_since = now;
        if self.window.take(now) {
            true
        } else {
            self.churning = true;
            false
        }
    }

    /// Whether the stream may change to `hierarchy` at `now` (and takes the change).
    pub(crate) fn take(&mut self, hierarchy: &str, now: Instant) -> bool {
        self.asked(hierarchy, now);
        if self.churning {
            if now.saturating_duration_since(self.wanted_since) < CHURN_QUIET {
                return false;
            }
            self.churning = false;
        }
        if self.window.take(now) {
            true
        } else {
            self.churning = true;
            false
        }
    }
}
