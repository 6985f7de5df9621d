//! The input path without sockets or threads, for `benches/daemon.rs`: datagrams handed to
//! one input task as its socket would hand them (decode, admission, session, pipeline), the
//! events a VMC output would take queued on its channel and taken off by the caller, so the
//! per-frame cost of everything between `recvmmsg` and `sendmmsg` can be counted
//! (instructions under callgrind, or time) apart from the kernel and the scheduler.
//!
//! Owns nothing the daemon uses; it only assembles the daemon's own parts as `run_with`
//! does for one VMC input with one VMC output.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use crate::daemon::bus::{Bus, OutEvent};
use crate::daemon::config::{Config, Input, InputKind, Passthrough, SendMode};
use crate::daemon::input::InputTask;
use crate::daemon::metrics::Counters;

/// One VMC input's task and one VMC output's queue, driven by hand.
pub struct InputPath {
    task: InputTask,
    rx: crate::daemon::bus::queue::Receiver<OutEvent>,
}

impl InputPath {
    /// The pipeline and limits of `cfg`, a VMC input, and a VMC output sending each new
    /// drawing (`change`) or every frame.
    pub fn new(cfg: &Config, send_change: bool) -> anyhow::Result<InputPath> {
        let pcfg = cfg.pipeline.load()?;
        // The queue and the handle `run_with` makes for a VMC output (the bench drains the
        // queue itself: nothing waits on the bell).
        let (cap, reserve) = crate::daemon::queue_sizes(cfg);
        let (tx, rx) = crate::daemon::bus::queue::bounded(cap);
        let send = if send_change {
            SendMode::Change
        } else {
            SendMode::EveryFrame
        };
        let out = crate::daemon::vmc_handle(
            crate::daemon::sinks::vmc::sender_queue(tx, Passthrough::Sync).0,
            reserve,
            send,
            Passthrough::Sync,
        );
        let task = InputTask::new(
            Input {
                bind: "127.0.0.1:39539".parse()?,
                workers: 1,
                ..Input::new(InputKind::Vmc)
            },
            cfg.limits.clone(),
            pcfg,
            Bus::new(Arc::new(vec![out]), Arc::new(Counters::default())),
            Arc::default(),
            0,
        );
        Ok(InputPath { task, rx })
    }

    /// A receive batch, as the input task takes one from `recvmmsg`.
    pub fn batch(&mut self, datagrams: &[(&[u8], SocketAddr)], now: Instant) {
        self.task.batch(datagrams.iter().copied(), now);
    }

    /// Takes what the output's queue holds, as its thread would; returns how many poses.
    pub fn drain(&mut self) -> usize {
        let mut poses = 0;
        while let Ok(ev) = self.rx.try_recv() {
            if matches!(ev, OutEvent::Limited { .. }) {
                poses += 1;
            }
        }
        poses
    }

    /// Streams the task holds.
    pub fn streams(&self) -> usize {
        self.task.streams.len()
    }

    /// Cache lines a sender's next datagram asks in ahead (see `InputTask::prefetch_stream`),
    /// the mean over the senders.
    pub fn noted_lines(&self) -> f64 {
        let ids = &self.task.vmc_ids;
        let lines: usize = ids.values().map(|v| v.noted_lines()).sum();
        lines as f64 / ids.len().max(1) as f64
    }
}
