//! The animations' tracks: for each joint a rotation track (and a translation track where it
//! has position channels), keyed at each of its part's drawings where the value changes
//! ([`limited_tracks`], the `STEP` animation) or at every source frame ([`source_tracks`],
//! the optional `LINEAR` one); values as glTF's f32 in metres.

use anyhow::{bail, Result};
use glam::{DQuat, DVec3};

use super::figure::Units;
use crate::bvh::Motion;
use crate::core::timing::Drawing;
use crate::offline::bake::Baked;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Target {
    Translation,
    Rotation,
}

/// One animated channel: key times and values (3 or 4 per key).
#[derive(Debug, Clone)]
pub(super) struct Track {
    pub(super) node: usize,
    pub(super) target: Target,
    pub(super) times: Vec<f32>,
    pub(super) values: Vec<f32>,
}

impl Track {
    fn new(node: usize, target: Target) -> Track {
        Track {
            node,
            target,
            times: Vec::new(),
            values: Vec::new(),
        }
    }

    pub(super) fn width(&self) -> usize {
        match self.target {
            Target::Translation => 3,
            Target::Rotation => 4,
        }
    }

    fn last(&self) -> Option<&[f32]> {
        let w = self.width();
        (!self.times.is_empty()).then(|| &self.values[self.values.len() - w..])
    }

    fn push(&mut self, t: f32, v: &[f32]) {
        self.times.push(t);
        self.values.extend_from_slice(v);
    }

    /// A key only where the value differs from the last key's.
    fn push_if_changed(&mut self, t: f32, v: &[f32]) {
        if self.last() != Some(v) {
            self.push(t, v);
        }
    }
}

/// A translation in metres as f32, or an error naming the joint.
pub(super) fn metres(v: DVec3, s: f64, joint: &str) -> Result<[f32; 3]> {
    let out = [(v.x * s) as f32, (v.y * s) as f32, (v.z * s) as f32];
    if out.iter().all(|x| x.is_finite()) {
        Ok(out)
    } else {
        bail!("joint '{joint}': a position of {v} file units does not fit glTF's 32-bit floats")
    }
}

/// A rotation as a unit f32 quaternion, on the same side as `prev` (q and −q are one
/// rotation; the nearer keeps LINEAR curves short and STEP keys comparable).
fn quat(q: DQuat, prev: Option<&[f32]>) -> [f32; 4] {
    let q = q.normalize();
    let q = match prev {
        Some(p)
            if q.dot(DQuat::from_xyzw(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
                p[3] as f64,
            )) < 0.0 =>
        {
            -q
        }
        _ => q,
    };
    [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
}

/// Each part's drawings in grid order, the last of several at one grid frame kept (as the
/// BVH bake composes them).
fn drawings_by_part(drawings: &[Drawing], parts: usize) -> Vec<Vec<Drawing>> {
    let mut per: Vec<Vec<Drawing>> = vec![Vec::new(); parts];
    for d in drawings {
        if let Some(v) = per.get_mut(d.part) {
            v.push(*d);
        }
    }
    for v in &mut per {
        v.sort_by_key(|d| d.grid_frame);
        let mut kept: Vec<Drawing> = Vec::with_capacity(v.len());
        for d in v.drain(..) {
            match kept.last_mut() {
                Some(l) if l.grid_frame == d.grid_frame => *l = d,
                _ => kept.push(d),
            }
        }
        *v = kept;
    }
    per
}

/// One rotation track per joint and a translation track per joint with position channels,
/// in joint order (rotation first).
fn empty_tracks(m: &Motion) -> Vec<Track> {
    let mut v = Vec::new();
    for (j, joint) in m.skeleton.joints.iter().enumerate() {
        v.push(Track::new(j, Target::Rotation));
        if joint.has_position() {
            v.push(Track::new(j, Target::Translation));
        }
    }
    v
}

/// The limited animation's tracks.
pub(super) fn limited_tracks(m: &Motion, b: &Baked, units: &Units) -> Result<Vec<Track>> {
    let sk = &m.skeleton;
    let s = units.metres_per_unit;
    let mut tracks = empty_tracks(m);
    let index: Vec<(usize, Option<usize>)> = {
        let mut idx = vec![(0, None); sk.joints.len()];
        for (i, t) in tracks.iter().enumerate() {
            match t.target {
                Target::Rotation => idx[t.node].0 = i,
                Target::Translation => idx[t.node].1 = Some(i),
            }
        }
        idx
    };
    let mut values = Vec::new();
    for (p, list) in drawings_by_part(&b.drawings, b.parts.len())
        .iter()
        .enumerate()
    {
        let joints = b.parts.joints(p);
        // A part without drawings shows its first frame throughout.
        let keys: Vec<(f64, f64)> = if list.is_empty() {
            vec![(0.0, 0.0)]
        } else {
            list.iter()
                .enumerate()
                .map(|(i, d)| {
                    let t = if i == 0 {
                        0.0
                    } else {
                        d.grid_frame as f64 / b.grid_fps
                    };
                    (t, d.source_time)
                })
                .collect()
        };
        for (t, source_time) in keys {
            m.values_at(source_time, &mut values);
            let pose = sk.pose(&values);
            for &j in &joints {
                let (ri, ti) = index[j];
                let q = quat(pose.rotations[j], tracks[ri].last());
                tracks[ri].push_if_changed(t as f32, &q);
                if let Some(ti) = ti {
                    let v = metres(pose.translations[j], s, &sk.joints[j].name)?;
                    tracks[ti].push_if_changed(t as f32, &v);
                }
            }
        }
    }
    let end = take_seconds(m) as f32;
    let last = tracks
        .iter()
        .filter_map(|t| t.times.last().copied())
        .fold(0.0f32, f32::max);
    if end > last {
        for t in tracks.iter_mut().filter(|t| t.node == 0) {
            let v = t.last().map(<[f32]>::to_vec).unwrap_or_default();
            t.push(end, &v);
        }
    }
    Ok(tracks)
}

/// The source take's tracks: every channel at every frame.
pub(super) fn source_tracks(m: &Motion, units: &Units) -> Result<Vec<Track>> {
    let sk = &m.skeleton;
    let mut tracks = empty_tracks(m);
    for f in 0..m.frames() {
        let t = (f as f64 * m.frame_time) as f32;
        if f > 0 && tracks[0].times.last().is_some_and(|&l| l >= t) {
            bail!("frame {f}: its time ({t} s) cannot be told from the frame before it in glTF's 32-bit times");
        }
        let pose = sk.pose(m.frame(f));
        for tr in tracks.iter_mut() {
            let j = tr.node;
            match tr.target {
                Target::Rotation => {
                    let q = quat(pose.rotations[j], tr.last());
                    tr.push(t, &q);
                }
                Target::Translation => {
                    let v = metres(
                        pose.translations[j],
                        units.metres_per_unit,
                        &sk.joints[j].name,
                    )?;
                    tr.push(t, &v);
                }
            }
        }
    }
    Ok(tracks)
}

pub(super) fn take_seconds(m: &Motion) -> f64 {
    m.frames().saturating_sub(1) as f64 * m.frame_time
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawings_of_a_part_are_in_grid_order_and_the_last_at_a_frame_wins() {
        use crate::core::timing::DrawingKind;
        let d = |part, g, t| Drawing {
            part,
            grid_frame: g,
            source_time: t,
            kind: DrawingKind::Inbetween,
        };
        let per = drawings_by_part(
            &[
                d(0, 3, 0.1),
                d(1, 0, 0.0),
                d(0, 0, 0.0),
                d(0, 3, 0.2),
                d(7, 0, 0.0),
            ],
            2,
        );
        assert_eq!(
            per[0]
                .iter()
                .map(|x| (x.grid_frame, x.source_time))
                .collect::<Vec<_>>(),
            [(0, 0.0), (3, 0.2)]
        );
        assert_eq!(per[1].len(), 1);
    }
}
