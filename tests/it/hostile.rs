//! Hostile files, round three (issue 33, the file side): device and FIFO outputs written in
//! place, extreme `Frame Time:` values, unbounded or endless inputs, the previs page's
//! embedded JSON, colliding outputs and zero-frame files. Each a clear error naming the file
//! (and line), exit code 1, never a panic, nothing written that should not be.

use std::ffi::CString;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

use assert_cmd::Command;

use crate::common::bundled;

fn koma() -> Command {
    let mut c = Command::cargo_bin("koma").unwrap();
    // Whatever goes wrong, no test waits forever.
    c.timeout(Duration::from_secs(120));
    c
}

fn stderr_of(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn mkfifo(p: &Path) {
    let c = CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
}

/// Reads a FIFO to its end on a thread; the text arrives on the channel (never, if nothing
/// opens the FIFO for writing: the thread is then left blocked, and the test fails on the
/// channel's timeout).
fn drain(p: &Path) -> mpsc::Receiver<Vec<u8>> {
    let (tx, rx) = mpsc::channel();
    let p = p.to_path_buf();
    std::thread::spawn(move || {
        if let Ok(b) = std::fs::read(&p) {
            let _ = tx.send(b);
        }
    });
    rx
}

/// A small file: two joints, `frames` frame lines, the given `Frame Time:` text (`Frames:` on line 17, `Frame Time:` on 18).
fn small(frame_time: &str, frames: usize) -> String {
    let mut s = String::from(
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT Arm\n  {\n    OFFSET 0 10 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    End Site\n    {\n      OFFSET 0 5 0\n    }\n  }\n}\nMOTION\n",
    );
    s.push_str(&format!("Frames: {frames}\nFrame Time: {frame_time}\n"));
    for f in 0..frames {
        let a = 40.0 * (f as f64 * 0.05).sin();
        s.push_str(&format!("0 0 0 {a:.4} 0 0 {:.4} 0 0\n", 2.0 * a));
    }
    s
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Item 1: the writer's decision on `/dev/null` itself (nothing is written to it): a
/// character device is written in place, never replaced by a renamed temporary.
#[test]
fn a_character_device_is_written_in_place() {
    let meta = std::fs::metadata("/dev/null").unwrap();
    assert!(meta.file_type().is_char_device());
    assert!(koma::files::in_place(&meta).unwrap());
    let dir = tempfile::tempdir().unwrap();
    let f = write(dir.path(), "f", "x");
    assert!(!koma::files::in_place(&std::fs::metadata(&f).unwrap()).unwrap());
    let e = koma::files::in_place(&std::fs::metadata(dir.path()).unwrap()).unwrap_err();
    assert!(e.to_string().contains("a directory"), "{e}");
}

/// Item 1, end to end: `-o`, `--html` and `--report` aimed at FIFOs write into them (a reader
/// on each) and leave them FIFOs.
#[test]
fn bake_into_fifos_writes_in_place() {
    let dir = tempfile::tempdir().unwrap();
    let (o, h, r) = (
        dir.path().join("o.fifo"),
        dir.path().join("h.fifo"),
        dir.path().join("r.fifo"),
    );
    for p in [&o, &h, &r] {
        mkfifo(p);
    }
    let (ro, rh, rr) = (drain(&o), drain(&h), drain(&r));
    let src = write(dir.path(), "take.bvh", &small("0.01", 120));
    let out = koma()
        .arg("bake")
        .arg(&src)
        .arg("-o")
        .arg(&o)
        .arg("--html")
        .arg(&h)
        .arg("--report")
        .arg(&r)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let t = Duration::from_secs(30);
    let bvh = ro
        .recv_timeout(t)
        .expect("the BVH arrives through the FIFO");
    let m = koma::bvh::parse_bytes(&bvh, "o.fifo").unwrap();
    assert_eq!(m.frames(), 120);
    let page = String::from_utf8(rh.recv_timeout(t).unwrap()).unwrap();
    assert!(page.contains("koma-data"));
    let report: serde_json::Value = serde_json::from_slice(&rr.recv_timeout(t).unwrap()).unwrap();
    assert!(report["drawings"].is_array());
    for p in [&o, &h, &r] {
        let ft = std::fs::symlink_metadata(p).unwrap().file_type();
        assert!(ft.is_fifo(), "{} is still a FIFO", p.display());
        assert!(!PathBuf::from(format!("{}.tmp", p.display())).exists());
    }
}

/// Item 2: a `Frame Time:` outside 0.1 ms … 1 s is refused by every command that reads a
/// file, naming the file and its line, before anything is sized from it.
#[test]
fn extreme_frame_times_are_clear_errors_in_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("t.svg");
    let o = dir.path().join("o.bvh");
    for ft in [
        "1e6", "1e-300", "5e-324", "1e-9", "NaN", "inf", "0", "-0.01", "1.5",
    ] {
        let p = write(dir.path(), "take.bvh", &small(ft, 240));
        let runs: Vec<Vec<std::ffi::OsString>> = vec![
            vec![
                "bake".into(),
                p.clone().into(),
                "-o".into(),
                o.clone().into(),
            ],
            vec!["score".into(), p.clone().into(), p.clone().into()],
            vec!["keys".into(), p.clone().into()],
            vec![
                "plot".into(),
                p.clone().into(),
                "--joint".into(),
                "Arm".into(),
                "--view".into(),
                "timing".into(),
                "-o".into(),
                svg.clone().into(),
            ],
            vec![
                "bake".into(),
                "--live".into(),
                "250ms".into(),
                p.clone().into(),
                "-o".into(),
                o.clone().into(),
            ],
            vec![
                "bake".into(),
                "--out-fps".into(),
                "24".into(),
                p.clone().into(),
                "-o".into(),
                o.clone().into(),
            ],
        ];
        for args in runs {
            let out = koma().args(&args).output().unwrap();
            let e = stderr_of(&out);
            assert_eq!(out.status.code(), Some(1), "{ft} {args:?}: {e}");
            assert!(
                e.contains(&format!(
                    "take.bvh:18: Frame Time {ft} s is outside 0.0001–1 s"
                )),
                "{ft} {args:?}: {e}"
            );
            assert!(!e.contains("panicked"), "{e}");
            assert!(!o.exists() && !svg.exists(), "nothing written");
        }
    }
}

/// Item 2, in a batch: the bad take fails alone; the good one and summary.json are written.
#[test]
fn an_extreme_frame_time_fails_alone_in_a_batch() {
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.bvh", &small("0.01", 240));
    let bad = write(dir.path(), "bad.bvh", &small("1e6", 240));
    let out_dir = dir.path().join("out");
    let out = koma()
        .arg("bake")
        .arg(&good)
        .arg(&bad)
        .arg("-o")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", stderr_of(&out));
    assert!(stderr_of(&out).contains("1 of 2 takes failed"));
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["baked"], 1);
    assert_eq!(s["failed"], 1);
    assert!(out_dir.join("good.limited.bvh").is_file());
    assert!(!out_dir.join("bad.limited.bvh").exists());
}

/// Item 3: a FIFO as the input fails at once (it used to wait for a writer forever), and so
/// does an endless device.
#[test]
fn a_fifo_or_a_device_as_input_fails_fast() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("in.bvh");
    mkfifo(&fifo);
    for input in [fifo.as_path(), Path::new("/dev/zero")] {
        let out = koma()
            .timeout(Duration::from_secs(20))
            .arg("keys")
            .arg(input)
            .output()
            .unwrap();
        let e = stderr_of(&out);
        assert_eq!(out.status.code(), Some(1), "{}: {e}", input.display());
        assert!(
            e.contains(&format!("{}: not a regular file", input.display())),
            "{e}"
        );
    }
}

/// Item 3: a file over the size cap is refused before it is read (a sparse file: no disk).
#[test]
fn a_file_over_the_cap_is_refused_unread() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.bvh");
    let f = std::fs::File::create(&p).unwrap();
    f.set_len(koma::files::MAX_INPUT_BYTES + 1).unwrap();
    let e = koma::bvh::read_file(&p).unwrap_err().to_string();
    assert!(e.contains("huge.bvh: 2147483649 bytes"), "{e}");
    assert!(e.contains("more than the 2 GiB"), "{e}");
}

/// Item 3: a frame line stops being read at one value past the channel count; the error names
/// the line (a 50 MB line, once read whole into 8 bytes a value).
#[test]
fn an_overlong_frame_line_stops_at_the_channel_count() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = small("0.01", 3);
    s.reserve(50 << 20);
    for _ in 0..(25 << 20) {
        s.push_str("0 ");
    }
    s.push('\n');
    let p = write(dir.path(), "take.bvh", &s);
    drop(s);
    let out = koma().arg("keys").arg(&p).output().unwrap();
    let e = stderr_of(&out);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(
        e.contains("take.bvh:22: frame 3 has more than 9 values (one per channel)"),
        "{e}"
    );
}

/// Item 4: a joint and a file name that would end or comment out the page's script are
/// escaped in the embedded JSON (`<`, `>`, `&` as `\u003c` …), which still parses back.
#[test]
fn script_tags_in_names_do_not_break_the_page() {
    let dir = tempfile::tempdir().unwrap();
    let evil = "</script><!--<script>&";
    let text = small("0.01", 120).replace("JOINT Arm", &format!("JOINT Arm{evil}"));
    let p = write(dir.path(), "t<!--<script>.bvh", &text);
    let page = dir.path().join("page.html");
    let out = koma()
        .arg("bake")
        .arg(&p)
        .arg("-o")
        .arg(dir.path().join("o.bvh"))
        .arg("--html")
        .arg(&page)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let html = std::fs::read_to_string(&page).unwrap();
    let tag = "id=\"koma-data\">";
    let start = html.find(tag).unwrap() + tag.len();
    let end = start + html[start..].find("</script>").unwrap();
    let data = &html[start..end];
    assert!(
        !data.contains('<') && !data.contains('>') && !data.contains('&'),
        "no raw < > & in the data"
    );
    let v: serde_json::Value = serde_json::from_str(data).unwrap();
    let all = v.to_string();
    assert!(
        all.contains(&format!("Arm{evil}")),
        "the joint name parses back"
    );
    assert!(all.contains("t<!--<script>"), "the stream name parses back");
    // The viewer script follows the data, whole.
    assert!(html[end..].contains("<script>\n"));
}

/// Item 5: the one-file outputs must be three distinct files, however spelt; refused before
/// anything is written.
#[test]
fn colliding_outputs_are_refused_before_writing() {
    let dir = tempfile::tempdir().unwrap();
    let src = write(dir.path(), "take.bvh", &small("0.01", 60));
    let d = dir.path().display().to_string();
    let x = format!("{d}/x.out");
    let x2 = format!("{d}/./sub/../x.out");
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    let other = format!("{d}/o.bvh");
    let cases: [&[&str]; 4] = [
        &["-o", &x, "--report", &x2],
        &["-o", &x, "--html", &x],
        &["-o", &other, "--report", &x, "--html", &x2],
        &["-o", &x2, "--html", &x],
    ];
    for args in cases {
        let out = koma().arg("bake").arg(&src).args(args).output().unwrap();
        let e = stderr_of(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {e}");
        assert!(e.contains("are the same file"), "{args:?}: {e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "nothing written: {left:?}");
    }
    // An existing file named two ways is the same file too.
    std::fs::write(&x, "old").unwrap();
    let out = koma()
        .arg("bake")
        .arg(&src)
        .args(["-o", &x2, "--report", &x])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(std::fs::read_to_string(&x).unwrap(), "old");
}

/// Item 6: a file with no frames is a clear error in every command, naming its `Frames:`
/// line, and leaves no output behind.
#[test]
fn zero_frames_are_a_clear_error_in_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "take.bvh", &small("0.01", 0));
    let good = bundled();
    let o = dir.path().join("o.bvh");
    let svg = dir.path().join("o.svg");
    let r = dir.path().join("r.json");
    let h = dir.path().join("h.html");
    let st = |p: &Path| p.display().to_string();
    let (p_, o_, svg_, g_, r_, h_) = (st(&p), st(&o), st(&svg), st(&good), st(&r), st(&h));
    let runs: Vec<Vec<&str>> = vec![
        vec!["bake", &p_, "-o", &o_, "--report", &r_, "--html", &h_],
        vec!["score", &p_, &p_],
        vec!["score", &g_, &p_],
        vec!["keys", &p_],
        vec!["sweep", &p_],
        vec!["plot", &p_, "--joint", "Arm", "-o", &svg_],
        vec![
            "plot", &p_, "--joint", "Arm", "--view", "timing", "-o", &svg_,
        ],
        vec!["replay", &p_, "--to", "127.0.0.1:9", "--speed", "0"],
    ];
    for args in runs {
        let out = koma().args(&args).output().unwrap();
        let e = stderr_of(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {e}");
        assert!(
            e.contains("take.bvh:17: no frames (Frames: 0 and no frame lines)"),
            "{args:?}: {e}"
        );
        assert!(!e.contains("panicked"), "{e}");
        let left = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(left, 1, "{args:?}: no output left behind");
    }
}
