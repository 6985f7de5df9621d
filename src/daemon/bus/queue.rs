//! The queue a VMC sender thread takes its events from: bounded, any number of senders
//! (the input workers), one receiver that never waits on a sender caught in mid-send.
//!
//! A lock-free array channel (crossbeam's, and std's `mpsc`, which is crossbeam's) has a
//! sender claim a slot and then fill it. A receiver that finds the slot claimed but not yet
//! filled spins until it is, without yielding. The VMC sender thread runs real-time
//! (`SCHED_FIFO`) where it may. Woken on the CPU of an input worker that was preempted
//! between its claim and its fill, it spun there, and the worker, which could not run
//! beside a real-time thread, never finished. It ended only when the kernel's real-time
//! throttle gave the CPU back (50 ms a second is left to other threads). On one core that
//! was most of every second: `KOMA_BENCH_SPLIT=1` in docs/perf/2026-12-22.md, every-frame
//! output at 100 performers, 36 % of the core in the channel's receive, poses a second
//! late. On two cores it lasted until the scheduler moved the worker.
//!
//! Here a sender holds a lock only to push. A receiver that finds the lock held spins
//! briefly and then sleeps in the kernel (std's futex mutex), which lets the holder run and
//! unlock, and the unlock wakes the receiver.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
use std::sync::{Arc, Mutex, MutexGuard};

pub(crate) use crossbeam_channel::{TryRecvError, TrySendError};

struct Shared<T> {
    queue: Mutex<VecDeque<T>>,
    cap: usize,
    /// The queue's length, written under the lock: read without it by [`Receiver::is_empty`]
    /// (after the waiting thread's fence, see [`crate::daemon::bus::doorbell`]) and by senders
    /// keeping room in reserve.
    len: AtomicUsize,
    senders: AtomicUsize,
    receiver: AtomicBool,
}

impl<T> Shared<T> {
    /// The queue, even if a thread panicked holding it (a push or a pop leaves it whole).
    fn lock(&self) -> MutexGuard<'_, VecDeque<T>> {
        self.queue.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A queue of at most `cap` events (at least one).
pub(crate) fn bounded<T>(cap: usize) -> (Sender<T>, Receiver<T>) {
    let cap = cap.max(1);
    let shared = Arc::new(Shared {
        queue: Mutex::new(VecDeque::with_capacity(cap.min(1024))),
        cap,
        len: AtomicUsize::new(0),
        senders: AtomicUsize::new(1),
        receiver: AtomicBool::new(true),
    });
    (
        Sender {
            shared: shared.clone(),
        },
        Receiver { shared },
    )
}

/// An input's end (cloned for each input worker).
pub(crate) struct Sender<T> {
    shared: Arc<Shared<T>>,
}

impl<T> Sender<T> {
    /// Queues `v`, or gives it back: `Full` at `cap` events, `Disconnected` once the
    /// receiver is gone.
    pub(crate) fn try_send(&self, v: T) -> Result<(), TrySendError<T>> {
        if !self.shared.receiver.load(SeqCst) {
            return Err(TrySendError::Disconnected(v));
        }
        let mut q = self.shared.lock();
        if q.len() >= self.shared.cap {
            return Err(TrySendError::Full(v));
        }
        q.push_back(v);
        self.shared.len.store(q.len(), SeqCst);
        Ok(())
    }

    /// Events queued now.
    pub(crate) fn len(&self) -> usize {
        self.shared.len.load(SeqCst)
    }

    pub(crate) fn capacity(&self) -> usize {
        self.shared.cap
    }
}

impl<T> Clone for Sender<T> {
    fn clone(&self) -> Self {
        self.shared.senders.fetch_add(1, SeqCst);
        Sender {
            shared: self.shared.clone(),
        }
    }
}

impl<T> Drop for Sender<T> {
    fn drop(&mut self) {
        self.shared.senders.fetch_sub(1, SeqCst);
    }
}

/// The output thread's end.
pub(crate) struct Receiver<T> {
    shared: Arc<Shared<T>>,
}

impl<T> Receiver<T> {
    /// The oldest event; `Empty`, or `Disconnected` once it is empty and every sender is
    /// gone (nothing more can come).
    pub(crate) fn try_recv(&self) -> Result<T, TryRecvError> {
        let mut q = self.shared.lock();
        if let Some(v) = q.pop_front() {
            self.shared.len.store(q.len(), SeqCst);
            return Ok(v);
        }
        // Read under the lock: a sender that pushes after it is released still exists.
        if self.shared.senders.load(SeqCst) == 0 {
            Err(TryRecvError::Disconnected)
        } else {
            Err(TryRecvError::Empty)
        }
    }

    /// Whether nothing is queued (without the lock).
    pub(crate) fn is_empty(&self) -> bool {
        self.shared.len.load(SeqCst) == 0
    }

    pub(crate) fn capacity(&self) -> usize {
        self.shared.cap
    }
}

impl<T> Drop for Receiver<T> {
    fn drop(&mut self) {
        self.shared.receiver.store(false, SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_in_order_and_ends_when_every_sender_is_gone() {
        let (tx, rx) = bounded(2);
        assert_eq!(rx.capacity(), 2);
        assert!(rx.is_empty());
        assert!(matches!(rx.try_recv(), Err(TryRecvError::Empty)));
        tx.try_send(1).unwrap();
        let tx2 = tx.clone();
        tx2.try_send(2).unwrap();
        assert!(matches!(tx.try_send(3), Err(TrySendError::Full(3))));
        assert_eq!((tx.len(), rx.is_empty()), (2, false));
        drop(tx);
        assert_eq!(rx.try_recv(), Ok(1));
        drop(tx2);
        // What was queued before the last sender went is still taken.
        assert_eq!(rx.try_recv(), Ok(2));
        assert_eq!(rx.try_recv(), Err(TryRecvError::Disconnected));
        assert!(rx.is_empty());
    }

    #[test]
    fn a_sender_is_told_once_the_receiver_is_gone() {
        let (tx, rx) = bounded(4);
        drop(rx);
        assert!(matches!(tx.try_send(7), Err(TrySendError::Disconnected(7))));
    }

    /// Two threads sending while one takes: every event arrives once, each sender's in its
    /// order.
    #[test]
    fn many_senders_one_receiver_nothing_lost_or_reordered() {
        let (tx, rx) = bounded::<(u8, u32)>(64);
        let senders: Vec<_> = (0..2u8)
            .map(|s| {
                let tx = tx.clone();
                std::thread::spawn(move || {
                    for k in 0..20_000u32 {
                        let mut v = (s, k);
                        loop {
                            match tx.try_send(v) {
                                Ok(()) => break,
                                Err(TrySendError::Full(back)) => {
                                    v = back;
                                    std::thread::yield_now();
                                }
                                Err(TrySendError::Disconnected(_)) => panic!("receiver gone"),
                            }
                        }
                    }
                })
            })
            .collect();
        drop(tx);
        let mut next = [0u32; 2];
        loop {
            match rx.try_recv() {
                Ok((s, k)) => {
                    assert_eq!(k, next[s as usize], "sender {s}");
                    next[s as usize] += 1;
                }
                Err(TryRecvError::Empty) => std::thread::yield_now(),
                Err(TryRecvError::Disconnected) => break,
            }
        }
        for s in senders {
            s.join().unwrap();
        }
        assert_eq!(next, [20_000, 20_000]);
    }
}
