//! `koma run`, `koma check-config`, `koma replay` and `koma monitor`: the live commands, each
//! on the shared [runtime](crate::runtime).

use std::net::SocketAddr;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{load, ReplayArgs};
use crate::bvh::retarget::BoneMap;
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

/// `koma replay`: the format and bone map from the options, then the paced send.
pub(super) fn cmd_replay(a: &ReplayArgs) -> Result<()> {
    let format = match a.format.as_str() {
        "koma" => Format::KomaOsc,
        "vmc" => Format::Vmc {
            bundle_bytes: a.bundle_bytes,
        },
        f => bail!("--format: expected 'koma' or 'vmc', found '{f}'"),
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
