//! The BVH recorder's thread: per stream, a raw and/or a limited recording, each a valid BVH
//! file of every frame written even if koma is killed or the disk fills up.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use crate::core::skeleton::Skeleton;
use crate::daemon::bus::OutEvent;
use crate::daemon::metrics::Counters;

/// One BVH file being recorded. The header carries a fixed-width frame count patched in
/// place as frames land, and frames are written whole lines at a time, so the file is a
/// valid BVH of every frame written even if koma is killed (at worst the count trails the
/// lines, which BVH readers — koma's too — accept).
pub(crate) struct Recording {
    path: PathBuf,
    /// For a skeleton with quaternion joints: it, and the one written (those joints as
    /// Euler angles), and a converted frame.
    to_euler: Option<(Skeleton, Skeleton, Vec<f64>)>,
    file: Option<std::fs::File>,
    count_at: u64,
    frames: usize,
    buf: Vec<u8>,
    line: String,
    /// File length and frame count after the last successful flush.
    committed_len: u64,
    committed_frames: usize,
    /// Tests: pretend the disk fills up at this file length.
    disk_limit: Option<u64>,
}

pub(crate) const COUNT_WIDTH: usize = 12;

impl Recording {
    fn create(path: PathBuf, sk: &Skeleton, frame_time: f64) -> std::io::Result<Recording> {
        use std::io::Write;
        let to_euler = sk
            .has_quat()
            .then(|| (sk.clone(), sk.bvh_layout(), Vec::new()));
        let mut head = Vec::new();
        let written = to_euler.as_ref().map_or(sk, |(_, bvh, _)| bvh);
        crate::bvh::write_header(&mut head, written, 0, frame_time)?;
        let text = String::from_utf8_lossy(&head).to_string();
        let at = text
            .find("Frames: ")
            .map(|i| i + "Frames: ".len())
            .unwrap_or(0);
        let fixed = format!(
            "{}{:<w$}{}",
            &text[..at],
            0,
            &text[text[at..].find('\n').map_or(text.len(), |i| at + i)..],
            w = COUNT_WIDTH
        );
        let mut f = create_new(&path)?;
        f.write_all(fixed.as_bytes())?;
        Ok(Recording {
            path,
            to_euler,
            file: Some(f),
            count_at: at as u64,
            frames: 0,
            buf: Vec::new(),
            line: String::new(),
            committed_len: fixed.len() as u64,
            committed_frames: 0,
            disk_limit: None,
        })
    }

    fn push(&mut self, values: &[f64], counters: &Counters) {
        if self.file.is_none() {
            // Stopped (full disk): the count stays what is on disk.
            return;
        }
        let values = match &mut self.to_euler {
            Some((sk, bvh, converted)) => {
                sk.bvh_values(bvh, values, converted);
                &converted[..]
            }
            None => values,
        };
        crate::bvh::format_frame(
            &mut self.line,
            values,
            crate::bvh::WriteOptions { decimals: Some(6) },
        );
        self.buf.extend_from_slice(self.line.as_bytes());
        self.frames += 1;
        if self.buf.len() > 64 * 1024 {
            self.flush(counters);
        }
    }

    fn flush(&mut self, counters: &Counters) {
        use std::io::{Seek, SeekFrom, Write};
        let Some(f) = self.file.as_mut() else {
            self.buf.clear();
            return;
        };
        let limit = self.disk_limit;
        let (buf, committed_len, count_at, frames) =
            (&self.buf, self.committed_len, self.count_at, self.frames);
        let r = (|| -> std::io::Result<()> {
            if let Some(limit) = limit {
                if committed_len + buf.len() as u64 > limit {
                    let room = limit.saturating_sub(committed_len) as usize;
                    f.write_all(&buf[..room.min(buf.len())])?;
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::StorageFull,
                        "No space left on device (simulated)",
                    ));
                }
            }
            f.write_all(buf)?;
            f.seek(SeekFrom::Start(count_at))?;
            f.write_all(format!("{:<w$}", frames, w = COUNT_WIDTH).as_bytes())?;
            f.seek(SeekFrom::End(0))?;
            Ok(())
        })();
        match r {
            Ok(()) => {
                self.committed_len += self.buf.len() as u64;
                self.committed_frames = self.frames;
            }
            Err(e) => {
                // A full disk or a lost device: cut the file back to the last whole frame,
                // set the count to the frames on disk, and stop writing this file.
                counters.recorder_errors.fetch_add(1, Relaxed);
                tracing::error!(path = %self.path.display(), error = %e, frames = self.committed_frames, "recording stopped");
                let _ = f.set_len(self.committed_len);
                let _ = f.seek(SeekFrom::Start(self.count_at));
                let _ = f.write_all(
                    format!("{:<w$}", self.committed_frames, w = COUNT_WIDTH).as_bytes(),
                );
                let _ = f.sync_all();
                self.file = None;
                self.frames = self.committed_frames;
            }
        }
        self.buf.clear();
    }

    /// Flushes and closes the file; the frames in it.
    fn finish(mut self, counters: &Counters) -> usize {
        self.flush(counters);
        if let Some(f) = self.file.take() {
            let _ = f.sync_all();
        }
        tracing::info!(path = %self.path.display(), frames = self.frames, "recording finished");
        self.frames
    }
}

pub(crate) fn close_pair(a: Option<Recording>, b: Option<Recording>, counters: &Counters) {
    for r in [a, b].into_iter().flatten() {
        let _ = r.finish(counters);
    }
}

/// Opens a new file, never an existing one: not a file of an earlier run (no truncation), not
/// through a symbolic link planted there, not a FIFO or a device (`O_CREAT | O_EXCL`, and
/// `O_NOFOLLOW` where there is one).
fn create_new(path: &std::path::Path) -> std::io::Result<std::fs::File> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.custom_flags(libc::O_NOFOLLOW);
    }
    o.open(path)
}

/// A stream id as a readable file name: ASCII letters, digits, `.`, `_` and `-` stay, every
/// other byte is `_` (`127.0.0.1:40592` is `127.0.0.1_40592`, `cmu_01_01` stays), a leading
/// `.` too (no hidden files, no `..`), at most [`MAX_STEM`] bytes. Two ids that read alike
/// share a stem and get different take numbers ([`free_take`] counts past files on disk).
pub(crate) fn sanitize(s: &str) -> String {
    let mut out: String = s
        .bytes()
        .take(MAX_STEM)
        .map(|b| {
            if b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-') {
                b as char
            } else {
                '_'
            }
        })
        .collect();
    if out.starts_with('.') {
        out.replace_range(..1, "_");
    }
    if out.is_empty() {
        out.push_str("stream");
    }
    out
}

/// The longest stem of a recording's name (bytes), leaving room for the take number and the
/// suffix under a file system's 255.
const MAX_STEM: usize = 120;

/// The first take number from `from` on whose raw and limited files both do not exist yet.
fn free_take(dir: &std::path::Path, stem: &str, from: usize) -> usize {
    (from..)
        .find(|n| {
            ["raw", "limited"].iter().all(|s| {
                std::fs::symlink_metadata(dir.join(format!("{stem}-{n}.{s}.bvh"))).is_err()
            })
        })
        .expect("an unbounded range has a free number")
}

/// A started stream as the recorder holds it: its skeleton until its first frame opens the
/// files (a stream that never sends a frame leaves none), its recordings (raw, limited), and
/// the event count when it last had an event (which stream has been quiet longest).
struct Started {
    pending: Option<(Arc<Skeleton>, f64)>,
    raw: Option<Recording>,
    limited: Option<Recording>,
    at: u64,
}

impl Started {
    fn close(self, counters: &Counters) {
        close_pair(self.raw, self.limited, counters);
    }
}

/// Take numbers remembered per stream id, at most (past it they are found on disk again).
const MAX_REMEMBERED_TAKES: usize = 4096;

/// Records every stream started on `rx` into `dir`, with at most `max_open` streams' files
/// open: a stream that starts beyond that closes the recordings of the one quiet longest
/// (its end was lost, or it has gone silent), so open files stay bounded whatever the queue
/// dropped.
pub(crate) fn recorder(
    rx: crossbeam_channel::Receiver<OutEvent>,
    dir: PathBuf,
    counters: Arc<Counters>,
    max_open: usize,
) {
    let _ = std::fs::create_dir_all(&dir);
    let mut files: HashMap<Arc<str>, Started> = HashMap::new();
    let mut takes: HashMap<Arc<str>, usize> = HashMap::new();
    let mut clock = 0u64;
    for ev in rx.iter() {
        clock += 1;
        let raw = matches!(ev, OutEvent::Raw { .. });
        match ev {
            OutEvent::StreamStart {
                stream,
                skeleton,
                frame_time,
                ..
            } => {
                if let Some(old) = files.remove(&stream) {
                    old.close(&counters);
                }
                if files.len() >= max_open.max(1) {
                    let quiet = files
                        .iter()
                        .min_by_key(|(_, p)| p.at)
                        .map(|(k, _)| k.clone());
                    if let Some((k, old)) = quiet.and_then(|k| files.remove_entry(&k)) {
                        counters.recordings_closed_early.fetch_add(1, Relaxed);
                        tracing::warn!(stream = %k, open = max_open, "too many recordings open: closing the one quiet longest");
                        old.close(&counters);
                    }
                }
                files.insert(
                    stream,
                    Started {
                        pending: Some((skeleton, frame_time)),
                        raw: None,
                        limited: None,
                        at: clock,
                    },
                );
            }
            OutEvent::Raw { stream, values, .. } | OutEvent::Limited { stream, values, .. } => {
                if let Some(s) = files.get_mut(&stream) {
                    s.at = clock;
                    open_files(s, &stream, &dir, &mut takes, &counters);
                    let r = if raw { &mut s.raw } else { &mut s.limited };
                    if let Some(r) = r.as_mut() {
                        r.push(&values, &counters);
                    }
                }
            }
            OutEvent::StreamEnd { stream, .. } => {
                if let Some(old) = files.remove(&stream) {
                    old.close(&counters);
                }
            }
            _ => {}
        }
    }
    for (_, s) in files {
        s.close(&counters);
    }
}

/// At a started stream's first frame: its take's raw and limited files.
fn open_files(
    s: &mut Started,
    stream: &Arc<str>,
    dir: &std::path::Path,
    takes: &mut HashMap<Arc<str>, usize>,
    counters: &Counters,
) {
    let Some((skeleton, frame_time)) = s.pending.take() else {
        return;
    };
    let stem = sanitize(stream);
    if takes.len() >= MAX_REMEMBERED_TAKES && !takes.contains_key(stream) {
        takes.clear();
    }
    let n = takes.entry(stream.clone()).or_insert(0);
    // Never a take that is already on disk (a restart counts from 1 again).
    *n = free_take(dir, &stem, *n + 1);
    let base = format!("{stem}-{n}");
    let open = |suffix: &str| match Recording::create(
        dir.join(format!("{base}.{suffix}.bvh")),
        &skeleton,
        frame_time,
    ) {
        Ok(r) => Some(r),
        Err(e) => {
            counters.recorder_errors.fetch_add(1, Relaxed);
            tracing::error!(dir = %dir.display(), error = %e, "cannot create a recording");
            None
        }
    };
    s.raw = open("raw");
    s.limited = open("limited");
}

#[cfg(test)]
mod recording_tests {
    use super::*;

    #[test]
    fn a_full_disk_leaves_a_valid_file_of_the_frames_written() {
        let dir = tempfile::tempdir().unwrap();
        let m = crate::testing::cmu_take();
        let path = dir.path().join("full.bvh");
        let mut r = Recording::create(path.clone(), &m.skeleton, m.frame_time).unwrap();
        r.disk_limit = Some(200_000);
        let counters = Counters::default();
        for f in 0..m.frames() {
            r.push(m.frame(f), &counters);
        }
        for f in 0..50 {
            r.push(m.frame(f), &counters);
        }
        let said = r.finish(&counters);
        assert_eq!(counters.recorder_errors.load(Relaxed), 1);
        let back = crate::bvh::read_file(&path).unwrap();
        assert_eq!(said, back.frames(), "the count logged is the file's");
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        assert!(
            back.frames() > 100 && back.frames() < m.frames(),
            "{}",
            back.frames()
        );
        assert!(std::fs::metadata(&path).unwrap().len() <= 200_000);
        for f in 0..back.frames() {
            for (a, b) in back.frame(f).iter().zip(m.frame(f)) {
                assert!((a - b).abs() < 1e-6);
            }
        }
    }

    /// Recordings never collide or destroy: ids that looked alike get their own files, a take
    /// on disk from an earlier run is not truncated, and a symlink or FIFO planted under the
    /// next name is neither followed nor opened.
    #[test]
    fn recordings_never_collide_truncate_or_follow_links() {
        let dir = tempfile::tempdir().unwrap();
        let m = crate::testing::cmu_take();
        let sk = Arc::new(m.skeleton.clone());
        // Names read as the ids do (they were `cam_2E1`, `127_2E0_2E0_2E1_3A46994`).
        assert_eq!(sanitize("cam.1"), "cam.1");
        assert_eq!(sanitize("cmu_01_01"), "cmu_01_01");
        assert_eq!(sanitize("127.0.0.1:46994"), "127.0.0.1_46994");
        assert_eq!(sanitize("../etc/x"), "_._etc_x");
        assert_eq!(sanitize(""), "stream");
        assert_eq!(sanitize(&"é".repeat(200)).len(), MAX_STEM);
        // Two ids that read alike ("cam:1", "cam/1") share the stem `cam_1`: an earlier
        // run's take 1, a planted link at take 2 and a FIFO at take 3.
        let stem = sanitize("cam:1");
        assert_eq!(stem, sanitize("cam/1"));
        let earlier = dir.path().join(format!("{stem}-1.raw.bvh"));
        std::fs::write(&earlier, "keep me").unwrap();
        let victim = dir.path().join("victim.txt");
        std::fs::write(&victim, "untouched").unwrap();
        std::os::unix::fs::symlink(&victim, dir.path().join(format!("{stem}-2.limited.bvh")))
            .unwrap();
        let fifo = dir.path().join(format!("{stem}-3.raw.bvh"));
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo takes a valid C string and a mode.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        let (tx, rx) = crossbeam_channel::unbounded();
        let counters = Arc::new(Counters::default());
        let d = dir.path().to_path_buf();
        let c2 = counters.clone();
        let t = std::thread::spawn(move || recorder(rx, d, c2, 64));
        for id in ["cam:1", "cam/1"] {
            let stream: Arc<str> = Arc::from(id);
            tx.send(OutEvent::StreamStart {
                stream: stream.clone(),
                skeleton: sk.clone(),
                frame_time: m.frame_time,
                parts: Arc::from(vec![]),
            })
            .unwrap();
            for f in 0..10 {
                tx.send(OutEvent::Raw {
                    stream: stream.clone(),
                    frame: f,
                    values: Arc::from(m.frame(f)),
                })
                .unwrap();
            }
            tx.send(OutEvent::StreamEnd {
                stream,
                reason: "test",
            })
            .unwrap();
        }
        drop(tx);
        t.join().unwrap();
        assert_eq!(std::fs::read_to_string(&earlier).unwrap(), "keep me");
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "untouched");
        let a = crate::bvh::read_file(dir.path().join(format!("{stem}-4.raw.bvh"))).unwrap();
        let b = crate::bvh::read_file(dir.path().join(format!("{stem}-5.raw.bvh"))).unwrap();
        assert_eq!((a.frames(), b.frames()), (10, 10));
        assert_eq!(counters.recorder_errors.load(Relaxed), 0);
    }

    /// Streams whose end never reaches the recorder do not keep their files open for good:
    /// past the bound, the one quiet longest is closed (a valid file of its frames).
    #[test]
    fn open_recordings_are_bounded_when_ends_are_lost() {
        let dir = tempfile::tempdir().unwrap();
        let m = crate::testing::cmu_take();
        let sk = Arc::new(m.skeleton.clone());
        let (tx, rx) = crossbeam_channel::unbounded();
        let counters = Arc::new(Counters::default());
        let (d, c2) = (dir.path().to_path_buf(), counters.clone());
        let t = std::thread::spawn(move || recorder(rx, d, c2, 2));
        let raw = |id: &str, f: usize| OutEvent::Raw {
            stream: Arc::from(id),
            frame: f,
            values: Arc::from(m.frame(f)),
        };
        for id in ["a", "b", "c", "d"] {
            tx.send(OutEvent::StreamStart {
                stream: Arc::from(id),
                skeleton: sk.clone(),
                frame_time: m.frame_time,
                parts: Arc::from(vec![]),
            })
            .unwrap();
            for f in 0..5 {
                tx.send(raw(id, f)).unwrap();
                // "b" keeps sending while the others start: it is never the quiet one.
                tx.send(raw("b", f)).unwrap();
            }
        }
        // Open files while the recorder runs: at most two streams' (raw and limited each).
        let open = || {
            std::fs::read_dir("/proc/self/fd")
                .unwrap()
                .filter_map(|e| std::fs::read_link(e.unwrap().path()).ok())
                .filter(|p| p.starts_with(dir.path()))
                .count()
        };
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while counters.recordings_closed_early.load(Relaxed) < 2 {
            assert!(std::time::Instant::now() < deadline, "nothing was closed");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(open() <= 4, "{} recordings open", open());
        // A stream that never sends a frame (a skeleton message alone) leaves no files.
        tx.send(OutEvent::StreamStart {
            stream: Arc::from("e"),
            skeleton: sk.clone(),
            frame_time: m.frame_time,
            parts: Arc::from(vec![]),
        })
        .unwrap();
        tx.send(end_of("e")).unwrap();
        drop(tx);
        t.join().unwrap();
        for (id, frames) in [("a", 5), ("b", 20), ("c", 5), ("d", 5)] {
            let r = crate::bvh::read_file(dir.path().join(format!("{id}-1.raw.bvh"))).unwrap();
            assert_eq!(r.frames(), frames, "{id}");
            assert!(r.warnings.is_empty(), "{id}: {:?}", r.warnings);
        }
        assert!(!dir.path().join("e-1.raw.bvh").exists());
        assert_eq!(counters.recordings_closed_early.load(Relaxed), 3);
    }

    fn end_of(id: &str) -> OutEvent {
        OutEvent::StreamEnd {
            stream: Arc::from(id),
            reason: "test",
        }
    }

    #[test]
    fn an_unfinished_recording_is_still_valid() {
        // As after a kill: frames flushed so far are on disk and the count matches them.
        let dir = tempfile::tempdir().unwrap();
        let m = crate::testing::cmu_take();
        let path = dir.path().join("killed.bvh");
        let mut r = Recording::create(path.clone(), &m.skeleton, m.frame_time).unwrap();
        let counters = Counters::default();
        for f in 0..300 {
            r.push(m.frame(f), &counters);
        }
        std::mem::forget(r);
        let back = crate::bvh::read_file(&path).unwrap();
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        assert!(back.frames() > 0 && back.frames() <= 300);
    }
}
