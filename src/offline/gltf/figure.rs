//! The figure a glTF is built on: the bind pose (each joint's rest translation and world
//! position, End Sites too), which joints travel away from their parent over the take, the
//! figure's size, and the unit rule ([`Units`]) that picks metres per file unit from it.
//!
//! Pure: a motion in, numbers out; knows nothing of glTF's JSON or buffers.

use anyhow::{bail, Result};
use glam::DVec3;
use serde::Serialize;

use crate::bvh::Motion;

/// What height a figure is taken to be when its unit is guessed (metres).
pub const FIGURE_M: f64 = 1.7;

/// The units [`Units::guess`] chooses from: name and metres per unit.
pub const UNITS: [(&str, f64); 5] = [
    ("m", 1.0),
    ("cm", 0.01),
    ("mm", 0.001),
    ("in", 0.0254),
    ("CMU unit (1/0.45 in)", 0.0254 / 0.45),
];

/// How file units become metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Units {
    pub metres_per_unit: f64,
    /// The unit's name, or `--gltf-scale` when given.
    pub unit: &'static str,
    /// The figure's size in file units: the largest side of its bind pose's bounding box.
    pub figure_units: f64,
}

impl Units {
    /// The unit that makes a figure of `figure_units` closest to [`FIGURE_M`] (by ratio);
    /// centimetres, BVH's most common unit, when the figure has no size.
    pub fn guess(figure_units: f64) -> Units {
        let unit = |(name, m): (&'static str, f64)| Units {
            metres_per_unit: m,
            unit: name,
            figure_units,
        };
        if !(figure_units > 0.0 && figure_units.is_finite()) {
            return unit(UNITS[1]);
        }
        let off = |m: f64| (figure_units * m / FIGURE_M).ln().abs();
        unit(
            UNITS
                .into_iter()
                .min_by(|a, b| off(a.1).total_cmp(&off(b.1)))
                .unwrap_or(UNITS[1]),
        )
    }

    /// `--gltf-scale` if given (checked), else [`Units::guess`].
    pub fn choose(figure_units: f64, metres_per_unit: Option<f64>) -> Result<Units> {
        match metres_per_unit {
            Some(s) if s > 0.0 && s.is_finite() => Ok(Units {
                metres_per_unit: s,
                unit: "--gltf-scale",
                figure_units,
            }),
            Some(s) => {
                bail!("--gltf-scale: expected metres per file unit, a positive number, found {s}")
            }
            None => Ok(Units::guess(figure_units)),
        }
    }

    /// The figure's size in metres.
    pub fn figure_m(&self) -> f64 {
        self.figure_units * self.metres_per_unit
    }
}

/// The bind pose: every joint's local translation (file units) — its offset, or its first
/// frame's position where position channels replace the offset.
pub(super) fn bind_translations(m: &Motion) -> Vec<DVec3> {
    if m.frames() == 0 {
        return m.skeleton.joints.iter().map(|j| j.offset).collect();
    }
    let pose = m.skeleton.pose(m.frame(0));
    m.skeleton
        .joints
        .iter()
        .enumerate()
        .map(|(i, j)| {
            if j.has_position() {
                pose.translations[i]
            } else {
                j.offset
            }
        })
        .collect()
}

/// The bind pose's world positions (file units) of the joints and of the End Sites.
pub(super) fn bind_world(m: &Motion, local: &[DVec3]) -> (Vec<DVec3>, Vec<(usize, DVec3)>) {
    let mut world: Vec<DVec3> = Vec::with_capacity(local.len());
    let mut ends = Vec::new();
    for (i, j) in m.skeleton.joints.iter().enumerate() {
        let base = j.parent.map_or(DVec3::ZERO, |p| world[p]);
        world.push(base + local[i]);
        if let Some(e) = j.end_site {
            ends.push((i, world[i] + e));
        }
    }
    (world, ends)
}

/// The largest side of the bounding box of `points` (0 for none).
pub fn figure_size(points: impl Iterator<Item = DVec3>) -> f64 {
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for p in points {
        lo = lo.min(p);
        hi = hi.max(p);
    }
    let d = hi - lo;
    if d.is_finite() {
        d.max_element().max(0.0)
    } else {
        0.0
    }
}

/// How far each joint's local translation strays from its bind translation over the take
/// (file units; 0 for a joint without position channels).
pub(super) fn travel(m: &Motion, local: &[DVec3]) -> Vec<f64> {
    let sk = &m.skeleton;
    let mut far = vec![0.0f64; local.len()];
    let moving: Vec<usize> = (0..local.len())
        .filter(|&j| sk.joints[j].has_position())
        .collect();
    if moving.is_empty() {
        return far;
    }
    let mut pose = crate::core::skeleton::Pose::default();
    for f in 0..m.frames() {
        sk.pose_into(m.frame(f), &mut pose);
        for &j in &moving {
            far[j] = far[j].max((pose.translations[j] - local[j]).length());
        }
    }
    far
}

/// Whether joint `j`'s position channels move it more than a tenth of its bind offset: no
/// rigid bone from its parent can follow it (Bandai's hips travel away from a static
/// `joint_Root`; a CMU root travels with no parent at all).
pub(super) fn travels(j: usize, local: &[DVec3], far: &[f64]) -> bool {
    far[j] > 0.1 * local[j].length()
}

/// The points the figure's size is measured on: the first travelling joint and what hangs
/// from it (the whole skeleton when none travels), joints and End Sites.
fn figure_points(m: &Motion, local: &[DVec3], far: &[f64]) -> Vec<usize> {
    let sk = &m.skeleton;
    let Some(body) = (0..local.len()).find(|&j| travels(j, local, far)) else {
        return (0..local.len()).collect();
    };
    let mut inside = vec![false; local.len()];
    for (j, joint) in sk.joints.iter().enumerate() {
        inside[j] = j == body || joint.parent.is_some_and(|p| inside[p]);
    }
    (0..local.len()).filter(|&j| inside[j]).collect()
}

/// The figure's size in file units, as [`Units`] measures it: the largest side of the bind
/// pose's box around the first travelling joint and what hangs from it (joints and End Sites).
pub fn figure_units(m: &Motion) -> f64 {
    let local = bind_translations(m);
    let far = travel(m, &local);
    let (world, ends) = bind_world(m, &local);
    let body = figure_points(m, &local, &far);
    figure_size(
        body.iter()
            .map(|&j| world[j])
            .chain(ends.iter().filter(|e| body.contains(&e.0)).map(|e| e.1)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unit_is_the_one_that_makes_a_person_of_the_figure() {
        let u = |x: f64| Units::guess(x).unit;
        assert_eq!(u(1.8), "m");
        assert_eq!(u(175.0), "cm");
        assert_eq!(u(1650.0), "mm");
        assert_eq!(u(67.0), "in");
        assert_eq!(u(30.0), "CMU unit (1/0.45 in)");
        assert_eq!(u(0.0), "cm");
        assert_eq!(u(f64::NAN), "cm");
        assert!(Units::choose(1.0, Some(0.0)).is_err());
        assert!(Units::choose(1.0, Some(f64::INFINITY)).is_err());
        assert_eq!(Units::choose(10.0, Some(0.5)).unwrap().figure_m(), 5.0);
    }
}
