//! A new user's first day (issue 14): each rough edge they hit, as a regression test named
//! after what it guards.

use std::path::{Path, PathBuf};
use std::process::Stdio;

use assert_cmd::Command;

use crate::common::bundled;

fn koma() -> Command {
    Command::cargo_bin("koma").unwrap()
}

/// A small two-joint file: the root turns, the child (`Still`) never moves.
fn two_joint_file(dir: &Path, frames: usize) -> PathBuf {
    let mut s = String::from(
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT Still\n  {\n    OFFSET 0 10 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n    End Site\n    {\n      OFFSET 0 5 0\n    }\n  }\n}\nMOTION\n",
    );
    s.push_str(&format!("Frames: {frames}\nFrame Time: 0.01\n"));
    for f in 0..frames {
        let a = 40.0 * (f as f64 * 0.05).sin();
        s.push_str(&format!("0 0 0 {a:.4} 0 0 12.5 -3.25 7\n"));
    }
    let p = dir.join("two.bvh");
    std::fs::write(&p, s).unwrap();
    p
}

fn stderr_of(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Item 3: a reader that closes the pipe ends the command quietly, not with a panic.
#[test]
fn closed_stdout_pipe_exits_quietly() {
    let bin = assert_cmd::cargo::cargo_bin("koma");
    let mut child = std::process::Command::new(bin)
        .arg("keys")
        .arg(bundled())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = stderr_of(&out);
    assert!(
        !err.contains("panicked") && !err.contains("Broken pipe"),
        "{err}"
    );
    assert_ne!(out.status.code(), Some(101), "{err}");
}

/// Item 4: `bake -o` (or `--report`, or `plot -o`) naming an input is refused, and the input
/// is left as it was.
#[test]
fn bake_refuses_to_write_over_its_input() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("take.bvh");
    std::fs::copy(bundled(), &src).unwrap();
    let before = std::fs::read(&src).unwrap();
    let alias = dir.path().join(".").join("take.bvh");
    // A report path that is the input by another name (`--report take.bvh` itself is refused
    // earlier: a report is JSON, see `optional_values_do_not_swallow_the_input`).
    let link = dir.path().join("report.json");
    #[cfg(unix)]
    std::os::unix::fs::symlink(&src, &link).unwrap();
    #[cfg(not(unix))]
    let link = src.clone();
    for args in [
        vec!["-o".as_ref(), alias.as_os_str()],
        vec![
            "-o".as_ref(),
            dir.path().join("x.bvh").as_os_str(),
            "--report".as_ref(),
            link.as_os_str(),
        ],
    ] {
        let out = koma().arg("bake").arg(&src).args(&args).output().unwrap();
        assert_eq!(out.status.code(), Some(1));
        assert!(
            stderr_of(&out).contains("refusing to write"),
            "{}",
            stderr_of(&out)
        );
    }
    let out = koma()
        .arg("plot")
        .arg(&src)
        .args(["--joint", "LeftWrist", "-o"])
        .arg(&src)
        .output()
        .unwrap();
    assert!(
        stderr_of(&out).contains("refusing to write"),
        "{}",
        stderr_of(&out)
    );
    assert_eq!(std::fs::read(&src).unwrap(), before);
}

/// Item 9: each message says a thing once, in the command line's words.
#[test]
fn messages_say_each_thing_once() {
    let dir = tempfile::tempdir().unwrap();
    // The OS error once.
    let out = koma().args(["keys", "nope.bvh"]).output().unwrap();
    let err = stderr_of(&out);
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
    assert!(err.starts_with("koma: nope.bvh: "), "{err}");
    // A plot that cannot be written: one prefix.
    let out = koma()
        .arg("plot")
        .arg(bundled())
        .args(["--joint", "LeftWrist", "-o"])
        .arg(dir.path().join("no/such/dir.svg"))
        .output()
        .unwrap();
    let err = stderr_of(&out);
    assert!(
        !err.contains("backend error") && err.contains("writing "),
        "{err}"
    );
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
    // A TOML syntax error names its line and column.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[pipeline]\non = 3\nease = = 1\n").unwrap();
    let out = koma().arg("check-config").arg(&bad).output().unwrap();
    let err = stderr_of(&out);
    assert!(err.contains("line 3, column 8"), "{err}");
    // The keys header in the options' words.
    let out = koma().arg("keys").arg(bundled()).output().unwrap();
    let head = String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .unwrap()
        .to_string();
    assert!(
        head.contains("--rule koma, --speed rotation, --filter centered"),
        "{head}"
    );
}

/// Item 9: the daemon logs its outputs and inputs in the configuration's words, and a run
/// with no traffic says so instead of ending on a dangling "stopped; ".
#[test]
fn run_logs_plain_words_and_an_empty_summary() {
    use std::io::{BufRead, Read};
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("k.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .env("KOMA_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut log = String::new();
    while !log.contains("output") {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        log.push_str(&line);
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    err.read_to_string(&mut log).unwrap();
    child.wait().unwrap();
    assert!(
        log.contains("kind=vmc") && log.contains("vmc to 127.0.0.1:9 (send = every-frame"),
        "{log}"
    );
    assert!(!log.contains("Vmc") && !log.contains("EveryFrame"), "{log}");
    // The delay an operator sees (issue 32): D, and what the common rates run at.
    assert!(
        log.contains("output delay D; a stream runs at D or its rate's floor, 160-170 ms")
            && log.contains("delay_ms=125"),
        "{log}"
    );
    assert!(log.contains("koma: stopped; nothing arrived"), "{log}");
}

/// Item 10: `--joints "A, B"` takes the names without the spaces; a negative number is a value
/// out of range, not an unknown argument.
#[test]
fn joint_lists_with_spaces_and_negative_values() {
    let out = koma()
        .arg("keys")
        .arg(bundled())
        .args(["--joints", "LeftWrist, RightWrist", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["joints"].as_array().unwrap().len(), 2);
    let dir = tempfile::tempdir().unwrap();
    for (opt, words) in [
        ("--ease", "expected 0 to 1, found -1"),
        ("--on", "expected 1 to 8, found -1"),
    ] {
        let out = koma()
            .arg("bake")
            .arg(bundled())
            .arg("-o")
            .arg(dir.path().join("x.bvh"))
            .args([opt, "-1"])
            .output()
            .unwrap();
        let err = stderr_of(&out);
        assert!(!out.status.success());
        assert!(err.contains(words) && !err.contains("-- -1"), "{err}");
    }
}

/// Item 11: without `-o`, bake and plot write beside the input and say where.
#[test]
fn outputs_default_beside_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("take.bvh");
    std::fs::copy(bundled(), &src).unwrap();
    let out = koma().arg("bake").arg(&src).output().unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let baked = dir.path().join("take.limited.bvh");
    assert!(baked.exists());
    let said = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        said.contains(&format!("wrote {}", baked.display())),
        "{said}"
    );
    for (view, name) in [
        ("speed", "take.LeftWrist.svg"),
        ("timing", "take.LeftWrist.timing.svg"),
    ] {
        let out = koma()
            .arg("plot")
            .arg(&src)
            .args(["--joint", "LeftWrist", "--view", view])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr_of(&out));
        let p = dir.path().join(name);
        assert!(p.exists(), "{name}");
        assert!(stderr_of(&out).contains(&format!("wrote {}", p.display())));
    }
}

/// Item 5: a `--timing` entry that matches nothing is an error naming the entry.
#[test]
fn timing_entries_that_match_nothing_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let parts = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/parts.toml");
    let cases: [(&str, bool, &str); 3] = [
        (
            r#"[{"frame": 10, "weight": 0.9}, {"frame": 99999, "hold": 4}]"#,
            false,
            "timing entry [1] {\"frame\":99999,\"hold\":4}: frame 99999 is past the end",
        ),
        (
            r#"[{"frame": 10, "hold": 4, "part": "arms"}]"#,
            false,
            "names part 'arms' but no parts file is given",
        ),
        (
            r#"[{"frame": 10, "hold": 4, "part": "tail"}]"#,
            true,
            "no part named 'tail'; the parts are: ",
        ),
    ];
    for (json, with_parts, words) in cases {
        let t = dir.path().join("timing.json");
        std::fs::write(&t, json).unwrap();
        let mut cmd = koma();
        cmd.arg("bake")
            .arg(bundled())
            .arg("-o")
            .arg(dir.path().join("o.bvh"));
        cmd.arg("--timing").arg(&t);
        if with_parts {
            cmd.arg("--parts").arg(&parts);
        }
        let out = cmd.output().unwrap();
        assert_eq!(out.status.code(), Some(1));
        assert!(stderr_of(&out).contains(words), "{}", stderr_of(&out));
    }
}

/// Item 6: sweep does not take --window/--lookahead (it sweeps them) and says so.
#[test]
fn sweep_rejects_a_single_window() {
    let out = koma()
        .arg("sweep")
        .arg(bundled())
        .args(["--window", "4", "--lookahead", "3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr_of(&out).contains("--windows 10,20"),
        "{}",
        stderr_of(&out)
    );
}

/// Item 7: a zero window is refused; a window longer than the file warns.
#[test]
fn zero_and_overlong_windows_are_said() {
    for args in [
        ["keys", "--window", "0"],
        ["keys", "--lookahead", "0ms"],
        ["sweep", "--windows", "0"],
    ] {
        let out = koma().args(args).arg(bundled()).output().unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        assert!(
            stderr_of(&out).contains("expected at least 1 frame or a duration above 0"),
            "{}",
            stderr_of(&out)
        );
    }
    let out = koma()
        .args(["keys", "--window", "2000"])
        .arg(bundled())
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(
        stderr_of(&out).contains("warning: the filter window (2000 frames, --window 2000) is longer than the file (994 frames)"),
        "{}",
        stderr_of(&out)
    );
}

/// Item 8: tiny files give sane rates and words: a 1-frame file is one drawing for one grid
/// frame, and a file shorter than a grid frame says its frames share one drawing.
#[test]
fn tiny_files_report_sane_rates() {
    let dir = tempfile::tempdir().unwrap();
    for frames in [1, 2] {
        let f = two_joint_file(dir.path(), frames);
        let out = koma().arg("bake").arg(&f).output().unwrap();
        assert!(out.status.success(), "{}", stderr_of(&out));
        let said = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(said.contains("→ 1 drawing, 24.00 drawings/s"), "{said}");
        assert!(
            stderr_of(&out).contains("less than one grid frame"),
            "{}",
            stderr_of(&out)
        );
    }
}

/// Item 18: `--bonemap` takes the shipped maps by name, and Mixamo's `mixamorig:` names are
/// detected and retargeted like the HumanIK-like names behind the prefix.
#[test]
fn shipped_bone_maps_by_name_and_mixamo() {
    crate::need_corpus!();
    use koma::bvh::retarget::{BoneMap, Retarget};
    let dir = tempfile::tempdir().unwrap();
    let plain = crate::common::shared_data().join("bvh/pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh");
    let text = std::fs::read_to_string(&plain).unwrap();
    let mixamo: String = text
        .lines()
        .map(|l| {
            let t = l.trim_start();
            let indent = &l[..l.len() - t.len()];
            match t.split_once(' ') {
                Some((kw @ ("ROOT" | "JOINT"), name)) => {
                    format!("{indent}{kw} mixamorig:{}\n", name.trim())
                }
                _ => format!("{l}\n"),
            }
        })
        .collect();
    let mix = dir.path().join("mixamo_walk.bvh");
    std::fs::write(&mix, &mixamo).unwrap();
    let m = koma::bvh::read_file(&mix).unwrap();
    assert!(m.skeleton.joints[0].name.starts_with("mixamorig:"));
    let map = BoneMap::detect(&m.skeleton).unwrap();
    assert_eq!(map.family, "mixamo");
    let rt = Retarget::new(&m.skeleton, &map).unwrap();
    let p = koma::bvh::read_file(&plain).unwrap();
    let humanik = Retarget::new(&p.skeleton, &BoneMap::detect(&p.skeleton).unwrap()).unwrap();
    assert_eq!(rt.names().count(), humanik.names().count());
    assert!(rt.names().count() >= 15);

    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = rx.local_addr().unwrap().to_string();
    for (file, map) in [
        (mix.clone(), "mixamo"),
        (bundled(), "cmu-3dsmax"),
        (bundled(), "cmu"),
    ] {
        let out = koma()
            .arg("replay")
            .arg(&file)
            .args([
                "--format",
                "vmc",
                "--bonemap",
                map,
                "--to",
                &to,
                "--speed",
                "0",
                "--frames",
                "3",
            ])
            .output()
            .unwrap();
        assert!(out.status.success(), "{map}: {}", stderr_of(&out));
    }
    let out = koma()
        .arg("replay")
        .arg(bundled())
        .args(["--format", "vmc", "--bonemap", "nosuch", "--to", &to])
        .output()
        .unwrap();
    assert!(
        stderr_of(&out).contains("neither a file nor a shipped map (cmu, cmu-3dsmax"),
        "{}",
        stderr_of(&out)
    );
}

/// Item 12: replay's default target follows the format, `--to` takes host names.
#[test]
fn replay_target_follows_the_format_and_takes_host_names() {
    for (format, port) in [("vmc", "127.0.0.1:39541"), ("koma", "127.0.0.1:39543")] {
        let out = koma()
            .arg("replay")
            .arg(bundled())
            .args(["--format", format, "--speed", "0", "--frames", "1"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr_of(&out));
        let said = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(said.contains(&format!("frames to {port}")), "{said}");
    }
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .unwrap();
    let to = format!("localhost:{}", rx.local_addr().unwrap().port());
    let out = koma()
        .arg("replay")
        .arg(bundled())
        .args(["--to", &to, "--speed", "0", "--frames", "2"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let mut buf = [0u8; 65536];
    assert!(rx.recv(&mut buf).unwrap() > 0);
}

/// Item 12: the wrong protocol on an input is said once, naming the right port.
#[test]
fn wrong_protocol_on_an_input_is_said_once() {
    use std::io::{BufRead, Read};
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("k.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"events\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut binds = Vec::new();
    let mut log = String::new();
    while binds.len() < 2 {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        if let Some(b) = line.split("bind=").nth(1) {
            binds.push(b.trim().to_string());
        }
        log.push_str(&line);
    }
    // koma's messages to the VMC input, VMC to the koma input, several frames each.
    for (format, to) in [("koma", &binds[0]), ("vmc", &binds[1])] {
        let out = koma()
            .arg("replay")
            .arg(bundled())
            .args([
                "--format", format, "--to", to, "--speed", "0", "--frames", "20",
            ])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr_of(&out));
    }
    while !(log.contains("arrive on this VMC input") && log.contains("arrive on this koma input")) {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        log.push_str(&line);
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    err.read_to_string(&mut log).unwrap();
    child.wait().unwrap();
    assert_eq!(log.matches("arrive on this VMC input").count(), 1, "{log}");
    assert_eq!(log.matches("arrive on this koma input").count(), 1, "{log}");
    assert!(
        log.contains("default 127.0.0.1:39543") && log.contains("default 127.0.0.1:39541"),
        "{log}"
    );
}

/// Item 13: replay to a port where nothing listens says so.
#[test]
fn replay_to_nothing_says_so() {
    // A port just freed: nothing listens there.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let out = koma()
        .arg("replay")
        .arg(bundled())
        .args([
            "--to",
            &format!("127.0.0.1:{port}"),
            "--speed",
            "0",
            "--frames",
            "50",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    assert!(
        stderr_of(&out).contains("(ICMP port unreachable): nothing is listening there"),
        "{}",
        stderr_of(&out)
    );
}

/// Item 14: monitor says silence every few seconds and ends with a summary, and Ctrl-C ends
/// it cleanly with exit 0, as replay.
#[test]
fn monitor_says_silence_and_sums_up() {
    use std::io::BufRead;
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut out = Vec::new();
    koma::peers::monitor::listen(
        sock,
        Some(0.75),
        std::time::Duration::from_millis(200),
        &mut out,
    )
    .unwrap();
    let out = String::from_utf8(out).unwrap();
    assert!(
        out.matches("nothing arrived on 127.0.0.1:").count() >= 2,
        "{out}"
    );
    assert!(out.contains("summary: nothing arrived in "), "{out}");

    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
        .args(["monitor", "--bind", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    err.read_line(&mut line).unwrap();
    assert!(line.contains("listening on 127.0.0.1:"), "{line}");
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stdout).contains("summary: nothing arrived"));
}

/// Item 15: off a terminal, progress is a plain line now and then, never a stream of `\r`
/// redraws.
#[test]
fn progress_off_a_terminal_is_plain_and_rare() {
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let out = koma()
        .arg("replay")
        .arg(bundled())
        .args([
            "--to",
            &rx.local_addr().unwrap().to_string(),
            "--speed",
            "8",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let err = stderr_of(&out);
    assert!(!err.contains('\r'), "{err:?}");
    assert!(err.lines().count() <= 2, "{err}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("sent 994 frames"));
}

/// Item 16: bake, replay and score print one JSON document with `--json`.
#[test]
fn bake_replay_and_score_print_json() {
    let dir = tempfile::tempdir().unwrap();
    let baked = dir.path().join("b.bvh");
    let out = koma()
        .arg("bake")
        .arg(bundled())
        .arg("-o")
        .arg(&baked)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["output"], baked.display().to_string());
    assert!(v["drawings_per_second"].as_f64().unwrap() > 1.0);
    assert!(v.get("drawings").is_none() && v["parts"].is_array());
    let out = koma()
        .arg("score")
        .arg(bundled())
        .arg(&baked)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let _: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let out = koma()
        .arg("replay")
        .arg(bundled())
        .args([
            "--to",
            &rx.local_addr().unwrap().to_string(),
            "--speed",
            "0",
            "--frames",
            "5",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames_sent"], 5);
    assert_eq!(v["refused_datagrams"], 0);
}

/// Item 21: the README's exit codes — errors 1, a command line that does not parse 2.
#[test]
fn exit_codes_are_as_the_readme_says() {
    let out = koma().args(["keys", "nope.bvh"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let out = koma().args(["keys", "--no-such-option"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    assert!(readme.contains("exits 2") && readme.contains("with exit code 1"));
    assert!(!readme.contains("(`KOMA_LOG=info`)"));
}

/// Item 23: every configuration in the README's "Connecting real apps" is valid.
#[test]
fn connecting_real_apps_configs_are_valid() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let sec = readme
        .split("## Connecting real apps")
        .nth(1)
        .unwrap()
        .split("\n## ")
        .next()
        .unwrap();
    let blocks: Vec<&str> = sec
        .split("```toml\n")
        .skip(1)
        .map(|b| b.split("```").next().unwrap())
        .collect();
    assert_eq!(blocks.len(), 4);
    for b in blocks {
        let c = koma::daemon::config::Config::from_toml(b).unwrap_or_else(|e| panic!("{e}\n{b}"));
        assert!(!c.inputs.is_empty() && !c.outputs.is_empty());
    }
}

/// Item 17: the shipped config documents every output; a parts path is the config file's
/// neighbour and must exist; the shipped parts file is offered by name.
#[test]
fn config_documents_outputs_and_resolves_parts() {
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/koma.toml")).unwrap();
    for t in ["\"vmc\"", "\"events\"", "\"bvh\"", "\"jsonl\""] {
        assert!(shipped.contains(&format!("type = {t}")), "{t}");
    }
    for key in ["dir = ", "raw = ", "limited = ", "path = "] {
        assert!(shipped.contains(key), "{key}");
    }
    let dir = tempfile::tempdir().unwrap();
    let parts = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/parts.toml");
    std::fs::copy(&parts, dir.path().join("mine.toml")).unwrap();
    let elsewhere = tempfile::tempdir().unwrap();
    for (parts, ok) in [
        ("mine.toml", true),
        ("standard", true),
        ("missing.toml", false),
    ] {
        let cfg = dir.path().join("k.toml");
        std::fs::write(&cfg, format!("[pipeline]\nparts = \"{parts}\"\n")).unwrap();
        let out = koma()
            .current_dir(elsewhere.path())
            .arg("check-config")
            .arg(&cfg)
            .output()
            .unwrap();
        assert_eq!(out.status.success(), ok, "{parts}: {}", stderr_of(&out));
    }
    let out = koma()
        .current_dir(elsewhere.path())
        .arg("bake")
        .arg(bundled())
        .arg("-o")
        .arg(dir.path().join("o.bvh"))
        .args(["--parts", "standard"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("part arms"));
}

/// Issue 34 (first-day frictions): a parts file whose part matches no joint of the take, and
/// joints that fall to the last part unasked, are said on stderr (they were silently
/// accepted); the bake still runs.
#[test]
fn a_parts_file_that_matches_nothing_is_said() {
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts.toml");
    std::fs::write(
        &parts,
        "[[part]]\nname = \"tail\"\njoints = [\"*tail*\"]\n[[part]]\nname = \"arms\"\njoints = [\"*arm*\"]\n",
    )
    .unwrap();
    let out = koma()
        .arg("bake")
        .arg(bundled())
        .arg("-o")
        .arg(dir.path().join("o.bvh"))
        .arg("--parts")
        .arg(&parts)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let err = stderr_of(&out);
    assert!(err.contains("parts: part `tail` gets no joint"), "{err}");
    assert!(err.contains("go to the last part, `arms`"), "{err}");
}

/// Item 19: the timing plot's legend names every kind shown (`last` too), the strip is sized
/// to the range, and `--from`/`--to` choose the range.
#[test]
fn timing_plot_has_a_full_legend_and_a_range() {
    let dir = tempfile::tempdir().unwrap();
    let width = |svg: &str| -> u32 {
        let w = svg.split("width=\"").nth(1).unwrap();
        w[..w.find('"').unwrap()].parse().unwrap()
    };
    let full = dir.path().join("full.svg");
    let out = koma()
        .arg("plot")
        .arg(bundled())
        .args(["--joint", "LeftWrist", "--view", "timing", "-o"])
        .arg(&full)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let svg = std::fs::read_to_string(&full).unwrap();
    // Every kind the bake has is in the legend, with its count.
    let report = dir.path().join("r.json");
    let out = koma()
        .arg("bake")
        .arg(bundled())
        .arg("-o")
        .arg(dir.path().join("b.bvh"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(out.status.success());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for (kind, label) in [
        ("first", "first"),
        ("key", "key (genga)"),
        ("inbetween", "inbetween (nakawari)"),
        ("last", "last"),
    ] {
        let n = r["drawings"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"] == kind)
            .count();
        assert_eq!(
            n > 0,
            svg.contains(&format!("{label} ({n})")),
            "{kind}: {n}"
        );
    }
    // 8.3 s at 24 fps: 199 cells of 10 px.
    assert!(width(&svg) >= 1990, "{}", width(&svg));
    let part = dir.path().join("part.svg");
    let out = koma()
        .arg("plot")
        .arg(bundled())
        .args([
            "--joint",
            "LeftWrist",
            "--view",
            "timing",
            "--from",
            "1",
            "--to",
            "3",
            "-o",
        ])
        .arg(&part)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let svg = std::fs::read_to_string(&part).unwrap();
    assert_eq!(width(&svg), 1200);
    assert!(!svg.contains("last (") && !svg.contains("first ("));
    let out = koma()
        .arg("plot")
        .arg(bundled())
        .args(["--joint", "LeftWrist", "--from", "1"])
        .output()
        .unwrap();
    assert!(stderr_of(&out).contains("--from/--to are for --view timing"));
}

/// Item 1: a joint whose channels never change has speed exactly 0 and gets no key or wall,
/// under every rule and filter (rotation speed; position and combined speed when nothing
/// above it moves either, since then it does not move in the world).
#[test]
fn a_constant_joint_is_never_keyed() {
    let dir = tempfile::tempdir().unwrap();
    let moving_root = two_joint_file(dir.path(), 300);
    let text = std::fs::read_to_string(&moving_root).unwrap();
    let still: String = text
        .lines()
        .map(|l| match l.split_once(' ') {
            Some((a, rest)) if a == "0" && rest.starts_with("0 0 ") => {
                "0 0 0 5.5 0 0 12.5 -3.25 7\n".to_string()
            }
            _ => format!("{l}\n"),
        })
        .collect();
    let all_still = dir.path().join("still.bvh");
    std::fs::write(&all_still, still).unwrap();
    for rule in ["paper", "koma"] {
        for filter in ["centered", "causal", "butter", "none"] {
            for (file, speeds) in [
                (&moving_root, &["rotation"][..]),
                (&all_still, &["rotation", "position", "combined"][..]),
            ] {
                for speed in speeds {
                    let out = koma()
                        .arg("keys")
                        .arg(file)
                        .args([
                            "--rule", rule, "--filter", filter, "--speed", speed, "--json",
                        ])
                        .output()
                        .unwrap();
                    assert!(out.status.success(), "{}", stderr_of(&out));
                    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
                    for j in v["joints"].as_array().unwrap() {
                        if j["name"] == "Still" || file == &all_still {
                            assert!(
                                j["keys"].as_array().unwrap().is_empty()
                                    && j["walls"].as_array().unwrap().is_empty(),
                                "{rule} {filter} {speed} {}: {j}",
                                file.display()
                            );
                        }
                    }
                }
            }
        }
    }
    // And speed exactly 0, not merely small.
    let m = koma::bvh::read_file(&moving_root).unwrap();
    let sk = &m.skeleton;
    let (mut a, mut b) = (
        koma::core::skeleton::Pose::default(),
        koma::core::skeleton::Pose::default(),
    );
    sk.pose_into(m.frame(10), &mut a);
    sk.pose_into(m.frame(11), &mut b);
    assert_eq!(
        koma::core::skeleton::rotation_angle(a.rotations[1], b.rotations[1]),
        0.0
    );
}

/// Item 2: `bake --live` writes what the live daemon records: the demo's live limited
/// recording equals `bake --live` of its raw recording, frame for frame.
#[test]
fn bake_live_equals_the_live_recording() {
    let dir = tempfile::tempdir().unwrap();
    let out = koma()
        .current_dir(dir.path())
        .args(["demo", "--speed", "8"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let demo = dir.path().join("koma-demo");
    let baked = dir.path().join("baked.bvh");
    let out = koma()
        .arg("bake")
        .arg(demo.join("cmu_131_01.live-raw.bvh"))
        .arg("-o")
        .arg(&baked)
        .arg("--live")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    let live = koma::bvh::read_file(demo.join("cmu_131_01.limited.bvh")).unwrap();
    let baked = koma::bvh::read_file(&baked).unwrap();
    assert_eq!(live.frames(), baked.frames());
    let differ: Vec<usize> = (0..live.frames())
        .filter(|&f| {
            live.frame(f)
                .iter()
                .zip(baked.frame(f))
                .any(|(a, b)| (a - b).abs() > 1e-3)
        })
        .collect();
    assert!(
        differ.is_empty(),
        "{} frames differ: {:?}",
        differ.len(),
        &differ[..differ.len().min(10)]
    );
}

/// Item 1, second half: a joint whose values change only in the last printed digit (an
/// exporter's rounding) is not moving: no key or wall under any rule or filter. The same
/// change a hundred times larger is motion again, so the floor follows the file's precision.
#[test]
fn changes_below_the_printed_precision_are_not_motion() {
    let dir = tempfile::tempdir().unwrap();
    let moving_root = two_joint_file(dir.path(), 300);
    let text = std::fs::read_to_string(&moving_root).unwrap();
    let jitter = |z_alt: &str, x_alt: &str| -> PathBuf {
        let mut k = 0u32;
        let out: String = text
            .lines()
            .map(|l| {
                if let Some(head) = l.strip_suffix(" 12.5 -3.25 7") {
                    // A rounding pattern: the last printed digit (4 decimals) flips now and
                    // then, on one channel or two.
                    k = k.wrapping_mul(1103515245).wrapping_add(12345);
                    let (a, b) = ((k >> 16) % 3, (k >> 20) % 2);
                    let z = if a == 1 { z_alt } else { "12.5" };
                    let x = if b == 1 { x_alt } else { "-3.25" };
                    format!("{head} {z} {x} 7\n")
                } else {
                    format!("{l}\n")
                }
            })
            .collect();
        let p = dir.path().join(format!("jitter{z_alt}.bvh"));
        std::fs::write(&p, out).unwrap();
        p
    };
    let keys_of_still = |file: &Path, rule: &str, filter: &str| -> usize {
        let out = koma()
            .arg("keys")
            .arg(file)
            .args(["--rule", rule, "--filter", filter, "--json"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr_of(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let j = v["joints"]
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["name"] == "Still")
            .unwrap()
            .clone();
        j["keys"].as_array().unwrap().len() + j["walls"].as_array().unwrap().len()
    };
    let rounding = jitter("12.5001", "-3.2501");
    for rule in ["paper", "koma"] {
        for filter in ["centered", "causal", "butter", "none"] {
            assert_eq!(keys_of_still(&rounding, rule, filter), 0, "{rule} {filter}");
        }
    }
    assert!(keys_of_still(&jitter("12.51", "-3.26"), "paper", "none") > 0);
}

/// `--live` and `--report` take an optional value: an input written after them is not
/// swallowed silently as the delay or the report's path, it is said, with the fix.
#[test]
fn optional_values_do_not_swallow_the_input() {
    let take = bundled();
    let out = koma().args(["bake", "--live"]).arg(&take).output().unwrap();
    assert!(!out.status.success());
    let e = stderr_of(&out);
    assert!(
        e.contains("is a file, not a delay") && e.contains("koma bake take.bvh --live"),
        "{e}"
    );
    let out = koma()
        .args(["bake", "--report"])
        .arg(&take)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = stderr_of(&out);
    assert!(
        e.contains("not a report (JSON)") && e.contains("--report take.json"),
        "{e}"
    );
    // The forms that say what they mean still work.
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("x.bvh");
    let r = dir.path().join("x.json");
    let out = koma()
        .arg("bake")
        .arg(&take)
        .arg("--live=200ms")
        .arg("-o")
        .arg(&o)
        .arg("--report")
        .arg(&r)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr_of(&out));
    assert!(o.is_file() && r.is_file());
}

/// An output whose folder does not exist says so (it read "No such file or directory", as if
/// the input were missing), and `-o NAME` without an extension is refused with the two things
/// it could mean (it wrote a BVH named `NAME`); nothing is baked or written first.
#[test]
fn output_paths_say_what_is_wrong_with_them() {
    let dir = tempfile::tempdir().unwrap();
    let take = bundled();
    let bake_to = |args: &[&std::ffi::OsStr]| {
        let out = koma().arg("bake").arg(&take).args(args).output().unwrap();
        (out.status.success(), stderr_of(&out))
    };
    let (ok, e) = bake_to(&["-o".as_ref(), dir.path().join("nodir/x.bvh").as_os_str()]);
    assert!(
        !ok && e.contains("the folder") && e.contains("does not exist"),
        "{e}"
    );
    let first = dir.path().join("ok.bvh");
    let (ok, e) = bake_to(&[
        "-o".as_ref(),
        first.as_os_str(),
        "--report".as_ref(),
        dir.path().join("nodir/r.json").as_os_str(),
    ]);
    assert!(!ok && e.contains("--report"), "{e}");
    assert!(!first.exists(), "nothing is written first");
    let bare = dir.path().join("baked");
    let (ok, e) = bake_to(&["-o".as_ref(), bare.as_os_str()]);
    assert!(
        !ok && e.contains("baked.bvh") && e.contains("baked/"),
        "{e}"
    );
    assert!(!bare.exists());
    // An existing extensionless target (a device, a file the user made) is still written.
    std::fs::write(&bare, b"").unwrap();
    let (ok, e) = bake_to(&["-o".as_ref(), bare.as_os_str()]);
    assert!(ok, "{e}");
    assert!(std::fs::metadata(&bare).unwrap().len() > 1000);
}
