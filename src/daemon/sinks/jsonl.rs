//! The JSON lines output: stream starts and ends, drawings and keys, one JSON object a line,
//! to a file or stdout.
//!
//! Owns a thread of its own (file I/O blocks: a FIFO with no reader blocks in `open`, a pipe
//! nobody reads in `write`), behind a bounded queue like every output. The daemon never waits
//! on it for longer than [`SHUTDOWN_GRACE`] at shutdown: a writer still blocked then is left
//! behind, and what it had not written is said and counted (`Jsonl::finish`).

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::core::timing::DrawingKind;
use crate::daemon::bus::OutEvent;
use crate::daemon::metrics::Counters;

#[derive(Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub(crate) enum JsonEvent<'a> {
    StreamStart {
        stream: &'a str,
        joints: usize,
        fps: f64,
    },
    StreamEnd {
        stream: &'a str,
        reason: &'a str,
    },
    Drawing {
        stream: &'a str,
        part: &'a str,
        kind: DrawingKind,
        grid_frame: u64,
        source_time: f64,
    },
    Key {
        stream: &'a str,
        part: &'a str,
        joint: &'a str,
        source_time: f64,
    },
}

/// How long a shutdown waits for a JSON-lines writer to finish what is queued.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(2);

/// A running JSON-lines output: its thread and what the daemon needs to tell, at shutdown,
/// whether (and what) it left unwritten.
pub(crate) struct Jsonl {
    path: String,
    thread: std::thread::JoinHandle<()>,
    /// The queue's receiving end, only to count what is still queued.
    rx: crossbeam_channel::Receiver<OutEvent>,
    /// Set while the writer is in a blocking call (open, write, flush).
    blocked: Arc<AtomicBool>,
}

/// Starts the writer of `path` (`-`: stdout) on its queue `rx`.
pub(crate) fn jsonl_output(
    rx: crossbeam_channel::Receiver<OutEvent>,
    path: String,
    counters: Arc<Counters>,
) -> std::io::Result<Jsonl> {
    let blocked = Arc::new(AtomicBool::new(false));
    let thread = std::thread::Builder::new()
        .name("koma-jsonl".into())
        .spawn({
            let (rx, path, blocked) = (rx.clone(), path.clone(), blocked.clone());
            move || write_lines(rx, &path, &counters, &blocked)
        })?;
    Ok(Jsonl {
        path,
        thread,
        rx,
        blocked,
    })
}

impl Jsonl {
    /// Once every input has stopped (the queue's senders are gone): waits until `deadline`
    /// for the writer to write what is queued and close. A writer still blocked then is
    /// left behind (the process exits without it); the events it had not written are logged
    /// and counted in `output_dropped`. Returns how many were dropped.
    pub(crate) async fn finish(self, deadline: Instant, counters: &Counters) -> usize {
        while !self.thread.is_finished() && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        if self.thread.is_finished() {
            let _ = self.thread.join();
            return 0;
        }
        // What is queued, and the event the writer is blocked on.
        let dropped = self.rx.len() + usize::from(self.blocked.load(Relaxed));
        counters.output_dropped.fetch_add(dropped as u64, Relaxed);
        tracing::warn!(
            path = %self.path,
            dropped,
            "the JSON-lines output is blocked (a FIFO or pipe nobody reads): stopping without it; at least {dropped} events not written (counted in output_dropped)"
        );
        dropped
    }
}

/// The writer's thread: opens `path`, then writes each event as a line, flushing whenever
/// the queue is empty, until the queue closes.
fn write_lines(
    rx: crossbeam_channel::Receiver<OutEvent>,
    path: &str,
    counters: &Counters,
    blocked: &AtomicBool,
) {
    blocked.store(true, Relaxed);
    let opened: std::io::Result<Box<dyn Write>> = if path == "-" {
        Ok(Box::new(std::io::stdout()))
    } else {
        std::fs::File::create(path).map(|f| Box::new(f) as Box<dyn Write>)
    };
    blocked.store(false, Relaxed);
    let mut w = match opened {
        Ok(w) => std::io::BufWriter::new(w),
        Err(e) => {
            tracing::error!(path, error = %e, "cannot open the JSON-lines output");
            counters.output_errors.fetch_add(1, Relaxed);
            while rx.recv().is_ok() {}
            return;
        }
    };
    let mut line = Vec::new();
    let mut logged = false;
    let mut fail = |e: std::io::Error| {
        counters.output_errors.fetch_add(1, Relaxed);
        if !logged {
            logged = true;
            tracing::warn!(path, error = %e, "JSON-lines output: write failed (logged once; counted in output_errors)");
        }
    };
    while let Ok(ev) = rx.recv() {
        line.clear();
        if !encode(&ev, &mut line) {
            continue;
        }
        blocked.store(true, Relaxed);
        if let Err(e) = w.write_all(&line) {
            fail(e);
        }
        if rx.is_empty() {
            if let Err(e) = w.flush() {
                fail(e);
            }
        }
        blocked.store(false, Relaxed);
    }
    if let Err(e) = w.flush() {
        fail(e);
    }
}

/// `ev` as one JSON line into `line`; false for the events this output does not write.
fn encode(ev: &OutEvent, line: &mut Vec<u8>) -> bool {
    let j = match ev {
        OutEvent::StreamStart {
            stream,
            skeleton,
            frame_time,
            ..
        } => JsonEvent::StreamStart {
            stream,
            joints: skeleton.joints.len(),
            fps: 1.0 / frame_time,
        },
        OutEvent::StreamEnd { stream, reason } => JsonEvent::StreamEnd { stream, reason },
        OutEvent::Drawing {
            stream,
            part,
            kind,
            grid_frame,
            source_time,
        } => JsonEvent::Drawing {
            stream,
            part,
            kind: *kind,
            grid_frame: *grid_frame,
            source_time: *source_time,
        },
        OutEvent::Key {
            stream,
            part,
            joint,
            source_time,
        } => JsonEvent::Key {
            stream,
            part,
            joint,
            source_time: *source_time,
        },
        _ => return false,
    };
    if serde_json::to_writer(&mut *line, &j).is_err() {
        return false;
    }
    line.push(b'\n');
    true
}
