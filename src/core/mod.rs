//! The kernel: synchronous, deterministic, no sockets, no clocks and no files (time is data
//! carried by frames). Nothing here depends on a driver (`offline`, `daemon`, `cli`).
//!
//! - [`skeleton`]: joints, channel layout, poses, Euler ↔ quaternion, forward kinematics.
//! - [`signal`]: per-joint speed and the low-pass filters behind one small trait.
//! - [`detect`]: the streaming key/wall detector over a lookahead ring buffer.
//! - [`lanes`]: the joint keyer's lanes as one bank — every joint's filter and detector
//!   state struct-of-arrays, so a frame touches a few contiguous rows.
//! - [`keys`]: key-detection settings and their resolution for one stream's frame time.
//! - [`parts`]: which joints move together (部分アニメ) and per-key timing overrides.
//! - [`timing`]: the drawing grid, spacing (tsume) and the streaming slot planner.
//! - [`pipeline`]: one performer's state machine — frames in; joint keys, part keys and
//!   drawings out — with per-part animation and timing overrides.
//! - [`sampling`]: the pose at a source time over any frame source, and the frames that
//!   held drawings make (one implementation for the bake and the live stream).
//! - [`settings`]: every default as a named constant and the one check of each bounded
//!   value (for the command line, the TOML configuration and live control).
//! - [`stops`]: where a part stops — two views, four time scales, the batch rule (the judge
//!   of `koma score`) and the streaming finder the pipeline keys on.
//! - [`stream`]: a live stream's core — pose history and the limited output, frame by frame.

pub mod detect;
pub mod keys;
pub mod lanes;
pub mod parts;
pub mod pipeline;
pub mod sampling;
pub mod settings;
pub mod signal;
pub mod skeleton;
pub mod stops;
pub mod stream;
pub mod timing;
