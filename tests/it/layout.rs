//! The source tree's own rules (issue 34): no module cycle at any depth
//! (`tools/module-cycles.py`), no `#[path]`, and every module file opening with `//!` to say
//! what it owns.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn cycles(src: &Path) -> std::process::Output {
    std::process::Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/module-cycles.py"))
        .arg(src)
        .output()
        .expect("python3 runs")
}

#[test]
fn src_has_no_module_cycle_and_the_checker_finds_one() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let out = cycles(&src);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("0 cycles"), "{text}");
    // The checker itself: two sibling modules that name each other, one through a nested
    // `use` tree, the other through `super::`.
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path();
    std::fs::create_dir_all(s.join("outer")).unwrap();
    std::fs::write(s.join("lib.rs"), "//! x\npub mod outer;\n").unwrap();
    std::fs::write(s.join("outer/mod.rs"), "//! x\npub mod a;\npub mod b;\n").unwrap();
    std::fs::write(
        s.join("outer/a.rs"),
        "//! x\nuse crate::outer::{b::{B, C}};\npub struct A;\n",
    )
    .unwrap();
    std::fs::write(s.join("outer/b.rs"), "//! x\npub fn f(_: super::a::A) {}\n").unwrap();
    let out = cycles(s);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("cycle in crate::outer : a <-> b"), "{text}");
}

#[test]
fn every_module_says_what_it_owns_and_none_is_pulled_in_by_path() {
    let mut files = Vec::new();
    rust_files(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("src"),
        &mut files,
    );
    assert!(files.len() > 50);
    let mut bad = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        if !text.trim_start().starts_with("//!") {
            bad.push(format!("{}: does not open with //!", f.display()));
        }
        if text.lines().any(|l| l.trim_start().starts_with("#[path")) {
            bad.push(format!("{}: #[path]", f.display()));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}
