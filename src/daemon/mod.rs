//! The live daemon: tokio wiring of UDP inputs → one
//! [`StreamCore`](crate::core::stream::StreamCore) per performer → outputs.
//!
//! Owns: sockets, tasks, queues, counters and shutdown. Layout:
//! - per input, one task per socket of its `SO_REUSEPORT` group ([`workers`]; one per core
//!   by default, one for koma inputs): datagrams come in batches (`recvmmsg`,
//!   [`net`]) and are walked without allocating. The kernel keeps each sender on one
//!   socket, so a task owns its streams outright — no locks on the hot path — and runs
//!   their pipelines inline; only stream admission is shared;
//! - one task per network output (VMC poses, koma events) behind a bounded queue; the BVH
//!   recorder and the JSON-lines writer are threads behind crossbeam channels (file I/O
//!   blocks; a JSON-lines writer still blocked at shutdown is left behind after a grace). A
//!   full queue drops the event and counts it: a slow or dead output never stalls an input;
//! - a control task for live parameter changes, broadcast to the input tasks;
//! - the previs page: a [web output](previs::output) behind a bounded queue like the others, and
//!   its [server](previs::server) (HTTP and a WebSocket per page, each page behind its own bounded
//!   queue);
//! - [`run`] takes already-bound sockets and a cancellation token, so tests bind port 0 and
//!   pass them in; on cancel every stream is finished (pipelines flushed, recordings closed)
//!   and every task drained before `run` returns.
//!
//! Rooms:
//! - [`config`]: the TOML configuration (`config::read`: section by section;
//!   `config::reader`: the strict reading of a value; `config::pipeline`: the delay plan);
//! - [`net`]: batched socket I/O (`recvmmsg`, `sendmmsg`);
//! - [`input`]: one task per input socket (`input::workers`: the socket group;
//!   `input::admission`: which sender may hold a stream slot, and the count the workers
//!   share; `input::session`: one stream's lifecycle; `input::koma`: koma's own addresses);
//! - [`bus`]: events from inputs to outputs; [`sinks`]: the outputs (`sinks::vmc`: the VMC
//!   sender, its queue and doorbell);
//! - [`previs`]: the previs page (its server and its output);
//! - [`control`]: the control task; [`metrics`]: counters; [`rate`]: the one rate limiter.
//!
//! This file binds the sockets and runs the whole.

pub mod bus;
pub mod config;
pub mod control;
pub mod input;
pub mod metrics;
pub mod net;
#[doc(hidden)]
pub mod path_bench;
pub mod previs;
pub mod rate;
pub mod sinks;

use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::{Context, Result};
use tokio::net::UdpSocket;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::daemon::bus::{Bus, OutHandle, OutTx};
use crate::daemon::config::{Config, Input, InputKind, Passthrough, SendMode, Sink};
use crate::daemon::control::control_task;
use crate::daemon::input::workers;
use crate::daemon::input::InputTask;
use crate::daemon::metrics::Counters;
use crate::daemon::previs::output::{web_output, WebView};
use crate::daemon::previs::server::Hub;
use crate::daemon::sinks::events::events_output;
use crate::daemon::sinks::jsonl::jsonl_output;
use crate::daemon::sinks::local_for;
use crate::daemon::sinks::recorder::recorder;
use crate::daemon::sinks::vmc::vmc_sender;

/// Sockets bound before the daemon starts (tests bind port 0 and pass them in).
pub struct Sockets {
    /// One socket per configured input.
    pub inputs: Vec<std::net::UdpSocket>,
    /// Per input (same order; missing or empty = none yet): the other sockets of its
    /// `SO_REUSEPORT` group, bound together with it so that no datagram can arrive before the
    /// group is whole (a sender whose first datagrams reached a smaller group could be hashed
    /// to another worker afterwards, its stream split in two). [`bind`] fills it (`workers`
    /// of each input); [`workers::group`] binds them for sockets bound elsewhere. An input
    /// without siblings runs on one worker.
    pub siblings: Vec<Vec<std::net::UdpSocket>>,
    pub control: Option<std::net::UdpSocket>,
    /// The previs page's TCP listener (`None`: no page).
    pub web: Option<std::net::TcpListener>,
}

/// Binds an input socket: non-blocking, a large receive buffer (8 MiB requested), and
/// `SO_REUSEPORT`, so the input's workers can bind beside it (a port already held elsewhere
/// is still refused as in use; see [`workers::bind_reuseport`]).
pub fn bind_udp(addr: SocketAddr) -> Result<std::net::UdpSocket> {
    workers::bind_reuseport(addr)
}

/// Binds the control socket: non-blocking, alone on its port.
fn bind_control(addr: SocketAddr) -> Result<std::net::UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))?;
    s.bind(&addr.into())
        .with_context(|| format!("binding {addr}"))?;
    s.set_nonblocking(true)?;
    Ok(s.into())
}

/// Binds every socket the configuration names; warns about non-loopback binds.
pub fn bind(cfg: &Config) -> Result<Sockets> {
    let mut inputs = Vec::new();
    let mut siblings = Vec::new();
    for (i, inp) in cfg.inputs.iter().enumerate() {
        if !inp.bind.ip().is_loopback() {
            tracing::warn!(input = i, bind = %inp.bind, "input bound beyond loopback: any host that can reach it can drive koma");
        }
        let first = bind_udp(inp.bind).with_context(|| format!("inputs[{i}]"))?;
        let mut group = workers::group(first, workers::wanted(inp));
        inputs.push(group.remove(0));
        siblings.push(group);
    }
    let control = if cfg.control.enabled {
        if !cfg.control.bind.ip().is_loopback() {
            tracing::warn!(bind = %cfg.control.bind, "control port bound beyond loopback");
        }
        Some(bind_control(cfg.control.bind).context("control")?)
    } else {
        None
    };
    let web = if cfg.web.enabled {
        if !cfg.web.bind.ip().is_loopback() {
            tracing::warn!(bind = %cfg.web.bind, "previs page bound beyond loopback: any host that can reach it can watch the streams");
        }
        Some(
            previs::server::bind_tcp(cfg.web.bind)
                .context("web (the previs page; `[web] enabled = false` turns it off)")?,
        )
    } else {
        None
    };
    Ok(Sockets {
        inputs,
        siblings,
        control,
        web,
    })
}

/// Runs the daemon until `shutdown` is cancelled; returns its counters.
pub async fn run(
    cfg: Config,
    sockets: Sockets,
    shutdown: CancellationToken,
) -> Result<Arc<Counters>> {
    run_with(cfg, sockets, shutdown, Arc::new(Counters::default())).await
}

/// [`run`] with counters the caller can watch while it runs.
/// Queue slots kept per output for stream starts and ends: two per stream slot of every
/// input, at most [`MAX_LIFECYCLE_RESERVE`].
fn lifecycle_reserve(cfg: &Config) -> usize {
    (2 * cfg.limits.max_streams * cfg.inputs.len().max(1)).clamp(16, MAX_LIFECYCLE_RESERVE)
}

/// The most queue slots kept for stream starts and ends per output.
pub(crate) const MAX_LIFECYCLE_RESERVE: usize = 65536;

/// An output queue's capacity and the part of it kept for stream starts and ends: every
/// queue holds `queue` events plus that reserve, never dropped for frames (a recording or a
/// VMC hold must see its stream end).
pub(crate) fn queue_sizes(cfg: &Config) -> (usize, usize) {
    let reserve = lifecycle_reserve(cfg);
    (cfg.limits.queue + reserve, reserve)
}

/// Where datagrams from the output sockets bound at `own` come from: each address, and for
/// one bound to every address, its port at each of this host's addresses.
fn own_addresses(own: &[SocketAddr]) -> Arc<[SocketAddr]> {
    let local = if own.iter().any(|a| a.ip().is_unspecified()) {
        config::checks::local_addresses()
    } else {
        Vec::new()
    };
    own.iter()
        .flat_map(|a| {
            let each: Vec<SocketAddr> = if a.ip().is_unspecified() {
                local
                    .iter()
                    .map(|ip| SocketAddr::new(*ip, a.port()))
                    .collect()
            } else {
                vec![*a]
            };
            each
        })
        .collect()
}

/// Descriptors the daemon may need besides the page's connections: two recordings per
/// stream slot of every input for each BVH output, and a socket per input worker and output.
pub(crate) fn reserved_descriptors(cfg: &Config) -> usize {
    let slots = cfg.limits.max_streams * cfg.inputs.len().max(1);
    let recorders = cfg
        .outputs
        .iter()
        .filter(|o| matches!(o, Sink::Bvh { .. }))
        .count();
    let workers: usize = cfg.inputs.iter().map(workers::wanted).sum();
    2 * slots * recorders + workers + cfg.outputs.len() + 1
}

/// The previs page's limits from `[web]`, its connection cap lowered (and said so) so that
/// the recordings keep their descriptors under the process's `RLIMIT_NOFILE`.
fn web_limits(cfg: &Config) -> previs::server::WebLimits {
    let (nofile, reserved) = (previs::guard::nofile_limit(), reserved_descriptors(cfg));
    let max_connections =
        previs::guard::connection_budget(cfg.web.max_connections, nofile, reserved);
    if max_connections < cfg.web.max_connections {
        tracing::warn!(
            max_connections,
            asked = cfg.web.max_connections,
            nofile,
            reserved,
            "previs page: fewer connections than web.max_connections, so that recordings and sockets keep their descriptors (raise `ulimit -n`)"
        );
    }
    previs::server::WebLimits {
        max_pages: cfg.web.max_pages.min(max_connections),
        max_connections,
        header_timeout: std::time::Duration::from_secs_f64(cfg.web.header_timeout_ms / 1e3),
        idle_timeout: std::time::Duration::from_secs_f64(cfg.web.idle_timeout_ms / 1e3),
        allowed_hosts: cfg.web.allowed_hosts.clone(),
    }
}

/// A VMC output's handle on the bus, its events going to `tx` (the sender's queue).
pub(crate) fn vmc_handle(
    tx: OutTx,
    reserve: usize,
    send: SendMode,
    passthrough: Passthrough,
) -> OutHandle {
    OutHandle {
        poses: true,
        changes_only: send == SendMode::Change,
        passthrough: passthrough != Passthrough::Off,
        ..OutHandle::new(tx, reserve)
    }
}

pub async fn run_with(
    cfg: Config,
    sockets: Sockets,
    shutdown: CancellationToken,
    counters: Arc<Counters>,
) -> Result<Arc<Counters>> {
    let tracker = TaskTracker::new();
    let pcfg = cfg.pipeline.load()?;
    let mut outs = Vec::new();
    // Threads of the outputs that block (recorders) or keep time (VMC senders).
    let mut threads = Vec::new();
    // JSON-lines writers: threads too, but never waited on past their grace at shutdown.
    let mut jsonl = Vec::new();
    let (cap, reserve) = queue_sizes(&cfg);
    // The output sockets' addresses: a datagram from one of them at an input is this
    // daemon's own output come back (an output aimed at an input), dropped.
    let mut own = Vec::new();
    for o in &cfg.outputs {
        match o.clone() {
            Sink::Vmc {
                target,
                bundle_bytes,
                send,
                passthrough,
            } => {
                let (tx, rx) = bus::queue::bounded(cap);
                let sock = std::net::UdpSocket::bind(local_for(target))?;
                own.push(sock.local_addr()?);
                let c = counters.clone();
                let (tx, bell) = sinks::vmc::sender_queue(tx, passthrough);
                threads.push(
                    std::thread::Builder::new()
                        .name("koma-vmc-out".into())
                        .spawn(move || {
                            vmc_sender(rx, &bell, sock, target, bundle_bytes, send, passthrough, c)
                        })?,
                );
                outs.push(vmc_handle(tx, reserve, send, passthrough));
            }
            Sink::Events { target } => {
                let (tx, rx) = mpsc::channel(cap);
                let sock = UdpSocket::bind(local_for(target)).await?;
                own.push(sock.local_addr()?);
                tracker.spawn(events_output(rx, sock, target, counters.clone()));
                outs.push(OutHandle {
                    events: true,
                    ..OutHandle::new(OutTx::Async(tx), reserve)
                });
            }
            Sink::Jsonl { path } => {
                let (tx, rx) = crossbeam_channel::bounded(cap);
                jsonl.push(jsonl_output(rx, path, counters.clone())?);
                outs.push(OutHandle {
                    events: true,
                    ..OutHandle::new(OutTx::Thread(tx), reserve)
                });
            }
            Sink::Bvh { dir, raw, limited } => {
                let (tx, rx) = crossbeam_channel::bounded(cap.max(1024 + reserve));
                let c = counters.clone();
                let max_open = cfg.limits.max_streams * cfg.inputs.len().max(1);
                threads.push(std::thread::spawn(move || recorder(rx, dir, c, max_open)));
                outs.push(OutHandle {
                    raw,
                    limited,
                    ..OutHandle::new(OutTx::Thread(tx), reserve)
                });
            }
        }
    }
    // The previs page: an output of every input, and its server.
    let mut web_out = None;
    if let Some(listener) = sockets.web {
        let hub = Arc::new(Hub::default());
        let (tx, rx) = mpsc::channel(cfg.limits.queue.max(1024) + reserve);
        let view = WebView {
            grid_fps: pcfg.grid_fps,
            delay_ms: pcfg.output_delay_s.unwrap_or(0.0) * 1e3,
        };
        tracker.spawn(web_output(rx, hub.clone(), counters.clone(), view));
        let gate = hub.gate();
        tracker.spawn(previs::server::serve(
            listener,
            hub,
            counters.clone(),
            shutdown.clone(),
            web_limits(&cfg),
        ));
        web_out = Some(OutHandle {
            raw: true,
            limited: true,
            events: true,
            analysis: true,
            gate: Some(gate),
            ..OutHandle::new(OutTx::Async(tx), reserve)
        });
    }
    let own_outputs = own_addresses(&own);
    let (ctl_tx, _) = broadcast::channel(64);
    let mut siblings = sockets.siblings.into_iter();
    for (i, sock) in sockets.inputs.into_iter().enumerate() {
        let bound_with = siblings.next().unwrap_or_default();
        // This input's streams go to the outputs that route from it.
        let routed: Vec<OutHandle> = outs
            .iter()
            .enumerate()
            .filter(|&(o, _)| cfg.routes(o, i))
            .map(|(_, h)| h.clone())
            .chain(web_out.clone())
            .collect();
        let input = match cfg.inputs.get(i) {
            Some(input) => input.clone(),
            None => Input {
                bind: sock.local_addr()?,
                ..Input::new(InputKind::Vmc)
            },
        };
        // One task per socket of the input's SO_REUSEPORT group, each owning the streams of
        // the senders the kernel sends it; they share the admission count.
        // The group as bound: growing it now could move a sender whose first datagrams are
        // already queued to another worker (a socket passed in alone runs on one).
        let group: Vec<std::net::UdpSocket> = std::iter::once(sock).chain(bound_with).collect();
        tracing::debug!(input = %input.bind, workers = group.len(), "receive workers");
        let admission = Arc::new(crate::daemon::input::admission::Admission::default());
        let routed = Arc::new(routed);
        for (worker, sock) in group.into_iter().enumerate() {
            match workers::set_receive_buffer(&sock, input.receive_buffer) {
                Ok(got) if got < input.receive_buffer && worker == 0 => tracing::info!(
                    input = %input.bind,
                    granted_kib = got >> 10,
                    asked_kib = input.receive_buffer >> 10,
                    "receive buffer capped by net.core.rmem_max (many performers at once may overflow it: see kernel_dropped; raise it with `sysctl -w net.core.rmem_max={}`)",
                    input.receive_buffer
                ),
                Ok(_) => {}
                Err(e) => tracing::warn!(input = %input.bind, error = %e, "receive buffer not set"),
            }
            sock.set_nonblocking(true)?;
            let sock = UdpSocket::from_std(sock)?;
            let mut task = InputTask::new(
                input.clone(),
                cfg.limits.clone(),
                pcfg.clone(),
                Bus::new(routed.clone(), counters.clone()),
                admission.clone(),
                worker,
            );
            task.own_outputs = own_outputs.clone();
            tracker.spawn(task.run(sock, ctl_tx.subscribe(), shutdown.clone()));
        }
    }
    if let Some(sock) = sockets.control {
        sock.set_nonblocking(true)?;
        let sock = UdpSocket::from_std(sock)?;
        tracker.spawn(control_task(
            sock,
            ctl_tx.clone(),
            counters.clone(),
            cfg.pipeline.clone(),
            cfg.control.allow.clone(),
            shutdown.clone(),
        ));
    }
    drop(ctl_tx);
    drop(outs);
    drop(web_out);
    tracker.close();
    tracker.wait().await;
    // Every input has stopped: the JSON-lines writers have their grace to write what is
    // queued (one blocked on a FIFO or pipe nobody reads is left behind, said and counted).
    let deadline = std::time::Instant::now() + sinks::jsonl::SHUTDOWN_GRACE;
    for j in jsonl {
        j.finish(deadline, &counters).await;
    }
    for t in threads {
        let _ = t.join();
    }
    Ok(counters)
}
