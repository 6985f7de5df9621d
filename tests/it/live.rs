//! Issue 13's live path against real peers: a python-osc VMC performer (a real capture at
//! 30, 100 and 120 fps) and a python-osc marionette recording arrival times — exact-pose
//! latency at the shipped delay, no gap or burst through start-up, a stall and the end of a
//! stream, routing of two named performers, recorded frame rates, pass-through in step, and
//! live control held to D — plus the stream counters' bookkeeping.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use koma::bvh::retarget::{BoneMap, Retarget};
use koma::core::skeleton::Pose;
use koma::core::timing::Grid;
use serde_json::Value;
use tokio::net::UdpSocket;

use crate::common::{load, start};
use crate::daemon::{config, osc, udp};
use crate::interop::{python_module, script};

/// Writes `frames` frames of a corpus capture from `first` on, as the Unity bones koma's own
/// replay would send (names, then per frame position and quaternion per bone, f32), for the
/// python-osc performer to play. Returns the frame time of the capture.
fn write_capture(path: &Path, file: &str, first: usize, frames: usize) -> f64 {
    let m = load(file);
    let map = BoneMap::detect(&m.skeleton).unwrap();
    let rt = Retarget::new(&m.skeleton, &map).unwrap();
    let names: Vec<&str> = rt.names().collect();
    let frames = frames.min(m.frames() - first);
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let header = serde_json::json!({"names": names, "frames": frames});
    writeln!(out, "{header}").unwrap();
    let (mut pose, mut pos, mut rot) = (Pose::default(), Vec::new(), Vec::new());
    for f in first..first + frames {
        m.skeleton.pose_into(m.frame(f), &mut pose);
        rt.convert(&m.skeleton, &pose, &mut pos, &mut rot);
        for (p, q) in pos.iter().zip(&rot) {
            for v in [p.x, p.y, p.z, q.x, q.y, q.z, q.w] {
                out.write_all(&v.to_le_bytes()).unwrap();
            }
        }
    }
    m.frame_time
}

/// The python-osc marionette, listening; its port.
fn marionette(idle_s: &str) -> (Child, u16) {
    let mut child = Command::new("python3")
        .arg(script("vmc_marionette.py"))
        .arg(idle_s)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.as_mut().unwrap())
        .read_line(&mut first)
        .unwrap();
    let port = first
        .trim()
        .strip_prefix("PORT ")
        .expect(&first)
        .parse()
        .unwrap();
    (child, port)
}

/// The JSON line a python peer prints when it is done.
fn json_of(child: Child) -> Value {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "python peer failed");
    let text = String::from_utf8(out.stdout).unwrap();
    serde_json::from_str(text.lines().last().expect("a JSON line")).unwrap()
}

/// Starts the python-osc performer playing `data` to `port` at `fps`.
fn performer(port: u16, data: &Path, fps: f64, extra: &[&str]) -> Child {
    Command::new("python3")
        .arg(script("vmc_performer.py"))
        .args(["--port", &port.to_string(), "--fps", &fps.to_string()])
        .arg("--data")
        .arg(data)
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap()
}

/// What the performer sent: per frame (scheduled ns, sent ns, digest), blend shapes (sent ns,
/// value).
struct Sent {
    frames: Vec<(i64, i64, String)>,
    blends: Vec<(i64, f64)>,
}

fn sent_of(v: &Value) -> Sent {
    Sent {
        frames: v["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                (
                    f[0].as_i64().unwrap(),
                    f[1].as_i64().unwrap(),
                    f[2].as_str().unwrap().to_string(),
                )
            })
            .collect(),
        blends: v["blends"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| (b[0].as_i64().unwrap(), b[1].as_f64().unwrap()))
            .collect(),
    }
}

/// Frames as (arrival ns, digest) and blend shapes as (arrival ns, value).
type Arrivals = (Vec<(i64, String)>, Vec<(i64, f64)>);

/// What the marionette received: frames (arrival ns, digest), blend shapes (arrival ns, value).
fn received_of(v: &Value) -> Arrivals {
    let frames = v["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f[0].as_i64().unwrap(), f[1].as_str().unwrap().to_string()))
        .collect();
    let blends = v["blends"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| (b[0].as_i64().unwrap(), b[2].as_f64().unwrap()))
        .collect();
    (frames, blends)
}

/// koma's `/koma/drawing` events (kind, grid frame, source time) on `sock`, until
/// `/koma/stream/end`.
fn drawings_until_end(
    sock: std::net::UdpSocket,
) -> std::thread::JoinHandle<Vec<(String, u64, f64)>> {
    std::thread::spawn(move || {
        sock.set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        let mut buf = vec![0u8; 65536];
        let mut out = Vec::new();
        loop {
            let n = sock.recv(&mut buf).expect("events stopped arriving");
            let Ok((_, rosc::OscPacket::Message(m))) = rosc::decoder::decode_udp(&buf[..n]) else {
                continue;
            };
            match (m.addr.as_str(), m.args.as_slice()) {
                (
                    "/koma/drawing",
                    [_, _, rosc::OscType::String(kind), rosc::OscType::Int(g), rosc::OscType::Double(t)],
                ) => out.push((kind.clone(), *g as u64, *t)),
                ("/koma/stream/end", _) => return out,
                _ => {}
            }
        }
    })
}

/// A runtime for the daemon whose threads run at the priority `koma run` has (nice 0), even
/// when the test runner was niced to make room for builds: the tests measure koma against a
/// build at a lower priority, as a user's machine has it. (Allowed to root, as CI runs;
/// otherwise the threads keep the runner's priority.) The VMC sender thread raises itself.
fn daemon_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .on_thread_start(|| {
            // SAFETY: gettid and get/setpriority take plain integers and affect only this
            // thread.
            unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                if libc::getpriority(libc::PRIO_PROCESS, tid) > 0 {
                    libc::setpriority(libc::PRIO_PROCESS, tid, 0);
                }
            }
        })
        .build()
        .unwrap()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

const MS: f64 = 1e6;

/// Issue 13, item 7: the stream counters add up — started = ended (nothing left running),
/// timed out ≤ ended — for a sender of pass-through alone (no stream starts), a VMC stream
/// that times out, and one whose skeleton changes mid-way (two streams, both ended).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_counters_add_up_with_passthrough_alone() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let out = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"200ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\npassthrough = \"immediate\"\n",
        out.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
    let blend = osc(
        "/VMC/Ext/Blend/Val",
        vec![rosc::OscType::String("A".into()), rosc::OscType::Float(0.5)],
    );
    let face = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for _ in 0..20 {
        face.send_to(&blend, target).await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // A body: 30 frames of three bones, then a fourth bone appears (a new skeleton).
    let body = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut enc = koma::protocol::vmc::Encoder::default();
    for f in 0..60 {
        let n = if f < 30 { 3 } else { 4 };
        let names: Vec<String> = ["Root", "Hips", "Spine", "Head"][..n]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let pos = vec![glam::Vec3::ZERO; n];
        let rot = vec![glam::Quat::from_rotation_y(f as f32 * 0.02); n];
        let mut dgrams = Vec::new();
        enc.encode(&names, &pos, &rot, f as f32 / 100.0, 65000, &mut |d| {
            dgrams.push(d.to_vec())
        });
        for d in dgrams {
            body.send_to(&d, target).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    // Both senders fall silent and time out.
    tokio::time::sleep(Duration::from_millis(700)).await;
    token.cancel();
    let c = handle.await.unwrap();
    let get = |x: &std::sync::atomic::AtomicU64| x.load(Relaxed);
    assert_eq!(get(&c.skeleton_changes), 1);
    assert_eq!(get(&c.streams_started), 2, "{:?}", c.snapshot());
    assert_eq!(get(&c.streams_ended), 2, "{:?}", c.snapshot());
    assert_eq!(
        get(&c.streams_timed_out),
        1,
        "the second body stream timed out; the face sender never was a stream: {:?}",
        c.snapshot()
    );
}

/// The shipped configuration (D = 125 ms: a 100 fps stream runs at its floor, 170 ms; every-frame VMC out, pass-through in step) between a
/// python-osc performer playing a real 100 fps capture (with a 1 s stall and blend shapes)
/// and a python-osc marionette. One run measures:
///
/// - **Exact key poses**: every key drawing arrives bit for bit as the performer sent that
///   frame (f32 digests of every bone).
/// - **Latency**: a key drawing is shown from the first output frame of its grid frame, so its
///   latency is its first arrival less the performer's *scheduled* time for that output
///   frame's source frame. Against the schedule (not the send: the performer itself is late
///   now and then, and koma keeps the stream's clock, not each datagram's) koma can only be
///   late, never early: no key pose arrives before D. Its median is within a few ms of D (the
///   median, because on a shared 2-core machine one scheduler hiccup can delay a send by
///   several ms, which is not the delay a user sees). Key poses after the stall are not in
///   these figures: the stream's clock then catches up with the sender's (measured in the note).
/// - **Timing of the output**: from the first frame out to the last — start-up, the stall
///   (the held pose re-sent), the end of the stream and its idle timeout — no gap over 60 ms
///   at 100 Hz (one scheduler hiccup allowed, see below), and no burst (it was 20–28 frames within 5 ms): never three frames within
///   5 ms, at most one gap under 4 ms (see below).
/// - **Start-up**: nothing before D after the performer's first frame.
/// - **Pass-through**: each blend shape arrives D after it was sent (never before), median
///   within a few ms.
/// - **Frame rate**: the recording says 100 fps.
#[test]
fn python_osc_performer_and_marionette_at_the_shipped_config() {
    if !python_module("pythonosc") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("boxing.bin");
    let ft = write_capture(&data, "assimp_Boxing_Toes.bvh", 300, 700);
    assert!((ft - 0.01).abs() < 1e-9);
    let (mar, mport) = marionette("1.0");
    let input = udp();
    let iport = input.local_addr().unwrap().port();
    let events = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let rec = dir.path().join("rec");
    // The shipped pipeline, limits and VMC output settings: only the addresses are the test's.
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:{iport}\"\n\
         [[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:{mport}\"\n\
         [[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n\
         [[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n",
        events.local_addr().unwrap(),
        rec.display()
    ));
    let shipped_d = cfg.pipeline.pipeline_config().output_delay_s.unwrap();
    assert_eq!(shipped_d, 0.125, "the shipped D");
    // A 100 fps stream runs at its floor, 170 ms: half the 200 ms stop scale, 50 ms of stop
    // lookahead and the 20 ms the drawings are decided before they are due.
    let d = koma::core::pipeline::live_floor_s(0.01).max(shipped_d);
    assert!((d - 0.17).abs() < 1e-9, "{d}");
    let shipped = koma::daemon::config::Config::from_toml(
        &std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/koma.toml")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        format!("{:?}", shipped.pipeline.pipeline_config()),
        format!("{:?}", cfg.pipeline.pipeline_config()),
        "the defaults are config/koma.toml's"
    );
    let rt = daemon_runtime();
    let (token, daemon) = rt.block_on(start(cfg, vec![input], None));
    let drawings = drawings_until_end(events);
    let stall_at = 400;
    let perf = performer(
        iport,
        &data,
        100.0,
        &[
            "--stall-at",
            &stall_at.to_string(),
            "--stall-s",
            "1.0",
            "--blend-every",
            "10",
        ],
    );
    let sent = sent_of(&json_of(perf));
    let (frames, blends) = received_of(&json_of(mar));
    token.cancel();
    let c = rt.block_on(daemon).unwrap();
    let drawings = drawings.join().unwrap();
    assert_eq!(
        c.frames_in.load(Relaxed),
        sent.frames.len() as u64,
        "{:?}",
        c.snapshot()
    );
    let mut late: Vec<f64> = sent.frames.iter().map(|f| (f.1 - f.0) as f64).collect();
    let late_med = median(&mut late);
    eprintln!(
        "performer: sends after their schedule median {:.2} ms, 99th percentile {:.2} ms, max {:.2} ms",
        late_med / MS,
        late[late.len() * 99 / 100] / MS,
        late[late.len() - 1] / MS
    );
    let d_ns = d * 1e9;

    // Exact key poses, and their latency against the performer's schedule.
    let grid = Grid { fps: 24.0, on: 1 };
    let slot = |g: u64| (0..).find(|&j| grid.floor(j as f64 * ft) >= g).unwrap();
    let (mut lat, mut lat_sent, mut missing) = (Vec::new(), Vec::new(), Vec::new());
    let mut after_stall = Vec::new();
    let keys: Vec<&(String, u64, f64)> = drawings.iter().filter(|d| d.0 == "key").collect();
    for &(_, g, src) in &keys {
        let k = (src / ft).round() as usize;
        let (_, sent_k, digest) = &sent.frames[k];
        let Some(&(at, _)) = frames.iter().find(|(at, h)| h == digest && at >= sent_k) else {
            missing.push(k);
            continue;
        };
        let j = slot(*g);
        if j < stall_at - 30 {
            lat.push((at - sent.frames[j].0) as f64);
            lat_sent.push((at - sent_k) as f64);
        } else {
            after_stall.push((at - sent.frames[j].0) as f64);
        }
    }
    assert!(keys.len() >= 20, "{} key drawings", keys.len());
    assert!(
        missing.is_empty(),
        "key poses not received bit for bit (frames {missing:?} of {} keys)",
        keys.len()
    );
    let earliest = lat.iter().copied().fold(f64::MAX, f64::min);
    let med = median(&mut lat);
    let med_sent = median(&mut lat_sent);
    eprintln!(
        "exact key poses: {} keys, {} before the stall: latency against the schedule median {:.2} ms, min {:.2} ms, max {:.2} ms; against the key frame's own send median {:.2} ms (min {:.2}, max {:.2})",
        keys.len(),
        lat.len(),
        med / MS,
        earliest / MS,
        lat.last().unwrap() / MS,
        med_sent / MS,
        lat_sent[0] / MS,
        lat_sent.last().unwrap() / MS
    );
    let ms = |v: &[f64]| {
        v.iter()
            .map(|x| (x / MS * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    };
    eprintln!(
        "key latencies (ms) before the stall {:?}, after it {:?}",
        ms(&lat),
        ms(&after_stall)
    );
    assert!(lat.len() >= 8, "{} keys before the stall", lat.len());
    assert!(
        earliest >= d_ns - 0.5 * MS,
        "a key pose {:.2} ms after its slot",
        earliest / MS
    );
    assert!(
        (med - d_ns).abs() <= 4.0 * MS,
        "median key latency {:.2} ms",
        med / MS
    );

    // The output keeps time: start-up, stall, end, idle timeout.
    let at: Vec<f64> = frames.iter().map(|f| f.0 as f64).collect();
    let gaps: Vec<f64> = at.windows(2).map(|w| w[1] - w[0]).collect();
    let worst = gaps.iter().copied().fold(0.0, f64::max);
    let threes = at.windows(3).filter(|w| w[2] - w[0] < 5.0 * MS).count();
    let close = gaps.iter().filter(|g| **g < 2.0 * MS).count();
    let smallest = gaps.iter().copied().fold(f64::MAX, f64::min);
    let first_after = at[0] - sent.frames[0].0 as f64;
    let stall_t = sent.frames[stall_at].0 as f64;
    // Each gap under 4 ms: how long, and when against the performer's stall (s).
    let small: Vec<String> = at
        .windows(2)
        .filter(|w| w[1] - w[0] < 4.0 * MS)
        .map(|w| {
            format!(
                "{:.1} ms at {:+.2} s",
                (w[1] - w[0]) / MS,
                (w[1] - stall_t) / 1e9
            )
        })
        .collect();
    eprintln!("gaps under 4 ms: {small:?}");
    let stall_worst = at
        .windows(2)
        .filter(|w| w[1] > stall_t - 1.3e9 && w[0] < stall_t + 1.3e9)
        .map(|w| w[1] - w[0])
        .fold(0.0, f64::max);
    let end_t = sent.frames.last().unwrap().1 as f64;
    let end_worst = at
        .windows(2)
        .filter(|w| w[1] > end_t)
        .map(|w| w[1] - w[0])
        .fold(0.0, f64::max);
    eprintln!(
        "output: {} frames over {:.2} s; largest gap {:.1} ms (around the stall {:.1} ms, after the last input {:.1} ms), smallest {:.1} ms; gaps under 2 ms: {close}; 3 frames within 5 ms: {threes}; first frame {:.2} ms after the performer's first; held re-sends {}",
        at.len(),
        (at[at.len() - 1] - at[0]) / 1e9,
        worst / MS,
        stall_worst / MS,
        end_worst / MS,
        smallest / MS,
        first_after / MS,
        c.vmc_held_resends.load(Relaxed)
    );
    // At the shipped D the pipeline's lookahead fits with room to spare: a pose is handed to
    // the output after its send time only when the performer's datagram was itself late (a
    // scheduler hiccup). Seen: 1 of ~1000 (after the stall).
    let late = c.vmc_late_poses.load(Relaxed);
    assert!(
        late * 20 <= at.len() as u64,
        "{late} poses handed to the output after their send time, of {}",
        at.len()
    );
    // No gap over 60 ms, allowing one scheduler hiccup: on this shared VM a thread at nice
    // −10 (koma's sender, as root) is now and then not run for 60–70 ms while builds load
    // both cores; such a gap is the machine's, and one is allowed if under 100 ms.
    let over60 = gaps.iter().filter(|g| **g > 60.0 * MS).count();
    assert!(
        worst < 100.0 * MS && over60 <= 1,
        "gaps in the output: {over60} over 60 ms, the largest {:.1} ms",
        worst / MS
    );
    // koma's sender keeps a stream's frames half a period (5 ms) apart; a frame's last
    // datagram can still arrive closer to the next one's when the sender is preempted
    // between its datagrams (one `sendmmsg` of four bundles), or its send does other
    // traffic's receive work on loopback, now and then on a busy machine. While the suite's
    // other tests (a browser, loopback floods) ran beside it: 0–2 such pairs in ~1000 frames
    // before the VMC sender's queue became `daemon::sinks::vmc::queue`, 0–3 after, once 4 in CI; alone
    // 0–1. Up to 1 % of the frames are allowed, and never three frames together: the failure
    // this guards against was 20–28 frames within 5 ms.
    let under4 = small.len();
    assert!(
        threes == 0 && under4 * 100 <= at.len(),
        "bursts: {under4} gaps under 4 ms, {threes} × 3 frames within 5 ms"
    );
    assert!(
        first_after >= d_ns - 0.5 * MS,
        "start-up: first frame {:.2} ms",
        first_after / MS
    );
    // Every frame of the take was shown, and the hold covered the stall and the idle time.
    assert!(
        at.len() >= sent.frames.len(),
        "{} frames out of {}",
        at.len(),
        sent.frames.len()
    );
    assert!(c.vmc_held_resends.load(Relaxed) >= 150);
    // Decide on deadline (issue 32): the performer's last pose is shown about D after their
    // last frame, not after the idle timeout (it was 2.19 s): the last change of pose
    // arrives within D + 150 ms of the last input, and it is the last frame sent. It can
    // come up to a grid frame before D: the last pose is drawn on the grid frame the last
    // frame's time falls in, and shown from that grid frame's first output frame (seen:
    // 149.5 and 157.5 ms at D = 170 ms; the stream's clock adds a few ms either way).
    let last_change = frames
        .windows(2)
        .rev()
        .find(|w| w[1].1 != w[0].1)
        .map(|w| w[1].clone())
        .unwrap();
    let after_last = last_change.0 as f64 - end_t;
    eprintln!(
        "end of the take: the last change of pose arrived {:.1} ms after the last input (D = {:.0} ms)",
        after_last / MS,
        d * 1e3
    );
    assert!(
        after_last <= d_ns + 150.0 * MS && after_last >= d_ns - (1000.0 / 24.0 + 5.0) * MS,
        "the last pose change {:.1} ms after the last input",
        after_last / MS
    );
    assert_eq!(
        &last_change.1,
        &sent.frames.last().unwrap().2,
        "the last pose is the last frame sent"
    );

    // Pass-through in step with the bones.
    let mut blend_lat = Vec::new();
    for (t, v) in &sent.blends {
        let (arr, _) = blends
            .iter()
            .find(|b| b.1 == *v)
            .unwrap_or_else(|| panic!("blend shape {v} not passed through"));
        blend_lat.push((arr - t) as f64);
    }
    let blend_min = blend_lat.iter().copied().fold(f64::MAX, f64::min);
    let blend_med = median(&mut blend_lat);
    eprintln!(
        "pass-through: {} blend shapes, latency median {:.2} ms, min {:.2} ms, max {:.2} ms",
        blend_lat.len(),
        blend_med / MS,
        blend_min / MS,
        blend_lat.last().unwrap() / MS
    );
    assert!(
        blend_min >= d_ns - 0.5 * MS,
        "a blend shape {:.2} ms after it was sent",
        blend_min / MS
    );
    assert!(
        (blend_med - d_ns).abs() <= 4.0 * MS,
        "pass-through median {:.2} ms",
        blend_med / MS
    );

    // The recording carries the performer's rate.
    let raw = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().ends_with(".raw.bvh"))
        .expect("a raw recording");
    let m = koma::bvh::read_file(&raw).unwrap();
    assert!((m.frame_time - 0.01).abs() < 1e-7, "{}", m.frame_time);
    assert_eq!(m.frames(), sent.frames.len());
}

/// Recordings carry the performer's rate: python-osc performers at 30 and 120 fps (real
/// captures at their own rates) that send no `/VMC/Ext/T`, so only their arrival times tell.
#[test]
fn python_osc_performers_at_30_and_120_fps_are_recorded_at_their_rates() {
    if !python_module("pythonosc") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let input = udp();
    let iport = input.local_addr().unwrap().port();
    let rec = dir.path().join("rec");
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"300ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:{iport}\"\n\
         [[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n",
        rec.display()
    ));
    let rt = daemon_runtime();
    let (token, daemon) = rt.block_on(start(cfg, vec![input], None));
    let takes = [
        ("bandai_dataset-1_kick_normal_001.bvh", 30.0, 60),
        ("cmu_131_01.bvh", 120.0, 240),
    ];
    let players: Vec<Child> = takes
        .iter()
        .map(|&(file, fps, frames)| {
            let data = dir.path().join(format!("{fps}.bin"));
            let ft = write_capture(&data, file, 0, frames);
            assert!((1.0 / ft - fps).abs() < 0.01, "{file}");
            performer(iport, &data, fps, &["--no-time"])
        })
        .collect();
    for p in players {
        json_of(p);
    }
    std::thread::sleep(Duration::from_millis(600));
    token.cancel();
    rt.block_on(daemon).unwrap();
    let mut got: Vec<(usize, f64)> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".raw.bvh"))
        .map(|p| {
            let m = koma::bvh::read_file(&p).unwrap();
            (m.frames(), m.frame_time)
        })
        .collect();
    got.sort_by_key(|g| g.0);
    assert_eq!(got.len(), 2, "{got:?}");
    for ((_, fps, frames), (n, ft)) in takes.iter().zip(&got) {
        assert_eq!(n, frames);
        assert!(
            (1.0 / ft - fps).abs() < 1e-3,
            "{fps} fps performer recorded at {} fps",
            1.0 / ft
        );
    }
}

/// Issue 32: live equals offline. Python-osc performers sending HumanBodyBones names with
/// local positions (a 100 fps and a 30 fps real take, at once) into the shipped
/// configuration: each stream gets the humanoid hierarchy (the shape view on), and its
/// limited recording scores, at the stops and the extremes, within 1.15× of `koma bake
/// --live` of its raw recording at the same D (the same core, offline).
#[test]
fn live_scores_equal_bake_live_for_humanoid_performers() {
    crate::need_corpus!();
    if !python_module("pythonosc") {
        return;
    }
    use koma::offline::score::{score, ScoreOptions};
    let dir = tempfile::tempdir().unwrap();
    let input = udp();
    let iport = input.local_addr().unwrap().port();
    let rec = dir.path().join("rec");
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"500ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:{iport}\"\n\
         [[outputs]]\ntype = \"bvh\"\ndir = \"{}\"\n",
        rec.display()
    ));
    let pcfg = cfg.pipeline.load().unwrap();
    let rt = daemon_runtime();
    let (token, daemon) = rt.block_on(start(cfg, vec![input], None));
    let takes = [
        ("assimp_Boxing_Toes.bvh", 100.0, 1000),
        ("bandai_dataset-1_kick_normal_001.bvh", 30.0, 358),
    ];
    let players: Vec<Child> = takes
        .iter()
        .map(|&(file, fps, frames)| {
            let data = dir.path().join(format!("{fps}.bin"));
            write_capture(&data, file, 0, frames);
            performer(iport, &data, fps, &[])
        })
        .collect();
    for p in players {
        json_of(p);
    }
    std::thread::sleep(Duration::from_millis(1200));
    token.cancel();
    rt.block_on(daemon).unwrap();
    let files: Vec<std::path::PathBuf> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let mut checked = 0;
    for raw_path in files
        .iter()
        .filter(|p| p.to_string_lossy().ends_with(".raw.bvh"))
    {
        let lim_path = std::path::PathBuf::from(
            raw_path
                .to_string_lossy()
                .replace(".raw.bvh", ".limited.bvh"),
        );
        let raw = koma::bvh::read_file(raw_path).unwrap();
        let live = koma::bvh::read_file(&lim_path).unwrap();
        assert_eq!(live.frames(), raw.frames(), "{}", lim_path.display());
        assert!(
            koma::core::stops::has_shape(&raw.skeleton),
            "a humanoid stream has the shape view"
        );
        let offline = crate::common::live_limited(&raw, &pcfg);
        let sl = score(&raw, &live, &ScoreOptions::default()).unwrap();
        let so = score(&raw, &offline, &ScoreOptions::default()).unwrap();
        let fps = (1.0 / raw.frame_time).round();
        eprintln!(
            "{fps} fps: live stops {:?} extremes {:?} ({:.2} drawings/s); bake --live stops {:?} extremes {:?} ({:.2}/s)",
            sl.ratio, sl.extremes.ratio, sl.drawings_per_second, so.ratio, so.extremes.ratio, so.drawings_per_second
        );
        let (l, o) = (sl.ratio.unwrap(), so.ratio.unwrap());
        assert!(
            l <= 1.15 * o + 0.01,
            "{fps} fps: live stops {l:.3}, bake --live {o:.3}"
        );
        let (l, o) = (sl.extremes.ratio.unwrap(), so.extremes.ratio.unwrap());
        assert!(
            l <= 1.15 * o + 0.01,
            "{fps} fps: live extremes {l:.3}, bake --live {o:.3}"
        );
        checked += 1;
    }
    assert_eq!(checked, 2, "{files:?}");
}

/// Two named inputs, two VMC outputs each `from` one of them, two python-osc performers and
/// two python-osc marionettes: each marionette shows only its own performer's poses.
#[test]
fn two_python_osc_performers_reach_only_their_own_marionettes() {
    if !python_module("pythonosc") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (ma, pa) = marionette("0.8");
    let (mb, pb) = marionette("0.8");
    let (ia, ib) = (udp(), udp());
    let (qa, qb) = (
        ia.local_addr().unwrap().port(),
        ib.local_addr().unwrap().port(),
    );
    let cfg = config(&format!(
        "[limits]\nidle_timeout = \"300ms\"\n\
         [[inputs]]\ntype = \"vmc\"\nname = \"alice\"\nbind = \"127.0.0.1:{qa}\"\n\
         [[inputs]]\ntype = \"vmc\"\nname = \"bob\"\nbind = \"127.0.0.1:{qb}\"\n\
         [[outputs]]\ntype = \"vmc\"\nfrom = \"alice\"\ntarget = \"127.0.0.1:{pa}\"\n\
         [[outputs]]\ntype = \"vmc\"\nfrom = [\"bob\"]\ntarget = \"127.0.0.1:{pb}\"\n"
    ));
    let rt = daemon_runtime();
    let (token, daemon) = rt.block_on(start(cfg, vec![ia, ib], None));
    let (da, db) = (dir.path().join("a.bin"), dir.path().join("b.bin"));
    write_capture(&da, "assimp_Boxing_Toes.bvh", 300, 150);
    write_capture(&db, "cmu_01_01.bvh", 300, 180);
    let (sa, sb) = (
        performer(qa, &da, 100.0, &[]),
        performer(qb, &db, 120.0, &[]),
    );
    let (sa, sb) = (sent_of(&json_of(sa)), sent_of(&json_of(sb)));
    let (ra, _) = received_of(&json_of(ma));
    let (rb, _) = received_of(&json_of(mb));
    token.cancel();
    rt.block_on(daemon).unwrap();
    let set = |s: &Sent| -> std::collections::HashSet<String> {
        s.frames.iter().map(|f| f.2.clone()).collect()
    };
    let (own_a, own_b) = (set(&sa), set(&sb));
    for (name, got, own, other) in [("alice", &ra, &own_a, &own_b), ("bob", &rb, &own_b, &own_a)] {
        assert!(got.len() >= 100, "{name}: {} frames", got.len());
        let theirs = got.iter().filter(|f| other.contains(&f.1)).count();
        assert_eq!(theirs, 0, "{name}'s marionette showed the other performer");
        // Key drawings and held poses are the performer's frames exactly; inbetweens are not.
        let exact = got.iter().filter(|f| own.contains(&f.1)).count();
        assert!(
            exact * 5 >= got.len(),
            "{name}: {exact} of {} frames are its own poses",
            got.len()
        );
    }
}

/// Live control from python-osc is held to D as `check-config` is: with keys from the joints
/// and D = 750 ms (the shipped stop keys take their reach from D, so no live value can
/// outgrow it), the issue's `/koma/set/window "2s"`, `/koma/set/lookahead "1s"` and
/// `/koma/set/exposure 8` are rejected and counted, an exposure out of bounds too, and one that
/// fits is applied.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_osc_live_control_is_rejected_when_it_no_longer_fits_d() {
    if !python_module("pythonosc") {
        return;
    }
    let input = udp();
    let control = udp();
    let control_addr = control.local_addr().unwrap();
    let cfg = config(&format!(
        "[pipeline]\npart_keys = \"joints\"\ndelay = \"750ms\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"{}\"\n",
        input.local_addr().unwrap()
    ));
    let (token, handle) = start(cfg, vec![input], Some(control)).await;
    let st = tokio::task::spawn_blocking(move || {
        Command::new("python3")
            .arg(script("osc_control.py"))
            .arg(control_addr.port().to_string())
            .args([
                "/koma/set/window",
                "2s",
                "--",
                "/koma/set/lookahead",
                "1s",
                "--",
            ])
            .args([
                "/koma/set/exposure",
                "8",
                "--",
                "/koma/set/exposure",
                "9",
                "--",
            ])
            .args(["/koma/set/exposure", "2"])
            .status()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(st.success());
    let ctl = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let st = crate::daemon::status(&ctl, control_addr).await;
    token.cancel();
    handle.await.unwrap();
    assert_eq!(st.get("control_rejected"), Some(&4), "{st:?}");
    assert_eq!(st.get("control_applied"), Some(&1), "{st:?}");
}
