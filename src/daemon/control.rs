//! The control task: control datagrams in, [`ControlCmd`]s broadcast to every input task,
//! and `/koma/status` answered with the counters (to loopback senders only).

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::net::UdpSocket;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::daemon::config::PipelineSection;
use crate::daemon::metrics::Counters;
use crate::protocol::control::{
    encode_status_reply, parse_datagram, ControlCmd, Rejected, Request,
};
use crate::protocol::osc;

/// The pipeline settings a command would leave, when it changes what D must cover.
fn with_cmd(p: &PipelineSection, cmd: &ControlCmd) -> Option<PipelineSection> {
    let mut p = p.clone();
    match cmd {
        ControlCmd::Window { span, .. } => p.keys.window = Some(*span),
        ControlCmd::Lookahead { span, .. } => p.keys.lookahead = Some(*span),
        ControlCmd::Rule { rule, .. } => p.keys.rule = *rule,
        ControlCmd::Exposure { on, .. } => p.on = *on,
        ControlCmd::Ease { .. } => return None,
    }
    Some(p)
}

/// Whether every stream is meant (no stream named, or `*`).
fn all_streams(cmd: &ControlCmd) -> bool {
    let s = match cmd {
        ControlCmd::Window { stream, .. }
        | ControlCmd::Lookahead { stream, .. }
        | ControlCmd::Rule { stream, .. }
        | ControlCmd::Exposure { stream, .. }
        | ControlCmd::Ease { stream, .. } => stream,
    };
    s.as_deref().is_none_or(|x| x == "*")
}

/// `pipeline`: the configured settings, which live control changes must keep fitting the
/// output delay D (the same check as `check-config`).
pub(crate) async fn control_task(
    sock: UdpSocket,
    tx: broadcast::Sender<ControlCmd>,
    counters: Arc<Counters>,
    mut pipeline: PipelineSection,
    shutdown: CancellationToken,
) {
    let mut buf = vec![0u8; osc::MAX_DATAGRAM];
    let mut reply = Vec::new();
    loop {
        let (n, from) = tokio::select! {
            _ = shutdown.cancelled() => break,
            r = sock.recv_from(&mut buf) => match r { Ok(x) => x, Err(_) => continue },
        };
        for r in parse_datagram(&buf[..n]) {
            match r {
                Ok(Request::Set(cmd)) => {
                    if let Some(next) = with_cmd(&pipeline, &cmd) {
                        if let Some((need, why)) = next.min_delay_ms() {
                            if need > pipeline.delay_ms {
                                counters.control_rejected.fetch_add(1, Relaxed);
                                tracing::warn!(?cmd, from = %from, delay_ms = pipeline.delay_ms, min_delay_ms = need, "control change rejected: it no longer fits the output delay D ({why})");
                                continue;
                            }
                        }
                        if all_streams(&cmd) {
                            pipeline = next;
                        }
                    }
                    counters.control_applied.fetch_add(1, Relaxed);
                    tracing::info!(?cmd, from = %from, "control");
                    let _ = tx.send(cmd);
                }
                Ok(Request::Status) => {
                    // Status replies go only to loopback senders: never to an address learnt
                    // from the network beyond this machine.
                    if !from.ip().is_loopback() {
                        counters.control_rejected.fetch_add(1, Relaxed);
                        continue;
                    }
                    encode_status_reply(&counters.snapshot(), &mut reply);
                    let _ = sock.send_to(&reply, from).await;
                }
                Err(Rejected { address, error }) => {
                    counters.control_rejected.fetch_add(1, Relaxed);
                    tracing::warn!(address = %address, from = %from, error = %error, "control message rejected");
                }
            }
        }
    }
}
