//! Where callbacks may go: the addresses a callback URL's host resolves to are checked before
//! anything is sent, so that a job's `callback_url` cannot make the service POST into its own
//! network (server-side request forgery).
//!
//! [`resolve`] looks the host up once (an IP literal is taken as it is) and refuses the whole
//! URL when any of its addresses is not a public unicast address: loopback, unspecified,
//! private (10/8, 172.16/12, 192.168/16, fc00::/7), shared address space (100.64/10),
//! link-local (169.254/16, fe80::/10), multicast, broadcast, the documentation, benchmarking
//! and other special-purpose ranges of the IANA registries, and the IPv4 address inside an
//! IPv4-mapped, NAT64 or 6to4 IPv6 address is judged as that IPv4 address. The caller connects
//! to the very addresses returned, never looking the name up again, so a name that answers
//! differently on a second lookup (DNS rebinding) gains nothing.
//!
//! `allow_private` (`--callback-allow-private`, for receivers inside one's own network and for
//! tests on loopback) lets the private, loopback, link-local and reserved ranges through; the
//! cloud metadata endpoints (169.254.169.254, fd00:ec2::254), unspecified, multicast and
//! broadcast addresses stay refused, as no receiver is ever there.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

/// Why a callback URL's host cannot be delivered to.
#[derive(Debug, thiserror::Error)]
pub enum EgressError {
    #[error("{host} does not resolve: {source}")]
    Resolve {
        host: String,
        source: std::io::Error,
    },
    #[error("{host} resolves to no address")]
    NoAddress { host: String },
    #[error("{host} resolves to {addr}, {reason}; callbacks go to public addresses only")]
    Refused {
        host: String,
        addr: IpAddr,
        reason: &'static str,
    },
}

/// A refused address: why, and whether `allow_private` lets it through.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Refusal {
    pub reason: &'static str,
    /// Refused even with `allow_private`.
    pub always: bool,
}

const fn private(reason: &'static str) -> Option<Refusal> {
    Some(Refusal {
        reason,
        always: false,
    })
}

const fn never(reason: &'static str) -> Option<Refusal> {
    Some(Refusal {
        reason,
        always: true,
    })
}

/// `None`: a public unicast address, which callbacks may go to.
pub fn classify(ip: IpAddr) -> Option<Refusal> {
    match ip {
        IpAddr::V4(v4) => classify_v4(v4),
        IpAddr::V6(v6) => classify_v6(v6),
    }
}

fn in_v4(ip: Ipv4Addr, net: [u8; 4], bits: u32) -> bool {
    let mask = u32::MAX.checked_shl(32 - bits).unwrap_or(0);
    u32::from(ip) & mask == u32::from(Ipv4Addr::from(net)) & mask
}

fn classify_v4(ip: Ipv4Addr) -> Option<Refusal> {
    let o = ip.octets();
    if ip == Ipv4Addr::new(169, 254, 169, 254) {
        return never("the cloud metadata address");
    }
    if ip.is_broadcast() {
        return never("the broadcast address");
    }
    if ip.is_multicast() {
        return never("a multicast address");
    }
    if o[0] == 0 {
        return never("an unspecified (this-network) address");
    }
    let ranges: [([u8; 4], u32, &str); 14] = [
        ([127, 0, 0, 0], 8, "a loopback address"),
        ([10, 0, 0, 0], 8, "a private address"),
        ([172, 16, 0, 0], 12, "a private address"),
        ([192, 168, 0, 0], 16, "a private address"),
        ([100, 64, 0, 0], 10, "a shared (carrier-grade NAT) address"),
        ([169, 254, 0, 0], 16, "a link-local address"),
        ([192, 0, 0, 0], 24, "an IETF protocol assignment"),
        ([192, 0, 2, 0], 24, "a documentation address"),
        ([198, 51, 100, 0], 24, "a documentation address"),
        ([203, 0, 113, 0], 24, "a documentation address"),
        ([198, 18, 0, 0], 15, "a benchmarking address"),
        ([192, 88, 99, 0], 24, "a 6to4 relay anycast address"),
        ([192, 31, 196, 0], 24, "an AS112 address"),
        ([240, 0, 0, 0], 4, "a reserved address"),
    ];
    ranges
        .iter()
        .find(|(net, bits, _)| in_v4(ip, *net, *bits))
        .and_then(|(_, _, reason)| private(reason))
}

fn in_v6(ip: Ipv6Addr, net: Ipv6Addr, bits: u32) -> bool {
    let mask = u128::MAX.checked_shl(128 - bits).unwrap_or(0);
    u128::from(ip) & mask == u128::from(net) & mask
}

fn classify_v6(ip: Ipv6Addr) -> Option<Refusal> {
    let bits = u128::from(ip);
    if ip == Ipv6Addr::new(0xfd00, 0xec2, 0, 0, 0, 0, 0, 0x254) {
        return never("the cloud metadata address");
    }
    if ip.is_unspecified() {
        return never("the unspecified address");
    }
    if ip.is_loopback() {
        return private("the loopback address");
    }
    if ip.is_multicast() {
        return never("a multicast address");
    }
    // an IPv4 address carried in an IPv6 one is judged as itself
    let embedded_v4 = |shift: u32| Ipv4Addr::from((bits >> shift) as u32);
    if let Some(v4) = ip.to_ipv4_mapped() {
        return classify_v4(v4);
    }
    let w = ip.segments();
    if in_v6(ip, Ipv6Addr::new(0x64, 0xff9b, 0, 0, 0, 0, 0, 0), 96) {
        return classify_v4(embedded_v4(0));
    }
    if w[0] == 0x2002 {
        return classify_v4(embedded_v4(80));
    }
    let ranges: [(Ipv6Addr, u32, &str); 9] = [
        (Ipv6Addr::UNSPECIFIED, 96, "an IPv4-compatible address"),
        (
            Ipv6Addr::new(0x64, 0xff9b, 1, 0, 0, 0, 0, 0),
            48,
            "a local-use NAT64 address",
        ),
        (
            Ipv6Addr::new(0x100, 0, 0, 0, 0, 0, 0, 0),
            64,
            "a discard-only address",
        ),
        (
            Ipv6Addr::new(0x2001, 0xdb8, 0, 0, 0, 0, 0, 0),
            32,
            "a documentation address",
        ),
        (
            Ipv6Addr::new(0x3fff, 0, 0, 0, 0, 0, 0, 0),
            20,
            "a documentation address",
        ),
        (
            Ipv6Addr::new(0x2001, 0, 0, 0, 0, 0, 0, 0),
            23,
            "an IETF protocol assignment",
        ),
        (
            Ipv6Addr::new(0xfc00, 0, 0, 0, 0, 0, 0, 0),
            7,
            "a unique local (private) address",
        ),
        (
            Ipv6Addr::new(0xfe80, 0, 0, 0, 0, 0, 0, 0),
            10,
            "a link-local address",
        ),
        (
            Ipv6Addr::new(0xfec0, 0, 0, 0, 0, 0, 0, 0),
            10,
            "a site-local address",
        ),
    ];
    if let Some((_, _, reason)) = ranges.iter().find(|(net, len, _)| in_v6(ip, *net, *len)) {
        return private(reason);
    }
    if in_v6(ip, Ipv6Addr::new(0x2000, 0, 0, 0, 0, 0, 0, 0), 3) {
        return None;
    }
    private("outside the global unicast range 2000::/3")
}

/// The first of `addrs` refused under `allow_private`, with why.
pub fn check(addrs: &[SocketAddr], allow_private: bool) -> Option<(IpAddr, Refusal)> {
    addrs.iter().find_map(|a| {
        classify(a.ip())
            .filter(|r| r.always || !allow_private)
            .map(|r| (a.ip(), r))
    })
}

/// The addresses of `host` (a name, an IPv4 literal or an IPv6 literal with or without
/// brackets) at `port`: an IP literal as it is, a name looked up once.
pub async fn lookup(host: &str, port: u16) -> Result<Vec<SocketAddr>, EgressError> {
    let bare = host
        .strip_prefix('[')
        .and_then(|h| h.strip_suffix(']'))
        .unwrap_or(host);
    let addrs: Vec<SocketAddr> = match bare.parse::<IpAddr>() {
        Ok(ip) => vec![SocketAddr::new(ip, port)],
        Err(_) => tokio::net::lookup_host((bare, port))
            .await
            .map_err(|source| EgressError::Resolve {
                host: bare.into(),
                source,
            })?
            .collect(),
    };
    if addrs.is_empty() {
        return Err(EgressError::NoAddress { host: bare.into() });
    }
    Ok(addrs)
}

/// The addresses of `host` at `port` ([`lookup`]) when every one of them may be called
/// under `allow_private`; the first that may not is the error.
pub async fn resolve(
    host: &str,
    port: u16,
    allow_private: bool,
) -> Result<Vec<SocketAddr>, EgressError> {
    let addrs = lookup(host, port).await?;
    match check(&addrs, allow_private) {
        Some((addr, r)) => Err(EgressError::Refused {
            host: host.trim_start_matches('[').trim_end_matches(']').into(),
            addr,
            reason: r.reason,
        }),
        None => Ok(addrs),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refused(s: &str) -> Option<Refusal> {
        classify(s.parse().unwrap_or_else(|e| panic!("{s}: {e}")))
    }

    #[test]
    fn public_unicast_addresses_pass() {
        for a in [
            "1.1.1.1",
            "8.8.8.8",
            "93.184.215.14",
            "172.32.0.1",
            "100.128.0.1",
            "169.253.255.255",
            "192.0.1.1",
            "2606:4700:4700::1111",
            "2a00:1450:4001:80b::200e",
            "::ffff:8.8.8.8",
            "64:ff9b::808:808",
            "2002:808:808::1",
        ] {
            assert_eq!(refused(a), None, "{a}");
        }
    }

    #[test]
    fn special_purpose_addresses_are_refused_with_why() {
        let cases = [
            ("127.0.0.1", "loopback", false),
            ("127.255.0.9", "loopback", false),
            ("10.0.0.1", "private", false),
            ("172.16.0.1", "private", false),
            ("172.31.255.255", "private", false),
            ("192.168.1.1", "private", false),
            ("100.64.0.1", "carrier-grade", false),
            ("100.127.255.255", "carrier-grade", false),
            ("169.254.0.1", "link-local", false),
            ("169.254.169.254", "metadata", true),
            ("0.0.0.0", "unspecified", true),
            ("0.1.2.3", "unspecified", true),
            ("255.255.255.255", "broadcast", true),
            ("224.0.0.251", "multicast", true),
            ("239.255.255.250", "multicast", true),
            ("192.0.2.7", "documentation", false),
            ("198.51.100.7", "documentation", false),
            ("203.0.113.7", "documentation", false),
            ("198.18.0.1", "benchmarking", false),
            ("240.0.0.1", "reserved", false),
            ("::1", "loopback", false),
            ("::", "unspecified", true),
            ("fe80::1", "link-local", false),
            ("febf::1", "link-local", false),
            ("fc00::1", "unique local", false),
            ("fd12:3456::1", "unique local", false),
            ("fd00:ec2::254", "metadata", true),
            ("ff02::1", "multicast", true),
            ("2001:db8::1", "documentation", false),
            ("3fff::1", "documentation", false),
            ("100::1", "discard", false),
            ("fec0::1", "site-local", false),
            ("::ffff:127.0.0.1", "loopback", false),
            ("::ffff:10.1.2.3", "private", false),
            ("::ffff:169.254.169.254", "metadata", true),
            ("::127.0.0.1", "IPv4-compatible", false),
            ("64:ff9b::a00:1", "private", false),
            ("64:ff9b::a9fe:a9fe", "metadata", true),
            ("2002:7f00:1::1", "loopback", false),
            ("2002:a9fe:a9fe::", "metadata", true),
            ("2001::1", "IETF", false),
            ("4000::1", "global unicast", false),
        ];
        for (a, why, always) in cases {
            let r = refused(a).unwrap_or_else(|| panic!("{a} was let through"));
            assert!(r.reason.contains(why), "{a}: {r:?}, expected {why}");
            assert_eq!(r.always, always, "{a}: {r:?}");
        }
    }

    #[test]
    fn allow_private_lets_private_ranges_through_but_not_metadata() {
        let at = |s: &str| {
            vec![SocketAddr::new(
                s.parse().unwrap_or_else(|e| panic!("{e}")),
                80,
            )]
        };
        assert!(check(&at("127.0.0.1"), false).is_some());
        assert_eq!(check(&at("127.0.0.1"), true), None);
        assert_eq!(check(&at("10.0.0.1"), true), None);
        assert_eq!(check(&at("::1"), true), None);
        assert!(check(&at("169.254.169.254"), true).is_some());
        assert!(check(&at("fd00:ec2::254"), true).is_some());
        // one bad address among good ones refuses the lot
        let mixed = [at("8.8.8.8"), at("192.168.0.1")].concat();
        let (ip, r) = check(&mixed, false).unwrap_or_else(|| panic!("let through"));
        assert_eq!(ip.to_string(), "192.168.0.1");
        assert!(r.reason.contains("private"));
    }

    #[tokio::test]
    async fn a_name_resolving_to_loopback_is_refused_after_the_lookup() {
        let e = resolve("localhost", 8080, false)
            .await
            .err()
            .unwrap_or_else(|| panic!("localhost was let through"));
        match &e {
            EgressError::Refused { host, addr, reason } => {
                assert_eq!(host, "localhost");
                assert!(addr.is_loopback(), "{e}");
                assert!(reason.contains("loopback"), "{e}");
            }
            other => panic!("{other}"),
        }
        let ok = resolve("localhost", 8080, true)
            .await
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(!ok.is_empty() && ok.iter().all(|a| a.ip().is_loopback() && a.port() == 8080));
        for literal in ["[::1]", "::1", "127.0.0.1"] {
            assert!(resolve(literal, 80, false).await.is_err(), "{literal}");
            let a = resolve(literal, 80, true)
                .await
                .unwrap_or_else(|e| panic!("{literal}: {e}"));
            assert_eq!(a.len(), 1);
            assert!(a[0].ip().is_loopback());
        }
        // numeric forms a resolver may read as 127.0.0.1 are judged by what they resolve to
        // (a resolver that does not read them refuses them as names that do not resolve)
        for odd in ["2130706433", "0x7f000001", "127.1", "localhost."] {
            match resolve(odd, 80, false).await {
                Err(EgressError::Refused { addr, .. }) => assert!(addr.is_loopback(), "{odd}"),
                Err(EgressError::Resolve { .. }) => {}
                other => panic!("{odd}: {other:?}"),
            }
        }
        assert!(matches!(
            resolve("name.invalid", 80, true).await,
            Err(EgressError::Resolve { .. })
        ));
    }
}
