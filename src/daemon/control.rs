//! The control task: control datagrams in, [`ControlCmd`]s broadcast to every input task,
//! and `/koma/status` answered with the counters (to loopback senders only).

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::net::UdpSocket;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::daemon::metrics::Counters;
use crate::protocol::control::{parse_control, ControlCmd};
use crate::protocol::osc::{self, walk, Message, Visitor};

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
        struct V(Vec<Result<Option<ControlCmd>, (String, String)>>);
        impl<'a> Visitor<'a> for V {
            fn message(&mut self, m: Message<'a>) {
                self.0
                    .push(parse_control(&m).map_err(|e| (m.addr.to_string(), e)));
            }
            fn malformed(&mut self, why: &'static str) {
                self.0.push(Err(("?".into(), why.into())));
            }
        }
        let mut v = V(Vec::new());
        walk(&buf[..n], &mut v);
        for r in v.0 {
            match r {
                Ok(Some(cmd)) => {
                    counters.control_applied.fetch_add(1, Relaxed);
                    tracing::info!(?cmd, from = %from, "control");
                    let _ = tx.send(cmd);
                }
                Ok(None) => {
                    // Status replies go only to loopback senders: never to an address learnt
                    // from the network beyond this machine.
                    if !from.ip().is_loopback() {
                        counters.control_rejected.fetch_add(1, Relaxed);
                        continue;
                    }
                    let mut args = Vec::new();
                    for (k, v) in counters.snapshot() {
                        args.push(rosc::OscType::String(k.into()));
                        args.push(rosc::OscType::Long(v as i64));
                    }
                    osc::encode_rosc(
                        &rosc::OscPacket::Message(rosc::OscMessage {
                            addr: "/koma/status/reply".into(),
                            args,
                        }),
                        &mut reply,
                    );
                    let _ = sock.send_to(&reply, from).await;
                }
                Err((addr, e)) => {
                    counters.control_rejected.fetch_add(1, Relaxed);
                    tracing::warn!(address = %addr, from = %from, error = %e, "control message rejected");
                }
            }
        }
    }
}
