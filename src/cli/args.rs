//! The option groups several commands share: drawing grid and spacing ([`TimingArgs`]) and
//! key detection ([`DetectArgs`]). Defaults and checks come from
//! [`settings`], as the TOML configuration's and live control's do.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::pipeline::{PartKeySource, PartsFile, PipelineConfig, TimingEntry};
use crate::core::settings;
use crate::core::signal::{FilterKind, Span, SpeedKind};
use crate::core::timing::Inbetweens;

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Speed,
    Timing,
}

/// Drawing-grid and spacing options.
#[derive(Args, Debug, Clone)]
pub struct TimingArgs {
    /// Output time base, grid frames per second (1 to 240).
    #[arg(long, default_value_t = settings::GRID_FPS, value_parser = parse_grid_fps, allow_negative_numbers = true)]
    pub grid_fps: f64,
    /// Exposure, grid frames per drawing, 1 to 8: 3 = on threes (inbetweens held 3 grid
    /// frames, 8 a second at 24 fps; key poses get drawings of their own, so a take measures
    /// 9–12 drawings/s), 2 = on twos, 1 = on ones.
    #[arg(long, default_value_t = settings::EXPOSURE, value_parser = parse_exposure, allow_negative_numbers = true)]
    pub on: u32,
    /// `auto` fills the exposure grid; a number places that many inbetweens between keys.
    #[arg(long, default_value = "auto")]
    pub inbetweens: String,
    /// Spacing weight of every key in [0, 1]: 0 = even spacing, 1 = strongly bunched
    /// toward the keys (slow in / slow out).
    #[arg(long, default_value_t = settings::EASE, value_parser = parse_ease, allow_negative_numbers = true)]
    pub ease: f64,
    /// Per-key overrides: a JSON list of {"frame", "weight"} / {"frame", "hold"}.
    #[arg(long)]
    pub timing: Option<PathBuf>,
    /// Per-part animation: a TOML file of `[[part]]` tables (see config/parts.toml).
    #[arg(long)]
    pub parts: Option<PathBuf>,
    /// Where a part's keys come from: `stops` (where the part stops, in both views, at
    /// every scale from 50 to 200 ms) or `joints` (its joints' keys merged per exposure).
    #[arg(long, value_enum, default_value_t = PartKeySource::Stops)]
    pub part_keys: PartKeySource,
    /// Key the stops only, not the extremes (where the body's path turns: the far end of a
    /// punch, a foot at contact); for comparison.
    #[arg(long)]
    pub no_extremes: bool,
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
            part_keys: self.part_keys,
            stop_lookahead_s: crate::core::stops::REACH_S,
            keys,
            grid_fps: self.grid_fps,
            on: self.on,
            inbetweens,
            ease: self.ease,
            extremes: !self.no_extremes,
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
pub(crate) fn parse_exposure(s: &str) -> Result<u32, String> {
    let on: f64 = s
        .parse()
        .map_err(|_| format!("expected a whole number, found '{s}'"))?;
    settings::exposure(on).map_err(|e| e.to_string())
}

/// `--grid-fps`: a rate, checked by [`settings::grid_fps`].
pub(crate) fn parse_grid_fps(s: &str) -> Result<f64, String> {
    let fps: f64 = s.parse().map_err(|e| format!("{e}"))?;
    settings::grid_fps(fps).map_err(|e| e.to_string())
}

/// Whether an option's value looks like the input it swallowed: a `.bvh` name or a file
/// that exists.
fn looks_like_input(s: &str) -> bool {
    s.to_ascii_lowercase().ends_with(".bvh") || std::path::Path::new(s).is_file()
}

/// `--live [D]`: a delay; a BVH file there is the input the option swallowed, said so.
pub(crate) fn parse_live(s: &str) -> Result<Span, String> {
    s.parse::<Span>().map_err(|e| {
        if looks_like_input(s) {
            format!(
                "'{s}' is a file, not a delay: --live takes an optional delay, so give the \
                 input before it (koma bake take.bvh --live) or the delay with = (--live=250ms)"
            )
        } else {
            e
        }
    })
}

/// `--report [PATH]`: where the JSON report goes; a BVH file there is the input the option
/// swallowed (a report is JSON), said so.
pub(crate) fn parse_report(s: &str) -> Result<PathBuf, String> {
    if s.to_ascii_lowercase().ends_with(".bvh") {
        return Err(format!(
            "'{s}' is a BVH file, not a report (JSON): --report takes an optional path, so give \
             the input before it (koma bake take.bvh --report) or name the report \
             (--report take.json)"
        ));
    }
    Ok(PathBuf::from(s))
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
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub eps: f64,
    /// Koma rule: minimum rise of speed within the lookahead (rad/s for rotation speed).
    #[arg(long, default_value_t = settings::MIN_RISE, allow_negative_numbers = true)]
    pub min_rise: f64,
    /// Koma rule: minimum rise as a fraction of the joint's recent peak speed.
    #[arg(long, default_value_t = settings::RISE_FRAC, allow_negative_numbers = true)]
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
        for (name, span) in [("--window", self.window), ("--lookahead", self.lookahead)] {
            if let Some(s) = span {
                settings::length(s).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
            }
        }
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
            precision: None,
        })
    }
}

/// glTF output options (`koma bake --gltf`, `-o OUT.glb`, a batch's `--format gltf`).
#[derive(Args, Debug, Clone)]
pub struct GltfArgs {
    /// Also write the limited animation as glTF 2.0 for game engines: `.glb` (binary) or
    /// `.gltf` (JSON, the buffer embedded). `-o OUT.glb` writes the glTF alone.
    #[arg(long, value_name = "OUT.glb")]
    pub gltf: Option<PathBuf>,
    /// glTF: metres per file unit (default: guessed from the figure's size — m, cm, mm,
    /// inches or CMU units, whichever makes it closest to 1.7 m tall).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub gltf_scale: Option<f64>,
    /// glTF: add the source take as a second animation, "source", on LINEAR samplers (to
    /// compare in a viewer).
    #[arg(long)]
    pub gltf_source: bool,
}

impl GltfArgs {
    pub fn options(&self) -> crate::offline::gltf::GltfOptions {
        crate::offline::gltf::GltfOptions {
            metres_per_unit: self.gltf_scale,
            source: self.gltf_source,
        }
    }

    /// Whether a glTF option was given (they need a glTF output).
    pub fn any_option(&self) -> bool {
        self.gltf_scale.is_some() || self.gltf_source
    }
}
