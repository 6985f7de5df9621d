//! The previs page's server: HTTP for the page and its script (both embedded in the binary)
//! and a WebSocket per open page, on axum.
//!
//! Owns: the [`Hub`] the web output publishes to, and one task per page. Each page has its
//! own bounded queue of messages; the hub offers every message to each page without waiting
//! (a full queue drops the message and counts it in `web_dropped`), so a slow or stalled
//! page never slows the web output, and the web output never slows the inputs (it is one
//! more bounded subscriber of the [bus](crate::daemon::bus)). Read-only: what a page sends
//! is read only to see it close, and a message over [`MAX_INBOUND_BYTES`] closes it.
//!
//! The server is hyper's HTTP/1 connection loop, held to [`WebLimits`]: a cap on connections
//! (lowered to leave the recordings their descriptors) and on open pages, a header read
//! timeout, an idle timeout on every connection (open pages are pinged, so a page that
//! listens stays), and only requests whose `Host` is the page's own
//! ([`guard::Allowed`](crate::daemon::previs::guard::Allowed), against DNS rebinding).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::daemon::metrics::Counters;
use crate::daemon::previs::guard::{Allowed, Idle, Slot};
use crate::protocol::previs::{INDEX_HTML, VIEWER_JS};

/// Messages a page may have waiting (about half a second of ticks at 60 a second for a
/// couple of streams): past that it is not keeping up, and drops.
pub const PAGE_QUEUE: usize = 64;

/// The socket's send buffer, bytes (the kernel doubles it): small, so a stalled page is seen
/// (and dropped for) after a fraction of a second of messages rather than megabytes of
/// stale frames; still ~1.6 MB/s at 20 ms round trip, 25 times what a page is sent.
pub const SEND_BUFFER_BYTES: usize = 16 << 10;

/// Where the web output's messages go: every open page, and what a page opened later needs
/// first (the streams now playing).
#[derive(Default)]
pub struct Hub {
    inner: Mutex<HubInner>,
    /// Whether any page is open: the web output's gate on the bus (raw frames and analysis
    /// are sent to it only then).
    open: Arc<AtomicBool>,
}

#[derive(Default)]
struct HubInner {
    /// Each playing stream's `stream` message, by stream number.
    streams: BTreeMap<u32, Utf8Bytes>,
    pages: Vec<mpsc::Sender<Utf8Bytes>>,
}

impl Hub {
    /// A stream started: its description goes to every page, and to pages opened later.
    pub fn stream_started(&self, id: u32, msg: String, counters: &Counters) {
        let msg = Utf8Bytes::from(msg);
        let mut h = self.inner.lock().expect("hub lock");
        h.streams.insert(id, msg.clone());
        offer(&mut h.pages, msg, counters);
    }

    /// A stream ended: pages opened later will not hear of it.
    pub fn stream_ended(&self, id: u32, msg: String, counters: &Counters) {
        let mut h = self.inner.lock().expect("hub lock");
        h.streams.remove(&id);
        offer(&mut h.pages, Utf8Bytes::from(msg), counters);
    }

    /// Offers `msg` to every page (a full queue drops it and counts it).
    pub fn publish(&self, msg: String, counters: &Counters) {
        let mut h = self.inner.lock().expect("hub lock");
        if !h.pages.is_empty() {
            offer(&mut h.pages, Utf8Bytes::from(msg), counters);
        }
    }

    /// Whether any page is open (the web output skips building messages otherwise).
    pub fn has_pages(&self) -> bool {
        let open = !self.inner.lock().expect("hub lock").pages.is_empty();
        self.open.store(open, Relaxed);
        open
    }

    /// Set while a page is open (as of the web output's last tick, or a page opening).
    pub fn gate(&self) -> Arc<AtomicBool> {
        self.open.clone()
    }

    /// A new page: its queue, with the playing streams' descriptions already in it.
    fn open(&self) -> mpsc::Receiver<Utf8Bytes> {
        let (tx, rx) = mpsc::channel(PAGE_QUEUE);
        let mut h = self.inner.lock().expect("hub lock");
        for m in h.streams.values() {
            // The queue is new: it has room unless more streams play than it holds.
            let _ = tx.try_send(m.clone());
        }
        h.pages.push(tx);
        self.open.store(true, Relaxed);
        rx
    }
}

fn offer(pages: &mut Vec<mpsc::Sender<Utf8Bytes>>, msg: Utf8Bytes, counters: &Counters) {
    pages.retain(|p| match p.try_send(msg.clone()) {
        Ok(()) => true,
        Err(mpsc::error::TrySendError::Full(_)) => {
            counters.web_dropped.fetch_add(1, Relaxed);
            true
        }
        Err(mpsc::error::TrySendError::Closed(_)) => false,
    });
}

/// The most bytes a page's WebSocket message (or frame) may have: the page is read-only and
/// sends nothing but control frames; more closes it (a never-finished fragmented upload was
/// held in memory whole: 24 pages of 59 MiB took koma from 7 MB to 1.7 GB).
pub const MAX_INBOUND_BYTES: usize = 4096;

/// The most bytes of a request's head hyper buffers (its minimum; a browser's is ~1 KB).
const MAX_REQUEST_BYTES: usize = 8192;

/// What the page's server is held to (`[web]`).
#[derive(Debug, Clone)]
pub struct WebLimits {
    /// Pages (WebSockets) open at once; more are answered 503.
    pub max_pages: usize,
    /// Connections open at once (pages included; already lowered for the descriptors the
    /// recordings need, see [`guard::connection_budget`](crate::daemon::previs::guard::connection_budget)).
    /// More are closed as they are accepted.
    pub max_connections: usize,
    /// A request's head must arrive whole within this.
    pub header_timeout: Duration,
    /// A connection where nothing moves either way for this long is closed (an open page is
    /// pinged every third of it).
    pub idle_timeout: Duration,
    /// Names besides loopback and the bound address a request's `Host` may give.
    pub allowed_hosts: Vec<String>,
}

#[derive(Clone)]
struct App {
    hub: Arc<Hub>,
    counters: Arc<Counters>,
    shutdown: CancellationToken,
    allowed: Arc<Allowed>,
    /// Pages open, of at most `max_pages`.
    pages: Arc<AtomicUsize>,
    max_pages: usize,
    ping_every: Duration,
    /// Which refusals have been logged (each kind once): host or origin, too many pages,
    /// a page that sent too much.
    logged: Arc<[AtomicBool; 3]>,
}

impl App {
    fn log_once(&self, which: usize, f: impl FnOnce()) {
        if !self.logged[which].swap(true, Relaxed) {
            f();
        }
    }

    /// `Err` (a 403, counted in `web_refused`) unless the request names the page's own host
    /// and, if it has one, the origin of that host.
    fn admit(&self, headers: &HeaderMap) -> Result<(), Response> {
        let host = headers.get(header::HOST).map(|h| h.as_bytes());
        let origin = headers.get(header::ORIGIN).map(|h| h.as_bytes());
        self.allowed.check(host, origin).map_err(|why| {
            self.counters.web_refused.fetch_add(1, Relaxed);
            self.log_once(0, || {
                tracing::warn!(
                    host = %String::from_utf8_lossy(host.unwrap_or_default()),
                    origin = %String::from_utf8_lossy(origin.unwrap_or_default()),
                    "previs page: request refused: {} (logged once; counted in web_refused)",
                    why.text()
                )
            });
            (StatusCode::FORBIDDEN, why.text()).into_response()
        })
    }
}

/// The page's address for a browser (an unspecified bind is reached on loopback).
pub fn url(addr: std::net::SocketAddr) -> String {
    let mut a = addr;
    if a.ip().is_unspecified() {
        a.set_ip(match a {
            std::net::SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
            std::net::SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
        });
    }
    format!("http://{a}/")
}

/// Binds the page's TCP listener (non-blocking, address reuse, a small send buffer that
/// accepted sockets inherit).
pub fn bind_tcp(addr: std::net::SocketAddr) -> Result<std::net::TcpListener> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(addr), Type::STREAM, Some(Protocol::TCP))?;
    s.set_reuse_address(true)?;
    let _ = s.set_send_buffer_size(SEND_BUFFER_BYTES);
    s.bind(&addr.into())
        .with_context(|| format!("binding {addr} (TCP)"))?;
    s.listen(64)?;
    s.set_nonblocking(true)?;
    Ok(s.into())
}

/// Serves the page until `shutdown` is cancelled (open pages are closed then).
pub async fn serve(
    listener: std::net::TcpListener,
    hub: Arc<Hub>,
    counters: Arc<Counters>,
    shutdown: CancellationToken,
    limits: WebLimits,
) {
    let listener = match listener
        .set_nonblocking(true)
        .and_then(|()| tokio::net::TcpListener::from_std(listener))
    {
        Ok(l) => l,
        Err(e) => {
            tracing::error!(error = %e, "cannot serve the previs page");
            counters.output_errors.fetch_add(1, Relaxed);
            return;
        }
    };
    let local = match listener.local_addr() {
        Ok(a) => a,
        Err(e) => {
            tracing::error!(error = %e, "cannot serve the previs page");
            counters.output_errors.fetch_add(1, Relaxed);
            return;
        }
    };
    let app = App {
        hub,
        counters: counters.clone(),
        shutdown: shutdown.clone(),
        allowed: Arc::new(Allowed::new(local, &limits.allowed_hosts)),
        pages: Arc::default(),
        max_pages: limits.max_pages,
        ping_every: limits.idle_timeout / 3,
        logged: Arc::default(),
    };
    let router = Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/viewer.js", get(viewer))
        .route("/ws", get(ws))
        .with_state(app);
    let open = Arc::new(AtomicUsize::new(0));
    let conns = TaskTracker::new();
    let (mut full_logged, mut accept_logged) = (false, false);
    loop {
        let (stream, peer) = tokio::select! {
            _ = shutdown.cancelled() => break,
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors (or a connection reset before it was taken): wait
                    // rather than spin; the connections' timeouts free descriptors.
                    if !accept_logged {
                        accept_logged = true;
                        tracing::warn!(error = %e, "previs page: cannot accept a connection (logged once)");
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let Some(slot) = Slot::take(&open, limits.max_connections) else {
            counters.web_refused.fetch_add(1, Relaxed);
            if !full_logged {
                full_logged = true;
                tracing::warn!(%peer, limit = limits.max_connections, "previs page: connection closed, web.max_connections are open (logged once; counted in web_refused)");
            }
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let io = hyper_util::rt::TokioIo::new(Idle::new(stream, limits.idle_timeout, slot));
        let svc = hyper_util::service::TowerToHyperService::new(router.clone());
        let (stop, counters, header_timeout) =
            (shutdown.clone(), counters.clone(), limits.header_timeout);
        conns.spawn(async move {
            let mut b = hyper::server::conn::http1::Builder::new();
            b.timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(header_timeout)
                .max_buf_size(MAX_REQUEST_BYTES);
            let conn = b.serve_connection(io, svc).with_upgrades();
            tokio::pin!(conn);
            let r = tokio::select! {
                r = conn.as_mut() => r,
                _ = stop.cancelled() => {
                    conn.as_mut().graceful_shutdown();
                    tokio::time::timeout(Duration::from_secs(1), conn).await.unwrap_or(Ok(()))
                }
            };
            if let Err(e) = r {
                if timed_out(&e) {
                    counters.web_closed.fetch_add(1, Relaxed);
                }
                tracing::trace!(%peer, error = %e, "previs connection ended");
            }
        });
    }
    conns.close();
    // Each connection ends within its graceful shutdown's second.
    let _ = tokio::time::timeout(Duration::from_secs(2), conns.wait()).await;
}

/// Whether a connection ended on a timeout: its head too slow, or nothing moving.
fn timed_out(e: &hyper::Error) -> bool {
    let mut src: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(e);
    while let Some(s) = src {
        if s.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::TimedOut)
        {
            return true;
        }
        src = s.source();
    }
    e.is_timeout()
}

async fn index(State(app): State<App>, headers: HeaderMap) -> Response {
    if let Err(r) = app.admit(&headers) {
        return r;
    }
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        INDEX_HTML,
    )
        .into_response()
}

async fn viewer(State(app): State<App>, headers: HeaderMap) -> Response {
    if let Err(r) = app.admit(&headers) {
        return r;
    }
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        VIEWER_JS,
    )
        .into_response()
}

async fn ws(
    up: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    headers: HeaderMap,
    State(app): State<App>,
) -> Response {
    // Another site's script in the operator's browser must not read the capture.
    if let Err(r) = app.admit(&headers) {
        return r;
    }
    let up = match up {
        Ok(up) => up,
        Err(r) => return r.into_response(),
    };
    let Some(slot) = Slot::take(&app.pages, app.max_pages) else {
        app.counters.web_refused.fetch_add(1, Relaxed);
        app.log_once(1, || {
            tracing::warn!(
                limit = app.max_pages,
                "previs page refused: web.max_pages are open (logged once; counted in web_refused)"
            )
        });
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            "too many previs pages are open ([web] max_pages)",
        )
            .into_response();
    };
    // The slot goes with the page (or is given back if the upgrade fails).
    up.max_message_size(MAX_INBOUND_BYTES)
        .max_frame_size(MAX_INBOUND_BYTES)
        .on_upgrade(move |socket| page(socket, app, slot))
}

/// One open page: its queue to its socket, until either closes or the daemon stops.
async fn page(mut socket: WebSocket, app: App, _slot: Slot) {
    let mut rx = app.hub.open();
    app.counters.web_pages.fetch_add(1, Relaxed);
    // Pinged so that a page with nothing to show is not taken for an idle connection.
    let mut ping =
        tokio::time::interval_at(tokio::time::Instant::now() + app.ping_every, app.ping_every);
    loop {
        let out = tokio::select! {
            m = rx.recv() => match m {
                Some(m) => Some(Message::Text(m)),
                None => break,
            },
            _ = ping.tick() => Some(Message::Ping(Default::default())),
            r = socket.recv() => match r {
                Some(Ok(Message::Close(_))) | None => break,
                Some(Err(e)) => {
                    // Too much sent (over MAX_INBOUND_BYTES), idle past the timeout, or a
                    // broken connection.
                    app.counters.web_closed.fetch_add(1, Relaxed);
                    app.log_once(2, || tracing::warn!(error = %e, "previs page closed (logged once; counted in web_closed): the page is read-only, it may send at most {MAX_INBOUND_BYTES} bytes a message"));
                    break;
                }
                // Read-only: what a page says is not acted on.
                Some(Ok(_)) => None,
            },
            _ = app.shutdown.cancelled() => {
                let _ = socket.send(Message::Close(None)).await;
                break;
            }
        };
        let Some(out) = out else { continue };
        let text = matches!(out, Message::Text(_));
        // A page that does not read blocks only this task; its queue fills and the hub drops
        // for it (and its connection's idle timeout ends it).
        let sent = tokio::select! {
            r = socket.send(out) => r.is_ok(),
            _ = app.shutdown.cancelled() => false,
        };
        if !sent {
            break;
        }
        if text {
            app.counters.web_sent.fetch_add(1, Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_name_a_reachable_address() {
        assert_eq!(
            url("0.0.0.0:39544".parse().unwrap()),
            "http://127.0.0.1:39544/"
        );
        assert_eq!(url("[::]:80".parse().unwrap()), "http://[::1]:80/");
        assert_eq!(
            url("192.168.1.5:39544".parse().unwrap()),
            "http://192.168.1.5:39544/"
        );
    }
}
