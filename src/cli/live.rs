//! `koma run`, `koma check-config`, `koma replay`, `koma monitor`, `koma status` and
//! `koma control`: the live commands, each on the shared [runtime](crate::runtime) (status and
//! control are one datagram each way, on a plain socket).

use std::net::SocketAddr;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{load, ReplayArgs};
use crate::bvh::retarget::{BoneMap, Retarget};
use crate::core::settings;
use crate::peers::replay::Format;
use crate::runtime::{cancel_on_signals, init_tracing, runtime, ProgressOut};

pub(super) fn load_config(path: Option<&Path>) -> Result<crate::daemon::config::Config> {
    match path {
        None => Ok(crate::daemon::config::Config::default_config()),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let mut c = crate::daemon::config::Config::from_toml(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            // A relative parts or skeleton path is the config file's neighbour, wherever koma
            // runs from.
            let dir = p.parent().unwrap_or(Path::new(""));
            for (i, input) in c.inputs.iter_mut().enumerate() {
                input
                    .load_skeleton(dir, &format!("inputs[{i}]"))
                    .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            }
            if let Some(parts) = &c.pipeline.parts {
                if parts.is_relative() && !crate::core::parts::PartsFile::is_shipped(parts) {
                    let dir = p.parent().unwrap_or(Path::new(""));
                    c.pipeline.parts = Some(dir.join(parts));
                }
            }
            Ok(c)
        }
    }
}

pub(super) fn cmd_check_config(file: &Path) -> Result<()> {
    let c = load_config(Some(file))?;
    // The parts file is part of the configuration: read and check it too.
    c.pipeline
        .load()
        .with_context(|| format!("{}: pipeline.parts", file.display()))?;
    println!(
        "{}: ok — {} input(s), {} output(s), delay {} ms",
        file.display(),
        c.inputs.len(),
        c.outputs.len(),
        c.pipeline.delay_ms
    );
    // What each common capture rate gets: D, or the longer delay its rate needs.
    println!("  live, by capture rate:");
    for r in c.pipeline.per_rate() {
        println!("    {}", r.describe());
    }
    Ok(())
}

pub(super) fn cmd_run(config: Option<&Path>) -> Result<()> {
    init_tracing();
    let cfg = load_config(config)?;
    // The parts file is read before anything listens, so a missing one stops `koma run`
    // before it says "listening".
    cfg.pipeline.load().context("pipeline.parts")?;
    let rt = runtime()?;
    rt.block_on(async move {
        // Signals are handled from before "listening", so a Ctrl-C right after it stops
        // the daemon cleanly.
        let token = tokio_util::sync::CancellationToken::new();
        cancel_on_signals(token.clone());
        let sockets = crate::daemon::bind(&cfg)?;
        for (i, s) in sockets.inputs.iter().enumerate() {
            tracing::info!(input = i, kind = %cfg.inputs[i].kind, bind = %s.local_addr()?, "listening");
        }
        for o in &cfg.outputs {
            tracing::info!(output = %o, "output");
        }
        // What an operator waits: D, and what the common rates run at where they need more.
        let plans = cfg.pipeline.per_rate();
        let (lo, hi) = plans.iter().fold((f64::MAX, 0.0f64), |(lo, hi), r| {
            (lo.min(r.delay_ms), hi.max(r.delay_ms))
        });
        tracing::info!(
            delay_ms = cfg.pipeline.delay_ms,
            "output delay D; a stream runs at D or its rate's floor, {lo:.0}-{hi:.0} ms at the common rates (koma check-config lists each)"
        );
        if let Some(w) = &sockets.web {
            let url = crate::daemon::previs::server::url(w.local_addr()?);
            tracing::info!(url = %url, "previs page");
            eprintln!("koma: previs page at {url} (read-only)");
        }
        let counters = crate::daemon::run(cfg, sockets, token).await?;
        let summary: Vec<String> = counters.snapshot().into_iter().filter(|(_, v)| *v > 0).map(|(k, v)| format!("{k}={v}")).collect();
        if summary.is_empty() {
            eprintln!("koma: stopped; nothing arrived");
        } else {
            eprintln!("koma: stopped; {}", summary.join(" "));
        }
        if let (Some(p50), Some(p99)) = (counters.latency_quantile_us(0.5), counters.latency_quantile_us(0.99)) {
            eprintln!("koma: added latency beyond the delay: p50 < {p50} µs, p99 < {p99} µs");
        }
        if let (Some(p50), Some(p99)) = (counters.jitter_quantile_us(0.5), counters.jitter_quantile_us(0.99)) {
            eprintln!("koma: send time against the ideal grid (± error): p50 < {p50} µs, p99 < {p99} µs");
        }
        Ok(())
    })
}

/// `host:port` to one address, as the configuration reads its binds and targets
/// ([`resolve`](crate::daemon::config::resolve): `localhost` is 127.0.0.1, other names are
/// looked up, IPv4 preferred — the daemon binds 127.0.0.1).
pub(super) fn resolve_target(to: &str) -> Result<SocketAddr> {
    crate::daemon::config::resolve(to).with_context(|| {
        format!("--to {to}: expected host:port (127.0.0.1:39541, localhost:39541) whose name has an address")
    })
}

/// The line `koma replay --format vmc` says before sending when joints of the take have no
/// VMC bone of their own (`None`: every joint is sent): how many, and the first few by name.
fn vmc_not_sent_line(rt: &Retarget, joints: usize) -> Option<String> {
    const NAMED: usize = 5;
    let n = rt.not_sent.len();
    if n == 0 {
        return None;
    }
    let mut names = rt.not_sent[..n.min(NAMED)].join(", ");
    if n > NAMED {
        names.push_str(", …");
    }
    Some(format!(
        "koma replay: {n} of {joints} joints {} not sent (no VMC HumanBodyBones bone of their own in bone map '{}'): {names} (use --format koma to send every joint)",
        if n == 1 { "is" } else { "are" },
        rt.family
    ))
}

/// `koma replay`: the format and bone map from the options, then the paced send.
pub(super) fn cmd_replay(a: &ReplayArgs) -> Result<()> {
    let format = match a.format {
        super::ReplayFormat::Koma => Format::KomaOsc,
        super::ReplayFormat::Vmc => Format::Vmc {
            bundle_bytes: a.bundle_bytes,
        },
    };
    let bonemap = match &a.bonemap {
        // A file of that name first; otherwise a shipped map by name (`--bonemap mixamo`).
        Some(p) if !p.exists() && p.to_str().and_then(BoneMap::named).is_some() => {
            p.to_str().and_then(BoneMap::named)
        }
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| {
                format!(
                    "--bonemap {}: neither a file nor a shipped map ({})",
                    p.display(),
                    BoneMap::shipped_names()
                )
            })?;
            Some(BoneMap::parse(&text, &p.display().to_string())?)
        }
        None => None,
    };
    let target = resolve_target(a.to.as_deref().unwrap_or(match format {
        Format::KomaOsc => settings::ports::KOMA_INPUT,
        Format::Vmc { .. } => settings::ports::VMC_INPUT,
    }))?;
    let file = &a.file;
    let m = load(file)?;
    // VMC: the bone map detected once for every performer, and the joints it leaves out
    // said once, before anything is sent.
    let bonemap = match (format, bonemap) {
        (Format::Vmc { .. }, None) => Some(BoneMap::detect(&m.skeleton)?),
        (_, b) => b,
    };
    if let (Format::Vmc { .. }, Some(map)) = (format, &bonemap) {
        let rt = Retarget::new(&m.skeleton, map)?;
        if let Some(line) = vmc_not_sent_line(&rt, m.skeleton.joints.len()) {
            eprintln!("{line}");
        }
    }
    let stream = a.stream.clone().unwrap_or_else(|| {
        file.file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "replay".into())
    });
    let opts = crate::peers::replay::ReplayOptions {
        format,
        target,
        stream,
        speed: a.speed,
        looped: a.looped,
        start: a.start,
        frames: a.frames,
        end: true,
    };
    let rt = runtime()?;
    let mut refused = 0usize;
    let mut told_refused = false;
    let performers = a.performers as usize;
    let total = (!opts.looped).then(|| (opts.frames_per_pass(&m) * performers) as u64);
    let mut shown = ProgressOut::new(total);
    let frame_time = m.frame_time;
    let mut elapsed = std::time::Duration::ZERO;
    let m = std::sync::Arc::new(m);
    let sent = rt.block_on(async {
        let token = tokio_util::sync::CancellationToken::new();
        cancel_on_signals(token.clone());
        crate::peers::replay::replay_performers(
            m,
            &opts,
            bonemap.map(std::sync::Arc::new),
            performers,
            token,
            |p| {
                refused = p.refused;
                elapsed = p.elapsed;
                // Said when it happens, not only in the summary at the end of the take (a
                // receiver that starts later still gets the rest).
                if p.refused > 0 && !told_refused && p.sent < p.total {
                    told_refused = true;
                    shown.println(&format!(
                        "koma replay: nothing is listening at {} (connection refused); still sending",
                        opts.target
                    ));
                }
                shown.update(p.sent as u64, || {
                    let total = if p.total == usize::MAX {
                        "∞".to_string()
                    } else {
                        p.total.to_string()
                    };
                    format!(
                        "{} → {}: {}/{} frames, {:.1} s",
                        opts.stream,
                        opts.target,
                        p.sent,
                        total,
                        p.elapsed.as_secs_f64()
                    )
                });
            },
        )
        .await
    })?;
    shown.finish();
    if refused > 0 {
        eprintln!(
            "warning: {} refused {refused} datagram{} (ICMP port unreachable): nothing is listening there — is `koma run` running, with an input of this format on that port?",
            opts.target,
            if refused == 1 { "" } else { "s" }
        );
    }
    if a.json {
        let v = serde_json::json!({
            "file": file.display().to_string(),
            "stream": opts.stream,
            "target": opts.target.to_string(),
            "format": a.format,
            "performers": performers,
            "frames_sent": sent,
            "seconds": elapsed.as_secs_f64(),
            "refused_datagrams": refused,
        });
        println!("{v}");
        return Ok(());
    }
    // Several performers: the rate they kept, against the rate planned (a sender machine
    // that cannot keep up sends less than the load asked for).
    let (name, rate) = if performers > 1 {
        let secs = elapsed.as_secs_f64().max(1e-9);
        let planned = if opts.speed > 0.0 {
            format!(
                "; planned {:.0}",
                performers as f64 * opts.speed / frame_time
            )
        } else {
            String::new()
        };
        (
            format!("{0}-1 … {0}-{performers}", opts.stream),
            format!(
                " as {performers} performers in {secs:.1} s ({:.0} frames/s{planned})",
                sent as f64 / secs
            ),
        )
    } else {
        (opts.stream.clone(), String::new())
    };
    println!(
        "{name}: sent {sent} frames to {}{rate} (UDP: delivery is not confirmed{})",
        opts.target,
        if refused > 0 {
            "; refused, see above"
        } else {
            ""
        }
    );
    Ok(())
}

pub(super) fn cmd_monitor(bind: SocketAddr, seconds: Option<f64>) -> Result<()> {
    crate::peers::monitor::run(bind, seconds, &mut std::io::stdout())
}

/// A socket connected to the daemon's control port at `control` (`host:port`).
fn control_socket(control: &str) -> Result<(std::net::UdpSocket, SocketAddr)> {
    let to = crate::daemon::config::resolve(control).with_context(|| {
        format!(
            "--control {control}: expected host:port (127.0.0.1:39542) whose name has an address"
        )
    })?;
    let local = if to.is_ipv4() {
        "127.0.0.1:0"
    } else {
        "[::1]:0"
    };
    let sock = std::net::UdpSocket::bind(local).context("binding a local UDP socket")?;
    sock.connect(to)
        .with_context(|| format!("--control {control}"))?;
    sock.set_read_timeout(Some(std::time::Duration::from_secs(2)))?;
    Ok((sock, to))
}

/// One `/koma/status` round trip: the counters by name, in the daemon's order.
fn ask_status(sock: &std::net::UdpSocket, to: SocketAddr) -> Result<Vec<(String, i64)>> {
    use crate::protocol::control::{encode_status_request, parse_status_reply, STATUS_REPLY};
    let mut buf = Vec::new();
    encode_status_request(&mut buf);
    sock.send(&buf)
        .with_context(|| format!("sending /koma/status to {to}"))?;
    let mut reply = vec![0u8; 65536];
    let n = match sock.recv(&mut reply) {
        Ok(n) => n,
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock
                    | std::io::ErrorKind::TimedOut
                    | std::io::ErrorKind::ConnectionRefused
            ) =>
        {
            bail!(
                "no status reply from {to} within 2 s: is `koma run` running with [control] enabled on that port (replies go to loopback senders only)?"
            )
        }
        Err(e) => return Err(e).with_context(|| format!("waiting for the reply from {to}")),
    };
    parse_status_reply(&reply[..n])
        .with_context(|| format!("{to}: answered with something other than {STATUS_REPLY}"))
}

/// `koma status`: the daemon's counters.
pub(super) fn cmd_status(control: &str, json: bool) -> Result<()> {
    let (sock, to) = control_socket(control)?;
    let counters = ask_status(&sock, to)?;
    if json {
        let map: serde_json::Map<String, serde_json::Value> = counters
            .into_iter()
            .map(|(k, v)| (k, serde_json::Value::from(v)))
            .collect();
        println!("{}", serde_json::to_string_pretty(&map)?);
    } else {
        let width = counters.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
        for (k, v) in counters {
            println!("{k:<width$}  {v}");
        }
    }
    Ok(())
}

/// One argument of `koma control`: a whole number as an int, another number as a float,
/// anything else as a string.
fn control_arg(s: &str) -> rosc::OscType {
    if let Ok(i) = s.parse::<i32>() {
        rosc::OscType::Int(i)
    } else if let Ok(f) = s.parse::<f32>() {
        rosc::OscType::Float(f)
    } else {
        rosc::OscType::String(s.to_string())
    }
}

/// `koma control ADDRESS ARGS…`: sends the message, then reads the daemon's
/// `control_applied` / `control_rejected` counters to say which it was.
pub(super) fn cmd_control(control: &str, address: &str, args: &[String]) -> Result<()> {
    if !address.starts_with("/koma/set/") {
        bail!("{address}: live control messages are /koma/set/exposure, /koma/set/ease, /koma/set/window, /koma/set/lookahead or /koma/set/rule (`koma status` for the counters)");
    }
    let (sock, to) = control_socket(control)?;
    let count = |c: &[(String, i64)], k: &str| c.iter().find(|(n, _)| n == k).map_or(0, |x| x.1);
    let before = ask_status(&sock, to)?;
    let mut buf = Vec::new();
    crate::protocol::osc::encode_rosc(
        &rosc::OscPacket::Message(rosc::OscMessage {
            addr: address.to_string(),
            args: args.iter().map(|a| control_arg(a)).collect(),
        }),
        &mut buf,
    );
    sock.send(&buf)
        .with_context(|| format!("sending {address} to {to}"))?;
    // The control task handles datagrams in order: the status asked after the message is
    // answered after it was applied or rejected.
    let after = ask_status(&sock, to)?;
    let applied = count(&after, "control_applied") - count(&before, "control_applied");
    let rejected = count(&after, "control_rejected") - count(&before, "control_rejected");
    let shown = std::iter::once(address.to_string())
        .chain(args.iter().cloned())
        .collect::<Vec<_>>()
        .join(" ");
    if rejected > 0 {
        bail!("{shown}: rejected by {to} (out of range, unknown, not allowed from this address, or more than D allows; the daemon's log says which)");
    }
    if applied > 0 {
        println!("{shown}: applied");
    } else {
        println!("{shown}: sent to {to} (neither applied nor rejected yet)");
    }
    Ok(())
}
