//! The `koma` binary: commands, JSON shape, exit codes, SVG output.

use assert_cmd::Command;
use serde_json::Value;

use crate::common::{bundled, shared_data};

fn koma() -> Command {
    Command::cargo_bin("koma").unwrap()
}

#[test]
fn keys_json_has_the_documented_shape() {
    let out = koma()
        .args(["keys", "--json"])
        .arg(bundled())
        .assert()
        .success()
        .get_output()
        .clone();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["file"], "cmu_131_01.bvh");
    assert_eq!(v["frames"], 994);
    assert_eq!(v["frame_time"], 0.0083333);
    assert_eq!(v["params"]["rule"], "koma");
    assert_eq!(v["params"]["window"], 24, "200 ms at 120 fps");
    assert_eq!(v["params"]["filter"], "centered");
    let joints = v["joints"].as_array().unwrap();
    assert_eq!(joints.len(), 31);
    assert_eq!(joints[0]["name"], "Hips");
    let total: usize = joints
        .iter()
        .map(|j| j["keys"].as_array().unwrap().len())
        .sum();
    assert_eq!(v["total_keys"].as_u64().unwrap() as usize, total);
    assert!(total > 0);
    assert!(!v["union_keys"].as_array().unwrap().is_empty());
}

#[test]
fn keys_paper_rule_matches_reference_totals() {
    crate::need_corpus!();
    let f = shared_data().join("bvh/bandai_dataset-1_kick_normal_001.bvh");
    let out = koma()
        .args([
            "keys",
            "--rule",
            "paper",
            "--window",
            "10",
            "--lookahead",
            "5",
            "--json",
        ])
        .arg(f)
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let exp: Value = serde_json::from_str(
        &std::fs::read_to_string(
            shared_data().join("expected/bandai_dataset-1_kick_normal_001.keys-paper-w10-k5.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(v["total_keys"], exp["total_keys"]);
}

#[test]
fn keys_joint_selection_and_text_output() {
    let out = koma()
        .args(["keys", "--joints", "LeftWrist,RightWrist"])
        .arg(bundled())
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("LeftWrist") && text.contains("RightWrist") && !text.contains("Head"),
        "{text}"
    );
    let out = koma()
        .args(["keys", "--joints", "Nope"])
        .arg(bundled())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no joint named 'Nope'"));
}

#[test]
fn bad_input_exits_non_zero_with_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.bvh");
    std::fs::write(&p, "HIERARCHY\nROOT a\n{\nOFFSET 0 0\n").unwrap();
    let out = koma().arg("keys").arg(&p).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.bvh:4: unexpected end of file, expected the OFFSET z value"),
        "{err}"
    );
    let out = koma()
        .args(["keys", "--window", "fast"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(!out.status.success());
}

#[test]
fn sweep_prints_a_table_and_json() {
    let out = koma()
        .args([
            "sweep",
            "--rule",
            "paper",
            "--windows",
            "10,20",
            "--lookaheads",
            "5,10",
            "--json",
        ])
        .arg(bundled())
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert!(rows[0]["total_keys"].as_u64().unwrap() > rows[3]["total_keys"].as_u64().unwrap());
    let out = koma()
        .args(["sweep", "--windows", "100ms,200ms"])
        .arg(bundled())
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("distinct key frames"), "{text}");
    assert_eq!(text.lines().count(), 2 + 4);
}

#[test]
fn plot_writes_an_svg() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("wrist.svg");
    koma()
        .args(["plot", "--joint", "LeftWrist", "-o"])
        .arg(&svg)
        .arg(bundled())
        .assert()
        .success();
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(s.starts_with("<svg"));
    assert!(s.contains("filtered speed") && s.contains("key frames"));
    assert!(s.contains("time (s)"));
}

/// Issue 34: `koma demo --keep` loops the take with the previs page up until Ctrl-C (it was
/// gone before a browser could open it), then leaves the results, the recordings holding
/// every loop.
#[test]
fn demo_keep_serves_the_page_until_ctrl_c() {
    use std::io::{BufRead, Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
        .current_dir(dir.path())
        .args(["demo", "--keep", "--speed", "8"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let err = std::io::BufReader::new(child.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in err.lines().map_while(Result::ok) {
            if let Some(rest) = line.split("the previs page is at http://").nth(1) {
                let addr: String = rest.chars().take_while(|c| !c.is_whitespace()).collect();
                let _ = tx.send(addr.trim_end_matches('/').to_string());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let addr = rx
        .recv_timeout(std::time::Duration::from_secs(30))
        .expect("the page's address");
    // The take lasts 8.3 s, about 1 s at --speed 8: three seconds on, it plays still.
    std::thread::sleep(std::time::Duration::from_secs(3));
    let mut c = std::net::TcpStream::connect(&addr).expect("the page still up");
    write!(
        c,
        "GET / HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut page = String::new();
    c.read_to_string(&mut page).unwrap();
    assert!(
        page.starts_with("HTTP/1.1 200"),
        "{}",
        &page[..page.len().min(200)]
    );
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let status = child.wait().unwrap();
    let err = reader.join().unwrap();
    assert!(status.success(), "{status:?}\n{err}");
    assert!(err.contains("it loops until Ctrl-C"), "{err}");
    let out = dir.path().join("koma-demo");
    for f in [
        "cmu_131_01.limited.bvh",
        "cmu_131_01.live-raw.bvh",
        "report.json",
    ] {
        assert!(out.join(f).exists(), "{f} missing\n{err}");
    }
    let rec = koma::bvh::read_file(out.join("cmu_131_01.live-raw.bvh")).unwrap();
    assert!(rec.frames() > 994, "{} frames: not looped", rec.frames());
}

#[test]
fn demo_runs_from_any_folder_and_leaves_its_results() {
    let dir = tempfile::tempdir().unwrap();
    let out = koma()
        .current_dir(dir.path())
        .args(["demo", "--speed", "8"])
        .assert()
        .success()
        .get_output()
        .clone();
    let text = String::from_utf8_lossy(&out.stdout);
    // The previs page's address (issue 17): 39544, or a free port when that is taken.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("the previs page is at http://127.0.0.1:"),
        "{err}"
    );
    // Every file it leaves is in its "wrote:" list, the source copy too (issue 14, item 20).
    let exe = assert_cmd::cargo::cargo_bin("koma");
    assert!(
        text.contains(&format!("  {} run\n", exe.display())),
        "{text}"
    );
    for f in [
        "cmu_131_01.bvh",
        "cmu_131_01.limited.bvh",
        "cmu_131_01.live-raw.bvh",
        "report.json",
        "speed-LeftWrist.svg",
        "timing.svg",
    ] {
        let p = dir.path().join("koma-demo").join(f);
        assert!(p.exists(), "{} missing; stdout:\n{text}", p.display());
        assert!(
            text.contains(&format!("  koma-demo/{f}\n")),
            "{f} not said; stdout:\n{text}"
        );
    }
    assert!(
        text.contains("replay koma-demo/cmu_131_01.bvh --format vmc --to 127.0.0.1:39541"),
        "{text}"
    );
    // The live recording is the limited animation of every frame.
    let lim = koma::bvh::read_file(dir.path().join("koma-demo/cmu_131_01.limited.bvh")).unwrap();
    assert_eq!(lim.frames(), 994);
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("koma-demo/report.json")).unwrap(),
    )
    .unwrap();
    // On threes (8 a second) plus the keys: live at the shipped D, where this 120 fps take
    // runs at its 167 ms floor with 50 ms of stop lookahead, 13.2 (11.7 at D = 250 ms, whose
    // 92 ms of lookahead takes fewer shallow minima for stops).
    let rate = report["drawings_per_second"].as_f64().unwrap();
    assert!((5.0..14.0).contains(&rate), "{rate}");
}

/// Issue 34 (first-day frictions): the help reads as help — no rustdoc link markup
/// (`` [`crate::…`] ``) in any command's help, every argument described, and the main job,
/// `bake`, listed first.
#[test]
fn help_has_no_rustdoc_markup_and_lists_bake_first() {
    let help = |args: &[&str]| {
        let out = assert_cmd::Command::cargo_bin("koma")
            .unwrap()
            .args(args)
            .output()
            .unwrap();
        assert!(out.status.success(), "{args:?}");
        String::from_utf8(out.stdout).unwrap()
    };
    let top = help(&["--help"]);
    let commands: Vec<&str> = top
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert_eq!(commands.first(), Some(&"bake"), "{top}");
    assert!(commands.len() >= 10, "{commands:?}");
    for c in commands.iter().filter(|c| **c != "help") {
        let h = help(&["help", c]);
        assert!(
            !h.contains("[`") && !h.contains("`]") && !h.contains("crate::"),
            "koma help {c} has rustdoc markup:\n{h}"
        );
        // Every argument says what it is (`<FILE>` alone said nothing); the short help puts
        // the description on the argument's line.
        let short = help(&[c, "-h"]);
        let bare: Vec<&str> = short
            .lines()
            .skip_while(|l| !l.starts_with("Arguments:"))
            .skip(1)
            .take_while(|l| l.starts_with("  "))
            .filter(|l| l.split_whitespace().count() == 1)
            .collect();
        assert!(
            bare.is_empty(),
            "koma {c} -h: {bare:?} undescribed\n{short}"
        );
    }
}

/// `koma replay --format vmc` says, in one line before it sends, how many joints have no VMC
/// bone of their own and names the first few (it left out the bundled take's finger and
/// zero-length link joints without a word, as they are in its bone map as "not sent"); as
/// several performers, still one line. `--format koma` sends every joint: nothing to say.
#[test]
fn replay_vmc_names_the_joints_it_does_not_send() {
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = rx.local_addr().unwrap().to_string();
    let replay = |format: &str, performers: &str| {
        let out = koma()
            .arg("replay")
            .arg(bundled())
            .args(["--format", format, "--to", &to, "--speed", "0"])
            .args(["--frames", "3", "--performers", performers])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{err}");
        err
    };
    let want = "koma replay: 9 of 31 joints are not sent (no VMC HumanBodyBones bone of their own in bone map 'cmu-3dsmax'): LHipJoint, RHipJoint, lowerneck, lhand, LFingers, … (use --format koma to send every joint)\n";
    for performers in ["1", "3"] {
        let err = replay("vmc", performers);
        assert!(err.starts_with(want), "{performers} performers: {err}");
        assert_eq!(err.matches("not sent").count(), 1, "{err}");
    }
    let err = replay("koma", "1");
    assert!(!err.contains("not sent"), "{err}");
}

/// `koma replay` to a port where nothing listens says so once, as soon as a datagram is
/// refused, and carries on with the take (a receiver started later gets the rest), then sums
/// up; exit 0. Not timing luck: on loopback the ICMP "port unreachable" is back on the
/// connected socket within the send that caused it, and paced at the take's rate the next
/// send (where it is heard) comes a frame (8 ms) later, with most of the take still to go.
#[test]
fn replay_to_nothing_says_so_while_it_sends() {
    // A port bound, then closed: nothing listens there.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let to = format!("127.0.0.1:{port}");
    for (performers, frames) in [("1", 60), ("2", 120)] {
        let out = koma()
            .arg("replay")
            .arg(bundled())
            .args(["--to", &to, "--speed", "1", "--frames", "60"])
            .args(["--performers", performers])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{err}");
        let said = format!(
            "koma replay: nothing is listening at {to} (connection refused); still sending"
        );
        assert_eq!(err.matches(&said).count(), 1, "{performers}: {err}");
        let summary = err.find("(ICMP port unreachable)").expect(&err);
        assert!(err.find(&said).unwrap() < summary, "{err}");
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(
            stdout.contains(&format!("sent {frames} frames to {to}")),
            "{stdout}"
        );
    }
}
