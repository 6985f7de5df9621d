//! Drivers over a whole file, with no sockets: they push a [`Motion`](crate::bvh::Motion)
//! through the core and collect what comes out.
//!
//! - [`analysis`]: the keys of a file (and the speed curves behind them).
//! - [`batch`]: a library of takes baked on a pool of workers, crash-safe, with a summary.
//! - [`bake`]: a file baked to limited animation, its report and the comparison with naive
//!   stepping.
//! - [`gltf`]: `bake --gltf`, a bake as glTF 2.0 (skeleton, skin, bone mesh, `STEP`
//!   animation) for game engines.
//! - [`html`]: `bake --html`, the previs page of a take with its data embedded.
//! - [`plot`]: SVG figures of speed curves and timing.
//! - [`score`]: `koma score`, a limited animation rated at the source's stops against naive
//!   stepping.

pub mod analysis;
pub mod bake;
pub mod batch;
pub mod gltf;
pub mod html;
pub mod plot;
pub mod score;
