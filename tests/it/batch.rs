//! `koma bake INPUT… -o OUTDIR`: a library baked in one command — a bad file reported and
//! skipped, resume after an interruption, the same bytes as one-file bakes, and a summary
//! that agrees with `koma score`.

use std::path::{Path, PathBuf};

use assert_cmd::Command;
use serde_json::Value;

use crate::common::{corpus, corpus_dir};

fn koma() -> Command {
    Command::cargo_bin("koma").unwrap()
}

fn summary(out: &Path) -> Value {
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn rows(s: &Value) -> &Vec<Value> {
    s["rows"].as_array().unwrap()
}

fn stem(p: &Path) -> String {
    p.file_stem().unwrap().to_string_lossy().to_string()
}

/// Files under `dir` whose name ends with `suffix`.
fn files_ending(dir: &Path, suffix: &str) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(files_ending(&p, suffix));
        } else if p.to_string_lossy().ends_with(suffix) {
            v.push(p);
        }
    }
    v
}

const MALFORMED: &str = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0\n";

#[test]
fn a_malformed_take_is_reported_and_skipped_and_the_others_are_baked() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("broken.bvh");
    std::fs::write(&bad, MALFORMED).unwrap();
    let out = tmp.path().join("out");
    let run = koma()
        .args(["bake"])
        .arg(corpus_dir())
        .arg(&bad)
        .arg("-o")
        .arg(&out)
        .args(["--jobs", "2", "--report"])
        .assert()
        .failure()
        .get_output()
        .clone();
    let stderr = String::from_utf8_lossy(&run.stderr);
    let n = corpus().len();
    assert!(
        stderr.contains(&format!("1 of {} takes failed", n + 1)),
        "the exit names the count: {stderr}"
    );
    assert!(
        stderr.contains("broken.bvh"),
        "the bad file is named: {stderr}"
    );
    let s = summary(&out);
    assert_eq!(s["takes"], n + 1);
    assert_eq!(s["baked"], n);
    assert_eq!(s["failed"], 1);
    let failed: Vec<&Value> = rows(&s)
        .iter()
        .filter(|r| r["status"] == "failed")
        .collect();
    assert_eq!(failed.len(), 1);
    assert!(failed[0]["input"].as_str().unwrap().ends_with("broken.bvh"));
    assert!(failed[0]["error"]
        .as_str()
        .unwrap()
        .contains("unexpected end of file"));
    for f in corpus() {
        let o = out.join(format!("{}.limited.bvh", stem(&f)));
        assert!(o.is_file(), "{} baked", o.display());
        assert!(out.join(format!("{}.report.json", stem(&f))).is_file());
    }
    assert!(!out.join("broken.limited.bvh").exists());
    let boxing = rows(&s)
        .iter()
        .find(|r| {
            r["input"]
                .as_str()
                .unwrap()
                .ends_with("assimp_Boxing_Toes.bvh")
        })
        .unwrap();
    assert!(
        boxing["warnings"][0]
            .as_str()
            .unwrap()
            .contains("header says Frames"),
        "the reader's warnings are kept: {boxing}"
    );
    // And the take is named where they are counted (it was "1 take(s) read with warnings").
    let said = format!("{}{stderr}", String::from_utf8_lossy(&run.stdout));
    let line = said
        .lines()
        .find(|l| l.contains("assimp_Boxing_Toes.bvh: "))
        .unwrap_or_else(|| panic!("the take with warnings is not named: {said}"));
    assert!(line.contains("header says Frames"), "{line}");
    assert!(files_ending(&out, ".tmp").is_empty(), "no temporary left");
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), n + 2, "a header and a line per take");
    assert!(csv.starts_with("input,output,status,"));
}

#[test]
fn batch_outputs_are_the_bytes_of_one_file_bakes_and_rate_as_koma_score_does() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    koma()
        .args(["bake"])
        .arg(corpus_dir())
        .arg("-o")
        .arg(&out)
        .args(["--jobs", "2", "--report"])
        .assert()
        .success();
    let s = summary(&out);
    assert_eq!(s["baked"], corpus().len());
    for f in corpus() {
        let batch_out = out.join(format!("{}.limited.bvh", stem(&f)));
        let single = tmp.path().join("single.bvh");
        koma()
            .arg("bake")
            .arg(&f)
            .arg("-o")
            .arg(&single)
            .assert()
            .success();
        assert!(
            std::fs::read(&batch_out).unwrap() == std::fs::read(&single).unwrap(),
            "{}: the batch wrote other bytes than `koma bake FILE -o OUT`",
            f.display()
        );
        let scored = koma()
            .args(["score", "--json"])
            .arg(&f)
            .arg(&batch_out)
            .assert()
            .success()
            .get_output()
            .stdout
            .clone();
        let scored: Value = serde_json::from_slice(&scored).unwrap();
        let row = rows(&s)
            .iter()
            .find(|r| {
                r["input"]
                    .as_str()
                    .unwrap()
                    .ends_with(&*f.to_string_lossy())
            })
            .unwrap();
        assert_eq!(
            row["score"],
            scored,
            "{}: summary against koma score",
            f.display()
        );
        assert_eq!(row["stop_ratio"], scored["ratio"]);
        assert_eq!(row["naive_stop_ratio"], 1.0);
        assert_eq!(row["frames"], scored["frames"]);
        assert_eq!(row["seconds"], scored["seconds"]);
        assert_eq!(row["drawings_per_second"], scored["drawings_per_second"]);
        assert_eq!(row["mean_error_deg"], scored["mean_error"]["rotation_deg"]);
        assert_eq!(
            row["naive_mean_error_pct"],
            scored["naive_mean_error"]["shape_pct"]
        );
        let report: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("{}.report.json", stem(&f)))).unwrap(),
        )
        .unwrap();
        assert_eq!(
            report["score"], scored,
            "the per-take report carries the same score"
        );
        let keys: u64 = report["parts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["keys"].as_u64().unwrap())
            .sum();
        assert_eq!(row["keys"], keys);
    }
}

/// Three small takes of the corpus in a tree: `lib/a/…`, `lib/b/…`.
fn small_library(root: &Path) -> Vec<PathBuf> {
    let names = [
        ("a", "bandai_dataset-1_dash_chimpira_001.bvh"),
        ("a", "bandai_dataset-1_run_happy_001.bvh"),
        ("b", "bvhtoolbox_test_mocapbank.bvh"),
    ];
    names
        .iter()
        .map(|(dir, name)| {
            let d = root.join("lib").join(dir);
            std::fs::create_dir_all(&d).unwrap();
            let p = d.join(name);
            std::fs::copy(corpus_dir().join(name), &p).unwrap();
            p
        })
        .collect()
}

#[test]
fn resume_skips_complete_takes_and_redoes_one_left_half_written() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    let lib = small_library(tmp.path());
    let out = tmp.path().join("out");
    koma()
        .arg("bake")
        .arg(tmp.path().join("lib"))
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    // The interruption: one take done (its output marked so a rewrite would show), one never
    // renamed into place (only its temporary is there, cut short).
    let done = out.join("a/bandai_dataset-1_dash_chimpira_001.limited.bvh");
    let expected_done = std::fs::read(&done).unwrap();
    std::fs::write(&done, b"done before the interruption").unwrap();
    let cut = out.join("b/bvhtoolbox_test_mocapbank.limited.bvh");
    let expected_cut = std::fs::read(&cut).unwrap();
    std::fs::remove_file(&cut).unwrap();
    let mut tmp_name = cut.clone().into_os_string();
    tmp_name.push(".tmp");
    std::fs::write(&tmp_name, &expected_cut[..expected_cut.len() / 2]).unwrap();
    std::fs::remove_file(out.join("summary.json")).unwrap();

    koma()
        .arg("bake")
        .arg(tmp.path().join("lib"))
        .arg("-o")
        .arg(&out)
        .arg("--skip-existing")
        .assert()
        .success();
    let s = summary(&out);
    assert_eq!(s["takes"], lib.len());
    assert_eq!(s["skipped"], 2, "the two complete takes are left alone");
    assert_eq!(s["baked"], 1, "the half-written take is done again");
    assert!(
        rows(&s)
            .iter()
            .filter(|r| r["status"] == "skipped")
            .all(|r| r["frames"].is_null()),
        "no earlier summary: a skipped take has no figures"
    );
    let redone = rows(&s).iter().find(|r| r["status"] == "baked").unwrap();
    assert!(redone["output"]
        .as_str()
        .unwrap()
        .ends_with("bvhtoolbox_test_mocapbank.limited.bvh"));
    assert_eq!(
        std::fs::read(&done).unwrap(),
        b"done before the interruption"
    );
    assert!(
        std::fs::read(&cut).unwrap() == expected_cut,
        "redone in full"
    );
    assert!(!Path::new(&tmp_name).exists(), "the temporary was replaced");
    assert_ne!(expected_done.len(), 0);
}

#[test]
fn a_pattern_mirrors_the_tree_under_its_fixed_folders() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    small_library(tmp.path());
    let out = tmp.path().join("out");
    let pattern = tmp.path().join("lib").join("*").join("*.bvh");
    koma()
        .arg("bake")
        .arg(&pattern)
        .arg("-o")
        .arg(format!("{}/", out.display()))
        .assert()
        .success();
    for p in [
        "a/bandai_dataset-1_dash_chimpira_001.limited.bvh",
        "a/bandai_dataset-1_run_happy_001.limited.bvh",
        "b/bvhtoolbox_test_mocapbank.limited.bvh",
    ] {
        assert!(out.join(p).is_file(), "{p}");
    }
    assert_eq!(summary(&out)["baked"], 3);
}

#[test]
fn one_file_into_a_folder_is_a_batch_and_one_file_to_a_file_is_not() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    let f = corpus_dir().join("bandai_dataset-1_dash_chimpira_001.bvh");
    let out = tmp.path().join("out");
    koma()
        .arg("bake")
        .arg(&f)
        .arg("-o")
        .arg(format!("{}/", out.display()))
        .assert()
        .success();
    assert!(out
        .join("bandai_dataset-1_dash_chimpira_001.limited.bvh")
        .is_file());
    assert!(out.join("summary.json").is_file());
    let single = tmp.path().join("one.bvh");
    koma()
        .arg("bake")
        .arg(&f)
        .arg("-o")
        .arg(&single)
        .assert()
        .success();
    assert!(single.is_file());
    assert!(!tmp.path().join("summary.json").exists());
}

#[test]
fn missing_inputs_are_all_reported_before_anything_is_baked() {
    crate::need_corpus!();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let run = koma()
        .arg("bake")
        .arg(corpus_dir())
        .arg(tmp.path().join("no-such-take.bvh"))
        .arg(tmp.path().join("*.nothing"))
        .arg("-o")
        .arg(&out)
        .assert()
        .failure()
        .get_output()
        .clone();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("no such file or folder"), "{stderr}");
    assert!(stderr.contains("matches no file"), "{stderr}");
    assert!(stderr.contains("2 problem(s)"), "{stderr}");
    assert!(files_ending(&out, ".bvh").is_empty(), "nothing baked");
}

#[test]
fn a_stopped_batch_finishes_the_take_in_progress_and_lists_the_rest_as_not_started() {
    crate::need_corpus!();
    use koma::offline::bake::BakeOptions;
    use koma::offline::batch::{self, BatchOptions, Status};
    use std::sync::atomic::{AtomicBool, Ordering};

    let tmp = tempfile::tempdir().unwrap();
    small_library(tmp.path());
    let lib = tmp.path().join("lib");
    let out = tmp.path().join("out");
    let takes = batch::collect(std::slice::from_ref(&lib), &out).unwrap();
    assert_eq!(takes.len(), 3);
    let opts = BatchOptions {
        bake: BakeOptions::default(),
        jobs: 1,
        skip_existing: false,
        reports: false,
        format: batch::Format::Bvh,
        gltf: Default::default(),
    };
    // Stopped (as by Ctrl-C) while the first take is in progress.
    let stop = AtomicBool::new(false);
    let s = batch::run(&takes, &out, &opts, &stop, &|_| {
        stop.store(true, Ordering::Relaxed)
    });
    assert_eq!((s.baked, s.not_started), (1, 2));
    let baked = s.rows.iter().find(|r| r.status == Status::Baked).unwrap();
    assert!(
        baked.input.ends_with("bandai_dataset-1_run_happy_001.bvh"),
        "the biggest take goes first"
    );
    assert_eq!(files_ending(&out, ".limited.bvh").len(), 1);
    s.write(&out).unwrap();
    let before = serde_json::to_value(baked).unwrap();

    koma()
        .arg("bake")
        .arg(&lib)
        .arg("-o")
        .arg(&out)
        .arg("--skip-existing")
        .assert()
        .success();
    let s = summary(&out);
    assert_eq!(
        (s["skipped"].as_u64(), s["baked"].as_u64()),
        (Some(1), Some(2))
    );
    let skipped = rows(&s).iter().find(|r| r["status"] == "skipped").unwrap();
    for k in [
        "frames",
        "keys",
        "stop_ratio",
        "mean_error_deg",
        "score",
        "output",
    ] {
        assert_eq!(
            skipped[k], before[k],
            "{k}: the skipped take keeps the earlier figures"
        );
    }
}

#[test]
fn batch_options_are_refused_where_they_mean_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let f = corpus_dir().join("bandai_dataset-1_dash_chimpira_001.bvh");
    let run = koma()
        .arg("bake")
        .arg(&f)
        .arg("-o")
        .arg(tmp.path().join("one.bvh"))
        .args(["--jobs", "2"])
        .assert()
        .failure()
        .get_output()
        .clone();
    assert!(String::from_utf8_lossy(&run.stderr).contains("are for a batch"));
    let run = koma()
        .arg("bake")
        .arg(&f)
        .arg(&f)
        .arg("-o")
        .arg(tmp.path().join("out"))
        .arg("--report=r.json")
        .assert()
        .failure()
        .get_output()
        .clone();
    assert!(String::from_utf8_lossy(&run.stderr).contains("--report takes no path in a batch"));
    assert!(
        !tmp.path().join("out").exists(),
        "refused before anything is made"
    );
}
