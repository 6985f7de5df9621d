//! The output bus: what inputs hand to outputs ([`OutEvent`]), each output's queue and what it
//! takes (`OutHandle`), and `send_out`, which offers an event to every output that wants
//! it without waiting — a full queue drops the event and counts it, so a slow or dead output
//! never stalls an input. It owns the transports too: `queue` (the VMC sender thread's) and
//! `doorbell` (its wake-up), which the VMC output receives on.

pub(crate) mod doorbell;
pub(crate) mod queue;

use std::cell::{Cell, RefCell};
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use tokio::sync::mpsc;

use crate::core::skeleton::Skeleton;
use crate::core::stream::Scratch;
use crate::core::timing::DrawingKind;
use crate::daemon::bus::doorbell::{Needed, Ringer};
use crate::daemon::metrics::Counters;

/// What inputs hand to outputs.
#[derive(Debug, Clone)]
pub enum OutEvent {
    StreamStart {
        stream: Arc<str>,
        skeleton: Arc<Skeleton>,
        frame_time: f64,
        /// The stream's part names (the index of [`OutEvent::Speeds`]' columns).
        parts: Arc<[Arc<str>]>,
    },
    StreamEnd {
        stream: Arc<str>,
        reason: &'static str,
    },
    /// One input frame, as received (for raw recordings and the previs page), the stream's
    /// `frame`-th.
    Raw {
        stream: Arc<str>,
        frame: usize,
        values: Arc<[f64]>,
    },
    /// One frame of the limited animation (held drawings), aligned to source frame `frame`.
    Limited {
        stream: Arc<str>,
        frame: usize,
        values: Arc<[f64]>,
        changed: bool,
        skeleton: Arc<Skeleton>,
        /// The skeleton has the live VMC layout ([`Skeleton::is_vmc_layout`], known to the
        /// stream once): its values read as poses without looking at the joints' channels.
        vmc_layout: bool,
        /// Arrival of the datagram that completed this frame (`None` for the end-of-stream
        /// flush, which is not live).
        arrived: Option<Instant>,
        /// When this frame is due on the wire: the stream's start + its source time + D
        /// (`due`), and the same for the grid frame holding it (`due_grid`, when its drawing
        /// first shows). `None` when not live.
        due: Option<Instant>,
        due_grid: Option<Instant>,
    },
    Drawing {
        stream: Arc<str>,
        part: Arc<str>,
        kind: DrawingKind,
        grid_frame: u64,
        source_time: f64,
    },
    Key {
        stream: Arc<str>,
        part: Arc<str>,
        joint: Arc<str>,
        source_time: f64,
    },
    /// A wall (the end of a stop) of one joint: the previs page marks them; no network
    /// output sends them.
    Wall {
        stream: Arc<str>,
        part: Arc<str>,
        joint: Arc<str>,
        source_time: f64,
    },
    /// Each part's speed (the mean of its joints' filtered speeds) for the source frames
    /// `first_frame..` the keyer filtered in one step: `rows × parts` values.
    Speeds {
        stream: Arc<str>,
        first_frame: usize,
        speeds: Arc<[f32]>,
    },
    /// A VMC message that is not a bone transform, passed through unchanged: sent at `due`
    /// (its arrival + D, in step with the bones it came with) by outputs in `sync` mode, at
    /// once by the others.
    Passthrough { bytes: Bytes, due: Instant },
}

#[derive(Clone)]
pub(crate) struct OutHandle {
    pub(crate) tx: OutTx,
    pub(crate) poses: bool,
    /// Poses only when the held pose changed (a VMC output in `send = "change"` mode): the
    /// others are not queued at all, so its thread wakes only for what it sends.
    pub(crate) changes_only: bool,
    pub(crate) passthrough: bool,
    pub(crate) events: bool,
    pub(crate) raw: bool,
    pub(crate) limited: bool,
    /// Walls and part speeds (the previs page).
    pub(crate) analysis: bool,
    /// Raw frames and analysis only while this is set (the previs page: while a page is
    /// open), so nothing is copied or computed for nobody; `None`: always.
    pub(crate) gate: Option<Arc<AtomicBool>>,
    /// Queue slots only stream starts and ends may take: the queue's capacity is what the
    /// other events may fill plus this.
    pub(crate) reserve: usize,
}

impl OutHandle {
    /// An output that wants nothing yet (set what it takes with struct update syntax), whose
    /// queue keeps `reserve` slots for stream starts and ends.
    pub(crate) fn new(tx: OutTx, reserve: usize) -> OutHandle {
        OutHandle {
            tx,
            reserve,
            poses: false,
            changes_only: false,
            passthrough: false,
            events: false,
            raw: false,
            limited: false,
            analysis: false,
            gate: None,
        }
    }

    /// Whether its gate (if any) is open.
    fn open(&self) -> bool {
        self.gate.as_ref().is_none_or(|g| g.load(Relaxed))
    }

    fn takes_raw(&self) -> bool {
        self.raw && self.open()
    }

    fn takes_analysis(&self) -> bool {
        self.analysis && self.open()
    }
}

#[derive(Clone)]
pub(crate) enum OutTx {
    Async(mpsc::Sender<OutEvent>),
    Thread(crossbeam_channel::Sender<OutEvent>),
    /// A thread that sleeps to deadlines of its own: woken only for an event it needs
    /// before it would wake anyway ([`crate::daemon::bus::doorbell`]). `sync_passthrough`: its
    /// pass-through goes at its due time (else at once).
    Rung {
        tx: crate::daemon::bus::queue::Sender<OutEvent>,
        ringer: Ringer,
        sync_passthrough: bool,
    },
}

/// When an output thread needs to see `ev` (a pose at its due time: the grid frame's in
/// `send = "change"` mode, the source frame's otherwise — the earlier of the two, so either
/// mode is woken in time).
fn needed(ev: &OutEvent, sync_passthrough: bool) -> Needed {
    match ev {
        OutEvent::Limited { due, due_grid, .. } => match (due, due_grid) {
            (Some(a), Some(b)) => Needed::At(*a.min(b)),
            (Some(a), None) | (None, Some(a)) => Needed::At(*a),
            (None, None) => Needed::Now,
        },
        OutEvent::Passthrough { due, .. } if sync_passthrough => Needed::At(*due),
        OutEvent::Passthrough { .. } => Needed::Now,
        _ => Needed::Later,
    }
}

/// The bus as a session sees it: send an event to whoever wants it, and the counters.
pub(crate) struct Bus {
    pub(crate) outs: Arc<Vec<OutHandle>>,
    pub(crate) counters: Arc<Counters>,
    /// The per-datagram and per-frame counts of this task, added to `counters` once per
    /// wake-up ([`Bus::flush`]): the shared atomics are written by every worker, and a cache
    /// line moved between cores for each datagram cost more than the counting.
    pub(crate) local: LocalCounts,
    /// The stream cores' scratch ([`Scratch`]): one per task, shared by the streams it
    /// handles in turn.
    pub(crate) scratch: RefCell<Scratch>,
}

/// Counts a task keeps to itself between flushes (see [`Bus::local`]).
#[derive(Default)]
pub(crate) struct LocalCounts {
    pub(crate) datagrams: Count,
    pub(crate) bytes: Count,
    pub(crate) frames_in: Count,
    pub(crate) drawings_out: Count,
    pub(crate) keys_out: Count,
    pub(crate) input_ns: Count,
    pub(crate) pipeline_ns: Count,
    pub(crate) decided_early: Count,
}

/// One of a task's own counts.
#[derive(Default)]
pub(crate) struct Count(Cell<u64>);

impl Count {
    pub(crate) fn add(&self, n: u64) {
        self.0.set(self.0.get() + n);
    }
}

impl Bus {
    /// A bus for `outs`, counting into `counters`.
    pub(crate) fn new(outs: Arc<Vec<OutHandle>>, counters: Arc<Counters>) -> Bus {
        Bus {
            outs,
            counters,
            local: LocalCounts::default(),
            scratch: RefCell::default(),
        }
    }

    /// Adds the task's own counts to the shared counters (after every wake-up of the task —
    /// its receive batches, a tick, a control command — so a reader waits at most one).
    pub(crate) fn flush(&self) {
        let l = &self.local;
        let c = &self.counters;
        for (local, shared) in [
            (&l.datagrams, &c.datagrams),
            (&l.bytes, &c.bytes),
            (&l.frames_in, &c.frames_in),
            (&l.drawings_out, &c.drawings_out),
            (&l.keys_out, &c.keys_out),
            (&l.input_ns, &c.input_ns),
            (&l.pipeline_ns, &c.pipeline_ns),
            (&l.decided_early, &c.frames_decided_early),
        ] {
            let n = local.0.take();
            if n > 0 {
                shared.fetch_add(n, Relaxed);
            }
        }
    }

    /// Offers `ev` to every output that wants it (see [`send_out`]).
    pub(crate) fn send(&self, ev: OutEvent) {
        send_out(&self.outs, &self.counters, ev)
    }

    /// Whether any output records the raw input frames (they are copied only then).
    pub(crate) fn wants_raw(&self) -> bool {
        self.outs.iter().any(|o| o.takes_raw())
    }

    /// Whether any output shows walls and part speeds (they are computed only then).
    pub(crate) fn wants_analysis(&self) -> bool {
        self.outs.iter().any(|o| o.takes_analysis())
    }
}

pub(crate) fn send_out(outs: &[OutHandle], counters: &Counters, ev: OutEvent) {
    let wants = |o: &OutHandle| match &ev {
        OutEvent::StreamStart { .. } | OutEvent::StreamEnd { .. } => true,
        OutEvent::Raw { .. } => o.takes_raw(),
        OutEvent::Limited { changed, .. } => {
            (o.poses && (*changed || !o.changes_only)) || o.limited
        }
        OutEvent::Drawing { .. } | OutEvent::Key { .. } => o.events,
        OutEvent::Wall { .. } | OutEvent::Speeds { .. } => o.takes_analysis(),
        OutEvent::Passthrough { .. } => o.passthrough,
    };
    // Stream starts and ends may use the slots kept for them; nothing else may.
    let lifecycle = matches!(
        ev,
        OutEvent::StreamStart { .. } | OutEvent::StreamEnd { .. }
    );
    for o in outs.iter().filter(|o| wants(o)) {
        let ok = match &o.tx {
            OutTx::Async(tx) => {
                if !lifecycle && tx.capacity() <= o.reserve {
                    false
                } else {
                    match tx.try_send(ev.clone()) {
                        Ok(()) => true,
                        Err(mpsc::error::TrySendError::Full(_)) => false,
                        Err(mpsc::error::TrySendError::Closed(_)) => true,
                    }
                }
            }
            OutTx::Thread(tx) => try_send_thread(tx, o.reserve, lifecycle, &ev),
            OutTx::Rung {
                tx,
                ringer,
                sync_passthrough,
            } => {
                let ok = try_send_thread(tx, o.reserve, lifecycle, &ev);
                if ok {
                    ringer.0.queued(needed(&ev, *sync_passthrough));
                }
                ok
            }
        };
        if !ok {
            counters.output_dropped.fetch_add(1, Relaxed);
            if lifecycle {
                counters.lifecycle_dropped.fetch_add(1, Relaxed);
            }
        }
    }
}

/// A thread's queue as [`try_send_thread`] fills it: a crossbeam channel, or the VMC
/// sender's [`crate::daemon::bus::queue`].
trait ThreadQueue {
    fn room(&self) -> (usize, usize);
    /// Queues `ev`; false when the queue is full (a closed one takes everything: its thread
    /// is gone).
    fn push(&self, ev: OutEvent) -> bool;
}

impl ThreadQueue for crossbeam_channel::Sender<OutEvent> {
    fn room(&self) -> (usize, usize) {
        (self.len(), self.capacity().unwrap_or(usize::MAX))
    }
    fn push(&self, ev: OutEvent) -> bool {
        !matches!(
            self.try_send(ev),
            Err(crossbeam_channel::TrySendError::Full(_))
        )
    }
}

impl ThreadQueue for crate::daemon::bus::queue::Sender<OutEvent> {
    fn room(&self) -> (usize, usize) {
        (self.len(), self.capacity())
    }
    fn push(&self, ev: OutEvent) -> bool {
        !matches!(
            self.try_send(ev),
            Err(crate::daemon::bus::queue::TrySendError::Full(_))
        )
    }
}

/// Queues `ev` on a thread's queue, keeping `reserve` slots for stream starts and ends;
/// false when it is full (a closed queue takes everything: its thread is gone).
fn try_send_thread(tx: &impl ThreadQueue, reserve: usize, lifecycle: bool, ev: &OutEvent) -> bool {
    let (len, cap) = tx.room();
    if !lifecycle && len + reserve >= cap {
        false
    } else {
        tx.push(ev.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn end(stream: &str) -> OutEvent {
        OutEvent::StreamEnd {
            stream: Arc::from(stream),
            reason: "test",
        }
    }

    fn pass() -> OutEvent {
        OutEvent::Passthrough {
            bytes: Bytes::from_static(b"x"),
            due: Instant::now(),
        }
    }

    /// A full queue drops frames and pass-through, never a stream's end, until the slots
    /// kept for ends are gone too (then it is counted as such).
    #[test]
    fn a_full_queue_still_takes_stream_ends() {
        for thread in [true, false] {
            let (queue, reserve) = (8, 3);
            let (ttx, trx) = crossbeam_channel::bounded(queue + reserve);
            let (atx, mut arx) = mpsc::channel(queue + reserve);
            let tx = if thread {
                OutTx::Thread(ttx)
            } else {
                OutTx::Async(atx)
            };
            let outs = vec![OutHandle {
                passthrough: true,
                ..OutHandle::new(tx, reserve)
            }];
            let c = Counters::default();
            for _ in 0..20 {
                send_out(&outs, &c, pass());
            }
            assert_eq!(c.output_dropped.load(Relaxed), 12);
            for k in 0..4 {
                send_out(&outs, &c, end(&format!("s{k}")));
            }
            assert_eq!(c.output_dropped.load(Relaxed), 13);
            assert_eq!(c.lifecycle_dropped.load(Relaxed), 1);
            let got: Vec<OutEvent> = if thread {
                trx.try_iter().collect()
            } else {
                std::iter::from_fn(|| arx.try_recv().ok()).collect()
            };
            let ends = got
                .iter()
                .filter(|e| matches!(e, OutEvent::StreamEnd { .. }))
                .count();
            assert_eq!((got.len(), ends), (11, 3));
        }
    }

    /// The previs page's output takes raw frames and analysis only while a page is open.
    #[test]
    fn a_closed_gate_keeps_raw_frames_and_analysis_back() {
        let (tx, mut rx) = mpsc::channel(64);
        let gate = Arc::new(AtomicBool::new(false));
        let bus = Bus {
            outs: Arc::new(vec![OutHandle {
                raw: true,
                analysis: true,
                gate: Some(gate.clone()),
                ..OutHandle::new(OutTx::Async(tx), 4)
            }]),
            counters: Arc::new(Counters::default()),
            local: LocalCounts::default(),
            scratch: RefCell::default(),
        };
        let raw = || OutEvent::Raw {
            stream: Arc::from("s"),
            frame: 0,
            values: Arc::from(vec![0.0]),
        };
        assert!(!bus.wants_raw() && !bus.wants_analysis());
        bus.send(raw());
        assert!(rx.try_recv().is_err());
        gate.store(true, Relaxed);
        assert!(bus.wants_raw() && bus.wants_analysis());
        bus.send(raw());
        assert!(matches!(rx.try_recv(), Ok(OutEvent::Raw { .. })));
    }
}
