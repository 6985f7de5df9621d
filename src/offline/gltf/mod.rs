//! `bake --gltf`: a bake written as glTF 2.0 for game engines — the skeleton as a node
//! hierarchy, a skin, a bone mesh ([`mesh`]) and the limited animation on `STEP` samplers,
//! one key per drawing where the channel's value changes; optionally the source take as a
//! second, `LINEAR` animation.
//!
//! Owns: [`build`] (the document and its binary buffer, through the `gltf-json` crate) and
//! [`write_file`]. Its parts are modules of their own: `figure` (the bind pose, the figure's
//! size and [`Units`], the unit rule), `tracks` (the animations' keys per joint channel),
//! [`mesh`] (the bone mesh) and `container` ([`Container`], `.glb` or `.gltf` by extension,
//! and [`encode`]: the GLB container, or a `.gltf` with the buffer in a `data:` URI).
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

mod container;
mod figure;
pub mod mesh;
mod tracks;

pub use container::{encode, Container};
pub use figure::{figure_size, figure_units, Units, FIGURE_M, UNITS};

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::DVec3;
use gltf_json as json;
use json::validation::{Checked::Valid, USize64};
use serde::Serialize;

use crate::bvh::Motion;
use crate::offline::bake::Baked;
use figure::{bind_translations, bind_world, travel, travels};
use tracks::{limited_tracks, metres, source_tracks, take_seconds, Target, Track};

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
