//! The `koma` command line: argument parsing (clap) and dispatch to one file per command
//! group. Thin: each command reads its input, calls the library and prints.
//!
//! - [`args`]: the option groups shared by commands (timing, detection), checked through
//!   [`settings`];
//! - `analyze`: `keys`, `sweep`, `plot` (speed view);
//! - `bake`: `bake`, `plot --view timing`;
//! - `batch`: `bake INPUT… -o OUTDIR` (a library of takes);
//! - `live`: `run`, `check-config`, `replay`, `monitor`, `status`, `control`.
//!
//! Errors surface as `anyhow` here only; `main` prints them with their causes and exits 1.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use crate::bvh::{self, Motion};
use crate::core::settings;
use crate::core::signal::Span;
use crate::files;

mod analyze;
pub mod args;
mod bake;
mod batch;
mod live;

use crate::offline::gltf::Container;
use crate::offline::score::ExtremeReading;
pub use analyze::keys_json;
use args::{DetectArgs, GltfArgs, TimingArgs, View};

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
    #[command(display_order = 8)]
    Keys {
        /// The BVH file.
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
    #[command(display_order = 10)]
    Sweep {
        /// The BVH file.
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
    #[command(display_order = 9)]
    Plot {
        /// The BVH file.
        file: PathBuf,
        /// The joint to plot.
        #[arg(long)]
        joint: String,
        /// Output SVG path; default beside the input: `take.LeftWrist.svg`
        /// (`take.LeftWrist.timing.svg` for `--view timing`).
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// `speed` (keys and walls) or `timing` (drawings by kind, timing chart).
        #[arg(long, value_enum, default_value_t = View::Speed)]
        view: View,
        /// Timing view: from this source time, seconds (default the start).
        #[arg(long)]
        from: Option<f64>,
        /// Timing view: to this source time, seconds (default the end).
        #[arg(long)]
        to: Option<f64>,
        #[command(flatten)]
        timing: TimingArgs,
        #[command(flatten)]
        detect: DetectArgs,
    },
    /// The whole live path on a bundled capture: daemon in-process, replay, results in ./koma-demo/.
    #[command(display_order = 3)]
    Demo {
        /// Where to leave the results.
        #[arg(long, default_value = "koma-demo")]
        dir: PathBuf,
        /// Replay speed (1 = real time).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Play the take in a loop, the previs page up, until Ctrl-C; then leave the results
        /// (the recordings hold every loop).
        #[arg(long)]
        keep: bool,
    },
    /// Runs the live daemon: OSC/UDP in (VMC, koma), limited animation out.
    #[command(display_order = 4)]
    Run {
        /// Configuration file; default: the shipped config/koma.toml.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Asks a running daemon for its counters (`/koma/status` on its control port) and
    /// prints them, one per line (or as one JSON object).
    #[command(display_order = 8)]
    Status {
        /// The daemon's control port (`[control] bind`).
        #[arg(long, default_value = settings::ports::CONTROL)]
        control: String,
        /// Print one JSON object instead of lines.
        #[arg(long)]
        json: bool,
    },
    /// Sends one live-control message to a running daemon and says whether it was applied:
    /// `koma control /koma/set/exposure 2`, `koma control /koma/set/ease cam1 0.25`
    /// (numbers go as numbers, anything else as text; docs/live.md lists the messages).
    #[command(display_order = 9)]
    Control {
        /// The message's address, `/koma/set/...`.
        address: String,
        /// Its arguments, in order (a stream name first where it takes one).
        #[arg(allow_negative_numbers = true)]
        args: Vec<String>,
        /// The daemon's control port (`[control] bind`).
        #[arg(long, default_value = settings::ports::CONTROL)]
        control: String,
    },
    /// Prints what arrives on a UDP port: VMC frames per second, bones per frame and bytes per
    /// second for each sender (a VMC monitor).
    #[command(display_order = 7)]
    Monitor {
        /// Where to listen (a VMC receiver's usual port).
        #[arg(long, default_value = settings::ports::VMC_RECEIVER)]
        bind: SocketAddr,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Checks a daemon configuration and reports every error at once.
    #[command(display_order = 5)]
    CheckConfig {
        /// The configuration (TOML), like the shipped config/koma.toml.
        file: PathBuf,
    },
    /// Sends a BVH file as a paced live stream (koma's own messages or VMC).
    #[command(display_order = 6)]
    Replay(ReplayArgs),
    /// Rates a limited animation against its source and against naive stepping: the error
    /// at the body's stops (both views, 50–200 ms scales), drawings/s and mean error.
    #[command(display_order = 2)]
    Score {
        /// The source capture.
        source: PathBuf,
        /// The limited animation of it (same hierarchy and frame count).
        limited: PathBuf,
        /// Naive stepping's exposure (grid frames per drawing).
        #[arg(long, default_value_t = settings::EXPOSURE, value_parser = args::parse_exposure, allow_negative_numbers = true)]
        on: u32,
        /// Grid frames per second (one film frame is the window a stop may be shown in).
        #[arg(long, default_value_t = settings::GRID_FPS, value_parser = args::parse_grid_fps, allow_negative_numbers = true)]
        grid_fps: f64,
        /// Score each part of this parts file (as `bake --parts`); default the whole body.
        #[arg(long)]
        parts: Option<PathBuf>,
        /// How the extremes view finds the source's extremes: `pose-turns` (its definition)
        /// or another reading, to check keys are not tuned to one.
        #[arg(long, value_enum, default_value_t = ExtremeReading::PoseTurns)]
        extremes_reading: ExtremeReading,
        /// Print one JSON document instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Bakes a capture into limited animation: held drawings on a twos/threes grid, every
    /// key pose exact, inbetweens eased toward the keys. Several inputs, a folder, a pattern
    /// or an output folder (existing, or ending in `/`) make a batch (docs/offline.md: "A whole library").
    #[command(display_order = 1)]
    Bake {
        /// A BVH file; for a batch, files, folders (every `*.bvh` under them) or patterns.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Output path; default beside the input: `take.limited.bvh`. A `.glb` or `.gltf`
        /// path writes glTF 2.0 instead of BVH (a batch: the output folder, required).
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Output frame rate: `source` (same rate and frame count, held poses repeated) or a
        /// number (`24`: one frame per grid frame).
        #[arg(long, default_value = "source")]
        out_fps: String,
        /// Write the drawing report (JSON) here; in a batch, with no path: each take's
        /// beside its output.
        #[arg(long, value_parser = args::parse_report)]
        report: Option<Option<PathBuf>>,
        #[command(flatten)]
        batch: batch::BatchArgs,
        /// Print a JSON summary (the report without its drawing list, and the output path)
        /// instead of the text.
        #[arg(long)]
        json: bool,
        /// Bake as the live daemon does: the causal filter (unless --filter butter) and the
        /// output delay D (default the daemon's, 125ms; a take whose rate needs more runs at
        /// its rate's floor, as a live stream does), so the result is what `koma run` records.
        #[arg(long, num_args = 0..=1, value_name = "D", value_parser = args::parse_live)]
        live: Option<Option<Span>>,
        /// Also write a self-contained previs page here (one HTML file, no network): the
        /// source and the limited animation side by side with the speed, keys, walls and
        /// timing chart, to scrub through in a browser.
        #[arg(long, value_name = "PAGE.html")]
        html: Option<PathBuf>,
        #[command(flatten)]
        gltf: GltfArgs,
        #[command(flatten)]
        timing: TimingArgs,
        #[command(flatten)]
        detect: DetectArgs,
    },
}

/// `koma replay --format`.
#[derive(clap::ValueEnum, serde::Serialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ReplayFormat {
    /// koma's own messages: lossless, any skeleton.
    Koma,
    /// VMC: Unity's HumanBodyBones and coordinates.
    Vmc,
}

/// `koma replay`'s options.
#[derive(Args, Debug, Clone)]
pub struct ReplayArgs {
    /// The BVH file to send.
    pub file: PathBuf,
    /// Where to send, `host:port` (`localhost:39541` works): default the daemon's input for
    /// the format — koma 127.0.0.1:39543, vmc 127.0.0.1:39541.
    #[arg(long)]
    pub to: Option<String>,
    /// What to send.
    #[arg(long, value_enum, default_value_t = ReplayFormat::Koma)]
    pub format: ReplayFormat,
    /// VMC: a bone map, a shipped one by name (cmu, cmu-3dsmax, biovision, humanik, bandai,
    /// mixamo) or a file like config/bonemaps/*.toml (default: detected from the joint names).
    #[arg(long)]
    pub bonemap: Option<PathBuf>,
    /// VMC: bundle size limit in bytes (0 = unbundled).
    #[arg(long, default_value_t = settings::BUNDLE_BYTES)]
    pub bundle_bytes: usize,
    /// Multiple of real time; 0 = as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Start again at the end until stopped.
    #[arg(long = "loop")]
    pub looped: bool,
    /// First frame to send.
    #[arg(long, default_value_t = 0)]
    pub start: usize,
    /// How many frames to send.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Stream id (default: the file name).
    #[arg(long)]
    pub stream: Option<String>,
    /// Send as this many performers at once, each from its own socket (its own sender
    /// address), their phases spread over a frame: a load test of a stage or a koma box.
    /// koma streams are named `<stream>-1` … `<stream>-N`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub performers: u32,
    /// Print a JSON summary on stdout at the end instead of the text line.
    #[arg(long)]
    pub json: bool,
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Run { .. }) {
        quiet_on_closed_pipe();
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("koma: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `koma keys F | head -1`: a reader that goes away ends the command as it ends `cat` — by
/// SIGPIPE, silently — rather than by a panic in `println!` (Rust ignores SIGPIPE by default).
/// Not for `koma run`: the daemon must outlive a closed log pipe.
fn quiet_on_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of one signal, before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Keys {
            file,
            detect,
            joints,
            json,
        } => analyze::cmd_keys(&file, &detect.params()?, &joints, json),
        Command::Sweep {
            file,
            windows,
            lookaheads,
            detect,
            json,
        } => {
            // What sweep varies it takes as lists; a single value would be ignored.
            if detect.window.is_some() || detect.lookahead.is_some() {
                anyhow::bail!(
                    "sweep varies the window and lookahead: give them as --windows 10,20 and --lookaheads 5,10, not --window/--lookahead"
                );
            }
            for (name, list) in [("--windows", &windows), ("--lookaheads", &lookaheads)] {
                for &s in list.iter() {
                    settings::length(s).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
                }
            }
            analyze::cmd_sweep(&file, &detect.params()?, &windows, &lookaheads, json)
        }
        Command::Plot {
            file,
            joint,
            output,
            view,
            from,
            to,
            timing,
            detect,
        } => {
            let range_s = match (from, to) {
                (None, None) => None,
                _ if view == View::Speed => {
                    anyhow::bail!("--from/--to are for --view timing")
                }
                (a, b) => Some((a.unwrap_or(0.0), b.unwrap_or(f64::INFINITY))),
            };
            let suffix = match view {
                View::Speed => format!("{}.svg", joint.trim()),
                View::Timing => format!("{}.timing.svg", joint.trim()),
            };
            let output = output.unwrap_or_else(|| beside(&file, &suffix));
            refuse_overwriting(
                &output,
                &[
                    Some(&file),
                    timing.timing.as_deref(),
                    timing.parts.as_deref(),
                ],
            )?;
            match view {
                View::Speed => analyze::cmd_plot(&file, &detect.params()?, &joint, &output),
                View::Timing => bake::cmd_plot_timing(
                    &file,
                    &timing.config(detect.params()?)?,
                    &joint,
                    &output,
                    range_s,
                ),
            }
        }
        Command::Run { config } => live::cmd_run(config.as_deref()),
        Command::Demo { dir, speed, keep } => {
            crate::peers::demo::run(&crate::peers::demo::DemoOptions {
                dir,
                speed,
                keep,
                quiet: false,
            })
        }
        Command::CheckConfig { file } => live::cmd_check_config(&file),
        Command::Monitor { bind, seconds } => live::cmd_monitor(bind, seconds),
        Command::Status { control, json } => live::cmd_status(&control, json),
        Command::Control {
            address,
            args,
            control,
        } => live::cmd_control(&control, &address, &args),
        Command::Replay(args) => live::cmd_replay(&args),
        Command::Score {
            source,
            limited,
            on,
            grid_fps,
            parts,
            extremes_reading,
            json,
        } => bake::cmd_score(
            &source,
            &limited,
            on,
            grid_fps,
            parts.as_deref(),
            extremes_reading,
            json,
        ),
        Command::Bake {
            inputs,
            output,
            out_fps,
            report,
            json,
            live,
            html,
            batch: b,
            gltf,
            timing,
            detect,
        } => {
            let mut cfg = timing.config(detect.params()?)?;
            if let Some(d) = live {
                let d = d.unwrap_or(Span::Millis(settings::OUTPUT_DELAY_MS));
                let Span::Millis(ms) = d else {
                    anyhow::bail!("--live: the delay is a duration (750ms, 0.75s), found {d}");
                };
                if cfg.keys.filter != crate::core::signal::FilterKind::Butter {
                    cfg.keys.filter = crate::core::signal::FilterKind::Causal;
                }
                cfg.output_delay_s = Some(ms / 1000.0);
                // The live stop finder's scales and lookahead are what fits D at the take's
                // rate (the core derives them, as for the daemon's streams).
                cfg.stop_lookahead_s = crate::core::stops::REACH_S;
            }
            if batch::is_batch(&inputs, output.as_deref()) {
                if html.is_some() {
                    anyhow::bail!("--html: one take at a time (a batch writes no pages)");
                }
                if let Some(g) = &gltf.gltf {
                    anyhow::bail!(
                        "--gltf {}: one take at a time (a batch writes glTF with --format gltf or both)",
                        g.display()
                    );
                }
                return batch::cmd_batch(
                    &inputs,
                    &batch::BatchOutputs {
                        out_dir: output.as_deref(),
                        out_fps: &out_fps,
                        gltf: gltf.options(),
                    },
                    report,
                    json,
                    &cfg,
                    &b,
                );
            }
            let report = batch::single_report(report, &b)?;
            let file = &inputs[0];
            let output = output.unwrap_or_else(|| beside(file, "limited.bvh"));
            // `-o OUT.glb` (or `.gltf`) is the glTF alone; `--gltf` is one beside the BVH.
            let (bvh_out, gltf_out) = if Container::of_path(&output).is_some() {
                if let Some(g) = &gltf.gltf {
                    anyhow::bail!(
                        "-o {} is a glTF already; --gltf {} is for a glTF beside a BVH output",
                        output.display(),
                        g.display()
                    );
                }
                (None, Some(output))
            } else {
                (Some(output), gltf.gltf.clone())
            };
            if gltf_out.is_none() && gltf.any_option() {
                anyhow::bail!(
                    "--gltf-scale and --gltf-source shape a glTF output: add --gltf OUT.glb or -o OUT.glb"
                );
            }
            let inputs = [
                Some(file.as_path()),
                timing.timing.as_deref(),
                timing.parts.as_deref(),
            ];
            for o in bvh_out.iter().chain(&gltf_out) {
                refuse_overwriting(o, &inputs)?;
            }
            let flags = [
                ("-o", bvh_out.as_deref()),
                (
                    if bvh_out.is_some() { "--gltf" } else { "-o" },
                    gltf_out.as_deref(),
                ),
                ("--report", report.as_deref()),
                ("--html", html.as_deref()),
            ];
            for (flag, path) in flags {
                if let Some(p) = path {
                    check_writable_place(flag, p)?;
                }
            }
            refuse_colliding(&[
                ("-o", bvh_out.as_deref()),
                (
                    if bvh_out.is_some() { "--gltf" } else { "-o" },
                    gltf_out.as_deref(),
                ),
                ("--report", report.as_deref()),
                ("--html", html.as_deref()),
            ])?;
            if let Some(r) = &report {
                refuse_overwriting(r, &inputs)?;
            }
            if let Some(h) = &html {
                refuse_overwriting(h, &inputs)?;
            }
            bake::cmd_bake(
                file,
                &bake::BakeOutputs {
                    bvh: bvh_out.as_deref(),
                    gltf: gltf_out.as_deref(),
                    gltf_options: gltf.options(),
                },
                &out_fps,
                report.as_deref(),
                html.as_deref(),
                json,
                &cfg,
            )
        }
    }
}

/// The default output of a command: `take.bvh` → `take.<suffix>` in the same folder.
fn beside(input: &Path, suffix: &str) -> PathBuf {
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "koma".into());
    input.with_file_name(format!("{stem}.{suffix}"))
}

/// Says, before anything is baked, what is wrong with an output path a person would read
/// otherwise as a missing input: a folder that does not exist (`-o nodir/x.bvh` was "No such
/// file or directory"), and `-o NAME` with no extension for a file that is not there yet (it
/// wrote a BVH named `NAME`: a folder is written `NAME/`).
fn check_writable_place(flag: &str, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            anyhow::bail!(
                "{flag} {}: cannot write there, the folder {} does not exist",
                path.display(),
                dir.display()
            );
        }
    }
    if flag == "-o" && path.extension().is_none() && std::fs::symlink_metadata(path).is_err() {
        anyhow::bail!(
            "-o {0}: name the file with its extension (-o {0}.bvh, or .glb / .gltf), or write \
             a folder as {0}/ (a batch into it)",
            path.display()
        );
    }
    Ok(())
}

/// Refuses to write `output` when it is one of `inputs` (the same file by any path), so
/// `koma bake take.bvh -o take.bvh` cannot destroy the capture.
pub(crate) fn refuse_overwriting(output: &Path, inputs: &[Option<&Path>]) -> Result<()> {
    for input in inputs.iter().flatten() {
        if same_file(output, input) {
            anyhow::bail!(
                "refusing to write {} over the input {}; choose another output",
                output.display(),
                input.display()
            );
        }
    }
    Ok(())
}

/// Refuses two of one command's outputs on one file (by any spelling, existing or not): the
/// second would overwrite the first. A character device (`/dev/null`) may take several.
fn refuse_colliding(outputs: &[(&str, Option<&Path>)]) -> Result<()> {
    let named: Vec<(&str, &Path)> = outputs
        .iter()
        .filter_map(|&(flag, p)| Some((flag, p?)))
        .collect();
    for (i, &(fa, a)) in named.iter().enumerate() {
        for &(fb, b) in &named[i + 1..] {
            let same = same_file(a, b)
                || matches!((files::resolved(a), files::resolved(b)), (Some(x), Some(y)) if x == y);
            if same && !files::is_char_device(a) {
                anyhow::bail!(
                    "{fa} {} and {fb} {} are the same file: give each output its own path",
                    a.display(),
                    b.display()
                );
            }
        }
    }
    Ok(())
}

fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    matches!(
        (std::fs::canonicalize(a), std::fs::canonicalize(b)),
        (Ok(x), Ok(y)) if x == y
    )
}

/// Warns when the filter window is longer than the file: the filtered speed is then nearly
/// flat, and few or no keys are found.
pub(crate) fn warn_long_window(m: &Motion, p: &crate::core::keys::KeyParams) {
    let w = p.resolve(m.frame_time).window_frames;
    if w > m.frames() {
        eprintln!(
            "warning: the filter window ({w} frames, --window {}) is longer than the file ({} frames): expect few or no keys",
            p.window_or_default(),
            m.frames()
        );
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
