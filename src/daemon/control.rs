//! The control task: control datagrams in, [`ControlCmd`]s broadcast to every input task,
//! and `/koma/status` answered with the counters (to loopback senders only).

use std::net::IpAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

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

/// Whether a sender may change settings: loopback senders, and those the configuration
/// allows (the same rule as status replies, which only loopback senders get).
pub(crate) fn may_control(from: IpAddr, allow: &[IpAddr]) -> bool {
    from.is_loopback() || allow.contains(&from)
}

/// At most this many pipeline restarts (window, lookahead, rule) a second: each restart
/// finishes a take and starts another, so a flood of them would flood the outputs too.
pub(crate) const RESTARTS_PER_S: u32 = 4;

/// At most `max` of something in each one-second window (pipeline restarts here, a stream's
/// new skeletons in the input).
#[derive(Debug, Clone, Copy)]
pub(crate) struct PerSecond {
    window_start: Instant,
    used: u32,
    max: u32,
}

impl PerSecond {
    /// A first window starting at `now`.
    pub(crate) fn new(max: u32, now: Instant) -> PerSecond {
        PerSecond {
            window_start: now,
            used: 0,
            max,
        }
    }

    /// Whether one more may happen at `now` (and takes it).
    pub(crate) fn take(&mut self, now: Instant) -> bool {
        if now.duration_since(self.window_start) >= Duration::from_secs(1) {
            self.window_start = now;
            self.used = 0;
        }
        if self.used < self.max {
            self.used += 1;
            true
        } else {
            false
        }
    }
}

/// `pipeline`: the configured settings, which live control changes must keep fitting the
/// output delay D (the same check as `check-config`); `allow`: senders besides loopback.
pub(crate) async fn control_task(
    sock: UdpSocket,
    tx: broadcast::Sender<ControlCmd>,
    counters: Arc<Counters>,
    mut pipeline: PipelineSection,
    allow: Vec<IpAddr>,
    shutdown: CancellationToken,
) {
    let mut restarts = PerSecond::new(RESTARTS_PER_S, Instant::now());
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
                    if !may_control(from.ip(), &allow) {
                        counters.control_rejected.fetch_add(1, Relaxed);
                        tracing::warn!(from = %from, "control change from a sender that is neither loopback nor in control.allow rejected");
                        continue;
                    }
                    let restarts_pipeline = matches!(
                        cmd,
                        ControlCmd::Window { .. }
                            | ControlCmd::Lookahead { .. }
                            | ControlCmd::Rule { .. }
                    );
                    if restarts_pipeline && !restarts.take(Instant::now()) {
                        counters.control_rejected.fetch_add(1, Relaxed);
                        tracing::debug!(%cmd, "control change rejected: more than {RESTARTS_PER_S} pipeline restarts a second");
                        continue;
                    }
                    if let Some(next) = with_cmd(&pipeline, &cmd) {
                        if let Some((need, why)) = next.min_delay_ms() {
                            if need > pipeline.delay_ms {
                                counters.control_rejected.fetch_add(1, Relaxed);
                                tracing::warn!(%cmd, from = %from, delay_ms = pipeline.delay_ms, min_delay_ms = need, "control change rejected: it no longer fits the output delay D ({why})");
                                continue;
                            }
                        }
                        if cmd.stream().is_none() {
                            pipeline = next;
                        }
                    }
                    counters.control_applied.fetch_add(1, Relaxed);
                    tracing::info!(%cmd, from = %from, "control");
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_or_allowed_senders_control() {
        let lan: IpAddr = "192.0.2.7".parse().unwrap();
        assert!(may_control("127.0.0.1".parse().unwrap(), &[]));
        assert!(may_control("::1".parse().unwrap(), &[]));
        assert!(!may_control(lan, &[]));
        assert!(may_control(lan, &[lan]));
    }

    #[test]
    fn restarts_are_rationed_per_second() {
        let mut b = PerSecond::new(RESTARTS_PER_S, Instant::now());
        let t = b.window_start;
        let taken = (0..100).filter(|_| b.take(t)).count();
        assert_eq!(taken, RESTARTS_PER_S as usize);
        assert!(b.take(t + Duration::from_secs(1)));
    }
}
