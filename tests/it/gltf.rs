//! `koma bake --gltf`: the glTF read back by the `gltf` crate — structure, STEP, a key per
//! channel per change, units and axes, per-part key times, the same poses as the limited
//! BVH — the command's and the batch's outputs, and its errors. The independent tools'
//! checks are in `gltf_tools`.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::{DVec3, Quat, Vec3};
use koma::bvh::{self, Motion};
use koma::core::pipeline::PipelineConfig;
use koma::offline::bake::{bake, BakeOptions, Baked};
use koma::offline::gltf::{self, Container, GltfOptions, GltfSummary};
use serde_json::Value;

use crate::common::load;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Bakes `m` with `cfg` and encodes it in `container`.
fn bake_gltf(
    m: &Motion,
    cfg: &PipelineConfig,
    opts: &GltfOptions,
    container: Container,
) -> (Baked, Vec<u8>, GltfSummary) {
    let b = bake(
        m,
        &BakeOptions {
            pipeline: cfg.clone(),
            ..Default::default()
        },
    )
    .unwrap();
    let (root, bin, mut s) = gltf::build(m, &b, "take.bvh", opts).unwrap();
    let bytes = gltf::encode(&root, &bin, container).unwrap();
    s.bytes = bytes.len();
    (b, bytes, s)
}

/// One animated channel as the `gltf` crate reads it.
struct Channel {
    node: usize,
    rotation: bool,
    step: bool,
    times: Vec<f32>,
    values: Vec<Vec<f32>>,
}

impl Channel {
    /// The value at `t` under STEP: the last key at or before `t` (the first before it).
    fn at(&self, t: f32) -> &[f32] {
        let i = self.times.partition_point(|&k| k <= t);
        &self.values[i.saturating_sub(1)]
    }
}

/// What the tests look at in a glTF: nodes and animations, read by the `gltf` crate.
struct Doc {
    names: Vec<String>,
    parent: Vec<Option<usize>>,
    translation: Vec<[f32; 3]>,
    rotation: Vec<[f32; 4]>,
    animations: Vec<(String, Vec<Channel>)>,
    extras: Value,
    skin_joints: usize,
    ibm: Vec<[[f32; 4]; 4]>,
}

fn read(bytes: &[u8]) -> Doc {
    let g = ::gltf::Gltf::from_slice(bytes).expect("the gltf crate reads koma's output");
    let blob = g.blob.clone();
    let buffers: Vec<Vec<u8>> = g
        .buffers()
        .map(|b| match b.source() {
            ::gltf::buffer::Source::Bin => blob.clone().unwrap(),
            ::gltf::buffer::Source::Uri(u) => {
                let data = u.split_once("base64,").expect("a base64 data: URI").1;
                base64_decode(data)
            }
        })
        .collect();
    let get = |b: ::gltf::Buffer| Some(&buffers[b.index()][..]);
    let n = g.nodes().count();
    let mut parent = vec![None; n];
    for node in g.nodes() {
        for c in node.children() {
            parent[c.index()] = Some(node.index());
        }
    }
    let (translation, rotation): (Vec<_>, Vec<_>) = g
        .nodes()
        .map(|node| {
            let (t, r, s) = node.transform().decomposed();
            assert_eq!(s, [1.0; 3], "no scale");
            (t, r)
        })
        .unzip();
    let animations = g
        .animations()
        .map(|a| {
            let ch = a
                .channels()
                .map(|c| {
                    let r = c.reader(get);
                    let times: Vec<f32> = r.read_inputs().unwrap().collect();
                    let values: Vec<Vec<f32>> = match r.read_outputs().unwrap() {
                        ::gltf::animation::util::ReadOutputs::Translations(v) => {
                            v.map(|x| x.to_vec()).collect()
                        }
                        ::gltf::animation::util::ReadOutputs::Rotations(v) => {
                            v.into_f32().map(|x| x.to_vec()).collect()
                        }
                        _ => panic!("koma animates translation and rotation only"),
                    };
                    Channel {
                        node: c.target().node().index(),
                        rotation: c.target().property() == ::gltf::animation::Property::Rotation,
                        step: c.sampler().interpolation() == ::gltf::animation::Interpolation::Step,
                        times,
                        values,
                    }
                })
                .collect();
            (a.name().unwrap_or_default().to_string(), ch)
        })
        .collect();
    let skin = g.skins().next().expect("a skin");
    let ibm = skin
        .reader(get)
        .read_inverse_bind_matrices()
        .unwrap()
        .collect();
    let extras: Value = serde_json::from_str(
        g.document
            .as_json()
            .asset
            .extras
            .as_ref()
            .map_or("null", |r| r.get()),
    )
    .unwrap();
    Doc {
        names: g
            .nodes()
            .map(|x| x.name().unwrap_or_default().to_string())
            .collect(),
        parent,
        translation,
        rotation,
        animations,
        extras,
        skin_joints: skin.joints().count(),
        ibm,
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let s = s.trim_end_matches('=').as_bytes();
    let mut out = Vec::new();
    for c in s.chunks(4) {
        let n = c
            .iter()
            .enumerate()
            .fold(0u32, |n, (i, &x)| n | (val(x) as u32) << (18 - 6 * i));
        out.extend(&n.to_be_bytes()[1..c.len()]);
    }
    out
}

impl Doc {
    /// The joints' world positions (metres) under animation `anim` at time `t`.
    fn world(&self, anim: usize, t: f32, joints: usize) -> Vec<Vec3> {
        let mut tr: Vec<Vec3> = self.translation.iter().map(|&x| Vec3::from(x)).collect();
        let mut rot: Vec<Quat> = self.rotation.iter().map(|&x| Quat::from_array(x)).collect();
        for c in &self.animations[anim].1 {
            let v = c.at(t);
            if c.rotation {
                rot[c.node] = Quat::from_slice(v);
            } else {
                tr[c.node] = Vec3::from_slice(v);
            }
        }
        let mut wp: Vec<Vec3> = Vec::with_capacity(joints);
        let mut wr: Vec<Quat> = Vec::with_capacity(joints);
        for j in 0..joints {
            let (p, q) = match self.parent[j] {
                Some(pa) => (wp[pa] + wr[pa] * tr[j], wr[pa] * rot[j]),
                None => (tr[j], rot[j]),
            };
            wp.push(p);
            wr.push(q);
        }
        wp
    }
}

/// Number of frames of `m` at which joint `j`'s rotation (or its translation, with
/// `rotation` false) differs from the frame before, as glTF's 32-bit floats hold it (the
/// slerped inbetweens' Euler angles wobble by 1e-14° where a joint stands still), plus one
/// for the first: how many keys that channel needs.
fn value_changes(m: &Motion, j: usize, rotation: bool, scale: f64) -> usize {
    let value = |f: usize| -> Vec<f32> {
        let pose = m.skeleton.pose(m.frame(f));
        if rotation {
            let q = pose.rotations[j].normalize();
            let q = if q.w < 0.0 { -q } else { q };
            q.to_array().iter().map(|&x| x as f32).collect()
        } else {
            let t = pose.translations[j] * scale;
            t.to_array().iter().map(|&x| x as f32).collect()
        }
    };
    1 + (1..m.frames())
        .filter(|&f| value(f) != value(f - 1))
        .count()
}

fn metres(m: &Motion, f: usize, s: f64) -> Vec<DVec3> {
    let mut w = Vec::new();
    m.skeleton
        .world_positions(&m.skeleton.pose(m.frame(f)), &mut w);
    w.into_iter().map(|p| p * s).collect()
}

/// The whole structure, STEP everywhere, a key per channel per change, and at every source
/// frame the same joint positions as the limited BVH (same take, same bake), in metres.
fn check_against_the_bvh(m: &Motion, cfg: &PipelineConfig) -> (Baked, Doc, GltfSummary) {
    let (b, bytes, s) = bake_gltf(m, cfg, &GltfOptions::default(), Container::Glb);
    let doc = read(&bytes);
    let n = m.skeleton.joints.len();
    assert_eq!(doc.names.len(), n + 1, "a node per joint and the mesh's");
    let names: Vec<&str> = m.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(
        doc.names[..n]
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        names
    );
    for (j, joint) in m.skeleton.joints.iter().enumerate() {
        assert_eq!(doc.parent[j], joint.parent, "{}", joint.name);
    }
    assert_eq!(doc.skin_joints, n);
    assert_eq!(doc.animations.len(), 1);
    let (name, channels) = &doc.animations[0];
    assert_eq!(name, "limited");
    assert!(channels.iter().all(|c| c.step), "every sampler is STEP");
    let with_position = m
        .skeleton
        .joints
        .iter()
        .filter(|j| j.has_position())
        .count();
    assert_eq!(channels.len(), n + with_position);
    assert_eq!(s.channels, channels.len());
    let end = s.seconds as f32;
    let scale = doc.extras["koma"]["metres_per_unit"].as_f64().unwrap();
    assert_eq!(scale, s.units.metres_per_unit);
    for c in channels {
        let changes = value_changes(&b.motion, c.node, c.rotation, scale);
        // The take's last instant closes the root's channels (the clip's length).
        let closing = usize::from(c.node == 0 && *c.times.last().unwrap() == end && changes > 0);
        assert!(
            c.times.windows(2).all(|w| w[0] < w[1]),
            "times increase strictly"
        );
        assert_eq!(
            c.times.len() - closing,
            changes,
            "{} {}: one key per change of the limited BVH's values",
            names[c.node],
            if c.rotation {
                "rotation"
            } else {
                "translation"
            }
        );
        for &t in &c.times[1..c.times.len() - closing] {
            let g = t as f64 * b.grid_fps;
            assert!(
                (g - g.round()).abs() < 1e-3,
                "key at {t} s is on the {} fps grid",
                b.grid_fps
            );
        }
    }
    let last = channels
        .iter()
        .map(|c| *c.times.last().unwrap())
        .fold(0.0, f32::max);
    assert_eq!(last, end, "the animation lasts as long as the take");
    // Pose by pose against the limited BVH, at every source frame but those within 0.1 ms
    // of a key: there the BVH's clock decides (`.0083333` s is not quite 1/120 s, so its
    // frame 5g comes a hair before grid frame g and still shows the drawing before).
    let mut keys: Vec<f64> = channels
        .iter()
        .flat_map(|c| c.times.iter().map(|&t| t as f64))
        .collect();
    keys.sort_by(f64::total_cmp);
    let mut worst = 0.0f64;
    let mut compared = 0;
    for f in 0..b.motion.frames() {
        let t = f as f64 * m.frame_time;
        let i = keys.partition_point(|&k| k < t);
        let near = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|i| keys.get(i))
            .any(|&k| (k - t).abs() < 1e-4);
        if near && f > 0 {
            continue;
        }
        compared += 1;
        let want = metres(&b.motion, f, scale);
        let got = doc.world(0, t as f32, n);
        for j in 0..n {
            worst = worst.max((want[j] - got[j].as_dvec3()).length());
        }
    }
    assert!(
        compared * 4 >= b.motion.frames() * 3,
        "{compared} of {} frames compared",
        b.motion.frames()
    );
    assert!(
        worst < 1e-4,
        "joint positions differ from the limited BVH's by up to {worst} m"
    );
    (b, doc, s)
}

#[test]
fn the_gltf_crate_reads_the_bundled_take_as_the_limited_bvh() {
    let m = load("cmu_01_01.bvh");
    let (b, doc, s) = check_against_the_bvh(&m, &PipelineConfig::default());
    // One part: the distinct key times are its drawings and the take's end.
    let mut grid: Vec<u64> = b.drawings.iter().map(|d| d.grid_frame).collect();
    grid.dedup();
    assert_eq!(s.key_times, grid.len() + 1);
    assert_eq!(s.drawings, b.drawings.len());
    assert_eq!(s.units.unit, "CMU unit (1/0.45 in)");
    // The inverse bind matrices undo the bind pose: each joint's rest world position.
    let mut world = vec![Vec3::ZERO; m.skeleton.joints.len()];
    for (j, joint) in m.skeleton.joints.iter().enumerate() {
        world[j] = joint.parent.map_or(Vec3::ZERO, |p| world[p]) + Vec3::from(doc.translation[j]);
        let ibm = doc.ibm[j];
        let moved = Vec3::new(ibm[3][0], ibm[3][1], ibm[3][2]);
        assert!((moved + world[j]).length() < 1e-5, "{}", joint.name);
    }
}

#[test]
fn per_part_holds_become_per_channel_key_times() {
    let m = load("cmu_131_01.bvh");
    let cfg = PipelineConfig {
        parts: Some(koma::core::pipeline::PartsFile::load(Path::new("standard")).unwrap()),
        ..Default::default()
    };
    let (b, doc, _) = check_against_the_bvh(&m, &cfg);
    assert!(b.parts.len() > 1);
    let end = (m.frames() - 1) as f64 * m.frame_time;
    let mut distinct = std::collections::BTreeSet::new();
    for c in &doc.animations[0].1 {
        let p = b.parts.of_joint[c.node];
        let grid: Vec<f32> = b
            .drawings
            .iter()
            .filter(|d| d.part == p)
            .map(|d| (d.grid_frame as f64 / b.grid_fps) as f32)
            .collect();
        for &t in &c.times[1..] {
            assert!(
                grid.contains(&t) || t == end as f32,
                "{}: key at {t} s is not a drawing of its part {}",
                doc.names[c.node],
                b.parts.names[p]
            );
        }
        distinct.insert(c.times.iter().map(|t| t.to_bits()).collect::<Vec<_>>());
    }
    assert!(
        distinct.len() > 2,
        "the parts change drawing at different times"
    );
}

/// A 170 cm figure: hips with position channels, a spine and head up, a leg down.
const FIGURE_CM: &str = "HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 50 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 30 0
    }
  }
  JOINT Leg
  {
    OFFSET 10 -90 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 0 20
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04166666666666667
0 90 0 0 0 0 0 0 0 0 0 0
100 90 0 90 0 0 0 0 0 0 0 0
100 90 0 90 0 0 0 0 0 0 0 0
";

#[test]
fn units_become_metres_and_the_axes_stay_right_handed_y_up() {
    let m = bvh::parse(FIGURE_CM, "figure.bvh").unwrap();
    let cfg = PipelineConfig {
        on: 1,
        ..Default::default()
    };
    let (_, bytes, s) = bake_gltf(&m, &cfg, &GltfOptions::default(), Container::Glb);
    assert_eq!((s.units.unit, s.units.metres_per_unit), ("cm", 0.01));
    assert!((s.units.figure_m() - 1.7).abs() < 1e-9, "{:?}", s.units);
    let doc = read(&bytes);
    // Bind pose: offsets in metres; the hips where their first frame puts them.
    assert_eq!(doc.translation[0], [0.0, 0.9, 0.0]);
    assert_eq!(doc.translation[1], [0.0, 0.5, 0.0]);
    assert_eq!(doc.translation[2], [0.1, -0.9, 0.0]);
    assert!(doc.rotation.iter().all(|r| *r == [0.0, 0.0, 0.0, 1.0]));
    // At the second frame the hips are 1 m along +X and turned 90° about +Z
    // (counter-clockwise seen from +Z, right-handed, as in BVH): the spine points along -X.
    let w = doc.world(0, 0.05, 3);
    let close = |a: Vec3, b: Vec3| (a - b).length() < 1e-6;
    assert!(close(w[0], Vec3::new(1.0, 0.9, 0.0)), "{:?}", w[0]);
    assert!(close(w[1], Vec3::new(0.5, 0.9, 0.0)), "{:?}", w[1]);
    assert!(close(w[2], Vec3::new(1.9, 1.0, 0.0)), "{:?}", w[2]);
    let hips = doc.animations[0]
        .1
        .iter()
        .find(|c| c.node == 0 && c.rotation)
        .unwrap();
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let q = hips.at(0.05);
    assert!((q[2] - h).abs() < 1e-6 && (q[3] - h).abs() < 1e-6, "{q:?}");
    // --gltf-scale overrides the guess.
    let (_, bytes, s) = bake_gltf(
        &m,
        &cfg,
        &GltfOptions {
            metres_per_unit: Some(0.001),
            source: false,
        },
        Container::Glb,
    );
    assert_eq!(s.units.unit, "--gltf-scale");
    assert_eq!(read(&bytes).translation[1], [0.0, 0.05, 0.0]);
}

/// Bandai's layout: a static root node, hips that walk 3 m away from it.
#[test]
fn a_static_root_above_travelling_hips_is_not_part_of_the_figure_nor_a_bone() {
    let text = FIGURE_CM
        .replace(
            "ROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n",
            "ROOT Base\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT Hips\n  {\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n",
        )
        .replace("MOTION", "}\nMOTION")
        .replace("\n0 90 0 ", "\n0 0 0 0 0 0 300 90 0 ")
        .replace("\n100 90 0 ", "\n0 0 0 0 0 0 0 90 0 ");
    let m = bvh::parse(&text, "based.bvh").unwrap();
    assert_eq!(m.skeleton.joints.len(), 4);
    assert!((gltf::figure_units(&m) - 170.0).abs() < 1e-9);
    let (_, bytes, s) = bake_gltf(
        &m,
        &PipelineConfig::default(),
        &GltfOptions::default(),
        Container::Glb,
    );
    assert_eq!(s.units.unit, "cm");
    let g = ::gltf::Gltf::from_slice(&bytes).unwrap();
    let mesh = g.meshes().next().unwrap().primitives().next().unwrap();
    // The spine, the leg and the two End Sites; none from the base to the hips.
    assert_eq!(mesh.indices().unwrap().count(), 4 * 24);
}

#[test]
fn the_source_animation_is_linear_with_a_key_per_frame_and_gltf_embeds_its_buffer() {
    let m = load("cmu_131_01.bvh");
    let opts = GltfOptions {
        source: true,
        ..Default::default()
    };
    let (_, bytes, _) = bake_gltf(&m, &PipelineConfig::default(), &opts, Container::Gltf);
    assert!(bytes.starts_with(b"{"), "a .gltf is JSON");
    let doc = read(&bytes);
    assert_eq!(doc.animations.len(), 2);
    let (name, src) = &doc.animations[1];
    assert_eq!(name, "source");
    assert!(src.iter().all(|c| !c.step && c.times.len() == m.frames()));
    let scale = doc.extras["koma"]["metres_per_unit"].as_f64().unwrap();
    for f in [0, 1, m.frames() / 2, m.frames() - 1] {
        let want = metres(&m, f, scale);
        let got = doc.world(1, (f as f64 * m.frame_time) as f32, want.len());
        for (a, b) in want.iter().zip(&got) {
            assert!((*a - b.as_dvec3()).length() < 1e-4, "frame {f}");
        }
    }
}

fn koma() -> Command {
    Command::new(env!("CARGO_BIN_EXE_koma"))
}

fn fails_with(args: &[&str], wanted: &[&str]) {
    let out = koma().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    for w in wanted {
        assert!(err.contains(w), "{args:?}: expected '{w}' in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bad_input_and_bad_options_are_errors_naming_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).display().to_string();
    let take = repo()
        .join("tests/data/cmu_131_01.bvh")
        .display()
        .to_string();
    fails_with(
        &["bake", &take, "-o", &d("a.glb"), "--gltf-scale", "0"],
        &["--gltf-scale", "positive"],
    );
    fails_with(
        &["bake", &take, "-o", &d("a.glb"), "--gltf", &d("b.glb")],
        &["is a glTF already"],
    );
    fails_with(&["bake", &take, "--gltf-source"], &["--gltf OUT.glb"]);
    fails_with(
        &["bake", &take, "-o", &d("no/such/dir/a.glb")],
        &["no/such/dir/a.glb"],
    );
    std::fs::write(d("bad.bvh"), "HIERARCHY\nROOT a\n{\n  OFFSET 0 0\n}\n").unwrap();
    fails_with(
        &["bake", &d("bad.bvh"), "-o", &d("bad.glb")],
        &["bad.bvh:5"],
    );
    // Offsets no 32-bit float holds, whatever the unit.
    let huge = FIGURE_CM.replace("OFFSET 10 -90 0", "OFFSET 1e300 -90 0");
    std::fs::write(d("huge.bvh"), huge).unwrap();
    fails_with(
        &["bake", &d("huge.bvh"), "-o", &d("huge.glb")],
        &["huge.bvh", "32-bit floats"],
    );
    assert!(!dir.path().join("huge.glb").exists());
    assert!(!dir.path().join("bad.glb").exists());
}

#[test]
fn the_command_writes_glb_by_extension_and_beside_a_bvh() {
    let dir = tempfile::tempdir().unwrap();
    let take = repo().join("tests/data/cmu_131_01.bvh");
    let glb = dir.path().join("take.glb");
    let out = koma()
        .arg("bake")
        .arg(&take)
        .arg("-o")
        .arg(&glb)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["output"], Value::Null, "no BVH with -o OUT.glb");
    let bytes = std::fs::read(&glb).unwrap();
    assert_eq!(&bytes[..4], b"glTF");
    assert_eq!(v["gltf"]["bytes"].as_u64(), Some(bytes.len() as u64));
    // With a BVH: both, and the glTF is the same bytes.
    let bvh_out = dir.path().join("take.limited.bvh");
    let glb2 = dir.path().join("beside.glb");
    let out = koma()
        .arg("bake")
        .arg(&take)
        .arg("-o")
        .arg(&bvh_out)
        .arg("--gltf")
        .arg(&glb2)
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(std::fs::read(&glb2).unwrap(), bytes);
    assert!(bvh::read_file(&bvh_out).is_ok());
}

#[test]
fn a_batch_writes_gltf_or_both_the_same_bytes_as_a_single_bake() {
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("lib");
    std::fs::create_dir_all(&lib).unwrap();
    for n in ["cmu_131_01.bvh", "cmu_01_01.bvh"] {
        std::fs::copy(repo().join("tests/data").join(n), lib.join(n)).unwrap();
    }
    let single = dir.path().join("single.glb");
    assert!(koma()
        .arg("bake")
        .arg(lib.join("cmu_131_01.bvh"))
        .arg("-o")
        .arg(&single)
        .output()
        .unwrap()
        .status
        .success());
    for (format, bvh_too) in [("gltf", false), ("both", true)] {
        let out_dir = dir.path().join(format);
        let out = koma()
            .arg("bake")
            .arg(&lib)
            .arg("-o")
            .arg(&out_dir)
            .args(["--format", format, "--jobs", "1"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let glb = out_dir.join("cmu_131_01.limited.glb");
        assert_eq!(
            std::fs::read(&glb).unwrap(),
            std::fs::read(&single).unwrap()
        );
        assert!(out_dir.join("cmu_01_01.limited.glb").is_file());
        assert_eq!(out_dir.join("cmu_131_01.limited.bvh").is_file(), bvh_too);
        let summary: Value =
            serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
        let outputs: Vec<&str> = summary["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["output"].as_str().unwrap())
            .collect();
        let ext = if bvh_too {
            ".limited.bvh"
        } else {
            ".limited.glb"
        };
        assert!(outputs.iter().all(|o| o.ends_with(ext)), "{outputs:?}");
        // Done is done: the second run skips both takes.
        let again = koma()
            .arg("bake")
            .arg(&lib)
            .arg("-o")
            .arg(&out_dir)
            .args(["--format", format, "--skip-existing", "--json"])
            .output()
            .unwrap();
        let s: Value = serde_json::from_slice(&again.stdout).unwrap();
        assert_eq!(s["skipped"], 2, "{format}");
    }
}
