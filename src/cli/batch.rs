//! `koma bake INPUT… -o OUTDIR`: the batch form of `koma bake` — the rule that tells it from
//! the single-file form, its options, the progress bar and the summary.
//!
//! The driver is [`crate::offline::batch`]; this file only draws (a
//! [`ProgressOut`](crate::runtime::ProgressOut): indicatif on a terminal, an occasional plain
//! line otherwise) and prints.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::bake::out_rate;
use crate::core::pipeline::PipelineConfig;
use crate::offline::bake::BakeOptions;
use crate::offline::batch::{self, BatchOptions, Format, Status, Summary, TakeRow};
use crate::offline::gltf::GltfOptions;
use crate::runtime::{ProgressOut, StopSignals};

/// `koma bake`'s batch options.
#[derive(Args, Debug, Clone)]
pub struct BatchArgs {
    /// Batch: worker threads (default: one per core).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Batch: leave every take whose output (and report, with `--report`) is already there,
    /// to resume an interrupted batch.
    #[arg(long)]
    pub skip_existing: bool,
    /// Batch: what each take is written as — `bvh` (`take.limited.bvh`), `gltf`
    /// (`take.limited.glb`, glTF 2.0 for game engines) or `both`.
    #[arg(long, value_enum, default_value_t = Format::Bvh)]
    pub format: Format,
}

/// Whether `koma bake` was asked for a batch: several inputs, a folder or a pattern as the
/// input, or an output that is a folder (an existing one, or a path ending in `/`).
/// Otherwise it is the single-file form, `koma bake FILE -o OUT.bvh`.
pub(super) fn is_batch(inputs: &[PathBuf], output: Option<&Path>) -> bool {
    let one = &inputs[0];
    inputs.len() > 1
        || one.is_dir()
        || (!one.exists() && one.to_string_lossy().contains(['*', '?', '[']))
        || output.is_some_and(|o| {
            o.to_string_lossy().ends_with(std::path::MAIN_SEPARATOR)
                || o.to_string_lossy().ends_with('/')
                || o.is_dir()
        })
}

/// The single-file form's `--report`: a path is needed, and the batch options mean nothing.
pub(super) fn single_report(
    report: Option<Option<PathBuf>>,
    args: &BatchArgs,
) -> Result<Option<PathBuf>> {
    if args.jobs.is_some() || args.skip_existing || args.format != Format::Bvh {
        bail!(
            "--jobs, --skip-existing and --format are for a batch (several inputs, a folder, or -o DIR/); \
             one take is written as glTF with -o OUT.glb or --gltf OUT.glb"
        );
    }
    report
        .map(|r| r.context("--report: expected a path (a batch writes one per take)"))
        .transpose()
}

/// The batch's progress ([`ProgressOut`]): a bar over the input bytes on a terminal, else a
/// line every few seconds and one at the end; a failed take is told at once either way.
struct Progress {
    start: Instant,
    total: usize,
    state: Mutex<Seen>,
}

struct Seen {
    shown: ProgressOut,
    done: usize,
    frames: usize,
    bytes: u64,
}

impl Progress {
    fn new(total: usize, total_bytes: u64) -> Progress {
        let shown = ProgressOut::with_bar(|| {
            let b = ProgressBar::with_draw_target(Some(total_bytes), ProgressDrawTarget::stderr());
            b.set_style(
                ProgressStyle::with_template(
                    "{bar:30.cyan/blue} {msg} [{elapsed_precise}, eta {eta}]",
                )
                .expect("a valid template")
                .progress_chars("=> "),
            );
            b.set_message(format!("0/{total} takes"));
            b.enable_steady_tick(Duration::from_millis(250));
            b
        });
        Progress {
            start: Instant::now(),
            total,
            state: Mutex::new(Seen {
                shown,
                done: 0,
                frames: 0,
                bytes: 0,
            }),
        }
    }

    fn done(&self, row: &TakeRow) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.done += 1;
        s.bytes += row.bytes;
        if row.status == Status::Baked {
            s.frames += row.frames.unwrap_or(0);
        }
        if row.status == Status::Failed {
            let e = row.error.as_deref().unwrap_or("");
            // BVH errors name their file already.
            if e.starts_with(&row.input) {
                s.shown.println(&format!("failed: {e}"));
            } else {
                s.shown.println(&format!("failed: {}: {e}", row.input));
            }
        }
        let fps = s.frames as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
        let msg = format!("{}/{} takes, {:.0} frames/s", s.done, self.total, fps);
        let (bytes, last) = (s.bytes, s.done == self.total);
        s.shown.update_lined(
            bytes,
            last,
            || msg,
            |msg| {
                format!(
                    "batch: {msg}, {:.1} s elapsed",
                    self.start.elapsed().as_secs_f64()
                )
            },
        );
    }

    fn finish(&self) {
        let s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.shown.finish();
    }
}

/// Set by the first Ctrl-C (or SIGTERM): no new take begins.
static STOP: AtomicBool = AtomicBool::new(false);

/// The first Ctrl-C or SIGTERM lets the takes in progress finish and the summary be written;
/// a second quits at once (what is half-written is only `.tmp` files).
fn stop_on_ctrl_c() {
    std::thread::spawn(|| {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            let mut signals = StopSignals::new();
            signals.recv().await;
            STOP.store(true, Ordering::Relaxed);
            eprintln!("koma: stopping after the takes in progress (again to quit now)");
            signals.recv().await;
            std::process::exit(130);
        });
    });
}

/// Where and how a batch writes: `-o OUTDIR`, `--out-fps` (the BVH's) and the glTF options.
pub(super) struct BatchOutputs<'a> {
    pub out_dir: Option<&'a Path>,
    pub out_fps: &'a str,
    pub gltf: GltfOptions,
}

/// `koma bake INPUT… -o OUTDIR`; `--json` prints the summary as JSON instead of the table.
pub(super) fn cmd_batch(
    inputs: &[PathBuf],
    outputs: &BatchOutputs,
    report: Option<Option<PathBuf>>,
    json: bool,
    cfg: &PipelineConfig,
    args: &BatchArgs,
) -> Result<()> {
    let (out_fps, gltf) = (outputs.out_fps, &outputs.gltf);
    let Some(out_dir) = outputs.out_dir else {
        bail!("a batch (several inputs, a folder or a pattern) needs -o OUTDIR");
    };
    if let Some(Some(p)) = &report {
        bail!(
            "--report takes no path in a batch (each take's report goes beside its output), found '{}'",
            p.display()
        );
    }
    let reports = report.is_some();
    let jobs = match args.jobs {
        Some(0) => bail!("--jobs: expected at least 1"),
        Some(j) => j,
        None => crate::daemon::input::workers::cores(),
    };
    if args.format == Format::Bvh && *gltf != GltfOptions::default() {
        bail!("--gltf-scale and --gltf-source shape glTF outputs: add --format gltf or both");
    }
    let opts = BatchOptions {
        format: args.format,
        gltf: gltf.clone(),
        bake: BakeOptions {
            pipeline: cfg.clone(),
            out: out_rate(out_fps, cfg)?,
        },
        jobs,
        skip_existing: args.skip_existing,
        reports,
    };
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let takes = match batch::collect(inputs, out_dir) {
        Ok(t) => t
            .into_iter()
            .map(|t| t.for_format(opts.format))
            .collect::<Vec<_>>(),
        Err(errors) => {
            for e in &errors {
                eprintln!("koma: {e}");
            }
            bail!("{} problem(s) with the inputs; nothing baked", errors.len());
        }
    };
    let total_bytes: u64 = takes.iter().map(|t| t.bytes).sum();
    eprintln!(
        "baking {} takes ({:.1} MB) on {} worker(s) into {}",
        takes.len(),
        total_bytes as f64 / 1e6,
        jobs.min(takes.len()),
        out_dir.display()
    );
    stop_on_ctrl_c();
    let progress = Progress::new(takes.len(), total_bytes);
    let summary: Summary = batch::run(&takes, out_dir, &opts, &STOP, &|row| progress.done(row));
    progress.finish();
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", summary.table());
        println!("{}", summary.headline());
    }
    summary.write(out_dir)?;
    eprintln!(
        "wrote {} and {}",
        out_dir.join("summary.json").display(),
        out_dir.join("summary.csv").display()
    );
    if summary.not_started > 0 {
        bail!(
            "stopped: {} of {} takes not started{}; run the same command with --skip-existing to finish",
            summary.not_started,
            summary.takes,
            if summary.failed > 0 {
                format!(", {} failed", summary.failed)
            } else {
                String::new()
            }
        );
    }
    if summary.failed > 0 {
        bail!(
            "{} of {} takes failed (listed above and in summary.json); the others are done",
            summary.failed,
            summary.takes
        );
    }
    Ok(())
}
