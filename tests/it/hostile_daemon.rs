//! Hostile peers of the daemon, round three (issue 33, the daemon side): the previs page's
//! WebSocket uploads, DNS rebinding, idle and slowloris connections; outputs aimed at the
//! daemon's own inputs; a JSON-lines output nobody reads at shutdown; configurations that
//! cannot run or leak; skeleton churn. Each test fails on the code before the fix; bounds
//! are generous and waits poll with deadlines.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use koma::daemon::metrics::Counters;
use koma::daemon::{self, Sockets};
use tokio_util::sync::CancellationToken;

use crate::daemon::{config, udp};

/// A daemon with one koma input, no outputs and the previs page on 127.0.0.1:0, `[web]`
/// holding `web` besides.
struct Page {
    addr: SocketAddr,
    token: CancellationToken,
    counters: Arc<Counters>,
    rt: tokio::runtime::Runtime,
    done: Option<tokio::task::JoinHandle<anyhow::Result<Arc<Counters>>>>,
}

impl Page {
    fn start(web: &str) -> Page {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let cfg = config(&format!(
            "outputs = []\n[control]\nenabled = false\n[web]\n{web}\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n"
        ));
        let web = daemon::previs::server::bind_tcp("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = web.local_addr().unwrap();
        let token = CancellationToken::new();
        let counters = Arc::new(Counters::default());
        let done = rt.spawn(daemon::run_with(
            cfg,
            Sockets {
                siblings: Vec::new(),
                inputs: vec![udp()],
                control: None,
                web: Some(web),
            },
            token.clone(),
            counters.clone(),
        ));
        Page {
            addr,
            token,
            counters,
            rt,
            done: Some(done),
        }
    }

    fn connect(&self) -> TcpStream {
        let s = TcpStream::connect(self.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        s
    }

    /// `GET path` with these extra header lines; the status code and the connection.
    fn get(&self, path: &str, headers: &str) -> (u16, TcpStream) {
        let mut s = self.connect();
        write!(s, "GET {path} HTTP/1.1\r\n{headers}\r\n").unwrap();
        (status(&mut s), s)
    }

    /// A WebSocket request as koma's own page makes it (Host and Origin its address).
    fn ws(&self) -> (u16, TcpStream) {
        let a = self.addr;
        self.get(
            "/ws",
            &format!("Host: {a}\r\nOrigin: http://{a}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"),
        )
    }
}

impl Drop for Page {
    fn drop(&mut self) {
        self.token.cancel();
        if let Some(done) = self.done.take() {
            let _ = self
                .rt
                .block_on(async { tokio::time::timeout(Duration::from_secs(10), done).await });
        }
    }
}

/// The status code of the response head on `s` (the head is read whole; 0 if the
/// connection closed first).
fn status(s: &mut TcpStream) -> u16 {
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        match s.read(&mut b) {
            Ok(1) => head.push(b[0]),
            _ => return 0,
        }
    }
    let text = String::from_utf8_lossy(&head);
    text.split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0)
}

/// A client frame (masked with a zero key, so the payload goes as is).
fn ws_frame(opcode: u8, fin: bool, payload: &[u8]) -> Vec<u8> {
    let mut f = vec![if fin { 0x80 } else { 0 } | opcode];
    match payload.len() {
        n if n < 126 => f.push(0x80 | n as u8),
        n if n < 65536 => {
            f.push(0x80 | 126);
            f.extend_from_slice(&(n as u16).to_be_bytes());
        }
        n => {
            f.push(0x80 | 127);
            f.extend_from_slice(&(n as u64).to_be_bytes());
        }
    }
    f.extend_from_slice(&[0; 4]);
    f.extend_from_slice(payload);
    f
}

/// Reads server frames until the connection closes (true) or `within` passes (false);
/// `opcodes` collects what came.
fn closed_within(s: &mut TcpStream, within: Duration, opcodes: &mut Vec<u8>) -> bool {
    let end = Instant::now() + within;
    s.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut buf = Vec::new();
    let mut b = [0u8; 4096];
    loop {
        if Instant::now() > end {
            return false;
        }
        match s.read(&mut b) {
            Ok(0) => return true,
            Ok(n) => {
                buf.extend_from_slice(&b[..n]);
                // Server frames are unmasked: opcode, a 7-bit length (pings and ticks here
                // are short; longer lengths are skipped over as they come).
                while buf.len() >= 2 {
                    let (op, len) = (buf[0] & 0x0f, (buf[1] & 0x7f) as usize);
                    let (head, len) = match len {
                        126 if buf.len() >= 4 => (4, u16::from_be_bytes([buf[2], buf[3]]) as usize),
                        127 if buf.len() >= 10 => (
                            10,
                            u64::from_be_bytes(buf[2..10].try_into().unwrap()) as usize,
                        ),
                        126 | 127 => break,
                        n => (2, n),
                    };
                    if buf.len() < head + len {
                        break;
                    }
                    opcodes.push(op);
                    buf.drain(..head + len);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
}

/// Polls `f` until it is true or `within` passes.
fn eventually(within: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + within;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    f()
}

/// Item 2: a page that uploads a never-finished fragmented message is closed once it passes
/// the cap (4 KiB), and counted; a page that says nothing but listens stays open (pinged
/// well within the idle timeout).
#[test]
fn a_page_uploading_a_fragmented_message_is_closed_at_the_cap() {
    let p = Page::start("idle_timeout = \"1s\"");
    let (code, mut up) = p.ws();
    assert_eq!(code, 101);
    let (code, mut quiet) = p.ws();
    assert_eq!(code, 101);
    up.write_all(&ws_frame(2, false, &[7; 3000])).unwrap();
    // Continuation frames, never a final one: 3000 bytes each, up to 1 MiB in all. The
    // server stops reading and closes after the second; the writes then fail or vanish.
    for _ in 0..350 {
        if up.write_all(&ws_frame(0, false, &[7; 3000])).is_err() {
            break;
        }
    }
    let mut ops = Vec::new();
    assert!(
        closed_within(&mut up, Duration::from_secs(10), &mut ops),
        "the uploading page was not closed"
    );
    assert!(p.counters.web_closed.load(Relaxed) >= 1);
    // Three idle timeouts without a word from it: still open, and pinged (opcode 9).
    let mut ops = Vec::new();
    assert!(!closed_within(&mut quiet, Duration::from_secs(3), &mut ops));
    assert!(ops.contains(&9), "pings expected, got opcodes {ops:?}");
}

/// Item 2: at most `max_pages` pages; a slot freed is taken again.
#[test]
fn pages_beyond_max_pages_are_refused() {
    let p = Page::start("max_pages = 2");
    let (a, first) = p.ws();
    let (b, _second) = p.ws();
    assert_eq!((a, b), (101, 101));
    let (c, _) = p.ws();
    assert_eq!(c, 503, "a third page");
    assert!(p.counters.web_refused.load(Relaxed) >= 1);
    drop(first);
    assert!(
        eventually(Duration::from_secs(10), || p.ws().0 == 101),
        "the freed slot is not taken again"
    );
}

/// Item 3: DNS rebinding. A request naming another host is refused (403), for the page
/// itself and its WebSocket, even with an `Origin` that matches it; loopback names, the
/// bound address and `allowed_hosts` are answered.
#[test]
fn requests_for_another_host_are_refused() {
    let p = Page::start("allowed_hosts = [\"stage-pc.local\"]");
    let port = p.addr.port();
    let evil = format!("Host: evil.example:{port}\r\nOrigin: http://evil.example:{port}\r\n");
    assert_eq!(p.get("/", &evil).0, 403);
    assert_eq!(p.get("/viewer.js", &evil).0, 403);
    let up = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n";
    assert_eq!(p.get("/ws", &format!("{evil}{up}")).0, 403);
    // The page's own host, but another site's script.
    let a = p.addr;
    assert_eq!(
        p.get(
            "/ws",
            &format!("Host: {a}\r\nOrigin: http://evil.example:{port}\r\n{up}")
        )
        .0,
        403
    );
    assert_eq!(p.get("/", "").0, 403, "no Host at all");
    for host in [
        a.to_string(),
        format!("localhost:{port}"),
        format!("[::1]:{port}"),
        format!("Stage-PC.local:{port}"),
    ] {
        assert_eq!(p.get("/", &format!("Host: {host}\r\n")).0, 200, "{host}");
        assert_eq!(
            p.get("/", &format!("Host: {host}\r\nOrigin: http://{host}\r\n"))
                .0,
            200,
            "{host}"
        );
    }
    assert_eq!(p.counters.web_refused.load(Relaxed), 5);
}

/// Item 5: a request head dribbled a byte at a time (slowloris) is cut off at the header
/// timeout, and a connection that says nothing at all too.
#[test]
fn slow_and_silent_connections_are_timed_out() {
    let p = Page::start("header_timeout = \"1s\"\nidle_timeout = \"2s\"");
    let t = Instant::now();
    let mut slow = p.connect();
    let a = p.addr;
    write!(slow, "GET / HTTP/1.1\r\nHost: {a}\r\nX-Slow: ").unwrap();
    let mut cut = None;
    while t.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(250));
        if slow.write_all(b"a").is_err() {
            cut = Some(t.elapsed());
            break;
        }
        // A closed connection shows as EOF on a read that does not wait.
        slow.set_nonblocking(true).unwrap();
        let mut b = [0u8; 256];
        let eof = slow.read(&mut b).is_ok();
        slow.set_nonblocking(false).unwrap();
        if eof {
            cut = Some(t.elapsed());
            break;
        }
    }
    let cut = cut.expect("a dribbled request head was never cut off");
    assert!(cut < Duration::from_secs(8), "{cut:?}");
    let mut silent = p.connect();
    let t = Instant::now();
    let mut ops = Vec::new();
    assert!(closed_within(
        &mut silent,
        Duration::from_secs(10),
        &mut ops
    ));
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}", t.elapsed());
    assert!(p.counters.web_closed.load(Relaxed) >= 2);
}

/// Item 5: connections beyond `max_connections` are closed as they come, so idle ones cannot
/// take every descriptor; once they go the page is answered again.
#[test]
fn connections_beyond_the_cap_are_closed_at_once() {
    let p = Page::start("max_connections = 4\nheader_timeout = \"30s\"\nidle_timeout = \"60s\"");
    let held: Vec<TcpStream> = (0..4).map(|_| p.connect()).collect();
    // The accept loop takes them in order: wait until all four are counted as open.
    std::thread::sleep(Duration::from_millis(300));
    let mut extra = p.connect();
    let t = Instant::now();
    let mut ops = Vec::new();
    assert!(closed_within(&mut extra, Duration::from_secs(10), &mut ops));
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    assert!(p.counters.web_refused.load(Relaxed) >= 1);
    drop(held);
    let host = format!("Host: {}\r\n", p.addr);
    assert!(eventually(Duration::from_secs(10), || p.get("/", &host).0 == 200));
}

/// `koma run --config cfg` with its stderr read on a thread (lines on the channel), killed
/// if the test leaves it running.
struct Run {
    child: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
}

impl Run {
    fn start(cfg: &std::path::Path) -> Run {
        use std::io::BufRead;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_koma"))
            .args(["run", "--config"])
            .arg(cfg)
            .env("KOMA_LOG", "info")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        Run { child, lines }
    }

    /// Lines until one contains `what` (all of them, that one last); panics after 30 s.
    fn until(&self, what: &str) -> Vec<String> {
        let mut seen = Vec::new();
        let end = Instant::now() + Duration::from_secs(30);
        while let Ok(l) = self
            .lines
            .recv_timeout(end.saturating_duration_since(Instant::now()))
        {
            let hit = l.contains(what);
            seen.push(l);
            if hit {
                return seen;
            }
        }
        panic!("no line with {what:?} in {seen:#?}");
    }

    /// Sends `sig` and waits up to `within` for the exit; how long it took, if it did.
    fn signal_and_wait(&mut self, sig: i32, within: Duration) -> Option<Duration> {
        // SAFETY: signalling our own child by its pid.
        unsafe { libc::kill(self.child.id() as i32, sig) };
        let t = Instant::now();
        while t.elapsed() < within {
            if self.child.try_wait().unwrap().is_some() {
                return Some(t.elapsed());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Item 8: a JSON-lines output to a FIFO nobody opens for reading blocks its writer in
/// `open`; SIGTERM still stops koma within the grace (2 s; 10 allowed here), saying so.
#[test]
fn sigterm_stops_koma_behind_a_json_lines_output_nobody_reads() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("events.fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        format!(
            "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"jsonl\"\npath = \"{}\"\n",
            fifo.display()
        ),
    )
    .unwrap();
    let mut run = Run::start(&cfg);
    run.until("listening");
    let took = run
        .signal_and_wait(libc::SIGTERM, Duration::from_secs(20))
        .expect("koma did not stop on SIGTERM behind a blocked JSON-lines output");
    assert!(took < Duration::from_secs(10), "{took:?}");
    // The child is gone: its stderr ends, and so does the reading thread.
    let said: Vec<String> = run.lines.iter().collect();
    assert!(
        said.iter()
            .any(|l| l.contains("JSON-lines output is blocked")),
        "{said:#?}"
    );
    assert!(
        said.iter().any(|l| l.contains("output_dropped=")),
        "{said:#?}"
    );
}

/// Item 7, at run time: a VMC output aimed at the daemon's own VMC input (here through a
/// port-0 bind, which the configuration check cannot see) is not a second stream: what
/// comes from the output's socket is dropped and counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vmc_output_aimed_at_its_own_input_makes_no_phantom_stream() {
    use koma::peers::replay::{replay, Format, ReplayOptions};
    let m = koma::bvh::read_file(crate::common::bundled()).unwrap();
    let input = udp();
    let target = input.local_addr().unwrap();
    let cfg = config(&format!(
        "[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{target}\"\n"
    ));
    let token = CancellationToken::new();
    let counters = Arc::new(Counters::default());
    let run = tokio::spawn(daemon::run_with(
        cfg,
        Sockets {
            siblings: Vec::new(),
            inputs: vec![input],
            control: None,
            web: None,
        },
        token.clone(),
        counters.clone(),
    ));
    let opts = ReplayOptions {
        format: Format::Vmc { bundle_bytes: 1200 },
        target,
        stream: "performer".into(),
        speed: 1.0,
        looped: false,
        start: 0,
        frames: Some(360),
        end: true,
    };
    assert_eq!(
        replay(&m, &opts, CancellationToken::new(), |_| {})
            .await
            .unwrap(),
        360
    );
    // The output keeps re-sending its held pose (every-frame): time for a phantom to start.
    tokio::time::sleep(Duration::from_secs(1)).await;
    token.cancel();
    tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let c = counters.snapshot();
    assert!(counters.datagrams_sent.load(Relaxed) > 0, "{c:?}");
    assert!(counters.own_output_dropped.load(Relaxed) > 0, "{c:?}");
    assert_eq!(counters.streams_started.load(Relaxed), 1, "{c:?}");
}

/// Items 7 and 12: what cannot run or would leak is refused before anything starts, each
/// error naming its key.
#[test]
fn configurations_that_cannot_run_or_leak_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, "x").unwrap();
    let err = |toml: &str| {
        koma::daemon::config::Config::from_toml(toml)
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    let vmc = |target: &str, extra: &str| {
        format!("[[outputs]]\ntype = \"vmc\"\ntarget = \"{target}\"\n{extra}")
    };
    // Two inputs on one port; the control port on an input's.
    let e = err("[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:47000\"\n[[inputs]]\ntype = \"koma\"\nbind = \"0.0.0.0:47000\"\n");
    assert!(
        e.contains("inputs[1].bind: 0.0.0.0:47000 is inputs[0].bind's port too"),
        "{e}"
    );
    let e = err("[control]\nbind = \"127.0.0.1:47000\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:47000\"\n");
    assert!(e.contains("control.bind"), "{e}");
    // A recorder dir that is a file.
    let e = err(&format!(
        "[[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n",
        file.display()
    ));
    assert!(
        e.contains("outputs[0].dir") && e.contains("not a directory"),
        "{e}"
    );
    // Port 0, broadcast, multicast (unless allowed).
    let e = err(&vmc("127.0.0.1:0", ""));
    assert!(e.contains("outputs[0].target: 127.0.0.1:0: port 0"), "{e}");
    let e = err(&vmc("255.255.255.255:39539", ""));
    assert!(e.contains("broadcast"), "{e}");
    for m in ["224.0.0.1:39539", "[ff02::1]:39539"] {
        let e = err(&vmc(m, ""));
        assert!(
            e.contains("multicast") && e.contains("allow_multicast"),
            "{e}"
        );
        koma::daemon::config::Config::from_toml(&vmc(m, "allow_multicast = true\n")).unwrap();
    }
    let e = err("[[outputs]]\ntype = \"events\"\ntarget = \"239.1.1.1:39544\"\n");
    assert!(
        e.contains("outputs[0].target") && e.contains("multicast"),
        "{e}"
    );
    // Aimed at one of its own inputs: the input's address, or loopback for a bind to every
    // address.
    for (bind, target) in [
        ("127.0.0.1:47010", "127.0.0.1:47010"),
        ("0.0.0.0:47010", "127.0.0.1:47010"),
        ("0.0.0.0:47010", "localhost:47010"),
    ] {
        let e = err(&format!(
            "[[inputs]]\ntype = \"vmc\"\nbind = \"{bind}\"\n{}",
            vmc(target, "")
        ));
        assert!(
            e.contains("outputs[0].target") && e.contains("is inputs[0]"),
            "{bind} {target}: {e}"
        );
    }
    let ok = format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:47010\"\n{}",
        vmc("127.0.0.1:47011", "")
    );
    koma::daemon::config::Config::from_toml(&ok).unwrap();
    // `koma check-config` says so and fails.
    let cfg = dir.path().join("loop.toml");
    std::fs::write(
        &cfg,
        format!(
            "[[inputs]]\ntype = \"vmc\"\nbind = \"0.0.0.0:47012\"\n{}",
            vmc("127.0.0.1:47012", "")
        ),
    )
    .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_koma"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{said}");
    assert!(
        said.contains("outputs[0].target") && said.contains("is inputs[0]"),
        "{said}"
    );
}

/// Item 12: an output that cannot write is said once, with the error (a JSON-lines output
/// to /dev/full: "No space left on device"), not only counted.
#[test]
fn a_failing_output_is_logged_once_with_its_error() {
    use std::net::UdpSocket;
    let dir = tempfile::tempdir().unwrap();
    let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = probe.local_addr().unwrap().port();
    drop(probe);
    let cfg = dir.path().join("koma.toml");
    std::fs::write(
        &cfg,
        format!("[control]\nenabled = false\n[web]\nenabled = false\n[[inputs]]\ntype = \"koma\"\nbind = \"127.0.0.1:{port}\"\n[[outputs]]\ntype = \"jsonl\"\npath = \"/dev/full\"\n"),
    )
    .unwrap();
    let mut run = Run::start(&cfg);
    run.until("listening");
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = ("127.0.0.1", port);
    let mut buf = Vec::new();
    let h = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}";
    for k in 0..3 {
        // A stream starts (a JSON line to write), ends, and starts again.
        koma::protocol::koma_osc::encode_skeleton(&mut buf, &format!("s{k}"), 0.01, h);
        tx.send_to(&buf, to).unwrap();
        koma::protocol::koma_osc::encode_frame(&mut buf, &format!("s{k}"), 0, 0.0, &[0.0; 3]);
        tx.send_to(&buf, to).unwrap();
        koma::protocol::koma_osc::encode_end(&mut buf, &format!("s{k}"));
        tx.send_to(&buf, to).unwrap();
    }
    let seen = run.until("write failed");
    assert!(
        seen.last().unwrap().contains("No space left on device"),
        "{seen:#?}"
    );
    assert!(run
        .signal_and_wait(libc::SIGTERM, Duration::from_secs(20))
        .is_some());
    let rest: Vec<String> = run.lines.iter().collect();
    assert!(
        !rest.iter().any(|l| l.contains("write failed")),
        "logged once: {rest:#?}"
    );
    assert!(
        rest.iter().any(|l| l.contains("output_errors=")),
        "{rest:#?}"
    );
}

/// A chain of `joints` joints of 6 channels each, as a koma sender declares it.
fn chain(joints: usize) -> koma::core::skeleton::Skeleton {
    let mut h = String::from("HIERARCHY\nROOT J0\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n");
    for j in 1..joints {
        h.push_str(&format!("JOINT J{j}\n{{\nOFFSET 0 1 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"));
    }
    h.push_str("End Site\n{\nOFFSET 0 1 0\n}\n");
    h.push_str(&"}\n".repeat(joints));
    koma::protocol::koma_osc::parse_hierarchy(&h, "chain", joints + 1).unwrap()
}

/// Item 6: a koma stream declaring 1e-4 s frames with 1,536 channels wanted 12,502 frames of
/// history (150 MB); the history is sized in bytes now, at most 1 MiB, and says how much it
/// keeps. A common stream keeps all it wants.
#[test]
fn a_fast_wide_stream_has_a_history_of_at_most_a_mebibyte() {
    use koma::core::stream::{StreamCore, MAX_HISTORY_BYTES};
    let pcfg = koma::daemon::config::Config::default_config()
        .pipeline
        .pipeline_config();
    let sk = chain(256);
    let n = sk.channel_count();
    assert_eq!(n, 1536);
    let mut core = StreamCore::new(sk, 1e-4, &pcfg).unwrap();
    // Every channel varies, so every one is stored.
    for k in 0..400 {
        let v: Vec<f64> = (0..n).map(|c| ((k * 7 + c) % 90) as f64).collect();
        core.push(&v);
    }
    let bytes = core.history_bytes();
    assert!(bytes <= MAX_HISTORY_BYTES + n * 8, "{bytes} bytes");
    let kept = core.history_kept_s().expect("capped");
    assert!(kept > 0.005 && kept < 0.01, "{kept} s kept");
    let common = StreamCore::new(chain(55), 0.01, &pcfg).unwrap();
    assert_eq!(common.history_kept_s(), None);
}

/// `--grid-fps` and `--out-fps` outside what koma can make (1 to 240 grid frames a second;
/// an output Frame Time koma reads back, 1 to 10 000 fps) are a clear error naming the
/// option, before anything is read or written.
#[test]
fn out_of_range_frame_rates_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.bvh");
    let src = crate::common::bundled();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_koma"))
            .args(args)
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    let (s, o) = (src.to_str().unwrap(), out.to_str().unwrap());
    for bad in ["0", "1e9", "-24", "NaN", "inf", "0.5", "241"] {
        let (code, err) = run(&["bake", s, "-o", o, "--grid-fps", bad]);
        assert_ne!(code, Some(0), "--grid-fps {bad}");
        assert!(
            err.contains("--grid-fps") && err.contains("1 to 240"),
            "{bad}: {err}"
        );
        let (code, err) = run(&["score", s, s, "--grid-fps", bad]);
        assert_ne!(code, Some(0), "score --grid-fps {bad}");
        assert!(err.contains("--grid-fps"), "{bad}: {err}");
    }
    for bad in ["0", "1e9", "-1", "NaN", "inf", "0.5", "20000"] {
        let (code, err) = run(&["bake", s, "-o", o, &format!("--out-fps={bad}")]);
        assert_eq!(code, Some(1), "--out-fps {bad}: {err}");
        assert!(
            err.contains("--out-fps") && err.contains("1 to 10000"),
            "{bad}: {err}"
        );
    }
    assert!(!out.exists(), "nothing written");
    let (code, err) = run(&[
        "bake",
        s,
        "-o",
        o,
        "--out-fps",
        "10000",
        "--grid-fps",
        "240",
    ]);
    assert_eq!(code, Some(0), "{err}");
}
