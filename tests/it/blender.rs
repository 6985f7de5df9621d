//! The baked BVH imports into Blender (its importer is what animators use). Needs the
//! `blender` binary (Debian package `blender`; `.ci/run` installs it and sets
//! `KOMA_REQUIRE_BLENDER=1`, so CI fails rather than skips when it is missing).

use std::process::Command;

use koma::bvh::{self, WriteOptions};
use koma::offline::bake::{bake, BakeOptions};

use crate::common::load;

fn blender() -> Option<&'static str> {
    let ok = Command::new("blender")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some("blender");
    }
    assert!(
        std::env::var_os("KOMA_REQUIRE_BLENDER").is_none(),
        "blender is required (KOMA_REQUIRE_BLENDER is set) but not found"
    );
    crate::common::skip("blender not installed (apt-get install blender)");
    None
}

#[test]
fn baked_bvh_imports_into_blender() {
    let Some(bl) = blender() else { return };
    let m = load("cmu_131_01.bvh");
    let b = bake(&m, &BakeOptions::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("baked.bvh");
    bvh::write_file(&path, &b.motion, WriteOptions { decimals: Some(6) }).unwrap();
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/blender_import_check.py");
    let out = Command::new(bl)
        .args(["-b", "--factory-startup", "--python"])
        .arg(&script)
        .arg("--")
        .arg(&path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("KOMA-BLENDER "))
        .unwrap_or_else(|| {
            panic!(
                "blender did not import the file:\n{text}\n{}",
                String::from_utf8_lossy(&out.stderr)
            )
        });
    let v: Vec<usize> = line
        .split_whitespace()
        .skip(1)
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(v[0], m.skeleton.joints.len(), "bones");
    assert_eq!((v[1], v[2]), (1, m.frames()), "frame range");
    // The pose changes only where koma placed a drawing.
    let changes = (1..b.motion.frames())
        .filter(|&j| b.motion.frame(j) != b.motion.frame(j - 1))
        .count();
    assert_eq!(
        v[3], changes,
        "pose changes seen by Blender vs written by koma"
    );
    assert!(
        changes <= b.drawings.len() && changes * 10 >= b.drawings.len() * 8,
        "{changes} changes for {} drawings",
        b.drawings.len()
    );
}
