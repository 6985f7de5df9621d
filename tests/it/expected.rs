//! Results computed independently (Python, numpy/scipy) in `../shared/data/expected/`:
//! the paper rule's keys and walls, and forward-kinematics world positions.

use koma::core::detect::Rule;
use koma::core::keys::KeyParams;
use koma::core::signal::Span;
use koma::offline::analysis::analyze;
use serde_json::Value;

use crate::common::{load, shared_data, unmatched};

fn expected(name: &str) -> Value {
    let p = shared_data().join("expected").join(name);
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

fn check_keys(bvh: &str, window: usize, lookahead: usize) {
    let exp = expected(&format!(
        "{}.keys-paper-w{window}-k{lookahead}.json",
        bvh.trim_end_matches(".bvh")
    ));
    let m = load(bvh);
    let p = KeyParams {
        rule: Rule::Paper,
        window: Some(Span::Frames(window)),
        lookahead: Some(Span::Frames(lookahead)),
        ..KeyParams::default()
    };
    let a = analyze(&m, &p, None);
    assert_eq!(a.frames as u64, exp["frames"].as_u64().unwrap());
    let ej = exp["joints"].as_array().unwrap();
    let names: Vec<&str> = ej.iter().map(|j| j["name"].as_str().unwrap()).collect();
    let got_names: Vec<&str> = a.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(got_names, names, "joints listed, in file order");
    let list = |v: &Value| -> Vec<usize> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect()
    };
    let mut problems = Vec::new();
    for (e, g) in ej.iter().zip(&a.joints) {
        for (kind, got) in [("keys", &g.keys), ("walls", &g.walls)] {
            let want = list(&e[kind]);
            let missing = unmatched(&want, got, 1);
            let extra = unmatched(got, &want, 1);
            if !missing.is_empty() || !extra.is_empty() {
                problems.push(format!(
                    "{} {kind}: missing {missing:?}, extra {extra:?}",
                    g.name
                ));
            }
        }
    }
    assert!(
        problems.is_empty(),
        "{bvh} w{window} k{lookahead}:\n{}",
        problems.join("\n")
    );
}

#[test]
fn paper_keys_boxing_w10_k5() {
    crate::need_corpus!();
    check_keys("assimp_Boxing_Toes.bvh", 10, 5);
}

#[test]
fn paper_keys_boxing_w20_k10() {
    crate::need_corpus!();
    check_keys("assimp_Boxing_Toes.bvh", 20, 10);
}

#[test]
fn paper_keys_kick_w10_k5() {
    crate::need_corpus!();
    check_keys("bandai_dataset-1_kick_normal_001.bvh", 10, 5);
}

#[test]
fn paper_keys_kick_w20_k10() {
    crate::need_corpus!();
    check_keys("bandai_dataset-1_kick_normal_001.bvh", 20, 10);
}

#[test]
fn forward_kinematics_matches_reference() {
    crate::need_corpus!();
    let mut checked = 0;
    for entry in std::fs::read_dir(shared_data().join("expected")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let Some(stem) = name.strip_suffix(".fk.json") else {
            continue;
        };
        let exp = expected(&name);
        let m = load(&format!("{stem}.bvh"));
        let names: Vec<&str> = exp["joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|j| j.as_str().unwrap())
            .collect();
        let frames = exp["frames"].as_array().unwrap();
        let wp = exp["world_positions"].as_array().unwrap();
        let mut world = Vec::new();
        for (fi, f) in frames.iter().enumerate() {
            let f = f.as_u64().unwrap() as usize;
            let pose = m.skeleton.pose(m.frame(f));
            m.skeleton.world_positions(&pose, &mut world);
            for (ji, jn) in names.iter().enumerate() {
                let j = m
                    .skeleton
                    .find(jn)
                    .unwrap_or_else(|| panic!("{stem}: no joint {jn}"));
                let want = wp[fi][ji].as_array().unwrap();
                for axis in 0..3 {
                    let w = want[axis].as_f64().unwrap();
                    let g = world[j][axis];
                    assert!(
                        (w - g).abs() <= 1e-3,
                        "{stem} frame {f} joint {jn} axis {axis}: want {w}, got {g}"
                    );
                }
            }
        }
        checked += 1;
    }
    assert!(
        checked >= 4,
        "expected at least 4 fk reference files, found {checked}"
    );
}
