//! The previs page's server: HTTP for the page and its script (both embedded in the binary)
//! and a WebSocket per open page, on axum.
//!
//! Owns: the [`Hub`] the web output publishes to, and one task per page. Each page has its
//! own bounded queue of messages; the hub offers every message to each page without waiting
//! (a full queue drops the message and counts it in `web_dropped`), so a slow or stalled
//! page never slows the web output, and the web output never slows the inputs (it is one
//! more bounded subscriber of the [bus](crate::daemon::bus)). Read-only: what a page sends
//! is read only to see it close.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::daemon::metrics::Counters;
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

#[derive(Clone)]
struct App {
    hub: Arc<Hub>,
    counters: Arc<Counters>,
    shutdown: CancellationToken,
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
) {
    let app = App {
        hub,
        counters: counters.clone(),
        shutdown: shutdown.clone(),
    };
    let router = Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/viewer.js", get(viewer))
        .route("/ws", get(ws))
        .with_state(app);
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
    let done = shutdown.clone();
    if let Err(e) = axum::serve(listener, router)
        .with_graceful_shutdown(async move { done.cancelled().await })
        .await
    {
        tracing::error!(error = %e, "the previs page's server stopped");
        counters.output_errors.fetch_add(1, Relaxed);
    }
}

async fn index() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        INDEX_HTML,
    )
}

async fn viewer() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        VIEWER_JS,
    )
}

async fn ws(
    up: WebSocketUpgrade,
    headers: axum::http::HeaderMap,
    State(app): State<App>,
) -> axum::response::Response {
    if !same_origin(&headers) {
        // Another site's script in the operator's browser must not read the capture.
        app.counters.web_refused.fetch_add(1, Relaxed);
        return (
            axum::http::StatusCode::FORBIDDEN,
            "the previs page's own origin only",
        )
            .into_response();
    }
    up.on_upgrade(move |socket| page(socket, app))
}

/// Whether a WebSocket request comes from the page koma served (its `Origin` names the
/// `Host` it asked), or from no browser page at all (no `Origin`).
pub fn same_origin(headers: &axum::http::HeaderMap) -> bool {
    let Some(origin) = headers.get(header::ORIGIN) else {
        return true;
    };
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
    let origin = origin.to_str().ok().and_then(|o| {
        o.strip_prefix("http://")
            .or_else(|| o.strip_prefix("https://"))
    });
    matches!((origin, host), (Some(o), Some(h)) if o.eq_ignore_ascii_case(h))
}

/// One open page: its queue to its socket, until either closes or the daemon stops.
async fn page(mut socket: WebSocket, app: App) {
    let mut rx = app.hub.open();
    app.counters.web_pages.fetch_add(1, Relaxed);
    loop {
        tokio::select! {
            m = rx.recv() => match m {
                Some(m) => {
                    // A page that does not read blocks only this task; its queue fills and
                    // the hub drops for it.
                    let sent = tokio::select! {
                        r = socket.send(Message::Text(m)) => r.is_ok(),
                        _ = app.shutdown.cancelled() => false,
                    };
                    if !sent {
                        break;
                    }
                    app.counters.web_sent.fetch_add(1, Relaxed);
                }
                None => break,
            },
            r = socket.recv() => match r {
                // Read-only: what a page says is not acted on.
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                Some(Ok(_)) => {}
            },
            _ = app.shutdown.cancelled() => {
                let _ = socket.send(Message::Close(None)).await;
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderMap;

    fn headers(pairs: &[(header::HeaderName, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(k.clone(), v.parse().unwrap());
        }
        h
    }

    #[test]
    fn only_the_pages_own_origin_may_open_a_websocket() {
        let host = (header::HOST, "127.0.0.1:39544");
        assert!(
            same_origin(&headers(std::slice::from_ref(&host))),
            "no browser page"
        );
        assert!(same_origin(&headers(&[
            host.clone(),
            (header::ORIGIN, "http://127.0.0.1:39544")
        ])));
        for other in ["http://evil.example", "http://127.0.0.1:8080", "null"] {
            assert!(
                !same_origin(&headers(&[host.clone(), (header::ORIGIN, other)])),
                "{other}"
            );
        }
        assert!(!same_origin(&headers(&[(header::ORIGIN, "http://x")])));
    }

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
