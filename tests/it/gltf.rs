//! `koma bake --gltf`: the glTF read back by the `gltf` crate (structure, STEP, keys per
//! channel, units and axes, the same poses as the limited BVH), and by three independent
//! tools — the Khronos glTF-Validator and three.js's GLTFLoader (Node, `tools/gltf/`) and
//! Blender's glTF importer (`tools/blender_gltf_check.py`). The tools' tests skip visibly
//! when a tool is missing, and fail instead when `KOMA_REQUIRE_GLTF_TOOLS` (or
//! `KOMA_REQUIRE_PEERS`; Blender also `KOMA_REQUIRE_BLENDER`) is set, as `.ci/run` does.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use glam::{DVec3, Quat, Vec3};
use koma::bvh::{self, Motion};
use koma::core::pipeline::PipelineConfig;
use koma::offline::bake::{bake, BakeOptions, Baked, WRITE_OPTIONS};
use koma::offline::gltf::{self, Container, GltfOptions, GltfSummary};
use serde_json::Value;

use crate::common::{corpus, load, skip};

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

// --- The independent tools ---------------------------------------------------------------

/// Whether the glTF tools are required (CI): a missing one is then a failure.
fn required() -> bool {
    std::env::var_os("KOMA_REQUIRE_GLTF_TOOLS").is_some()
        || std::env::var_os("KOMA_REQUIRE_PEERS").is_some()
}

/// `tools/gltf/` when Node and its npm packages are installed there; else a visible skip.
fn node_tools() -> Option<PathBuf> {
    let dir = repo().join("tools/gltf");
    let node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    let packages = ["gltf-validator", "three"].iter().all(|p| {
        dir.join("node_modules")
            .join(p)
            .join("package.json")
            .is_file()
    });
    if node && packages {
        return Some(dir);
    }
    let why = if node {
        "the npm packages gltf-validator and three are not installed (cd tools/gltf && npm ci)"
    } else {
        "node is not installed (Debian: apt-get install nodejs npm)"
    };
    assert!(
        !required(),
        "{why}, and KOMA_REQUIRE_GLTF_TOOLS / KOMA_REQUIRE_PEERS is set"
    );
    skip(why);
    None
}

/// Runs `tools/gltf/<script>` on `files`: one JSON line per file.
fn node(dir: &Path, script: &str, files: &[PathBuf]) -> Vec<Value> {
    let out = Command::new("node")
        .arg(dir.join(script))
        .args(files)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Vec<Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(v.len(), files.len(), "{script}: one line per file");
    v
}

/// A take baked to glTF for the tools: where it is, and what was written.
struct Baked1 {
    take: String,
    glb: PathBuf,
    bvh: PathBuf,
    motion: Motion,
    summary: GltfSummary,
    bvh_bytes: u64,
}

/// Bakes `src` (default settings) to `name.glb` and its limited BVH in `dir`.
fn bake_to(src: &Path, dir: &Path, opts: &GltfOptions, container: Container) -> Baked1 {
    let m = bvh::read_file(src).unwrap();
    let b = bake(&m, &BakeOptions::default()).unwrap();
    let stem = src.file_stem().unwrap().to_string_lossy().to_string();
    let ext = if container == Container::Glb {
        "glb"
    } else {
        "gltf"
    };
    let suffix = if opts.source { ".source" } else { "" };
    let glb = dir.join(format!("{stem}{suffix}.{ext}"));
    let take = src.file_name().unwrap().to_string_lossy().to_string();
    let summary = gltf::write_file(&glb, &m, &b, &take, opts).unwrap();
    let bvh = dir.join(format!("{stem}.limited.bvh"));
    bvh::write_file(&bvh, &b.motion, WRITE_OPTIONS).unwrap();
    Baked1 {
        take,
        glb,
        bvh,
        motion: m,
        summary,
        bvh_bytes: std::fs::metadata(src).unwrap().len(),
    }
}

/// The bundled take in its three forms (`.glb`, `.gltf`, `.glb` with the source).
fn bundled_outputs() -> &'static Vec<Baked1> {
    static OUT: OnceLock<Vec<Baked1>> = OnceLock::new();
    OUT.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("gltf-bundled");
        std::fs::create_dir_all(&dir).unwrap();
        let src = repo().join("tests/data/cmu_01_01.bvh");
        let source = GltfOptions {
            source: true,
            ..Default::default()
        };
        vec![
            bake_to(&src, &dir, &GltfOptions::default(), Container::Glb),
            bake_to(&src, &dir, &GltfOptions::default(), Container::Gltf),
            bake_to(&src, &dir, &source, Container::Glb),
        ]
    })
}

/// Every corpus take baked to `.glb` (once for all the tests here).
fn corpus_outputs() -> &'static Vec<Baked1> {
    static OUT: OnceLock<Vec<Baked1>> = OnceLock::new();
    OUT.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("gltf-corpus");
        std::fs::create_dir_all(&dir).unwrap();
        corpus()
            .iter()
            .map(|p| bake_to(p, &dir, &GltfOptions::default(), Container::Glb))
            .collect()
    })
}

fn validate(outs: &[Baked1]) {
    let Some(dir) = node_tools() else { return };
    let files: Vec<PathBuf> = outs.iter().map(|o| o.glb.clone()).collect();
    for (o, r) in outs.iter().zip(node(&dir, "validate.mjs", &files)) {
        assert_eq!(
            (r["errors"].as_u64(), r["warnings"].as_u64()),
            (Some(0), Some(0)),
            "{}: the glTF-Validator says {}",
            o.glb.display(),
            r["messages"]
        );
        let anims = 1 + u64::from(o.summary.source_animation);
        assert_eq!(r["animations"].as_u64(), Some(anims));
        eprintln!(
            "gltf-validator {}: {} → {} bytes (BVH {} bytes): {} errors, {} warnings, {} infos, {} hints",
            r["validator"], o.take, o.summary.bytes, o.bvh_bytes, r["errors"], r["warnings"], r["infos"], r["hints"]
        );
    }
}

#[test]
fn the_khronos_validator_passes_the_bundled_take_in_every_form() {
    validate(bundled_outputs());
}

#[test]
fn the_khronos_validator_passes_every_corpus_take() {
    crate::need_corpus!();
    validate(corpus_outputs());
}

fn three(outs: &[Baked1]) {
    let Some(dir) = node_tools() else { return };
    let files: Vec<PathBuf> = outs.iter().map(|o| o.glb.clone()).collect();
    for (o, r) in outs.iter().zip(node(&dir, "three_check.mjs", &files)) {
        let what = o.glb.display();
        let bones: Vec<&str> = r["bones"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_str().unwrap())
            .collect();
        let joints: Vec<&str> = o
            .motion
            .skeleton
            .joints
            .iter()
            .map(|j| j.name.as_str())
            .collect();
        assert_eq!(bones, joints, "{what}: three's bones");
        assert_eq!(r["skinned_meshes"], 1, "{what}");
        let clips = r["clips"].as_array().unwrap();
        assert_eq!(clips.len(), 1 + usize::from(o.summary.source_animation));
        let limited = &clips[0];
        assert_eq!(limited["name"], "limited");
        assert_eq!(limited["valid"], true, "{what}");
        let tracks = limited["tracks"].as_u64().unwrap();
        assert_eq!(tracks as usize, o.summary.channels, "{what}");
        assert_eq!(
            limited["interpolations"],
            serde_json::json!({ "InterpolateDiscrete": tracks }),
            "{what}: every track discrete"
        );
        assert_eq!(
            limited["keys"].as_u64(),
            Some(o.summary.keys as u64),
            "{what}"
        );
        assert_eq!(
            limited["key_times"].as_u64(),
            Some(o.summary.key_times as u64),
            "{what}"
        );
        let duration = limited["duration"].as_f64().unwrap();
        assert!(
            (duration - o.summary.seconds).abs() < 1e-3,
            "{what}: {duration} s"
        );
        if let Some(source) = clips.get(1) {
            assert_eq!(source["name"], "source");
            let t = source["tracks"].as_u64().unwrap();
            assert_eq!(
                source["interpolations"],
                serde_json::json!({ "InterpolateLinear": t })
            );
        }
        eprintln!(
            "three r{}: {}: {} bones, clip 'limited' {:.3} s, {} tracks all InterpolateDiscrete, {} keys at {} distinct times",
            r["three"].as_str().unwrap_or("?"), o.take, bones.len(), duration, tracks, limited["keys"], limited["key_times"]
        );
    }
}

#[test]
fn three_js_loads_the_bundled_take_as_discrete_tracks() {
    three(bundled_outputs());
}

#[test]
fn three_js_loads_every_corpus_take_as_discrete_tracks() {
    crate::need_corpus!();
    three(corpus_outputs());
}

/// Blender with numpy in its Python (its glTF importer needs it); else a visible skip.
fn blender() -> bool {
    let ok = Command::new("blender")
        .args(["-b", "--factory-startup", "--python-exit-code", "1"])
        .args(["--python-expr", "import numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            !required() && std::env::var_os("KOMA_REQUIRE_BLENDER").is_none(),
            "blender with numpy is required (KOMA_REQUIRE_*) but missing (Debian: blender python3-numpy)"
        );
        skip("blender or numpy for its Python not installed (Debian: blender python3-numpy)");
    }
    ok
}

fn blender_check(o: &Baked1) {
    let script = repo().join("tools/blender_gltf_check.py");
    let out = Command::new("blender")
        .args(["-b", "--factory-startup", "--python"])
        .arg(&script)
        .arg("--")
        .arg(&o.glb)
        .arg(&o.bvh)
        .arg(o.summary.units.metres_per_unit.to_string())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("KOMA-GLTF "))
        .unwrap_or_else(|| {
            panic!(
                "blender did not import {}:\n{text}\n{}",
                o.glb.display(),
                String::from_utf8_lossy(&out.stderr)
            )
        });
    let r: Value = serde_json::from_str(line).unwrap();
    let what = &o.take;
    assert_eq!(r["error"], Value::Null, "{what}: {r}");
    let mut bones: Vec<&str> = r["bones"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_str().unwrap())
        .collect();
    let mut joints: Vec<&str> = o
        .motion
        .skeleton
        .joints
        .iter()
        .map(|j| j.name.as_str())
        .collect();
    bones.sort();
    joints.sort();
    assert_eq!(
        bones, joints,
        "{what}: the armature's bones are the take's joints"
    );
    assert_eq!(
        r["interpolations"],
        serde_json::json!(["CONSTANT"]),
        "{what}"
    );
    let key_times = r["key_times"].as_u64().unwrap() as usize;
    assert_eq!(key_times, o.summary.key_times, "{what}");
    assert!(
        key_times.abs_diff(o.summary.drawings) <= 1,
        "{what}: {key_times} key times for {} drawings",
        o.summary.drawings
    );
    let seconds = r["action_seconds"].as_f64().unwrap();
    assert!(
        (seconds - o.summary.seconds).abs() < 1e-3,
        "{what}: the action lasts {seconds} s, the take {} s",
        o.summary.seconds
    );
    assert_eq!(r["bvh_frames"].as_u64(), Some(o.motion.frames() as u64));
    let holds = r["holds"].as_u64().unwrap() as usize;
    assert!(
        holds + 2 >= key_times,
        "{what}: {holds} holds compared of {key_times}"
    );
    assert_eq!(r["bones_compared"].as_u64(), Some(joints.len() as u64));
    let err = r["max_error_m"].as_f64().unwrap();
    assert!(
        err < 1e-3,
        "{what}: bones {err} m from the limited BVH's: {}",
        r["worst"]
    );
    eprintln!(
        "blender: {what}: {} bones, all CONSTANT, {key_times} key times for {} drawings, action {seconds:.4} s (take {:.4} s), {holds} holds compared, max {:.2e} m / mean {:.2e} m from the limited BVH",
        bones.len(), o.summary.drawings, o.summary.seconds, err, r["mean_error_m"].as_f64().unwrap_or(f64::NAN)
    );
}

#[test]
fn blender_imports_the_bundled_take_as_its_limited_bvh() {
    if !blender() {
        return;
    }
    blender_check(&bundled_outputs()[0]);
}

/// A 30 fps Bandai take and the 100 fps boxer (the bundled test is the 120 fps CMU one).
#[test]
fn blender_imports_corpus_takes_at_30_and_100_fps_as_their_limited_bvh() {
    crate::need_corpus!();
    if !blender() {
        return;
    }
    for name in [
        "bandai_dataset-1_punch_normal_001.bvh",
        "assimp_Boxing_Toes.bvh",
    ] {
        let o = corpus_outputs()
            .iter()
            .find(|o| o.take == name)
            .unwrap_or_else(|| panic!("{name} in the corpus"));
        blender_check(o);
    }
}
