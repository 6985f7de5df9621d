//! The `[pipeline]` section and what it asks of the live pipeline: its settings and their
//! defaults ([`PipelineSection`]), the [`PipelineConfig`] they describe (with the parts file
//! read), what a stream at each common capture rate runs at ([`RatePlan`]: its delay and its
//! stop finder), and the smallest output delay that works when the parts' keys come from the
//! joints'.

use std::path::PathBuf;

use serde::Serialize;

use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::pipeline::{PartKeySource, PartsFile, PipelineConfig};
use crate::core::settings;
use crate::core::signal::{FilterSpec, Span};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PipelineSection {
    pub keys: KeyParams,
    /// Where the parts' keys come from (stops, or the joints' keys).
    pub part_keys: PartKeySource,
    pub grid_fps: f64,
    pub on: u32,
    pub ease: f64,
    pub delay_ms: f64,
    pub parts: Option<PathBuf>,
}

/// The detection settings' own defaults ([`KeyParams::default`]) with the window and
/// lookahead stated and a causal filter ([`settings::LIVE_FILTER`]); the grid, exposure,
/// spacing and delay of [`settings`]; stops for the parts' keys; one part.
impl Default for PipelineSection {
    fn default() -> PipelineSection {
        PipelineSection {
            keys: KeyParams {
                window: Some(settings::WINDOW),
                lookahead: Some(settings::LOOKAHEAD),
                filter: settings::LIVE_FILTER,
                ..KeyParams::default()
            },
            part_keys: PartKeySource::default(),
            grid_fps: settings::GRID_FPS,
            on: settings::EXPOSURE,
            ease: settings::EASE,
            delay_ms: settings::OUTPUT_DELAY_MS,
            parts: None,
        }
    }
}

/// What a stream at one capture rate runs at, live ([`PipelineSection::per_rate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RatePlan {
    pub fps: f64,
    /// Its delay, ms: D, or the rate's floor where that is longer (`raised`).
    pub delay_ms: f64,
    pub raised: bool,
    pub stops: crate::core::pipeline::LiveStops,
}

impl RatePlan {
    /// "30 fps: 166.7 ms (raised: this rate needs it), stop lookahead 1 frame (33 ms)".
    pub fn describe(&self) -> String {
        format!(
            "{:.0} fps: {:.1} ms{}, stop lookahead {} frame{} ({:.0} ms)",
            self.fps,
            self.delay_ms,
            if self.raised {
                " (raised: this rate needs it)"
            } else {
                ""
            },
            self.stops.lookahead,
            if self.stops.lookahead == 1 { "" } else { "s" },
            self.stops.lookahead as f64 * 1000.0 / self.fps,
        )
    }
}

impl PipelineSection {
    /// The live pipeline these settings describe (parts, if any, are loaded by the caller).
    pub fn pipeline_config(&self) -> PipelineConfig {
        PipelineConfig {
            keys: self.keys.clone(),
            grid_fps: self.grid_fps,
            on: self.on,
            ease: self.ease,
            output_delay_s: Some(self.delay_ms / 1000.0),
            part_keys: self.part_keys,
            // The core fits the stop finder's scales and lookahead to D at each stream's
            // rate.
            stop_lookahead_s: crate::core::stops::REACH_S,
            ..PipelineConfig::default()
        }
    }

    /// What a stream at each common capture rate runs at with these settings, live: its
    /// delay (D, or the rate's floor where that is longer) and its stop finder (the scales
    /// and lookahead that fit that delay). See [`crate::core::pipeline::live_stops`].
    pub fn per_rate(&self) -> Vec<RatePlan> {
        crate::protocol::vmc::COMMON_RATES
            .iter()
            .map(|&fps| {
                let ft = 1.0 / fps;
                let d = (self.delay_ms / 1000.0).max(crate::core::pipeline::live_floor_s(ft));
                RatePlan {
                    fps,
                    delay_ms: d * 1000.0,
                    raised: d * 1000.0 > self.delay_ms + 1e-6,
                    stops: crate::core::pipeline::live_stops(d, ft),
                }
            })
            .collect()
    }

    /// [`pipeline_config`](PipelineSection::pipeline_config) with the parts file, if one is
    /// named, read and checked: what the daemon runs and what `koma check-config` checks.
    pub fn load(&self) -> anyhow::Result<PipelineConfig> {
        let mut pcfg = self.pipeline_config();
        if let Some(p) = &self.parts {
            pcfg.parts = Some(PartsFile::load(p)?);
        }
        Ok(pcfg)
    }

    /// The smallest output delay D that works, in ms, with the sentence saying why.
    /// Part keys from stops: none (`None`): a stream whose rate needs more than D runs at its
    /// rate's floor ([`crate::core::pipeline::live_floor_s`]; see
    /// [`PipelineSection::per_rate`]). From joints'
    /// keys: the filter delay, the lookahead, (koma rule) the key gap, one exposure (joints'
    /// keys within it merge) and one grid frame. Frame-valued settings are converted at
    /// 30 fps, the slowest common capture rate, where frames last longest.
    pub fn min_delay_ms(&self) -> Option<(f64, String)> {
        let grid_ms = 1000.0 / self.grid_fps;
        if self.part_keys == PartKeySource::Stops {
            // Any D: a stream whose rate needs more runs at its own floor (`per_rate`).
            return None;
        }
        let ms = |s: Span| match s {
            Span::Millis(m) => m,
            Span::Frames(n) => n as f64 * 1000.0 / 30.0,
        };
        let window = self.keys.window_or_default();
        let ft = match window {
            Span::Millis(_) => 0.01,
            Span::Frames(_) => 1.0 / 30.0,
        };
        let spec = FilterSpec {
            kind: self.keys.filter,
            window_frames: window.frames(ft, 1),
        };
        let filter_ms = spec.group_delay() * ft * 1000.0;
        let look = ms(self.keys.lookahead_or_default());
        let gap = if self.keys.rule == Rule::Koma {
            ms(self.keys.min_gap)
        } else {
            0.0
        };
        let exposure = self.on as f64 / self.grid_fps * 1000.0;
        let need = filter_ms + look + gap + exposure + grid_ms;
        Some((
            need,
            format!(
                "the filter delay ({filter_ms:.0}ms) plus the lookahead ({look:.0}ms){} plus one exposure ({exposure:.0}ms) plus one grid frame ({grid_ms:.0}ms): at least {need:.0}ms",
                if gap > 0.0 { format!(" plus the minimum key gap ({gap:.0}ms)") } else { String::new() }
            ),
        ))
    }
}
