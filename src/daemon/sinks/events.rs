//! The events output: drawings, keys and stream ends as koma's OSC messages to a UDP target
//! (encoded by [`koma_osc`]).

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::daemon::bus::OutEvent;
use crate::daemon::metrics::Counters;
use crate::protocol::koma_osc;

pub(crate) async fn events_output(
    mut rx: mpsc::Receiver<OutEvent>,
    sock: UdpSocket,
    target: SocketAddr,
    counters: Arc<Counters>,
) {
    let mut buf = Vec::new();
    let mut error_logged = false;
    while let Some(ev) = rx.recv().await {
        match ev {
            OutEvent::Drawing {
                stream,
                part,
                kind,
                grid_frame,
                source_time,
            } => koma_osc::encode_drawing(
                &mut buf,
                &stream,
                &part,
                kind,
                grid_frame as i32,
                source_time,
            ),
            OutEvent::Key {
                stream,
                part,
                joint,
                source_time,
            } => koma_osc::encode_key(&mut buf, &stream, &part, &joint, source_time),
            OutEvent::StreamEnd { stream, reason } => {
                koma_osc::encode_stream_end(&mut buf, &stream, reason)
            }
            _ => continue,
        }
        match sock.send_to(&buf, target).await {
            Ok(_) => counters.datagrams_sent.fetch_add(1, Relaxed),
            Err(e) if crate::daemon::net::is_no_buffer(&e) => {
                counters.output_no_buffer.fetch_add(1, Relaxed)
            }
            Err(e) => {
                crate::daemon::net::log_send_error(&mut error_logged, target, &e);
                counters.output_errors.fetch_add(1, Relaxed)
            }
        };
    }
}
