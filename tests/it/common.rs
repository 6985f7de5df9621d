//! Shared helpers: where the corpus lives, loading files, comparing lists, running the daemon.

use std::path::PathBuf;
use std::sync::Arc;

use koma::bvh::{self, Motion};
use koma::daemon::config::Config;
use koma::daemon::metrics::Counters;
use koma::daemon::{self, Sockets};
use tokio_util::sync::CancellationToken;

/// The shared data (`KOMA_SHARED_DATA`, default `../shared/data` beside the repository):
/// the corpus, `expected/`, and `../judges` beside it.
pub fn shared_data() -> PathBuf {
    std::env::var_os("KOMA_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

/// The real-capture corpus (`KOMA_CORPUS`, default `bvh/` of [`shared_data`]).
pub fn corpus_dir() -> PathBuf {
    std::env::var_os("KOMA_CORPUS")
        .map(PathBuf::from)
        .unwrap_or_else(|| shared_data().join("bvh"))
}

/// Tests skipped in this run, for the summary printed when the test binary exits.
static SKIPPED: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

/// Writes straight to the process's stderr: libtest captures `eprintln!` of a passing test,
/// so a skip said that way is never seen.
fn say(line: &str) {
    // SAFETY: a valid buffer of that length; fd 2 is the process's stderr.
    unsafe { libc::write(2, line.as_ptr().cast(), line.len()) };
}

extern "C" fn skipped_summary() {
    let v = SKIPPED.lock().map(|v| v.clone()).unwrap_or_default();
    if !v.is_empty() {
        let mut s = format!(
            "\nSKIPPED: {} test{} (CI sets KOMA_REQUIRE_CORPUS and KOMA_REQUIRE_PEERS, which make these failures):\n",
            v.len(),
            if v.len() == 1 { "" } else { "s" }
        );
        for t in &v {
            s.push_str(&format!("  {t}\n"));
        }
        say(&s);
    }
}

/// Records that the running test skips (`what`: why), says so at once on stderr, and lists
/// every skip again when the test binary exits (after libtest's result line).
pub fn skip(what: &str) {
    let name = std::thread::current()
        .name()
        .unwrap_or("a test")
        .to_string();
    say(&format!("SKIPPED: {name}: {what}\n"));
    let mut v = SKIPPED.lock().unwrap_or_else(|e| e.into_inner());
    if v.is_empty() {
        // SAFETY: registers a plain extern "C" function with no arguments.
        unsafe { libc::atexit(skipped_summary) };
    }
    v.push(format!("{name}: {what}"));
}

/// Whether the corpus is there; when it is not, the test skips (see [`skip`]) — or fails,
/// when `KOMA_REQUIRE_CORPUS` is set (CI).
pub fn have_corpus() -> bool {
    let dir = corpus_dir();
    let ok = std::fs::read_dir(&dir).is_ok_and(|mut d| {
        d.any(|e| e.is_ok_and(|e| e.path().extension().is_some_and(|x| x == "bvh")))
    });
    if !ok {
        assert!(
            std::env::var_os("KOMA_REQUIRE_CORPUS").is_none(),
            "the real-capture corpus is required (KOMA_REQUIRE_CORPUS is set) but not found at {} (set KOMA_CORPUS)",
            dir.display()
        );
        skip(&format!(
            "needs the real-capture corpus, not found at {} (set KOMA_CORPUS)",
            dir.display()
        ));
    }
    ok
}

/// Returns from the test (a visible skip) when the corpus is absent; see [`have_corpus`].
#[macro_export]
macro_rules! need_corpus {
    () => {
        if !$crate::common::have_corpus() {
            return;
        }
    };
}

/// Every BVH file of the shared corpus, sorted. A test that calls this starts with
/// [`need_corpus!`]; without the corpus it panics with a clear message.
pub fn corpus() -> Vec<PathBuf> {
    let dir = corpus_dir();
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("the corpus must be at {} (KOMA_CORPUS): {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "bvh"))
        .collect();
    v.sort();
    assert!(
        v.len() >= 12,
        "expected the 12-file corpus in {}",
        dir.display()
    );
    v
}

/// A take by file name: from the corpus, or from `tests/data/` when bundled there.
pub fn load(name: &str) -> Motion {
    let bundled = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    let p = if bundled.exists() {
        bundled
    } else {
        corpus_dir().join(name)
    };
    bvh::read_file(&p).unwrap_or_else(|e| panic!("{e}"))
}

/// The limited animation the live core makes of `m` with `cfg`, frame by frame in process
/// (what `koma run` sends, as a motion of the same frame count).
pub fn live_limited(m: &Motion, cfg: &koma::core::pipeline::PipelineConfig) -> Motion {
    let mut s = koma::core::stream::StreamCore::new(m.skeleton.clone(), m.frame_time, cfg).unwrap();
    let mut values = Vec::new();
    let n = m.skeleton.channel_count();
    for f in 0..m.frames() {
        for (_, v) in &s.push(m.frame(f)).limited {
            v.append_to(&mut values, n);
        }
    }
    for (_, v) in &s.finish().limited {
        v.append_to(&mut values, n);
    }
    Motion {
        values,
        ..m.clone()
    }
}

pub fn bundled() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/cmu_131_01.bvh")
}

/// Items of `a` with no item of `b` within `tol`.
pub fn unmatched(a: &[usize], b: &[usize], tol: usize) -> Vec<usize> {
    a.iter()
        .copied()
        .filter(|&x| !b.iter().any(|&y| x.abs_diff(y) <= tol))
        .collect()
}

/// Runs the daemon on `inputs` (and a control socket) in the current tokio runtime; cancel
/// the token to stop it, and the handle gives its counters.
pub async fn start(
    cfg: Config,
    inputs: Vec<std::net::UdpSocket>,
    control: Option<std::net::UdpSocket>,
) -> (CancellationToken, tokio::task::JoinHandle<Arc<Counters>>) {
    let token = CancellationToken::new();
    let t = token.clone();
    let h = tokio::spawn(async move {
        daemon::run(
            cfg,
            Sockets {
                siblings: Vec::new(),
                inputs,
                control,
                web: None,
            },
            t,
        )
        .await
        .unwrap()
    });
    (token, h)
}

/// Whether `check` succeeds; panics when peers are required (CI sets `KOMA_REQUIRE_PEERS`),
/// else says it skips.
pub fn have(what: &str, check: &mut std::process::Command) -> bool {
    use std::process::Stdio;
    let ok = check
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("KOMA_REQUIRE_PEERS").is_none(),
            "{what} is required (KOMA_REQUIRE_PEERS is set) but missing"
        );
        skip(&format!("{what} not installed"));
    }
    ok
}

/// One `/VMC/Ext/Bone/Pos` message alone (a bone at rest, never a whole frame): what a
/// squatter sends to hold a stream slot without delivering frames.
pub fn lone_bone() -> Vec<u8> {
    rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/VMC/Ext/Bone/Pos".into(),
        args: std::iter::once(rosc::OscType::String("Hips".into()))
            .chain([0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0].map(rosc::OscType::Float))
            .collect(),
    }))
    .unwrap()
}

/// A receiving socket that has the kernel stamp each datagram with when it was queued
/// (`SO_TIMESTAMPNS`), for [`recv_stamped`].
pub fn stamped_socket() -> std::net::UdpSocket {
    use std::os::fd::AsRawFd;
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let on: libc::c_int = 1;
    // SAFETY: a valid socket and a c_int option value of the size given.
    let r = unsafe {
        libc::setsockopt(
            sock.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_TIMESTAMPNS,
            (&on as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    assert_eq!(r, 0, "SO_TIMESTAMPNS: {}", std::io::Error::last_os_error());
    sock
}

/// One datagram from a [`stamped_socket`] and when the kernel queued it (wall clock, so
/// only differences mean anything): on loopback, when it was sent. Spacing measured with
/// it is the sender's, not when the test's own thread happened to run (a receiver that ran
/// 15 ms late saw two frames "at once" that were sent 8 ms apart).
pub fn recv_stamped(
    sock: &std::net::UdpSocket,
    buf: &mut [u8],
) -> std::io::Result<(usize, std::time::Duration)> {
    use std::os::fd::AsRawFd;
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    // Aligned for the control messages (a timespec and its header).
    let mut control = [0u64; 16];
    // SAFETY: msghdr is plain data; zeroed is its empty value.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&control) as _;
    // SAFETY: the iovec and control buffer outlive the call and their lengths are theirs.
    let n = unsafe { libc::recvmsg(sock.as_raw_fd(), &mut msg, 0) };
    if n < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: the kernel filled `msg`'s control buffer; the CMSG macros walk it in bounds.
    let mut c = unsafe { libc::CMSG_FIRSTHDR(&msg) };
    while !c.is_null() {
        let h = unsafe { &*c };
        if h.cmsg_level == libc::SOL_SOCKET && h.cmsg_type == libc::SCM_TIMESTAMPNS {
            let ts: libc::timespec = unsafe { std::ptr::read_unaligned(libc::CMSG_DATA(c).cast()) };
            return Ok((
                n as usize,
                std::time::Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32),
            ));
        }
        c = unsafe { libc::CMSG_NXTHDR(&msg, c) };
    }
    Err(std::io::Error::other("no kernel timestamp on the datagram"))
}
