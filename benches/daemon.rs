//! Live benchmarks (print numbers, assert nothing), one table per run:
//! 1. the pipeline per frame for 23- and 55-joint skeletons (one stream hot, and 100 streams
//!    in turn), and VMC decode alone;
//! 2. the daemon on loopback with N VMC senders at 100 Hz (a load generator in a separate
//!    process — this binary again — so its CPU is not koma's), phases spread and all aligned:
//!    loss, koma's CPU, added latency, send time against the ideal grid, memory; a saturation
//!    run with where koma's CPU goes, and again with one input worker; the bare receive loop
//!    (recvmmsg and recv) for the same datagrams;
//! 3. the receiver a user would otherwise write (python-osc + numpy), same harness and load;
//! 4. memory at start (`koma run`) and per stream (the issue's settings);
//! 5. BVH parsing against bvhio.
//!
//! Run: `cargo bench --bench daemon` (or `tools/bench`). `KOMA_BENCH_STREAMS=1,10,100`
//! (default 1, 100, 300, 1000, 2000); `KOMA_BENCH_WORKERS=N` (the input's `workers`);
//! `KOMA_BENCH_ONLY=path|core|rows|saturation` stops after that part; `KOMA_BENCH_PATH=1000`
//! runs the in-process input path at that many senders only; `KOMA_BENCH_SECS=10` makes each
//! loopback row that long (default 5 s); `KOMA_BENCH_TRACE=1` prints, to stderr, every 100 ms
//! of each row: frames in, the kernel's drops at koma's sockets and their receive queue;
//! `KOMA_BENCH_START=1` prints, to stderr, the in-process path's start timed by phase (the
//! streams' first frame, their warm-up, the 24th frame that builds each core, the rest);
//! `KOMA_BENCH_LOAD_NICE=-10` runs the load generator at that priority (its `load behind`
//! column says how far behind its schedule it went); `KOMA_BENCH_SPLIT=1` gives koma the
//! first CPU and the load generator and the receiver the second ([`split_cpu`]), so the load
//! keeps its schedule as remote performers would and the rows say what one core holds.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use glam::{Quat, Vec3};
use koma::core::pipeline::PipelineConfig;
use koma::core::stream::{Precision, StreamCore};
use koma::daemon::config::Config;
use koma::daemon::metrics::Counters;
use koma::daemon::{self, Sockets};
use tokio_util::sync::CancellationToken;

/// Counts live heap bytes, so per-stream memory can be told apart from allocator slack.
struct Counting;
static LIVE: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        LIVE.fetch_add(l.size(), Relaxed);
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        LIVE.fetch_sub(l.size(), Relaxed);
        unsafe { std::alloc::System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: std::alloc::Layout, n: usize) -> *mut u8 {
        LIVE.fetch_add(n, Relaxed);
        LIVE.fetch_sub(l.size(), Relaxed);
        unsafe { std::alloc::System.realloc(p, l, n) }
    }
}
#[global_allocator]
static ALLOC: Counting = Counting;

/// `KOMA_BENCH_SPLIT=1`: the CPU the calling thread (and what it spawns after) is kept on
/// — 0 for koma, 1 for the load generator and the receiver koma sends to — or None (the
/// scheduler's choice, the default). On loopback the kernel's receive work for a datagram
/// (IP, UDP, the socket queue) runs on the sending CPU, so split, koma's core does its own
/// work and the copy out of its sockets, and not that.
fn split_cpu(load_side: bool) -> Option<usize> {
    if !std::env::var("KOMA_BENCH_SPLIT").is_ok_and(|v| v == "1") {
        return None;
    }
    let cpu = usize::from(load_side);
    // SAFETY: a zeroed cpu_set_t is an empty set; CPU_SET writes a bit inside it, and
    // sched_setaffinity(0, ..) reads it for the calling thread only.
    let ok = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    };
    assert!(ok, "KOMA_BENCH_SPLIT: cannot keep a thread on CPU {cpu}");
    Some(cpu)
}

/// The kernel's drop count and receive queue (bytes) summed over the UDP sockets bound to
/// `port` (the input's worker sockets), from `/proc/net/udp`.
fn udp_drops(port: u16) -> (u64, u64) {
    let text = std::fs::read_to_string("/proc/net/udp").unwrap_or_default();
    let mut out = (0, 0);
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let local_port = f.get(1).and_then(|a| a.split(':').nth(1));
        if local_port.and_then(|p| u16::from_str_radix(p, 16).ok()) == Some(port) {
            out.0 += f.get(12).and_then(|d| d.parse::<u64>().ok()).unwrap_or(0);
            let rx = f.get(4).and_then(|q| q.split(':').nth(1));
            out.1 += rx
                .and_then(|q| u64::from_str_radix(q, 16).ok())
                .unwrap_or(0);
        }
    }
    out
}

/// A `/proc/PID/status` field in KiB (`pid` "self" for this process).
fn proc_status_kb(pid: &str, key: &str) -> Option<u64> {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()?
        .lines()
        .find(|l| l.starts_with(key))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn status_kb(key: &str) -> u64 {
    proc_status_kb("self", key).unwrap_or(0)
}

/// `KOMA_BENCH_CORE_FRAMES`, or `default`: a shorter run, e.g. under
/// `valgrind --tool=callgrind`, whose instruction counts repeat where this VM's timings do not.
fn core_frames(default: usize) -> usize {
    std::env::var("KOMA_BENCH_CORE_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// "Root" and `bones` bones, as a VMC sender names them.
fn bone_names(bones: usize) -> Vec<String> {
    std::iter::once("Root".to_string())
        .chain((1..=bones).map(|i| format!("Bone{i:02}")))
        .collect()
}

fn bench_names() -> Vec<String> {
    bone_names(55)
}

/// `frames` frames at 100 Hz of `joints` VMC joints as the daemon holds them (position and the
/// f32 quaternion as sent), generated before any clock starts.
fn vmc_value_cycle(joints: usize, frames: usize) -> Vec<Vec<f64>> {
    (0..frames)
        .map(|f| {
            let mut v = Vec::with_capacity(joints * 7);
            for j in 0..joints {
                let x = f as f64 * 0.01;
                let z = (30.0 * (x * (0.7 + j as f64 * 0.05)).sin()).to_radians();
                let y = (20.0 * (x * 1.3 + j as f64).sin()).to_radians();
                let q = koma::core::skeleton::euler_to_quat(&[2, 0, 1], &[z, 0.0, y]).as_quat();
                v.extend_from_slice(&[0.0, 0.0, 0.0]);
                v.extend(q.to_array().iter().map(|c| *c as f64));
            }
            v
        })
        .collect()
}

/// User + system CPU seconds in a `/proc/…/stat` line (its utime and stime, in ticks of
/// 1/100 s; the fields counted after the command's closing parenthesis).
fn stat_cpu_s(stat: &str) -> f64 {
    let f: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let tick = 100.0;
    (f.get(11).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0))
        / tick
}

/// User + system CPU seconds of this process.
fn cpu_s() -> f64 {
    stat_cpu_s(&std::fs::read_to_string("/proc/self/stat").unwrap_or_default())
}

/// User + system CPU seconds of this process's threads named `name` (their whole lives),
/// from `/proc/self/task/*/stat`.
fn threads_cpu_s(name: &str) -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("stat")).ok())
        .filter(|s| {
            s.split_once(" (")
                .is_some_and(|(_, r)| r.starts_with(&format!("{name})")))
        })
        .map(|s| stat_cpu_s(&s))
        .sum()
}

/// Frames/s through `streams` stream cores of `joints` joints fed in turn (one frame each,
/// round robin), as the daemon does with many senders: with many streams their state no
/// longer fits in cache.
fn core_bench(joints: usize, streams: usize) -> f64 {
    let sk = koma::protocol::vmc::skeleton(&bone_names(joints - 1));
    let frames = core_frames(200_000 / joints.max(1) * 23);
    let cfg = PipelineConfig {
        output_delay_s: Some(0.6),
        ..Config::default_config().pipeline.pipeline_config()
    };
    let mut cores: Vec<StreamCore> = (0..streams)
        .map(|_| StreamCore::with_precision(sk.clone(), 0.01, &cfg, Precision::F32).unwrap())
        .collect();
    // A 10 s cycle generated before the clock starts, so only koma is timed.
    let cycle = vmc_value_cycle(joints, 1000);
    // Best of three runs: this machine is a VM shared with others.
    let mut best: f64 = 0.0;
    let mut f = 0;
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..frames / streams {
            let v = &cycle[f % cycle.len()];
            for s in cores.iter_mut() {
                std::hint::black_box(s.push(v));
            }
            f += 1;
        }
        best = best.max((frames / streams * streams) as f64 / t.elapsed().as_secs_f64());
    }
    best
}

/// The settings the issue measures memory with: window 30 frames, K = 10 frames — at the
/// senders' 100 Hz, 300 ms and 100 ms (written as durations: the config check converts frame
/// counts at 30 fps, where they would need a longer delay) — and koma's default delay.
const ISSUE_PIPELINE: &str =
    "[pipeline]\nwindow = \"300ms\"\nlookahead = \"100ms\"\ndelay = \"750ms\"\n";

/// Resident memory per live stream, measured on `n` in-process stream cores (55 bones,
/// the issue's settings) each fed 6 s at 100 Hz so every ring has wrapped. Returns
/// (RSS KiB per stream, live heap KiB per stream, history bytes per stream).
fn memory_per_stream(n: usize) -> (f64, f64, usize) {
    let sk = koma::protocol::vmc::skeleton(&bench_names());
    let cfg = Config::from_toml(ISSUE_PIPELINE)
        .unwrap()
        .pipeline
        .pipeline_config();
    let cycle = vmc_value_cycle(sk.joints.len(), 600);
    let rss0 = status_kb("VmRSS:");
    let heap0 = LIVE.load(Relaxed);
    let mut cores: Vec<StreamCore> = (0..n)
        .map(|_| StreamCore::with_precision(sk.clone(), 0.01, &cfg, Precision::F32).unwrap())
        .collect();
    for f in &cycle {
        for c in cores.iter_mut() {
            std::hint::black_box(c.push(f));
        }
    }
    let rss1 = status_kb("VmRSS:");
    let heap = LIVE.load(Relaxed).saturating_sub(heap0);
    let hist = cores[0].history_bytes();
    drop(cores);
    (
        (rss1.saturating_sub(rss0)) as f64 / n as f64,
        heap as f64 / n as f64 / 1024.0,
        hist,
    )
}

/// Resident memory of `koma run` with the shipped configuration, 1 s after it starts.
fn koma_start_rss_kib() -> Option<u64> {
    let exe = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/release/koma");
    let dir = std::env::temp_dir().join("koma-bench-rss");
    let _ = std::fs::create_dir_all(&dir);
    // The shipped config with its ports moved to ephemeral ones.
    let text = koma::daemon::config::DEFAULT_TOML
        .replace("127.0.0.1:39541", "127.0.0.1:0")
        .replace("127.0.0.1:39542", "127.0.0.1:0")
        .replace("127.0.0.1:39543", "127.0.0.1:0");
    let path = dir.join("koma.toml");
    std::fs::write(&path, text).ok()?;
    let mut child = std::process::Command::new(exe)
        .args(["run", "--config"])
        .arg(&path)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .ok()?;
    std::thread::sleep(Duration::from_secs(1));
    let kb = proc_status_kb(&child.id().to_string(), "VmRSS:");
    let _ = child.kill();
    let _ = child.wait();
    kb
}

/// VMC decode alone, one thread, hot: OSC walk + frame assembly of one 56-bone bundle, frames/s.
fn decode_bench() -> f64 {
    use koma::protocol::vmc::{Assembled, Assembler};
    let frames: Vec<Vec<u8>> = (0..100)
        .map(|f| vmc_frame(&bench_names(), f).remove(0))
        .collect();
    let mut asm = Assembler::new(256);
    let n = core_frames(100_000);
    let mut best: f64 = 0.0;
    for _ in 0..3 {
        let t = Instant::now();
        let mut count = 0usize;
        for i in 0..n {
            asm.datagram(&frames[i % frames.len()], usize::MAX, &mut |e| {
                if let Assembled::Frame(_) = e {
                    count += 1;
                }
            });
        }
        std::hint::black_box(count);
        best = best.max(n as f64 / t.elapsed().as_secs_f64());
    }
    best
}

fn vmc_frame(names: &[String], f: usize) -> Vec<Vec<u8>> {
    let pos = vec![Vec3::new(0.0, 0.1, 0.0); names.len()];
    let rot: Vec<Quat> = (0..names.len())
        .map(|i| Quat::from_rotation_x((f as f32 * 0.02 + i as f32).sin() * 0.5))
        .collect();
    let mut out = Vec::new();
    koma::protocol::vmc::Encoder::default().encode(
        names,
        &pos,
        &rot,
        f as f32 / 100.0,
        65000,
        &mut |d| out.push(d.to_vec()),
    );
    out
}

/// How the load generator paces its senders.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Pace {
    /// 100 Hz each, phases spread evenly over the 10 ms frame, as independent performers.
    Staggered,
    /// 100 Hz each, all in the same instant (the worst case for bursts).
    Aligned,
    /// As fast as the sender can, round robin over its sockets.
    Blast,
}

/// The load generator, in a child process (this binary again, `KOMA_BENCH_SENDER` set) so
/// its CPU is not koma's: `streams` sockets (one sender address = one stream) sending the
/// pre-encoded frames in turn for `secs`. Returns what the generator measured itself:
/// datagrams sent, its CPU seconds (on loopback a send also delivers the datagram into koma's
/// socket queue: the kernel's receive work up to the queue is done on the sender's CPU), its
/// process's wall-clock seconds and its sending's (first send to last), how far behind its
/// schedule its sends went, and its priority.
fn send_load(streams: usize, secs: f64, target: std::net::SocketAddr, pace: Pace) -> Load {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .env(
            "KOMA_BENCH_SENDER",
            format!("{target} {streams} {secs} {pace:?}"),
        )
        .stderr(std::process::Stdio::inherit())
        .output()
        .expect("the load generator runs");
    let text = String::from_utf8_lossy(&out.stdout);
    let f: Vec<f64> = text
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    let at = |i: usize| f.get(i).copied().unwrap_or(0.0);
    Load {
        sent: at(0) as u64,
        cpu: at(1),
        wall: at(2).max(1e-9),
        sending: at(3).max(1e-9),
        behind_p50_us: at(4),
        behind_p99_us: at(5),
        nice: at(6) as i32,
    }
}

/// A paced load is on schedule when its sends' p99 is at most this late (µs): a performer's
/// network jitter, well inside the 100 ms after which koma restarts a stream's clock.
const ON_SCHEDULE_US: f64 = 20_000.0;

/// What the load generator measured itself (see [`send_load`]).
struct Load {
    sent: u64,
    cpu: f64,
    wall: f64,
    sending: f64,
    /// How late its sends went against their schedule (paced loads; 0 when blasting), µs.
    behind_p50_us: f64,
    behind_p99_us: f64,
    /// Its process's nice value (the default unless `KOMA_BENCH_LOAD_NICE`: see
    /// [`sender_main`]).
    nice: i32,
}

/// The child side of [`send_load`].
fn sender_main(spec: &str) {
    let born = Instant::now();
    let f: Vec<&str> = spec.split_whitespace().collect();
    let target: std::net::SocketAddr = f[0].parse().unwrap();
    let streams: usize = f[1].parse().unwrap();
    let secs: f64 = f[2].parse().unwrap();
    let pace = match f[3] {
        "Aligned" => Pace::Aligned,
        "Blast" => Pace::Blast,
        _ => Pace::Staggered,
    };
    let frames: Vec<Vec<u8>> = (0..100)
        .map(|f| vmc_frame(&bench_names(), f).remove(0))
        .collect();
    let socks: Vec<std::net::UdpSocket> = (0..streams)
        .map(|_| std::net::UdpSocket::bind("127.0.0.1:0").unwrap())
        .collect();
    // `KOMA_BENCH_LOAD_NICE=-10`: the generator at that priority (root or CAP_SYS_NICE for a
    // negative one). At the default, beside koma's busy workers at 1000 senders its sends go
    // tenths of a second behind schedule (its `load behind`), bunching the phases it was to
    // spread, as the performers' own machines would not; at −10 it keeps closer to it but
    // takes the CPU first (docs/performance.md).
    let want_nice: Option<i32> = std::env::var("KOMA_BENCH_LOAD_NICE")
        .ok()
        .and_then(|v| v.parse().ok());
    // SAFETY: PR_SET_TIMERSLACK takes one integer and affects only this thread;
    // setpriority and getpriority take plain integers and affect only this process.
    split_cpu(true);
    let nice = unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1000 as libc::c_ulong, 0, 0, 0);
        if let Some(n) = want_nice {
            libc::setpriority(libc::PRIO_PROCESS, 0, n);
        }
        libc::getpriority(libc::PRIO_PROCESS, 0)
    };
    let start = Instant::now() + Duration::from_millis(20);
    let end = start + Duration::from_secs_f64(secs);
    let mut sent = 0u64;
    // How late each paced send went against its schedule, µs.
    let mut behind: Vec<u64> = Vec::new();
    if pace == Pace::Blast {
        let mut k = 0;
        while Instant::now() < end {
            for s in &socks {
                if s.send_to(&frames[k % frames.len()], target).is_ok() {
                    sent += 1;
                }
            }
            k += 1;
        }
    } else {
        let period = Duration::from_millis(10);
        let total = (secs * 100.0) as u32;
        behind.reserve(total as usize * streams);
        for k in 0..total {
            for (i, s) in socks.iter().enumerate() {
                let phase = match pace {
                    Pace::Staggered => period * i as u32 / streams as u32,
                    _ => Duration::ZERO,
                };
                let at = start + period * k + phase;
                let now = Instant::now();
                if at > now + Duration::from_micros(50) {
                    std::thread::sleep(at - now);
                }
                behind.push(Instant::now().saturating_duration_since(at).as_micros() as u64);
                if s.send_to(&frames[k as usize % frames.len()], target)
                    .is_ok()
                {
                    sent += 1;
                }
            }
        }
    }
    behind.sort_unstable();
    let q = |p: f64| {
        behind
            .get(((behind.len().max(1) - 1) as f64 * p) as usize)
            .copied()
            .unwrap_or(0)
    };
    println!(
        "{sent} {} {} {} {} {} {nice}",
        cpu_s(),
        born.elapsed().as_secs_f64(),
        start.elapsed().as_secs_f64(),
        q(0.5),
        q(0.99)
    );
}

/// `KOMA_BENCH_SECS`: a loopback row's length (default 5 s).
fn bench_secs() -> f64 {
    std::env::var("KOMA_BENCH_SECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5.0)
}

/// `KOMA_BENCH_WORKERS`: the VMC input's `workers` (default 0, one per core).
fn bench_workers() -> usize {
    std::env::var("KOMA_BENCH_WORKERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// What one loopback run measured.
struct DaemonRun {
    /// Frames koma took in (what the load generator sent is in `load`).
    frames_in: u64,
    /// Frames koma had taken in when the load generator stopped sending (the rest of
    /// `frames_in` was drained from the sockets after).
    in_while_sent: u64,
    /// CPU seconds: the daemon (this process less the receiver's thread), its VMC sender
    /// thread (part of `cpu`), the receiver's thread, over `wall` seconds (the load's start
    /// to the drain's end).
    cpu: f64,
    out_cpu: f64,
    sink_cpu: f64,
    wall: f64,
    /// What the load generator measured itself.
    load: Load,
    counters: Arc<Counters>,
    /// This process's RSS (KiB) before and after.
    rss0: u64,
    rss1: u64,
}

async fn daemon_run(
    streams: usize,
    secs: f64,
    pace: Pace,
    send: &str,
    workers: usize,
) -> DaemonRun {
    // The input's worker sockets bound together, as `koma run` binds them.
    let mut group = daemon::input::workers::group(
        daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap(),
        daemon::input::workers::count(workers),
    );
    let input = group.remove(0);
    let target = input.local_addr().unwrap();
    // The receiver (a game engine, say) on a thread of its own, taking a batch per
    // `recvmmsg` as a receiver that keeps up would: its CPU is timed apart from koma's.
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    sink.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let sink_addr = sink.local_addr().unwrap();
    let sink_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sink_thread = {
        let stop = sink_stop.clone();
        std::thread::Builder::new()
            .name("bench-sink".into())
            .spawn(move || {
                split_cpu(true);
                let mut rx = daemon::net::BatchReceiver::new(&sink).unwrap();
                // (quinn-udp makes the socket non-blocking: it waits here, up to the timeout.)
                sink.set_nonblocking(false).unwrap();
                while !stop.load(Relaxed) {
                    let _ = rx.recv_std(&sink);
                }
            })
            .unwrap()
    };
    let cfg = Config::from_toml(&format!(
        "{ISSUE_PIPELINE}[limits]\nmax_streams = 5000\nqueue = 100000\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\nworkers = {workers}\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\nsend = \"{}\"\n",
        sink_addr,
        send
    ))
    .unwrap();
    let counters = Arc::new(Counters::default());
    let token = CancellationToken::new();
    let rss0 = status_kb("VmRSS:");
    let d = tokio::spawn(daemon::run_with(
        cfg,
        Sockets {
            siblings: vec![group],
            inputs: vec![input],
            control: None,
            web: None,
        },
        token.clone(),
        counters.clone(),
    ));
    let (cpu0, t0) = (cpu_s(), Instant::now());
    // `KOMA_BENCH_TRACE=1`: frames in, the kernel's drops and its receive queue, every 100 ms.
    let rows = Arc::new(std::sync::Mutex::new(Vec::new()));
    let trace = std::env::var("KOMA_BENCH_TRACE").is_ok().then(|| {
        let (c, rows) = (counters.clone(), rows.clone());
        let port = target.port();
        tokio::spawn(async move {
            let t = Instant::now();
            loop {
                let (drops, queued) = udp_drops(port);
                rows.lock().unwrap().push((
                    t.elapsed().as_millis(),
                    c.frames_in.load(Relaxed),
                    drops,
                    queued,
                ));
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    });
    let load = tokio::task::spawn_blocking(move || send_load(streams, secs, target, pace))
        .await
        .unwrap();
    let in_while_sent = counters.frames_in.load(Relaxed);
    tokio::time::sleep(Duration::from_millis(300)).await;
    if let Some(t) = trace {
        t.abort();
        let mut prev = (0, 0, 0);
        for &(ms, f, d, q) in rows.lock().unwrap().iter() {
            eprintln!(
                "      {ms:>6} ms: +{:>6} frames, +{:>6} dropped, {:>8} KiB queued",
                f - prev.1,
                d - prev.2,
                q / 1024
            );
            prev = (ms, f, d);
        }
    }
    let rss1 = status_kb("VmRSS:");
    let (cpu, wall) = (cpu_s() - cpu0, t0.elapsed().as_secs_f64());
    // The VMC sender thread's share of `cpu`, and the receiver's (they live for this run
    // only).
    let out_cpu = threads_cpu_s("koma-vmc-out");
    let sink_cpu = threads_cpu_s("bench-sink");
    sink_stop.store(true, Relaxed);
    sink_thread.join().unwrap();
    token.cancel();
    let counters = d.await.unwrap().unwrap();
    DaemonRun {
        frames_in: counters.frames_in.load(Relaxed),
        in_while_sent,
        cpu: cpu - sink_cpu,
        out_cpu,
        sink_cpu,
        wall,
        load,
        counters,
        rss0,
        rss1,
    }
}

/// The same N-sender load against the Python peer (python-osc + numpy); returns (sent,
/// processed) or None when python-osc/numpy are missing.
async fn python_peer(streams: usize, secs: f64) -> Option<(u64, u64)> {
    use tokio::io::AsyncBufReadExt;
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/interop/peer_receiver.py");
    let mut child = tokio::process::Command::new("python3")
        .arg(script)
        .arg("1.5")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .ok()?;
    let mut lines = tokio::io::BufReader::new(child.stdout.take()?).lines();
    let port: u16 = lines
        .next_line()
        .await
        .ok()??
        .strip_prefix("PORT ")?
        .parse()
        .ok()?;
    let target: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().ok()?;
    let sent =
        tokio::task::spawn_blocking(move || send_load(streams, secs, target, Pace::Staggered))
            .await
            .ok()?
            .sent;
    let line = lines.next_line().await.ok()??;
    let _ = child.wait().await;
    let v: serde_json::Value = serde_json::from_str(&line).ok()?;
    Some((sent, v["frames"].as_u64()?))
}

/// CPU seconds this thread has used.
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// The physical limit: a bare receive loop draining the same datagrams from the blasting
/// load generator (other process), with `recvmmsg` (64 per call) or one `recv` per
/// datagram. Returns (datagrams/s on the wall clock, datagrams per CPU-second of the loop).
fn bare_receive(secs: f64, mmsg: bool) -> (f64, f64) {
    use std::os::fd::AsRawFd;
    let rx = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    rx.set_nonblocking(false).unwrap();
    rx.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let addr = rx.local_addr().unwrap();
    let tx = std::thread::spawn(move || send_load(4, secs, addr, Pace::Blast));
    const B: usize = 64;
    let mut bufs = vec![[0u8; 8192]; B];
    let mut n = 0u64;
    // Wait for the first datagram, then time.
    let _ = rx.recv(&mut bufs[0]);
    let (t, c0) = (Instant::now(), thread_cpu_s());
    while t.elapsed().as_secs_f64() < secs - 0.1 {
        if mmsg {
            let mut iov: Vec<libc::iovec> = bufs
                .iter_mut()
                .map(|b| libc::iovec {
                    iov_base: b.as_mut_ptr().cast(),
                    iov_len: b.len(),
                })
                .collect();
            // SAFETY: zeroed mmsghdr is valid; each points at one iovec of a live buffer.
            let mut hdrs: Vec<libc::mmsghdr> = iov
                .iter_mut()
                .map(|v| {
                    let mut h: libc::mmsghdr = unsafe { std::mem::zeroed() };
                    h.msg_hdr.msg_iov = v;
                    h.msg_hdr.msg_iovlen = 1;
                    h
                })
                .collect();
            // SAFETY: hdrs holds B headers over live buffers; the socket is open.
            let got = unsafe {
                libc::recvmmsg(
                    rx.as_raw_fd(),
                    hdrs.as_mut_ptr(),
                    B as libc::c_uint,
                    libc::MSG_WAITFORONE,
                    std::ptr::null_mut(),
                )
            };
            if got > 0 {
                n += got as u64;
            }
        } else if rx.recv(&mut bufs[0]).is_ok() {
            n += 1;
        }
    }
    let (wall, cpu) = (t.elapsed().as_secs_f64(), thread_cpu_s() - c0);
    let _ = tx.join();
    (n as f64 / wall, n as f64 / cpu.max(1e-9))
}

/// The input path in-process (decode, admission, session, pipeline, the VMC output's queue;
/// no sockets, no threads): `streams` senders at 100 Hz of made-up arrival times, a datagram
/// each in turn in batches of 32, as one loaded input worker takes them. Returns (frames/s,
/// limited poses queued, cache lines a datagram asks in ahead).
fn path_bench(streams: usize, send_change: bool) -> (f64, usize, f64) {
    use koma::daemon::path_bench::InputPath;
    let cfg = Config::from_toml(&format!(
        "{ISSUE_PIPELINE}[limits]\nmax_streams = {}\nqueue = 100000\n",
        streams.max(1)
    ))
    .unwrap();
    let mut path = InputPath::new(&cfg, send_change).unwrap();
    let frames: Vec<Vec<u8>> = (0..100)
        .map(|f| vmc_frame(&bench_names(), f).remove(0))
        .collect();
    let from: Vec<std::net::SocketAddr> = (0..streams)
        .map(|i| {
            format!("127.0.0.{}:{}", 1 + i / 50000, 10000 + i % 50000)
                .parse()
                .unwrap()
        })
        .collect();
    let base = Instant::now();
    let period = Duration::from_millis(10);
    let mut k = 0usize;
    // Batches of up to 32 datagrams (quinn-udp's `recvmmsg` batch), as a loaded input
    // worker takes them.
    let mut feed = |path: &mut InputPath, rounds: usize| {
        let mut poses = 0;
        for _ in 0..rounds {
            for (c, chunk) in from.chunks(32).enumerate() {
                let at = base + period * k as u32 + period * (c * 32) as u32 / streams as u32;
                let batch: Vec<(&[u8], std::net::SocketAddr)> = chunk
                    .iter()
                    .map(|a| (&frames[k % frames.len()][..], *a))
                    .collect();
                path.batch(&batch, at);
                poses += path.drain();
            }
            k += 1;
        }
        poses
    };
    // Warm-up: every stream past its rate estimate, its core built and its rings full —
    // in phases, timed apart when asked (`KOMA_BENCH_START`): µs a frame over each range of
    // rounds (the first frame makes the stream, the 24th ends its warm-up and builds its core).
    let show_start = std::env::var("KOMA_BENCH_START").is_ok();
    let mut done = 0;
    for upto in [1, 23, 24, 40, 120] {
        let t = Instant::now();
        feed(&mut path, upto - done);
        if show_start {
            let us = t.elapsed().as_secs_f64() * 1e6 / ((upto - done) * streams) as f64;
            eprintln!("      start, {streams} senders, frames {done}..{upto}: {us:.2} µs/frame");
        }
        done = upto;
    }
    assert_eq!(path.streams(), streams);
    let rounds = (core_frames(300_000) / streams).max(1);
    let t = Instant::now();
    let poses = feed(&mut path, rounds);
    let rate = (rounds * streams) as f64 / t.elapsed().as_secs_f64();
    (rate, poses, path.noted_lines())
}

fn main() {
    if let Ok(spec) = std::env::var("KOMA_BENCH_SENDER") {
        return sender_main(&spec);
    }
    let rss_start = status_kb("VmRSS:");
    println!("koma live benchmark");
    println!(
        "1. core pipeline (speed, causal filter, detector, timing, limited output), one thread:"
    );
    for j in [23usize, 55] {
        println!(
            "   {j:>3} joints: {:>10.0} frames/s   (target ≥ 1 M frames/s for 23 joints)",
            core_bench(j, 1)
        );
    }
    for n in [100usize, 1000] {
        println!(
            "    55 joints, {n:>4} streams in turn: {:>10.0} frames/s   (state out of cache, as in the daemon)",
            core_bench(55, n)
        );
    }
    println!(
        "   VMC decode (OSC walk + frame assembly, 56 bones): {:>10.0} frames/s",
        decode_bench()
    );
    // `KOMA_BENCH_PATH=1000` runs that many senders alone (send = change).
    let paths: Vec<(usize, bool)> = match std::env::var("KOMA_BENCH_PATH") {
        Ok(n) => n
            .split(',')
            .filter_map(|x| x.parse().ok())
            .map(|n| (n, true))
            .collect(),
        Err(_) => vec![(1, true), (100, true), (1000, true), (100, false)],
    };
    for (n, change) in paths {
        let (rate, poses, lines) = path_bench(n, change);
        println!(
            "   input path in-process (decode, admission, pipeline, the VMC output's queue; {}), {n:>4} senders in turn: {rate:>9.0} frames/s = {:.2} µs/frame ({poses} poses queued; {lines:.0} lines asked into cache ahead of each datagram)",
            if change { "send = change" } else { "every frame" },
            1e6 / rate
        );
    }
    if std::env::var("KOMA_BENCH_ONLY").is_ok_and(|v| v == "path") {
        return;
    }
    if std::env::var("KOMA_BENCH_ONLY").is_ok_and(|v| v == "core") {
        return;
    }
    let names = bench_names();
    let one = vmc_frame(&names, 0).remove(0);
    let probe = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    let granted = daemon::input::workers::set_receive_buffer(
        &probe,
        koma::core::settings::inputs::RECEIVE_BUFFER,
    )
    .unwrap_or(0);
    println!(
        "   receive buffer per worker socket: {} KiB granted of the {} KiB asked (net.core.rmem_max, or forced with CAP_NET_ADMIN)",
        granted >> 10,
        koma::core::settings::inputs::RECEIVE_BUFFER >> 10
    );
    // Before the runtime: its threads, and the VMC sender's, keep to koma's CPU.
    let split = split_cpu(false).map_or(String::new(), |_| {
        "; SPLIT (`KOMA_BENCH_SPLIT=1`): koma and all its threads on CPU 0, the load generator and the receiver on CPU 1".to_string()
    });
    println!("2. daemon on loopback: N VMC senders at 100 Hz, 55 bones, one {}-byte bundle a frame (a separate process, phases spread over the frame) → koma (input workers = {} (0: one per core), tokio a thread per core, VMC sender thread) → a receiver; window 30, K = 10, D = 750 ms; {} s each{split}", one.len(), bench_workers(), bench_secs());
    let rt = koma::runtime::runtime().unwrap();
    let list: Vec<usize> = std::env::var("KOMA_BENCH_STREAMS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or(vec![1, 100, 300, 1000, 2000]);
    println!(
        "   {:>5} {:>9} {:>9} {:>7} {:>8} {:>10} {:>8} {:>8} {:>13} {:>8} {:>13} {:>10} {:>10} {:>10} {:>10} {:>10} {:>7} {:>11}  µs/frame: decode pipeline out",
        "N",
        "sent",
        "frames in",
        "lost %",
        "kdropped",
        "koma CPU",
        "out CPU",
        "load CPU",
        "load behind",
        "sink CPU",
        "CPU/stream",
        "lat p50",
        "lat p99",
        "lat p99.9",
        "send±p50",
        "send±p99",
        "late %",
        "RSS/stream",
    );
    let us = |v: &std::sync::atomic::AtomicU64| v.load(Relaxed) as f64 * 1e-3;
    let load_nice = std::cell::Cell::new(0);
    let row = |label: String, n: usize, pace: Pace, send: &str| {
        let secs = bench_secs();
        let DaemonRun {
            frames_in: got,
            cpu,
            out_cpu,
            sink_cpu,
            wall,
            load,
            counters: c,
            rss0,
            rss1,
            ..
        } = rt.block_on(daemon_run(n, secs, pace, send, bench_workers()));
        let sent = load.sent;
        load_nice.set(load.nice);
        let lost = sent.saturating_sub(got) as f64 / sent.max(1) as f64 * 100.0;
        let q = |p: f64| {
            c.latency_quantile_us(p)
                .map_or("-".to_string(), |u| format!("<{u}µs"))
        };
        let j = |p: f64| {
            c.jitter_quantile_us(p)
                .map_or("-".to_string(), |u| format!("<{u}µs"))
        };
        // Of the live poses sent (one latency sample each), those handed over late.
        let poses: u64 = c.latency_us.iter().map(|b| b.load(Relaxed)).sum();
        let late = c.vmc_late_poses.load(Relaxed) as f64 / poses.max(1) as f64 * 100.0;
        println!(
            "   {label:>5} {sent:>9} {got:>9} {lost:>6.2}% {:>8} {:>6.1} % {:>6.1} % {:>6.1} % {:>13} {:>6.1} % {:>8.3} ms/s {:>10} {:>10} {:>10} {:>10} {:>10} {late:>6.1}% {:>7} KiB {:>6.1} {:>6.1} {:>6.1}",
            c.kernel_dropped.load(Relaxed),
            cpu / wall * 100.0,
            out_cpu / wall * 100.0,
            load.cpu / load.wall * 100.0,
            format!(
                "{:.1}/{:.1} ms",
                load.behind_p50_us / 1e3,
                load.behind_p99_us / 1e3
            ),
            sink_cpu / wall * 100.0,
            cpu * 1000.0 / wall / n as f64,
            q(0.5),
            q(0.99),
            q(0.999),
            j(0.5),
            j(0.99),
            (rss1.saturating_sub(rss0)) / n as u64,
            (us(&c.input_ns) - us(&c.pipeline_ns)) / got.max(1) as f64,
            us(&c.pipeline_ns) / got.max(1) as f64,
            us(&c.vmc_out_ns) / got.max(1) as f64,
        );
        // Held: nothing lost, and the load as offered — its sends within
        // `ON_SCHEDULE_US` of their times (a generator that fell behind offered less).
        (
            sent > 0 && got == sent,
            load.behind_p99_us <= ON_SCHEDULE_US,
        )
    };
    let only_sat = std::env::var("KOMA_BENCH_ONLY").is_ok_and(|v| v == "saturation");
    // The largest N that lost nothing with the load on schedule, and with it behind.
    let (mut held, mut held_behind) = (None, None);
    for &n in list.iter().filter(|_| !only_sat) {
        match row(n.to_string(), n, Pace::Staggered, "change") {
            (true, true) => held = held.max(Some(n)),
            (true, false) => held_behind = held_behind.max(Some(n)),
            _ => {}
        }
    }
    // The same senders all in the same instant: N poses fall due at once.
    for &n in list.iter().filter(|&&n| n > 1).filter(|_| !only_sat) {
        row(format!("{n}*"), n, Pace::Aligned, "change");
    }
    // The shipped default sends the held pose every source frame: ten times the samples.
    for &n in list
        .iter()
        .filter(|&&n| n == 1 || n == 100)
        .filter(|_| !only_sat)
    {
        row(format!("{n}e"), n, Pace::Staggered, "every-frame");
    }
    let show = |n: Option<usize>| n.map_or("none".to_string(), |n| n.to_string());
    println!(
        "   largest N held with zero loss, the load on schedule (its p99 behind ≤ {} ms): {} (target: 1000){}",
        ON_SCHEDULE_US / 1000.0,
        show(held),
        match held_behind.filter(|&b| held.is_none_or(|h| b > h)) {
            Some(b) => format!("; {b} with the load behind its schedule (it offered less)"),
            None => String::new(),
        }
    );
    println!("   (kdropped = koma's `kernel_dropped`, the datagrams the kernel dropped at koma's sockets; koma CPU = the daemon (this process less the receiver's thread) in % of one core over the row's wall clock (the load's start to the end of the 300 ms drain after it); out CPU = koma's VMC sender thread, part of koma CPU; load CPU = the load generator's process over its own life (on loopback its sends also do the kernel's receive work up to koma's socket queues); load behind = how late the generator's sends went against their schedule, p50/p99 (it ran at nice {}, `KOMA_BENCH_LOAD_NICE`: at the default priority koma's busy workers slow it as they would not slow the performers' own machines); sink CPU = the receiver koma sends to, a thread of this process taking a `recvmmsg` batch at a time (koma CPU + load CPU + sink CPU near 200 % = both cores of this machine taken); lat = koma's own time from a pose ready (arrived and due) to sent; send± = send time against the ideal grid; late % = the live poses handed to the VMC output after their send time (`vmc_late_poses`, of all sent: the datagram that decided one arrived more than D after its source time on the stream's clock, which follows its earliest arrivals; the pipeline's lookahead takes all of D but 0–20 ms, so a datagram that much late decides a late pose — at N = 1000 the load behind its schedule, and the inputs behind the load, their socket queues holding that much, `KOMA_BENCH_TRACE=1`); VMC out sends each new drawing (`send = \"change\"`) except e = every frame (the shipped default); * = all senders in the same instant, so N poses fall due at once; sent below N × 500 means the one-thread load generator fell behind)", load_nice.get());
    if std::env::var("KOMA_BENCH_ONLY").is_ok_and(|v| v == "rows") {
        return;
    }
    // Saturation: senders as fast as they go.
    let DaemonRun {
        frames_in: got,
        in_while_sent,
        cpu,
        out_cpu,
        sink_cpu,
        wall,
        load,
        counters: c,
        ..
    } = rt.block_on(daemon_run(100, 3.0, Pace::Blast, "change", bench_workers()));
    let ns = |v: &std::sync::atomic::AtomicU64| v.load(Relaxed) as f64 * 1e-9;
    let (input, pipe, out) = (ns(&c.input_ns), ns(&c.pipeline_ns), ns(&c.vmc_out_ns));
    // While the load was sent: what koma drained from its sockets after is not its rate.
    let sent = load.sent;
    let koma_rate = in_while_sent as f64 / load.sending;
    let per_cpu = got as f64 / cpu.max(1e-9);
    println!(
        "   saturation (100 senders blasting, 3 s): sent {:.0}/s, koma took {koma_rate:.0} frames/s while they sent ({:.1} % of sent; {} more drained from its sockets after) on {:.0} % CPU (its VMC sender thread {:.0} %) = {per_cpu:.0} frames per CPU-second (the load generator: {:.0} % CPU; the receiver: {:.0} %)",
        sent as f64 / load.sending,
        in_while_sent as f64 / sent.max(1) as f64 * 100.0,
        got - in_while_sent,
        cpu / wall * 100.0,
        out_cpu / wall * 100.0,
        load.cpu / load.wall * 100.0,
        sink_cpu / wall * 100.0
    );
    println!(
        "   per frame taken: {:.1} µs of CPU in all; handled (wall clock, so a preempted worker's wait counts too): decode, admission and session {:.1} µs, pipeline {:.1} µs (timed on one frame in 8), VMC encode + send {:.1} µs",
        cpu / got.max(1) as f64 * 1e6,
        (input - pipe) / got.max(1) as f64 * 1e6,
        pipe / got.max(1) as f64 * 1e6,
        out / got.max(1) as f64 * 1e6,
    );
    if bench_workers() != 1 {
        let one = rt.block_on(daemon_run(100, 3.0, Pace::Blast, "change", 1));
        println!(
            "   the same with one input worker: sent {:.0}/s, koma took {:.0} frames/s on {:.0} % CPU",
            one.load.sent as f64 / one.load.sending,
            one.in_while_sent as f64 / one.load.sending,
            one.cpu / one.wall * 100.0
        );
    }
    let (mm_wall, mm_cpu) = bare_receive(3.0, true);
    let (r_wall, r_cpu) = bare_receive(3.0, false);
    println!(
        "   bare receive loop, same datagrams from the same blasting sender: recvmmsg {mm_wall:.0}/s ({mm_cpu:.0} per CPU-second), recv {r_wall:.0}/s ({r_cpu:.0} per CPU-second)"
    );
    println!(
        "   koma / recvmmsg: {:.0} % on the wall clock, {:.0} % per CPU-second (target ≥ 50 %)",
        koma_rate / mm_wall * 100.0,
        per_cpu / mm_cpu * 100.0
    );
    if only_sat {
        return;
    }
    println!("3. the peer a user would otherwise write (python-osc + numpy: speed, causal average, paper rule, hold), same senders:");
    let mut py_rate: f64 = 0.0;
    for n in [1usize, 10, 100] {
        match rt.block_on(python_peer(n, 5.0)) {
            Some((sent, got)) => {
                py_rate = py_rate.max(got as f64 / 5.0);
                println!(
                    "   {n:>5} senders: sent {sent}, processed {got}, lost {:.1} %",
                    sent.saturating_sub(got) as f64 / sent.max(1) as f64 * 100.0
                );
                if n == 100 {
                    println!(
                        "   ratio: the peer tops out at {py_rate:.0} frames/s; koma took {koma_rate:.0} frames/s at saturation ({:.0}×) and every frame of 100 senders (10,000 frames/s) above",
                        koma_rate / py_rate.max(1.0)
                    );
                }
            }
            None => {
                println!("   python-osc or numpy missing (pip install python-osc numpy)");
                break;
            }
        }
    }
    let (per, heap, hist) = memory_per_stream(300);
    match koma_start_rss_kib() {
        Some(kb) => println!("4. memory: `koma run` (shipped config) {:.1} MB RSS at start (target ≤ 20 MB); this bench binary {rss_start} KiB", kb as f64 / 1024.0),
        None => println!("4. memory: `koma run` not built (cargo build --release); this bench binary {rss_start} KiB RSS at start"),
    }
    println!("   per stream, 300 stream cores in-process (55 bones, window 30, K = 10, D = 750 ms, 6 s each): {per:.0} KiB RSS each; live heap {heap:.0} KiB, of which the pose history {:.0} KiB (target ≤ 256 KiB)", hist as f64 / 1024.0);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/bvh/assimp_Boxing_Toes.bvh");
    if root.exists() {
        let t = Instant::now();
        let reps = 20;
        for _ in 0..reps {
            std::hint::black_box(koma::bvh::read_file(&root).unwrap());
        }
        let koma_ms = t.elapsed().as_secs_f64() * 1000.0 / reps as f64;
        let py = std::process::Command::new("python3")
            .args(["-c", "import bvhio,sys,time\nt=time.perf_counter()\nfor _ in range(3): bvhio.readAsBvh(sys.argv[1])\nprint((time.perf_counter()-t)/3*1000)"])
            .arg(&root)
            .output();
        let py_ms = py.ok().filter(|o| o.status.success()).and_then(|o| {
            String::from_utf8_lossy(&o.stdout)
                .trim()
                .parse::<f64>()
                .ok()
        });
        match py_ms {
            Some(p) => println!("5. parse assimp_Boxing_Toes.bvh: koma {koma_ms:.1} ms, bvhio (Python) {p:.0} ms — {:.0}×", p / koma_ms),
            None => println!("5. parse assimp_Boxing_Toes.bvh: koma {koma_ms:.1} ms (bvhio not installed)"),
        }
    }
}
