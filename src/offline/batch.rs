//! The batch bake: a library of takes baked on a bounded pool of worker threads, each take
//! written crash-safely, and a summary of them all.
//!
//! Owns: [`collect`] (inputs — files, folders searched recursively for `*.bvh`, globs — to
//! [`Take`]s whose outputs mirror the input tree), [`run`] (the pool), [`TakeRow`] and
//! [`Summary`] (table, JSON, CSV).
//!
//! Invariants:
//! - a take's bytes are exactly what `koma bake FILE -o OUT` writes for it (the same
//!   [`bake`] and [`WRITE_OPTIONS`]); its figures are `koma score` of those bytes read back;
//! - every file is written to `NAME.tmp` beside it and renamed, the output BVH last: a take
//!   whose `*.limited.bvh` exists is complete (what `skip_existing` trusts), and a leftover
//!   `.tmp` is never taken for one;
//! - memory is one take per worker: a worker reads, bakes, writes and drops its take before it
//!   takes the next; the biggest takes go first so the last worker does not finish alone;
//! - a take that fails (unreadable, malformed, even a panic) is a row with its error; the batch
//!   goes on;
//! - once the caller's stop flag is set no take begins; those in progress finish; a skipped
//!   take keeps its row of the summary already in the output folder.
//!
//! No tokio, no terminal, no signals: progress is a callback the caller draws, stopping a flag
//! the caller sets.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::bvh;
use crate::core::stops::View;
use crate::core::timing::DrawingKind;
use crate::offline::bake::{bake, BakeOptions, WRITE_OPTIONS};
use crate::offline::score::{score, Score};

/// What a take's output is named: `take.bvh` → `take.limited.bvh`.
pub const OUTPUT_SUFFIX: &str = ".limited.bvh";
/// What a take's glTF output is named: `take.bvh` → `take.limited.glb`.
pub const GLTF_SUFFIX: &str = ".limited.glb";
/// What a take's report is named: `take.bvh` → `take.report.json`.
pub const REPORT_SUFFIX: &str = ".report.json";

/// What each take is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// `take.limited.bvh`.
    Bvh,
    /// `take.limited.glb` (glTF 2.0: a skinned skeleton, one `STEP` keyframe per drawing).
    Gltf,
    /// Both, the glTF written first (the BVH, last, marks the take done).
    Both,
}

impl Format {
    fn bvh(self) -> bool {
        self != Format::Gltf
    }
    fn gltf(self) -> bool {
        self != Format::Bvh
    }
}

/// One take of the batch: where it is read and where it goes.
#[derive(Debug, Clone, PartialEq)]
pub struct Take {
    pub input: PathBuf,
    /// Output path relative to the output folder (mirrors the input tree).
    pub output: PathBuf,
    /// Input size, to give the biggest takes out first.
    pub bytes: u64,
}

impl Take {
    /// The output's name without koma's suffix (`take.limited.bvh`, `take.limited.glb` → `take`).
    fn stem(&self) -> String {
        let name = self
            .output
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        [OUTPUT_SUFFIX, GLTF_SUFFIX]
            .iter()
            .find_map(|s| name.strip_suffix(s))
            .unwrap_or(&name)
            .to_string()
    }

    /// The report's path relative to the output folder.
    pub fn report(&self) -> PathBuf {
        self.output
            .with_file_name(format!("{}{REPORT_SUFFIX}", self.stem()))
    }

    /// The BVH output's path relative to the output folder.
    pub fn bvh_output(&self) -> PathBuf {
        self.output
            .with_file_name(format!("{}{OUTPUT_SUFFIX}", self.stem()))
    }

    /// The glTF output's path relative to the output folder.
    pub fn gltf_output(&self) -> PathBuf {
        self.output
            .with_file_name(format!("{}{GLTF_SUFFIX}", self.stem()))
    }

    /// This take with its output named for `format` (the glTF when that is all it writes).
    pub fn for_format(self, format: Format) -> Take {
        if format == Format::Gltf {
            Take {
                output: self.gltf_output(),
                ..self
            }
        } else {
            self
        }
    }
}

fn is_bvh(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("bvh"))
}

/// Whether `p` is koma's own earlier output beside its take (`take.limited.bvh` next to
/// `take.bvh`): a folder or a pattern does not bake it again (a file named alone still is).
fn is_earlier_output(p: &Path) -> bool {
    let name = p.file_name().unwrap_or_default().to_string_lossy();
    name.strip_suffix(OUTPUT_SUFFIX)
        .is_some_and(|stem| p.with_file_name(format!("{stem}.bvh")).is_file())
}

fn has_glob(s: &str) -> bool {
    s.contains(['*', '?', '['])
}

/// Every `*.bvh` under `dir`, sorted, skipping hidden entries and the folder `skip` (the
/// output folder, so a batch run inside its library never bakes its own outputs).
fn walk(dir: &Path, skip: Option<&Path>, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    if skip.is_some_and(|s| dir.canonicalize().is_ok_and(|d| d == s)) {
        return Ok(());
    }
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        if e.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        let p = e.path();
        // Real folders only: a symlinked folder could loop.
        if e.file_type()?.is_dir() {
            walk(&p, skip, out)?;
        } else if is_bvh(&p) && p.is_file() && !is_earlier_output(&p) {
            out.push(p);
        }
    }
    Ok(())
}

/// The folder a glob pattern's matches are taken relative to: its components before the first
/// with a wildcard.
fn glob_base(pattern: &str) -> PathBuf {
    Path::new(pattern)
        .components()
        .take_while(|c| !has_glob(&c.as_os_str().to_string_lossy()))
        .collect()
}

fn output_of(rel: &Path) -> PathBuf {
    let stem = rel.file_stem().unwrap_or_default().to_string_lossy();
    rel.with_file_name(format!("{stem}{OUTPUT_SUFFIX}"))
}

/// The takes named by `inputs`: a file is one take (output at the top of the output folder); a
/// folder, every `*.bvh` under it (outputs mirror the tree under the folder); a pattern with
/// `*`, `?` or `[`, its matching files (mirrored under the pattern's fixed leading folders).
/// A folder or a pattern leaves out koma's earlier outputs beside their takes
/// (`take.limited.bvh` next to `take.bvh`).
/// Every problem is reported at once: inputs that do not exist, patterns that match nothing,
/// two takes that would write the same output.
pub fn collect(inputs: &[PathBuf], out_dir: &Path) -> Result<Vec<Take>, Vec<String>> {
    let skip = out_dir.canonicalize().ok();
    let mut errors = Vec::new();
    let mut found: Vec<(PathBuf, PathBuf)> = Vec::new();
    for input in inputs {
        let s = input.to_string_lossy();
        if input.is_dir() {
            let mut files = Vec::new();
            match walk(input, skip.as_deref(), &mut files) {
                Ok(()) if files.is_empty() => {
                    errors.push(format!("{}: no *.bvh file in this folder", input.display()))
                }
                Ok(()) => found.extend(files.into_iter().map(|f| {
                    let rel = f.strip_prefix(input).unwrap_or(&f).to_path_buf();
                    (f, rel)
                })),
                Err(e) => errors.push(format!("{}: {e}", input.display())),
            }
        } else if input.is_file() {
            let rel = PathBuf::from(input.file_name().unwrap_or_default());
            found.push((input.clone(), rel));
        } else if has_glob(&s) {
            let base = glob_base(&s);
            let before = found.len();
            match glob::glob(&s) {
                Ok(paths) => {
                    for p in paths {
                        match p {
                            Ok(p) if is_earlier_output(&p) => {}
                            Ok(p) if p.is_file() => {
                                let rel = p.strip_prefix(&base).unwrap_or(&p).to_path_buf();
                                found.push((p, rel));
                            }
                            Ok(_) => {}
                            Err(e) => errors.push(format!("{s}: {e}")),
                        }
                    }
                    if found.len() == before {
                        errors.push(format!("{s}: the pattern matches no file"));
                    }
                }
                Err(e) => errors.push(format!("{s}: not a valid pattern: {e}")),
            }
        } else {
            errors.push(format!("{}: no such file or folder", input.display()));
        }
    }
    let mut takes: Vec<Take> = Vec::new();
    let mut by_output: HashMap<PathBuf, (usize, PathBuf)> = HashMap::new();
    for (input, rel) in found {
        let output = output_of(&rel);
        let canon = input.canonicalize().unwrap_or_else(|_| input.clone());
        if let Some((_, first)) = by_output.get(&output) {
            // The same file named twice (a folder and a file in it) is one take.
            if *first != canon {
                errors.push(format!(
                    "{} and {} would both write {}",
                    takes[by_output[&output].0].input.display(),
                    input.display(),
                    output.display()
                ));
            }
            continue;
        }
        by_output.insert(output.clone(), (takes.len(), canon));
        let bytes = std::fs::metadata(&input).map(|m| m.len()).unwrap_or(0);
        takes.push(Take {
            input,
            output,
            bytes,
        });
    }
    if errors.is_empty() {
        Ok(takes)
    } else {
        Err(errors)
    }
}

/// How the batch runs.
#[derive(Debug, Clone)]
pub struct BatchOptions {
    pub bake: BakeOptions,
    /// Worker threads (at least 1; at most one per take).
    pub jobs: usize,
    /// Leave a take whose output (and report, when asked) already exists.
    pub skip_existing: bool,
    /// Write each take's report beside its output.
    pub reports: bool,
    /// BVH, glTF or both.
    pub format: Format,
    /// How the glTF outputs are made.
    pub gltf: crate::offline::gltf::GltfOptions,
}

/// What happened to a take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Baked,
    /// Its output was there already (`skip_existing`): not read again; its figures are the
    /// earlier summary's.
    Skipped,
    Failed,
    /// The batch was stopped before this take's turn.
    NotStarted,
}

impl Status {
    pub fn name(self) -> &'static str {
        match self {
            Status::Baked => "baked",
            Status::Skipped => "skipped",
            Status::Failed => "failed",
            Status::NotStarted => "not_started",
        }
    }
}

/// One take's line of the summary. The figures are `koma score` of the written output (absent
/// when the take failed or was baked at another rate than the source's; a skipped take keeps
/// those of the summary that was in the output folder, when it has them).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TakeRow {
    pub input: String,
    /// Relative to the output folder.
    pub output: String,
    pub status: Status,
    pub bytes: u64,
    pub frames: Option<usize>,
    pub seconds: Option<f64>,
    /// Key drawings (every part's).
    pub keys: Option<usize>,
    pub drawings_per_second: Option<f64>,
    pub naive_drawings_per_second: Option<f64>,
    /// `koma score`'s ratio: mean over views and scales of the error at the source's stops
    /// against naive stepping's.
    pub stop_ratio: Option<f64>,
    /// Naive stepping's ratio: 1 by definition.
    pub naive_stop_ratio: f64,
    /// The ratio of each view alone (mean over its scales).
    pub rotation_ratio: Option<f64>,
    pub shape_ratio: Option<f64>,
    /// The extremes view's ratio (where the body's path turns; see `koma score`).
    pub extremes_ratio: Option<f64>,
    pub stops_per_second: Option<f64>,
    /// Mean error over every frame: joint angles (degrees) and positions (% of the body).
    pub mean_error_deg: Option<f64>,
    pub naive_mean_error_deg: Option<f64>,
    pub mean_error_pct: Option<f64>,
    pub naive_mean_error_pct: Option<f64>,
    /// Wall time spent on this take (read, bake, write, score).
    pub take_seconds: f64,
    pub error: Option<String>,
    /// What the BVH reader warned about (a header frame count that disagrees, …).
    pub warnings: Vec<String>,
    /// The whole `koma score` of the output (JSON only).
    pub score: Option<Score>,
}

fn view_ratio(s: &Score, view: View) -> Option<f64> {
    crate::offline::score::mean_ratio(
        s.scales
            .iter()
            .filter(|x| x.view == view && x.stops > 0 && x.naive_error > 0.0)
            .map(|x| x.ratio),
    )
}

impl TakeRow {
    fn new(take: &Take, status: Status) -> TakeRow {
        TakeRow {
            input: take.input.display().to_string(),
            output: take.output.display().to_string(),
            status,
            bytes: take.bytes,
            frames: None,
            seconds: None,
            keys: None,
            drawings_per_second: None,
            naive_drawings_per_second: None,
            stop_ratio: None,
            naive_stop_ratio: 1.0,
            rotation_ratio: None,
            shape_ratio: None,
            extremes_ratio: None,
            stops_per_second: None,
            mean_error_deg: None,
            naive_mean_error_deg: None,
            mean_error_pct: None,
            naive_mean_error_pct: None,
            take_seconds: 0.0,
            error: None,
            warnings: Vec::new(),
            score: None,
        }
    }

    fn scored(&mut self, s: Score) {
        self.drawings_per_second = Some(s.drawings_per_second);
        self.naive_drawings_per_second = Some(s.naive_drawings_per_second);
        self.stop_ratio = s.ratio;
        self.extremes_ratio = s.extremes.ratio;
        self.rotation_ratio = view_ratio(&s, View::Rotation);
        self.shape_ratio = view_ratio(&s, View::Shape);
        self.stops_per_second = Some(s.stops_per_second);
        self.mean_error_deg = Some(s.mean_error.rotation_deg);
        self.naive_mean_error_deg = Some(s.naive_mean_error.rotation_deg);
        self.mean_error_pct = Some(s.mean_error.shape_pct);
        self.naive_mean_error_pct = Some(s.naive_mean_error.shape_pct);
        self.score = Some(s);
    }
}

/// Writes `bytes` to `path` through `path.tmp` in the same folder, synced, then renamed: the
/// name appears only when the whole file is there ([`crate::files::write_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    crate::files::write_with(path, true, |w| w.write_all(bytes))
        .with_context(|| format!("writing {}", path.display()))
}

fn bake_take(take: &Take, out_dir: &Path, opts: &BatchOptions, row: &mut TakeRow) -> Result<()> {
    let m = bvh::read_file(&take.input)?;
    row.warnings = m.warnings.clone();
    if let Some(parts) = &opts.bake.pipeline.parts {
        row.warnings.extend(
            crate::core::pipeline::Parts::problems(parts, &m.skeleton)
                .into_iter()
                .map(|p| format!("parts: {p}")),
        );
    }
    row.frames = Some(m.frames());
    row.seconds = Some(m.frames().saturating_sub(1) as f64 * m.frame_time);
    let b = bake(&m, &opts.bake)?;
    row.keys = Some(
        b.drawings
            .iter()
            .filter(|d| d.kind == DrawingKind::Key)
            .count(),
    );
    let mut bytes = Vec::new();
    bvh::write(&mut bytes, &b.motion, WRITE_OPTIONS)?;
    // Rated as `koma score` rates the file: the written bytes, read back (the glTF holds
    // the same drawings).
    let scored = if b.motion.frames() == m.frames() {
        let written = bvh::parse_bytes(&bytes, &take.bvh_output().display().to_string())?;
        Some(score(&m, &written, &b.score_options())?)
    } else {
        None
    };
    if opts.reports {
        let name = take
            .input
            .file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default();
        let r = b.report_scored(&m, &name, scored.clone());
        write_atomic(
            &out_dir.join(take.report()),
            serde_json::to_string_pretty(&r)?.as_bytes(),
        )?;
    }
    if opts.format.gltf() {
        // Named as `koma bake FILE -o OUT.glb` names it, so the bytes are the same.
        let name = take
            .input
            .file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default();
        let (root, bin, _) = crate::offline::gltf::build(&m, &b, &name, &opts.gltf)
            .with_context(|| format!("{}: the glTF", take.input.display()))?;
        let glb = crate::offline::gltf::encode(&root, &bin, crate::offline::gltf::Container::Glb)?;
        write_atomic(&out_dir.join(take.gltf_output()), &glb)?;
    }
    drop(b);
    drop(m);
    if opts.format.bvh() {
        write_atomic(&out_dir.join(take.bvh_output()), &bytes)?;
    }
    if let Some(s) = scored {
        row.scored(s);
    }
    Ok(())
}

fn is_done(take: &Take, out_dir: &Path, opts: &BatchOptions) -> bool {
    (!opts.format.bvh() || out_dir.join(take.bvh_output()).is_file())
        && (!opts.format.gltf() || out_dir.join(take.gltf_output()).is_file())
        && (!opts.reports || out_dir.join(take.report()).is_file())
}

/// Does one take: skipped, baked, or failed with its error (a panic included).
/// `previous` is the take's row in the summary already in the output folder, if any.
pub fn run_take(
    take: &Take,
    out_dir: &Path,
    opts: &BatchOptions,
    previous: Option<&TakeRow>,
) -> TakeRow {
    let start = Instant::now();
    if opts.skip_existing && is_done(take, out_dir, opts) {
        return match previous {
            // The same input as then, rated then: its figures still hold.
            Some(p) if p.bytes == take.bytes && p.frames.is_some() && p.error.is_none() => {
                TakeRow {
                    input: take.input.display().to_string(),
                    status: Status::Skipped,
                    take_seconds: 0.0,
                    ..p.clone()
                }
            }
            _ => TakeRow::new(take, Status::Skipped),
        };
    }
    let mut row = TakeRow::new(take, Status::Baked);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        bake_take(take, out_dir, opts, &mut row)
    }));
    let error = match result {
        Ok(Ok(())) => None,
        Ok(Err(e)) => Some(format!("{e:#}")),
        Err(p) => Some(format!(
            "internal error (panic): {}",
            p.downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| p.downcast_ref::<&str>().copied())
                .unwrap_or("?")
        )),
    };
    if let Some(e) = error {
        let warnings = std::mem::take(&mut row.warnings);
        row = TakeRow::new(take, Status::Failed);
        row.error = Some(e);
        row.warnings = warnings;
    }
    row.take_seconds = start.elapsed().as_secs_f64();
    row
}

/// The rows of the `summary.json` in `out_dir` (none when absent or unreadable), by output.
pub fn previous_rows(out_dir: &Path) -> HashMap<String, TakeRow> {
    #[derive(Deserialize)]
    struct Rows {
        rows: Vec<TakeRow>,
    }
    std::fs::read(out_dir.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<Rows>(&b).ok())
        .map(|r| r.rows.into_iter().map(|r| (r.output.clone(), r)).collect())
        .unwrap_or_default()
}

/// The whole batch.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub takes: usize,
    pub baked: usize,
    pub skipped: usize,
    pub failed: usize,
    /// Takes not begun because the batch was stopped.
    pub not_started: usize,
    pub jobs: usize,
    /// Frames read and baked (skipped takes not counted).
    pub frames: usize,
    pub wall_seconds: f64,
    /// In the order of the takes given.
    pub rows: Vec<TakeRow>,
}

/// Bakes every take on `opts.jobs` workers, biggest first; `done` is called (from the worker)
/// as each take ends. Once `stop` is set no take is begun (those in progress finish) and the
/// rest are [`Status::NotStarted`]. The rows come back in the order of `takes`.
pub fn run(
    takes: &[Take],
    out_dir: &Path,
    opts: &BatchOptions,
    stop: &AtomicBool,
    done: &(dyn Fn(&TakeRow) + Sync),
) -> Summary {
    let start = Instant::now();
    let mut order: Vec<usize> = (0..takes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(takes[i].bytes));
    let jobs = opts.jobs.clamp(1, takes.len().max(1));
    let previous = if opts.skip_existing {
        previous_rows(out_dir)
    } else {
        HashMap::new()
    };
    let next = AtomicUsize::new(0);
    let rows: Mutex<Vec<Option<TakeRow>>> = Mutex::new(vec![None; takes.len()]);
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let k = next.fetch_add(1, Ordering::Relaxed);
                let Some(&i) = order.get(k) else { break };
                let take = &takes[i];
                let before = previous.get(&*take.output.to_string_lossy());
                let row = run_take(take, out_dir, opts, before);
                done(&row);
                rows.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(row);
            });
        }
    });
    let rows: Vec<TakeRow> = rows
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .zip(takes)
        .map(|(r, t)| r.unwrap_or_else(|| TakeRow::new(t, Status::NotStarted)))
        .collect();
    let count = |st: Status| rows.iter().filter(|r| r.status == st).count();
    Summary {
        takes: rows.len(),
        baked: count(Status::Baked),
        skipped: count(Status::Skipped),
        failed: count(Status::Failed),
        not_started: count(Status::NotStarted),
        jobs,
        frames: rows
            .iter()
            .filter(|r| r.status == Status::Baked)
            .filter_map(|r| r.frames)
            .sum(),
        wall_seconds: start.elapsed().as_secs_f64(),
        rows,
    }
}

fn opt(v: Option<f64>, decimals: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.decimals$}"))
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The CSV columns, in order.
pub const CSV_HEADER: &str = "input,output,status,bytes,frames,seconds,keys,drawings_per_second,naive_drawings_per_second,stop_ratio,naive_stop_ratio,rotation_ratio,shape_ratio,extremes_ratio,stops_per_second,mean_error_deg,naive_mean_error_deg,mean_error_pct,naive_mean_error_pct,take_seconds,error,warnings";

impl Summary {
    /// One line: counts, frames and throughput.
    pub fn headline(&self) -> String {
        let stopped = if self.not_started > 0 {
            format!(", {} not started (stopped)", self.not_started)
        } else {
            String::new()
        };
        format!(
            "{} takes: {} baked, {} skipped, {} failed{stopped}; {} frames in {:.2} s on {} worker{} ({:.0} frames/s)",
            self.takes,
            self.baked,
            self.skipped,
            self.failed,
            self.frames,
            self.wall_seconds,
            self.jobs,
            if self.jobs == 1 { "" } else { "s" },
            self.frames as f64 / self.wall_seconds.max(1e-9)
        )
    }

    /// The table printed at the end: one line per take, failures with their error.
    pub fn table(&self) -> String {
        let width = self
            .rows
            .iter()
            .map(|r| r.output.chars().count())
            .max()
            .unwrap_or(4)
            .clamp(4, 60);
        let mut s = format!(
            "{:<width$} {:>7} {:>7} {:>5} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}\n",
            "take",
            "frames",
            "seconds",
            "keys",
            "dr/s",
            "ratio",
            "rot",
            "shape",
            "extr",
            "err°",
            "naive°",
            "err%",
            "naive%",
            "time"
        );
        for r in &self.rows {
            let name: String = r.output.chars().take(width).collect();
            match r.status {
                Status::Failed => s.push_str(&format!(
                    "{name:<width$} FAILED: {}\n",
                    r.error.as_deref().unwrap_or("")
                )),
                Status::Skipped if r.frames.is_none() => {
                    s.push_str(&format!("{name:<width$} skipped (already done)\n"))
                }
                Status::NotStarted => {
                    s.push_str(&format!("{name:<width$} not started (batch stopped)\n"))
                }
                Status::Baked | Status::Skipped => s.push_str(&format!(
                    "{name:<width$} {:>7} {:>7} {:>5} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}\n",
                    r.frames.map_or("-".into(), |f| f.to_string()),
                    opt(r.seconds, 2),
                    r.keys.map_or("-".into(), |k| k.to_string()),
                    opt(r.drawings_per_second, 2),
                    opt(r.stop_ratio, 3),
                    opt(r.rotation_ratio, 3),
                    opt(r.shape_ratio, 3),
                    opt(r.extremes_ratio, 3),
                    opt(r.mean_error_deg, 2),
                    opt(r.naive_mean_error_deg, 2),
                    opt(r.mean_error_pct, 2),
                    opt(r.naive_mean_error_pct, 2),
                    if r.status == Status::Skipped {
                        "skip".to_string()
                    } else {
                        format!("{:.2}s", r.take_seconds)
                    }
                )),
            }
        }
        // Each take read with warnings, named with its first warning (all of them are in
        // summary.json and summary.csv).
        let warned: Vec<_> = self
            .rows
            .iter()
            .filter(|r| !r.warnings.is_empty())
            .collect();
        if !warned.is_empty() {
            s.push_str(&format!(
                "{} take(s) read with warnings (all in summary.json, summary.csv):\n",
                warned.len()
            ));
            for r in warned {
                let more = r.warnings.len() - 1;
                s.push_str(&format!(
                    "  {}: {}{}\n",
                    r.input,
                    r.warnings[0],
                    if more > 0 {
                        format!(" (and {more} more)")
                    } else {
                        String::new()
                    }
                ));
            }
        }
        s.push_str(
            "ratio: error at the source's stops against naive stepping's (naive = 1, exact = 0), \
             mean of both views (rot, shape) over 50–200 ms; extr: the same at the extremes, \
             where the body's path turns (100–400 ms); err: mean error over every frame \
             (joint angles °, joint positions % of the body)\n",
        );
        s
    }

    /// One line per take, [`CSV_HEADER`] first; numbers in full precision, absent ones empty.
    pub fn csv(&self) -> String {
        let mut s = format!("{CSV_HEADER}\n");
        let f = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
        let u = |v: Option<usize>| v.map_or(String::new(), |x| x.to_string());
        for r in &self.rows {
            let cells = [
                csv_field(&r.input),
                csv_field(&r.output),
                r.status.name().to_string(),
                r.bytes.to_string(),
                u(r.frames),
                f(r.seconds),
                u(r.keys),
                f(r.drawings_per_second),
                f(r.naive_drawings_per_second),
                f(r.stop_ratio),
                r.naive_stop_ratio.to_string(),
                f(r.rotation_ratio),
                f(r.shape_ratio),
                f(r.extremes_ratio),
                f(r.stops_per_second),
                f(r.mean_error_deg),
                f(r.naive_mean_error_deg),
                f(r.mean_error_pct),
                f(r.naive_mean_error_pct),
                r.take_seconds.to_string(),
                csv_field(r.error.as_deref().unwrap_or("")),
                csv_field(&r.warnings.join("; ")),
            ];
            s.push_str(&cells.join(","));
            s.push('\n');
        }
        s
    }

    /// Writes `summary.json` and `summary.csv` into `out_dir` (each crash-safely).
    pub fn write(&self, out_dir: &Path) -> Result<()> {
        write_atomic(
            &out_dir.join("summary.json"),
            serde_json::to_string_pretty(self)?.as_bytes(),
        )?;
        write_atomic(&out_dir.join("summary.csv"), self.csv().as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_mirror_the_tree_and_reports_sit_beside_them() {
        assert_eq!(
            output_of(Path::new("boxing/take.bvh")),
            PathBuf::from("boxing/take.limited.bvh")
        );
        let t = Take {
            input: "lib/boxing/take.bvh".into(),
            output: "boxing/take.limited.bvh".into(),
            bytes: 0,
        };
        assert_eq!(t.report(), PathBuf::from("boxing/take.report.json"));
    }

    /// A folder or a pattern leaves out koma's earlier outputs beside their takes
    /// (`take.limited.bvh` next to `take.bvh`: no `take.limited.limited.bvh`); a
    /// `*.limited.bvh` with no take beside it, or one named alone, is baked.
    #[test]
    fn earlier_outputs_beside_their_takes_are_not_baked_again() {
        let d = std::env::temp_dir().join(format!("koma-earlier-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        for f in ["take.bvh", "take.limited.bvh", "other.limited.bvh"] {
            std::fs::write(d.join(f), "x").unwrap();
        }
        let out = d.join("out");
        let names = |takes: Vec<Take>| -> Vec<String> {
            takes
                .iter()
                .map(|t| t.input.file_name().unwrap().to_string_lossy().to_string())
                .collect()
        };
        let by_folder = names(collect(std::slice::from_ref(&d), &out).unwrap());
        assert_eq!(by_folder, ["other.limited.bvh", "take.bvh"]);
        let pattern = PathBuf::from(format!("{}/*.bvh", d.display()));
        assert_eq!(names(collect(&[pattern], &out).unwrap()), by_folder);
        let alone = names(collect(&[d.join("take.limited.bvh")], &out).unwrap());
        assert_eq!(alone, ["take.limited.bvh"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_glob_is_relative_to_its_fixed_folders() {
        assert_eq!(glob_base("lib/*/take?.bvh"), PathBuf::from("lib"));
        assert_eq!(glob_base("/data/bvh/**/*.bvh"), PathBuf::from("/data/bvh"));
        assert_eq!(glob_base("*.bvh"), PathBuf::new());
    }

    #[test]
    fn csv_quotes_what_needs_it() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
        assert_eq!(csv_field("plain"), "plain");
    }
}
