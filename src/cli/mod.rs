//! The `koma` command line: argument parsing (clap) and the commands' text and JSON output.
//!
//! Owns: turning raw arguments into validated settings, running the library, and printing.
//! Errors surface as `anyhow` here only; `main` prints them with their causes and exits 1.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::json;

use crate::bvh::{self, Motion};
use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::pipeline::{PartsFile, PipelineConfig, TimingEntry};
use crate::core::settings;
use crate::core::signal::{FilterKind, Span, SpeedKind};
use crate::core::timing::Inbetweens;
use crate::offline::analysis::{analyze, analyze_with_curves, Analysis};
use crate::offline::bake::{bake, BakeOptions, OutRate};
use crate::offline::plot::{speed_svg, SpeedFigure};
use crate::offline::plot::{timing_svg, TimingFigure};
use crate::runtime::{cancel_on_signals, init_tracing, runtime};

#[derive(Parser, Debug)]
#[command(
    name = "koma",
    version,
    about = "Motion capture to limited animation: key poses, inbetweens, twos and threes"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Key frames (genga) and wall frames of every joint of a BVH file.
    Keys {
        file: PathBuf,
        #[command(flatten)]
        detect: DetectArgs,
        /// Only these joints (comma-separated names).
        #[arg(long, value_delimiter = ',')]
        joints: Vec<String>,
        /// Print one JSON document instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The paper's Table 1 for any file: key counts over filter windows and lookaheads.
    Sweep {
        file: PathBuf,
        /// Filter windows to try (frames or durations).
        #[arg(long, value_delimiter = ',', default_value = "10,20,30")]
        windows: Vec<Span>,
        /// Lookaheads K to try (frames or durations).
        #[arg(long, value_delimiter = ',', default_value = "5,10")]
        lookaheads: Vec<Span>,
        #[command(flatten)]
        detect: DetectArgs,
        #[arg(long)]
        json: bool,
    },
    /// An SVG figure of one joint: raw and filtered speed, key and wall frames; with
    /// `--view timing`, the baked drawings and a timing-chart strip.
    Plot {
        file: PathBuf,
        /// The joint to plot.
        #[arg(long)]
        joint: String,
        /// Output SVG path.
        #[arg(short, long)]
        output: PathBuf,
        /// `speed` (keys and walls) or `timing` (drawings by kind, timing chart).
        #[arg(long, value_enum, default_value_t = View::Speed)]
        view: View,
        #[command(flatten)]
        timing: TimingArgs,
        #[command(flatten)]
        detect: DetectArgs,
    },
    /// The whole live path on a bundled capture: daemon in-process, replay, results in ./koma-demo/.
    Demo {
        /// Where to leave the results.
        #[arg(long, default_value = "koma-demo")]
        dir: PathBuf,
        /// Replay speed (1 = real time).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
    },
    /// Runs the live daemon: OSC/UDP in (VMC, koma), limited animation out.
    Run {
        /// Configuration file; default: the shipped config/koma.toml.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Prints what arrives on a UDP port: VMC frames per second, bones per frame and bytes per
    /// second for each sender (a VMC monitor).
    Monitor {
        /// Where to listen (a VMC receiver's usual port).
        #[arg(long, default_value = settings::ports::VMC_RECEIVER)]
        bind: SocketAddr,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Checks a daemon configuration and reports every error at once.
    CheckConfig { file: PathBuf },
    /// Sends a BVH file as a paced live stream (koma native format).
    Replay {
        file: PathBuf,
        /// Where to send (the daemon's koma input).
        #[arg(long, default_value = settings::ports::KOMA_INPUT)]
        to: SocketAddr,
        /// `koma` (lossless, any skeleton) or `vmc` (Unity bones and coordinates).
        #[arg(long, default_value = "koma")]
        format: String,
        /// VMC: a bone map file (default: detected from the joint names; see config/bonemaps/).
        #[arg(long)]
        bonemap: Option<PathBuf>,
        /// VMC: bundle size limit in bytes (0 = unbundled).
        #[arg(long, default_value_t = settings::BUNDLE_BYTES)]
        bundle_bytes: usize,
        /// Multiple of real time; 0 = as fast as possible.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Start again at the end until stopped.
        #[arg(long = "loop")]
        looped: bool,
        /// First frame to send.
        #[arg(long, default_value_t = 0)]
        start: usize,
        /// How many frames to send.
        #[arg(long)]
        frames: Option<usize>,
        /// Stream id (default: the file name).
        #[arg(long)]
        stream: Option<String>,
    },
    /// Bakes a capture into limited animation: held drawings on a twos/threes grid, every
    /// key pose exact, inbetweens eased toward the keys.
    Bake {
        file: PathBuf,
        /// Output BVH path.
        #[arg(short, long)]
        output: PathBuf,
        /// Output frame rate: `source` (same rate and frame count, held poses repeated) or a
        /// number (`24`: one frame per grid frame).
        #[arg(long, default_value = "source")]
        out_fps: String,
        /// Write the drawing report (JSON) here.
        #[arg(long)]
        report: Option<PathBuf>,
        #[command(flatten)]
        timing: TimingArgs,
        #[command(flatten)]
        detect: DetectArgs,
    },
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Speed,
    Timing,
}

/// Drawing-grid and spacing options.
#[derive(Args, Debug, Clone)]
pub struct TimingArgs {
    /// Output time base, grid frames per second.
    #[arg(long, default_value_t = settings::GRID_FPS)]
    pub grid_fps: f64,
    /// Exposure: 3 = on threes (8 drawings/s at 24 fps), 2 = on twos (12), 1 = on ones.
    #[arg(long, default_value_t = settings::EXPOSURE, value_parser = parse_exposure)]
    pub on: u32,
    /// `auto` fills the exposure grid; a number places that many inbetweens between keys.
    #[arg(long, default_value = "auto")]
    pub inbetweens: String,
    /// Spacing weight of every key in [0, 1]: 0 = even spacing, 1 = strongly bunched
    /// toward the keys (slow in / slow out).
    #[arg(long, default_value_t = settings::EASE, value_parser = parse_ease)]
    pub ease: f64,
    /// Per-key overrides: a JSON list of {"frame", "weight"} / {"frame", "hold"}.
    #[arg(long)]
    pub timing: Option<PathBuf>,
    /// Per-part animation: a TOML file of `[[part]]` tables (see config/parts.toml).
    #[arg(long)]
    pub parts: Option<PathBuf>,
}

impl TimingArgs {
    pub fn config(&self, keys: KeyParams) -> Result<PipelineConfig> {
        let inbetweens = match self.inbetweens.as_str() {
            "auto" => Inbetweens::Auto,
            n => Inbetweens::Count(n.parse().map_err(|_| {
                anyhow::anyhow!("--inbetweens: expected 'auto' or a number, found '{n}'")
            })?),
        };
        Ok(PipelineConfig {
            keys,
            grid_fps: self.grid_fps,
            on: self.on,
            inbetweens,
            ease: self.ease,
            parts: self.parts.as_deref().map(PartsFile::load).transpose()?,
            timing: self
                .timing
                .as_deref()
                .map(TimingEntry::load)
                .transpose()?
                .unwrap_or_default(),
            output_delay_s: None,
        })
    }
}

/// `--on`: a whole number of grid frames, checked by [`settings::exposure`].
fn parse_exposure(s: &str) -> Result<u32, String> {
    let on: u32 = s.parse().map_err(|e| format!("{e}"))?;
    settings::exposure(on as f64).map_err(|e| e.to_string())
}

/// `--ease`: a weight, checked by [`settings::ease`].
fn parse_ease(s: &str) -> Result<f64, String> {
    let w: f64 = s.parse().map_err(|e| format!("{e}"))?;
    settings::ease(w).map_err(|e| e.to_string())
}

/// Detection options shared by the commands.
#[derive(Args, Debug, Clone)]
pub struct DetectArgs {
    /// Filter window: frames (20) or a duration (200ms). Default: 20 frames (paper rule),
    /// 200ms (koma rule).
    #[arg(long)]
    pub window: Option<Span>,
    /// Lookahead K: frames (10) or a duration (100ms). Default: 10 frames (paper), 150ms (koma).
    #[arg(long)]
    pub lookahead: Option<Span>,
    #[arg(long, value_enum, default_value_t = FilterKind::Centered)]
    pub filter: FilterKind,
    #[arg(long, value_enum, default_value_t = SpeedKind::Rotation)]
    pub speed: SpeedKind,
    #[arg(long, value_enum, default_value_t = Rule::Koma)]
    pub rule: Rule,
    /// Zero tolerance on acceleration (speed units per frame).
    #[arg(long, default_value_t = 0.0)]
    pub eps: f64,
    /// Koma rule: minimum rise of speed within the lookahead (rad/s for rotation speed).
    #[arg(long, default_value_t = settings::MIN_RISE)]
    pub min_rise: f64,
    /// Koma rule: minimum rise as a fraction of the joint's recent peak speed.
    #[arg(long, default_value_t = settings::RISE_FRAC)]
    pub rise_frac: f64,
    /// Koma rule: minimum gap between two keys of one joint (frames or duration).
    #[arg(long, default_value_t = settings::MIN_GAP)]
    pub min_gap: Span,
    /// Koma rule: do not key the frames where a motion settles into a hold.
    #[arg(long)]
    pub no_settle: bool,
}

impl DetectArgs {
    pub fn params(&self) -> Result<KeyParams> {
        if !(self.eps >= 0.0 && self.eps.is_finite()) {
            bail!("--eps must be a finite number ≥ 0, got {}", self.eps);
        }
        if !(self.min_rise >= 0.0 && self.min_rise.is_finite()) {
            bail!(
                "--min-rise must be a finite number ≥ 0, got {}",
                self.min_rise
            );
        }
        settings::rise_frac(self.rise_frac).map_err(|e| anyhow::anyhow!("--rise-frac: {e}"))?;
        Ok(KeyParams {
            rule: self.rule,
            window: self.window,
            lookahead: self.lookahead,
            filter: self.filter,
            speed: self.speed,
            eps: self.eps,
            min_rise: self.min_rise,
            rise_frac: self.rise_frac,
            min_gap: self.min_gap,
            settle: !self.no_settle,
        })
    }
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("koma: {e:#}");
            ExitCode::FAILURE
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Keys {
            file,
            detect,
            joints,
            json,
        } => cmd_keys(&file, &detect.params()?, &joints, json),
        Command::Sweep {
            file,
            windows,
            lookaheads,
            detect,
            json,
        } => cmd_sweep(&file, &detect.params()?, &windows, &lookaheads, json),
        Command::Plot {
            file,
            joint,
            output,
            view,
            timing,
            detect,
        } => match view {
            View::Speed => cmd_plot(&file, &detect.params()?, &joint, &output),
            View::Timing => {
                cmd_plot_timing(&file, &timing.config(detect.params()?)?, &joint, &output)
            }
        },
        Command::Run { config } => cmd_run(config.as_deref()),
        Command::Demo { dir, speed } => crate::tools::demo::run(&crate::tools::demo::DemoOptions {
            dir,
            speed,
            quiet: false,
        }),
        Command::CheckConfig { file } => cmd_check_config(&file),
        Command::Monitor { bind, seconds } => cmd_monitor(bind, seconds),
        Command::Replay {
            file,
            to,
            format,
            bonemap,
            bundle_bytes,
            speed,
            looped,
            start,
            frames,
            stream,
        } => {
            let format = match format.as_str() {
                "koma" => crate::tools::replay::Format::Koma,
                "vmc" => crate::tools::replay::Format::Vmc { bundle_bytes },
                f => bail!("--format: expected 'koma' or 'vmc', found '{f}'"),
            };
            let bonemap = match bonemap {
                Some(p) => {
                    let text = std::fs::read_to_string(&p)
                        .with_context(|| format!("reading {}", p.display()))?;
                    Some(crate::bvh::retarget::BoneMap::parse(
                        &text,
                        &p.display().to_string(),
                    )?)
                }
                None => None,
            };
            cmd_replay(
                &file, to, format, bonemap, speed, looped, start, frames, stream,
            )
        }
        Command::Bake {
            file,
            output,
            out_fps,
            report,
            timing,
            detect,
        } => cmd_bake(
            &file,
            &output,
            &out_fps,
            report.as_deref(),
            &timing.config(detect.params()?)?,
        ),
    }
}

/// Reads a BVH file, printing its warnings to stderr.
pub fn load(file: &Path) -> Result<Motion> {
    let m = bvh::read_file(file)?;
    for w in &m.warnings {
        eprintln!("warning: {w}");
    }
    Ok(m)
}

fn joint_indices(m: &Motion, names: &[String]) -> Result<Option<Vec<usize>>> {
    if names.is_empty() {
        return Ok(None);
    }
    let mut out = Vec::new();
    for n in names {
        match m.skeleton.find(n) {
            Some(i) if m.skeleton.joints[i].has_rotation() => out.push(i),
            Some(_) => bail!("joint '{n}' has no rotation channels"),
            None => {
                let all: Vec<&str> = m.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
                bail!("no joint named '{n}'; the joints are: {}", all.join(", "));
            }
        }
    }
    Ok(Some(out))
}

fn params_json(p: &KeyParams, a: &Analysis) -> serde_json::Value {
    let r = &a.resolved;
    let mut v = json!({
        "window": r.window_frames,
        "lookahead": r.detect.lookahead,
        "filter": p.filter,
        "speed": p.speed,
        "rule": p.rule,
        "eps": p.eps,
        "window_spec": p.window_or_default().to_string(),
        "lookahead_spec": p.lookahead_or_default().to_string(),
        "delay_compensation": r.delay_comp_frames,
    });
    if p.rule == Rule::Koma {
        v["min_rise"] = json!(p.min_rise);
        v["rise_frac"] = json!(p.rise_frac);
        v["min_gap"] = json!(r.detect.min_gap);
        v["min_gap_spec"] = json!(p.min_gap.to_string());
        v["settle"] = json!(p.settle);
    }
    v
}

/// The `koma keys --json` document.
pub fn keys_json(file: &Path, p: &KeyParams, a: &Analysis) -> serde_json::Value {
    json!({
        "file": file.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
        "frames": a.frames,
        "frame_time": a.frame_time,
        "params": params_json(p, a),
        "joints": a.joints,
        "total_keys": a.total_keys(),
        "union_keys": a.union_keys(),
    })
}

fn cmd_keys(file: &Path, p: &KeyParams, joints: &[String], as_json: bool) -> Result<()> {
    let m = load(file)?;
    let sel = joint_indices(&m, joints)?;
    let a = analyze(&m, p, sel.as_deref());
    if as_json {
        println!("{}", serde_json::to_string(&keys_json(file, p, &a))?);
        return Ok(());
    }
    let secs = a.frames as f64 * a.frame_time;
    println!(
        "{}: {} frames at {:.1} fps ({:.2} s); rule {:?}, {:?} speed, {:?} window {} frames, lookahead {} frames",
        file.display(),
        a.frames,
        1.0 / a.frame_time,
        secs,
        p.rule,
        p.speed,
        p.filter,
        a.resolved.window_frames,
        a.resolved.detect.lookahead
    );
    println!(
        "{:<24} {:>6} {:>6} {:>8}  key frames",
        "joint", "keys", "walls", "keys/s"
    );
    for j in &a.joints {
        let list: Vec<String> = j.keys.iter().map(|k| k.to_string()).collect();
        let mut shown = list.iter().take(12).cloned().collect::<Vec<_>>().join(" ");
        if list.len() > 12 {
            shown.push_str(" …");
        }
        println!(
            "{:<24} {:>6} {:>6} {:>8.2}  {}",
            j.name,
            j.keys.len(),
            j.walls.len(),
            j.keys.len() as f64 / secs.max(1e-9),
            shown
        );
    }
    println!(
        "total: {} keys, {} walls, {} distinct key frames, {:.2} keys per joint per second",
        a.total_keys(),
        a.total_walls(),
        a.union_keys().len(),
        a.total_keys() as f64 / (a.joints.len().max(1) as f64 * secs.max(1e-9))
    );
    Ok(())
}

fn cmd_sweep(
    file: &Path,
    base: &KeyParams,
    windows: &[Span],
    lookaheads: &[Span],
    as_json: bool,
) -> Result<()> {
    let m = load(file)?;
    let mut rows = Vec::new();
    for &w in windows {
        for &k in lookaheads {
            let p = KeyParams {
                window: Some(w),
                lookahead: Some(k),
                ..base.clone()
            };
            let a = analyze(&m, &p, None);
            rows.push(json!({
                "window": a.resolved.window_frames,
                "lookahead": a.resolved.detect.lookahead,
                "window_spec": w.to_string(),
                "lookahead_spec": k.to_string(),
                "total_keys": a.total_keys(),
                "distinct_key_frames": a.union_keys().len(),
            }));
        }
    }
    if as_json {
        let doc = json!({
            "file": file.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
            "frames": m.frames(),
            "frame_time": m.frame_time,
            "rule": base.rule,
            "rows": rows,
        });
        println!("{}", serde_json::to_string(&doc)?);
        return Ok(());
    }
    println!(
        "{}: {} frames at {:.1} fps, rule {:?}",
        file.display(),
        m.frames(),
        m.fps(),
        base.rule
    );
    println!(
        "{:>7} {:>10} {:>11} {:>20}",
        "window", "lookahead", "total keys", "distinct key frames"
    );
    for r in &rows {
        println!(
            "{:>7} {:>10} {:>11} {:>20}",
            r["window"].as_u64().unwrap_or(0),
            r["lookahead"].as_u64().unwrap_or(0),
            r["total_keys"].as_u64().unwrap_or(0),
            r["distinct_key_frames"].as_u64().unwrap_or(0)
        );
    }
    Ok(())
}

fn cmd_plot(file: &Path, p: &KeyParams, joint: &str, out: &Path) -> Result<()> {
    let m = load(file)?;
    let j = joint_indices(&m, &[joint.to_string()])?.unwrap()[0];
    let (a, curves) = analyze_with_curves(&m, p, j);
    let jk = &a.joints[0];
    let unit = match p.speed {
        SpeedKind::Rotation => "rad/s",
        SpeedKind::Position => "units/s",
        SpeedKind::Combined => "mixed",
    };
    let title = format!(
        "{} — {}: {:?} rule, window {} frames, K = {}",
        file.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default(),
        jk.name,
        p.rule,
        a.resolved.window_frames,
        a.resolved.detect.lookahead
    );
    speed_svg(
        out,
        &SpeedFigure {
            title,
            frame_time: m.frame_time,
            unit,
            raw: &curves.raw,
            filtered: &curves.filtered,
            keys: &jk.keys,
            walls: &jk.walls,
        },
    )
    .with_context(|| format!("writing {}", out.display()))?;
    eprintln!(
        "wrote {} ({} keys, {} walls)",
        out.display(),
        jk.keys.len(),
        jk.walls.len()
    );
    Ok(())
}

fn cmd_bake(
    file: &Path,
    output: &Path,
    out_fps: &str,
    report: Option<&Path>,
    cfg: &PipelineConfig,
) -> Result<()> {
    let m = load(file)?;
    let out = match out_fps {
        "source" => OutRate::Source,
        "grid" => OutRate::Fps(cfg.grid_fps),
        v => match v.parse::<f64>() {
            Ok(f) if f > 0.0 && f.is_finite() => OutRate::Fps(f),
            _ => bail!("--out-fps: expected 'source', 'grid' or a positive number, found '{v}'"),
        },
    };
    let b = bake(
        &m,
        &BakeOptions {
            pipeline: cfg.clone(),
            out,
        },
    )?;
    bvh::write_file(output, &b.motion, bvh::WriteOptions { decimals: Some(6) })?;
    let name = file
        .file_name()
        .map(|f| f.to_string_lossy().to_string())
        .unwrap_or_default();
    let r = b.report(&m, &name);
    println!(
        "{}: {:.2} s → {} drawings, {:.2} drawings/s (grid {} fps)",
        file.display(),
        r.source_seconds,
        b.drawings.len(),
        r.drawings_per_second,
        r.grid_fps
    );
    for p in &r.parts {
        let hist: Vec<String> = p
            .hold_histogram
            .iter()
            .map(|(h, n)| format!("{h}:{n}"))
            .collect();
        println!(
            "  part {:<8} on {}  {:>4} drawings ({} keys)  {:.2}/s  holds {}",
            p.part,
            p.on,
            p.drawings,
            p.keys,
            p.drawings_per_second,
            hist.join(" ")
        );
    }
    let (k, n) = (&r.key_pose_error, &r.naive_key_pose_error);
    println!(
        "  key poses ({} keys), best drawing within ±1 grid frame: koma {:.3} units / {:.2}°, naive stepping {:.3} units / {:.2}° (body extent {:.1})",
        k.keys, k.mean_position_error, k.mean_rotation_error_deg, n.mean_position_error, n.mean_rotation_error_deg, k.body_extent
    );
    if let Some(rp) = report {
        std::fs::write(rp, serde_json::to_string_pretty(&r)?)
            .with_context(|| format!("writing {}", rp.display()))?;
        println!("wrote {}", rp.display());
    }
    println!(
        "wrote {} ({} frames at {:.3} s)",
        output.display(),
        b.motion.frames(),
        b.motion.frame_time
    );
    Ok(())
}

fn cmd_plot_timing(file: &Path, cfg: &PipelineConfig, joint: &str, out: &Path) -> Result<()> {
    let m = load(file)?;
    let j = joint_indices(&m, &[joint.to_string()])?.unwrap()[0];
    let (_, curves) = analyze_with_curves(&m, &cfg.keys, j);
    let b = bake(
        &m,
        &BakeOptions {
            pipeline: cfg.clone(),
            out: OutRate::Source,
        },
    )?;
    let part = b.parts.of_joint[j];
    let drawings: Vec<_> = b
        .drawings
        .iter()
        .filter(|d| d.part == part)
        .copied()
        .collect();
    let title = format!(
        "{} — {} (part {}): drawings on {}s at {} fps",
        file.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default(),
        m.skeleton.joints[j].name,
        b.parts.names[part],
        b.parts.on[part],
        cfg.grid_fps
    );
    timing_svg(
        out,
        &TimingFigure {
            title,
            frame_time: m.frame_time,
            grid_fps: cfg.grid_fps,
            filtered: &curves.filtered,
            drawings: &drawings,
        },
    )
    .with_context(|| format!("writing {}", out.display()))?;
    eprintln!("wrote {} ({} drawings)", out.display(), drawings.len());
    Ok(())
}

fn load_config(path: Option<&Path>) -> Result<crate::daemon::config::Config> {
    match path {
        None => Ok(crate::daemon::config::Config::default_config()),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            crate::daemon::config::Config::from_toml(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
        }
    }
}

fn cmd_check_config(file: &Path) -> Result<()> {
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
    Ok(())
}

fn cmd_run(config: Option<&Path>) -> Result<()> {
    init_tracing();
    let cfg = load_config(config)?;
    let rt = runtime()?;
    rt.block_on(async move {
        let sockets = crate::daemon::bind(&cfg)?;
        for (i, s) in sockets.inputs.iter().enumerate() {
            tracing::info!(input = i, kind = ?cfg.inputs[i].kind, bind = %s.local_addr()?, "listening");
        }
        for o in &cfg.outputs {
            tracing::info!(output = ?o, "output");
        }
        let token = tokio_util::sync::CancellationToken::new();
        cancel_on_signals(token.clone());
        let counters = crate::daemon::run(cfg, sockets, token).await?;
        let summary: Vec<String> = counters.snapshot().into_iter().filter(|(_, v)| *v > 0).map(|(k, v)| format!("{k}={v}")).collect();
        eprintln!("koma: stopped; {}", summary.join(" "));
        if let (Some(p50), Some(p99)) = (counters.latency_quantile_us(0.5), counters.latency_quantile_us(0.99)) {
            eprintln!("koma: added latency beyond the delay: p50 < {p50} µs, p99 < {p99} µs");
        }
        if let (Some(p50), Some(p99)) = (counters.jitter_quantile_us(0.5), counters.jitter_quantile_us(0.99)) {
            eprintln!("koma: send time against the ideal grid (± error): p50 < {p50} µs, p99 < {p99} µs");
        }
        Ok(())
    })
}

#[allow(clippy::too_many_arguments)]
fn cmd_replay(
    file: &Path,
    to: SocketAddr,
    format: crate::tools::replay::Format,
    bonemap: Option<crate::bvh::retarget::BoneMap>,
    speed: f64,
    looped: bool,
    start: usize,
    frames: Option<usize>,
    stream: Option<String>,
) -> Result<()> {
    let m = load(file)?;
    let stream = stream.unwrap_or_else(|| {
        file.file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_else(|| "replay".into())
    });
    let opts = crate::tools::replay::ReplayOptions {
        format,
        target: to,
        stream,
        speed,
        looped,
        start,
        frames,
        end: true,
    };
    let rt = runtime()?;
    let sent = rt.block_on(async {
        let token = tokio_util::sync::CancellationToken::new();
        cancel_on_signals(token.clone());
        crate::tools::replay::replay_with(&m, &opts, bonemap.as_ref(), token, |p| {
            use std::io::Write;
            let total = if p.total == usize::MAX {
                "∞".to_string()
            } else {
                p.total.to_string()
            };
            eprint!(
                "\r{} → {}: {}/{} frames, {:.1} s   ",
                opts.stream,
                opts.target,
                p.sent,
                total,
                p.elapsed.as_secs_f64()
            );
            let _ = std::io::stderr().flush();
        })
        .await
    })?;
    eprintln!();
    println!("sent {sent} frames");
    Ok(())
}

fn cmd_monitor(bind: SocketAddr, seconds: Option<f64>) -> Result<()> {
    crate::tools::monitor::run(bind, seconds, &mut std::io::stdout())
}
