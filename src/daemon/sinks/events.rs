//! The events output: drawings, keys and stream ends as koma's OSC messages to a UDP target.

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::core::timing::DrawingKind;
use crate::daemon::bus::OutEvent;
use crate::daemon::metrics::Counters;
use crate::protocol::koma_osc;
use crate::protocol::osc;

pub(crate) async fn events_output(
    mut rx: mpsc::Receiver<OutEvent>,
    sock: UdpSocket,
    target: SocketAddr,
    counters: Arc<Counters>,
) {
    use rosc::{OscMessage, OscPacket, OscType};
    let mut buf = Vec::new();
    let mut error_logged = false;
    while let Some(ev) = rx.recv().await {
        let p = match ev {
            OutEvent::Drawing {
                stream,
                part,
                kind,
                grid_frame,
                source_time,
            } => OscMessage {
                addr: koma_osc::DRAWING.into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(part.to_string()),
                    OscType::String(kind_name(kind).into()),
                    OscType::Int(grid_frame as i32),
                    OscType::Double(source_time),
                ],
            },
            OutEvent::Key {
                stream,
                part,
                joint,
                source_time,
            } => OscMessage {
                addr: koma_osc::KEY.into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(part.to_string()),
                    OscType::String(joint.to_string()),
                    OscType::Double(source_time),
                ],
            },
            OutEvent::StreamEnd { stream, reason } => OscMessage {
                addr: "/koma/stream/end".into(),
                args: vec![
                    OscType::String(stream.to_string()),
                    OscType::String(reason.into()),
                ],
            },
            _ => continue,
        };
        osc::encode_rosc(&OscPacket::Message(p), &mut buf);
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

pub(crate) fn kind_name(k: DrawingKind) -> &'static str {
    match k {
        DrawingKind::First => "first",
        DrawingKind::Key => "key",
        DrawingKind::Inbetween => "inbetween",
        DrawingKind::Last => "last",
    }
}
