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

fn browser() -> bool {
    have("chromium", Command::new("chromium").arg("--version"))
        && have("chromedriver", Command::new("chromedriver").arg("--version"))
        && have("python3", Command::new("python3").arg("--version"))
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
    assert!(blue > 400 && orange > 400, "blue {blue} px, orange {orange} px");
}

#[test]
fn the_live_page_in_chromium_shows_the_replayed_stream() {
    if !browser() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        "[control]\nenabled = false\n[web]\nbind = \"127.0.0.1:0\"\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"events\"\ntarget = \"127.0.0.1:9\"\n",
    )
    .unwrap();
    let mut run = Command::new(koma_bin())
        .args(["run", "--config"])
        .arg(&cfg)
        .env("KOMA_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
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
    let mut rep = Command::new(koma_bin())
        .arg("replay")
        .arg(bundled())
        .args(["--loop", "--to", input.as_deref().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (v, shot) = check_page(url.as_deref().unwrap(), "cmu_131_01", 60, dir.path());
    let _ = rep.kill();
    rep.wait().unwrap();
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
    assert!(v["status"].as_str().unwrap().contains("994 frames in"), "{v}");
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
    let web = daemon::web::bind_tcp("127.0.0.1:0".parse().unwrap()).unwrap();
    let page_addr = web.local_addr().unwrap();
    let token = CancellationToken::new();
    let counters = std::sync::Arc::new(koma::daemon::metrics::Counters::default());
    let daemon = tokio::spawn(daemon::run_with(
        cfg,
        Sockets {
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
    assert!(took < take + Duration::from_secs(3), "{took:?} for a {take:?} take");
    assert_eq!(counters.frames_in.load(Relaxed), m.frames() as u64);
    assert_eq!(counters.output_dropped.load(Relaxed), 0);
    let dropped = counters.web_dropped.load(Relaxed);
    assert!(
        dropped > 0,
        "the stalled page's drops are counted: {:?}",
        counters.snapshot()
    );
    eprintln!("stalled page: {dropped} messages dropped, {} sent", counters.web_sent.load(Relaxed));
    assert_eq!(counters.web_pages.load(Relaxed), 1);
    // The daemon stops with the stalled page still open.
    token.cancel();
    tokio::time::timeout(Duration::from_secs(10), daemon)
        .await
        .expect("the daemon stops despite the stalled page")
        .unwrap()
        .unwrap();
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
