//! Checks across the configuration's sections, once each section is read: what cannot run
//! (two sockets on one port, a recorder `dir` that is a file, a target port of 0), what
//! feeds itself (an output aimed at one of the daemon's own inputs), and what would leave
//! the host unasked (broadcast, multicast unless `allow_multicast`).
//!
//! Owns: which binds overlap, which targets reach a bind, which addresses are this host's.
//! Pure but for reading the host's interface addresses and whether a `dir` exists.

use std::net::{IpAddr, SocketAddr};
use std::path::Path;

/// A UDP output's target as the checks see it: its key path (`outputs[2]`), where it sends
/// and whether multicast was allowed for it.
pub(crate) struct Target {
    pub path: String,
    pub addr: SocketAddr,
    pub allow_multicast: bool,
}

/// Whether two UDP binds would share a port: the same port (not 0, which takes a free one)
/// and the same address, or either of them every address.
pub(crate) fn binds_overlap(a: SocketAddr, b: SocketAddr) -> bool {
    a.port() != 0
        && a.port() == b.port()
        && (same_ip(a.ip(), b.ip()) || a.ip().is_unspecified() || b.ip().is_unspecified())
}

/// Whether a datagram sent to `target` arrives at a socket bound to `bind`: the same port,
/// and the same address or, for a bind to every address, any address of this host
/// (loopback, the unspecified address, an interface's). `local` is this host's addresses.
pub(crate) fn reaches(target: SocketAddr, bind: SocketAddr, local: &[IpAddr]) -> bool {
    if bind.port() == 0 || target.port() != bind.port() {
        return false;
    }
    let t = canonical(target.ip());
    same_ip(t, bind.ip())
        || (bind.ip().is_unspecified()
            && (t.is_loopback() || t.is_unspecified() || local.iter().any(|l| same_ip(*l, t))))
}

/// Why `target` must not be sent to, if it must not.
pub(crate) fn refused_target(t: &Target) -> Option<String> {
    let ip = canonical(t.addr.ip());
    if t.addr.port() == 0 {
        return Some(format!("{}: port 0 cannot be sent to", t.addr));
    }
    if let IpAddr::V4(v4) = ip {
        if v4.is_broadcast() {
            return Some(format!(
                "{}: a broadcast address (every host on the network, and refused by the kernel without SO_BROADCAST)",
                t.addr
            ));
        }
    }
    if ip.is_multicast() && !t.allow_multicast {
        return Some(format!(
            "{} is a multicast group: the capture would leave this host for whoever joins it; set allow_multicast = true on this output if that is meant",
            t.addr
        ));
    }
    None
}

/// Why a recorder's `dir` cannot be used, if it cannot: it exists and is not a directory.
pub(crate) fn refused_dir(dir: &Path) -> Option<String> {
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => Some(format!(
            "{} exists and is not a directory (recordings go into a directory)",
            dir.display()
        )),
        _ => None,
    }
}

/// This host's interface addresses (empty if they cannot be read).
pub(crate) fn local_addresses() -> Vec<IpAddr> {
    let mut out = Vec::new();
    let mut list: *mut libc::ifaddrs = std::ptr::null_mut();
    // SAFETY: getifaddrs fills `list` with a linked list freed below by freeifaddrs; each
    // entry's address, when not null, points at a sockaddr of the family it names.
    unsafe {
        if libc::getifaddrs(&mut list) != 0 {
            return out;
        }
        let mut p = list;
        while !p.is_null() {
            let a = (*p).ifa_addr;
            if !a.is_null() {
                match (*a).sa_family as i32 {
                    libc::AF_INET => {
                        let sin = &*(a as *const libc::sockaddr_in);
                        out.push(IpAddr::from(
                            u32::from_be(sin.sin_addr.s_addr).to_be_bytes(),
                        ));
                    }
                    libc::AF_INET6 => {
                        let sin6 = &*(a as *const libc::sockaddr_in6);
                        out.push(IpAddr::from(sin6.sin6_addr.s6_addr));
                    }
                    _ => {}
                }
            }
            p = (*p).ifa_next;
        }
        libc::freeifaddrs(list);
    }
    out
}

/// An IPv4-mapped IPv6 address as the IPv4 address it is.
fn canonical(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
        v4 => v4,
    }
}

fn same_ip(a: IpAddr, b: IpAddr) -> bool {
    canonical(a) == canonical(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    #[test]
    fn overlapping_binds_and_self_aimed_targets() {
        assert!(binds_overlap(a("127.0.0.1:39541"), a("127.0.0.1:39541")));
        assert!(binds_overlap(a("0.0.0.0:39541"), a("127.0.0.1:39541")));
        assert!(!binds_overlap(a("127.0.0.1:39541"), a("127.0.0.2:39541")));
        assert!(!binds_overlap(a("127.0.0.1:0"), a("127.0.0.1:0")));
        let lan: IpAddr = "192.168.1.5".parse().unwrap();
        assert!(reaches(a("127.0.0.1:39541"), a("127.0.0.1:39541"), &[]));
        assert!(reaches(a("127.0.0.1:39541"), a("0.0.0.0:39541"), &[]));
        assert!(reaches(a("192.168.1.5:39541"), a("0.0.0.0:39541"), &[lan]));
        assert!(reaches(
            a("[::ffff:127.0.0.1]:39541"),
            a("127.0.0.1:39541"),
            &[]
        ));
        assert!(!reaches(a("192.168.1.6:39541"), a("0.0.0.0:39541"), &[lan]));
        assert!(!reaches(a("127.0.0.1:39541"), a("127.0.0.2:39541"), &[]));
        assert!(!reaches(a("127.0.0.1:39539"), a("127.0.0.1:39541"), &[]));
        assert!(local_addresses().iter().any(|ip| ip.is_loopback()));
    }

    #[test]
    fn targets_that_cannot_or_should_not_be_sent_to() {
        let t = |addr: &str, allow_multicast| Target {
            path: "outputs[0]".into(),
            addr: a(addr),
            allow_multicast,
        };
        assert!(refused_target(&t("127.0.0.1:0", false))
            .unwrap()
            .contains("port 0"));
        assert!(refused_target(&t("255.255.255.255:39539", false))
            .unwrap()
            .contains("broadcast"));
        for m in ["224.0.0.1:39539", "239.1.2.3:39539", "[ff02::1]:39539"] {
            assert!(
                refused_target(&t(m, false)).unwrap().contains("multicast"),
                "{m}"
            );
            assert_eq!(refused_target(&t(m, true)), None, "{m}");
        }
        assert_eq!(refused_target(&t("127.0.0.1:39539", false)), None);
        let f = tempfile::NamedTempFile::new().unwrap();
        assert!(refused_dir(f.path()).unwrap().contains("not a directory"));
        assert_eq!(refused_dir(f.path().parent().unwrap()), None);
        assert_eq!(refused_dir(Path::new("/no/such/dir/yet")), None);
    }
}
