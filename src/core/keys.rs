//! Key-detection settings: [`KeyParams`] (what a user sets, in frames or durations) and their
//! resolution into one stream's frames ([`Resolved`]), which the pipeline and the offline
//! analysis both consume.
//!
//! Pure: no I/O, no clocks.

use serde::Serialize;

use crate::core::detect::{DetectParams, Rule};
use crate::core::settings;
use crate::core::signal::{FilterKind, FilterSpec, Span, SpeedKind};

/// Key-detection settings as a user gives them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyParams {
    pub rule: Rule,
    /// Filter window; `None` = the rule's default ([`settings::PAPER_WINDOW`],
    /// [`settings::WINDOW`]).
    pub window: Option<Span>,
    /// Lookahead K; `None` = the rule's default ([`settings::PAPER_LOOKAHEAD`],
    /// [`settings::LOOKAHEAD`]).
    pub lookahead: Option<Span>,
    pub filter: FilterKind,
    pub speed: SpeedKind,
    pub eps: f64,
    /// Koma rule: minimum rise within the lookahead (rad/s for rotation speed).
    pub min_rise: f64,
    /// Koma rule: minimum rise as a fraction of the joint's recent peak speed.
    pub rise_frac: f64,
    /// Koma rule: minimum gap between two keys of one joint.
    pub min_gap: Span,
    /// Koma rule: also key where a motion settles into a hold.
    pub settle: bool,
    /// The printed step of the source's rotation values (degrees; a file's
    /// [`Motion::precision`](crate::bvh::Motion::precision)): a turn from one frame to the
    /// next no larger than rounding to it can make is no motion (speed 0). `None`: exact values.
    pub precision: Option<f64>,
}

impl Default for KeyParams {
    fn default() -> Self {
        KeyParams {
            rule: Rule::Koma,
            window: None,
            lookahead: None,
            filter: FilterKind::Centered,
            speed: SpeedKind::Rotation,
            eps: 0.0,
            min_rise: settings::MIN_RISE,
            rise_frac: settings::RISE_FRAC,
            min_gap: settings::MIN_GAP,
            settle: true,
            precision: None,
        }
    }
}

/// Settings resolved for one stream's frame time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Resolved {
    pub window_frames: usize,
    pub filter: FilterKind,
    pub detect: DetectParams,
    /// Frames the reported key lies before the filtered curve's (rounded group delay).
    pub delay_comp_frames: usize,
}

impl KeyParams {
    pub fn paper() -> KeyParams {
        KeyParams {
            rule: Rule::Paper,
            ..KeyParams::default()
        }
    }

    pub fn window_or_default(&self) -> Span {
        self.window.unwrap_or(match self.rule {
            Rule::Paper => settings::PAPER_WINDOW,
            Rule::Koma => settings::WINDOW,
        })
    }

    pub fn lookahead_or_default(&self) -> Span {
        self.lookahead.unwrap_or(match self.rule {
            Rule::Paper => settings::PAPER_LOOKAHEAD,
            Rule::Koma => settings::LOOKAHEAD,
        })
    }

    pub fn resolve(&self, frame_time: f64) -> Resolved {
        let window_frames = self.window_or_default().frames(frame_time, 1);
        let lookahead = self.lookahead_or_default().frames(frame_time, 1);
        let detect = match self.rule {
            Rule::Paper => DetectParams::paper(lookahead, self.eps),
            Rule::Koma => DetectParams {
                lookahead,
                eps: self.eps,
                min_rise: self.min_rise,
                rise_frac: self.rise_frac,
                min_gap: self.min_gap.frames(frame_time, 0),
                envelope_decay: (-frame_time / 1.0).exp(),
                settle: self.settle,
            },
        };
        let spec = FilterSpec {
            kind: self.filter,
            window_frames,
        };
        Resolved {
            window_frames,
            filter: self.filter,
            detect,
            delay_comp_frames: spec.group_delay().round() as usize,
        }
    }
}
