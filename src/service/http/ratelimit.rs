//! Who a request counts against, and the rate limit itself: `governor`'s keyed GCRA
//! limiter (a token bucket of `--rate-limit` a second, burst as many), one bucket per API
//! key and, for callers without a valid key, one per client address.
//!
//! The client address is the socket's peer unless that peer is a `--trusted-proxy`: then
//! it is the right-most address of `X-Forwarded-For` that is not itself a trusted proxy
//! (the left part of the header is whatever the client chose to send, the right part what
//! our own proxies appended). Without a trusted proxy the header is ignored, so a client
//! cannot pick its own bucket.

use std::net::IpAddr;
use std::num::NonZeroU32;
use std::sync::Mutex;
use std::time::Duration;

use axum::http::HeaderMap;
use governor::clock::{Clock, DefaultClock, Reference};
use governor::middleware::NoOpMiddleware;
use governor::state::keyed::DashMapStateStore;
use governor::{Quota, RateLimiter};
use ipnet::IpNet;

use crate::service::lock;

/// Whose tokens a request takes.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Bucket {
    Key(String),
    Ip(Option<IpAddr>),
    /// Every new client address once the map holds [`MAX_BUCKETS`] live ones: the map
    /// does not grow past its bound, and a flood of fresh addresses shares one bucket.
    Overflow,
}

/// Buckets kept before new client addresses share [`Bucket::Overflow`].
pub const MAX_BUCKETS: usize = 10_000;
/// How often a full map is swept (from the request path).
const SWEEP_EVERY_FULL: Duration = Duration::from_secs(1);
/// How often the map is swept on the timer ([`Limiter::sweep`]).
pub const SWEEP_EVERY: Duration = Duration::from_secs(60);

/// The keyed limiter (generic over the clock so that tests can move time by hand).
pub struct Limiter<C: Clock = DefaultClock> {
    pub per_s: u32,
    buckets: RateLimiter<Bucket, DashMapStateStore<Bucket>, C, NoOpMiddleware<C::Instant>>,
    /// When a full map was last swept: at most once a second, not on every request.
    swept: Mutex<Option<C::Instant>>,
}

impl Limiter {
    pub fn new(per_s: u32) -> Limiter {
        Limiter::with_clock(per_s, DefaultClock::default())
    }
}

impl<C: Clock> Limiter<C> {
    pub fn with_clock(per_s: u32, clock: C) -> Limiter<C> {
        let n = NonZeroU32::new(per_s).unwrap_or(NonZeroU32::MIN);
        Limiter {
            per_s: n.get(),
            buckets: RateLimiter::dashmap_with_clock(Quota::per_second(n), clock),
            swept: Mutex::new(None),
        }
    }

    /// Takes a token from `b`'s bucket, or says how many whole seconds (>= 1) to wait
    /// until one is there. While the map holds [`MAX_BUCKETS`] live buckets (a sweep at
    /// most once a second finds none to drop), client addresses count against
    /// [`Bucket::Overflow`]; keys are few (a configured list), so they always get their own.
    pub fn take(&self, b: Bucket) -> Result<(), u64> {
        let b = match b {
            Bucket::Ip(_) if self.buckets.len() >= MAX_BUCKETS => {
                let now = self.buckets.clock().now();
                let mut swept = lock(&self.swept);
                let due =
                    swept.is_none_or(|t| Duration::from(now.duration_since(t)) >= SWEEP_EVERY_FULL);
                if due {
                    *swept = Some(now);
                    drop(swept);
                    self.sweep();
                }
                if self.buckets.len() >= MAX_BUCKETS {
                    Bucket::Overflow
                } else {
                    b
                }
            }
            b => b,
        };
        self.buckets.check_key(&b).map_err(|not_until| {
            let wait = not_until.wait_time_from(self.buckets.clock().now());
            (wait.as_secs_f64().ceil() as u64).max(1)
        })
    }

    /// Drops the buckets that are full again (indistinguishable from new ones) and gives
    /// their memory back; run on a timer and when the map is full.
    pub fn sweep(&self) {
        self.buckets.retain_recent();
        self.buckets.shrink_to_fit();
    }

    /// Live buckets.
    pub fn len(&self) -> usize {
        self.buckets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buckets.is_empty()
    }
}

/// The `--trusted-proxy` networks.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TrustedProxies(Vec<IpNet>);

impl TrustedProxies {
    pub fn new(nets: Vec<IpNet>) -> TrustedProxies {
        TrustedProxies(nets)
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    fn trusts(&self, ip: IpAddr) -> bool {
        // An IPv4 peer may arrive as ::ffff:a.b.c.d on a dual-stack socket.
        let ip = ip.to_canonical();
        self.0.iter().any(|n| n.contains(&ip))
    }

    /// The client address of a request from `peer` with `headers` (see the module's
    /// comment). All hops trusted: the left-most; a hop that is no address ends the walk at
    /// the last trusted one, which is then the client.
    pub fn client(&self, peer: Option<IpAddr>, headers: &HeaderMap) -> Option<IpAddr> {
        let mut client = peer?;
        if !self.trusts(client) {
            return Some(client);
        }
        let hops: Vec<&str> = headers
            .get_all("x-forwarded-for")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .collect();
        for hop in hops.iter().rev() {
            let Ok(ip) = hop.trim().parse::<IpAddr>() else {
                break;
            };
            client = ip;
            if !self.trusts(ip) {
                break;
            }
        }
        Some(client)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use governor::clock::FakeRelativeClock;

    #[test]
    fn a_bucket_allows_its_burst_then_refills_at_the_rate() {
        let clock = FakeRelativeClock::default();
        let l = Limiter::with_clock(3, clock.clone());
        let k = || Bucket::Key("a".into());
        for _ in 0..3 {
            assert_eq!(l.take(k()), Ok(()));
        }
        assert_eq!(l.take(k()), Err(1));
        // Another bucket is untouched.
        assert_eq!(l.take(Bucket::Ip(None)), Ok(()));
        // A third of a second later one token is back.
        clock.advance(Duration::from_millis(340));
        assert_eq!(l.take(k()), Ok(()));
        assert_eq!(l.take(k()), Err(1));
        // Once every bucket is full again the sweep drops them all.
        clock.advance(Duration::from_secs(2));
        l.sweep();
        assert!(l.is_empty());
    }

    #[test]
    fn the_map_stops_growing_at_its_bound() {
        let clock = FakeRelativeClock::default();
        let l = Limiter::with_clock(1, clock.clone());
        for i in 0..MAX_BUCKETS as u32 + 50 {
            let ip = IpAddr::from(i.to_be_bytes());
            let _ = l.take(Bucket::Ip(Some(ip)));
        }
        // The first MAX_BUCKETS addresses have their own; the rest shared the overflow one
        // (which refused all but the first of them).
        assert_eq!(l.len(), MAX_BUCKETS + 1);
        let late = IpAddr::from([203, 0, 113, 9]);
        assert_eq!(l.take(Bucket::Ip(Some(late))), Err(1));
        // Keys still get their own bucket.
        assert_eq!(l.take(Bucket::Key("robot".into())), Ok(()));
        // Once the buckets have refilled the sweep makes room again.
        clock.advance(Duration::from_secs(2));
        assert_eq!(l.take(Bucket::Ip(Some(late))), Ok(()));
        assert!(l.len() < MAX_BUCKETS);
    }

    fn xff(v: &[&str]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for s in v {
            h.append("x-forwarded-for", s.parse().unwrap());
        }
        h
    }

    #[test]
    fn the_client_is_the_right_most_untrusted_hop_behind_a_trusted_proxy() {
        let ip = |s: &str| s.parse::<IpAddr>().ok();
        let t = TrustedProxies::new(vec![
            "10.0.0.0/8".parse().unwrap(),
            "192.0.2.7/32".parse().unwrap(),
        ]);
        // Untrusted peer: the header is the client's own word, ignored.
        assert_eq!(
            t.client(ip("198.51.100.1"), &xff(&["1.2.3.4"])),
            ip("198.51.100.1")
        );
        // Trusted peer: the hops it and our other proxies appended are skipped.
        let h = xff(&["6.6.6.6, 1.2.3.4, 10.1.1.1"]);
        assert_eq!(t.client(ip("192.0.2.7"), &h), ip("1.2.3.4"));
        // Several header lines read as one list, in order.
        let h = xff(&["6.6.6.6", "1.2.3.4", "10.1.1.1"]);
        assert_eq!(t.client(ip("10.9.9.9"), &h), ip("1.2.3.4"));
        // No header: the proxy itself.
        assert_eq!(t.client(ip("10.0.0.1"), &xff(&[])), ip("10.0.0.1"));
        // All hops trusted: the left-most; garbage ends the walk at the last trusted hop.
        assert_eq!(
            t.client(ip("10.0.0.1"), &xff(&["10.0.0.3, 10.0.0.2"])),
            ip("10.0.0.3")
        );
        assert_eq!(
            t.client(ip("10.0.0.1"), &xff(&["1.2.3.4, junk, 10.0.0.2"])),
            ip("10.0.0.2")
        );
        // An IPv4-mapped IPv6 peer is the IPv4 address.
        assert_eq!(
            t.client(ip("::ffff:10.0.0.1"), &xff(&["1.2.3.4"])),
            ip("1.2.3.4")
        );
    }
}
