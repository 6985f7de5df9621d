//! Soak: 100 koma streams through a hostile network into the daemon for a bounded time
//! (default 60 s; `KOMA_SOAK_SECS`, `KOMA_SOAK_STREAMS`). Prints frames in and out, what the
//! faults cost, and resident memory at the start and the end. Run: `tools/soak`.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use koma::daemon::config::Config;
use koma::daemon::metrics::Counters;
use koma::daemon::{self, Sockets};
use koma::peers::faults::{mangle, FaultPlan};
use koma::protocol::koma_osc;
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

fn rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn main() {
    let secs: f64 = std::env::var("KOMA_SOAK_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let streams: usize = std::env::var("KOMA_SOAK_STREAMS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let m = koma::bvh::parse_bytes(koma::peers::demo::BUNDLED, koma::peers::demo::BUNDLED_NAME)
        .unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let input = daemon::bind_udp("127.0.0.1:0".parse().unwrap()).unwrap();
        let target = input.local_addr().unwrap();
        let sink = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let cfg = Config::from_toml(&format!(
            "[limits]\nmax_streams = 256\n[[inputs]]\ntype = \"koma\"\nbind = \"{target}\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"{}\"\nsend = \"change\"\n",
            sink.local_addr().unwrap()
        ))
        .unwrap();
        // Drain koma's output as a receiver would.
        let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let r2 = received.clone();
        tokio::spawn(async move {
            let mut buf = vec![0u8; 65536];
            while sink.recv(&mut buf).await.is_ok() {
                r2.fetch_add(1, Relaxed);
            }
        });
        let counters = Arc::new(Counters::default());
        let token = CancellationToken::new();
        let daemon = tokio::spawn(daemon::run_with(cfg, Sockets { inputs: vec![input], control: None, web: None }, token.clone(), counters.clone()));
        let hierarchy = koma_osc::hierarchy_text(&m.skeleton);
        let t0 = Instant::now();
        let mut rss_start = None;
        let mut senders = Vec::new();
        for s in 0..streams {
            let m = m.clone();
            let hierarchy = hierarchy.clone();
            senders.push(tokio::spawn(async move {
                let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
                let id = format!("soak-{s}");
                let mut lap = 0u64;
                let mut buf = Vec::new();
                let start = Instant::now();
                let mut sent = 0u64;
                while start.elapsed().as_secs_f64() < secs {
                    let mut clean = Vec::with_capacity(m.frames() + 1);
                    koma_osc::encode_skeleton(&mut buf, &id, m.frame_time, &hierarchy);
                    clean.push(buf.clone());
                    for f in 0..m.frames() {
                        let seq = (lap as usize * m.frames() + f) as i32;
                        koma_osc::encode_frame(&mut buf, &id, seq, seq as f64 * m.frame_time, m.frame(f));
                        clean.push(buf.clone());
                    }
                    let plan = FaultPlan { seed: 1 + s as u64 * 7919 + lap, burst_at: 300 + (s * 13) % 500, ..FaultPlan::default() };
                    for d in mangle(&clean, &plan) {
                        if start.elapsed().as_secs_f64() >= secs {
                            break;
                        }
                        // Paced at the capture's own rate.
                        let due = start + Duration::from_secs_f64(sent as f64 * m.frame_time);
                        if let Some(w) = due.checked_duration_since(Instant::now()) {
                            tokio::time::sleep(w).await;
                        }
                        let _ = sock.send_to(&d, target).await;
                        sent += 1;
                    }
                    lap += 1;
                }
                let mut end = Vec::new();
                koma_osc::encode_end(&mut end, &id);
                let _ = sock.send_to(&end, target).await;
                sent
            }));
        }
        let mut report = tokio::time::interval(Duration::from_secs(5));
        report.tick().await;
        while t0.elapsed().as_secs_f64() < secs {
            report.tick().await;
            let rss = rss_kb();
            if rss_start.is_none() {
                rss_start = Some(rss);
            }
            println!(
                "{:>5.0} s  frames in {:>8}  lost {:>6}  malformed {:>6}  streams {:>3}  datagrams out {:>8}  RSS {:>7} KiB",
                t0.elapsed().as_secs_f64(),
                counters.frames_in.load(Relaxed),
                counters.frames_lost.load(Relaxed),
                counters.malformed.load(Relaxed),
                counters.streams_started.load(Relaxed) - counters.streams_ended.load(Relaxed),
                received.load(Relaxed),
                rss
            );
        }
        let mut sent = 0;
        for s in senders {
            sent += s.await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
        let rss_end = rss_kb();
        token.cancel();
        let c = daemon.await.unwrap().unwrap();
        println!("soak: {streams} streams for {secs:.0} s with 10 % loss, bursts, reordering, duplicates, garbage, empty and 64 KiB datagrams");
        println!("  datagrams sent {sent}, frames in {}, frames lost {}, out of order {}, malformed {}, oversize {}", c.frames_in.load(Relaxed), c.frames_lost.load(Relaxed), c.frames_out_of_order.load(Relaxed), c.malformed.load(Relaxed), c.oversize_datagrams.load(Relaxed));
        println!("  drawings out {}, VMC datagrams received {}, output drops {}, streams started {} ended {}", c.drawings_out.load(Relaxed), received.load(Relaxed), c.output_dropped.load(Relaxed), c.streams_started.load(Relaxed), c.streams_ended.load(Relaxed));
        println!("  RSS at 5 s {} KiB, at the end {} KiB", rss_start.unwrap_or(0), rss_end);
    });
}
