//! The input task's unit tests, driven with made-up arrival instants (no sockets, no clocks):
//! admission, churn, limits, pacing, the end of a stream; the hierarchy in `hierarchy`.
use super::*;
use crate::daemon::bus::OutHandle;
use crate::daemon::config::Config;

mod hierarchy;

fn task(limits: &str) -> InputTask {
    task_of(&Config::from_toml(&format!("[limits]\n{limits}\n")).unwrap())
}

/// An input task of `cfg`'s first input, with no outputs.
fn task_of(cfg: &Config) -> InputTask {
    InputTask::new(
        cfg.inputs[0].clone(),
        cfg.limits.clone(),
        cfg.pipeline.load().unwrap(),
        Bus::new(Arc::new(Vec::new()), Default::default()),
        Default::default(),
        0,
    )
}

/// A whole VMC frame (root, one bone, `/VMC/Ext/T`, `/VMC/Ext/OK`) in one bundle.
fn frame() -> Bytes {
    let mut enc = crate::protocol::vmc::Encoder::default();
    let names = ["Root".to_string(), "Hips".to_string()];
    let mut out = Vec::new();
    enc.encode(
        &names,
        &[glam::Vec3::ZERO; 2],
        &[glam::Quat::IDENTITY; 2],
        0.0,
        65000,
        &mut |d| out.push(d.to_vec()),
    );
    assert_eq!(out.len(), 1);
    Bytes::from(out.remove(0))
}

/// One bone message alone, as a squatter sends: never a whole frame.
fn lone_bone() -> Bytes {
    let mut buf = Vec::new();
    let mut w = crate::protocol::osc::Writer::new(&mut buf);
    w.str("/VMC/Ext/Bone/Pos");
    w.str(",sfffffff");
    w.str("Hips");
    for f in [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
        w.f32(f);
    }
    Bytes::from(buf)
}

fn addr(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

fn get(t: &InputTask, k: &str) -> u64 {
    t.bus
        .counters
        .snapshot()
        .into_iter()
        .find(|(n, _)| *n == k)
        .unwrap()
        .1
}

#[test]
fn squatters_give_their_slots_to_a_performer() {
    let mut t = task("max_streams = 4");
    let t0 = Instant::now();
    let ms = |m: u64| t0 + Duration::from_millis(m);
    // Six squatters, each a lone bone message every 1.5 s (well within the idle
    // timeout): they never deliver a frame, so they take each other's slots.
    for round in 0..3 {
        for p in 0..6 {
            t.datagram(
                lone_bone(),
                addr(2000 + p),
                ms(round * 1500 + p as u64 * 10),
            );
        }
    }
    assert_eq!(t.streams.len(), 4);
    assert!(get(&t, "streams_evicted") > 0);
    assert_eq!(get(&t, "streams_refused"), 0);
    // A performer at 100 Hz for 2 s, squatters still coming: it keeps its slot.
    for k in 0..200 {
        let now = ms(5000 + k * 10);
        t.datagram(frame(), addr(3000), now);
        if k % 15 == 0 {
            t.datagram(lone_bone(), addr(2000 + (k % 6) as u16), now);
        }
    }
    let s = &t.streams[addr(3000).to_string().as_str()];
    assert_eq!(s.frames_in, 200, "every frame in");
    assert_eq!(get(&t, "streams_started"), 1);
    assert_eq!(get(&t, "streams_refused"), 0);
    // Performers delivering frames are never evicted: a full table of them refuses a
    // newcomer.
    let mut t = task("max_streams = 2");
    for k in 0..30 {
        t.datagram(frame(), addr(4000), ms(k * 10));
        t.datagram(frame(), addr(4001), ms(k * 10 + 1));
    }
    t.datagram(frame(), addr(4002), ms(300));
    assert_eq!(get(&t, "streams_refused"), 1);
    assert_eq!(get(&t, "streams_evicted"), 0);
    // One that stalls for longer than EVICT_AFTER gives its slot up to the newcomer.
    t.datagram(frame(), addr(4000), ms(900));
    t.datagram(frame(), addr(4002), ms(950));
    assert_eq!(get(&t, "streams_evicted"), 1);
    assert!(t.streams.contains_key(addr(4002).to_string().as_str()));
    assert!(t.streams.contains_key(addr(4000).to_string().as_str()));
    assert!(!t.streams.contains_key(addr(4001).to_string().as_str()));
}

/// A skeleton message with the root at `x` (a different skeleton for each `x`).
fn skeleton_msg(stream: &str, x: u64) -> Bytes {
    let h = format!(
        "HIERARCHY\nROOT r\n{{\nOFFSET {x} 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}}"
    );
    let mut buf = Vec::new();
    crate::protocol::koma_osc::encode_skeleton(&mut buf, stream, 0.01, &h);
    Bytes::from(buf)
}

/// Issue 33 item 13: a sender flipping skeletons every message (100 a second for 6 s) makes
/// its first few takes and no more (a per-second budget alone made four a second, 29 takes
/// in 6 s); once it keeps to one skeleton for a second, that one is taken.
#[test]
fn a_skeleton_changing_every_message_makes_a_few_takes_and_no_more() {
    let mut t = task("");
    t.input.kind = InputKind::KomaOsc;
    let t0 = Instant::now();
    let ms = |m: u64| t0 + Duration::from_millis(m);
    for k in 0..600u64 {
        t.datagram(skeleton_msg("s", k % 2), addr(6000), ms(k * 10));
    }
    // The first take, then four new skeletons in the first second (messages 1 to 4), then
    // none: from message 5 on the stream keeps skeleton 0, and each odd message (skeleton 1)
    // is refused.
    assert_eq!(get(&t, "skeleton_changes"), 4);
    assert_eq!(get(&t, "streams_started"), 5);
    let odd_after_4 = (5..600).filter(|k| k % 2 == 1).count() as u64;
    assert_eq!(get(&t, "skeleton_changes_refused"), odd_after_4);
    // It settles on one skeleton (sent with every frame): refused for a second, then taken.
    for k in 0..150u64 {
        t.datagram(skeleton_msg("s", 7), addr(6000), ms(6000 + k * 10));
    }
    assert_eq!(get(&t, "streams_started"), 6);
    assert_eq!(get(&t, "skeleton_changes"), 5);
    // Its first second of asking (100 messages) refused.
    assert_eq!(get(&t, "skeleton_changes_refused"), odd_after_4 + 100);
}

/// An end and a new skeleton is a change too: a sender ending and restarting its stream with
/// every message does not make a take of each.
#[test]
fn ending_and_restarting_a_stream_every_message_is_churn_too() {
    let mut t = task("");
    t.input.kind = InputKind::KomaOsc;
    let t0 = Instant::now();
    let mut end = Vec::new();
    crate::protocol::koma_osc::encode_end(&mut end, "s");
    for k in 0..300u64 {
        let at = t0 + Duration::from_millis(k * 10);
        t.datagram(skeleton_msg("s", k), addr(6000), at);
        t.datagram(Bytes::from(end.clone()), addr(6000), at);
    }
    assert_eq!(get(&t, "streams_started"), 5);
    assert_eq!(get(&t, "skeleton_changes_refused"), 295);
}

/// A sender whose sequence numbers jump back with every frame (a restart each time) makes
/// its first few takes and no more, as a skeleton flipper does (a refused restart's frames
/// carry on in the current take); once it counts on in order for a second, its next restart
/// is a take again.
#[test]
fn sequence_numbers_jumping_back_every_frame_are_churn_too() {
    let mut t = task("");
    t.input.kind = InputKind::KomaOsc;
    let t0 = Instant::now();
    let ms = |m: u64| t0 + Duration::from_millis(m);
    let frame = |seq: i32| {
        let mut buf = Vec::new();
        crate::protocol::koma_osc::encode_frame(&mut buf, "s", seq, 0.0, &[0.0, 0.0, 0.0]);
        Bytes::from(buf)
    };
    t.datagram(skeleton_msg("s", 0), addr(6000), ms(0));
    // 500, 0, 500, 0, …: every 0 is 500 back from the 501 wanted, a restart.
    for k in 0..600u64 {
        let seq = if k % 2 == 0 { 500 } else { 0 };
        t.datagram(frame(seq), addr(6000), ms(k * 10));
    }
    let started = get(&t, "streams_started");
    assert!(started <= 6, "{started} takes");
    assert!(get(&t, "skeleton_changes_refused") >= 200);
    // Counting on in order for over a second, then one restart: a take again.
    for k in 0..150u64 {
        t.datagram(frame(1 + k as i32), addr(6000), ms(6100 + k * 10));
    }
    let before = get(&t, "streams_started");
    t.datagram(frame(5000), addr(6000), ms(7700));
    t.datagram(frame(0), addr(6000), ms(7710));
    assert_eq!(get(&t, "streams_started"), before + 1);
}

#[test]
fn one_address_holds_at_most_its_share() {
    let mut t = task("max_streams = 8\nmax_streams_per_address = 2");
    let now = Instant::now();
    for p in 0..3 {
        t.datagram(frame(), addr(5000 + p), now);
    }
    t.datagram(frame(), SocketAddr::from(([127, 0, 0, 2], 5000)), now);
    assert_eq!(t.streams.len(), 3);
    assert_eq!(get(&t, "streams_refused"), 1);
    assert_eq!(
        t.admission.logged_senders.len(),
        1,
        "the refusal logged once"
    );
    t.datagram(frame(), addr(5002), now);
    assert_eq!(get(&t, "streams_refused"), 2);
    assert_eq!(t.admission.logged_senders.len(), 1);
}

/// The kernel's drops at the task's socket are counted in `kernel_dropped`: from the first
/// read on (what was dropped before is the baseline), exactly what the socket reports.
#[test]
fn kernel_drops_at_the_socket_are_counted() {
    let mut t = task("");
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let granted = crate::daemon::input::workers::set_receive_buffer(&rx, 64 << 10).unwrap();
    assert!(granted >= 64 << 10, "asked 64 KiB, granted {granted}");
    let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = rx.local_addr().unwrap();
    let flood = |n: usize| {
        for _ in 0..n {
            tx.send_to(&[7u8; 1024], to).unwrap();
        }
    };
    // Dropped before the task looked: not counted.
    flood(1000);
    let before = crate::daemon::input::workers::kernel_drops(&rx).unwrap();
    assert!(
        before > 0,
        "a 64 KiB buffer cannot hold 1000 KiB of datagrams"
    );
    t.kernel_drops
        .count(&rx, &t.bus.counters, &t.input, t.worker);
    assert_eq!(get(&t, "kernel_dropped"), 0);
    // Dropped while the task held the socket: counted, each once.
    flood(1000);
    t.kernel_drops
        .count(&rx, &t.bus.counters, &t.input, t.worker);
    let after = crate::daemon::input::workers::kernel_drops(&rx).unwrap();
    assert!(
        after >= before + 900,
        "nobody read: the new datagrams were dropped too"
    );
    assert_eq!(get(&t, "kernel_dropped"), after - before);
    t.kernel_drops
        .count(&rx, &t.bus.counters, &t.input, t.worker);
    assert_eq!(get(&t, "kernel_dropped"), after - before);
}

/// A receive buffer is granted as asked up to the system's cap, or past it where the
/// process may force it (root, CAP_NET_ADMIN); never less than the cap.
#[test]
fn the_receive_buffer_is_granted_up_to_the_cap_or_forced() {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let cap = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok());
    let ask = 48 << 20;
    let got = crate::daemon::input::workers::set_receive_buffer(&s, ask).unwrap();
    // CAP_NET_ADMIN (bit 12 of the effective set) lets SO_RCVBUFFORCE pass the cap.
    let net_admin = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let hex = s
                .lines()
                .find_map(|l| l.strip_prefix("CapEff:"))?
                .trim()
                .to_string();
            u64::from_str_radix(&hex, 16).ok()
        })
        .is_some_and(|caps| caps & (1 << 12) != 0);
    if net_admin {
        assert_eq!(
            got, ask,
            "CAP_NET_ADMIN forces the buffer past net.core.rmem_max"
        );
    } else if let Some(cap) = cap {
        assert_eq!(got, ask.min(cap));
    }
}

/// After each datagram a VMC sender's notes (what its next datagram will touch, asked into
/// cache while the datagram before it is handled) cover its stream where the stream now is,
/// its id's text, and — once its core is built — the core's state too; another sender's
/// datagrams leave them alone, and a stream moved by the map growing is noted afresh at its
/// next datagram.
#[test]
fn a_senders_notes_follow_its_stream() {
    let mut t = task("");
    let t0 = Instant::now();
    let moving = |k: usize| {
        let mut enc = crate::protocol::vmc::Encoder::default();
        let names = ["Root".to_string(), "Hips".to_string(), "Spine".to_string()];
        let q = glam::Quat::from_rotation_y(k as f32 * 0.05);
        let mut out = Vec::new();
        enc.encode(
            &names,
            &[glam::Vec3::ZERO; 3],
            &[q; 3],
            k as f32 / 100.0,
            65000,
            &mut |d| out.push(d.to_vec()),
        );
        Bytes::from(out.remove(0))
    };
    let covered = |t: &InputTask, from: SocketAddr, a: usize, bytes: usize| {
        t.vmc_ids[&from].hints.covers(a, bytes)
    };
    let lines = |t: &InputTask, from: SocketAddr| t.vmc_ids[&from].noted_lines();
    let a = addr(4000);
    let mut before_core = 0;
    for k in 0..60 {
        t.datagram(moving(k), a, t0 + Duration::from_millis(10 * k as u64));
        let key = t.vmc_ids[&a].id.clone();
        let s = &t.streams[&key];
        let at = s as *const Stream as usize;
        assert!(
            covered(&t, a, at, std::mem::size_of::<Stream>()),
            "the stream, frame {k}"
        );
        assert!(
            covered(&t, a, key.as_ptr() as usize, key.len()),
            "its id, frame {k}"
        );
        match &s.core {
            None => before_core = lines(&t, a),
            Some(_) => assert!(
                lines(&t, a) > before_core + 20,
                "the core's state noted too, frame {k}: {} lines against {before_core}",
                lines(&t, a)
            ),
        }
    }
    assert!(t.streams[&t.vmc_ids[&a].id].core.is_some());
    // Others' datagrams (the map growing past its room: streams move) leave a's notes as
    // they were; a's next datagram notes where its stream is now.
    let notes: Vec<(usize, usize)> = t.vmc_ids[&a].hints.runs().collect();
    for p in 0..40 {
        t.datagram(moving(0), addr(5000 + p), t0 + Duration::from_millis(600));
    }
    assert_eq!(t.vmc_ids[&a].hints.runs().collect::<Vec<_>>(), notes);
    t.datagram(moving(60), a, t0 + Duration::from_millis(610));
    let s = &t.streams[&t.vmc_ids[&a].id];
    let at = s as *const Stream as usize;
    assert!(covered(&t, a, at, std::mem::size_of::<Stream>()));
}

/// An input task of `cfg`'s first input with one output that takes the limited frames; its
/// queue.
fn task_with_limited_out(cfg: &Config) -> (InputTask, crossbeam_channel::Receiver<OutEvent>) {
    let (tx, rx) = crossbeam_channel::bounded(1 << 16);
    let out = OutHandle {
        limited: true,
        ..OutHandle::new(crate::daemon::bus::OutTx::Thread(tx), 16)
    };
    let t = InputTask::new(
        cfg.inputs[0].clone(),
        cfg.limits.clone(),
        cfg.pipeline.load().unwrap(),
        Bus::new(Arc::new(vec![out]), Default::default()),
        Default::default(),
        0,
    );
    (t, rx)
}

/// The VMC datagrams of the bundled take's frame `f` as a humanoid sender sends them
/// (HumanBodyBones names, local positions, the root at the origin).
fn humanoid_datagrams(
    m: &crate::bvh::Motion,
    rt: &crate::bvh::retarget::Retarget,
    f: usize,
) -> Vec<Bytes> {
    let names: Vec<String> = std::iter::once("root".to_string())
        .chain(rt.names().map(str::to_string))
        .collect();
    let mut pose = crate::core::skeleton::Pose::default();
    m.skeleton.pose_into(m.frame(f), &mut pose);
    let (mut pos, mut rot) = (vec![glam::Vec3::ZERO], vec![glam::Quat::IDENTITY]);
    rt.convert(&m.skeleton, &pose, &mut pos, &mut rot);
    let mut out = Vec::new();
    crate::protocol::vmc::Encoder::default().encode(
        &names,
        &pos,
        &rot,
        f as f32 * m.frame_time as f32,
        65000,
        &mut |d| out.push(Bytes::from(d.to_vec())),
    );
    out
}

/// Decide on deadline: a performer who stops sending sees their last pose about D after
/// their last frame (not after the idle timeout), every frame on its due time to within one
/// deadline tick, none twice; after a 1 s stall the frames that come again carry on, each
/// due D after it arrived (no burst).
#[test]
fn a_stopped_stream_shows_its_last_pose_d_after_its_last_frame() {
    use crate::bvh::retarget::{BoneMap, Retarget};
    let m = crate::testing::cmu_take();
    let rt = Retarget::new(&m.skeleton, &BoneMap::detect(&m.skeleton).unwrap()).unwrap();
    let cfg = Config::from_toml("").unwrap();
    let (mut t, rx) = task_with_limited_out(&cfg);
    let ft = m.frame_time;
    // The stream's delay: D, or its rate's floor (167 ms at 120 fps) where that is longer.
    let d = Duration::from_secs_f64(
        (cfg.pipeline.delay_ms / 1000.0).max(crate::core::pipeline::live_floor_s(ft)),
    );
    let start = Instant::now();
    let at = |f: usize| start + Duration::from_secs_f64(f as f64 * ft);
    let a = addr(4200);
    // What came out: (frame, due, when it was handed over).
    let mut got: Vec<(usize, Instant, Instant)> = Vec::new();
    let drain = |got: &mut Vec<(usize, Instant, Instant)>, now: Instant| {
        while let Ok(ev) = rx.try_recv() {
            if let OutEvent::Limited { frame, due, .. } = ev {
                got.push((frame, due.expect("live frames are due"), now));
            }
        }
    };
    let n = 240;
    for f in 0..n {
        for dg in humanoid_datagrams(&m, &rt, f) {
            t.datagram(dg, a, at(f));
        }
        drain(&mut got, at(f));
        t.decide_due(at(f));
        drain(&mut got, at(f));
    }
    t.bus.flush();
    assert_eq!(
        get(&t, "frames_decided_early"),
        0,
        "a steady sender is never early"
    );
    let waiting = n - got.len();
    assert!(
        waiting > 5,
        "frames wait for lookahead at the stop ({waiting})"
    );
    // The sender stops: the worker looks every DEADLINE_TICK.
    let last = at(n - 1);
    let mut now = last;
    while now < last + d + Duration::from_millis(200) {
        now += session::DEADLINE_TICK;
        t.decide_due(now);
        drain(&mut got, now);
    }
    let frames: Vec<usize> = got.iter().map(|g| g.0).collect();
    assert_eq!(
        frames,
        (0..n).collect::<Vec<_>>(),
        "every frame once, in order"
    );
    t.bus.flush();
    assert_eq!(get(&t, "frames_decided_early") as usize, waiting);
    // The last pose is due D after the last frame arrived, and every frame was handed
    // over by its due time plus one tick.
    let (_, due_last, _) = got[n - 1];
    let lag = due_last.duration_since(last);
    assert!(
        lag.abs_diff(d) < Duration::from_millis(3),
        "last pose {lag:?} after the last frame (D = {d:?})"
    );
    for &(f, due, handed) in &got {
        assert!(
            handed <= due + session::DEADLINE_TICK + Duration::from_millis(1),
            "frame {f} handed over {:?} after it was due",
            handed - due
        );
    }
    // No gap in the output: consecutive frames are due a frame apart.
    for w in got.windows(2) {
        let gap = w[1].1.duration_since(w[0].1);
        assert!(
            gap <= Duration::from_secs_f64(ft * 1.01),
            "gap of {gap:?} at frame {}",
            w[1].0
        );
    }
    // A 1 s stall, then the take goes on: from the frame after the last one shown, due D
    // after each arrives, half a frame apart at least.
    got.clear();
    let resume = last + Duration::from_secs(1);
    let at2 = |k: usize| resume + Duration::from_secs_f64(k as f64 * ft);
    for k in 0..120 {
        for dg in humanoid_datagrams(&m, &rt, n + k) {
            t.datagram(dg, a, at2(k));
        }
        t.decide_due(at2(k));
        drain(&mut got, at2(k));
    }
    assert!(!got.is_empty());
    assert_eq!(
        got[0].0, n,
        "carries on from the frame after the last shown"
    );
    for w in got.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1);
        assert!(w[1].1.duration_since(w[0].1) >= Duration::from_secs_f64(ft / 2.0));
    }
    for &(f, due, _) in &got {
        let arrived = at2(f - n);
        assert!(
            due >= arrived + d - Duration::from_millis(2),
            "frame {f} due before arrival + D"
        );
    }
}

/// A stream whose rate needs a longer delay than D runs at its own (logged, counted), the
/// others at D: at D = 100 ms, below every common rate's floor, a 30 fps stream runs at
/// 167 ms and its frames are due that long after they arrive.
#[test]
fn a_stream_whose_rate_needs_more_than_d_runs_at_its_own_floor() {
    use crate::bvh::retarget::{BoneMap, Retarget};
    let m = crate::testing::cmu_take();
    let rt = Retarget::new(&m.skeleton, &BoneMap::detect(&m.skeleton).unwrap()).unwrap();
    let cfg = Config::from_toml("[pipeline]\ndelay = \"100ms\"\n").unwrap();
    let (mut t, rx) = task_with_limited_out(&cfg);
    let start = Instant::now();
    let a = addr(4300);
    // Every fourth frame of the 120 fps take, 1/30 s apart.
    for k in 0..90 {
        let at = start + Duration::from_secs_f64(k as f64 / 30.0);
        for dg in humanoid_datagrams(&m, &rt, 4 * k) {
            t.datagram(dg, a, at);
        }
    }
    t.bus.flush();
    assert_eq!(get(&t, "streams_delay_raised"), 1);
    let s = &t.streams[&t.vmc_ids[&a].id];
    let d = s
        .core
        .as_ref()
        .unwrap()
        .pipeline()
        .output_delay_s()
        .unwrap();
    let floor = crate::core::pipeline::live_floor_s(1.0 / 30.0);
    assert!(
        (d - floor).abs() < 1e-9 && (floor - 0.1667).abs() < 1e-3,
        "{d} {floor}"
    );
    // Frames are due the stream's delay after they arrived (the first ones wait for the
    // rate measurement), never D.
    let mut n = 0;
    while let Ok(ev) = rx.try_recv() {
        if let OutEvent::Limited { frame, due, .. } = ev {
            let arrived = start + Duration::from_secs_f64(frame as f64 / 30.0);
            let lag = due.unwrap().saturating_duration_since(arrived);
            assert!(
                lag.abs_diff(Duration::from_secs_f64(floor)) < Duration::from_millis(2),
                "frame {frame}: {lag:?}"
            );
            n += 1;
        }
    }
    assert!(n > 50, "{n} frames out");
}

/// Issue 33 item 6: a stream bringing more values a second than `[limits] max_values_per_s`
/// (channels × frame rate) is refused, counted and its frames dropped — a koma stream
/// declaring a 256-joint skeleton at `frame_time` 1e-4 (15 M values a second), and, at a
/// lowered limit, a VMC sender at 100 fps — while the same skeleton at 100 Hz starts; a
/// refused stream delivers no whole frames, so its slot can be taken.
#[test]
fn a_stream_faster_than_max_values_per_s_is_refused() {
    let mut t = task("");
    t.input.kind = InputKind::KomaOsc;
    let t0 = Instant::now();
    let ms = |m: u64| t0 + Duration::from_millis(m);
    let body: String = (0..255)
        .map(|i| format!("JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"))
        .collect::<String>();
    let h = format!(
        "HIERARCHY\nROOT r\n{{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n{body}End Site\n{{\nOFFSET 0 1 0\n}}\n{}}}\n",
        "}\n".repeat(255)
    );
    let skeleton = |stream: &str, ft: f64| {
        let mut buf = Vec::new();
        crate::protocol::koma_osc::encode_skeleton(&mut buf, stream, ft, &h);
        Bytes::from(buf)
    };
    let koma_frame = |stream: &str, seq: i32| {
        let mut buf = Vec::new();
        crate::protocol::koma_osc::encode_frame(&mut buf, stream, seq, 0.0, &[0.0; 1536]);
        Bytes::from(buf)
    };
    t.datagram(skeleton("fast", 1e-4), addr(6100), ms(0));
    t.datagram(skeleton("slow", 1e-2), addr(6101), ms(0));
    for k in 0..50 {
        t.datagram(koma_frame("fast", k), addr(6100), ms(k as u64));
        t.datagram(koma_frame("slow", k), addr(6101), ms(k as u64));
    }
    assert_eq!(get(&t, "streams_too_fast"), 1);
    assert_eq!(get(&t, "streams_started"), 1);
    let (fast, slow) = (&t.streams["fast"], &t.streams["slow"]);
    assert!(fast.core.is_none() && fast.too_fast && fast.frames_in == 0);
    assert!(
        fast.last_frame.is_none(),
        "no whole frame: its slot can be taken"
    );
    assert!(slow.core.is_some() && slow.frames_in == 50);

    // VMC: 2 joints (14 channels) at 100 fps is 1,400 values a second.
    for (limit, refused) in [(1000.0, true), (1e6, false)] {
        let mut t = task(&format!("max_values_per_s = {limit}"));
        for f in 0..60u64 {
            t.datagram(frame(), addr(6200), t0 + Duration::from_millis(10 * f));
        }
        let s = &t.streams[&t.vmc_ids[&addr(6200)].id];
        assert_eq!(s.core.is_none(), refused, "limit {limit}");
        assert_eq!(get(&t, "streams_too_fast"), u64::from(refused));
    }
    // Out of range: an error naming the key.
    let e = Config::from_toml("[limits]\nmax_values_per_s = 10\n").unwrap_err();
    assert!(e.0[0].starts_with("limits.max_values_per_s"), "{:?}", e.0);
}

/// Issue 33: a koma sender whose frames come 20 times faster than the rate it declared has
/// them paced half a frame apart, but never more than `PACED_AHEAD_MAX` past the stream's
/// clock: without that, each frame went out 4.5 ms further behind the last (2,000 frames:
/// 9 s behind, all of them waiting in the outputs' schedules).
#[test]
fn a_sender_faster_than_its_rate_is_not_paced_ever_further_behind() {
    let cfg = Config::from_toml("[[inputs]]\ntype = \"koma\"\n").unwrap();
    let (mut t, rx) = task_with_limited_out(&cfg);
    let t0 = Instant::now();
    let at = |k: u64| t0 + Duration::from_micros(500 * k);
    t.datagram(skeleton_msg("s", 0), addr(6300), at(0));
    for k in 0..2000u64 {
        let mut buf = Vec::new();
        let x = (k as f64 * 0.05).sin();
        crate::protocol::koma_osc::encode_frame(&mut buf, "s", k as i32, 0.0, &[x, 0.0, 0.0]);
        t.datagram(Bytes::from(buf), addr(6300), at(k));
    }
    let mut ahead = Duration::ZERO;
    let mut n = 0;
    while let Ok(ev) = rx.try_recv() {
        if let OutEvent::Limited {
            arrived: Some(a),
            due: Some(d),
            ..
        } = ev
        {
            n += 1;
            ahead = ahead.max(d.saturating_duration_since(a));
        }
    }
    assert!(n > 1000, "{n} poses");
    let d = Duration::from_secs_f64(cfg.pipeline.delay_ms / 1e3);
    assert!(
        ahead <= d + crate::daemon::input::session::PACED_AHEAD_MAX + Duration::from_millis(20),
        "a pose due {ahead:?} after it arrived"
    );
}

/// The rate measurement ends before the first frame is due: at the shipped D a 100 fps
/// sender starts after 17–18 frames (its delay is 170 ms), a 30 fps one after 5–6 (167 ms), and
/// at D = 500 ms the 100 fps one measures all of [`session::WARMUP_FRAMES`] (and the 30 fps
/// one 15, half a second's worth).
#[test]
fn the_rate_is_measured_within_the_first_frames_delay() {
    let start = Instant::now();
    let frames_needed = |fps: f64, delay: &str| {
        let cfg = Config::from_toml(&format!("[pipeline]\ndelay = \"{delay}\"\n")).unwrap();
        let pcfg = cfg.pipeline.pipeline_config();
        let mut w: Vec<session::WarmupFrame> = Vec::new();
        loop {
            // Arrivals with 0.3 ms of jitter, no sender times.
            let k = w.len();
            let jitter = if k.is_multiple_of(2) { 0.0003 } else { -0.0003 };
            let at = start + Duration::from_secs_f64(k as f64 / fps + 0.001 + jitter);
            w.push((at, None, Vec::new()));
            if session::warmup_done(&w, &pcfg) {
                return w.len();
            }
        }
    };
    // (A frame either way of the due time, with the jitter.)
    assert!((17..=18).contains(&frames_needed(100.0, "125ms")));
    assert!((20..=21).contains(&frames_needed(120.0, "125ms")));
    assert!((5..=6).contains(&frames_needed(30.0, "125ms")));
    assert_eq!(frames_needed(100.0, "500ms"), session::WARMUP_FRAMES);
    assert!((15..=16).contains(&frames_needed(30.0, "500ms")));
}
