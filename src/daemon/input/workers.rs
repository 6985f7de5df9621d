//! An input's receive workers: how many it runs, and the `SO_REUSEPORT` socket group that
//! spreads its senders over the cores (the kernel hashes each sender's address and port to
//! one socket, so a VMC stream — named by that address — stays whole, in order, on one
//! worker), with each socket's receive buffer and the datagrams the kernel dropped there.
//! The admission count the workers share is `input::admission`'s.

use std::net::SocketAddr;

use anyhow::{Context, Result};

use crate::daemon::config::{Input, InputKind, MAX_WORKERS};

/// How many workers `input` asks for: koma inputs one (their streams are named by stream id,
/// which senders on several addresses may share); VMC `workers`, 0 = one per core.
pub(crate) fn wanted(input: &Input) -> usize {
    match input.kind {
        InputKind::KomaOsc => 1,
        InputKind::Vmc => count(input.workers),
    }
}

/// The cores this process may use (a machine's, a `taskset`'s, a container's CPU quota); 1
/// where that cannot be told. The one count of cores: input workers, the runtime's threads
/// ([`crate::runtime::runtime`]) and a batch's default `--jobs` follow it.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A `workers` setting as a number of workers: 0 = one per core (at most [`MAX_WORKERS`]).
pub fn count(workers: usize) -> usize {
    match workers {
        0 => cores(),
        n => n,
    }
    .min(MAX_WORKERS)
}

/// Binds a non-blocking UDP socket with `SO_REUSEPORT` and a large receive buffer (8 MiB
/// requested). The port is first bound alone for a moment, so a port another program (or
/// another koma) holds is still refused as "in use" rather than silently shared.
pub fn bind_reuseport(addr: SocketAddr) -> Result<std::net::UdpSocket> {
    if addr.port() != 0 {
        drop(std::net::UdpSocket::bind(addr).with_context(|| format!("binding {addr}"))?);
    }
    reuseport_socket(addr).with_context(|| format!("binding {addr}"))
}

fn reuseport_socket(addr: SocketAddr) -> std::io::Result<std::net::UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))?;
    // A burst of 55-bone frames from many senders must not overflow the kernel's queue.
    let _ = s.set_recv_buffer_size(8 << 20);
    #[cfg(unix)]
    s.set_reuse_port(true)?;
    s.bind(&addr.into())?;
    s.set_nonblocking(true)?;
    Ok(s.into())
}

/// Asks for a receive buffer of `bytes` on `sock` and returns what the kernel granted, in
/// the same bytes (Linux books twice what it grants for its own overhead and reports that; the
/// half is returned). Past `net.core.rmem_max` the kernel grants only that maximum, unless
/// the process may override it (root, or `CAP_NET_ADMIN`: `SO_RCVBUFFORCE`), which is tried
/// next. The buffer is a cap, not an allocation: the kernel uses it only while datagrams wait.
pub fn set_receive_buffer(sock: &std::net::UdpSocket, bytes: usize) -> std::io::Result<usize> {
    let s = socket2::SockRef::from(sock);
    s.set_recv_buffer_size(bytes)?;
    let granted = |s: &socket2::SockRef<'_>| -> std::io::Result<usize> {
        let got = s.recv_buffer_size()?;
        Ok(if cfg!(target_os = "linux") {
            got / 2
        } else {
            got
        })
    };
    #[cfg(target_os = "linux")]
    if granted(&s)? < bytes {
        use std::os::fd::AsRawFd;
        let v = bytes.min(i32::MAX as usize) as libc::c_int;
        // SAFETY: setsockopt reads one c_int from a live local; the fd is open.
        let _ = unsafe {
            libc::setsockopt(
                sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUFFORCE,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
    }
    granted(&s)
}

/// How many datagrams the kernel has dropped at `sock` since it was opened (its receive
/// buffer full; Linux's `SO_MEMINFO`), or `None` where that is not known.
pub fn kernel_drops(sock: &impl std::os::fd::AsRawFd) -> Option<u64> {
    #[cfg(target_os = "linux")]
    {
        let mut info = [0u32; 16];
        let mut len = std::mem::size_of_val(&info) as libc::socklen_t;
        // SAFETY: getsockopt writes at most `len` bytes into `info`, a live local array.
        let r = unsafe {
            libc::getsockopt(
                sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_MEMINFO,
                info.as_mut_ptr().cast(),
                &mut len,
            )
        };
        let at = libc::SK_MEMINFO_DROPS as usize;
        if r == 0 && len as usize >= (at + 1) * 4 {
            return Some(info[at] as u64);
        }
        None
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = sock;
        None
    }
}

/// A worker socket's drops by the kernel, added to `kernel_dropped` as they grow (the first
/// read only sets the baseline: a socket bound before the daemon ran may have dropped what
/// nobody was reading yet), with one warning per worker.
#[derive(Debug, Default)]
pub(crate) struct KernelDrops {
    last: Option<u64>,
    warned: bool,
}

impl KernelDrops {
    /// Reads `sock`'s drop count and counts what is new (worker `worker` of `input`).
    pub(crate) fn count(
        &mut self,
        sock: &impl std::os::fd::AsRawFd,
        counters: &crate::daemon::metrics::Counters,
        input: &Input,
        worker: usize,
    ) {
        let Some(now) = kernel_drops(sock) else {
            return;
        };
        let new = self.last.replace(now).map_or(0, |b| now.saturating_sub(b));
        if new == 0 {
            return;
        }
        let total = counters
            .kernel_dropped
            .fetch_add(new, std::sync::atomic::Ordering::Relaxed)
            + new;
        if !std::mem::replace(&mut self.warned, true) {
            tracing::warn!(
                input = %input.bind,
                worker,
                dropped = total,
                receive_buffer_kib = input.receive_buffer >> 10,
                "the kernel dropped datagrams koma had no time to read (counted in kernel_dropped): a burst larger than the receive buffer, or more senders than the machine holds; raise receive_buffer_kib (and net.core.rmem_max) or add workers or machines"
            );
        }
    }
}

/// `first` and up to `n − 1` more sockets bound to its address in its `SO_REUSEPORT` group.
/// A socket bound without `SO_REUSEPORT` (or a platform without it) gets no siblings: the
/// input then runs on one worker, as before, and says so at debug level.
pub fn group(first: std::net::UdpSocket, n: usize) -> Vec<std::net::UdpSocket> {
    let addr = match first.local_addr() {
        Ok(a) => a,
        Err(_) => return vec![first],
    };
    let mut out = vec![first];
    while out.len() < n {
        match reuseport_socket(addr) {
            Ok(s) => out.push(s),
            Err(e) => {
                tracing::debug!(%addr, error = %e, workers = out.len(), "no more receive workers for this input (bound without SO_REUSEPORT?)");
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    /// A group shares one port; a port held without the group is refused as in use; a
    /// socket bound without `SO_REUSEPORT` gets no siblings.
    #[test]
    fn reuseport_group_shares_one_port_and_nobody_else_does() {
        let first = bind_reuseport("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = first.local_addr().unwrap();
        let g = group(first, 3);
        assert_eq!(g.len(), 3);
        assert!(g.iter().all(|s| s.local_addr().unwrap() == addr));
        // Another program (or koma) asking for the same port is refused.
        assert!(bind_reuseport(addr).is_err());
        assert!(std::net::UdpSocket::bind(addr).is_err());
        let plain = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        assert_eq!(group(plain, 4).len(), 1);
    }

    /// The kernel keeps each sender on one socket of the group, and spreads senders over
    /// all of them (32 senders on two sockets: all on one has odds 2⁻³¹).
    #[test]
    fn each_sender_lands_on_one_worker() {
        let first = bind_reuseport("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = first.local_addr().unwrap();
        let g = group(first, 2);
        assert_eq!(g.len(), 2);
        let senders: Vec<std::net::UdpSocket> = (0..32)
            .map(|_| std::net::UdpSocket::bind("127.0.0.1:0").unwrap())
            .collect();
        for round in 0..10u8 {
            for s in &senders {
                s.send_to(&[round], addr).unwrap();
            }
        }
        let mut landed: HashMap<SocketAddr, Vec<(usize, u8)>> = HashMap::new();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        let mut got = 0;
        let mut buf = [0u8; 16];
        while got < 320 && std::time::Instant::now() < deadline {
            for (w, s) in g.iter().enumerate() {
                while let Ok((_, from)) = s.recv_from(&mut buf) {
                    landed.entry(from).or_default().push((w, buf[0]));
                    got += 1;
                }
            }
        }
        assert_eq!(got, 320);
        for (from, d) in &landed {
            assert!(d.iter().all(|&(w, _)| w == d[0].0), "{from} on two workers");
            let order: Vec<u8> = d.iter().map(|&(_, r)| r).collect();
            assert_eq!(order, (0..10).collect::<Vec<u8>>(), "{from} in order");
        }
        let on_first = landed.values().filter(|d| d[0].0 == 0).count();
        assert!(
            on_first > 0 && on_first < 32,
            "{on_first} of 32 on worker 0"
        );
    }
}
