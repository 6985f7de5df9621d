//! The previs page's guards, sans-io where they can be: which requests the page answers
//! (`Host` and `Origin`, against DNS rebinding), how many connections it may hold (its own cap
//! and the descriptors kept for recordings), and the idle timer every connection runs on.
//!
//! Owns: [`Allowed`] (the hosts a request may name), [`connection_budget`], and [`Idle`], the
//! connection wrapper that fails a read or write once nothing has moved either way for the
//! idle timeout and gives its connection slot back when dropped (after a WebSocket upgrade
//! the wrapper lives on inside it, so a page keeps its slot while it is open).
//! Must not depend on the hub or the page's messages.

use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::time::{Instant, Sleep};

/// The hosts a request to the page may name in `Host` (and so in `Origin`): loopback names
/// and the bound address, each with the bound port, plus `[web] allowed_hosts`.
///
/// Why: a page of another site in the operator's browser can point its own name at
/// 127.0.0.1 (DNS rebinding); its requests then reach koma with `Host: evil.example:39544`
/// and a matching `Origin`, so "Origin matches Host" alone lets it read the capture. A
/// rebound name can only be a name: an IP literal in `Host` is the address the browser
/// really connected to, so when the page is bound to every address (`0.0.0.0`, `[::]`) any
/// IP literal with the port is accepted.
#[derive(Debug, Clone)]
pub struct Allowed {
    port: u16,
    bound: IpAddr,
    /// Extra names, lower case, each `host` (the bound port) or `host:port`.
    extra: Vec<String>,
}

/// Why a request was refused (the 403's body says it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// `Host` missing, not text, or not one the page answers to.
    Host,
    /// `Origin` present and not exactly `http://` + the `Host`.
    Origin,
}

impl Refusal {
    pub fn text(self) -> &'static str {
        match self {
            Refusal::Host => "the previs page answers only to localhost, 127.0.0.1, [::1] or its bound address, with its port ([web] allowed_hosts adds names)",
            Refusal::Origin => "the previs page's own origin only",
        }
    }
}

impl Allowed {
    /// For a page listening on `local` (its real address: a port-0 bind has its port by
    /// now), with `extra` names from the configuration.
    pub fn new(local: SocketAddr, extra: &[String]) -> Allowed {
        Allowed {
            port: local.port(),
            bound: local.ip(),
            extra: extra.iter().map(|h| h.to_ascii_lowercase()).collect(),
        }
    }

    /// Whether a request with these `Host` and `Origin` header values may be answered.
    pub fn check(&self, host: Option<&[u8]>, origin: Option<&[u8]>) -> Result<(), Refusal> {
        let host = host
            .and_then(|h| std::str::from_utf8(h).ok())
            .filter(|h| self.host_ok(h))
            .ok_or(Refusal::Host)?;
        match origin {
            None => Ok(()),
            Some(o) => {
                let o = std::str::from_utf8(o).map_err(|_| Refusal::Origin)?;
                match o.get(..7) {
                    Some(p)
                        if p.eq_ignore_ascii_case("http://")
                            && o[7..].eq_ignore_ascii_case(host) =>
                    {
                        Ok(())
                    }
                    _ => Err(Refusal::Origin),
                }
            }
        }
    }

    /// `host` is `name:port` (the port is always given: the page is never on 80).
    fn host_ok(&self, host: &str) -> bool {
        let Some((name, port)) = host.rsplit_once(':') else {
            return false;
        };
        if port.parse::<u16>().ok() != Some(self.port) || port.starts_with(['+', '0']) {
            return false;
        }
        let lower = host.to_ascii_lowercase();
        if self
            .extra
            .iter()
            .any(|e| *e == lower || (!e.contains(':') && *e == name.to_ascii_lowercase()))
        {
            return true;
        }
        if name.eq_ignore_ascii_case("localhost") {
            return true;
        }
        let literal = name
            .strip_prefix('[')
            .and_then(|n| n.strip_suffix(']'))
            .map_or_else(
                || name.parse::<std::net::Ipv4Addr>().ok().map(IpAddr::V4),
                |n| n.parse::<std::net::Ipv6Addr>().ok().map(IpAddr::V6),
            );
        match literal {
            Some(ip) => ip.is_loopback() || ip == self.bound || self.bound.is_unspecified(),
            None => false,
        }
    }
}

/// Descriptors kept free besides the recordings': the inputs' and outputs' sockets, the
/// control port, the configuration and parts files, the allocator's and tokio's own.
pub const DESCRIPTOR_SLACK: usize = 64;

/// The page's connection cap: `wanted` (`[web] max_connections`), lowered so that what the
/// daemon itself may need (`reserved` descriptors: recordings, sockets) stays free under the
/// process's descriptor limit `nofile`; at least 2 (a page and its script).
pub fn connection_budget(wanted: usize, nofile: u64, reserved: usize) -> usize {
    let room = (nofile as usize).saturating_sub(reserved + DESCRIPTOR_SLACK);
    wanted.min(room).max(2)
}

/// The process's soft descriptor limit (`RLIMIT_NOFILE`); 1024 when it cannot be read.
pub fn nofile_limit() -> u64 {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: a valid out-pointer to an rlimit.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } == 0 {
        #[allow(clippy::unnecessary_cast)] // rlim_t is not u64 everywhere
        {
            r.rlim_cur as u64
        }
    } else {
        1024
    }
}

/// A connection slot, given back when dropped.
pub struct Slot(Arc<AtomicUsize>);

impl Slot {
    /// One of `max` slots counted in `open`, if one is free.
    pub fn take(open: &Arc<AtomicUsize>, max: usize) -> Option<Slot> {
        open.fetch_update(Relaxed, Relaxed, |n| (n < max).then_some(n + 1))
            .ok()
            .map(|_| Slot(open.clone()))
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Relaxed);
    }
}

/// A connection that fails (`TimedOut`) a read or write waiting while nothing has moved
/// either way for `idle`, and holds its [`Slot`] until dropped.
pub struct Idle<T> {
    inner: T,
    idle: Duration,
    last: Instant,
    read_timer: Pin<Box<Sleep>>,
    write_timer: Pin<Box<Sleep>>,
    _slot: Slot,
}

impl<T> Idle<T> {
    pub fn new(inner: T, idle: Duration, slot: Slot) -> Idle<T> {
        let now = Instant::now();
        Idle {
            inner,
            idle,
            last: now,
            read_timer: Box::pin(tokio::time::sleep_until(now + idle)),
            write_timer: Box::pin(tokio::time::sleep_until(now + idle)),
            _slot: slot,
        }
    }
}

/// After a pending read or write: whether the idle time is up (then the call fails), with
/// `timer` set to wake the task when it would be.
fn expired(timer: &mut Pin<Box<Sleep>>, last: Instant, idle: Duration, cx: &mut Context) -> bool {
    let at = last + idle;
    if timer.deadline() != at {
        timer.as_mut().reset(at);
    }
    timer.as_mut().poll(cx).is_ready()
}

fn timed_out() -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, "previs connection idle")
}

impl<T: AsyncRead + Unpin> AsyncRead for Idle<T> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                this.last = Instant::now();
                Poll::Ready(r)
            }
            Poll::Pending if expired(&mut this.read_timer, this.last, this.idle, cx) => {
                Poll::Ready(Err(timed_out()))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Idle<T> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_write(cx, buf) {
            Poll::Ready(r) => {
                this.last = Instant::now();
                Poll::Ready(r)
            }
            Poll::Pending if expired(&mut this.write_timer, this.last, this.idle, cx) => {
                Poll::Ready(Err(timed_out()))
            }
            Poll::Pending => Poll::Pending,
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        match Pin::new(&mut this.inner).poll_flush(cx) {
            Poll::Pending if expired(&mut this.write_timer, this.last, this.idle, cx) => {
                Poll::Ready(Err(timed_out()))
            }
            r => r,
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn allowed(bind: &str, extra: &[&str]) -> Allowed {
        let extra: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        Allowed::new(bind.parse().unwrap(), &extra)
    }

    /// Item 3 of issue 33: a rebound name is refused even with its own matching origin;
    /// loopback names and the bound address with the port are answered.
    #[test]
    fn only_loopback_names_and_the_bound_address_are_answered() {
        let a = allowed("127.0.0.1:39544", &[]);
        let ok = |h: &str, o: Option<&str>| a.check(Some(h.as_bytes()), o.map(str::as_bytes));
        for h in [
            "127.0.0.1:39544",
            "localhost:39544",
            "LocalHost:39544",
            "[::1]:39544",
        ] {
            assert_eq!(ok(h, None), Ok(()), "{h}");
            assert_eq!(ok(h, Some(&format!("http://{h}"))), Ok(()), "{h}");
        }
        assert_eq!(
            ok("evil.example:39544", Some("http://evil.example:39544")),
            Err(Refusal::Host)
        );
        for h in [
            "evil.example:39544",
            "127.0.0.1:8080",
            "127.0.0.1",
            "localhost",
            "192.168.1.5:39544",
            "127.0.0.1:039544",
            "localhost.:39544",
            "",
        ] {
            assert_eq!(ok(h, None), Err(Refusal::Host), "{h:?}");
        }
        assert_eq!(a.check(None, None), Err(Refusal::Host));
        assert_eq!(a.check(Some(b"\xff:39544"), None), Err(Refusal::Host));
        for o in [
            "http://evil.example:39544",
            "https://127.0.0.1:39544",
            "http://localhost:39544",
            "null",
            "http://127.0.0.1:39544/",
            "",
        ] {
            assert_eq!(
                ok("127.0.0.1:39544", Some(o)),
                Err(Refusal::Origin),
                "{o:?}"
            );
        }
    }

    #[test]
    fn a_page_bound_elsewhere_answers_its_address_and_the_names_allowed() {
        let a = allowed("192.168.1.5:39544", &["Stage-PC.local", "cam:8080"]);
        let ok = |h: &str| a.check(Some(h.as_bytes()), None).is_ok();
        assert!(ok("192.168.1.5:39544"));
        assert!(ok("stage-pc.local:39544"));
        assert!(!ok("stage-pc.local:8080"));
        assert!(!ok("cam:39544"));
        assert!(!ok("192.168.1.6:39544"));
        // Bound to every address: any IP literal (it cannot be a rebound name), no names.
        let a = allowed("0.0.0.0:39544", &[]);
        assert!(a.check(Some(b"10.0.0.7:39544"), None).is_ok());
        assert!(a.check(Some(b"[fe80::1]:39544"), None).is_ok());
        assert_eq!(
            a.check(Some(b"evil.example:39544"), None),
            Err(Refusal::Host)
        );
    }

    /// The fuzz target's property (fuzz/fuzz_targets/web_request.rs) on every test run, and
    /// its seeds: never a panic; what passes names the port, and its origin is its host's.
    #[test]
    fn the_guard_takes_any_bytes_and_lets_through_only_its_own() {
        use proptest::prelude::*;
        let check = |data: &[u8]| {
            let a = allowed("0.0.0.0:39544", &["stage-pc.local"]);
            let (host, origin) = match data.iter().position(|&b| b == 0) {
                Some(i) => (&data[..i], Some(&data[i + 1..])),
                None => (data, None),
            };
            let ok = a.check(Some(host), origin).is_ok();
            if ok {
                let h = std::str::from_utf8(host).unwrap();
                assert!(h.ends_with(":39544"), "{h:?}");
                if let Some(o) = origin {
                    assert!(std::str::from_utf8(o).unwrap()[7..].eq_ignore_ascii_case(h));
                }
            }
            ok
        };
        let seeds = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/web_request");
        let mut n = 0;
        for e in std::fs::read_dir(&seeds).unwrap() {
            let p = e.unwrap().path();
            let ok = check(&std::fs::read(&p).unwrap());
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            match name.as_str() {
                "own" | "own-origin" | "localhost-case" => assert!(ok, "{name}"),
                "rebound" | "null-origin" | "https-origin" | "plus-port" | "not-utf8" => {
                    assert!(!ok, "{name}")
                }
                _ => {}
            }
            n += 1;
        }
        assert!(n >= 8, "seeds in {}", seeds.display());
        proptest!(|(host in "[a-zA-Z0-9.:\\[\\]-]{0,40}", origin in proptest::option::of("(https?://)?[a-zA-Z0-9.:\\[\\]-]{0,40}"))| {
            let mut d = host.into_bytes();
            if let Some(o) = origin {
                d.push(0);
                d.extend_from_slice(o.as_bytes());
            }
            check(&d);
        });
        proptest!(|(d in proptest::collection::vec(any::<u8>(), 0..64))| {
            check(&d);
        });
    }

    #[test]
    fn connections_leave_the_recordings_their_descriptors() {
        assert_eq!(connection_budget(32, 65536, 1000), 32);
        // 2048 descriptors, 1536 kept for recordings: 448 for the page at most.
        assert_eq!(
            connection_budget(4096, 2048, 1536),
            2048 - 1536 - DESCRIPTOR_SLACK
        );
        assert_eq!(connection_budget(32, 256, 1000), 2);
        let open = Arc::new(AtomicUsize::new(0));
        let a = Slot::take(&open, 2).unwrap();
        let b = Slot::take(&open, 2).unwrap();
        assert!(Slot::take(&open, 2).is_none());
        drop(a);
        let _c = Slot::take(&open, 2).unwrap();
        drop(b);
        assert_eq!(open.load(Relaxed), 1);
    }

    /// An idle connection fails its waiting read once the timeout passes; traffic keeps it.
    #[tokio::test]
    async fn a_connection_with_nothing_moving_times_out() {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let open = Arc::new(AtomicUsize::new(0));
        let (a, mut b) = tokio::io::duplex(64);
        let idle = Duration::from_millis(400);
        let mut a = Idle::new(a, idle, Slot::take(&open, 1).unwrap());
        let mut buf = [0u8; 8];
        b.write_all(b"hi").await.unwrap();
        assert_eq!(a.read(&mut buf).await.unwrap(), 2);
        // Traffic within the timeout: still open.
        tokio::time::sleep(idle / 2).await;
        b.write_all(b"again").await.unwrap();
        assert_eq!(a.read(&mut buf).await.unwrap(), 5);
        let t = Instant::now();
        let e = a.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        assert!(
            t.elapsed() >= idle - Duration::from_millis(5),
            "{:?}",
            t.elapsed()
        );
        assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
        assert_eq!(open.load(Relaxed), 1);
        drop(a);
        assert_eq!(open.load(Relaxed), 0);
    }
}
