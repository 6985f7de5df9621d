//! The VMC output's schedule: the sends waiting for their time in one heap, earliest first
//! across streams, and what it knows of each stream ([`Hold`]): its held pose, re-sent at
//! its rate in every-frame mode; its pacing (never two poses of one stream within half a
//! period); and its latest pose, for which an older one the pacing would send more than
//! [`SUPERSEDED_AFTER`] late is dropped. Bounded by the output's queue length; counts what
//! it drops and the live poses it was handed late. No sockets and no encoding: the sender
//! thread takes what falls due.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::daemon::bus::OutEvent;
use crate::daemon::config::{Passthrough, SendMode};

/// Each stream's [`Hold`], by stream id (a send looks its stream up twice: with a thousand
/// streams a list searched by comparing ids was most of this thread's time).
type Holds = std::collections::HashMap<Arc<str>, Hold>;

/// A stream's last pose and when to re-send it (every-frame mode).
struct Hold {
    period: Duration,
    last: Option<OutEvent>,
    next: Instant,
    /// When a pose of this stream last went out: the next goes at least half a period
    /// later, so a late wake-up never sends a burst.
    sent: Option<Instant>,
    /// The sequence number of the stream's latest pose taken: an older one that the pacing
    /// would hold past [`SUPERSEDED_AFTER`] is dropped, the newer one going instead.
    latest: u64,
}

/// A pose the pacing would send this long after its due time, with a newer pose of its
/// stream waiting, is dropped (counted in `output_dropped`): only a sender much faster than
/// its declared rate gets here, and its older poses would otherwise pile up without end.
const SUPERSEDED_AFTER: Duration = Duration::from_millis(250);

/// When `d` may go: its due time, or half a period after its stream's last pose if that is
/// later (`None` for what is not a stream's pose).
fn paced_at(holds: &Holds, d: &ScheduledSend) -> Option<Instant> {
    let OutEvent::Limited { stream, .. } = &d.ev else {
        return None;
    };
    let h = holds.get(stream)?;
    h.sent.map(|s| d.at.max(s + h.period / 2))
}

/// Whether a newer pose of `d`'s stream has been taken since `d`.
fn superseded(holds: &Holds, d: &ScheduledSend) -> bool {
    let OutEvent::Limited { stream, .. } = &d.ev else {
        return false;
    };
    holds.get(stream).is_some_and(|h| h.latest > d.seq)
}

/// A pose is being sent: it is the stream's held pose from now on, re-sent one and a half
/// periods after its due time unless the next one comes first.
fn hold_after(holds: &mut Holds, d: &ScheduledSend) {
    if let OutEvent::Limited { stream, .. } = &d.ev {
        if let Some(h) = holds.get_mut(stream) {
            let mut ev = d.ev.clone();
            if let OutEvent::Limited { arrived, .. } = &mut ev {
                // A re-send is not a pose becoming ready: no latency sample.
                *arrived = None;
            }
            h.last = Some(ev);
            h.next = d.at.max(Instant::now()) + h.period.mul_f64(1.5);
        }
    }
}

/// A stream's pose went out at `at`.
fn mark_sent(holds: &mut Holds, ev: &OutEvent, at: Instant) {
    if let OutEvent::Limited { stream, .. } = ev {
        if let Some(h) = holds.get_mut(stream) {
            h.sent = Some(at);
        }
    }
}

/// One send waiting for its time.
pub(super) struct ScheduledSend {
    /// When it goes.
    pub(super) at: Instant,
    /// When it was due before any pacing moved it (`at` then).
    due: Instant,
    seq: u64,
    pub(super) ev: OutEvent,
}

impl PartialEq for ScheduledSend {
    fn eq(&self, o: &Self) -> bool {
        (self.at, self.seq) == (o.at, o.seq)
    }
}
impl Eq for ScheduledSend {}
impl PartialOrd for ScheduledSend {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for ScheduledSend {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // Earliest first out of a max-heap.
        (o.at, o.seq).cmp(&(self.at, self.seq))
    }
}

/// The sender's queue of sends and what it knows of the streams.
pub(super) struct Schedule {
    heap: std::collections::BinaryHeap<ScheduledSend>,
    seq: u64,
    /// Every-frame mode: each stream's last pose, re-sent at its rate while nothing new is
    /// due (a performer who stops or stalls stays on screen until the stream ends).
    holds: Holds,
    /// A VMC marionette expects one performer: said once if more than one plays here.
    playing: Vec<Arc<str>>,
    warned: bool,
    mode: SendMode,
    passthrough: Passthrough,
    target: SocketAddr,
    /// Live poses taken since the last count that were already due (see
    /// `Counters::vmc_late_poses`).
    late: u64,
    /// At most this many sends wait in `heap` (the output's queue length): what is taken
    /// beyond it is dropped, counted in `dropped` (then `output_dropped`) and said once.
    cap: usize,
    dropped: u64,
    said_full: bool,
}

impl Schedule {
    /// Nothing queued, no stream known yet.
    pub(super) fn new(
        mode: SendMode,
        passthrough: Passthrough,
        target: SocketAddr,
        cap: usize,
    ) -> Schedule {
        Schedule {
            cap: cap.max(1),
            dropped: 0,
            said_full: false,
            heap: std::collections::BinaryHeap::new(),
            seq: 0,
            holds: Holds::new(),
            playing: Vec::new(),
            warned: false,
            mode,
            passthrough,
            target,
            late: 0,
        }
    }

    /// Hands `send` every send due at `now` (everything, once the queue has closed), in due
    /// order. Never two poses of one stream within half a period: after a late wake-up the
    /// poses due meanwhile go out half a period apart, catching up — and one that would so
    /// go more than [`SUPERSEDED_AFTER`] late while a newer pose of its stream waits is
    /// dropped (counted) instead.
    pub(super) fn release(
        &mut self,
        now: Instant,
        open: bool,
        mut send: impl FnMut(ScheduledSend),
    ) {
        let holds = &mut self.holds;
        while self.heap.peek().is_some_and(|d| d.at <= now || !open) {
            let mut d = self.heap.pop().expect("peeked");
            if let Some(at) = paced_at(holds, &d).filter(|&at| open && at > now) {
                if at > d.due + SUPERSEDED_AFTER && superseded(holds, &d) {
                    self.dropped += 1;
                    continue;
                }
                d.at = at;
                self.heap.push(d);
                continue;
            }
            if self.mode == SendMode::EveryFrame {
                hold_after(holds, &d);
            }
            mark_sent(holds, &d.ev, Instant::now());
            send(d);
        }
    }

    /// Takes one queued event: a send into the heap at its time, a stream's start or end
    /// into the bookkeeping.
    pub(super) fn take(&mut self, ev: OutEvent) {
        let at = match &ev {
            OutEvent::Limited {
                changed,
                due,
                due_grid,
                arrived,
                ..
            } => {
                // (In change mode `send_out` queues changed poses only.)
                debug_assert!(self.mode != SendMode::Change || *changed);
                let d = if self.mode == SendMode::Change {
                    *due_grid
                } else {
                    *due
                };
                // Decided after it was due: it goes at once (paced), late on the grid.
                if let (Some(a), Some(d)) = (arrived, d) {
                    self.late += u64::from(*a > d);
                }
                d.unwrap_or_else(Instant::now)
            }
            OutEvent::StreamStart {
                stream, frame_time, ..
            } => {
                self.holds.insert(
                    stream.clone(),
                    Hold {
                        period: Duration::from_secs_f64(frame_time.clamp(1e-3, 1.0)),
                        last: None,
                        next: Instant::now(),
                        sent: None,
                        latest: 0,
                    },
                );
                self.playing.push(stream.clone());
                if self.playing.len() > 1 && !self.warned {
                    self.warned = true;
                    tracing::warn!(
                        target = %self.target,
                        streams = ?self.playing,
                        "a VMC output receives more than one performer (their poses interleave); route one input to it with `from`"
                    );
                }
                return;
            }
            OutEvent::StreamEnd { stream, .. } => {
                self.holds.remove(stream);
                self.playing.retain(|s| s != stream);
                return;
            }
            OutEvent::Passthrough { due, .. } => match self.passthrough {
                Passthrough::Sync => *due,
                _ => Instant::now(),
            },
            _ => return,
        };
        if self.heap.len() >= self.cap {
            // Sends due later than the queue's worth ahead: a sender far faster than its
            // declared rate (the input's pacing keeps others within 250 ms of their clock).
            self.dropped += 1;
            if !self.said_full {
                self.said_full = true;
                tracing::warn!(target = %self.target, waiting = self.heap.len(), "a VMC output's schedule is full (a sender much faster than its declared rate?): poses dropped, counted in output_dropped");
            }
            return;
        }
        self.seq += 1;
        if let OutEvent::Limited { stream, .. } = &ev {
            if let Some(h) = self.holds.get_mut(stream) {
                h.latest = self.seq;
            }
        }
        self.heap.push(ScheduledSend {
            at,
            due: at,
            seq: self.seq,
            ev,
        });
    }

    /// Every-frame mode: hands `send` the held pose of each stream whose re-send is due at
    /// `now` (sent now), and sets each due stream's next re-send a period on.
    pub(super) fn resend_held(&mut self, now: Instant, mut send: impl FnMut(ScheduledSend)) {
        if self.mode != SendMode::EveryFrame {
            return;
        }
        for h in self.holds.values_mut().filter(|h| h.next <= now) {
            if let Some(ev) = h.last.clone() {
                h.sent = Some(now);
                self.seq += 1;
                send(ScheduledSend {
                    at: now,
                    due: now,
                    seq: self.seq,
                    ev,
                });
            }
            h.next = now + h.period;
        }
    }

    /// When the next send waiting in the heap is due (`None`: none waits).
    pub(super) fn next_due(&self) -> Option<Instant> {
        self.heap.peek().map(|d| d.at)
    }

    /// Every-frame mode: when the next held pose is due to be re-sent (`None`: none is held,
    /// or change mode).
    pub(super) fn next_resend(&self) -> Option<Instant> {
        (self.mode == SendMode::EveryFrame)
            .then(|| {
                self.holds
                    .values()
                    .filter(|h| h.last.is_some())
                    .map(|h| h.next)
                    .min()
            })
            .flatten()
    }

    /// Whether no send waits.
    pub(super) fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }

    /// The sends dropped since the last call (superseded, or beyond the cap).
    pub(super) fn take_dropped(&mut self) -> u64 {
        std::mem::take(&mut self.dropped)
    }

    /// The live poses taken already due since the last call.
    pub(super) fn take_late(&mut self) -> u64 {
        std::mem::take(&mut self.late)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stream "s"'s pose that arrived at `arrived`, due at `due` (its grid frame at
    /// `due_grid`).
    fn pose(arrived: Option<Instant>, due: Instant, due_grid: Instant) -> OutEvent {
        OutEvent::Limited {
            stream: Arc::from("s"),
            frame: 0,
            values: Arc::from(&[][..]),
            changed: true,
            skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
            vmc_layout: false,
            arrived,
            due: Some(due),
            due_grid: Some(due_grid),
        }
    }

    /// Stream "s" starts, at 100 fps.
    fn start() -> OutEvent {
        OutEvent::StreamStart {
            stream: Arc::from("s"),
            frame_time: 0.01,
            skeleton: Arc::new(crate::core::skeleton::Skeleton::default()),
            parts: Arc::from(&[][..]),
        }
    }

    /// A live pose handed over after its send time counts as late, against the grid
    /// frame's time in change mode and the source frame's otherwise; one on time, one not
    /// live (no arrival: a stream's end played out) and a stream's start do not.
    #[test]
    fn poses_handed_over_after_they_were_due_are_counted_late() {
        let now = Instant::now();
        let ms = Duration::from_millis;
        for mode in [SendMode::Change, SendMode::EveryFrame] {
            let mut q = Schedule::new(mode, Passthrough::Off, "127.0.0.1:9".parse().unwrap(), 64);
            q.take(start());
            // Due later than it arrived: on time.
            q.take(pose(Some(now), now + ms(200), now + ms(150)));
            assert_eq!(q.late, 0, "{mode:?}");
            // Arrived after both times.
            q.take(pose(Some(now + ms(300)), now + ms(200), now + ms(150)));
            assert_eq!(q.late, 1, "{mode:?}");
            // Arrived between the grid frame's time and its own: late only on the grid.
            q.take(pose(Some(now + ms(180)), now + ms(200), now + ms(150)));
            let grid_late = u64::from(mode == SendMode::Change);
            assert_eq!(q.late, 1 + grid_late, "{mode:?}");
            // Not live.
            q.take(pose(None, now, now));
            assert_eq!(q.late, 1 + grid_late, "{mode:?}");
            assert_eq!(q.heap.len(), 4, "{mode:?}: every pose is queued to send");
        }
    }

    /// Issue 33: a stream whose poses come far faster than its declared rate (a flood, or a
    /// sender 20 times faster than it says) cannot pile them up in the schedule: the pacing
    /// keeps half a period between its sends, and a pose that would go more than
    /// `SUPERSEDED_AFTER` late while a newer one waits is dropped (counted), the newest kept;
    /// and the schedule never holds more than its cap (the rest dropped and counted).
    #[test]
    fn a_flood_of_poses_is_superseded_not_queued() {
        let now = Instant::now();
        let past = now - Duration::from_secs(2);
        let pose = |due: Instant| pose(None, due, due);
        let mut q = Schedule::new(
            SendMode::EveryFrame,
            Passthrough::Off,
            "127.0.0.1:9".parse().unwrap(),
            1000,
        );
        q.take(start());
        // 100 poses due half a millisecond apart, two seconds ago (a 10 ms stream).
        for i in 0..100u32 {
            q.take(pose(past + Duration::from_micros(500) * i));
        }
        let mut sent = Vec::new();
        q.release(Instant::now(), true, |d| sent.push(d.seq));
        assert_eq!(sent.len(), 1, "one pose now, the next half a period later");
        assert_eq!(q.dropped, 98, "the ones between, superseded");
        assert_eq!(q.heap.len(), 1, "the newest waits for its turn");
        let newest = q.heap.peek().unwrap().seq;
        assert_eq!(newest, q.seq);

        // The cap: what is taken beyond it is dropped and counted.
        let mut q = Schedule::new(
            SendMode::EveryFrame,
            Passthrough::Off,
            "127.0.0.1:9".parse().unwrap(),
            10,
        );
        q.take(start());
        for _ in 0..15 {
            q.take(pose(now + Duration::from_secs(1)));
        }
        assert_eq!((q.heap.len(), q.dropped), (10, 5));
    }
}
