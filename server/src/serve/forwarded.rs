//! Who a request is from when a reverse proxy forwards it: the `trusted_proxies` ranges, the
//! client address a trusted proxy names in `X-Forwarded-For` (the one forwarding header read:
//! `Forwarded` and `X-Real-IP` are not), and whether this server can vouch for that address. A
//! request is local only when it can: a loopback peer with no forwarding header, or a loopback
//! client a trusted proxy named in `X-Forwarded-For`; anything else is never local.

use std::net::IpAddr;

use axum::http::HeaderMap;

/// The headers a proxy adds to say whom it forwards for.
const FORWARDING_HEADERS: [&str; 3] = ["x-forwarded-for", "forwarded", "x-real-ip"];

/// An address range: an address and how many of its leading bits a member shares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct IpRange {
    network: IpAddr,
    prefix: u32,
}

impl IpRange {
    fn parse(entry: &str) -> Result<Self, String> {
        let (address, prefix) = entry.split_once('/').map_or((entry, None), |(a, p)| (a, Some(p)));
        let network: IpAddr = address
            .trim()
            .parse()
            .map_err(|_| format!("trusted_proxies entry `{entry}` is not an IP address or range (like 10.0.0.0/8)"))?;
        let bits = if network.is_ipv4() { 32 } else { 128 };
        let prefix = match prefix {
            None => bits,
            Some(p) => p
                .trim()
                .parse::<u32>()
                .ok()
                .filter(|&p| p <= bits)
                .ok_or_else(|| format!("trusted_proxies entry `{entry}`: the prefix must be 0 to {bits}"))?,
        };
        Ok(Self { network, prefix })
    }

    fn contains(&self, ip: IpAddr) -> bool {
        let shared = |a: u128, b: u128, bits: u32| {
            let shift = bits - self.prefix;
            shift >= bits || (a >> shift) == (b >> shift)
        };
        match (self.network, ip.to_canonical()) {
            (IpAddr::V4(n), IpAddr::V4(i)) => shared(u32::from(n).into(), u32::from(i).into(), 32),
            (IpAddr::V6(n), IpAddr::V6(i)) => shared(u128::from(n), u128::from(i), 128),
            _ => false,
        }
    }
}

/// The proxies whose `X-Forwarded-For` this server believes.
#[derive(Clone, Debug, Default)]
pub struct TrustedProxies(Vec<IpRange>);

/// Where a request comes from, as far as this server can tell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Client {
    /// The client's address: the one a trusted proxy named in `X-Forwarded-For`, else the peer's.
    pub ip: IpAddr,
    /// Whether `ip` is known to be the client's: the peer's own, with no forwarding header, or
    /// the client a trusted proxy named. Not when a peer that is no trusted proxy sent a
    /// forwarding header, nor when a trusted proxy named no client in a readable
    /// `X-Forwarded-For` (none, an empty one, only `Forwarded` or `X-Real-IP`): then `ip` is
    /// the peer's, standing for a client this server does not know.
    pub vouched: bool,
}

impl Client {
    /// A request from this machine itself (a loopback client this server can vouch for): what
    /// the admin surface allows without a token.
    pub fn is_local(&self) -> bool {
        self.ip.is_loopback() && self.vouched
    }
}

impl TrustedProxies {
    /// The `trusted_proxies` setting: IP addresses and ranges (`10.0.0.0/8`, `::1`).
    pub fn parse(entries: &[String]) -> Result<Self, String> {
        entries.iter().map(|e| IpRange::parse(e)).collect::<Result<_, _>>().map(Self)
    }

    /// Whether `ip` is a trusted proxy.
    pub fn contains(&self, ip: IpAddr) -> bool {
        self.0.iter().any(|range| range.contains(ip))
    }

    /// The client of a request from `peer` with these headers. A trusted proxy's
    /// `X-Forwarded-For` is read from the right (the hop nearest this server first): the first
    /// address that is not itself a trusted proxy is the client. A trusted proxy's request that
    /// names no client there (no header, an empty or unreadable one) leaves the peer standing
    /// for an unknown client, as does any forwarding header from another peer.
    pub fn client(&self, peer: IpAddr, headers: &HeaderMap) -> Client {
        let unknown = Client { ip: peer, vouched: false };
        if !self.contains(peer) {
            let forwarded = FORWARDING_HEADERS.iter().any(|name| headers.contains_key(*name));
            return Client { ip: peer, vouched: !forwarded };
        }
        let mut hops = Vec::new();
        for value in headers.get_all("x-forwarded-for") {
            let Some(list) = value.to_str().ok() else {
                return unknown;
            };
            for hop in list.split(',').map(str::trim).filter(|h| !h.is_empty()) {
                match hop.parse::<IpAddr>() {
                    Ok(ip) => hops.push(ip),
                    Err(_) => return unknown,
                }
            }
        }
        let Some(&nearest) = hops.last() else {
            return unknown;
        };
        let mut client = nearest;
        for &hop in hops.iter().rev() {
            client = hop;
            if !self.contains(hop) {
                break;
            }
        }
        Client { ip: client, vouched: true }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(xff: &[&str]) -> HeaderMap {
        let mut map = HeaderMap::new();
        for value in xff {
            map.append("x-forwarded-for", value.parse().unwrap());
        }
        map
    }

    fn ip(text: &str) -> IpAddr {
        text.parse().unwrap()
    }

    #[test]
    fn ranges_parse_and_match_by_prefix() {
        let trusted = TrustedProxies::parse(&["10.0.0.0/8".into(), "127.0.0.1".into(), "fd00::/8".into()]).unwrap();
        assert!(trusted.contains(ip("10.200.3.4")) && !trusted.contains(ip("11.0.0.1")));
        assert!(trusted.contains(ip("127.0.0.1")) && !trusted.contains(ip("127.0.0.2")));
        assert!(trusted.contains(ip("fd12::1")) && !trusted.contains(ip("fe80::1")));
        assert!(trusted.contains(ip("::ffff:10.1.2.3")), "an IPv4-mapped peer is its IPv4 address");
        assert!(TrustedProxies::parse(&["0.0.0.0/0".into()]).unwrap().contains(ip("203.0.113.9")));
        for bad in ["lab-proxy", "10.0.0.0/33", "10.0.0.0/x", ""] {
            let error = TrustedProxies::parse(&[bad.into()]).unwrap_err();
            assert!(error.contains("trusted_proxies") && error.contains(bad), "{error}");
        }
    }

    #[test]
    fn a_trusted_proxy_names_the_client_and_others_do_not() {
        let trusted = TrustedProxies::parse(&["127.0.0.1".into(), "10.0.0.0/8".into()]).unwrap();
        let from = |peer: &str, xff: &[&str]| trusted.client(ip(peer), &headers(xff));
        let client = |text: &str| Client { ip: ip(text), vouched: true };
        let unknown = |text: &str| Client { ip: ip(text), vouched: false };
        assert_eq!(from("127.0.0.1", &["203.0.113.9"]), client("203.0.113.9"));
        // The nearest untrusted hop: an address the client wrote itself further left is not believed.
        assert_eq!(from("127.0.0.1", &["1.2.3.4, 203.0.113.9, 10.0.0.7"]), client("203.0.113.9"));
        assert_eq!(from("127.0.0.1", &["1.2.3.4", "203.0.113.9"]), client("203.0.113.9"), "headers in order");
        assert_eq!(from("127.0.0.1", &["10.0.0.2"]), client("10.0.0.2"), "only proxies: the farthest");
        assert_eq!(from("127.0.0.1", &[]), unknown("127.0.0.1"), "no client named: not the proxy's own");
        assert_eq!(from("127.0.0.1", &[""]), unknown("127.0.0.1"), "an empty header names no one");
        let garbled = from("127.0.0.1", &["203.0.113.9, not-an-address"]);
        assert_eq!(garbled, unknown("127.0.0.1"));
        assert!(!garbled.is_local());
        let untrusted = from("192.0.2.1", &["127.0.0.1"]);
        assert_eq!(untrusted, unknown("192.0.2.1"));
        assert!(!untrusted.is_local());
    }

    #[test]
    fn a_request_forwarded_by_an_unknown_proxy_on_this_machine_is_not_local() {
        let none = TrustedProxies::default();
        assert!(none.client(ip("127.0.0.1"), &headers(&[])).is_local());
        assert!(!none.client(ip("127.0.0.1"), &headers(&["203.0.113.9"])).is_local());
        let mut forwarded = HeaderMap::new();
        forwarded.insert("forwarded", "for=203.0.113.9".parse().unwrap());
        assert!(!none.client(ip("127.0.0.1"), &forwarded).is_local());
        let trusted = TrustedProxies::parse(&["127.0.0.1".into()]).unwrap();
        assert!(!trusted.client(ip("127.0.0.1"), &headers(&["203.0.113.9"])).is_local());
        assert!(trusted.client(ip("127.0.0.1"), &headers(&["127.0.0.1"])).is_local(), "forwarded for this machine");
    }

    #[test]
    fn behind_a_trusted_proxy_only_its_x_forwarded_for_makes_a_request_local() {
        let trusted = TrustedProxies::parse(&["127.0.0.1".into()]).unwrap();
        let local = |pairs: &[(&'static str, &'static str)]| {
            let mut map = HeaderMap::new();
            for (name, value) in pairs {
                map.append(*name, value.parse().unwrap());
            }
            trusted.client(ip("127.0.0.1"), &map).is_local()
        };
        assert!(!local(&[]), "the proxy named no client");
        assert!(!local(&[("x-forwarded-for", "")]));
        assert!(!local(&[("x-forwarded-for", " , ")]));
        assert!(!local(&[("x-real-ip", "127.0.0.1")]), "X-Real-IP is not read");
        assert!(!local(&[("forwarded", "for=127.0.0.1")]), "Forwarded is not read");
        assert!(!local(&[("x-real-ip", "203.0.113.9")]));
        assert!(local(&[("x-forwarded-for", "127.0.0.1"), ("x-real-ip", "127.0.0.1")]), "nginx sends both");
        assert!(!local(&[("x-forwarded-for", "203.0.113.9"), ("x-real-ip", "127.0.0.1")]), "XFF decides");
    }
}
