//! API keys and their scopes: the keys file (`--api-keys-file`), the single `--api-key`,
//! and the lookup of a presented key by its SHA-256 digest in constant time.
//!
//! The file holds one key a line, `name:scope:sha256-hex-of-key`; `#` starts a comment
//! and blank lines are skipped. Only digests are stored, so the file leaks no key.

use std::fmt;
use std::path::Path;

use sha2::{Digest, Sha256};

/// What a key may do. Ordered: each scope allows what the ones before it allow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Scope {
    /// GET and HEAD.
    Read,
    /// Read, plus submitting and cancelling its own jobs, creating, stepping and deleting
    /// its own sessions, imports and simulations.
    Submit,
    /// Everything: other keys' jobs and sessions, and the audit log.
    Admin,
}

impl Scope {
    pub fn parse(s: &str) -> Option<Scope> {
        match s {
            "read" => Some(Scope::Read),
            "submit" => Some(Scope::Submit),
            "admin" => Some(Scope::Admin),
            _ => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Submit => "submit",
            Scope::Admin => "admin",
        }
    }
}

/// One configured key: its name (recorded as `submitted_by` and in the audit log), its
/// scope and the SHA-256 digest of the key itself.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey {
    pub name: String,
    pub scope: Scope,
    digest: [u8; 32],
}

impl fmt::Debug for ApiKey {
    // The digest stays out of logs.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ApiKey")
            .field("name", &self.name)
            .field("scope", &self.scope)
            .finish_non_exhaustive()
    }
}

impl ApiKey {
    /// A key from the key itself (the `--api-key` flag, tests).
    pub fn from_secret(name: &str, scope: Scope, secret: &str) -> ApiKey {
        ApiKey {
            name: name.to_string(),
            scope,
            digest: sha256(secret.as_bytes()),
        }
    }
}

/// The name `--api-key` is known by.
pub const SINGLE_KEY_NAME: &str = "admin";

fn sha256(b: &[u8]) -> [u8; 32] {
    let mut out = [0u8; 32];
    out.copy_from_slice(&Sha256::digest(b));
    out
}

/// Equal without an early exit, so that the time taken does not tell how many leading
/// bytes matched.
fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // black_box keeps the compiler from turning the fold back into a short-circuit.
    std::hint::black_box(diff) == 0
}

fn valid_name(n: &str) -> bool {
    !n.is_empty()
        && n.len() <= 64
        && n.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-@".contains(&b))
}

fn parse_hex32(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// Parses the text of a keys file; an error names the line (1-based) and what is wrong.
pub fn parse_keys(text: &str) -> Result<Vec<ApiKey>, String> {
    let mut keys: Vec<ApiKey> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let parts: Vec<&str> = line.split(':').map(str::trim).collect();
        let [name, scope, hex] = parts[..] else {
            return Err(format!(
                "line {n}: expected name:scope:sha256-hex-of-key, got {} field(s)",
                parts.len()
            ));
        };
        if !valid_name(name) {
            return Err(format!(
                "line {n}: the name {name:?} must be 1 to 64 of A-Z a-z 0-9 . _ - @"
            ));
        }
        let scope = Scope::parse(scope)
            .ok_or_else(|| format!("line {n}: unknown scope {scope:?} (read, submit or admin)"))?;
        let digest = parse_hex32(hex).ok_or_else(|| {
            format!(
                "line {n}: the digest must be 64 hex digits (printf %s KEY | sha256sum), got {} characters",
                hex.len()
            )
        })?;
        if keys.iter().any(|k| k.name == name) {
            return Err(format!("line {n}: the name {name:?} is used twice"));
        }
        if keys.iter().any(|k| k.digest == digest) {
            return Err(format!(
                "line {n}: the same key is listed twice (names must tell keys apart)"
            ));
        }
        keys.push(ApiKey {
            name: name.to_string(),
            scope,
            digest,
        });
    }
    Ok(keys)
}

/// Reads and parses a keys file.
pub fn read_keys_file(path: &Path) -> Result<Vec<ApiKey>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("--api-keys-file {}: {e}", path.display()))?;
    parse_keys(&text).map_err(|e| format!("--api-keys-file {}: {e}", path.display()))
}

/// The configured keys. Empty: the service is open (no key is asked for).
#[derive(Debug, Clone, Default)]
pub struct KeyRing {
    keys: Vec<ApiKey>,
}

impl KeyRing {
    /// The keys of the file plus `--api-key` as an admin key named `admin`.
    pub fn new(file: &[ApiKey], single: Option<&str>) -> Result<KeyRing, String> {
        let mut keys = file.to_vec();
        if let Some(secret) = single {
            let k = ApiKey::from_secret(SINGLE_KEY_NAME, Scope::Admin, secret);
            if keys.iter().any(|f| f.name == k.name) {
                return Err(format!(
                    "the keys file names a key {SINGLE_KEY_NAME:?}, the name --api-key is known by"
                ));
            }
            if keys.iter().any(|f| f.digest == k.digest) {
                return Err("--api-key is also in the keys file".into());
            }
            keys.push(k);
        }
        Ok(KeyRing { keys })
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The key whose digest matches `secret`'s. Every configured digest is compared, in
    /// constant time, whatever matches.
    pub fn identify(&self, secret: &str) -> Option<&ApiKey> {
        let d = sha256(secret.as_bytes());
        let mut found = None;
        for k in &self.keys {
            if constant_time_eq(&k.digest, &d) {
                found = Some(k);
            }
        }
        found
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEX_ABC: &str = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad";

    #[test]
    fn a_keys_file_parses_with_comments_and_blank_lines() {
        let text = format!(
            "# clinic keys\n\nrobot-1:submit:{HEX_ABC}\n  viewer : read : {}  # the wall screen\n",
            "00".repeat(32)
        );
        let keys = parse_keys(&text).unwrap();
        assert_eq!(keys.len(), 2);
        assert_eq!(keys[0].name, "robot-1");
        assert_eq!(keys[0].scope, Scope::Submit);
        assert_eq!(keys[1].name, "viewer");
        assert_eq!(keys[1].scope, Scope::Read);
        let ring = KeyRing::new(&keys, Some("root")).unwrap();
        // sha256("abc") is HEX_ABC.
        assert_eq!(
            ring.identify("abc").map(|k| k.name.as_str()),
            Some("robot-1")
        );
        assert_eq!(
            ring.identify("root").map(|k| (k.name.as_str(), k.scope)),
            Some(("admin", Scope::Admin))
        );
        assert!(ring.identify("abd").is_none());
        assert!(ring.identify("").is_none());
    }

    #[test]
    fn a_malformed_line_is_an_error_naming_its_number() {
        let cases = [
            (format!("a:read:{HEX_ABC}\nb:read\n"), "line 2:"),
            (format!("\n# x\na:write:{HEX_ABC}"), "line 3: unknown scope"),
            ("a:read:abc\n".to_string(), "line 1: the digest"),
            (
                format!("a:read:{}\n", "zz".repeat(32)),
                "line 1: the digest",
            ),
            (format!("bad name:read:{HEX_ABC}\n"), "line 1: the name"),
            (format!(":read:{HEX_ABC}\n"), "line 1: the name"),
            (
                format!("a:read:{HEX_ABC}\na:admin:{}\n", "11".repeat(32)),
                "line 2: the name \"a\" is used twice",
            ),
            (
                format!("a:read:{HEX_ABC}\nb:admin:{}\n", HEX_ABC.to_uppercase()),
                "line 2: the same key",
            ),
            (format!("a:read:{HEX_ABC}:extra\n"), "line 1: expected"),
        ];
        for (text, want) in cases {
            let err = parse_keys(&text).unwrap_err();
            assert!(err.starts_with(want), "{text:?}: {err}");
        }
    }

    #[test]
    fn the_single_key_is_an_admin_named_admin_and_may_not_clash() {
        let file = parse_keys(&format!("admin:read:{HEX_ABC}\n")).unwrap();
        assert!(KeyRing::new(&file, Some("x")).is_err());
        let file = parse_keys(&format!("ops:read:{HEX_ABC}\n")).unwrap();
        assert!(KeyRing::new(&file, Some("abc")).is_err());
        assert!(KeyRing::new(&[], None).unwrap().is_empty());
    }

    #[test]
    fn scopes_are_ordered() {
        assert!(Scope::Read < Scope::Submit && Scope::Submit < Scope::Admin);
        for s in [Scope::Read, Scope::Submit, Scope::Admin] {
            assert_eq!(Scope::parse(s.as_str()), Some(s));
        }
    }
}
