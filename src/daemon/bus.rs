//! The output bus: what inputs hand to outputs ([`OutEvent`]), each output's queue and what it
//! takes (`OutHandle`), and `send_out`, which offers an event to every output that wants
//! it without waiting — a full queue drops the event and counts it, so a slow or dead output
//! never stalls an input.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use tokio::sync::mpsc;

use crate::core::skeleton::Skeleton;
use crate::core::timing::DrawingKind;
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
}

impl OutHandle {
    /// An output that wants nothing yet: set what it takes with struct update syntax.
    pub(crate) fn new(tx: OutTx) -> OutHandle {
        OutHandle {
            tx,
            poses: false,
            changes_only: false,
            passthrough: false,
            events: false,
            raw: false,
            limited: false,
            analysis: false,
        }
    }
}

#[derive(Clone)]
pub(crate) enum OutTx {
    Async(mpsc::Sender<OutEvent>),
    Thread(crossbeam_channel::Sender<OutEvent>),
}

/// The bus as a session sees it: send an event to whoever wants it, and the counters.
pub(crate) struct Bus {
    pub(crate) outs: Arc<Vec<OutHandle>>,
    pub(crate) counters: Arc<Counters>,
}

impl Bus {
    /// Offers `ev` to every output that wants it (see [`send_out`]).
    pub(crate) fn send(&self, ev: OutEvent) {
        send_out(&self.outs, &self.counters, ev)
    }

    /// Whether any output records the raw input frames (they are copied only then).
    pub(crate) fn wants_raw(&self) -> bool {
        self.outs.iter().any(|o| o.raw)
    }

    /// Whether any output shows walls and part speeds (they are computed only then).
    pub(crate) fn wants_analysis(&self) -> bool {
        self.outs.iter().any(|o| o.analysis)
    }
}

pub(crate) fn send_out(outs: &[OutHandle], counters: &Counters, ev: OutEvent) {
    let wants = |o: &OutHandle| match &ev {
        OutEvent::StreamStart { .. } | OutEvent::StreamEnd { .. } => true,
        OutEvent::Raw { .. } => o.raw,
        OutEvent::Limited { changed, .. } => {
            (o.poses && (*changed || !o.changes_only)) || o.limited
        }
        OutEvent::Drawing { .. } | OutEvent::Key { .. } => o.events,
        OutEvent::Wall { .. } | OutEvent::Speeds { .. } => o.analysis,
        OutEvent::Passthrough { .. } => o.passthrough,
    };
    for o in outs.iter().filter(|o| wants(o)) {
        let ok = match &o.tx {
            OutTx::Async(tx) => match tx.try_send(ev.clone()) {
                Ok(()) => true,
                Err(mpsc::error::TrySendError::Full(_)) => false,
                Err(mpsc::error::TrySendError::Closed(_)) => true,
            },
            OutTx::Thread(tx) => !matches!(
                tx.try_send(ev.clone()),
                Err(crossbeam_channel::TrySendError::Full(_))
            ),
        };
        if !ok {
            counters.output_dropped.fetch_add(1, Relaxed);
        }
    }
}
