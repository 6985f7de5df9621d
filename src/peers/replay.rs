//! BVH replay: a file sent as a paced live stream, so tests and demos need no capture
//! hardware.
//!
//! Owns: pacing (the file's own frame time × speed, measured against a monotonic clock so
//! sleeps never accumulate drift; speed 0 = as fast as possible), koma's own OSC messages
//! (skeleton message first and about once a second, then one frame message per frame, then
//! `/koma/end`), looping and ranges, and counting the datagrams a target refuses (a
//! connected socket hears the ICMP "port unreachable" of a port where nothing listens).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use crate::bvh::retarget::{BoneMap, Retarget};
use crate::bvh::Motion;
use crate::core::skeleton::Pose;
use crate::protocol::koma_osc;

/// What goes on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// koma's own OSC messages ([`koma_osc`]): skeleton + frames, lossless, any skeleton.
    KomaOsc,
    /// VMC: Unity HumanBodyBones, Unity coordinates, T-pose-relative rotations.
    Vmc { bundle_bytes: usize },
}

#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub format: Format,
    pub target: SocketAddr,
    pub stream: String,
    /// Multiple of real time; 0 = as fast as possible.
    pub speed: f64,
    pub looped: bool,
    pub start: usize,
    pub frames: Option<usize>,
    /// Send `/koma/end` after the last frame (the stream is finished at once rather than
    /// by the receiver's idle timeout).
    pub end: bool,
}

impl ReplayOptions {
    /// The frames of `m` one pass sends: from `start`, `frames` of them or to the end.
    pub fn frames_per_pass(&self, m: &Motion) -> usize {
        let avail = m.frames().saturating_sub(self.start);
        self.frames.map_or(avail, |n| n.min(avail))
    }
}

/// Progress, reported about ten times a second.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub sent: usize,
    pub total: usize,
    pub elapsed: Duration,
    /// Datagrams the receiver refused (ICMP port unreachable: nothing listens there). The
    /// first refusal is reported at once.
    pub refused: usize,
}

/// Sends the motion; returns frames sent. Stops cleanly (with `/koma/end`) on cancel.
pub async fn replay(
    m: &Motion,
    o: &ReplayOptions,
    cancel: CancellationToken,
    progress: impl FnMut(Progress),
) -> Result<usize> {
    replay_with(m, o, None, cancel, progress).await
}

/// [`replay`] with a bone map for VMC (default: detected from the joint names).
pub async fn replay_with(
    m: &Motion,
    o: &ReplayOptions,
    bonemap: Option<&BoneMap>,
    cancel: CancellationToken,
    mut progress: impl FnMut(Progress),
) -> Result<usize> {
    if m.frames() == 0 {
        bail!("the file has no frames to replay");
    }
    if o.start >= m.frames() {
        bail!(
            "--start {} is past the last frame ({})",
            o.start,
            m.frames() - 1
        );
    }
    if !(o.speed >= 0.0 && o.speed.is_finite()) {
        bail!("--speed must be ≥ 0, got {}", o.speed);
    }
    let end = o.start + o.frames_per_pass(m);
    let local: SocketAddr = if o.target.is_ipv4() {
        "0.0.0.0:0".parse()?
    } else {
        "[::]:0".parse()?
    };
    let sock = UdpSocket::bind(local).await?;
    // Connected, so an ICMP "port unreachable" from the target comes back as a refused send
    // and the user hears that nothing listens there.
    sock.connect(o.target).await?;
    let mut refused = 0usize;
    // Refusals `progress` has heard of: the first is reported at once, not at the next tick.
    let mut refused_reported = 0usize;
    let hierarchy = koma_osc::hierarchy_text(&m.skeleton);
    let mut buf = Vec::new();
    let mut vmc = match o.format {
        Format::KomaOsc => {
            koma_osc::encode_skeleton(&mut buf, &o.stream, m.frame_time, &hierarchy);
            send(&sock, &buf, &mut refused).await?;
            None
        }
        Format::Vmc { bundle_bytes } => {
            let map = match bonemap {
                Some(b) => b.clone(),
                None => BoneMap::detect(&m.skeleton)?,
            };
            // The joints it leaves out are the caller's to say, once (`Retarget::not_sent`,
            // as `koma replay` does before sending), not each performer's.
            let rt = Retarget::new(&m.skeleton, &map)?;
            let names: Vec<String> = std::iter::once("root".to_string())
                .chain(rt.names().map(str::to_string))
                .collect();
            Some(VmcState {
                rt,
                names,
                bundle_bytes,
                enc: crate::protocol::vmc::Encoder::default(),
                pose: Pose::default(),
                pos: Vec::new(),
                rot: Vec::new(),
                dgrams: Vec::new(),
            })
        }
    };
    let t0 = Instant::now();
    let mut last_skeleton = t0;
    let mut last_progress = t0;
    let mut sent = 0usize;
    let mut seq: i32 = 0;
    let total = if o.looped { usize::MAX } else { end - o.start };
    'outer: loop {
        for f in o.start..end {
            if cancel.is_cancelled() {
                break 'outer;
            }
            if o.speed > 0.0 {
                let due = t0 + Duration::from_secs_f64(sent as f64 * m.frame_time / o.speed);
                let now = Instant::now();
                if due > now {
                    tokio::select! {
                        _ = tokio::time::sleep(due - now) => {}
                        _ = cancel.cancelled() => break 'outer,
                    }
                }
            } else if sent % 256 == 255 {
                tokio::task::yield_now().await;
            }
            match vmc.as_mut() {
                None => {
                    if last_skeleton.elapsed() >= Duration::from_secs(1) {
                        koma_osc::encode_skeleton(&mut buf, &o.stream, m.frame_time, &hierarchy);
                        send(&sock, &buf, &mut refused).await?;
                        last_skeleton = Instant::now();
                    }
                    koma_osc::encode_frame(
                        &mut buf,
                        &o.stream,
                        seq,
                        sent as f64 * m.frame_time,
                        m.frame(f),
                    );
                    send(&sock, &buf, &mut refused).await?;
                }
                Some(v) => {
                    v.frame(m, f, sent as f64 * m.frame_time);
                    for d in &v.dgrams {
                        send(&sock, d, &mut refused).await?;
                    }
                }
            }
            seq = seq.wrapping_add(1);
            sent += 1;
            if last_progress.elapsed() >= Duration::from_millis(100)
                || (refused > 0 && refused_reported == 0)
            {
                last_progress = Instant::now();
                refused_reported = refused;
                progress(Progress {
                    sent,
                    total,
                    elapsed: t0.elapsed(),
                    refused,
                });
            }
        }
        if !o.looped {
            break;
        }
    }
    if o.end && vmc.is_none() {
        koma_osc::encode_end(&mut buf, &o.stream);
        send(&sock, &buf, &mut refused).await?;
    }
    // The last datagram's refusal has no later send to come back on: it waits on the socket.
    if let Ok(Some(e)) = sock.take_error() {
        if e.kind() == std::io::ErrorKind::ConnectionRefused {
            refused += 1;
        }
    }
    progress(Progress {
        sent,
        total,
        elapsed: t0.elapsed(),
        refused,
    });
    Ok(sent)
}

/// [`replay_with`] as `n` performers at once (`koma replay --performers N`): `n` sockets,
/// each its own sender address (VMC tells performers apart by address), the same take from
/// each, their starts spread over one frame (`k/n` of a frame for performer `k`) as
/// independent performers' phases would be; koma streams are named `<stream>-1` …
/// `<stream>-n`. Each performer is a task of the runtime, so a sender machine's cores all
/// send. `progress` gets the sums over every performer about ten times a second and once
/// at the end. Returns frames sent in all. `n = 1` is [`replay_with`] itself.
pub async fn replay_performers(
    m: std::sync::Arc<Motion>,
    o: &ReplayOptions,
    bonemap: Option<std::sync::Arc<BoneMap>>,
    n: usize,
    cancel: CancellationToken,
    mut progress: impl FnMut(Progress),
) -> Result<usize> {
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
    use std::sync::Arc;
    if n <= 1 {
        return replay_with(&m, o, bonemap.as_deref(), cancel, progress).await;
    }
    // Each performer's latest progress, summed for `progress`.
    let each: Arc<Vec<[AtomicUsize; 2]>> = Arc::new((0..n).map(|_| Default::default()).collect());
    let frame = if o.speed > 0.0 {
        m.frame_time / o.speed
    } else {
        0.0
    };
    let mut set = tokio::task::JoinSet::new();
    for k in 0..n {
        let (m, bonemap, cancel, each) = (m.clone(), bonemap.clone(), cancel.clone(), each.clone());
        let o = ReplayOptions {
            stream: format!("{}-{}", o.stream, k + 1),
            ..o.clone()
        };
        let phase = Duration::from_secs_f64(frame * k as f64 / n as f64);
        set.spawn(async move {
            tokio::select! {
                _ = tokio::time::sleep(phase) => {}
                _ = cancel.cancelled() => return Ok(0),
            }
            replay_with(&m, &o, bonemap.as_deref(), cancel, |p| {
                each[k][0].store(p.sent, Relaxed);
                each[k][1].store(p.refused, Relaxed);
            })
            .await
        });
    }
    let t0 = Instant::now();
    let total = if o.looped {
        usize::MAX
    } else {
        o.frames_per_pass(&m).saturating_mul(n)
    };
    let report = |progress: &mut dyn FnMut(Progress)| {
        let sum = |i: usize| each.iter().map(|e| e[i].load(Relaxed)).sum::<usize>();
        progress(Progress {
            sent: sum(0),
            total,
            elapsed: t0.elapsed(),
            refused: sum(1),
        });
    };
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut sent = 0usize;
    let mut first_error = None;
    loop {
        tokio::select! {
            r = set.join_next() => match r {
                None => break,
                Some(Ok(Ok(s))) => sent += s,
                Some(Ok(Err(e))) => {
                    // One performer's error ends them all (the same socket error would
                    // come to each).
                    cancel.cancel();
                    first_error.get_or_insert(e);
                }
                Some(Err(e)) => {
                    cancel.cancel();
                    first_error.get_or_insert(anyhow::anyhow!("a performer's task failed: {e}"));
                }
            },
            _ = tick.tick() => report(&mut progress),
        }
    }
    report(&mut progress);
    match first_error {
        Some(e) => Err(e),
        None => Ok(sent),
    }
}

/// One datagram to the connected target; a refusal is counted, not an error (the receiver
/// may start later).
async fn send(sock: &UdpSocket, bytes: &[u8], refused: &mut usize) -> Result<()> {
    match sock.send(bytes).await {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
            *refused += 1;
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

struct VmcState {
    rt: Retarget,
    names: Vec<String>,
    bundle_bytes: usize,
    enc: crate::protocol::vmc::Encoder,
    pose: Pose,
    pos: Vec<glam::Vec3>,
    rot: Vec<glam::Quat>,
    dgrams: Vec<Vec<u8>>,
}

impl VmcState {
    fn frame(&mut self, m: &Motion, f: usize, t: f64) {
        m.skeleton.pose_into(m.frame(f), &mut self.pose);
        let (mut pos, mut rot) = (std::mem::take(&mut self.pos), std::mem::take(&mut self.rot));
        self.rt.convert(&m.skeleton, &self.pose, &mut pos, &mut rot);
        pos.insert(0, glam::Vec3::ZERO);
        rot.insert(0, glam::Quat::IDENTITY);
        self.dgrams.clear();
        let dg = &mut self.dgrams;
        self.enc.encode(
            &self.names,
            &pos,
            &rot,
            t as f32,
            self.bundle_bytes,
            &mut |d| dg.push(d.to_vec()),
        );
        self.pos = pos;
        self.rot = rot;
    }
}
