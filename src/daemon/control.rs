//! The control task: control datagrams in, [`ControlCmd`]s broadcast to every input task,
//! and `/koma/status` answered with the counters (to loopback senders only).

use std::net::IpAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Instant;

use tokio::net::UdpSocket;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::daemon::config::PipelineSection;
use crate::daemon::metrics::Counters;
use crate::daemon::rate::PerSecond;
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
pub(crate) const RESTARTS_PER_S: usize = 4;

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
    let mut restarts = PerSecond::new([RESTARTS_PER_S], Instant::now());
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
                    let mut status = counters.snapshot();
                    status.extend(delay_status(&pipeline));
                    encode_status_reply(&status, &mut reply);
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

/// The status reply's delay entries: D, and the delay each common capture rate runs at
/// (D, or the rate's floor where that is longer), µs.
fn delay_status(pipeline: &PipelineSection) -> Vec<(&'static str, u64)> {
    const KEYS: [&str; 13] = [
        "delay_us_at_24fps",
        "delay_us_at_25fps",
        "delay_us_at_30fps",
        "delay_us_at_48fps",
        "delay_us_at_50fps",
        "delay_us_at_60fps",
        "delay_us_at_72fps",
        "delay_us_at_90fps",
        "delay_us_at_100fps",
        "delay_us_at_120fps",
        "delay_us_at_144fps",
        "delay_us_at_200fps",
        "delay_us_at_240fps",
    ];
    let us = |ms: f64| (ms * 1000.0).round() as u64;
    std::iter::once(("delay_us", us(pipeline.delay_ms)))
        .chain(KEYS.iter().zip(pipeline.per_rate()).map(|(k, r)| {
            debug_assert!(k.ends_with(&format!("_{:.0}fps", r.fps)));
            (*k, us(r.delay_ms))
        }))
        .collect()
}

#[cfg(test)]
mod tests {
    /// `/koma/status` says what each common capture rate runs at: D where the rate keeps
    /// time at it, the rate's own floor where it needs more.
    #[test]
    fn status_says_the_delay_each_rate_runs_at() {
        let mut p = crate::daemon::config::Config::default_config().pipeline;
        p.delay_ms = 100.0;
        let st = super::delay_status(&p);
        let get = |k: &str| st.iter().find(|e| e.0 == k).unwrap().1;
        assert_eq!(get("delay_us"), 100_000);
        assert_eq!(get("delay_us_at_24fps"), 166_667);
        assert_eq!(get("delay_us_at_30fps"), 166_667);
        assert_eq!(get("delay_us_at_100fps"), 170_000);
        assert_eq!(st.len(), 14);
        p.delay_ms = 300.0;
        let st = super::delay_status(&p);
        assert!(st.iter().all(|e| e.1 == 300_000), "{st:?}");
    }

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
        let t = Instant::now();
        let mut b = PerSecond::new([RESTARTS_PER_S], t);
        let taken = (0..100).filter(|_| b.take(t)).count();
        assert_eq!(taken, RESTARTS_PER_S);
        assert!(b.take(t + std::time::Duration::from_secs(1)));
    }
}
