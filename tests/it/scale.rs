//! Many performers: the output's send errors counted and answered on `/koma/status`, VMC
//! inputs received on several workers with each sender's stream kept whole on one, and two
//! koma instances behind a UDP load balancer (nginx) that keeps a sender on one instance.

use std::net::SocketAddr;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use koma::daemon;
use koma::daemon::config::Config;
use koma::protocol::osc::Arg;
use tokio::net::UdpSocket;

use crate::common::{lone_bone, start};

fn udp() -> std::net::UdpSocket {
    daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap()
}

/// An input socket and its `n − 1` worker siblings, bound together (as `koma run` binds them).
fn udp_group(n: usize) -> (std::net::UdpSocket, Vec<std::net::UdpSocket>) {
    let mut g = daemon::input::workers::group(udp(), n);
    assert_eq!(g.len(), n);
    let first = g.remove(0);
    (first, g)
}

/// The daemon on `input` and its worker `siblings`; cancel the token to stop it.
async fn start_workers(
    cfg: Config,
    input: std::net::UdpSocket,
    siblings: Vec<std::net::UdpSocket>,
) -> (
    tokio_util::sync::CancellationToken,
    tokio::task::JoinHandle<std::sync::Arc<koma::daemon::metrics::Counters>>,
) {
    let token = tokio_util::sync::CancellationToken::new();
    let t = token.clone();
    let h = tokio::spawn(async move {
        daemon::run(
            cfg,
            daemon::Sockets {
                inputs: vec![input],
                siblings: vec![siblings],
                control: None,
                web: None,
            },
            t,
        )
        .await
        .unwrap()
    });
    (token, h)
}

fn config(text: &str) -> Config {
    Config::from_toml(text).unwrap_or_else(|e| panic!("{e}"))
}

/// VMC frames of `bones` bones (and the root), frame `f` of a slow sway, as datagrams.
pub(crate) fn vmc_frame(bones: usize, f: usize) -> Vec<Vec<u8>> {
    let names: Vec<String> = std::iter::once("Root".to_string())
        .chain((1..=bones).map(|i| format!("Bone{i:02}")))
        .collect();
    let pos = vec![glam::Vec3::new(0.0, 0.1, 0.0); names.len()];
    let rot: Vec<glam::Quat> = (0..names.len())
        .map(|i| glam::Quat::from_rotation_x((f as f32 * 0.05 + i as f32).sin() * 0.5))
        .collect();
    let mut out = Vec::new();
    koma::protocol::vmc::Encoder::default().encode(
        &names,
        &pos,
        &rot,
        f as f32 / 100.0,
        65000,
        &mut |d| out.push(d.to_vec()),
    );
    out
}

/// `/koma/status` from the control port: the reply's counters by name.
async fn status(control: SocketAddr) -> std::collections::HashMap<String, i64> {
    let ctl = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let q = rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/koma/status".into(),
        args: vec![],
    }))
    .unwrap();
    ctl.send_to(&q, control).await.unwrap();
    let mut buf = vec![0u8; 65536];
    let n = tokio::time::timeout(Duration::from_secs(5), ctl.recv(&mut buf))
        .await
        .expect("a status reply")
        .unwrap();
    let reply = koma::protocol::osc::parse_message(&buf[..n]).unwrap();
    let mut args = Vec::new();
    assert!(reply.args_into(&mut args));
    args.chunks(2)
        .filter_map(|kv| match kv {
            [Arg::Str(k), Arg::Long(v)] => Some((k.to_string(), *v)),
            _ => None,
        })
        .collect()
}

/// A VMC output whose sends fail (port 0 cannot be sent to) counts every failed datagram in
/// `output_errors`, none in `output_no_buffer` (that is for a kernel out of buffer space)
/// or `datagrams_sent`, and `/koma/status` answers both counters.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn output_send_errors_are_counted_and_answered() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let control = udp();
    let control_addr = control.local_addr().unwrap();
    let mut cfg = config(&format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:9\"\nsend = \"every-frame\"\n[control]\nbind = \"{control_addr}\"\n"
    ));
    // The configuration refuses port 0 (issue 33); what is tested here is the counting of
    // sends that fail at run time, so the target is set past the check.
    if let koma::daemon::config::Sink::Vmc { target, .. } = &mut cfg.outputs[0] {
        *target = "127.0.0.1:0".parse().unwrap();
    }
    let (token, handle) = start(cfg, vec![input], Some(control)).await;
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    let mut errors = 0;
    // Frames until the output has tried (and failed) to send for a while; bounded.
    for f in 0..1000 {
        interval.tick().await;
        for d in vmc_frame(5, f) {
            sock.send_to(&d, target).await.unwrap();
        }
        if f % 20 == 19 {
            let s = status(control_addr).await;
            assert_eq!(s.get("output_no_buffer"), Some(&0), "{s:?}");
            errors = s["output_errors"];
            if errors >= 20 {
                break;
            }
        }
    }
    assert!(errors >= 20, "send errors counted: {errors}");
    token.cancel();
    let c = handle.await.unwrap();
    assert!(c.output_errors.load(Relaxed) >= errors as u64);
    assert_eq!(c.datagrams_sent.load(Relaxed), 0);
    assert_eq!(c.output_no_buffer.load(Relaxed), 0);
}

/// Forty VMC senders on an input with two workers (bound together): every frame of every admitted sender
/// arrives, none lost or out of order (a sender's frames stay on one worker), and the
/// stream limit holds for the input as a whole — 30 streams, not 30 per worker.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_share_the_stream_limit_and_keep_each_sender_whole() {
    let (input, siblings) = udp_group(2);
    let target = input.local_addr().unwrap();
    let cfg = config(&format!(
        "[limits]\nmax_streams = 30\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\nworkers = 2\n"
    ));
    let (token, handle) = start_workers(cfg, input, siblings).await;
    let senders: Vec<UdpSocket> = futures_join(40).await;
    let frames = 40;
    // Two frames from the first 30 senders (a frame is whole once the next begins), so
    // they hold the slots, delivering frames, before the other ten start.
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    for f in 0..2 {
        interval.tick().await;
        for s in &senders[..30] {
            for d in vmc_frame(10, f) {
                s.send_to(&d, target).await.unwrap();
            }
        }
    }
    for f in 2..frames {
        interval.tick().await;
        for (k, s) in senders.iter().enumerate() {
            for d in vmc_frame(10, if k < 30 { f } else { f - 2 }) {
                s.send_to(&d, target).await.unwrap();
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(c.streams_started.load(Relaxed), 30, "{:?}", c.snapshot());
    assert_eq!(c.frames_in.load(Relaxed), 30 * frames as u64);
    assert_eq!(c.frames_lost.load(Relaxed), 0);
    assert_eq!(c.frames_out_of_order.load(Relaxed), 0);
    assert_eq!(c.streams_evicted.load(Relaxed), 0);
    assert_eq!(c.streams_refused.load(Relaxed), 10 * (frames as u64 - 2));
}

async fn futures_join(n: usize) -> Vec<UdpSocket> {
    let mut v = Vec::new();
    for _ in 0..n {
        v.push(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    }
    v
}

/// nginx, or None (skipped) when it or its stream module is missing — a failure instead when
/// `KOMA_REQUIRE_PEERS` is set (CI installs both).
fn nginx() -> Option<std::path::PathBuf> {
    let found = ["/usr/sbin/nginx", "/usr/bin/nginx"]
        .iter()
        .map(std::path::PathBuf::from)
        .find(|p| p.exists())
        .filter(|_| std::path::Path::new("/usr/lib/nginx/modules/ngx_stream_module.so").exists());
    if found.is_none() {
        assert!(
            std::env::var_os("KOMA_REQUIRE_PEERS").is_none(),
            "nginx with its stream module is required (KOMA_REQUIRE_PEERS is set) but missing: apt-get install nginx libnginx-mod-stream"
        );
        crate::common::skip("nginx or libnginx-mod-stream not installed");
    }
    found
}

/// The shipped scale-out example, `config/nginx-scale-out.conf`, run as written except for
/// its ports: two koma instances (two receive workers each) behind nginx, 24 performers from
/// 24 loopback addresses.
/// Every performer lands on exactly one instance (one stream there with all its frames, none
/// split across the two), and both instances get performers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nginx_keeps_each_sender_on_one_instance() {
    let Some(nginx) = nginx() else { return };
    let dir = tempfile::tempdir().unwrap();
    let ((a, a_more), (b, b_more)) = (udp_group(2), udp_group(2));
    let (pa, pb) = (a.local_addr().unwrap(), b.local_addr().unwrap());
    let listen = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let front = listen.local_addr().unwrap();
    drop(listen);
    let shipped = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/nginx-scale-out.conf"
    ))
    .unwrap();
    let conf = shipped
        .replace("listen 39541 udp", &format!("listen {front} udp"))
        .replace("127.0.0.1:39641", &pa.to_string())
        .replace("127.0.0.1:39642", &pb.to_string());
    assert_ne!(conf, shipped);
    let conf_path = dir.path().join("nginx.conf");
    std::fs::write(&conf_path, conf).unwrap();
    let mut child = std::process::Command::new(&nginx)
        .arg("-p")
        .arg(dir.path())
        .arg("-e")
        .arg(dir.path().join("error.log"))
        .arg("-c")
        .arg(&conf_path)
        .arg("-g")
        .arg(format!(
            "daemon off; master_process off; pid {};",
            dir.path().join("nginx.pid").display()
        ))
        .stdin(std::process::Stdio::null())
        .spawn()
        .expect("nginx starts");
    let kill = KillOnDrop(&mut child);
    let cfg = |bind: SocketAddr| {
        config(&format!(
            "[limits]\nidle_timeout = \"30s\"\n[[inputs]]\ntype = \"vmc\"\nbind = \"{bind}\"\n"
        ))
    };
    let (ta, ha) = start_workers(cfg(pa), a, a_more).await;
    let (tb, hb) = start_workers(cfg(pb), b, b_more).await;
    // nginx is listening once a datagram to it is not refused: probe until then (bounded).
    let probe = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    probe.connect(front).unwrap();
    let mut up = false;
    for _ in 0..100 {
        let mut buf = [0u8; 4];
        probe
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        // An unreachable port answers the send with ECONNREFUSED on the next call.
        let _ = probe.send(b"");
        if let Err(e) = probe.recv(&mut buf) {
            if e.kind() != std::io::ErrorKind::ConnectionRefused {
                up = true;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let log = || std::fs::read_to_string(dir.path().join("error.log")).unwrap_or_default();
    assert!(up, "nginx did not start listening: {}", log());
    let senders: Vec<UdpSocket> = {
        let mut v = Vec::new();
        for k in 0..24 {
            v.push(
                UdpSocket::bind(format!("127.0.0.{}:0", 10 + k))
                    .await
                    .unwrap(),
            );
        }
        v
    };
    let frames = 40;
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    for f in 0..frames {
        interval.tick().await;
        for s in &senders {
            for d in vmc_frame(10, f) {
                s.send_to(&d, front).await.unwrap();
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    ta.cancel();
    tb.cancel();
    let (ca, cb) = (ha.await.unwrap(), hb.await.unwrap());
    drop(kill);
    let started = |c: &koma::daemon::metrics::Counters| c.streams_started.load(Relaxed);
    let frames_in = |c: &koma::daemon::metrics::Counters| c.frames_in.load(Relaxed);
    let (sa, sb) = (started(&ca), started(&cb));
    assert_eq!(
        sa + sb,
        24,
        "one stream per performer: {sa} + {sb}; {}",
        log()
    );
    assert!(sa > 0 && sb > 0, "both instances used: {sa} + {sb}");
    assert_eq!(
        frames_in(&ca) + frames_in(&cb),
        24 * frames as u64,
        "every frame of every performer, on its one instance"
    );
    assert_eq!(frames_in(&ca), sa * frames as u64);
}

/// Kills a child process when dropped (a failing assertion must not leave nginx running).
struct KillOnDrop<'a>(&'a mut std::process::Child);

impl Drop for KillOnDrop<'_> {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Squatters (one bone message now and then, never a whole frame) fill the stream table of
/// an input with two workers, all of them on worker 1; performers the kernel puts on worker 0
/// (which holds no squatter to evict) take squatters' slots on worker 1 and keep them: every
/// frame arrives. Which worker a sender lands on is found first by probing the group (the
/// kernel's choice depends only on the addresses, and the group does not change).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn squatters_on_another_worker_give_way_to_a_performer() {
    let (input, siblings) = udp_group(2);
    let target = input.local_addr().unwrap();
    // Senders sorted by the worker the kernel gives them.
    let mut on: [Vec<std::net::UdpSocket>; 2] = [Vec::new(), Vec::new()];
    let group = [&input, &siblings[0]];
    while on[0].len() < 2 || on[1].len() < 8 {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        s.send_to(b"probe", target).unwrap();
        let mut buf = [0u8; 8];
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        let w = loop {
            assert!(std::time::Instant::now() < deadline, "probe lost");
            if let Some(w) = (0..2).find(|&w| group[w].recv_from(&mut buf).is_ok()) {
                break w;
            }
        };
        on[w].push(s);
    }
    let [performers, squatters] = on;
    let squatters: Vec<UdpSocket> = squatters
        .into_iter()
        .take(8)
        .map(|s| {
            s.set_nonblocking(true).unwrap();
            UdpSocket::from_std(s).unwrap()
        })
        .collect();
    let performers: Vec<UdpSocket> = performers
        .into_iter()
        .take(2)
        .map(|s| {
            s.set_nonblocking(true).unwrap();
            UdpSocket::from_std(s).unwrap()
        })
        .collect();
    let cfg = config(&format!(
        "[limits]\nmax_streams = 8\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n"
    ));
    let (token, handle) = start_workers(cfg, input, siblings).await;
    let lone = lone_bone();
    for s in &squatters {
        s.send_to(&lone, target).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let frames = 60;
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    for f in 0..frames {
        interval.tick().await;
        for p in &performers {
            for d in vmc_frame(3, f) {
                p.send_to(&d, target).await.unwrap();
            }
        }
        if f % 5 == 0 {
            for s in &squatters {
                s.send_to(&lone, target).await.unwrap();
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    token.cancel();
    let c = handle.await.unwrap();
    assert_eq!(
        c.frames_in.load(Relaxed),
        2 * frames as u64,
        "{:?}",
        c.snapshot()
    );
    assert_eq!(c.streams_started.load(Relaxed), 2);
    assert!(c.streams_evicted.load(Relaxed) >= 2);
}

/// A flooded input gives its thread back after every wake-up's ration of receive batches
/// (16 of up to 32 datagrams): on a one-thread runtime another task runs between them. The
/// socket is filled before the daemon starts, so this does not depend on who is faster:
/// without the yield the input task drains all 8,000 queued datagrams before anything else
/// on its thread runs (tokio's cooperative budget is 128 wake-ups, 65,000 datagrams).
#[test]
fn a_flooded_input_gives_its_thread_back_between_wake_ups() {
    let input = udp();
    let n = 8000u64;
    let granted = daemon::input::workers::set_receive_buffer(&input, 32 << 20).unwrap();
    if granted < 16 << 20 {
        let msg = format!("a 16 MiB receive buffer is needed to queue the flood, granted {granted} (net.core.rmem_max; root or CAP_NET_ADMIN forces it)");
        assert!(std::env::var("KOMA_REQUIRE_PEERS").is_err(), "{msg}");
        crate::common::skip(&msg);
        return;
    }
    let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    for _ in 0..n {
        tx.send_to(
            b"not OSC at all, 32 bytes of it..",
            input.local_addr().unwrap(),
        )
        .unwrap();
    }
    assert_eq!(
        daemon::input::workers::kernel_drops(&input),
        Some(0),
        "every datagram queued"
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let steps = rt.block_on(async {
        let counters = std::sync::Arc::new(koma::daemon::metrics::Counters::default());
        let token = tokio_util::sync::CancellationToken::new();
        let d = tokio::spawn(daemon::run_with(
            config("[[inputs]]\ntype = \"vmc\"\nbind = \"127.0.0.1:0\"\nworkers = 1\n"),
            daemon::Sockets {
                inputs: vec![input],
                siblings: vec![Vec::new()],
                control: None,
                web: None,
            },
            token.clone(),
            counters.clone(),
        ));
        // Between two turns of this task, how many datagrams the input handled.
        let (mut steps, mut last) = (Vec::new(), 0);
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while last < n && std::time::Instant::now() < deadline {
            let now = counters.datagrams.load(Relaxed);
            steps.push(now - last);
            last = now;
            tokio::task::yield_now().await;
        }
        token.cancel();
        d.await.unwrap().unwrap();
        steps
    });
    let total: u64 = steps.iter().sum();
    assert_eq!(total, n, "every datagram handled");
    let most = steps.iter().copied().max().unwrap();
    assert!(
        most <= 16 * 32,
        "the input handled {most} datagrams without giving its thread back ({steps:?})"
    );
}
