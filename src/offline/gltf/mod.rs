//! `bake --gltf`: a bake written as glTF 2.0 for game engines — the skeleton as a node
//! hierarchy, a skin, a bone mesh ([`mesh`]) and the limited animation on `STEP` samplers,
//! one key per drawing where the channel's value changes; optionally the source take as a
//! second, `LINEAR` animation.
//!
//! Owns: [`Units`] (the unit rule), [`Container`] (`.glb` or `.gltf` by extension),
//! [`build`] (the document and its binary buffer, through the `gltf-json` crate),
//! [`encode`] (the GLB container, or a `.gltf` with the buffer in a `data:` URI) and
//! [`write_file`].
//!
//! Conventions (glTF: metres, right-handed, +Y up, +Z forward):
//! - BVH declares neither unit nor up axis; koma reads it as every common exporter and
//!   Blender's importer do — right-handed and +Y up, so the axes are glTF's already — and
//!   only scales. The scale is `--gltf-scale` (metres per file unit) when given, else
//!   [`Units::guess`]: of metres, centimetres, millimetres, inches and the CMU unit
//!   (1/0.45 inch), the one that makes the figure closest to 1.7 m tall.
//!   The figure is the first joint whose position channels carry it away (and what hangs
//!   from it): a static root node above the hips is not part of it.
//! - The bind pose is the BVH rest pose (offsets, no rotation), except that a joint whose
//!   position channels replace its offset rests where its first frame puts it (its offset
//!   is never shown; Bandai's are metres away from the motion).
//! - Per part (部分アニメ), a joint's channel has a key at each of its part's drawings
//!   where its value changes: the part's first at 0 s, the others at their grid times.
//!   The take's last instant is one more key on the root's channels (holding the last
//!   value), so the clip lasts as long as the take.
//!
//! Invariants: every value written is a finite f32 (else an error, never a panic); key
//! times increase strictly; the binary buffer's views are 4-byte aligned.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::{DQuat, DVec3};
use gltf_json as json;
use json::validation::{Checked::Valid, USize64};
use serde::Serialize;

use crate::bvh::Motion;
use crate::core::timing::Drawing;
use crate::offline::bake::Baked;

pub mod mesh;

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

/// glTF's two containers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Container {
    /// Binary glTF: JSON and buffer in one file.
    Glb,
    /// JSON, the buffer embedded as a base64 `data:` URI (one file, a third larger).
    Gltf,
}

impl Container {
    /// By the file's extension (`.glb`, `.gltf`, any case); `None` for any other.
    pub fn of_path(path: &Path) -> Option<Container> {
        let ext = path.extension()?.to_string_lossy().to_ascii_lowercase();
        match ext.as_str() {
            "glb" => Some(Container::Glb),
            "gltf" => Some(Container::Gltf),
            _ => None,
        }
    }
}

/// What `build` is asked for.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GltfOptions {
    /// Metres per file unit (`--gltf-scale`); `None`: [`Units::guess`].
    pub metres_per_unit: Option<f64>,
    /// Add the source take as a second, `LINEAR` animation (`--gltf-source`).
    pub source: bool,
}

/// What was written, for the command's output and the tests.
#[derive(Debug, Clone, Serialize)]
pub struct GltfSummary {
    pub units: Units,
    pub joints: usize,
    pub drawings: usize,
    /// Channels of the limited animation (a rotation per joint, a translation per joint
    /// with position channels).
    pub channels: usize,
    /// Keys over all of the limited animation's channels.
    pub keys: usize,
    /// Distinct key times of the limited animation.
    pub key_times: usize,
    /// The animation's length (s): the take's.
    pub seconds: f64,
    pub source_animation: bool,
    pub bytes: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    Translation,
    Rotation,
}

/// One animated channel: key times and values (3 or 4 per key).
#[derive(Debug, Clone)]
struct Track {
    node: usize,
    target: Target,
    times: Vec<f32>,
    values: Vec<f32>,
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

    fn width(&self) -> usize {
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
fn metres(v: DVec3, s: f64, joint: &str) -> Result<[f32; 3]> {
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
fn limited_tracks(m: &Motion, b: &Baked, units: &Units) -> Result<Vec<Track>> {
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
fn source_tracks(m: &Motion, units: &Units) -> Result<Vec<Track>> {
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

fn take_seconds(m: &Motion) -> f64 {
    m.frames().saturating_sub(1) as f64 * m.frame_time
}

/// The bind pose: every joint's local translation (file units) — its offset, or its first
/// frame's position where position channels replace the offset.
fn bind_translations(m: &Motion) -> Vec<DVec3> {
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
fn bind_world(m: &Motion, local: &[DVec3]) -> (Vec<DVec3>, Vec<(usize, DVec3)>) {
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
fn travel(m: &Motion, local: &[DVec3]) -> Vec<f64> {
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
fn travels(j: usize, local: &[DVec3], far: &[f64]) -> bool {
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

/// The binary buffer as it is filled, and the views and accessors into it.
struct Buffer<'a> {
    root: &'a mut json::Root,
    bin: Vec<u8>,
}

impl Buffer<'_> {
    fn view(
        &mut self,
        bytes: &[u8],
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::buffer::View> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.root.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: None,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn accessor(
        &mut self,
        bytes: &[u8],
        count: usize,
        component: json::accessor::ComponentType,
        ty: json::accessor::Type,
        bounds: Option<(Vec<f32>, Vec<f32>)>,
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::Accessor> {
        let view = self.view(bytes, target);
        let (min, max) = match bounds {
            Some((lo, hi)) => (Some(json::Value::from(lo)), Some(json::Value::from(hi))),
            None => (None, None),
        };
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(count),
            component_type: Valid(json::accessor::GenericComponentType(component)),
            extensions: None,
            extras: None,
            type_: Valid(ty),
            min,
            max,
            name: None,
            normalized: false,
            sparse: None,
        })
    }

    /// Floats, `width` per element, with their per-component bounds when `bounded`.
    fn floats(
        &mut self,
        v: &[f32],
        width: usize,
        bounded: bool,
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::Accessor> {
        use json::accessor::Type;
        let ty = match width {
            1 => Type::Scalar,
            3 => Type::Vec3,
            4 => Type::Vec4,
            _ => Type::Mat4,
        };
        let bounds = bounded.then(|| {
            let mut lo = vec![f32::INFINITY; width];
            let mut hi = vec![f32::NEG_INFINITY; width];
            for e in v.chunks(width) {
                for (k, &x) in e.iter().enumerate() {
                    lo[k] = lo[k].min(x);
                    hi[k] = hi[k].max(x);
                }
            }
            (lo, hi)
        });
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.accessor(
            &bytes,
            v.len() / width,
            json::accessor::ComponentType::F32,
            ty,
            bounds,
            target,
        )
    }
}

/// An animation of `tracks` with `interpolation`; samplers with the same key times share
/// one input accessor.
fn animation(
    buf: &mut Buffer,
    name: &str,
    tracks: &[Track],
    interpolation: json::animation::Interpolation,
) -> json::Animation {
    let mut inputs: HashMap<Vec<u32>, json::Index<json::Accessor>> = HashMap::new();
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    for t in tracks {
        let bits: Vec<u32> = t.times.iter().map(|x| x.to_bits()).collect();
        let input = match inputs.get(&bits) {
            Some(&i) => i,
            None => {
                let i = buf.floats(&t.times, 1, true, None);
                inputs.insert(bits, i);
                i
            }
        };
        let output = buf.floats(&t.values, t.width(), false, None);
        channels.push(json::animation::Channel {
            sampler: json::Index::new(samplers.len() as u32),
            target: json::animation::Target {
                node: json::Index::new(t.node as u32),
                path: Valid(match t.target {
                    Target::Translation => json::animation::Property::Translation,
                    Target::Rotation => json::animation::Property::Rotation,
                }),
                extensions: None,
                extras: None,
            },
            extensions: None,
            extras: None,
        });
        samplers.push(json::animation::Sampler {
            input,
            interpolation: Valid(interpolation),
            output,
            extensions: None,
            extras: None,
        });
    }
    json::Animation {
        channels,
        samplers,
        name: Some(name.to_string()),
        extensions: None,
        extras: None,
    }
}

/// The glTF document of a bake (`b`, of `m`) and its binary buffer, with what it holds.
/// `take` names the source in the asset's extras.
pub fn build(
    m: &Motion,
    b: &Baked,
    take: &str,
    opts: &GltfOptions,
) -> Result<(json::Root, Vec<u8>, GltfSummary)> {
    let sk = &m.skeleton;
    if sk.joints.is_empty() || m.frames() == 0 {
        bail!("the motion has no joints or no frames: nothing to write");
    }
    let local = bind_translations(m);
    let far = travel(m, &local);
    let (world, ends) = bind_world(m, &local);
    let units = Units::choose(figure_units(m), opts.metres_per_unit)?;
    let s = units.metres_per_unit;
    let mut root = json::Root::default();
    let n = sk.joints.len();
    // Nodes 0..n are the joints in skeleton order (a parent before its children); node n
    // holds the skinned mesh, at the scene's root with no transform as glTF asks.
    for (i, j) in sk.joints.iter().enumerate() {
        let children: Vec<json::Index<json::Node>> = (0..n)
            .filter(|&c| sk.joints[c].parent == Some(i))
            .map(|c| json::Index::new(c as u32))
            .collect();
        root.push(json::Node {
            name: Some(j.name.clone()),
            translation: Some(metres(local[i], s, &j.name)?),
            children: (!children.is_empty()).then_some(children),
            ..Default::default()
        });
    }
    let world_m: Vec<DVec3> = world.iter().map(|w| *w * s).collect();
    let ends_m: Vec<(usize, DVec3)> = ends.iter().map(|&(j, e)| (j, e * s)).collect();
    for p in world_m.iter().chain(ends_m.iter().map(|e| &e.1)) {
        metres(*p, 1.0, "(bind pose)")?;
    }
    // A joint that travels gets no bone from its parent (it could not follow).
    let parents: Vec<Option<usize>> = sk
        .joints
        .iter()
        .enumerate()
        .map(|(j, joint)| joint.parent.filter(|_| !travels(j, &local, &far)))
        .collect();
    let bones = mesh::bone_mesh(&world_m, &parents, &ends_m);

    let limited = limited_tracks(m, b, &units)?;
    let source = opts.source.then(|| source_tracks(m, &units)).transpose()?;

    let mut buf = Buffer {
        root: &mut root,
        bin: Vec::new(),
    };
    use json::buffer::Target as BT;
    let positions: Vec<f32> = bones.positions.iter().flatten().copied().collect();
    let pos = buf.floats(&positions, 3, true, Some(BT::ArrayBuffer));
    let (joint_bytes, joint_type): (Vec<u8>, _) = if n <= 256 {
        (
            bones
                .joints
                .iter()
                .flat_map(|&j| [j as u8, 0, 0, 0])
                .collect(),
            json::accessor::ComponentType::U8,
        )
    } else {
        (
            bones
                .joints
                .iter()
                .flat_map(|&j| [j, 0, 0, 0])
                .flat_map(u16::to_le_bytes)
                .collect(),
            json::accessor::ComponentType::U16,
        )
    };
    let vertices = bones.positions.len();
    let joints_acc = buf.accessor(
        &joint_bytes,
        vertices,
        joint_type,
        json::accessor::Type::Vec4,
        None,
        Some(BT::ArrayBuffer),
    );
    let weights: Vec<f32> = (0..vertices).flat_map(|_| [1.0, 0.0, 0.0, 0.0]).collect();
    let weights_acc = buf.floats(&weights, 4, false, Some(BT::ArrayBuffer));
    // 16-bit indices where they fit, else 32-bit.
    let (bytes, c): (Vec<u8>, _) = if vertices < u16::MAX as usize {
        (
            bones
                .indices
                .iter()
                .flat_map(|&i| (i as u16).to_le_bytes())
                .collect(),
            json::accessor::ComponentType::U16,
        )
    } else {
        (
            bones.indices.iter().flat_map(|i| i.to_le_bytes()).collect(),
            json::accessor::ComponentType::U32,
        )
    };
    let indices = buf.accessor(
        &bytes,
        bones.indices.len(),
        c,
        json::accessor::Type::Scalar,
        None,
        Some(BT::ElementArrayBuffer),
    );
    // Inverse bind matrices: the bind pose has no rotation, so each is a translation by
    // minus the joint's world position (column-major).
    let ibm: Vec<f32> = world_m
        .iter()
        .flat_map(|w| {
            let (x, y, z) = (-w.x as f32, -w.y as f32, -w.z as f32);
            [
                1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, x, y, z, 1.0,
            ]
        })
        .collect();
    let ibm_acc = buf.floats(&ibm, 16, false, None);
    let mut animations = vec![animation(
        &mut buf,
        "limited",
        &limited,
        json::animation::Interpolation::Step,
    )];
    if let Some(src) = &source {
        animations.push(animation(
            &mut buf,
            "source",
            src,
            json::animation::Interpolation::Linear,
        ));
    }
    let mut bin = std::mem::take(&mut buf.bin);
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }

    let mut attributes = std::collections::BTreeMap::new();
    attributes.insert(Valid(json::mesh::Semantic::Positions), pos);
    attributes.insert(Valid(json::mesh::Semantic::Joints(0)), joints_acc);
    attributes.insert(Valid(json::mesh::Semantic::Weights(0)), weights_acc);
    let mesh = root.push(json::Mesh {
        name: Some("bones".into()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            indices: Some(indices),
            material: None,
            mode: Valid(json::mesh::Mode::Triangles),
            targets: None,
            extensions: None,
            extras: None,
        }],
        weights: None,
        extensions: None,
        extras: None,
    });
    let skin = root.push(json::Skin {
        name: Some("skeleton".into()),
        inverse_bind_matrices: Some(ibm_acc),
        joints: (0..n).map(|j| json::Index::new(j as u32)).collect(),
        skeleton: Some(json::Index::new(0)),
        extensions: None,
        extras: None,
    });
    let mesh_node = root.push(json::Node {
        name: Some("bones".into()),
        mesh: Some(mesh),
        skin: Some(skin),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        name: Some(take.to_string()),
        nodes: vec![json::Index::new(0), mesh_node],
        extensions: None,
        extras: None,
    });
    root.scene = Some(scene);
    root.animations = animations;
    root.buffers.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        name: None,
        uri: None,
        extensions: None,
        extras: None,
    });
    let drawings = b.drawings.len();
    let extras = serde_json::json!({
        "koma": {
            "take": take,
            "metres_per_unit": s,
            "unit": units.unit,
            "up": "+Y (as the BVH)",
            "grid_fps": b.grid_fps,
            "drawings": drawings,
        }
    });
    root.asset = json::Asset {
        generator: Some(format!("koma {}", env!("CARGO_PKG_VERSION"))),
        version: "2.0".into(),
        extras: Some(serde_json::value::RawValue::from_string(
            extras.to_string(),
        )?),
        ..Default::default()
    };
    let mut times: Vec<u32> = limited
        .iter()
        .flat_map(|t| t.times.iter().map(|x| x.to_bits()))
        .collect();
    times.sort_unstable();
    times.dedup();
    let summary = GltfSummary {
        units,
        joints: n,
        drawings,
        channels: limited.len(),
        keys: limited.iter().map(|t| t.times.len()).sum(),
        key_times: times.len(),
        seconds: take_seconds(m),
        source_animation: source.is_some(),
        bytes: 0,
    };
    Ok((root, bin, summary))
}

/// The file's bytes in `container`.
pub fn encode(root: &json::Root, bin: &[u8], container: Container) -> Result<Vec<u8>> {
    match container {
        Container::Glb => {
            let mut text = root.to_vec()?;
            while !text.len().is_multiple_of(4) {
                text.push(b' ');
            }
            let total = 12 + 8 + text.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
            let Ok(total32) = u32::try_from(total) else {
                bail!("{total} bytes: more than a GLB can hold (4 GiB); write a shorter take");
            };
            let mut out = Vec::with_capacity(total);
            out.extend_from_slice(b"glTF");
            out.extend_from_slice(&2u32.to_le_bytes());
            out.extend_from_slice(&total32.to_le_bytes());
            out.extend_from_slice(&(text.len() as u32).to_le_bytes());
            out.extend_from_slice(b"JSON");
            out.extend_from_slice(&text);
            if !bin.is_empty() {
                out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
                out.extend_from_slice(b"BIN\0");
                out.extend_from_slice(bin);
            }
            Ok(out)
        }
        Container::Gltf => {
            let mut root = root.clone();
            if let Some(b) = root.buffers.first_mut() {
                b.uri = Some(format!(
                    "data:application/octet-stream;base64,{}",
                    base64(bin)
                ));
            }
            let mut text = root.to_vec_pretty()?;
            text.push(b'\n');
            Ok(text)
        }
    }
}

/// Standard base64 with padding (RFC 4648), for the `data:` URI.
fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// Writes the bake `b` of `m` as glTF to `path` (the container by its extension, `.glb`
/// when it has neither), crash-safely through [`crate::files`].
pub fn write_file(
    path: &Path,
    m: &Motion,
    b: &Baked,
    take: &str,
    opts: &GltfOptions,
) -> Result<GltfSummary> {
    let container = Container::of_path(path).unwrap_or(Container::Glb);
    let (root, bin, mut summary) =
        build(m, b, take, opts).with_context(|| format!("{take}: writing {}", path.display()))?;
    let bytes =
        encode(&root, &bin, container).with_context(|| format!("writing {}", path.display()))?;
    summary.bytes = bytes.len();
    crate::files::write(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o, "{i}");
        }
    }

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
