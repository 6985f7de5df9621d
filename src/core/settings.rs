//! The one source of settings: every default as a named constant, and the one check of each
//! bounded value, used alike by the command line (clap), the daemon's TOML configuration and
//! live control. The daemon's own sections (`limits`, `web`, `inputs`, `outputs`, the
//! addresses in `ports`) have a module each; its configuration's defaults are built from them.
//!
//! Pure: no I/O. Error messages name no key; each caller prefixes its own (`--on`,
//! `pipeline.on`, `/koma/set/exposure`).

use std::ops::RangeInclusive;

/// A choice's name as the command line, the configuration and live control spell it: its
/// `clap::ValueEnum` name (`causal`, `every-frame`).
pub fn word<T: clap::ValueEnum>(v: &T) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

use thiserror::Error;

use crate::core::signal::{FilterKind, Span};

/// Grid frames per second of the output time base.
pub const GRID_FPS: f64 = 24.0;
/// Grid rates accepted (`--grid-fps`, `pipeline.grid_fps`): from 1 fps to 10× film.
pub const GRID_FPS_RANGE: RangeInclusive<f64> = 1.0..=240.0;
/// Exposure, grid frames per drawing: on threes.
pub const EXPOSURE: u32 = 3;
/// Exposures koma accepts (on ones to on eights).
pub const EXPOSURE_RANGE: RangeInclusive<u32> = 1..=8;
/// Spacing weight of every key: halfway between even spacing and bunched toward the keys.
pub const EASE: f64 = 0.5;
/// Spacing weights koma accepts.
pub const EASE_RANGE: RangeInclusive<f64> = 0.0..=1.0;

/// Filter window and lookahead of the koma rule.
pub const WINDOW: Span = Span::Millis(200.0);
pub const LOOKAHEAD: Span = Span::Millis(150.0);
/// Filter window and lookahead of the paper's rule.
pub const PAPER_WINDOW: Span = Span::Frames(20);
pub const PAPER_LOOKAHEAD: Span = Span::Frames(10);
/// Koma rule: minimum gap between two keys of one joint.
pub const MIN_GAP: Span = Span::Millis(250.0);
/// Koma rule: minimum rise of speed within the lookahead (rad/s for rotation speed).
pub const MIN_RISE: f64 = 0.2;
/// Koma rule: minimum rise as a fraction of the joint's recent peak speed.
pub const RISE_FRAC: f64 = 0.1;
/// Rise fractions koma accepts.
pub const RISE_FRAC_RANGE: RangeInclusive<f64> = 0.0..=1.0;

/// Seconds per frame koma accepts from a file or a live skeleton (10 000 fps to 1 fps): grids
/// and histories are sized in frames, so this bounds them.
pub const FRAME_TIME_RANGE_S: RangeInclusive<f64> = 1e-4..=1.0;

/// The live output delay D (a stream whose capture rate needs more runs at its own floor,
/// [`crate::core::pipeline::live_floor_s`]: 160–170 ms at the common rates: 167 at 24, 30,
/// 60 and 120 fps, 170 at 100).
pub const OUTPUT_DELAY_MS: f64 = 125.0;

/// The longest filter window or lookahead live control accepts: as a duration…
pub const MAX_SPAN_MS: f64 = 2000.0;
/// …or in frames (2 s at 240 fps).
pub const MAX_SPAN_FRAMES: usize = 480;
/// VMC bundle size limit, bytes.
pub const BUNDLE_BYTES: usize = 1200;

/// The speed filter a live stream runs unless told otherwise (`pipeline.filter`): live
/// filters must be causal, and the offline default ([`FilterKind::default`]) looks ahead.
pub const LIVE_FILTER: FilterKind = FilterKind::Causal;

/// The daemon's `[limits]`.
pub mod limits {
    /// Streams (performers) at once, per input.
    pub const MAX_STREAMS: usize = 64;
    /// A stream that sends nothing this long is finished, ms.
    pub const IDLE_TIMEOUT_MS: f64 = 2000.0;
    /// Joints per skeleton; a larger one is refused.
    pub const MAX_JOINTS: usize = 256;
    /// Largest datagram read, bytes.
    pub const MAX_DATAGRAM: usize = 65536;
    /// Messages walked per datagram.
    pub const MAX_MESSAGES: usize = 4096;
    /// Per-output queue length, events.
    pub const QUEUE: usize = 4096;
    /// Values a second one stream may bring (channels × frame rate); a faster stream is
    /// refused. The pipeline's windows and queues are so many frames of fixed durations, so
    /// this bounds a stream's memory whatever rate it declares: a 256-joint koma stream up
    /// to 650 Hz, a 55-bone VMC performer up to 2.6 kHz.
    pub const MAX_VALUES_PER_S: f64 = 1e6;
}

/// The previs page's `[web]`.
pub mod web {
    /// Pages (WebSockets) open at once.
    pub const MAX_PAGES: usize = 8;
    /// Connections open at once, pages included.
    pub const MAX_CONNECTIONS: usize = 32;
    /// A request's head must arrive within this, ms.
    pub const HEADER_TIMEOUT_MS: f64 = 5000.0;
    /// A connection with nothing moving either way this long is closed, ms.
    pub const IDLE_TIMEOUT_MS: f64 = 30_000.0;
}

/// The daemon's `[[inputs]]`.
pub mod inputs {
    /// Receive workers of an input; 0 = one per core.
    pub const WORKERS: usize = 0;
    /// The receive buffer per worker socket: 64 MiB. Linux books twice what is asked and
    /// ~8.4 KiB for each 4 KiB datagram, so a socket holds ~15,000 of them: 0.3 s of a
    /// thousand performers at 100 Hz over two workers, what their start together (each
    /// stream's warm-up frames through the pipeline at once) takes to catch up on two cores.
    /// A frame that waited less than the delay D is not late: drawings are due on the
    /// stream's clock (its frames' earliest arrivals) plus D.
    pub const RECEIVE_BUFFER: usize = 64 << 20;
}

/// The daemon's `[[outputs]]` (their addresses are in [`ports`]).
pub mod outputs {
    /// Where a `bvh` output writes its recordings.
    pub const RECORDINGS_DIR: &str = "koma-recordings";
    /// Where a `jsonl` output writes: `-`, stdout.
    pub const JSONL_PATH: &str = "-";
}

/// Default addresses (all loopback).
pub mod ports {
    /// Where VMC receivers (VSeeFace, Warudo, EVMC4U…) usually listen.
    pub const VMC_RECEIVER: &str = "127.0.0.1:39539";
    /// The daemon's VMC input.
    pub const VMC_INPUT: &str = "127.0.0.1:39541";
    /// The daemon's control port.
    pub const CONTROL: &str = "127.0.0.1:39542";
    /// The daemon's input for koma's own OSC messages.
    pub const KOMA_INPUT: &str = "127.0.0.1:39543";
    /// The events output's target (UDP).
    pub const EVENTS: &str = "127.0.0.1:39544";
    /// The previs page (TCP: HTTP and its WebSocket; the same number as the events port,
    /// another protocol).
    pub const WEB: &str = "127.0.0.1:39544";
}

/// A value outside what koma accepts.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SettingError {
    #[error("expected {} to {}, found {found}", EXPOSURE_RANGE.start(), EXPOSURE_RANGE.end())]
    Exposure { found: f64 },
    #[error("expected {} to {}, found {found}", EASE_RANGE.start(), EASE_RANGE.end())]
    Ease { found: f64 },
    #[error("expected {} to {} grid frames a second, found {found}", GRID_FPS_RANGE.start(), GRID_FPS_RANGE.end())]
    GridFps { found: f64 },
    #[error("expected 'source', 'grid' or {} to {} frames a second (a Frame Time koma reads back), found {found}", 1.0 / FRAME_TIME_RANGE_S.end(), 1.0 / FRAME_TIME_RANGE_S.start())]
    OutFps { found: f64 },
    #[error("expected {} to {}, found {found}", RISE_FRAC_RANGE.start(), RISE_FRAC_RANGE.end())]
    RiseFrac { found: f64 },
    #[error("expected at least 1 frame or a duration above 0, found {found}")]
    Length { found: Span },
}

/// A filter window or lookahead: at least one frame (a duration shorter than a frame is
/// one frame), never zero — `--window 0` would otherwise act as 1 without a word.
pub fn length(span: Span) -> Result<Span, SettingError> {
    match span {
        Span::Frames(0) => Err(SettingError::Length { found: span }),
        Span::Millis(ms) if ms <= 0.0 => Err(SettingError::Length { found: span }),
        _ => Ok(span),
    }
}

/// An exposure in grid frames: a whole number in [`EXPOSURE_RANGE`].
pub fn exposure(on: f64) -> Result<u32, SettingError> {
    let r = *EXPOSURE_RANGE.start() as f64..=*EXPOSURE_RANGE.end() as f64;
    if r.contains(&on) && on.fract() == 0.0 {
        Ok(on as u32)
    } else {
        Err(SettingError::Exposure { found: on })
    }
}

/// A spacing weight in [`EASE_RANGE`].
pub fn ease(weight: f64) -> Result<f64, SettingError> {
    if EASE_RANGE.contains(&weight) {
        Ok(weight)
    } else {
        Err(SettingError::Ease { found: weight })
    }
}

/// A grid rate in [`GRID_FPS_RANGE`].
pub fn grid_fps(fps: f64) -> Result<f64, SettingError> {
    if GRID_FPS_RANGE.contains(&fps) {
        Ok(fps)
    } else {
        Err(SettingError::GridFps { found: fps })
    }
}

/// An output frame rate whose frame time is within [`FRAME_TIME_RANGE_S`] (1 to 10 000 fps):
/// what koma writes it can read again.
pub fn out_fps(fps: f64) -> Result<f64, SettingError> {
    if fps.is_finite() && fps > 0.0 && FRAME_TIME_RANGE_S.contains(&(1.0 / fps)) {
        Ok(fps)
    } else {
        Err(SettingError::OutFps { found: fps })
    }
}

/// A rise fraction in [`RISE_FRAC_RANGE`].
pub fn rise_frac(frac: f64) -> Result<f64, SettingError> {
    if RISE_FRAC_RANGE.contains(&frac) {
        Ok(frac)
    } else {
        Err(SettingError::RiseFrac { found: frac })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pipeline::PipelineConfig;

    /// The pipeline's own defaults are these constants.
    #[test]
    fn pipeline_defaults_are_the_named_constants() {
        let d = PipelineConfig::default();
        assert_eq!(d.grid_fps, GRID_FPS);
        assert_eq!(d.on, EXPOSURE);
        assert_eq!(d.ease, EASE);
        assert_eq!(d.keys.min_gap, MIN_GAP);
    }

    #[test]
    fn lengths_are_never_zero() {
        assert!(length(Span::Frames(0)).is_err() && length(Span::Millis(0.0)).is_err());
        assert_eq!(length(Span::Frames(1)), Ok(Span::Frames(1)));
        assert_eq!(length(Span::Millis(0.5)), Ok(Span::Millis(0.5)));
    }

    #[test]
    fn exposure_is_a_whole_number_from_one_to_eight() {
        assert_eq!(exposure(3.0), Ok(3));
        assert!(exposure(0.0).is_err() && exposure(9.0).is_err() && exposure(2.5).is_err());
        assert_eq!(
            exposure(9.0).unwrap_err().to_string(),
            "expected 1 to 8, found 9"
        );
    }
}
