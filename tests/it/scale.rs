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

use crate::common::start;

fn udp() -> std::net::UdpSocket {
    daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap()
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
    let cfg = config(&format!(
        "[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"127.0.0.1:0\"\nsend = \"every-frame\"\n[control]\nbind = \"{control_addr}\"\n"
    ));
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

/// Forty VMC senders on an input with two workers: every frame of every admitted sender
/// arrives, none lost or out of order (a sender's frames stay on one worker), and the
/// stream limit holds for the input as a whole — 30 streams, not 30 per worker.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_share_the_stream_limit_and_keep_each_sender_whole() {
    let input = udp();
    let target = input.local_addr().unwrap();
    let cfg = config(&format!(
        "[limits]\nmax_streams = 30\n[[inputs]]\ntype = \"vmc\"\nbind = \"{target}\"\nworkers = 2\n"
    ));
    let (token, handle) = start(cfg, vec![input], None).await;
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
