//! The control task: control datagrams in, [`ControlCmd`]s broadcast to every input task,
//! and `/koma/status` answered with the counters (to loopback senders only).

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::net::UdpSocket;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::daemon::metrics::Counters;
use crate::protocol::control::{
    encode_status_reply, parse_datagram, ControlCmd, Rejected, Request,
};
use crate::protocol::osc;

pub(crate) async fn control_task(
    sock: UdpSocket,
    tx: broadcast::Sender<ControlCmd>,
    counters: Arc<Counters>,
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
