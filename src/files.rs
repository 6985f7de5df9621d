//! The files the commands name: one bounded reader and one writer.
//!
//! Owns: how an input is read (a regular file only — a FIFO would wait for a writer forever,
//! a device like `/dev/zero` never ends — of at most [`MAX_INPUT_BYTES`]) and how an output is
//! written: a regular file (or a new one) through `NAME.tmp` renamed into place, so a reader
//! never sees half a file; a character device (`/dev/null`, a terminal) or a FIFO written in
//! place, never replaced (a FIFO's write waits for its reader, as a shell redirection does);
//! a directory, block device or socket refused.
//!
//! Invariants: no output path is ever replaced by anything but a regular file's new version;
//! errors carry the path. Uses nothing else of koma.

use std::fs::{File, Metadata, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};

/// The largest input read (2 GiB): a BVH takes about twice its size in memory once parsed,
/// and a 2 GiB file is hours of a full-body capture at 120 fps.
pub const MAX_INPUT_BYTES: u64 = 2 << 30;

/// What kind of file `meta` describes, for messages.
pub fn kind(meta: &Metadata) -> &'static str {
    let t = meta.file_type();
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a directory"
    } else if t.is_file() {
        "a regular file"
    } else {
        "not a regular file"
    }
}

fn invalid(message: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, message)
}

/// Reads a whole regular file of at most `max` bytes. A FIFO or device is refused without
/// waiting on it (opened non-blocking, then asked what it is).
pub fn read_bounded(path: &Path, max: u64) -> io::Result<Vec<u8>> {
    let mut opts = OpenOptions::new();
    opts.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.custom_flags(libc::O_NONBLOCK);
    }
    let f = opts.open(path)?;
    let meta = f.metadata()?;
    if !meta.is_file() {
        return Err(invalid(format!(
            "not a regular file ({}): koma reads files, not pipes or devices",
            kind(&meta)
        )));
    }
    let too_big = |len: u64| {
        invalid(format!(
            "{len} bytes, more than the {} GiB a file may be",
            max >> 30
        ))
    };
    if meta.len() > max {
        return Err(too_big(meta.len()));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // A file still growing stops at the cap all the same.
    f.take(max + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

/// Whether an existing output is written in place (`true`: a character device or a FIFO),
/// replaced through a renamed temporary (`false`: a regular file), or refused.
pub fn in_place(meta: &Metadata) -> io::Result<bool> {
    let t = meta.file_type();
    if t.is_file() {
        return Ok(false);
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_char_device() || t.is_fifo() {
            return Ok(true);
        }
    }
    Err(invalid(format!(
        "is {}: an output must be a file, a character device or a FIFO",
        kind(meta)
    )))
}

/// Whether `path` is (or links to) a character device, such as `/dev/null`.
pub fn is_char_device(path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        std::fs::metadata(path).is_ok_and(|m| m.file_type().is_char_device())
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        false
    }
}

/// Writes `path` with `body`: in place for a device or FIFO, else through `path.tmp`
/// renamed over it (synced first when `sync`, so a crash leaves the old file or the new).
pub fn write_with(
    path: &Path,
    sync: bool,
    body: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    // The target as it is now (through a symlink: `-o out` linked to /dev/null is /dev/null).
    let existing = match std::fs::metadata(path) {
        Ok(m) => Some(m),
        Err(e) if e.kind() == io::ErrorKind::NotFound => None,
        Err(e) => return Err(e),
    };
    if let Some(m) = &existing {
        if in_place(m)? {
            let f = OpenOptions::new().write(true).open(path)?;
            let mut w = io::BufWriter::new(f);
            body(&mut w)?;
            return w.flush();
        }
    }
    let tmp = tmp_path(path);
    // A stale temporary (or a link planted in its place) is removed, not followed.
    match std::fs::remove_file(&tmp) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => return Err(e),
        _ => {}
    }
    let result = (|| {
        let f = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        let mut w = io::BufWriter::new(f);
        body(&mut w)?;
        let f: File = w.into_inner().map_err(|e| e.into_error())?;
        if sync {
            f.sync_all()?;
        }
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// [`write_with`] of a whole buffer, not synced.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_with(path, false, |w| w.write_all(bytes))
}

/// `path` with `.tmp` appended: the temporary [`write_with`] renames into place.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    PathBuf::from(tmp)
}

/// Where `path` is or would be: canonical if it exists, else its parent's canonical path and
/// its file name (`None` when neither can be told, e.g. the parent does not exist either).
pub fn resolved(path: &Path) -> Option<PathBuf> {
    if let Ok(p) = std::fs::canonicalize(path) {
        return Some(p);
    }
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    Some(std::fs::canonicalize(parent).ok()?.join(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_regular_file_is_replaced_whole_and_no_temporary_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.txt");
        std::fs::write(&p, "old and longer").unwrap();
        write(&p, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert!(!tmp_path(&p).exists());
        // A failing body leaves the old file and no temporary.
        let e = write_with(&p, true, |_| Err(io::Error::other("no"))).unwrap_err();
        assert_eq!(e.to_string(), "no");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert!(!tmp_path(&p).exists());
    }

    #[test]
    fn a_missing_file_resolves_by_its_parent() {
        let dir = tempfile::tempdir().unwrap();
        let a = resolved(&dir.path().join("x")).unwrap();
        let b = resolved(&dir.path().join(".").join("x")).unwrap();
        assert_eq!(a, b);
        assert!(resolved(&dir.path().join("no/such/x")).is_none());
    }
}
