//! Real peers no one here wrote: python-osc as a VMC sender into koma and as a receiver of
//! koma's VMC output, liblo's `oscsend`/`oscdump` for control and events, and bvhio (PyPI)
//! reading koma's BVH. `.ci/run` installs them and sets `KOMA_REQUIRE_PEERS=1`, so CI fails
//! rather than skips when one is missing.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use koma::bvh::{self, WriteOptions};
use koma::daemon;
use koma::daemon::config::Config;
use koma::offline::bake::{bake, BakeOptions};
use koma::peers::replay::{replay, Format, ReplayOptions};
use serde_json::Value;
use tokio_util::sync::CancellationToken;

use crate::common::{bundled, have, load, start};

pub(crate) fn script(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/interop")
        .join(name)
}

pub(crate) fn python_module(m: &str) -> bool {
    have(
        &format!("python module {m}"),
        Command::new("python3").args(["-c", &format!("import {m}")]),
    )
}

/// Starts the python-osc VMC receiver; returns it, its stdout lines and its port.
fn vmc_receiver(
    idle_s: &str,
) -> (
    std::process::Child,
    std::io::Lines<BufReader<std::process::ChildStdout>>,
    u16,
) {
    let mut rx = Command::new("python3")
        .arg(script("vmc_receiver.py"))
        .arg(idle_s)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(rx.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    let port: u16 = first.strip_prefix("PORT ").expect(&first).parse().unwrap();
    (rx, lines, port)
}

fn udp() -> std::net::UdpSocket {
    daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap()
}

#[test]
fn python_osc_sends_vmc_into_koma_and_reads_koma_vmc_back() {
    if !python_module("pythonosc") {
        return;
    }
    let (mut rx, mut lines, port) = vmc_receiver("1.5");
    let input = udp();
    let input_port = input.local_addr().unwrap().port();
    let cfg = Config::from_toml(&format!(
        "[limits]\nidle_timeout = \"500ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:{input_port}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:{port}\"\nsend = \"every-frame\"\n"
    ))
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (token, daemon) = rt.block_on(start(cfg, vec![input], None));
    let frames = 150;
    let sent = Command::new("python3")
        .arg(script("vmc_sender.py"))
        .arg(input_port.to_string())
        .arg(frames.to_string())
        .status()
        .unwrap();
    assert!(sent.success());
    // The receiver stops once koma has been quiet for 1.5 s (the stream times out and its
    // last held frames are flushed well before that).
    let summary: Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    rx.wait().unwrap();
    token.cancel();
    let c = rt.block_on(daemon).unwrap();
    assert_eq!(
        c.frames_in.load(Relaxed),
        frames as u64,
        "koma got every frame python-osc sent"
    );
    assert_eq!(c.malformed.load(Relaxed), 0);
    // Every frame, plus the held pose re-sent at the stream's rate between the sender's
    // last frame and the idle timeout.
    assert_eq!(
        summary["frames"],
        frames as u64 + c.vmc_held_resends.load(Relaxed),
        "{summary}"
    );
    assert_eq!(
        summary["bones_per_frame"],
        serde_json::json!([55]),
        "{summary}"
    );
    assert_eq!(summary["root_first"], true);
    assert_eq!(summary["t_then_ok_last"], true);
    // A humanoid stream goes out in its hierarchy's order (depth first from Hips, as it is
    // recorded), every one of the sender's 55 bones.
    assert_eq!(summary["bone_names"][0], "Hips");
    let mut got: Vec<String> = summary["bone_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let mut want: Vec<String> = koma::protocol::vmc::HUMANOID
        .iter()
        .map(|b| b.0.to_string())
        .collect();
    got.sort();
    want.sort();
    assert_eq!(got, want, "{summary}");
    assert!(summary["max_quat_norm_error"].as_f64().unwrap() < 1e-4);
    assert_eq!(summary["problems"], serde_json::json!([]));
}

#[test]
fn koma_replay_as_vmc_reads_back_in_python_osc_with_unity_bones() {
    if !python_module("pythonosc") {
        return;
    }
    let (mut rx, mut lines, port) = vmc_receiver("1.0");
    let m = load("bandai_dataset-1_kick_normal_001.bvh");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let opts = ReplayOptions {
        format: Format::Vmc { bundle_bytes: 1200 },
        target: format!("127.0.0.1:{port}").parse().unwrap(),
        stream: "kick".into(),
        speed: 4.0,
        looped: false,
        start: 0,
        frames: Some(120),
        end: true,
    };
    assert_eq!(
        rt.block_on(replay(&m, &opts, CancellationToken::new(), |_| {}))
            .unwrap(),
        120
    );
    let summary: Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    rx.wait().unwrap();
    assert_eq!(summary["frames"], 120, "{summary}");
    let names: Vec<&str> = summary["bone_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(names[0], "Hips");
    for n in [
        "Spine",
        "Chest",
        "Neck",
        "Head",
        "LeftUpperArm",
        "RightLowerLeg",
        "LeftToes",
    ] {
        assert!(names.contains(&n), "{n} not in {names:?}");
    }
    assert_eq!(summary["t_then_ok_last"], true);
    // Every bone but the hips carries its rest offset from its parent bone in metres (it was
    // (0,0,0), which collapses an avatar in a receiver that applies bone positions): the
    // lower leg hangs below the upper leg, the forearm lies along −X from the left upper arm.
    let at = |n: &str| -> Vec<f64> {
        summary["bone_positions"][n]
            .as_array()
            .unwrap_or_else(|| panic!("{n}: {summary}"))
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let shin = at("LeftLowerLeg");
    assert!(shin[1] < -0.2 && shin[0].abs() < 0.05, "{shin:?}");
    let forearm = at("LeftLowerArm");
    assert!(forearm[0] < -0.1 && forearm[1].abs() < 0.05, "{forearm:?}");
    let head = at("Head");
    assert!(head[1] > 0.02, "{head:?}");
}

#[test]
fn liblo_controls_koma_and_dumps_its_events() {
    if !have(
        "liblo-tools (oscsend)",
        Command::new("sh").args(["-c", "command -v oscsend && command -v oscdump"]),
    ) {
        return;
    }
    // A port for oscdump: bind one, let it go, hand it over.
    let events_port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut dump = Command::new("stdbuf")
        .args(["-oL", "oscdump", &events_port.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(dump.stdout.take().unwrap()).lines();
    // Wait until oscdump is listening: ping it until it prints the ping.
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for l in lines.by_ref() {
            if tx.send(l.unwrap()).is_err() {
                break;
            }
        }
    });
    let ping = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let ping_msg = rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/ping".into(),
        args: vec![],
    }))
    .unwrap();
    loop {
        ping.send_to(&ping_msg, ("127.0.0.1", events_port)).unwrap();
        if let Ok(l) = rx.recv_timeout(Duration::from_millis(100)) {
            if l.contains("/ping") {
                break;
            }
        }
    }
    let input = udp();
    let target = input.local_addr().unwrap();
    let control = udp();
    let control_port = control.local_addr().unwrap().port();
    let cfg = Config::from_toml(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"events\"\ntarget = \"127.0.0.1:{events_port}\"\n"
    ))
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (token, daemon) = rt.block_on(start(cfg, vec![input], Some(control)));
    // On twos, by liblo's oscsend; then a bad value that koma must reject.
    for args in [vec!["i", "2"], vec!["i", "0"]] {
        let st = Command::new("oscsend")
            .args(["127.0.0.1", &control_port.to_string(), "/koma/set/exposure"])
            .args(&args)
            .status()
            .unwrap();
        assert!(st.success());
    }
    let m = bvh::read_file(bundled()).unwrap();
    let opts = ReplayOptions {
        format: Format::KomaOsc,
        target,
        stream: "liblo".into(),
        speed: 8.0,
        looped: false,
        start: 0,
        frames: None,
        end: true,
    };
    rt.block_on(replay(&m, &opts, CancellationToken::new(), |_| {}))
        .unwrap();
    let mut drawings = Vec::new();
    loop {
        let l = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("oscdump stopped printing");
        if l.contains("/koma/stream/end") {
            break;
        }
        if l.contains("/koma/drawing") {
            drawings.push(l);
        }
    }
    token.cancel();
    let c = rt.block_on(daemon).unwrap();
    let _ = dump.kill();
    let _ = dump.wait();
    assert_eq!(c.control_applied.load(Relaxed), 1, "{:?}", c.snapshot());
    assert_eq!(c.control_rejected.load(Relaxed), 1);
    assert_eq!(
        drawings.len() as u64,
        c.drawings_out.load(Relaxed),
        "oscdump saw every drawing event"
    );
    let secs = (m.frames() - 1) as f64 * m.frame_time;
    let rate = drawings.len() as f64 / secs;
    assert!(
        (rate - 12.0).abs() < 3.0,
        "on twos after oscsend: {rate:.1}/s"
    );
    // oscdump prints the types koma documents: s s s i d.
    assert!(
        drawings[0].contains("/koma/drawing sssid"),
        "{}",
        drawings[0]
    );
}

#[test]
fn bvhio_reads_koma_output_with_the_same_joints_frames_and_values() {
    if !python_module("bvhio") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for name in ["cmu_131_01.bvh", "bandai_dataset-1_kick_normal_001.bvh"] {
        let m = load(name);
        let b = bake(&m, &BakeOptions::default()).unwrap();
        let path = dir.path().join(name);
        bvh::write_file(&path, &b.motion, WriteOptions { decimals: Some(6) }).unwrap();
        let frames = [0usize, b.motion.frames() / 2, b.motion.frames() - 1];
        let list = frames
            .iter()
            .map(|f| f.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let out = Command::new("python3")
            .arg(script("bvh_read.py"))
            .arg(&path)
            .arg(&list)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        let names: Vec<&str> = v["joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap())
            .collect();
        let ours: Vec<&str> = b
            .motion
            .skeleton
            .joints
            .iter()
            .map(|j| j.name.as_str())
            .collect();
        assert_eq!(names, ours, "{name}: joints");
        assert_eq!(
            v["frames"].as_u64().unwrap() as usize,
            b.motion.frames(),
            "{name}: frames"
        );
        assert!((v["frame_time"].as_f64().unwrap() - b.motion.frame_time).abs() < 1e-6);
        for (s, &f) in v["samples"].as_array().unwrap().iter().zip(&frames) {
            let pose = b.motion.skeleton.pose(b.motion.frame(f));
            let root = s["root_position"].as_array().unwrap();
            for (axis, v) in root.iter().enumerate() {
                assert!(
                    (v.as_f64().unwrap() - pose.translations[0][axis]).abs() < 1e-3,
                    "{name} frame {f} root"
                );
            }
            for (j, q) in s["rotations"].as_array().unwrap().iter().enumerate() {
                let q: Vec<f64> = q
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                let ours = pose.rotations[j];
                let dot = (q[0] * ours.w + q[1] * ours.x + q[2] * ours.y + q[3] * ours.z).abs();
                assert!(
                    dot > 1.0 - 1e-5,
                    "{name} frame {f} joint {}: bvhio {q:?} vs koma {ours:?}",
                    names[j]
                );
            }
        }
    }
}
