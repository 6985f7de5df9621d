//! The JSON lines output: stream starts and ends, drawings and keys, one JSON object a line,
//! to a file or stdout.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use serde::Serialize;
use tokio::sync::mpsc;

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

pub(crate) async fn jsonl_output(
    mut rx: mpsc::Receiver<OutEvent>,
    path: String,
    counters: Arc<Counters>,
) {
    use tokio::io::AsyncWriteExt;
    let mut w: Box<dyn tokio::io::AsyncWrite + Unpin + Send> = if path == "-" {
        Box::new(tokio::io::stdout())
    } else {
        match tokio::fs::File::create(&path).await {
            Ok(f) => Box::new(f),
            Err(e) => {
                tracing::error!(path, error = %e, "cannot open the JSON-lines output");
                counters.output_errors.fetch_add(1, Relaxed);
                while rx.recv().await.is_some() {}
                return;
            }
        }
    };
    let mut line = Vec::new();
    while let Some(ev) = rx.recv().await {
        let j = match &ev {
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
            _ => continue,
        };
        line.clear();
        if serde_json::to_writer(&mut line, &j).is_ok() {
            line.push(b'\n');
            if w.write_all(&line).await.is_err() {
                counters.output_errors.fetch_add(1, Relaxed);
            }
        }
        if rx.is_empty() {
            let _ = w.flush().await;
        }
    }
    let _ = w.flush().await;
}
