//! The flags of deliveries, resolved: the webhook secret, the allow-list of callback
//! URLs, and how often a delivery is tried. The PACS is `--dicomweb-url`
//! ([`crate::service::Config::dicomweb_url`]), which DICOMweb imports share.

use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::prelude::{Engine, BASE64_STANDARD};
use reqwest::Url;

/// Attempts of one delivery before it fails: with the backoff below, 16 attempts span
/// about an hour and a half.
pub const DEFAULT_ATTEMPTS: u32 = 16;
/// The wait before the first retry; each next one doubles it.
pub const BACKOFF_FIRST: Duration = Duration::from_secs(1);
/// The longest wait between two attempts.
pub const BACKOFF_MAX: Duration = Duration::from_secs(900);
/// The sizes Standard Webhooks allows a signing secret.
const SECRET_BYTES: std::ops::RangeInclusive<usize> = 24..=64;

/// `ablation-planner serve` flags of deliveries (flattened into the serve flags).
#[derive(Debug, Clone, clap::Args)]
pub struct DeliveryArgs {
    /// A file holding the webhook signing secret as Standard Webhooks writes it:
    /// `whsec_` and the base64 of 24 to 64 random bytes. Needed with `--webhook-allow`.
    #[arg(long, env = "ABLATION_WEBHOOK_SECRET_FILE")]
    pub webhook_secret_file: Option<PathBuf>,
    /// A URL prefix that job callbacks may go to (repeat the flag or separate with commas),
    /// matched by scheme, host, port and then path, so that `https://a.example` admits no
    /// `https://a.example.evil.net`. None by default: a job with a `callback` is refused,
    /// so the service cannot be aimed at the hospital's internal hosts.
    #[arg(long, env = "ABLATION_WEBHOOK_ALLOW", value_delimiter = ',')]
    pub webhook_allow: Vec<String>,
    /// Attempts of one delivery before it is `failed`; retries wait 1 s, doubling up to
    /// 15 min.
    #[arg(long, env = "ABLATION_DELIVERY_ATTEMPTS", default_value_t = DEFAULT_ATTEMPTS)]
    pub delivery_attempts: u32,
}

/// A webhook signing secret (the bytes after `whsec_`); never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(Vec<u8>);

impl Secret {
    /// Reads `whsec_<base64>` (surrounding whitespace ignored).
    pub fn parse(text: &str) -> Result<Secret, String> {
        let b64 = text
            .trim()
            .strip_prefix("whsec_")
            .ok_or("a webhook secret starts with whsec_")?;
        let bytes = BASE64_STANDARD
            .decode(b64)
            .map_err(|e| format!("the webhook secret after whsec_ is not base64: {e}"))?;
        if !SECRET_BYTES.contains(&bytes.len()) {
            return Err(format!(
                "the webhook secret holds {} bytes; Standard Webhooks wants 24 to 64",
                bytes.len()
            ));
        }
        Ok(Secret(bytes))
    }

    pub fn read(path: &Path) -> Result<Secret, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("--webhook-secret-file {}: {e}", path.display()))?;
        Secret::parse(&text).map_err(|e| format!("--webhook-secret-file {}: {e}", path.display()))
    }

    pub fn bytes(&self) -> &[u8] {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(..)")
    }
}

/// One `--webhook-allow` prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Prefix(Url);

impl Prefix {
    pub fn parse(s: &str) -> Result<Prefix, String> {
        let u = web_url(s.trim()).map_err(|e| format!("--webhook-allow {s:?}: {e}"))?;
        if u.query().is_some() || u.fragment().is_some() {
            return Err(format!(
                "--webhook-allow {s:?}: a prefix has no query or fragment"
            ));
        }
        Ok(Prefix(u))
    }

    /// Whether `url` lies under this prefix: the same scheme, host and port, and a path
    /// that continues this one's at a segment boundary.
    pub fn admits(&self, url: &Url) -> bool {
        let p = &self.0;
        if p.scheme() != url.scheme()
            || p.host_str() != url.host_str()
            || p.port_or_known_default() != url.port_or_known_default()
        {
            return false;
        }
        let (pp, up) = (p.path(), url.path());
        if pp.ends_with('/') {
            up.starts_with(pp)
        } else {
            up == pp
                || up
                    .strip_prefix(pp)
                    .is_some_and(|rest| rest.starts_with('/'))
        }
    }
}

impl std::fmt::Display for Prefix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0.as_str())
    }
}

/// An absolute `http`/`https` URL with a host and no user name or password.
pub fn web_url(s: &str) -> Result<Url, String> {
    let u = Url::parse(s).map_err(|e| format!("not an absolute URL: {e}"))?;
    if !matches!(u.scheme(), "http" | "https") {
        return Err(format!(
            "the scheme must be http or https, not {}",
            u.scheme()
        ));
    }
    if u.host_str().is_none_or(str::is_empty) {
        return Err("the URL names no host".into());
    }
    if !u.username().is_empty() || u.password().is_some() {
        return Err("the URL must not carry a user name or password".into());
    }
    Ok(u)
}

/// Deliveries as configured.
#[derive(Debug, Clone)]
pub struct DeliveryConfig {
    /// What webhooks are signed with; None: callbacks are refused.
    pub secret: Option<Secret>,
    /// The prefixes callback URLs must lie under; empty: callbacks are refused.
    pub webhook_allow: Vec<Prefix>,
    /// Attempts of one delivery before it fails (at least 1).
    pub attempts: u32,
    /// The wait before the first retry, doubled for each next one up to `backoff_max`.
    pub backoff_first: Duration,
    pub backoff_max: Duration,
}

impl Default for DeliveryConfig {
    fn default() -> Self {
        DeliveryConfig {
            secret: None,
            webhook_allow: Vec::new(),
            attempts: DEFAULT_ATTEMPTS,
            backoff_first: BACKOFF_FIRST,
            backoff_max: BACKOFF_MAX,
        }
    }
}

impl DeliveryConfig {
    /// The wait after failed attempt number `attempt` (1-based).
    pub fn backoff(&self, attempt: u32) -> Duration {
        let doublings = attempt.saturating_sub(1).min(30);
        self.backoff_first
            .saturating_mul(1 << doublings)
            .min(self.backoff_max)
    }
}

impl TryFrom<&DeliveryArgs> for DeliveryConfig {
    type Error = String;

    fn try_from(a: &DeliveryArgs) -> Result<DeliveryConfig, String> {
        let secret = a
            .webhook_secret_file
            .as_deref()
            .map(Secret::read)
            .transpose()?;
        let webhook_allow = a
            .webhook_allow
            .iter()
            .filter(|s| !s.trim().is_empty())
            .map(|s| Prefix::parse(s))
            .collect::<Result<Vec<_>, _>>()?;
        if !webhook_allow.is_empty() && secret.is_none() {
            return Err(
                "--webhook-allow needs --webhook-secret-file: webhooks are always signed".into(),
            );
        }
        if a.delivery_attempts == 0 {
            return Err("--delivery-attempts must be at least 1".into());
        }
        Ok(DeliveryConfig {
            secret,
            webhook_allow,
            attempts: a.delivery_attempts,
            ..DeliveryConfig::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn url(s: &str) -> Url {
        Url::parse(s).unwrap()
    }

    #[test]
    fn prefixes_match_by_component_not_by_text() {
        let p = Prefix::parse("https://tps.example/hooks").unwrap();
        assert!(p.admits(&url("https://tps.example/hooks")));
        assert!(p.admits(&url("https://tps.example/hooks/ablation?x=1")));
        assert!(p.admits(&url("https://TPS.example:443/hooks/a")));
        for bad in [
            "https://tps.example/hooksmith",
            "https://tps.example.evil.net/hooks",
            "http://tps.example/hooks",
            "https://tps.example:8443/hooks",
            "https://evil.net/hooks",
        ] {
            assert!(!p.admits(&url(bad)), "{bad}");
        }
        let root = Prefix::parse("http://127.0.0.1:9000/").unwrap();
        assert!(root.admits(&url("http://127.0.0.1:9000/any/path")));
        assert!(!root.admits(&url("http://127.0.0.1:9001/")));
        assert!(Prefix::parse("ftp://tps.example/").is_err());
        assert!(Prefix::parse("https://tps.example/?a=1").is_err());
        assert!(web_url("https://user:pw@tps.example/").is_err());
        assert!(web_url("/relative").is_err());
    }

    #[test]
    fn secrets_are_whsec_base64_of_24_to_64_bytes() {
        let s = Secret::parse(" whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw \n").unwrap();
        assert_eq!(s.bytes().len(), 24);
        assert_eq!(format!("{s:?}"), "Secret(..)");
        assert!(Secret::parse("MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw").is_err());
        assert!(Secret::parse("whsec_not base64!").is_err());
        assert!(Secret::parse("whsec_c2hvcnQ=").is_err());
    }

    #[test]
    fn backoff_doubles_from_a_second_up_to_its_cap() {
        let c = DeliveryConfig::default();
        let waits: Vec<u64> = (1..=12).map(|n| c.backoff(n).as_secs()).collect();
        assert_eq!(waits, [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 900, 900]);
        // The default attempts span more than an hour (SPEC 8: at least 8 over an hour).
        let total: u64 = (1..c.attempts).map(|n| c.backoff(n).as_secs()).sum();
        assert!(c.attempts >= 8 && total >= 3600, "{total}");
        assert_eq!(c.backoff(u32::MAX), BACKOFF_MAX);
    }
}
