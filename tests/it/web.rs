//! The previs page: a real browser (Debian's headless Chromium, driven through chromedriver by
//! tools/previs-check.py) loads it from a running `koma run` fed by `koma replay`, and from a
//! `bake --html` file on disk, and the test checks what it shows; a page that never reads
//! does not stall the pipeline, and what it cannot take is counted. `.ci/run` installs
//! chromium and chromium-driver; with `KOMA_REQUIRE_PEERS=1` a missing one fails the test.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering::Relaxed;
use std::time::{Duration, Instant};

use koma::bvh;
use koma::daemon::{self, Sockets};
use koma::peers::replay::{replay, Format, ReplayOptions};
use serde_json::Value;
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use crate::common::{bundled, have};
use crate::daemon::{collect_drawings, config, in_process, udp};

/// One browser at a time (each is heavy for a 2-core machine running timing tests beside it;
/// tools/previs-check.py also runs it at the lowest priority).
static BROWSER: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_browser() -> std::sync::MutexGuard<'static, ()> {
    BROWSER.lock().unwrap_or_else(|e| e.into_inner())
}

fn browser() -> bool {
    have("chromium", Command::new("chromium").arg("--version"))
        && have(
            "chromedriver",
            Command::new("chromedriver").arg("--version"),
        )
        && have("python3", Command::new("python3").arg("--version"))
}

/// A child process that is killed and reaped when dropped, so a failing test leaves no
/// daemon or replay running.
struct Reaped(std::process::Child);

impl std::ops::Deref for Reaped {
    type Target = std::process::Child;
    fn deref(&self) -> &std::process::Child {
        &self.0
    }
}

impl std::ops::DerefMut for Reaped {
    fn deref_mut(&mut self) -> &mut std::process::Child {
        &mut self.0
    }
}

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn koma_bin() -> PathBuf {
    assert_cmd::cargo::cargo_bin("koma")
}

/// Runs tools/previs-check.py on `url`: the page must name `stream` and have drawn at least
/// `min_drawn` frames; returns its report and the screenshot's path.
fn check_page(url: &str, stream: &str, min_drawn: u64, dir: &Path) -> (Value, PathBuf) {
    let shot = dir.join("page.png");
    let out = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/previs-check.py"))
        .arg(url)
        .args(["--stream", stream, "--min-drawn", &min_drawn.to_string()])
        .args(["--timeout", "20", "--size", "1200x760"])
        .arg("--screenshot")
        .arg(&shot)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "the page did not show {stream}: {text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (serde_json::from_str(text.trim()).unwrap(), shot)
}

/// The page's status names the stream and how many frames it drew (at least `min`).
fn assert_status(v: &Value, stream: &str, min: u64) {
    let status = v["status"].as_str().unwrap();
    assert!(status.contains(&format!("stream {stream}")), "{status}");
    let drawn: u64 = status
        .split(": ")
        .nth(1)
        .and_then(|r| r.split(" frames drawn").next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no frame count in {status:?}"));
    assert!(drawn >= min, "{status}");
}

/// The screenshot is not blank: many colours, and both figures' colours (capture blue and
/// limited orange) on more pixels than their legend swatches hold.
fn assert_screenshot_shows_both_figures(path: &Path) {
    let dec = png::Decoder::new(BufReader::new(std::fs::File::open(path).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    let ch = info.color_type.samples();
    assert!(ch >= 3, "{:?}", info.color_type);
    let px = &buf[..info.buffer_size()];
    let mut colours = std::collections::HashSet::new();
    let (mut blue, mut orange) = (0, 0);
    for p in px.chunks_exact(ch) {
        let (r, g, b) = (p[0] as i32, p[1] as i32, p[2] as i32);
        colours.insert((r, g, b));
        let near = |c: (i32, i32, i32)| (r - c.0).abs() + (g - c.1).abs() + (b - c.2).abs() < 40;
        blue += near((0x7f, 0xb0, 0xff)) as usize;
        orange += near((0xff, 0x9a, 0x3c)) as usize;
    }
    assert!(colours.len() > 200, "{} colours: blank?", colours.len());
    assert!(
        blue > 400 && orange > 400,
        "blue {blue} px, orange {orange} px"
    );
}

#[test]
fn the_live_page_in_chromium_shows_the_replayed_stream() {
    if !browser() {
        return;
    }
    let _one = one_browser();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nbind = \"127.0.0.1:0\"\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"events\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut run = Reaped(
        Command::new(koma_bin())
            .args(["run", "--config"])
            .arg(&cfg)
            .env("KOMA_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut err = BufReader::new(run.stderr.take().unwrap());
    let (mut input, mut url) = (None, None);
    let mut log = String::new();
    while input.is_none() || url.is_none() {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        if let Some(b) = line.split("bind=").nth(1) {
            input = Some(b.trim().to_string());
        }
        if let Some(u) = line.split("previs page at ").nth(1) {
            url = Some(u.split_whitespace().next().unwrap().to_string());
        }
        log.push_str(&line);
    }
    // The take loops until the page has been seen (it lasts 8 s; the check takes a few).
    let mut rep = Reaped(
        Command::new(koma_bin())
            .arg("replay")
            .arg(bundled())
            .args(["--loop", "--to", input.as_deref().unwrap()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // A second performer, once the first has started (the page shows the first stream it
    // hears of): the selector lists both.
    while !log.contains("stream started") {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        log.push_str(&line);
    }
    let mut rep2 = Reaped(
        Command::new(koma_bin())
            .arg("replay")
            .arg(bundled())
            .args([
                "--loop",
                "--stream",
                "second",
                "--to",
                input.as_deref().unwrap(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let (v, shot) = check_page(url.as_deref().unwrap(), "cmu_131_01", 60, dir.path());
    for r in [&mut rep, &mut rep2] {
        let _ = r.kill();
        r.wait().unwrap();
    }
    let streams: Vec<&str> = v["streams"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert!(
        streams.contains(&"cmu_131_01") && streams.contains(&"second"),
        "{streams:?}"
    );
    assert_status(&v, "cmu_131_01", 60);
    assert_screenshot_shows_both_figures(&shot);
    unsafe { libc::kill(run.id() as i32, libc::SIGINT) };
    err.read_to_string(&mut log).unwrap();
    run.wait().unwrap();
    let summary = log.lines().find(|l| l.contains("koma: stopped")).unwrap();
    let count = |k: &str| -> u64 {
        summary
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{k}=")))
            .map_or(0, |n| n.parse().unwrap())
    };
    assert!(count("web_pages") >= 1, "{summary}");
    assert!(count("web_sent") >= 60, "{summary}");
}

#[test]
fn a_baked_page_opened_from_disk_shows_the_take() {
    if !browser() {
        return;
    }
    let _one = one_browser();
    let dir = tempfile::tempdir().unwrap();
    let page = dir.path().join("take.html");
    let out = Command::new(koma_bin())
        .arg("bake")
        .arg(bundled())
        .arg("-o")
        .arg(dir.path().join("take.bvh"))
        .arg("--html")
        .arg(&page)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&page).unwrap();
    assert!(
        !text.contains("<script src=") && !text.contains("<link"),
        "self-contained"
    );
    let url = format!("file://{}", page.display());
    let (v, shot) = check_page(&url, "cmu_131_01", 30, dir.path());
    assert_status(&v, "cmu_131_01", 30);
    assert!(
        v["status"].as_str().unwrap().contains("994 frames in"),
        "{v}"
    );
    // It plays from the start on opening: the slider has moved on.
    assert!(v["scrub"].as_u64().unwrap() > 0, "{v}");
    assert_screenshot_shows_both_figures(&shot);
}

/// A WebSocket client that says hello and then never reads, with a small receive buffer.
fn stalled_page(addr: std::net::SocketAddr) -> std::net::TcpStream {
    use socket2::{Domain, Socket, Type};
    let s = Socket::new(Domain::IPV4, Type::STREAM, None).unwrap();
    s.set_recv_buffer_size(4096).unwrap();
    s.connect(&addr.into()).unwrap();
    let mut s: std::net::TcpStream = s.into();
    write!(
        s,
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    let head = String::from_utf8_lossy(&head).to_string();
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_that_never_reads_does_not_stall_the_pipeline_and_its_drops_are_counted() {
    let m = bvh::read_file(bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let events = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n",
        events.local_addr().unwrap()
    ));
    let want = in_process(&m, &cfg);
    let web = daemon::previs::server::bind_tcp("127.0.0.1:0".parse().unwrap()).unwrap();
    let page_addr = web.local_addr().unwrap();
    let token = CancellationToken::new();
    let counters = std::sync::Arc::new(koma::daemon::metrics::Counters::default());
    let daemon = tokio::spawn(daemon::run_with(
        cfg,
        Sockets {
            siblings: Vec::new(),
            inputs: vec![input],
            control: None,
            web: Some(web),
        },
        token.clone(),
        counters.clone(),
    ));
    let page = tokio::task::spawn_blocking(move || stalled_page(page_addr))
        .await
        .unwrap();
    // Real time: the page is offered up to 60 ticks a second, ~1 KB each, for 8 s: several
    // times what its queue (64) and the sockets' small buffers (~40 KB) hold.
    let opts = ReplayOptions {
        format: Format::KomaOsc,
        target,
        stream: "cmu_131_01".into(),
        speed: 1.0,
        looped: false,
        start: 0,
        frames: None,
        end: true,
    };
    let t = Instant::now();
    let (sent, got) = tokio::join!(
        replay(&m, &opts, CancellationToken::new(), |_| {}),
        collect_drawings(&events, "cmu_131_01")
    );
    let took = t.elapsed();
    assert_eq!(sent.unwrap(), m.frames());
    // Every drawing reached the events output, on time: nothing waited for the page.
    assert_eq!(got, want);
    let take = Duration::from_secs_f64(m.frames() as f64 * m.frame_time);
    assert!(
        took < take + Duration::from_secs(3),
        "{took:?} for a {take:?} take"
    );
    // The daemon stops with the stalled page still open.
    token.cancel();
    tokio::time::timeout(Duration::from_secs(10), daemon)
        .await
        .expect("the daemon stops despite the stalled page")
        .unwrap()
        .unwrap();
    // Read once it stopped: a task's counts are shared at the end of each of its wake-ups,
    // which may come after the last drawing reached the events output.
    assert_eq!(counters.frames_in.load(Relaxed), m.frames() as u64);
    assert_eq!(counters.output_dropped.load(Relaxed), 0);
    let dropped = counters.web_dropped.load(Relaxed);
    assert!(
        dropped > 0,
        "the stalled page's drops are counted: {:?}",
        counters.snapshot()
    );
    eprintln!(
        "stalled page: {dropped} messages dropped, {} sent",
        counters.web_sent.load(Relaxed)
    );
    assert_eq!(counters.web_pages.load(Relaxed), 1);
    drop(page);
}

#[test]
fn the_page_is_on_by_default_on_loopback_and_can_be_turned_off() {
    let c = koma::daemon::config::Config::default_config();
    assert!(c.web.enabled);
    assert_eq!(c.web.bind, "127.0.0.1:39544".parse().unwrap());
    let off = config("[web]\nenabled = false\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[control]\nenabled = false\n");
    assert!(daemon::bind(&off).unwrap().web.is_none());
    let e = koma::daemon::config::Config::from_toml("[web]\nport = 1\nbind = \"nowhere\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("web.port") && e.contains("web.bind"), "{e}");
}

/// Unity's 55 humanoid bones (HumanBodyBones), each with a local position from its parent
/// (metres, roughly a person in a T-pose).
fn humanoid_55() -> Vec<(String, glam::Vec3)> {
    let v = glam::Vec3::new;
    let mut b: Vec<(String, glam::Vec3)> = [
        ("Hips", v(0.0, 1.0, 0.0)),
        ("Spine", v(0.0, 0.1, 0.0)),
        ("Chest", v(0.0, 0.12, 0.0)),
        ("UpperChest", v(0.0, 0.12, 0.0)),
        ("Neck", v(0.0, 0.12, 0.0)),
        ("Head", v(0.0, 0.1, 0.0)),
        ("LeftEye", v(0.03, 0.06, 0.07)),
        ("RightEye", v(-0.03, 0.06, 0.07)),
        ("Jaw", v(0.0, 0.0, 0.06)),
    ]
    .iter()
    .map(|(n, p)| (n.to_string(), *p))
    .collect();
    for (side, x) in [("Left", 1.0f32), ("Right", -1.0)] {
        for (n, p) in [
            ("Shoulder", v(0.05 * x, 0.08, 0.0)),
            ("UpperArm", v(0.1 * x, 0.0, 0.0)),
            ("LowerArm", v(0.27 * x, 0.0, 0.0)),
            ("Hand", v(0.25 * x, 0.0, 0.0)),
            ("UpperLeg", v(0.09 * x, -0.06, 0.0)),
            ("LowerLeg", v(0.0, -0.42, 0.0)),
            ("Foot", v(0.0, -0.42, 0.0)),
            ("Toes", v(0.0, -0.06, 0.12)),
        ] {
            b.push((format!("{side}{n}"), p));
        }
        for (k, f) in ["Thumb", "Index", "Middle", "Ring", "Little"]
            .iter()
            .enumerate()
        {
            for (s, seg) in ["Proximal", "Intermediate", "Distal"].iter().enumerate() {
                let p = if s == 0 {
                    v(0.08 * x, 0.0, 0.04 - 0.02 * k as f32)
                } else {
                    v(0.03 * x, 0.0, 0.0)
                };
                b.push((format!("{side}{f}{seg}"), p));
            }
        }
    }
    assert_eq!(b.len(), 55);
    b
}

/// koma's CPU time so far (user + system), seconds.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command's closing parenthesis: utime and stime are the 12th and 13th.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// The load: a 100 Hz stream of 55 VMC bones. The page shows it as a body (the
/// humanoid hierarchy put back) and keeps drawing; the frame rate the page counts and the
/// CPU koma spends with and without the page are printed (the note reports them; they are
/// not asserted, a loaded machine would make them luck).
#[test]
fn a_100_hz_55_bone_vmc_stream_plays_in_the_page() {
    if !browser() {
        return;
    }
    let _one = one_browser();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nbind = \"127.0.0.1:0\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut run = Reaped(
        Command::new(koma_bin())
            .args(["run", "--config"])
            .arg(&cfg)
            .env("KOMA_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut err = BufReader::new(run.stderr.take().unwrap());
    let (mut input, mut url) = (None, None);
    while input.is_none() || url.is_none() {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0);
        if let Some(b) = line.split("bind=").nth(1) {
            input = Some(b.trim().parse::<std::net::SocketAddr>().unwrap());
        }
        if let Some(u) = line.split("previs page at ").nth(1) {
            url = Some(u.split_whitespace().next().unwrap().to_string());
        }
    }
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let (stop, target) = (stop.clone(), input.unwrap());
        std::thread::spawn(move || {
            let bones = humanoid_55();
            let names: Vec<String> = bones.iter().map(|b| b.0.clone()).collect();
            let pos: Vec<glam::Vec3> = bones.iter().map(|b| b.1).collect();
            let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let mut enc = koma::protocol::vmc::Encoder::default();
            let t0 = Instant::now();
            let mut f = 0u32;
            while !stop.load(Relaxed) {
                let t = f as f32 / 100.0;
                // Arms and legs swing and stop (holds give keys), the rest sways.
                let rot: Vec<glam::Quat> = names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| {
                        let a = (t * 1.7 + i as f32 * 0.3).sin().powi(3);
                        if n.contains("Arm") || n.contains("Leg") {
                            glam::Quat::from_rotation_x(0.8 * a)
                        } else {
                            glam::Quat::from_rotation_z(0.05 * a)
                        }
                    })
                    .collect();
                enc.encode(&names, &pos, &rot, t, 1200, &mut |d| {
                    let _ = sock.send_to(d, target);
                });
                f += 1;
                let next = t0 + Duration::from_millis(10 * f as u64);
                if let Some(w) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(w);
                }
            }
        })
    };
    let pid = run.id();
    // How long each measurement lasts (longer for the note's numbers: CPU time is counted in
    // 10 ms ticks).
    let secs: f64 = std::env::var("KOMA_PREVIS_MEASURE_S").map_or(3.0, |s| s.parse().unwrap());
    let shot = dir.path().join("page.png");
    std::thread::sleep(Duration::from_secs(1));
    let (c0, t0) = (cpu_s(pid), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(secs));
    let without = (cpu_s(pid) - c0) / t0.elapsed().as_secs_f64();
    let (c1, t1) = (cpu_s(pid), Instant::now());
    let out = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/previs-check.py"))
        .arg(url.as_deref().unwrap())
        .args(["--stream", "127.0.0.1:", "--min-drawn", "30"])
        .args([
            "--seconds",
            &secs.to_string(),
            "--timeout",
            "15",
            "--size",
            "1200x760",
        ])
        .arg("--screenshot")
        .arg(&shot)
        .output()
        .unwrap();
    let with = (cpu_s(pid) - c1) / t1.elapsed().as_secs_f64();
    stop.store(true, Relaxed);
    sender.join().unwrap();
    unsafe { libc::kill(pid as i32, libc::SIGINT) };
    let mut log = String::new();
    err.read_to_string(&mut log).unwrap();
    run.wait().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_str(text.trim()).unwrap();
    let status = v["status"].as_str().unwrap();
    assert!(status.contains("frames drawn"), "{status}");
    assert!(v["drawn"].as_u64().unwrap() >= 30, "{v}");
    assert_screenshot_shows_both_figures(&shot);
    if let Some(keep) = std::env::var_os("KOMA_PREVIS_SHOT") {
        std::fs::copy(&shot, keep).unwrap();
    }
    let summary = log.lines().find(|l| l.contains("koma: stopped")).unwrap();
    assert!(summary.contains("web_sent="), "{summary}");
    eprintln!(
        "55 VMC bones at 100 Hz: the page drew {:.1} frames/s; koma used {:.1} % of a core without a page, {:.1} % with one ({summary})",
        v["fps"].as_f64().unwrap_or(0.0),
        100.0 * without,
        100.0 * with
    );
}

#[test]
fn a_page_bound_beyond_loopback_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nbind = \"0.0.0.0:0\"\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"events\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut run = Reaped(
        Command::new(koma_bin())
            .args(["run", "--config"])
            .arg(&cfg)
            .env("KOMA_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut err = BufReader::new(run.stderr.take().unwrap());
    let mut log = String::new();
    while !log.contains("previs page at") {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "{log}");
        log.push_str(&line);
    }
    unsafe { libc::kill(run.id() as i32, libc::SIGINT) };
    err.read_to_string(&mut log).unwrap();
    run.wait().unwrap();
    assert!(log.contains("previs page bound beyond loopback"), "{log}");
    // An unspecified bind is shown as an address a browser on this machine can open.
    assert!(log.contains("previs page at http://127.0.0.1:"), "{log}");
}
