//! `koma demo`: the whole live path on a bundled capture, no hardware and no arguments.
//!
//! Owns: the demo's choreography — the daemon started in-process with the shipped
//! configuration (inputs on ephemeral loopback ports), the bundled CMU capture (embedded in
//! the binary, so it works from any folder) replayed into it in real time with a progress
//! line, and the artefacts left in `./koma-demo/`: the live raw and limited recordings, the
//! report and SVG plots of the same take baked offline with the live settings.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio_util::sync::CancellationToken;

use crate::bvh;
use crate::daemon::config::{Config, InputKind, Sink};
use crate::daemon::{self, metrics::Counters};
use crate::offline::bake::{bake, BakeOptions, OutRate};
use crate::offline::plot;
use crate::peers::replay::{replay, ReplayOptions};

/// CMU 131_01 "Start Walk Stop" (see tests/data/CREDITS.md).
pub const BUNDLED: &[u8] = include_bytes!("../../tests/data/cmu_131_01.bvh");
pub const BUNDLED_NAME: &str = "cmu_131_01.bvh";

pub struct DemoOptions {
    pub dir: PathBuf,
    /// Replay speed (1 = real time).
    pub speed: f64,
    /// Loop the take (the page up) until Ctrl-C or SIGTERM.
    pub keep: bool,
    pub quiet: bool,
}

pub fn run(o: &DemoOptions) -> Result<()> {
    std::fs::create_dir_all(&o.dir).with_context(|| format!("creating {}", o.dir.display()))?;
    let source = o.dir.join(BUNDLED_NAME);
    std::fs::write(&source, BUNDLED).with_context(|| format!("writing {}", source.display()))?;
    let m = bvh::parse_bytes(BUNDLED, BUNDLED_NAME)?;

    let mut cfg = Config::default_config();
    for i in cfg.inputs.iter_mut() {
        i.bind = "127.0.0.1:0".parse().expect("valid");
    }
    cfg.control.enabled = false;
    let rec = o.dir.join("live");
    let _ = std::fs::remove_dir_all(&rec);
    cfg.outputs.push(Sink::Bvh {
        dir: rec.clone(),
        raw: true,
        limited: true,
    });
    let koma_in = cfg
        .inputs
        .iter()
        .position(|i| i.kind == InputKind::KomaOsc)
        .context("the default config has a koma input")?;
    // The previs page on its usual port, or on any free one when that is taken (a daemon
    // already running there).
    let web_bind = cfg.web.bind;
    cfg.web.enabled = false;
    let mut sockets = daemon::bind(&cfg)?;
    sockets.web = Some(match daemon::previs::server::bind_tcp(web_bind) {
        Ok(l) => l,
        Err(_) => daemon::previs::server::bind_tcp("127.0.0.1:0".parse().expect("valid"))?,
    });
    let page = daemon::previs::server::url(sockets.web.as_ref().expect("bound").local_addr()?);
    let target = sockets.inputs[koma_in].local_addr()?;
    let vmc_out = cfg.outputs.iter().find_map(|o| match o {
        Sink::Vmc { target, .. } => Some(*target),
        _ => None,
    });
    let pcfg = cfg.pipeline.pipeline_config();
    if !o.quiet {
        eprintln!(
            "koma demo: the previs page is at {page} (open it in a browser while the take plays{})",
            if o.keep {
                "; it loops until Ctrl-C"
            } else {
                "; --keep loops it until Ctrl-C"
            }
        );
        eprintln!(
            "koma demo: daemon up (koma input {target}{}); replaying {BUNDLED_NAME} ({} frames, {:.1} s at {:.0} fps)",
            vmc_out.map_or(String::new(), |t| format!(", VMC out to {t}")),
            m.frames(),
            m.frames() as f64 * m.frame_time,
            m.fps()
        );
    }
    let rt = crate::runtime::runtime()?;
    let counters = Arc::new(Counters::default());
    rt.block_on(async {
        // Ctrl-C or SIGTERM stops the replay, which ends its stream (the recordings close
        // whole); then the daemon stops.
        let token = CancellationToken::new();
        let stop = CancellationToken::new();
        crate::runtime::cancel_on_signals(stop.clone());
        let daemon = tokio::spawn(daemon::run_with(
            cfg,
            sockets,
            token.clone(),
            counters.clone(),
        ));
        let frame_time = m.frame_time;
        let c = counters.clone();
        let quiet = o.quiet;
        let opts = ReplayOptions {
            format: crate::peers::replay::Format::KomaOsc,
            target,
            stream: "demo".into(),
            speed: o.speed,
            looped: o.keep,
            start: 0,
            frames: None,
            end: true,
        };
        let keep = o.keep;
        let mut shown = (!quiet)
            .then(|| crate::runtime::ProgressOut::new((!keep).then_some(m.frames() as u64)));
        let sent = replay(&m, &opts, stop.clone(), |p| {
            if let Some(shown) = shown.as_mut() {
                shown.update(p.sent as u64, || {
                    // Drawings per second of the take (not of the wall clock, at --speed ≠ 1).
                    let secs = (p.sent as f64 * frame_time).max(1e-3);
                    format!(
                        "  {:>4}/{} frames   {:>4} keys   {:>4} drawings ({:.1}/s)",
                        p.sent,
                        if keep {
                            "∞ (looping; Ctrl-C stops)".to_string()
                        } else {
                            p.total.to_string()
                        },
                        c.keys_out.load(Relaxed),
                        c.drawings_out.load(Relaxed),
                        c.drawings_out.load(Relaxed) as f64 / secs
                    )
                });
            }
        })
        .await?;
        if let Some(shown) = &shown {
            shown.finish();
        }
        // The stream ends when its /koma/end is processed; then stop the daemon.
        let deadline = Instant::now() + Duration::from_secs(5);
        while counters.streams_ended.load(Relaxed) == 0
            && Instant::now() < deadline
            && !token.is_cancelled()
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        token.cancel();
        daemon.await??;
        if !quiet {
            let drawings = counters.drawings_out.load(Relaxed);
            eprintln!(
                "  {sent}/{sent} frames   {} keys   {drawings} drawings ({:.1}/s live) — stream finished",
                counters.keys_out.load(Relaxed),
                drawings as f64 / (sent as f64 * frame_time).max(1e-3)
            );
        }
        anyhow::Ok(())
    })?;

    // Live recordings, under plain names.
    let mut outputs = vec![source.clone()];
    for (suffix, name) in [
        ("raw", "cmu_131_01.live-raw.bvh"),
        ("limited", "cmu_131_01.limited.bvh"),
    ] {
        if let Some(p) = std::fs::read_dir(&rec)?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().ends_with(&format!(".{suffix}.bvh")))
        {
            let dest = o.dir.join(name);
            std::fs::rename(&p, &dest)?;
            outputs.push(dest);
        }
    }
    let _ = std::fs::remove_dir_all(&rec);
    // The same take baked offline with the live settings: the report and the plots.
    let b = bake(
        &m,
        &BakeOptions {
            pipeline: pcfg.clone(),
            out: OutRate::Source,
        },
    )?;
    let report = b.report(&m, BUNDLED_NAME);
    let report_path = o.dir.join("report.json");
    std::fs::write(&report_path, serde_json::to_string_pretty(&report)?)?;
    let joint = m.skeleton.find("LeftWrist").unwrap_or(1);
    let (a, curves) = crate::offline::analysis::analyze_with_curves(&m, &pcfg.keys, joint);
    let speed_svg = o.dir.join("speed-LeftWrist.svg");
    plot::speed_svg(
        &speed_svg,
        &plot::SpeedFigure {
            title: format!("{BUNDLED_NAME} — LeftWrist: keys and walls (live settings)"),
            frame_time: m.frame_time,
            unit: "rad/s",
            raw: &curves.raw,
            filtered: &curves.filtered,
            keys: &a.joints[0].keys,
            walls: &a.joints[0].walls,
        },
    )?;
    let timing_svg = o.dir.join("timing.svg");
    let drawings: Vec<_> = b.drawings.iter().filter(|d| d.part == 0).copied().collect();
    plot::timing_svg(
        &timing_svg,
        &plot::TimingFigure {
            title: format!("{BUNDLED_NAME}: drawings on threes at 24 fps"),
            frame_time: m.frame_time,
            grid_fps: pcfg.grid_fps,
            filtered: &curves.filtered,
            drawings: &drawings,
            range_s: None,
        },
    )?;
    outputs.extend([report_path, speed_svg, timing_svg]);
    if !o.quiet {
        println!(
            "koma demo, the take baked offline with the live settings (report.json): {:.1} drawings/s; at the key poses koma is {:.3} units off, naive stepping {:.3}",
            report.drawings_per_second, report.key_pose_error.mean_position_error, report.naive_key_pose_error.mean_position_error
        );
        println!("wrote:");
        for p in &outputs {
            println!("  {}", p.display());
        }
        let koma = this_koma();
        println!(
            "to send the stream to a VMC receiver (VSeeFace, Warudo, EVMC4U…) on 127.0.0.1:39539 instead, run the daemon in one terminal and the replay in another (Ctrl-C stops each):\n  {koma} run\n  {koma} replay {} --format vmc --to 127.0.0.1:39541",
            rel(&source).display()
        );
    }
    Ok(())
}

/// How to call this binary again: `koma` when that is what PATH finds, else its path (after
/// `cargo run`, `target/release/koma`).
fn this_koma() -> String {
    let me = std::env::current_exe().ok();
    let on_path = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("koma"))
            .find(|p| p.is_file())
    });
    match (&me, on_path) {
        (Some(me), Some(found))
            if std::fs::canonicalize(me).ok() == std::fs::canonicalize(&found).ok() =>
        {
            "koma".into()
        }
        (Some(me), _) => rel(me).display().to_string(),
        (None, _) => "koma".into(),
    }
}

fn rel(p: &Path) -> PathBuf {
    std::env::current_dir()
        .ok()
        .and_then(|d| p.strip_prefix(&d).ok().map(Path::to_path_buf))
        .unwrap_or_else(|| p.to_path_buf())
}
