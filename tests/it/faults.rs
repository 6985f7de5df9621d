//! A hostile network between a good stream and the daemon: loss, bursts, reordering,
//! duplication, a sender restart, a skeleton change, NaN / Inf / huge values, empty and
//! 64 KiB datagrams and a flood of garbage. The good stream's output stays correct and the
//! counters say what happened.

use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use koma::bvh::{self, Motion};
use koma::daemon::config::Config;
use koma::daemon::{self, Sockets};
use koma::peers::faults::{mangle, FaultPlan};
use koma::protocol::koma_osc;
use koma::protocol::osc::{walk, Arg, Message, Visitor};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use crate::common::{bundled, lone_bone, start};

fn take(
    m: &Motion,
    stream: &str,
    first_seq: i32,
    frames: std::ops::Range<usize>,
    poison: &[(usize, f64)],
) -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    let mut buf = Vec::new();
    koma_osc::encode_skeleton(
        &mut buf,
        stream,
        m.frame_time,
        &koma_osc::hierarchy_text(&m.skeleton),
    );
    v.push(buf.clone());
    for (k, f) in frames.enumerate() {
        let mut vals = m.frame(f).to_vec();
        if let Some(&(_, x)) = poison.iter().find(|(p, _)| *p == f) {
            vals[4] = x;
        }
        koma_osc::encode_frame(
            &mut buf,
            stream,
            first_seq + k as i32,
            k as f64 * m.frame_time,
            &vals,
        );
        v.push(buf.clone());
    }
    v
}

struct Finite(usize, bool);
impl<'a> Visitor<'a> for Finite {
    fn message(&mut self, m: Message<'a>) {
        self.0 += 1;
        for a in m.args().flatten() {
            if let Arg::Float(f) = a {
                self.1 &= f.is_finite();
            }
        }
    }
    fn malformed(&mut self, w: &'static str) {
        panic!("koma sent malformed OSC: {w}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_good_stream_survives_a_hostile_network() {
    let m = bvh::read_file(bundled()).unwrap();
    let swing = bvh::read_file(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/swing.bvh"),
    )
    .unwrap();
    let input = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    let target = input.local_addr().unwrap();
    let vmc_out = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let events = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let cfg = Config::from_toml(&format!(
        "[limits]\nmax_datagram = 8192\n[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\nsend = \"change\"\n[[outputs]]\ntype = \"events\"\ntarget = \"{}\"\n",
        vmc_out.local_addr().unwrap(),
        events.local_addr().unwrap()
    ))
    .unwrap();
    let (token, daemon) = start(cfg, vec![input], None).await;

    // Stream "good": the whole take through the faults, with NaN, Inf and huge values in
    // a few frames; then the sender restarts (sequence back to 0) for 300 more frames.
    let poison = [(100, f64::NAN), (101, f64::INFINITY), (102, 1e300)];
    let mut plan = FaultPlan::default();
    let mut wire = mangle(&take(&m, "good", 0, 0..m.frames(), &poison), &plan);
    plan.seed = 99;
    plan.burst = 0;
    wire.extend(mangle(&take(&m, "good", 0, 0..300, &[]), &plan));
    let mut end = Vec::new();
    koma_osc::encode_end(&mut end, "good");
    // Stream "morph": changes its skeleton mid-stream.
    let mut morph = take(&m, "morph", 0, 0..200, &[]);
    morph.extend(take(&swing, "morph", 200, 0..swing.frames(), &[]));
    koma_osc::encode_end(&mut end.clone(), "morph");
    let mut end_morph = Vec::new();
    koma_osc::encode_end(&mut end_morph, "morph");
    morph.push(end_morph);

    // Receivers run while the sender sends, so nothing waits in a socket buffer.
    let collector = tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        let (mut ended, mut good_keys, mut good_drawings, mut morph_drawings) = (0, 0, 0, 0);
        while ended < 2 {
            let n = tokio::time::timeout(Duration::from_secs(20), events.recv(&mut buf))
                .await
                .expect("streams did not end")
                .unwrap();
            let msg = koma::protocol::osc::parse_message(&buf[..n]).unwrap();
            let mut args = Vec::new();
            msg.args_into(&mut args);
            match (msg.addr, args.first()) {
                ("/koma/stream/end", Some(Arg::Str(s)))
                    if matches!(args.get(1), Some(Arg::Str("end of stream")))
                        && (*s == "good" || *s == "morph") =>
                {
                    ended += 1
                }
                ("/koma/drawing", Some(Arg::Str("good"))) => {
                    good_drawings += 1;
                    good_keys += usize::from(matches!(args.get(2), Some(Arg::Str("key"))));
                }
                ("/koma/drawing", Some(Arg::Str("morph"))) => morph_drawings += 1,
                _ => {}
            }
        }
        (good_keys, good_drawings, morph_drawings)
    });
    let vmc_task = tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        let mut f = Finite(0, true);
        while let Ok(Ok(n)) =
            tokio::time::timeout(Duration::from_millis(500), vmc_out.recv(&mut buf)).await
        {
            walk(&buf[..n], &mut f);
        }
        (f.0, f.1)
    });
    let sender = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut ticker = tokio::time::interval(Duration::from_micros(500));
    let (mut a, mut b) = (wire.iter(), morph.iter());
    loop {
        ticker.tick().await;
        let (x, y) = (a.next(), b.next());
        if x.is_none() && y.is_none() {
            break;
        }
        for d in [x, y].into_iter().flatten() {
            sender.send_to(d, target).await.unwrap();
        }
    }
    sender.send_to(&end, target).await.unwrap();
    let (good_keys, good_drawings, morph_drawings) = collector.await.unwrap();
    token.cancel();
    let c = daemon.await.unwrap();
    // Never a NaN sent: every float koma sent to the VMC receiver is finite.
    let (messages, finite) = vmc_task.await.unwrap();
    assert!(
        messages > 100 && finite,
        "VMC messages {messages}, all finite: {finite}"
    );
    let snap = c.snapshot();
    let get = |k: &str| snap.iter().find(|(n, _)| *n == k).unwrap().1;
    // Drawings continue through the faults and keys are still found (the clean take gives
    // ~73 drawings and the restart ~20 more).
    assert!(good_drawings >= 70, "{good_drawings} drawings; {snap:?}");
    assert!(good_keys >= 20, "{good_keys} keys");
    assert!(morph_drawings > 10);
    // The counters tell what happened.
    assert!(get("frames_lost") > 50, "{snap:?}");
    assert!(get("frames_out_of_order") > 0, "{snap:?}");
    assert!(
        get("malformed") > 100,
        "garbage and the poisoned frames: {snap:?}"
    );
    assert!(get("oversize_datagrams") > 0, "{snap:?}");
    assert_eq!(get("skeleton_changes"), 1, "{snap:?}");
    assert_eq!(
        get("streams_started"),
        4,
        "good, good after restart, morph, morph's new skeleton: {snap:?}"
    );
    assert_eq!(get("output_dropped"), 0);
    assert!(
        c.frames_in.load(Relaxed) as usize >= m.frames() + 100,
        "frames kept flowing"
    );
}

/// The daemon on `inputs`, its counters readable while it runs.
fn run_counted(
    cfg: Config,
    inputs: Vec<std::net::UdpSocket>,
) -> (
    CancellationToken,
    tokio::task::JoinHandle<std::sync::Arc<koma::daemon::metrics::Counters>>,
    std::sync::Arc<koma::daemon::metrics::Counters>,
) {
    let token = CancellationToken::new();
    let t = token.clone();
    let counters = std::sync::Arc::new(koma::daemon::metrics::Counters::default());
    let c2 = counters.clone();
    let daemon = tokio::spawn(async move {
        daemon::run_with(
            cfg,
            Sockets {
                inputs,
                siblings: Vec::new(),
                control: None,
                web: None,
            },
            t,
            c2,
        )
        .await
        .unwrap()
    });
    (token, daemon, counters)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_and_the_allowlist_hold() {
    let input = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    let target = input.local_addr().unwrap();
    let cfg = Config::from_toml(&format!(
        "[limits]\nmax_streams = 2\nmax_joints = 8\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\nallow = [\"127.0.0.1\"]\n[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\nallow = [\"10.9.9.9\"]\n"
    ))
    .unwrap();
    let denied = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    let denied_addr = denied.local_addr().unwrap();
    let (token, daemon, counters) = run_counted(cfg, vec![input, denied]);
    let mut enc = koma::protocol::vmc::Encoder::default();
    let names: Vec<String> = (0..12)
        .map(|i| {
            if i == 0 {
                "Root".into()
            } else {
                format!("B{i}")
            }
        })
        .collect();
    let pos = vec![glam::Vec3::ZERO; 12];
    let rot = vec![glam::Quat::IDENTITY; 12];
    let mut dgrams = Vec::new();
    enc.encode(&names, &pos, &rot, 0.0, 65000, &mut |d| {
        dgrams.push(d.to_vec())
    });
    let senders = [
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
        UdpSocket::bind("127.0.0.1:0").await.unwrap(),
    ];
    for s in &senders {
        for _ in 0..3 {
            s.send_to(&dgrams[0], target).await.unwrap();
        }
        // The input that allows only 10.9.9.9 drops everything from loopback.
        s.send_to(&dgrams[0], denied_addr).await.unwrap();
    }
    // Every datagram is counted on arrival: wait (bounded) until all 12 are in.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while counters.datagrams.load(Relaxed) < 12 {
        assert!(
            std::time::Instant::now() < deadline,
            "datagrams did not arrive: {:?}",
            counters.snapshot()
        );
        tokio::task::yield_now().await;
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    token.cancel();
    let c = daemon.await.unwrap();
    let snap = c.snapshot();
    let get = |k: &str| snap.iter().find(|(n, _)| *n == k).unwrap().1;
    assert_eq!(get("denied_senders"), 3, "{snap:?}");
    assert!(
        get("streams_refused") >= 1,
        "a third stream is refused: {snap:?}"
    );
    assert!(
        get("joints_refused") > 0,
        "bones beyond 8 are refused: {snap:?}"
    );
}

/// Squatters (one bone message each now and then, never a whole frame) fill the stream
/// table; a performer who starts still gets a slot and keeps it, and the squatters show in
/// the counters.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn squatters_cannot_keep_a_performer_out() {
    let input = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
    let target = input.local_addr().unwrap();
    let cfg = Config::from_toml(&format!(
        "[limits]\nmax_streams = 8\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n"
    ))
    .unwrap();
    let (token, daemon, counters) = run_counted(cfg, vec![input]);
    let lone = lone_bone();
    let mut squatters = Vec::new();
    for _ in 0..12 {
        squatters.push(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    }
    for s in &squatters {
        s.send_to(&lone, target).await.unwrap();
    }
    let mut enc = koma::protocol::vmc::Encoder::default();
    let names = ["Root".to_string(), "Hips".to_string()];
    let performer = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for k in 0..60 {
        let mut dgram = Vec::new();
        enc.encode(
            &names,
            &[glam::Vec3::ZERO; 2],
            &[glam::Quat::from_rotation_y(k as f32 * 0.01); 2],
            k as f32 * 0.01,
            65000,
            &mut |d| dgram = d.to_vec(),
        );
        performer.send_to(&dgram, target).await.unwrap();
        if k % 5 == 0 {
            for s in &squatters {
                s.send_to(&lone, target).await.unwrap();
            }
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while counters.frames_in.load(Relaxed) < 60 {
        assert!(
            std::time::Instant::now() < deadline,
            "the performer's frames did not all arrive: {:?}",
            counters.snapshot()
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    token.cancel();
    let c = daemon.await.unwrap();
    let snap = c.snapshot();
    let get = |k: &str| snap.iter().find(|(n, _)| *n == k).unwrap().1;
    assert_eq!(get("frames_in"), 60, "{snap:?}");
    assert_eq!(get("streams_started"), 1, "{snap:?}");
    assert!(get("streams_evicted") > 0, "squatters counted: {snap:?}");
    assert_eq!(get("streams_refused"), 0, "{snap:?}");
}
