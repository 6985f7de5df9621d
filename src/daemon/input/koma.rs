//! An input task's koma-OSC side: a datagram of koma's own messages (`/koma/...`) decoded,
//! checked against the limits and applied to the streams it names (skeleton, frames, end),
//! each new skeleton or restart within the stream's budget (`churn::SkeletonChanges`).

use super::*;
use crate::daemon::input::churn::SkeletonChanges;
use crate::protocol::koma_osc::{self, Decoded, KomaMsg, KomaMsgError};

/// Ended koma streams whose change budgets are remembered, at most (a flood of ids only
/// forgets them sooner).
const ENDED_BUDGETS: usize = 1024;

impl InputTask {
    pub(super) fn koma_datagram(&mut self, bytes: &[u8], from: SocketAddr, now: Instant) {
        let mut values = Vec::new();
        let max_messages = self.limits.max_messages;
        let mut unknown = false;
        koma_osc::datagram(bytes, max_messages, &mut |d| match d {
            Decoded::Message(msg) => self.koma_message(msg, from, now, &mut values),
            Decoded::Rejected(KomaMsgError::UnknownAddress) => {
                self.bus.counters.unknown_address.fetch_add(1, Relaxed);
                unknown = true;
            }
            Decoded::Rejected(KomaMsgError::WrongTypes) | Decoded::Malformed(_) => {
                self.bus.counters.malformed.fetch_add(1, Relaxed);
            }
            Decoded::OverLimit => {
                self.bus.counters.messages_over_limit.fetch_add(1, Relaxed);
                self.log_once(
                    2,
                    "messages beyond limits.max_messages in one datagram dropped (logged once)",
                );
            }
        });
        // Looked for only in a datagram with unknown addresses, until said once.
        if unknown && !self.limit_logged[4] && bytes.windows(5).any(|w| w == b"/VMC/") {
            self.log_once(
                4,
                "VMC messages (/VMC/...) arrive on this koma input and are dropped: send them to a VMC input (type = \"vmc\", default 127.0.0.1:39541) (logged once)",
            );
        }
    }

    fn koma_message(
        &mut self,
        msg: KomaMsg,
        from: SocketAddr,
        now: Instant,
        values: &mut Vec<f64>,
    ) {
        match msg {
            KomaMsg::Skeleton {
                stream,
                frame_time,
                hierarchy,
            } => {
                if !crate::core::settings::FRAME_TIME_RANGE_S.contains(&frame_time) {
                    self.bus.counters.malformed.fetch_add(1, Relaxed);
                    return;
                }
                let mut changes = SkeletonChanges::new(now);
                if let Some(mut ended) = self.ended_budgets.remove(stream) {
                    // A stream of this id ended a moment ago: starting it again is a change.
                    if !ended.take(hierarchy, now) {
                        self.bus
                            .counters
                            .skeleton_changes_refused
                            .fetch_add(1, Relaxed);
                        self.ended_budgets.insert(Arc::from(stream), ended);
                        return;
                    }
                    changes = ended;
                }
                if let Some(s) = self.streams.get_mut(stream) {
                    if matches!(&s.sender, SenderState::KomaOsc { hierarchy: h, .. } if h == hierarchy)
                    {
                        s.skeleton_changes.asked(hierarchy, now);
                        return;
                    }
                    if matches!(s.sender, SenderState::KomaOsc { .. }) && s.origin != from {
                        self.bus.counters.foreign_sender.fetch_add(1, Relaxed);
                        return;
                    }
                    // A few new skeletons a second per stream: a sender changing it every
                    // message does not make a take (and files) of each.
                    if !s.skeleton_changes.take(hierarchy, now) {
                        self.bus
                            .counters
                            .skeleton_changes_refused
                            .fetch_add(1, Relaxed);
                        return;
                    }
                    changes = s.skeleton_changes;
                    // A new skeleton mid-stream: finish the old one, start again.
                    self.bus.counters.skeleton_changes.fetch_add(1, Relaxed);
                    self.end_stream(stream, "skeleton changed");
                }
                if !self.admit(stream, from, now) {
                    return;
                }
                // Parsed against the joint limit as it goes (one past it, to tell a large
                // skeleton from a broken one).
                let sk = match koma_osc::parse_hierarchy(
                    hierarchy,
                    &format!("{from} stream {stream}"),
                    self.limits.max_joints + 1,
                ) {
                    Ok(sk) if sk.joints.len() <= self.limits.max_joints => sk,
                    Ok(_) => {
                        self.bus.counters.joints_refused.fetch_add(1, Relaxed);
                        return;
                    }
                    Err(e) => {
                        self.bus.counters.malformed.fetch_add(1, Relaxed);
                        tracing::debug!(error = %e, "bad skeleton message");
                        return;
                    }
                };
                let mut s = new_stream(
                    stream,
                    from,
                    SenderState::KomaOsc {
                        hierarchy: hierarchy.to_string(),
                        next_seq: None,
                        suspect: None,
                    },
                    self.pcfg.clone(),
                    now,
                );
                s.skeleton_changes = changes;
                start_core(
                    &mut s,
                    sk,
                    frame_time,
                    self.limits.max_values_per_s,
                    &self.bus,
                );
                self.insert_stream(Arc::from(stream), s);
            }
            KomaMsg::Frame {
                stream,
                seq,
                values: blob,
                ..
            } => {
                let Some(s) = self.streams.get_mut(stream) else {
                    self.bus
                        .counters
                        .frames_without_skeleton
                        .fetch_add(1, Relaxed);
                    return;
                };
                s.last_seen = now;
                if s.too_fast {
                    // Refused (logged, counted): dropped, and not a whole frame for admission.
                    return;
                }
                let n = s.skeleton.channel_count();
                if !koma_osc::read_values(blob, n, values) {
                    self.bus.counters.malformed.fetch_add(1, Relaxed);
                    s.malformed += 1;
                    return;
                }
                if s.last_frame.is_none() {
                    self.admission.first_frame(stream);
                }
                s.last_frame = Some(now);
                let SenderState::KomaOsc {
                    next_seq, suspect, ..
                } = &mut s.sender
                else {
                    return;
                };
                let verdict = next_seq.map(|want| seq_verdict(want, seq));
                // A far jump ahead is believed once frames keep following it in order; one
                // stray (or spoofed) frame does not move the stream's timeline.
                let believed_jump = match (verdict, *suspect) {
                    (Some(SeqVerdict::Suspicious), Some((after, n))) if after == seq => {
                        if n + 1 >= SEQ_BELIEVE {
                            *suspect = None;
                            true
                        } else {
                            *suspect = Some((seq.wrapping_add(1), n + 1));
                            self.bus.counters.frames_suspicious.fetch_add(1, Relaxed);
                            return;
                        }
                    }
                    (Some(SeqVerdict::Suspicious), _) => {
                        *suspect = Some((seq.wrapping_add(1), 1));
                        self.bus.counters.frames_suspicious.fetch_add(1, Relaxed);
                        return;
                    }
                    _ => false,
                };
                if believed_jump || verdict == Some(SeqVerdict::Restart) {
                    // The sender restarted: a new take on the same skeleton, within the same
                    // budget as new skeletons (a sender sending its numbers back and forth
                    // made a take, and two files, of every jump).
                    if !s.skeleton_changes.restart(now) {
                        // Refused: the frames carry on in the current take from the new
                        // numbers (a sender that did restart is not locked out).
                        self.bus
                            .counters
                            .skeleton_changes_refused
                            .fetch_add(1, Relaxed);
                        if let SenderState::KomaOsc { next_seq, .. } = &mut s.sender {
                            *next_seq = Some(seq.wrapping_add(1));
                        }
                        push_frame(s, values, Some(now), &self.bus);
                        return;
                    }
                    let changes = s.skeleton_changes;
                    let id = s.id.to_string();
                    let sk = (*s.skeleton).clone();
                    let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                    let kind = SenderState::KomaOsc {
                        hierarchy: match &s.sender {
                            SenderState::KomaOsc { hierarchy, .. } => hierarchy.clone(),
                            _ => String::new(),
                        },
                        next_seq: None,
                        suspect: None,
                    };
                    self.end_stream(&id, "sender restarted");
                    let mut s2 = new_stream(&id, from, kind, self.pcfg.clone(), now);
                    s2.skeleton_changes = changes;
                    s2.last_frame = Some(now);
                    start_core(&mut s2, sk, ft, self.limits.max_values_per_s, &self.bus);
                    self.insert_stream(Arc::from(id.as_str()), s2);
                    let s = self.streams.get_mut(id.as_str()).expect("just inserted");
                    if let SenderState::KomaOsc { next_seq, .. } = &mut s.sender {
                        *next_seq = Some(seq.wrapping_add(1));
                    }
                    push_frame(s, values, Some(now), &self.bus);
                    return;
                }
                match verdict {
                    Some(SeqVerdict::Old) => {
                        self.bus.counters.frames_out_of_order.fetch_add(1, Relaxed);
                        return;
                    }
                    Some(SeqVerdict::InOrder { lost }) if lost > 0 => {
                        let lost = lost as u64;
                        self.bus.counters.frames_lost.fetch_add(lost, Relaxed);
                        // Hold the last pose through a short gap so the stream's timeline
                        // (frame index × frame time) stays true; a long one is not filled.
                        let ft = s.core.as_ref().map_or(0.01, |c| c.frame_time);
                        let fill = (lost as usize).min(((0.5 / ft).ceil() as usize).max(30));
                        if let Some(last) = s.last_input.clone() {
                            for _ in 0..fill {
                                push_frame(s, &last, None, &self.bus);
                            }
                        }
                    }
                    _ => {}
                }
                let SenderState::KomaOsc { next_seq, .. } = &mut s.sender else {
                    return;
                };
                *next_seq = Some(seq.wrapping_add(1));
                push_frame(s, values, Some(now), &self.bus);
            }
            KomaMsg::End { stream } => {
                let foreign = self.streams.get(stream).is_some_and(|s| {
                    matches!(s.sender, SenderState::KomaOsc { .. }) && s.origin != from
                });
                if foreign {
                    self.bus.counters.foreign_sender.fetch_add(1, Relaxed);
                    return;
                }
                if let Some(s) = self.streams.get(stream) {
                    let budget = s.skeleton_changes;
                    self.end_stream(stream, "end of stream");
                    if self.ended_budgets.len() >= ENDED_BUDGETS {
                        self.ended_budgets.clear();
                    }
                    self.ended_budgets.insert(Arc::from(stream), budget);
                }
            }
        }
    }
}
