//! An input's receive workers: the `SO_REUSEPORT` socket group that spreads its senders over
//! the cores (the kernel hashes each sender's address and port to one socket, so a VMC
//! stream — named by that address — stays whole, in order, on one worker), and the
//! admission count the workers share so `limits.max_streams` and
//! `limits.max_streams_per_address` hold for the input as a whole.
//!
//! Only stream creation and end touch the shared count (a lock held for a few
//! instructions); a datagram of a known stream never does.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;

use anyhow::{Context, Result};

use crate::daemon::config::{Input, InputKind, MAX_WORKERS};

/// Streams an input's workers hold, in all and per sender IP.
#[derive(Debug, Default)]
pub(crate) struct Admission {
    inner: Mutex<Held>,
}

#[derive(Debug, Default)]
struct Held {
    total: usize,
    per_ip: HashMap<IpAddr, usize>,
}

impl Admission {
    fn held(&self) -> std::sync::MutexGuard<'_, Held> {
        // A worker that panicked mid-update leaves counts, not broken invariants.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Streams held by every worker of the input.
    pub(crate) fn total(&self) -> usize {
        self.held().total
    }

    /// Streams held from `ip`.
    pub(crate) fn held_from(&self, ip: IpAddr) -> usize {
        self.held().per_ip.get(&ip).copied().unwrap_or(0)
    }

    pub(crate) fn add(&self, ip: IpAddr) {
        let mut h = self.held();
        h.total += 1;
        *h.per_ip.entry(ip).or_insert(0) += 1;
    }

    pub(crate) fn remove(&self, ip: IpAddr) {
        let mut h = self.held();
        h.total = h.total.saturating_sub(1);
        if let Some(n) = h.per_ip.get_mut(&ip) {
            *n -= 1;
            if *n == 0 {
                h.per_ip.remove(&ip);
            }
        }
    }
}

/// How many workers `input` asks for: koma inputs one (their streams are named by stream id,
/// which senders on several addresses may share); VMC `workers`, 0 = one per core.
pub(crate) fn wanted(input: &Input) -> usize {
    match (input.kind, input.workers) {
        (InputKind::KomaOsc, _) => 1,
        (InputKind::Vmc, 0) => std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(MAX_WORKERS),
        (InputKind::Vmc, n) => n.min(MAX_WORKERS),
    }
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

/// `first` and up to `n − 1` more sockets bound to its address in its `SO_REUSEPORT` group.
/// A socket bound without `SO_REUSEPORT` (or a platform without it) gets no siblings: the
/// input then runs on one worker, as before, and says so at debug level.
pub(crate) fn group(first: std::net::UdpSocket, n: usize) -> Vec<std::net::UdpSocket> {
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
    use super::*;

    #[test]
    fn admission_counts_in_all_and_per_address() {
        let a = Admission::default();
        let (x, y): (IpAddr, IpAddr) = ("127.0.0.2".parse().unwrap(), "10.0.0.1".parse().unwrap());
        a.add(x);
        a.add(x);
        a.add(y);
        assert_eq!((a.total(), a.held_from(x), a.held_from(y)), (3, 2, 1));
        a.remove(x);
        a.remove(y);
        assert_eq!((a.total(), a.held_from(x), a.held_from(y)), (1, 1, 0));
        assert!(
            !a.held().per_ip.contains_key(&y),
            "no entry kept for a gone address"
        );
    }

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
