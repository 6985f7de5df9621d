//! BVH replay: a file sent as a paced live stream, so tests and demos need no capture
//! hardware.
//!
//! Owns: pacing (the file's own frame time × speed, measured against a monotonic clock so
//! sleeps never accumulate drift; speed 0 = as fast as possible), koma's own OSC messages
//! (skeleton message first and about once a second, then one frame message per frame, then
//! `/koma/end`), looping and ranges.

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

/// Progress, reported about ten times a second.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub sent: usize,
    pub total: usize,
    pub elapsed: Duration,
    /// Datagrams the receiver refused (ICMP port unreachable: nothing listens there).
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
    let end = o
        .frames
        .map_or(m.frames(), |n| (o.start + n).min(m.frames()));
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
            let rt = Retarget::new(&m.skeleton, &map)?;
            if !rt.unmapped.is_empty() {
                tracing::warn!(family = %rt.family, joints = ?rt.unmapped, "joints with no Unity bone are not sent");
                eprintln!(
                    "koma replay: bone map '{}'; not sent (no Unity bone): {}",
                    rt.family,
                    rt.unmapped.join(", ")
                );
            }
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
            if last_progress.elapsed() >= Duration::from_millis(100) {
                last_progress = Instant::now();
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
    progress(Progress {
        sent,
        total,
        elapsed: t0.elapsed(),
        refused,
    });
    Ok(sent)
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
