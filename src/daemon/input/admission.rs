//! Stream admission for an input: which sender may hold a stream slot. The input's workers
//! share one count ([`Admission`]), so `limits.max_streams` and
//! `limits.max_streams_per_address` hold for the input as a whole; each worker's [`Gate`]
//! admits a newcomer on that worker, refuses it (counted, logged once per sender), or gives
//! it the slot of a squatter — a stream that has delivered no whole frame for
//! [`EVICT_AFTER`] — of its own or of another worker.
//!
//! Only stream creation and end touch the shared count (a lock held for a few
//! instructions); a datagram of a known stream never does.

use std::collections::{HashMap, HashSet};
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::daemon::config::Limits;
use crate::daemon::input::session::Stream;
use crate::daemon::metrics::Counters;

/// Streams an input's workers hold, in all and per sender IP, and what a worker whose own
/// streams are all delivering frames needs to evict a squatter held by another: the streams
/// that have not yet delivered a whole frame (exact: added at start, dropped at the first
/// frame), each worker's stalled stream as of its last tick, and the slots taken that way.
#[derive(Debug, Default)]
pub(crate) struct Admission {
    inner: Mutex<Held>,
}

#[derive(Debug, Default)]
struct Held {
    total: usize,
    per_ip: HashMap<IpAddr, usize>,
    /// Stream key → (worker, started, sender IP), for streams without a whole frame yet.
    frameless: HashMap<String, (usize, Instant, IpAddr)>,
    /// Per worker: its stream longest without a frame (past `EVICT_AFTER`), at its last tick.
    stalled: Vec<Option<(String, Instant, IpAddr)>>,
    /// Streams whose slot another worker took: key → owning worker, which ends them at its
    /// next tick (they are counted out already).
    taken: HashMap<String, usize>,
}

impl Held {
    fn count_out(&mut self, ip: IpAddr) {
        self.total = self.total.saturating_sub(1);
        if let Some(n) = self.per_ip.get_mut(&ip) {
            *n -= 1;
            if *n == 0 {
                self.per_ip.remove(&ip);
            }
        }
    }
}

impl Admission {
    fn held(&self) -> std::sync::MutexGuard<'_, Held> {
        // A worker that panicked mid-update leaves counts, not broken invariants.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Streams held by every worker of the input.
    fn total(&self) -> usize {
        self.held().total
    }

    /// Streams held from `ip`.
    fn held_from(&self, ip: IpAddr) -> usize {
        self.held().per_ip.get(&ip).copied().unwrap_or(0)
    }

    /// Worker `worker` starts stream `key` from `ip`; `framed` when it has a whole frame.
    fn add(&self, worker: usize, key: &str, ip: IpAddr, now: Instant, framed: bool) {
        let mut h = self.held();
        h.total += 1;
        *h.per_ip.entry(ip).or_insert(0) += 1;
        if !framed {
            h.frameless.insert(key.to_string(), (worker, now, ip));
        }
    }

    /// Stream `key` delivered its first whole frame.
    fn first_frame(&self, key: &str) {
        self.held().frameless.remove(key);
    }

    /// Stream `key` from `ip` ended (unless another worker took its slot, it is counted out).
    fn remove(&self, key: &str, ip: IpAddr) {
        let mut h = self.held();
        h.frameless.remove(key);
        if h.taken.remove(key).is_none() {
            h.count_out(ip);
        }
    }

    /// Worker `worker`'s stalled stream as of now (or none).
    fn publish_stalled(&self, worker: usize, stalled: Option<(String, Instant, IpAddr)>) {
        let mut h = self.held();
        if h.stalled.len() <= worker {
            h.stalled.resize(worker + 1, None);
        }
        h.stalled[worker] = stalled;
    }

    /// For a newcomer on `worker`, whose own streams are all delivering frames: the slot of
    /// another worker's stream that has never delivered a frame (the longest started), else
    /// of another worker's stalled one. Counted out at once; its owner ends it at its next
    /// tick ([`Admission::taken_from`]). Returns the key, or `None` (the newcomer is refused).
    fn take_remote(&self, worker: usize) -> Option<String> {
        let mut h = self.held();
        let frameless = h
            .frameless
            .iter()
            .filter(|(k, v)| v.0 != worker && !h.taken.contains_key(*k))
            .min_by_key(|(_, v)| v.1)
            .map(|(k, v)| (k.clone(), v.0, v.2));
        let pick = frameless.or_else(|| {
            h.stalled
                .iter()
                .enumerate()
                .filter(|(w, _)| *w != worker)
                .filter_map(|(w, s)| s.as_ref().map(|s| (w, s)))
                .filter(|(_, s)| !h.taken.contains_key(&s.0))
                .min_by_key(|(_, s)| s.1)
                .map(|(w, s)| (s.0.clone(), w, s.2))
        });
        let (key, owner, ip) = pick?;
        h.frameless.remove(&key);
        if let Some(s) = h.stalled.get_mut(owner) {
            if s.as_ref().is_some_and(|s| s.0 == key) {
                *s = None;
            }
        }
        h.count_out(ip);
        h.taken.insert(key.clone(), owner);
        Some(key)
    }

    /// The streams of `worker` whose slots another worker took (to end now).
    fn taken_from(&self, worker: usize) -> Vec<String> {
        let h = self.held();
        h.taken
            .iter()
            .filter(|(_, w)| **w == worker)
            .map(|(k, _)| k.clone())
            .collect()
    }
}

/// A stream that has delivered no whole frame for this long (or never has) gives its slot up
/// when the table is full and a new sender needs one: any performer at a plausible rate
/// (2 frames a second and far more) keeps its slot, a squatter does not.
const EVICT_AFTER: Duration = Duration::from_millis(500);

/// Which stream a newcomer takes the slot of when the table is full: of the streams without
/// a whole frame for [`EVICT_AFTER`] (or ever), the one that has gone longest without one
/// (counted from its start if it never delivered one); `None` when every stream is
/// delivering frames (the newcomer is refused).
fn admission_victim<'a, K: 'a>(
    streams: impl IntoIterator<Item = (&'a K, &'a Stream)>,
    now: Instant,
) -> Option<&'a K> {
    streams
        .into_iter()
        .filter_map(|(k, s)| {
            let since = now.saturating_duration_since(s.last_frame.unwrap_or(s.created));
            (s.last_frame.is_none() || since >= EVICT_AFTER).then_some((since, k))
        })
        .max_by_key(|(since, _)| *since)
        .map(|(_, k)| k)
}

/// Sender addresses whose refusal or eviction is logged, at most (a flood from many
/// addresses is counted, not logged line by line).
const MAX_LOGGED_SENDERS: usize = 1024;

/// What [`Gate::admit`] decides for a datagram's stream.
#[derive(Debug, PartialEq, Eq)]
pub(super) enum Admit {
    /// It may have a slot: its own, a free one, or one another worker's squatter gave up.
    Yes,
    /// Refused (counted, and logged once per sender).
    No,
    /// It may have the slot of this worker's stream of that key, which the caller ends
    /// (the eviction is counted and logged already).
    Evict(Arc<str>),
}

/// One worker's side of its input's admission: the count it shares with the input's other
/// workers, its index among them, the limits it admits by (the input's, fixed for the
/// worker's life) and the senders whose refusal or eviction it has logged.
#[derive(Debug)]
pub(crate) struct Gate {
    shared: Arc<Admission>,
    worker: usize,
    /// The input's address, for the log.
    bind: SocketAddr,
    max_streams: usize,
    max_streams_per_address: usize,
    /// Senders whose refusal or eviction has been logged (each once; bounded, see
    /// [`MAX_LOGGED_SENDERS`]).
    pub(super) logged_senders: HashSet<(IpAddr, bool)>,
}

impl Gate {
    /// Worker `worker` of the input bound at `bind`, admitting by `limits` and sharing the
    /// input's count `shared`; nothing logged yet.
    pub(super) fn new(
        shared: Arc<Admission>,
        worker: usize,
        bind: SocketAddr,
        limits: &Limits,
    ) -> Gate {
        Gate {
            shared,
            worker,
            bind,
            max_streams: limits.max_streams,
            max_streams_per_address: limits.max_streams_per_address,
            logged_senders: HashSet::new(),
        }
    }

    /// Whether a datagram for stream `key` from `from` may have a slot, this worker holding
    /// `streams`: its own if it has one; otherwise one within the per-address limit, and a
    /// free one or that of a stream delivering no frames ([`admission_victim`]: this worker's,
    /// which the caller ends, else another worker's, ended there at its next tick); refused
    /// and counted if not.
    pub(super) fn admit(
        &mut self,
        streams: &HashMap<Arc<str>, Stream>,
        key: &str,
        from: SocketAddr,
        now: Instant,
        counters: &Counters,
    ) -> Admit {
        if streams.contains_key(key) {
            return Admit::Yes;
        }
        let per_address = self.max_streams_per_address;
        // Counted over every worker of the input (they share `shared`).
        if per_address < self.max_streams && self.shared.held_from(from.ip()) >= per_address {
            counters.streams_refused.fetch_add(1, Relaxed);
            self.log_sender(
                from.ip(),
                false,
                key,
                "limits.max_streams_per_address reached",
            );
            return Admit::No;
        }
        if self.shared.total() < self.max_streams {
            return Admit::Yes;
        }
        // The table is full: a stream of this worker's that delivers no frames gives its slot
        // up, else one of another worker's (ended there at its next tick).
        let Some(victim) = admission_victim(streams, now).cloned() else {
            if let Some(remote) = self.shared.take_remote(self.worker) {
                counters.streams_evicted.fetch_add(1, Relaxed);
                self.log_sender(
                    from.ip(),
                    true,
                    &remote,
                    "evicted (on another worker): no whole frame for 0.5 s and a new sender needs the slot",
                );
                return Admit::Yes;
            }
            counters.streams_refused.fetch_add(1, Relaxed);
            self.log_sender(
                from.ip(),
                false,
                key,
                "limits.max_streams reached and every stream is delivering frames",
            );
            return Admit::No;
        };
        counters.streams_evicted.fetch_add(1, Relaxed);
        if let Some(v) = streams.get(&victim) {
            let ip = v.origin.ip();
            self.log_sender(
                ip,
                true,
                &victim,
                "evicted: no whole frame for 0.5 s and a new sender needs the slot",
            );
        }
        Admit::Evict(victim)
    }

    /// Logs a refusal (`evicted` false) or an eviction once per sender address; past
    /// [`MAX_LOGGED_SENDERS`] addresses, once more and then no longer (still counted).
    fn log_sender(&mut self, ip: IpAddr, evicted: bool, stream: &str, what: &str) {
        if self.logged_senders.len() > MAX_LOGGED_SENDERS {
            return;
        }
        if self.logged_senders.len() == MAX_LOGGED_SENDERS {
            self.logged_senders
                .insert((IpAddr::from([0, 0, 0, 0]), false));
            tracing::warn!(input = %self.bind, "more senders refused or evicted than are logged; see streams_refused and streams_evicted");
            return;
        }
        if self.logged_senders.insert((ip, evicted)) {
            let action = if evicted {
                "stream evicted"
            } else {
                "stream refused"
            };
            tracing::warn!(input = %self.bind, sender = %ip, stream, limit = self.max_streams, "{action}: {what} (logged once per sender)");
        }
    }

    /// A new stream `s` takes its slot in this worker's `streams` and the input's shared
    /// count (a stream it replaces gives its own up).
    pub(super) fn insert(&self, streams: &mut HashMap<Arc<str>, Stream>, key: Arc<str>, s: Stream) {
        if let Some(old) = streams.remove(&key) {
            self.shared.remove(&key, old.origin.ip());
        }
        self.shared.add(
            self.worker,
            &key,
            s.origin.ip(),
            s.created,
            s.last_frame.is_some(),
        );
        streams.insert(key, s);
    }

    /// Stream `key` delivered its first whole frame.
    pub(super) fn first_frame(&self, key: &str) {
        self.shared.first_frame(key);
    }

    /// Stream `key` from `ip` ended (its slot is given back, unless another worker took it).
    pub(super) fn remove(&self, key: &str, ip: IpAddr) {
        self.shared.remove(key, ip);
    }

    /// The streams of this worker whose slots another worker took: to end now.
    pub(super) fn taken(&self) -> Vec<String> {
        self.shared.taken_from(self.worker)
    }

    /// Tells the input's other workers which of this worker's `streams` has gone longest
    /// without a frame (past [`EVICT_AFTER`]), for a newcomer of theirs to take its slot.
    pub(super) fn publish_stalled(&self, streams: &HashMap<Arc<str>, Stream>, now: Instant) {
        let stalled = streams
            .iter()
            .filter_map(|(k, s)| s.last_frame.map(|t| (k, t, s.origin.ip())))
            .filter(|(_, t, _)| now.saturating_duration_since(*t) >= EVICT_AFTER)
            .min_by_key(|(_, t, _)| *t)
            .map(|(k, t, ip)| (k.to_string(), t, ip));
        self.shared.publish_stalled(self.worker, stalled);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn admission_counts_in_all_and_per_address() {
        let a = Admission::default();
        let (x, y): (IpAddr, IpAddr) = ("127.0.0.2".parse().unwrap(), "10.0.0.1".parse().unwrap());
        let now = Instant::now();
        a.add(0, "x1", x, now, true);
        a.add(0, "x2", x, now, true);
        a.add(1, "y1", y, now, true);
        assert_eq!((a.total(), a.held_from(x), a.held_from(y)), (3, 2, 1));
        a.remove("x1", x);
        a.remove("y1", y);
        assert_eq!((a.total(), a.held_from(x), a.held_from(y)), (1, 1, 0));
        assert!(
            !a.held().per_ip.contains_key(&y),
            "no entry kept for a gone address"
        );
    }

    /// A worker with no squatter of its own takes the slot of another worker's: first one that
    /// never delivered a frame (the oldest), then a published stalled one; never its own, and
    /// never one twice. The slot is counted out at once and only once.
    #[test]
    fn a_worker_takes_another_workers_squatter() {
        let a = Admission::default();
        let ip: IpAddr = "127.0.0.1".parse().unwrap();
        let t0 = Instant::now();
        let ms = |m: u64| t0 + std::time::Duration::from_millis(m);
        a.add(1, "late", ip, ms(20), false);
        a.add(1, "early", ip, ms(10), false);
        a.add(0, "mine", ip, ms(0), false);
        a.add(1, "performer", ip, ms(0), false);
        a.first_frame("performer");
        assert_eq!(a.total(), 4);
        assert_eq!(a.take_remote(0).as_deref(), Some("early"));
        assert_eq!(a.total(), 3);
        assert_eq!(a.take_remote(0).as_deref(), Some("late"));
        assert_eq!(
            a.take_remote(0),
            None,
            "its own and the delivering one are not taken"
        );
        assert_eq!(a.take_remote(1).as_deref(), Some("mine"));
        let mut taken = a.taken_from(1);
        taken.sort();
        assert_eq!(taken, ["early", "late"]);
        // The owner ends them: not counted out a second time.
        a.remove("early", ip);
        a.remove("late", ip);
        a.remove("mine", ip);
        assert_eq!(a.total(), 1);
        // A stalled stream, once published, can be taken too.
        a.publish_stalled(1, Some(("performer".into(), ms(0), ip)));
        assert_eq!(a.take_remote(0).as_deref(), Some("performer"));
        assert_eq!(a.total(), 0);
        assert_eq!(a.take_remote(0), None);
    }
}
