//! `koma bake --gltf` checked by independent tools: the Khronos glTF-Validator and
//! three.js's GLTFLoader (Node, `tools/gltf/`: `npm ci` there installs them) and Blender's
//! glTF importer (`tools/blender_gltf_check.py`, against Blender's BVH importer). Each test
//! skips visibly when its tool is missing, and fails instead when
//! `KOMA_REQUIRE_GLTF_TOOLS` (or `KOMA_REQUIRE_PEERS`; Blender also `KOMA_REQUIRE_BLENDER`)
//! is set, as `.ci/run` does. Each passing test prints its figures (sizes, the tools'
//! counts) on stderr: `cargo test --release --test it gltf_tools -- --nocapture`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use koma::bvh::{self, Motion};
use koma::offline::bake::{bake, BakeOptions, WRITE_OPTIONS};
use koma::offline::gltf::{self, Container, GltfOptions, GltfSummary};
use serde_json::Value;

use crate::common::{corpus, skip};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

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
