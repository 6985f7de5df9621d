//! The live daemon on real loopback sockets (bound on port 0 by the tests and passed in):
//! parity with the in-process pipeline, VMC frames bundled and split, hostile input,
//! SIGINT during a recording, configuration errors.

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use koma::bvh::{self, Motion};
use koma::core::stream::StreamCore;
use koma::core::timing::Drawing;
use koma::daemon;
use koma::daemon::config::Config;
use koma::peers::replay::{replay, ReplayOptions};
use koma::protocol::osc::{walk, Arg, Message, Visitor};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use crate::common::{bundled, start};

/// An input socket as the daemon binds its own: port 0, a receive buffer that holds a whole
/// take, so a test never depends on the scheduler draining it in time.
pub(crate) fn udp() -> std::net::UdpSocket {
    daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap()
}

/// The drawings the in-process causal pipeline gives for `m` under `cfg`'s pipeline settings.
pub(crate) fn in_process(m: &Motion, cfg: &Config) -> Vec<(String, u64, String, f64)> {
    let pcfg = cfg.pipeline.pipeline_config();
    let mut s = StreamCore::new(m.skeleton.clone(), m.frame_time, &pcfg).unwrap();
    let mut d: Vec<Drawing> = Vec::new();
    for f in 0..m.frames() {
        d.extend_from_slice(&s.push(m.frame(f)).events.drawings);
    }
    d.extend_from_slice(&s.finish().events.drawings);
    d.iter()
        .map(|x| {
            (
                "body".to_string(),
                x.grid_frame,
                format!("{:?}", x.kind).to_lowercase(),
                x.source_time,
            )
        })
        .collect()
}

/// Receives `/koma/drawing` events until `/koma/stream/end` for `stream`.
pub(crate) async fn collect_drawings(
    sock: &UdpSocket,
    stream: &str,
) -> Vec<(String, u64, String, f64)> {
    let mut buf = vec![0u8; 65536];
    let mut out = Vec::new();
    loop {
        let n = tokio::time::timeout(Duration::from_secs(20), sock.recv(&mut buf))
            .await
            .expect("events stopped arriving")
            .unwrap();
        let m = koma::protocol::osc::parse_message(&buf[..n]).unwrap();
        let mut args = Vec::new();
        assert!(m.args_into(&mut args));
        match (m.addr, args.as_slice()) {
            (
                "/koma/drawing",
                [Arg::Str(s), Arg::Str(part), Arg::Str(kind), Arg::Int(g), Arg::Double(t)],
            ) if *s == stream => out.push((part.to_string(), *g as u64, kind.to_string(), *t)),
            ("/koma/stream/end", [Arg::Str(s), Arg::Str(why)]) if *s == stream => {
                assert_eq!(*why, "end of stream");
                return out;
            }
            _ => {}
        }
    }
}

/// One OSC message, encoded.
pub(crate) fn osc(addr: &str, args: Vec<rosc::OscType>) -> Vec<u8> {
    rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: addr.into(),
        args,
    }))
    .unwrap()
}

/// Asks the control port for `/koma/status`: the reply's counters by name.
pub(crate) async fn status(
    ctl: &UdpSocket,
    control: SocketAddr,
) -> std::collections::HashMap<String, i64> {
    ctl.send_to(&osc("/koma/status", vec![]), control)
        .await
        .unwrap();
    let mut buf = vec![0u8; 65536];
    let n = tokio::time::timeout(Duration::from_secs(5), ctl.recv(&mut buf))
        .await
        .unwrap()
        .unwrap();
    koma::protocol::control::parse_status_reply(&buf[..n])
        .expect("a /koma/status/reply")
        .into_iter()
        .collect()
}

pub(crate) fn config(text: &str) -> Config {
    Config::from_toml(text).unwrap_or_else(|e| panic!("{e}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_through_the_daemon_gives_the_in_process_drawings() {
    let m = bvh::read_file(bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let events = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n",
        events.local_addr().unwrap()
    ));
    let want = in_process(&m, &cfg);
    let (token, handle) = start(cfg, vec![input], None).await;
    // Hostile traffic from another sender at the same time: garbage, a truncated bundle,
    // unknown addresses, wrong types. It must not disturb the good stream.
    let noise = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let noise_task = tokio::spawn(async move {
        let mut frame = Vec::new();
        koma::protocol::koma_osc::encode_frame(&mut frame, "cmu_131_01", 5, 0.0, &[1.0; 3]);
        let junk: Vec<Vec<u8>> = vec![
            vec![0xff; 40],
            b"#bundle\0\0\0\0\0\0\0\0\x01\x00\x00\x00\x40/koma/frame\0".to_vec(),
            b"/not/koma\0\0\0,i\0\0\0\0\0\x01".to_vec(),
            b"/koma/frame\0,i\0\0\0\0\0\x01".to_vec(),
            frame,
        ];
        for i in 0..std::env::var("NOISE").map_or(300, |v| v.parse().unwrap()) {
            noise.send_to(&junk[i % junk.len()], target).await.unwrap();
            tokio::task::yield_now().await;
        }
    });
    let opts = ReplayOptions {
        format: koma::peers::replay::Format::KomaOsc,
        target,
        stream: "cmu_131_01".into(),
        speed: 8.0,
        looped: false,
        start: 0,
        frames: None,
        end: true,
    };
    let (sent, got) = tokio::join!(
        replay(&m, &opts, CancellationToken::new(), |_| {}),
        collect_drawings(&events, "cmu_131_01")
    );
    assert_eq!(sent.unwrap(), m.frames());
    noise_task.await.unwrap();
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(
        c.frames_in.load(Relaxed),
        m.frames() as u64,
        "every frame arrived"
    );
    assert_eq!(c.frames_lost.load(Relaxed), 0);
    assert!(
        c.malformed.load(Relaxed) > 0 && c.unknown_address.load(Relaxed) > 0,
        "{:?}",
        c.snapshot()
    );
    assert_eq!(got.len(), want.len(), "drawing count");
    assert_eq!(got, want);
}

/// Sends `frames` VMC frames of 55 bones, bundled up to `limit` bytes (0 = unbundled).
async fn send_vmc(sock: &UdpSocket, target: SocketAddr, frames: usize, limit: usize) {
    let names: Vec<String> = std::iter::once("Root".to_string())
        .chain((1..=55).map(|i| format!("Bone{i:02}")))
        .collect();
    let pos: Vec<glam::Vec3> = (0..56)
        .map(|i| glam::Vec3::new(0.0, i as f32 * 0.1, 0.0))
        .collect();
    let mut enc = koma::protocol::vmc::Encoder::default();
    let mut interval = tokio::time::interval(Duration::from_millis(5));
    for f in 0..frames {
        interval.tick().await;
        let rot: Vec<glam::Quat> = (0..56)
            .map(|i| glam::Quat::from_rotation_x((f as f32 * 0.05 + i as f32).sin()))
            .collect();
        let mut dgrams = Vec::new();
        enc.encode(&names, &pos, &rot, f as f32 / 60.0, limit, &mut |d| {
            dgrams.push(d.to_vec())
        });
        for d in dgrams {
            sock.send_to(&d, target).await.unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vmc_frames_of_55_bones_arrive_whole_bundled_or_split() {
    let dir = tempfile::tempdir().unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let out = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let events = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"300ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\nsend = \"change\"\n[[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n",
        dir.path().display(),
        out.local_addr().unwrap(),
        events.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let (one, split) = (
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
    );
    let frames = 200;
    tokio::join!(
        send_vmc(&one, target, frames, 65000),
        send_vmc(&split, target, frames, 1200)
    );
    // The receiver sees koma's poses: 55 bones and a root per frame, T and OK last.
    let mut buf = vec![0u8; 65536];
    struct Count(Vec<String>);
    impl<'a> Visitor<'a> for Count {
        fn message(&mut self, m: Message<'a>) {
            self.0.push(m.addr.to_string());
        }
        fn malformed(&mut self, w: &'static str) {
            panic!("koma sent malformed OSC: {w}");
        }
    }
    let mut c = Count(Vec::new());
    while c.0.iter().filter(|a| *a == "/VMC/Ext/OK").count() < 2 {
        let n = tokio::time::timeout(Duration::from_secs(10), out.recv(&mut buf))
            .await
            .expect("no VMC output")
            .unwrap();
        assert!(n <= 1200, "bundles of at most 1200 bytes");
        walk(&buf[..n], &mut c);
    }
    let first_ok = c.0.iter().position(|a| a == "/VMC/Ext/OK").unwrap();
    let frame = &c.0[..=first_ok];
    assert_eq!(frame[0], "/VMC/Ext/Root/Pos");
    assert_eq!(
        frame.iter().filter(|a| *a == "/VMC/Ext/Bone/Pos").count(),
        55
    );
    assert_eq!(&frame[frame.len() - 2..], ["/VMC/Ext/T", "/VMC/Ext/OK"]);
    // Both streams end by the idle timeout once the senders stop.
    let mut ended = 0;
    while ended < 2 {
        let n = tokio::time::timeout(Duration::from_secs(10), events.recv(&mut buf))
            .await
            .expect("streams did not time out")
            .unwrap();
        let m = koma::protocol::osc::parse_message(&buf[..n]).unwrap();
        if m.addr == "/koma/stream/end" {
            let mut args = Vec::new();
            m.args_into(&mut args);
            assert_eq!(args[1], Arg::Str("idle timeout"));
            ended += 1;
        }
    }
    token.cancel();
    let counters = handle.await.unwrap();
    assert_eq!(
        counters.frames_in.load(Relaxed),
        2 * frames as u64,
        "{:?}",
        counters.snapshot()
    );
    assert_eq!(counters.malformed.load(Relaxed), 0);
    let mut raws: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".raw.bvh"))
        .collect();
    raws.sort();
    assert_eq!(raws.len(), 2, "one recording per sender");
    for p in raws {
        let m = bvh::read_file(&p).unwrap();
        assert_eq!(m.skeleton.joints.len(), 56, "{}", p.display());
        assert_eq!(m.frames(), frames, "{}", p.display());
        assert!(m.warnings.is_empty(), "{:?}", m.warnings);
        // The quaternions as sent, written as Euler angles (6 decimals of a degree).
        for f in [0, 77, frames - 1] {
            let pose = m.skeleton.pose(m.frame(f));
            for i in [1usize, 30, 55] {
                let sent = glam::Quat::from_rotation_x((f as f32 * 0.05 + i as f32).sin());
                let angle =
                    koma::core::skeleton::rotation_angle(pose.rotations[i], sent.as_dquat());
                assert!(angle < 1e-5, "frame {f} bone {i}: {angle} rad off");
                assert!((pose.translations[i].y - i as f64 * 0.1).abs() < 1e-6);
            }
        }
    }
}

/// A `koma run` child with `config`, kept to one CPU (the first this test may use) when
/// `one_cpu`, as `taskset` or a container's CPU set would keep it; started when it says where
/// its input listens (no sleeping).
struct Daemon {
    child: std::process::Child,
    lines: std::io::Lines<std::io::BufReader<std::process::ChildStderr>>,
    addr: SocketAddr,
}

impl Daemon {
    fn start(config: &str, one_cpu: bool) -> (Daemon, tempfile::TempDir) {
        use std::io::{BufRead, BufReader};
        use std::os::unix::process::CommandExt;
        let dir = tempfile::tempdir().unwrap();
        let cfg_path = dir.path().join("koma.toml");
        std::fs::write(
            &cfg_path,
            config.replace("{dir}", &dir.path().display().to_string()),
        )
        .unwrap();
        let mut cmd = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"));
        cmd.args(["run", "--config"])
            .arg(&cfg_path)
            .env("KOMA_LOG", "info")
            .env("NO_COLOR", "1")
            .stderr(std::process::Stdio::piped());
        if one_cpu {
            // The first CPU this test may run on, alone in a set.
            // SAFETY: zeroed cpu_set_t values are empty sets; sched_getaffinity fills `now`
            // and CPU_ISSET/CPU_SET read and write bits inside them.
            let set = unsafe {
                let mut now: libc::cpu_set_t = std::mem::zeroed();
                assert_eq!(
                    libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut now),
                    0
                );
                let first = (0..libc::CPU_SETSIZE as usize)
                    .find(|&c| libc::CPU_ISSET(c, &now))
                    .unwrap();
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(first, &mut set);
                set
            };
            // SAFETY: between fork and exec only sched_setaffinity, on a set built before
            // the fork (no allocation, no lock).
            unsafe {
                cmd.pre_exec(move || {
                    if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0
                    {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
        let mut child = cmd.spawn().unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let addr: SocketAddr = loop {
            let l = lines.next().expect("daemon exited").unwrap();
            if let (Some(i), true) = (l.find("bind="), l.contains("listening")) {
                break l[i + 5..]
                    .split_whitespace()
                    .next()
                    .unwrap()
                    .trim_matches('"')
                    .parse()
                    .unwrap();
            }
        };
        (Daemon { child, lines, addr }, dir)
    }

    /// Sends the first 300 frames of `m` as one koma stream, without ending it.
    fn replay_300(&self, m: &Motion) {
        let opts = ReplayOptions {
            format: koma::peers::replay::Format::KomaOsc,
            target: self.addr,
            stream: "take".into(),
            speed: 10.0,
            looped: false,
            start: 0,
            frames: Some(300),
            end: false,
        };
        let sent = tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(replay(m, &opts, CancellationToken::new(), |_| {}))
            .unwrap();
        assert_eq!(sent, 300);
    }

    /// Reads its log until `n` lines contain `what`; returns them (panics if it exits first).
    fn wait_for(&mut self, what: &str, n: usize) -> Vec<String> {
        let mut got = Vec::new();
        while got.len() < n {
            let l = self.lines.next().expect("daemon exited").unwrap();
            if l.contains(what) {
                got.push(l);
            }
        }
        got
    }

    /// SIGINT; once it has exited, and successfully, its `frames_in` when it stopped.
    fn interrupt(mut self) -> usize {
        assert!(std::process::Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .unwrap()
            .success());
        let stopped = self
            .lines
            .map(|l| l.unwrap())
            .filter(|l| l.contains("koma: stopped"))
            .last()
            .expect("no stop line");
        let status = self.child.wait().unwrap();
        assert!(status.success(), "daemon exit: {status}");
        stopped
            .split_whitespace()
            .find_map(|w| w.strip_prefix("frames_in="))
            .expect(&stopped)
            .parse()
            .unwrap()
    }
}

/// `koma run` on one CPU or free: its runtime's worker threads after a 300-frame replay
/// (once `want` have started, or 10 s) and its `frames_in` after SIGINT.
fn run_on_cpus(one_cpu: bool, want: usize) -> (usize, usize) {
    let (d, _dir) = Daemon::start(
        "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n",
        one_cpu,
    );
    d.replay_300(&bvh::read_file(bundled()).unwrap());
    // The runtime's threads ("tokio-rt-worker"), each named as it starts: counted until
    // `want` have started (a loaded machine may start them after the daemon listens) or
    // 10 s pass, then once more so one too many is seen.
    let count = || {
        std::fs::read_dir(format!("/proc/{}/task", d.child.id()))
            .unwrap()
            .filter_map(|t| std::fs::read_to_string(t.unwrap().path().join("comm")).ok())
            .filter(|comm| comm.starts_with("tokio-rt-worker"))
            .count()
    };
    let t = std::time::Instant::now();
    while count() < want && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(100));
    let workers = count();
    (workers, d.interrupt())
}

/// On one core the runtime is one thread (a second only takes turns with it, at the cost
/// of the hand-overs: docs/perf/2026-12-22.md, `KOMA_BENCH_SPLIT=1`), and that one thread runs
/// the whole daemon; with more cores, one thread per core.
#[test]
fn the_runtime_has_a_thread_per_core_and_one_on_one_core() {
    let (workers, frames_in) = run_on_cpus(true, 1);
    assert_eq!(workers, 1, "runtime threads on one CPU");
    assert!(frames_in > 50, "frames_in {frames_in} on one CPU");
    let cores = std::thread::available_parallelism().unwrap().get();
    if cores > 1 {
        let (workers, frames_in) = run_on_cpus(false, cores.min(64));
        assert_eq!(workers, cores.min(64), "runtime threads on {cores} CPUs");
        assert!(frames_in > 50, "frames_in {frames_in} on {cores} CPUs");
    }
}

/// `koma replay --performers N`: N streams, one per sender socket (VMC tells performers
/// apart by address), and koma streams named `<stream>-1` … `<stream>-N`; the summary says
/// how many frames went, as how many performers.
#[test]
fn replay_as_several_performers_makes_that_many_streams() {
    for (format, n, input) in [("vmc", 4, "vmc"), ("koma", 3, "koma")] {
        let (mut d, _dir) = Daemon::start(
            &format!("[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"{input}\"\nbind = \"127.0.0.1:0\"\n"),
            false,
        );
        let out = std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
            .arg("replay")
            .arg(bundled())
            .args(["--format", format, "--to", &d.addr.to_string()])
            .args([
                "--performers",
                &n.to_string(),
                "--frames",
                "60",
                "--speed",
                "0",
            ])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{text}");
        assert!(
            text.starts_with(&format!(
                "cmu_131_01-1 … cmu_131_01-{n}: sent {} frames",
                60 * n
            )) && text.contains(&format!("as {n} performers in")),
            "{text}"
        );
        // Every performer's stream starts (a VMC one once its 24 warm-up frames are in).
        let started = d.wait_for("stream started", n);
        let mut ids: Vec<String> = started
            .iter()
            .map(|l| {
                l.split("stream=")
                    .nth(1)
                    .unwrap()
                    .split_whitespace()
                    .next()
                    .unwrap()
                    .to_string()
            })
            .collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), n, "{format}: {started:?}");
        if format == "koma" {
            let want: Vec<String> = (1..=n).map(|k| format!("cmu_131_01-{k}")).collect();
            assert_eq!(ids, want);
        } else {
            // Named by sender address: n sockets, n ports.
            assert!(ids.iter().all(|id| id.starts_with("127.0.0.1:")), "{ids:?}");
        }
        let frames_in = d.interrupt();
        assert!(frames_in <= 60 * n, "{frames_in}");
    }
}

#[test]
fn sigint_during_a_recording_leaves_a_valid_bvh_with_every_frame() {
    let (d, dir) = Daemon::start(
        "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"bvh\"\ndir = \"{dir}/rec\"\n",
        false,
    );
    let rec = dir.path().join("rec");
    let m = bvh::read_file(bundled()).unwrap();
    // Send part of the take without ending the stream, then interrupt the daemon.
    d.replay_300(&m);
    let frames_in = d.interrupt();
    assert!(frames_in > 50, "frames_in {frames_in}");
    let raw = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".raw.bvh"))
        .unwrap();
    let got = bvh::read_file(&raw).unwrap();
    assert_eq!(
        got.frames(),
        frames_in,
        "every frame received is in the recording"
    );
    assert!(
        got.warnings.is_empty(),
        "the header's frame count is right: {:?}",
        got.warnings
    );
    for f in 0..frames_in {
        for (a, b) in got.frame(f).iter().zip(m.frame(f)) {
            assert!((a - b).abs() < 1e-6);
        }
    }
    let limited = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".limited.bvh"))
        .unwrap();
    let lim = bvh::read_file(&limited).unwrap();
    assert_eq!(
        lim.frames(),
        frames_in,
        "the limited recording is finished to the last frame too"
    );
}

#[test]
fn config_errors_are_reported_together() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[pipeline]\ndelay = 4\nwobble = 2\n[[outputs]]\ntype = \"vmc\"\ntarget = \"localhost:abc\"\n").unwrap();
    let out = assert_cmd::Command::cargo_bin("koma")
        .unwrap()
        .arg("check-config")
        .arg(&p)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("3 errors"), "{err}");
    assert!(err.contains("pipeline.wobble: unknown key"), "{err}");
    assert!(
        err.contains("outputs[0].target: not a socket address: \"localhost:abc\""),
        "{err}"
    );
    assert!(
        err.contains("pipeline.delay: give the output delay as a duration"),
        "{err}"
    );
    let ok = assert_cmd::Command::cargo_bin("koma")
        .unwrap()
        .arg("check-config")
        .arg(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/koma.toml"))
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // It says what each common capture rate runs at (issue 32): D, or the rate's own floor.
    let said = String::from_utf8_lossy(&ok.stdout);
    assert!(
        said.contains("24 fps: 166.7 ms (raised: this rate needs it), stop lookahead 1 frame"),
        "{said}"
    );
    assert!(
        said.contains("100 fps: 170.0 ms (raised: this rate needs it), stop lookahead 5 frames"),
        "{said}"
    );
    // Above every rate's floor: every rate runs at D, and what is left is stop lookahead.
    std::fs::write(&p, "[pipeline]\ndelay = \"300ms\"\n").unwrap();
    let low = assert_cmd::Command::cargo_bin("koma")
        .unwrap()
        .arg("check-config")
        .arg(&p)
        .output()
        .unwrap();
    assert!(low.status.success());
    let said = String::from_utf8_lossy(&low.stdout);
    assert!(
        said.contains("120 fps: 300.0 ms, stop lookahead 22 frames (183 ms)"),
        "{said}"
    );
}

/// `check-config` reads the parts file the configuration names: a bad one fails the check.
#[test]
fn check_config_reads_the_parts_file() {
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts.toml");
    std::fs::write(
        &parts,
        "[[part]]\nname = \"body\"\njoints = [\"*\"]\non = 9\n",
    )
    .unwrap();
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        format!("[pipeline]\nparts = {:?}\n", parts.display().to_string()),
    )
    .unwrap();
    let check = || {
        let out = assert_cmd::Command::cargo_bin("koma")
            .unwrap()
            .arg("check-config")
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        (out.status.success(), err)
    };
    let (ok, err) = check();
    assert!(!ok, "{err}");
    assert!(
        err.contains("part[0].on: expected 1 to 8, found 9"),
        "{err}"
    );
    std::fs::remove_file(&parts).unwrap();
    let (ok, err) = check();
    assert!(!ok && err.contains("parts.toml"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_control_changes_exposure_rejects_bad_values_and_answers_status() {
    let m = bvh::read_file(bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let control = udp();
    let control_addr = control.local_addr().unwrap();
    let events = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n",
        events.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], Some(control)).await;
    let ctl = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let send = osc;
    // Status is answered (and proves the control task is up before we go on).
    status(&ctl, control_addr).await;
    // Out-of-range and unknown messages are rejected; on twos for every stream is applied.
    ctl.send_to(
        &send("/koma/set/exposure", vec![rosc::OscType::Int(9)]),
        control_addr,
    )
    .await
    .unwrap();
    ctl.send_to(&send("/koma/set/nonsense", vec![]), control_addr)
        .await
        .unwrap();
    ctl.send_to(
        &send("/koma/set/exposure", vec![rosc::OscType::Int(2)]),
        control_addr,
    )
    .await
    .unwrap();
    let st = status(&ctl, control_addr).await;
    assert_eq!(st.get("control_rejected"), Some(&2));
    assert_eq!(st.get("control_applied"), Some(&1));
    // A stream started after the change is drawn on twos: about 12 drawings a second.
    let opts = ReplayOptions {
        format: koma::peers::replay::Format::KomaOsc,
        target,
        stream: "twos".into(),
        speed: 8.0,
        looped: false,
        start: 0,
        frames: None,
        end: true,
    };
    let (_, got) = tokio::join!(
        replay(&m, &opts, CancellationToken::new(), |_| {}),
        collect_drawings(&events, "twos")
    );
    token.cancel();
    handle.await.unwrap();
    let secs = (m.frames() - 1) as f64 * m.frame_time;
    let rate = got.len() as f64 / secs;
    assert!((rate - 12.0).abs() < 3.0, "{rate:.1} drawings/s on twos");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn other_vmc_traffic_passes_through_unchanged() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let out = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!("[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\n", out.local_addr().unwrap()));
    let (token, handle) = start(cfg, vec![input], None).await;
    let blend = rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/VMC/Ext/Blend/Val".into(),
        args: vec![
            rosc::OscType::String("Joy".into()),
            rosc::OscType::Float(0.75),
        ],
    }))
    .unwrap();
    let bundle = rosc::encoder::encode(&rosc::OscPacket::Bundle(rosc::OscBundle {
        timetag: (0, 1).into(),
        content: vec![rosc::decoder::decode_udp(&blend).unwrap().1],
    }))
    .unwrap();
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let sent = std::time::Instant::now();
    sender.send_to(&bundle, target).await.unwrap();
    let mut buf = vec![0u8; 65536];
    let n = tokio::time::timeout(Duration::from_secs(5), out.recv(&mut buf))
        .await
        .expect("passthrough")
        .unwrap();
    assert_eq!(&buf[..n], blend.as_slice(), "the message, byte for byte");
    // In step with the bones: not before D after it arrived (a sender of pass-through alone
    // has no stream, so no rate: the longest delay a common rate runs at, at least D).
    let d = Duration::from_millis(koma::core::settings::OUTPUT_DELAY_MS as u64);
    assert!(
        sent.elapsed() >= d - Duration::from_millis(2),
        "{:?}",
        sent.elapsed()
    );
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(c.unknown_address.load(Relaxed), 0);

    // `passthrough = "immediate"`: at once, ahead of the bones.
    let input = udp();
    let target = input.local_addr().unwrap();
    let cfg = config(&format!("[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\npassthrough = \"immediate\"\n", out.local_addr().unwrap()));
    let (token, handle) = start(cfg, vec![input], None).await;
    let sent = std::time::Instant::now();
    sender.send_to(&bundle, target).await.unwrap();
    let n = tokio::time::timeout(Duration::from_secs(5), out.recv(&mut buf))
        .await
        .expect("passthrough")
        .unwrap();
    assert_eq!(&buf[..n], blend.as_slice());
    assert!(sent.elapsed() < d, "{:?}", sent.elapsed());
    token.cancel();
    handle.await.unwrap();
}

/// Two performers on one machine: named inputs, each output routed `from` one of them gets
/// only that performer's stream; a route to a name no input has is a configuration error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn named_inputs_route_each_performer_to_its_own_output() {
    let m = bvh::read_file(bundled()).unwrap();
    let (ia, ib) = (udp(), udp());
    let (ta, tb) = (ia.local_addr().unwrap(), ib.local_addr().unwrap());
    let (ea, eb) = (
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
    );
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nname = \"alice\"\nbind = \"{ta}\"\n\
         [[inputs]]\ntype = \"koma\"\nname = \"bob\"\nbind = \"{tb}\"\n\
         [[outputs]]\ntype = \"events\"\nfrom = \"alice\"\ntarget = \"{}\"\n\
         [[outputs]]\ntype = \"events\"\nfrom = [\"bob\"]\ntarget = \"{}\"\n",
        ea.local_addr().unwrap(),
        eb.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![ia, ib], None).await;
    let opts = |target, stream: &str| ReplayOptions {
        format: koma::peers::replay::Format::KomaOsc,
        target,
        stream: stream.into(),
        speed: 8.0,
        looped: false,
        start: 0,
        frames: Some(300),
        end: true,
    };
    let (oa, ob) = (opts(ta, "take-a"), opts(tb, "take-b"));
    /// Every stream named in the events until `/koma/stream/end`.
    async fn streams_seen(sock: &UdpSocket) -> std::collections::BTreeSet<String> {
        let mut buf = vec![0u8; 65536];
        let mut seen = std::collections::BTreeSet::new();
        loop {
            let n = tokio::time::timeout(Duration::from_secs(20), sock.recv(&mut buf))
                .await
                .expect("events stopped arriving")
                .unwrap();
            let m = koma::protocol::osc::parse_message(&buf[..n]).unwrap();
            let mut args = Vec::new();
            assert!(m.args_into(&mut args));
            if let Some(Arg::Str(s)) = args.first() {
                seen.insert(s.to_string());
            }
            if m.addr == "/koma/stream/end" {
                return seen;
            }
        }
    }
    let (_, _, got_a, got_b) = tokio::join!(
        replay(&m, &oa, CancellationToken::new(), |_| {}),
        replay(&m, &ob, CancellationToken::new(), |_| {}),
        streams_seen(&ea),
        streams_seen(&eb)
    );
    token.cancel();
    handle.await.unwrap();
    assert_eq!(got_a.into_iter().collect::<Vec<_>>(), ["take-a"]);
    assert_eq!(got_b.into_iter().collect::<Vec<_>>(), ["take-b"]);
    let e = Config::from_toml("[[outputs]]\ntype = \"events\"\nfrom = \"carol\"\n").unwrap_err();
    assert!(
        e.0.iter()
            .any(|x| x.contains("no input is named \"carol\"")),
        "{e}"
    );
}

/// A VMC sender's rate comes from its own `/VMC/Ext/T` (snapped to the common rate): the
/// recordings of 30, 100 and 120 fps performers say so, however the frames were paced on
/// the wire.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vmc_recordings_carry_the_senders_frame_rate() {
    for fps in [30.0f64, 100.0, 120.0] {
        let dir = tempfile::tempdir().unwrap();
        let input = udp();
        let target = input.local_addr().unwrap();
        let cfg = config(&format!(
            "[limits]\nidle_timeout = \"300ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n",
            dir.path().display(),
        ));
        let (token, handle) = start(cfg, vec![input], None).await;
        let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let names: Vec<String> = ["Root", "Hips", "Spine", "Head"].map(String::from).to_vec();
        let pos = vec![glam::Vec3::ZERO; 4];
        let mut enc = koma::protocol::vmc::Encoder::default();
        // Paced every 3 ms, whatever the rate: only the sender's times tell it.
        let mut interval = tokio::time::interval(Duration::from_millis(3));
        for f in 0..60 {
            interval.tick().await;
            let rot = vec![glam::Quat::from_rotation_y(f as f32 * 0.02); 4];
            let mut dgrams = Vec::new();
            enc.encode(
                &names,
                &pos,
                &rot,
                10.0 + f as f32 / fps as f32,
                65000,
                &mut |d| dgrams.push(d.to_vec()),
            );
            for d in dgrams {
                sock.send_to(&d, target).await.unwrap();
            }
        }
        tokio::time::sleep(Duration::from_millis(800)).await;
        token.cancel();
        handle.await.unwrap();
        let raw = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.to_string_lossy().ends_with(".raw.bvh"))
            .expect("a raw recording");
        let m = bvh::read_file(&raw).unwrap();
        assert!(
            (m.frame_time - 1.0 / fps).abs() < 1e-6,
            "{fps} fps: frame time {}",
            m.frame_time
        );
        assert_eq!(m.frames(), 60, "{fps} fps");
    }
}

/// Live control goes through the same checks as `check-config`: a window that no longer fits
/// the output delay, or one beyond the bounds, is rejected and counted; one that fits is
/// applied.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_control_must_keep_fitting_the_delay() {
    let input = udp();
    let control = udp();
    let control_addr = control.local_addr().unwrap();
    // Keys from the joints: D must cover the filter delay (half the window, causal).
    let cfg = config(&format!(
        "[pipeline]\npart_keys = \"joints\"\ndelay = \"750ms\"\n[[inputs]]\ntype = \"koma\"\nbind = \"{}\"\n",
        input.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], Some(control)).await;
    let ctl = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for w in ["600ms", "1e300ms", "150ms"] {
        ctl.send_to(
            &osc("/koma/set/window", vec![rosc::OscType::String(w.into())]),
            control_addr,
        )
        .await
        .unwrap();
    }
    let st = status(&ctl, control_addr).await;
    assert_eq!(
        st.get("control_rejected"),
        Some(&2),
        "600ms does not fit D, 1e300ms is out of bounds"
    );
    assert_eq!(st.get("control_applied"), Some(&1));
    token.cancel();
    handle.await.unwrap();
}

/// The output keeps time on its own: when the performer stops, every-frame VMC output goes on
/// at the stream's rate — the last decided pose held, then the rest played out when the
/// stream ends — with no gap and no burst (it was 20–28 frames within 5 ms at the idle
/// timeout). Start-up is steady too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vmc_output_keeps_time_through_the_end_of_a_stream() {
    let m = bvh::read_file(bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let out = crate::common::stamped_socket();
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"400ms\"\n[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\nbundle_bytes = 0\nsend = \"every-frame\"\n",
        out.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let opts = ReplayOptions {
        format: koma::peers::replay::Format::KomaOsc,
        target,
        stream: "stops".into(),
        speed: 1.0,
        looped: false,
        start: 0,
        frames: Some(120),
        end: false,
    };
    // Frame ends (`/VMC/Ext/OK`) as the kernel received them (its timestamps: koma's
    // spacing, not this thread's), until the output falls silent.
    let receive = std::thread::spawn(move || {
        let mut buf = vec![0u8; 65536];
        let mut ends = Vec::new();
        loop {
            let wait = if ends.is_empty() { 5000 } else { 800 };
            out.set_read_timeout(Some(Duration::from_millis(wait)))
                .unwrap();
            match crate::common::recv_stamped(&out, &mut buf) {
                Ok((n, at)) => {
                    if koma::protocol::osc::parse_message(&buf[..n])
                        .is_some_and(|m| m.addr == "/VMC/Ext/OK")
                    {
                        ends.push(at);
                    }
                }
                Err(_) => return ends,
            }
        }
    });
    replay(&m, &opts, CancellationToken::new(), |_| {})
        .await
        .unwrap();
    let ends = tokio::task::spawn_blocking(move || receive.join().unwrap())
        .await
        .unwrap();
    token.cancel();
    let c = handle.await.unwrap();
    assert!(ends.len() >= 120, "{} frames out", ends.len());
    let gaps: Vec<f64> = ends
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]).as_secs_f64() * 1000.0)
        .collect();
    let worst = gaps.iter().copied().fold(0.0, f64::max);
    let bunched = gaps.iter().filter(|g| **g < 1.0).count();
    assert!(worst < 100.0, "a {worst:.0} ms gap in the output");
    assert!(
        bunched <= 3,
        "{bunched} frames within 1 ms of the one before"
    );
    // The hold filled the time between the last frame and the idle timeout.
    assert!(c.vmc_held_resends.load(Relaxed) > 10);
}

/// koma sequence numbers compare with wrapping arithmetic: a sender near the i32 wrap stays in
/// order across it, and one stray frame far ahead (a random start, a spoof) is held as
/// suspicious instead of making every later frame "out of order"; `/koma/end` and a new
/// skeleton count only from the address the stream started from.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn koma_sequences_wrap_and_a_stray_far_frame_is_not_believed() {
    use koma::protocol::koma_osc;
    let m = bvh::read_file(bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n"
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let spoof = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut buf = Vec::new();
    koma_osc::encode_skeleton(
        &mut buf,
        "w",
        m.frame_time,
        &koma_osc::hierarchy_text(&m.skeleton),
    );
    sock.send_to(&buf, target).await.unwrap();
    let start_seq = i32::MAX - 9;
    for k in 0..40i32 {
        let seq = start_seq.wrapping_add(k);
        buf.clear();
        koma_osc::encode_frame(
            &mut buf,
            "w",
            seq,
            k as f64 * m.frame_time,
            m.frame(k as usize),
        );
        sock.send_to(&buf, target).await.unwrap();
        if k == 20 {
            // A stray frame two billion ahead.
            buf.clear();
            koma_osc::encode_frame(
                &mut buf,
                "w",
                seq.wrapping_add(2_000_000_000),
                0.0,
                m.frame(0),
            );
            sock.send_to(&buf, target).await.unwrap();
            // A spoofed end and a spoofed skeleton from another address.
            buf.clear();
            koma_osc::encode_end(&mut buf, "w");
            spoof.send_to(&buf, target).await.unwrap();
            buf.clear();
            let other = "HIERARCHY\nROOT X\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n End Site\n {\n  OFFSET 0 1 0\n }\n}\n";
            koma_osc::encode_skeleton(&mut buf, "w", 0.01, other);
            spoof.send_to(&buf, target).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    buf.clear();
    koma_osc::encode_end(&mut buf, "w");
    sock.send_to(&buf, target).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(
        c.frames_in.load(Relaxed),
        40,
        "every real frame, across the wrap"
    );
    assert_eq!(c.frames_out_of_order.load(Relaxed), 0);
    assert_eq!(c.frames_lost.load(Relaxed), 0);
    assert_eq!(c.frames_suspicious.load(Relaxed), 1);
    assert_eq!(c.streams_started.load(Relaxed), 1, "no restart");
    assert_eq!(
        c.foreign_sender.load(Relaxed),
        2,
        "the spoofed end and skeleton ignored"
    );
    assert_eq!(c.skeleton_changes.load(Relaxed), 0);
}

/// Pass-through is no amplifier: a bundle of 200 blend shapes leaves as one bundle (it was 200
/// datagrams), and a sender's pass-through is bounded (1000 datagrams a second), the excess
/// counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passthrough_keeps_bundles_and_is_bounded_per_sender() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let out = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\npassthrough = \"immediate\"\n",
        out.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let blend = |i: usize| {
        rosc::OscPacket::Message(rosc::OscMessage {
            addr: "/VMC/Ext/Blend/Val".into(),
            args: vec![
                rosc::OscType::String(format!("Shape{i:03}")),
                rosc::OscType::Float(0.5),
            ],
        })
    };
    let bundle = rosc::encoder::encode(&rosc::OscPacket::Bundle(rosc::OscBundle {
        timetag: (0, 1).into(),
        content: (0..200).map(blend).collect(),
    }))
    .unwrap();
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    sender.send_to(&bundle, target).await.unwrap();
    struct Count(usize);
    impl<'a> Visitor<'a> for Count {
        fn message(&mut self, _: Message<'a>) {
            self.0 += 1;
        }
        fn malformed(&mut self, w: &'static str) {
            panic!("koma passed through malformed OSC: {w}");
        }
    }
    let mut buf = vec![0u8; 65536];
    let (mut datagrams, mut c) = (0, Count(0));
    while c.0 < 200 {
        let n = tokio::time::timeout(Duration::from_secs(5), out.recv(&mut buf))
            .await
            .expect("pass-through")
            .unwrap();
        datagrams += 1;
        walk(&buf[..n], &mut c);
    }
    assert_eq!(c.0, 200);
    assert!(
        datagrams <= 2,
        "{datagrams} datagrams for one bundle of 200 messages"
    );
    // A flood of 1500 single messages in well under a second: at most 1000 go through.
    let one = rosc::encoder::encode(&blend(0)).unwrap();
    for _ in 0..1500 {
        sender.send_to(&one, target).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    token.cancel();
    let c = handle.await.unwrap();
    assert!(
        c.passthrough_dropped.load(Relaxed) >= 400,
        "{}",
        c.passthrough_dropped.load(Relaxed)
    );
}

/// Loss on a VMC input is visible: frames missing from the sender's `/VMC/Ext/T` sequence are
/// counted as lost, a repeated one as out of order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vmc_frames_lost_on_the_way_are_counted() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n"
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let names: Vec<String> = ["Root", "Hips", "Spine"].map(String::from).to_vec();
    let pos = vec![glam::Vec3::ZERO; 3];
    let mut enc = koma::protocol::vmc::Encoder::default();
    let mut send = |f: usize, dgrams: &mut Vec<Vec<u8>>| {
        let rot = vec![glam::Quat::from_rotation_y(f as f32 * 0.02); 3];
        enc.encode(&names, &pos, &rot, f as f32 / 100.0, 65000, &mut |d| {
            dgrams.push(d.to_vec())
        });
    };
    let mut dgrams = Vec::new();
    // 100 fps, every 10th frame after the warm-up lost, frame 60 sent twice.
    for f in 0..120 {
        if f >= 30 && f % 10 == 0 {
            continue;
        }
        send(f, &mut dgrams);
        if f == 61 {
            send(61, &mut dgrams);
        }
    }
    for d in &dgrams {
        sock.send_to(d, target).await.unwrap();
        tokio::time::sleep(Duration::from_micros(500)).await;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(c.frames_lost.load(Relaxed), 9, "frames 30, 40, …, 110");
    assert_eq!(c.frames_out_of_order.load(Relaxed), 1, "frame 61 twice");
}

/// `koma status` prints a running daemon's counters and `koma control` sends a live-control
/// message and says whether it was applied (exit 0) or rejected (exit 1); with no daemon on
/// the port, status says so within its 2 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_and_control_from_the_command_line() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let control = udp();
    let control_addr = control.local_addr().unwrap().to_string();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n"
    ));
    let (token, handle) = start(cfg, vec![input], Some(control)).await;
    let koma = |args: Vec<String>| {
        tokio::task::spawn_blocking(move || {
            std::process::Command::new(assert_cmd::cargo::cargo_bin("koma"))
                .args(args)
                .output()
                .unwrap()
        })
    };
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let out = koma(s(&["status", "--json", "--control", &control_addr]))
        .await
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(st["control_applied"], 0);
    assert!(st["delay_us"].as_i64().unwrap() > 0, "{st}");
    let out = koma(s(&[
        "control",
        "/koma/set/exposure",
        "2",
        "--control",
        &control_addr,
    ]))
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("applied"));
    let out = koma(s(&[
        "control",
        "/koma/set/exposure",
        "9",
        "--control",
        &control_addr,
    ]))
    .await
    .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("rejected"));
    let out = koma(s(&["status", "--control", &control_addr]))
        .await
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let line = |k: &str| {
        text.lines()
            .find(|l| l.split_whitespace().next() == Some(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .map(str::to_string)
    };
    assert_eq!(line("control_applied").as_deref(), Some("1"), "{text}");
    assert_eq!(line("control_rejected").as_deref(), Some("1"), "{text}");
    token.cancel();
    handle.await.unwrap();
    // Nobody there now.
    let out = koma(s(&["status", "--control", &control_addr]))
        .await
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no status reply"));
}
