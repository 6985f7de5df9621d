//! Batched UDP I/O. Receiving: [`BatchReceiver`], quinn-udp's `recvmmsg` (a batch of
//! datagrams per system call on Linux, GRO trains split back into datagrams) into buffers
//! reused for the life of the input. Sending: the datagrams an output has ready at one
//! instant go to its target in one `sendmmsg` call on Linux (one `send_to` each elsewhere),
//! and each datagram's outcome is counted: sent, refused for want of buffer space
//! (`ENOBUFS`, `EAGAIN`), or another error.
//!
//! Why not quinn-udp for sending too: it sends a batch as one GSO datagram train, whose
//! segments must all have one size; a VMC pose is bundles of different sizes. The one
//! `unsafe` call here is `sendmmsg` over buffers this module owns for the duration of the
//! call.

use std::io;
use std::io::IoSliceMut;
use std::net::{SocketAddr, UdpSocket};

/// The largest datagram an input can receive whole (UDP's own limit is 65,507 bytes); a GRO
/// train the kernel coalesces is at most this long too.
const RECV_BUF: usize = 1 << 16;

/// Buffers lie this far apart: a buffer and 4 KiB + one cache line more, so the starts
/// of the batch's datagrams fall in different cache sets. (Back to back at 64 KiB, the
/// first kilobytes of every buffer compete for the same sets of a cache's ways: what the
/// kernel copied into one buffer was evicted by the next before it was read.)
const SLOT: usize = RECV_BUF + 4096 + 64;

/// Receives datagrams in batches (`recvmmsg`) from a non-blocking socket.
pub struct BatchReceiver {
    state: quinn_udp::UdpSocketState,
    /// `quinn_udp::BATCH_SIZE` buffers of [`RECV_BUF`] bytes, [`SLOT`] bytes apart.
    storage: Vec<u8>,
    meta: Vec<quinn_udp::RecvMeta>,
    filled: usize,
}

impl BatchReceiver {
    /// Sets the socket up for batched receive (quinn-udp turns on GRO and packet info).
    pub fn new<S>(sock: &S) -> io::Result<BatchReceiver>
    where
        for<'s> quinn_udp::UdpSockRef<'s>: From<&'s S>,
    {
        let state = quinn_udp::UdpSocketState::new(sock.into())?;
        Ok(BatchReceiver {
            state,
            storage: vec![0; quinn_udp::BATCH_SIZE * SLOT],
            meta: vec![quinn_udp::RecvMeta::default(); quinn_udp::BATCH_SIZE],
            filled: 0,
        })
    }

    /// One `recvmmsg`: how many buffers were filled (`WouldBlock` when nothing is queued).
    /// For a tokio socket call it after `readable()`; readiness is cleared by
    /// [`tokio::net::UdpSocket::try_io`].
    pub fn recv(&mut self, sock: &tokio::net::UdpSocket) -> io::Result<usize> {
        self.filled = 0;
        let (state, storage, meta) = (&self.state, &mut self.storage, &mut self.meta);
        let n = sock.try_io(tokio::io::Interest::READABLE, || {
            let mut bufs: Vec<IoSliceMut<'_>> = storage
                .chunks_mut(SLOT)
                .map(|b| IoSliceMut::new(&mut b[..RECV_BUF]))
                .collect();
            state.recv(sock.into(), &mut bufs, meta)
        })?;
        self.filled = n;
        Ok(n)
    }

    /// [`BatchReceiver::recv`] on a blocking std socket (tests, tools).
    pub fn recv_std(&mut self, sock: &UdpSocket) -> io::Result<usize> {
        self.filled = 0;
        let mut bufs: Vec<IoSliceMut<'_>> = self
            .storage
            .chunks_mut(SLOT)
            .map(|b| IoSliceMut::new(&mut b[..RECV_BUF]))
            .collect();
        let n = self.state.recv(sock.into(), &mut bufs, &mut self.meta)?;
        self.filled = n;
        Ok(n)
    }

    /// The datagrams of the last batch, in arrival order, with their senders (a GRO buffer is
    /// several datagrams of `stride` bytes, the last maybe shorter).
    pub fn datagrams(&self) -> impl Iterator<Item = (&[u8], SocketAddr)> + '_ {
        self.meta[..self.filled]
            .iter()
            .zip(self.storage.chunks(SLOT))
            .flat_map(|(m, buf)| {
                let stride = m.stride.max(1);
                buf[..m.len.min(RECV_BUF)]
                    .chunks(stride)
                    .map(move |d| (d, m.addr))
            })
    }
}

/// What one flush did, datagram by datagram.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SendOutcome {
    pub sent: u64,
    /// Refused by the kernel for want of buffer space (`ENOBUFS`, `EAGAIN`/`EWOULDBLOCK`).
    pub no_buffer: u64,
    /// Any other send error (unreachable, invalid target, …).
    pub errors: u64,
    /// The first of those errors (its `errno`), for the log.
    pub first_error: Option<i32>,
}

impl SendOutcome {
    fn count(&mut self, e: &io::Error) {
        if is_no_buffer(e) {
            self.no_buffer += 1;
        } else {
            self.errors += 1;
            self.first_error = self.first_error.or(e.raw_os_error());
        }
    }
}

/// Logs an output's first failed send, with its error, once (`logged` remembers); every
/// failure is counted in `output_errors` whether logged or not.
pub(crate) fn log_send_error(logged: &mut bool, target: SocketAddr, e: &io::Error) {
    if !*logged {
        *logged = true;
        tracing::warn!(%target, error = %e, "output: sending failed (logged once per output; counted in output_errors)");
    }
}

/// Whether a send error means "no room now" rather than a failure of the target.
pub fn is_no_buffer(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::WouldBlock || e.raw_os_error() == Some(libc::ENOBUFS)
}

/// Datagrams queued for one target, sent together by [`SendBatch::flush`].
#[derive(Default)]
pub struct SendBatch {
    /// The datagrams back to back; `ends[i]` is where datagram `i` ends.
    buf: Vec<u8>,
    ends: Vec<usize>,
}

/// The most datagrams one `sendmmsg` call takes (Linux's `UIO_MAXIOV`).
const MAX_BATCH: usize = 1024;

impl SendBatch {
    pub fn push(&mut self, datagram: &[u8]) {
        self.buf.extend_from_slice(datagram);
        self.ends.push(self.buf.len());
    }

    pub fn len(&self) -> usize {
        self.ends.len()
    }

    /// The bytes queued.
    pub fn bytes(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    fn datagram(&self, i: usize) -> &[u8] {
        let start = if i == 0 { 0 } else { self.ends[i - 1] };
        &self.buf[start..self.ends[i]]
    }

    /// Sends every queued datagram to `target`, in order, and empties the batch. A datagram
    /// the kernel refuses is counted and skipped; the rest still go.
    pub fn flush(&mut self, sock: &UdpSocket, target: SocketAddr) -> SendOutcome {
        let mut out = SendOutcome::default();
        #[cfg(target_os = "linux")]
        self.flush_mmsg(sock, target, &mut out);
        #[cfg(not(target_os = "linux"))]
        for i in 0..self.len() {
            match sock.send_to(self.datagram(i), target) {
                Ok(_) => out.sent += 1,
                Err(e) => out.count(&e),
            }
        }
        self.buf.clear();
        self.ends.clear();
        out
    }

    #[cfg(target_os = "linux")]
    fn flush_mmsg(&self, sock: &UdpSocket, target: SocketAddr, out: &mut SendOutcome) {
        use std::os::fd::AsRawFd;
        let addr = socket2::SockAddr::from(target);
        let n = self.len();
        // One iovec per datagram, pointing into `self.buf`, which is not touched until the
        // calls below return.
        let mut iov: Vec<libc::iovec> = (0..n)
            .map(|i| {
                let d = self.datagram(i);
                libc::iovec {
                    iov_base: d.as_ptr() as *mut libc::c_void,
                    iov_len: d.len(),
                }
            })
            .collect();
        let mut msgs: Vec<libc::mmsghdr> = iov
            .iter_mut()
            .map(|v| {
                // SAFETY: mmsghdr is plain data (pointers and integers); all-zero is valid.
                let mut m: libc::mmsghdr = unsafe { std::mem::zeroed() };
                m.msg_hdr.msg_name = addr.as_ptr() as *mut libc::c_void;
                m.msg_hdr.msg_namelen = addr.len();
                m.msg_hdr.msg_iov = v as *mut libc::iovec;
                m.msg_hdr.msg_iovlen = 1;
                m
            })
            .collect();
        let mut at = 0;
        while at < n {
            let want = (n - at).min(MAX_BATCH);
            // SAFETY: `msgs[at..at + want]` are initialised mmsghdrs whose name, iovecs and
            // buffers (`addr`, `iov`, `self.buf`) all outlive this call; the kernel only
            // reads them (and writes each `msg_len`).
            let r = unsafe {
                libc::sendmmsg(
                    sock.as_raw_fd(),
                    msgs[at..].as_mut_ptr(),
                    want as libc::c_uint,
                    0,
                )
            };
            if r < 0 {
                let e = io::Error::last_os_error();
                if e.kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                // sendmmsg fails only when the first datagram does: count it, go on.
                out.count(&e);
                at += 1;
            } else {
                // r ≥ 1 sent; a shorter count means datagram `at + r` failed, which the next
                // call reports.
                out.sent += r as u64;
                at += r as usize;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every datagram arrives, whole and in order, from one flush (more than one
    /// `sendmmsg` call's worth, different sizes).
    #[test]
    fn a_batch_arrives_whole_and_in_order() {
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket2::SockRef::from(&rx)
            .set_recv_buffer_size(8 << 20)
            .unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut b = SendBatch::default();
        let n = MAX_BATCH + 300;
        for i in 0..n {
            b.push(&vec![(i % 251) as u8; 1 + i % 97]);
        }
        assert_eq!(b.len(), n);
        let out = b.flush(&tx, rx.local_addr().unwrap());
        assert_eq!(
            out,
            SendOutcome {
                sent: n as u64,
                ..Default::default()
            }
        );
        assert!(b.is_empty());
        rx.set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut buf = [0u8; 200];
        for i in 0..n {
            let (len, _) = rx.recv_from(&mut buf).unwrap();
            assert_eq!(&buf[..len], &vec![(i % 251) as u8; 1 + i % 97][..], "{i}");
        }
    }

    /// A datagram the kernel refuses is counted and the ones after it still go through the
    /// same loop (port 0 cannot be sent to: every datagram is an error, none is lost from
    /// the count); the "no room" errors are told from the others.
    #[test]
    fn refusals_are_counted_by_kind() {
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut b = SendBatch::default();
        for d in [&b"x"[..], b"yy", b"zzz"] {
            b.push(d);
        }
        let out = b.flush(&tx, "127.0.0.1:0".parse().unwrap());
        assert_eq!((out.sent, out.errors, out.no_buffer), (0, 3, 0), "{out:?}");
        // The error itself is kept for the log (port 0: EINVAL on Linux).
        assert!(out.first_error.is_some(), "{out:?}");
        assert!(b.is_empty());
        for (errno, no_room) in [
            (libc::ENOBUFS, true),
            (libc::EAGAIN, true),
            (libc::EWOULDBLOCK, true),
            (libc::ECONNREFUSED, false),
            (libc::EINVAL, false),
            (libc::ENETUNREACH, false),
        ] {
            let e = io::Error::from_raw_os_error(errno);
            assert_eq!(is_no_buffer(&e), no_room, "errno {errno}");
            let mut o = SendOutcome::default();
            o.count(&e);
            assert_eq!((o.no_buffer, o.errors), (no_room as u64, !no_room as u64));
        }
    }
}
