//! Issue 13's live path against real peers: a python-osc VMC performer (a real capture at
//! 30, 100 and 120 fps) and a python-osc marionette recording arrival times — exact-pose
//! latency at the shipped delay, no gap or burst through start-up, a stall and the end of a
//! stream, routing of two named performers, recorded frame rates, pass-through in step, and
//! live control held to D — plus the stream counters' bookkeeping.

use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use tokio::net::UdpSocket;

use crate::common::start;
use crate::daemon::{config, osc, udp};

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
