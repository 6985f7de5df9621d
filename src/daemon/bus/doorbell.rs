//! A doorbell for an output thread that sleeps to deadlines of its own (the VMC sender): it
//! publishes when it will wake by itself, and the inputs wake it only for an event needed
//! before then.
//!
//! Waiting in the channel instead (`crossbeam_channel::Receiver::recv_deadline`) spins and
//! yields before it parks — about 130 spin-loop hints and four `sched_yield` calls each time
//! the queue is empty — and every queued event wakes the thread (a futex wake from the input
//! worker that queued it). With poses due D (hundreds of milliseconds) after they are
//! queued, nearly every wake-up was for nothing: at a hundred blasting senders that spin was
//! a quarter of a core. Here the thread parks (`std::thread::park_timeout`, the same futex
//! wait), and an input that queues an event due after the thread's published wake-up does
//! not ring at all: the thread takes the event when it wakes anyway.
//!
//! No wake-up is lost: the thread publishes its deadline and then looks at the queue; an
//! input queues and then reads the deadline; a fence between the two steps on each side
//! means at least one of them sees the other's.

use std::sync::atomic::{fence, AtomicU64, Ordering::SeqCst};
use std::sync::{Arc, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// When an output thread needs to see an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Needed {
    /// At once (it goes out as soon as it is seen).
    Now,
    /// It goes out at this instant.
    At(Instant),
    /// Whenever the thread next wakes (it only changes bookkeeping).
    Later,
}

/// Shared by the waiting thread and the inputs that queue for it.
#[derive(Debug)]
pub(crate) struct Doorbell {
    thread: OnceLock<Thread>,
    base: Instant,
    /// How long before an event's instant the thread wants to be awake (it spins the rest).
    lead: Duration,
    /// When the thread wakes by itself, in nanoseconds after `base` (`u64::MAX`: only when
    /// rung).
    wake_by: AtomicU64,
}

impl Doorbell {
    /// A doorbell for a thread that wants to wake `lead` before what it has to send.
    pub(crate) fn new(lead: Duration) -> Arc<Doorbell> {
        Arc::new(Doorbell {
            thread: OnceLock::new(),
            base: Instant::now(),
            lead,
            // Until the thread first waits, every event rings (a no-op until it attaches).
            wake_by: AtomicU64::new(u64::MAX),
        })
    }

    /// The calling thread is the one that waits (called once, before its first look at
    /// the queue).
    pub(crate) fn attach(&self) {
        let _ = self.thread.set(std::thread::current());
    }

    fn ns(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.base).as_nanos() as u64
    }

    /// Whether an event needed `needed` must wake a thread that wakes by itself at
    /// `wake_by` (in [`Doorbell::ns`]).
    fn must_ring(&self, needed: Needed, wake_by: u64) -> bool {
        match needed {
            Needed::Now => true,
            Needed::At(at) => self.ns(at.checked_sub(self.lead).unwrap_or(at)) < wake_by,
            Needed::Later => false,
        }
    }

    /// An input queued an event needed `needed`: wakes the thread if it would sleep past
    /// that. Call after the event is in the queue.
    pub(crate) fn queued(&self, needed: Needed) {
        fence(SeqCst);
        if self.must_ring(needed, self.wake_by.load(SeqCst)) {
            self.ring();
        }
    }

    /// Wakes the thread (if it sleeps; otherwise its next wait returns at once).
    pub(crate) fn ring(&self) {
        if let Some(t) = self.thread.get() {
            t.unpark();
        }
    }

    /// The waiting thread: sleeps until `deadline` (`None`: until rung) unless `pending`
    /// — asked after the deadline is published — says the queue already holds something.
    /// May return early (a ring meant for an earlier wait); the caller looks again.
    pub(crate) fn wait(&self, deadline: Option<Instant>, pending: impl FnOnce() -> bool) {
        self.wake_by
            .store(deadline.map_or(u64::MAX, |d| self.ns(d)), SeqCst);
        fence(SeqCst);
        if pending() {
            return;
        }
        match deadline {
            Some(d) => {
                let now = Instant::now();
                if d > now {
                    std::thread::park_timeout(d - now);
                }
            }
            None => std::thread::park(),
        }
    }
}

/// An input's side of a doorbell: rings when queued events need it, and once more when
/// dropped (the last one's drop is the queue's end, which the thread must see).
#[derive(Clone, Debug)]
pub(crate) struct Ringer(pub(crate) Arc<Doorbell>);

impl Drop for Ringer {
    fn drop(&mut self) {
        self.0.ring();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only an event needed before the thread's own wake-up (less the lead) rings.
    #[test]
    fn only_an_event_needed_before_the_wake_up_rings() {
        let lead = Duration::from_micros(150);
        let bell = Doorbell::new(lead);
        let t = bell.base + Duration::from_millis(100);
        let wake_by = bell.ns(t);
        let ms = Duration::from_millis;
        assert!(bell.must_ring(Needed::Now, wake_by));
        assert!(!bell.must_ring(Needed::Later, wake_by));
        assert!(bell.must_ring(Needed::At(t - ms(1)), wake_by));
        // Due later than the wake-up, but within the lead of it: the thread wants to wake
        // `lead` before it.
        assert!(bell.must_ring(Needed::At(t + lead / 2), wake_by));
        assert!(!bell.must_ring(Needed::At(t + lead), wake_by));
        assert!(!bell.must_ring(Needed::At(t + ms(500)), wake_by));
        // A thread waiting with no deadline is rung for anything it sends.
        assert!(bell.must_ring(Needed::At(t + ms(500)), u64::MAX));
        assert!(!bell.must_ring(Needed::Later, u64::MAX));
        // An instant before the bell's base (or before the lead) still compares.
        assert!(bell.must_ring(Needed::At(bell.base), wake_by));
    }

    /// A thread waiting with no deadline is woken by an event needed now, and by the last
    /// ringer's drop — with events queued in every order against its wait, none is missed
    /// (each wait here is unbounded: a lost wake-up hangs the test).
    #[test]
    fn no_wake_up_is_lost() {
        let bell = Doorbell::new(Duration::ZERO);
        let (tx, rx) = crossbeam_channel::unbounded::<u32>();
        let b = bell.clone();
        let consumer = std::thread::spawn(move || {
            b.attach();
            let mut got = Vec::new();
            loop {
                match rx.try_recv() {
                    Ok(v) => got.push(v),
                    Err(crossbeam_channel::TryRecvError::Disconnected) => return got,
                    Err(crossbeam_channel::TryRecvError::Empty) => b.wait(None, || !rx.is_empty()),
                }
            }
        });
        let ringer = Ringer(bell.clone());
        for i in 0..20_000u32 {
            tx.send(i).unwrap();
            ringer.0.queued(Needed::Now);
            if i % 1000 == 0 {
                std::thread::yield_now();
            }
        }
        drop(tx);
        drop(ringer);
        let got = consumer.join().unwrap();
        assert_eq!(got, (0..20_000).collect::<Vec<_>>());
    }

    /// An event needed after the thread's deadline does not wake it (it sleeps to the
    /// deadline); one needed now does, long before a far deadline. The inputs queue only
    /// once the thread has published its deadline (from inside its `pending` check).
    #[test]
    fn only_an_earlier_event_wakes_a_sleeping_thread() {
        let bell = Doorbell::new(Duration::ZERO);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
        let b = bell.clone();
        let consumer = std::thread::spawn(move || {
            b.attach();
            let t = Instant::now();
            let short = Duration::from_millis(200);
            b.wait(Some(t + short), || {
                ready_tx.send(()).unwrap();
                false
            });
            let slept = t.elapsed();
            let t = Instant::now();
            b.wait(Some(t + Duration::from_secs(20)), || {
                ready_tx.send(()).unwrap();
                false
            });
            (slept, short, t.elapsed())
        });
        let ringer = Ringer(bell.clone());
        ready_rx.recv().unwrap();
        ringer
            .0
            .queued(Needed::At(Instant::now() + Duration::from_secs(3600)));
        ringer.0.queued(Needed::Later);
        ready_rx.recv().unwrap();
        ringer.0.queued(Needed::Now);
        let (slept, short, woken) = consumer.join().unwrap();
        assert!(
            slept >= short,
            "woken after {slept:?} by an event needed in an hour"
        );
        assert!(woken < Duration::from_secs(10), "a ring took {woken:?}");
    }
}
