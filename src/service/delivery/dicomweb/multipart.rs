//! `multipart/related` (RFC 2387 over RFC 2046's framing), the envelope of DICOMweb's
//! STOW-RS requests and WADO-RS answers: bodies separated by `--boundary` lines, each with
//! its own headers. Small and strict on purpose: the answer comes from another system, so
//! every length is taken from the bytes actually there and nothing is allocated from a
//! header's claim. A crate for `multipart/form-data` (multer, axum's) expects
//! `Content-Disposition` names that DICOMweb parts do not have.

/// One body part: its headers (names lower-cased, values trimmed) and its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Part {
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Part {
    /// The first value of header `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }
}

/// The media type of a `Content-Type` value (lower case, without parameters).
pub fn media_type(content_type: &str) -> String {
    content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// Parameter `name` of a `Content-Type` value (`boundary`, `type`), unquoted. Quotes may
/// hold `;` (a quoted boundary may contain any of RFC 2046's `bchars`).
pub fn parameter(content_type: &str, name: &str) -> Option<String> {
    let mut rest = content_type.split_once(';')?.1;
    loop {
        rest = rest.trim_start_matches([' ', '\t', ';']);
        if rest.is_empty() {
            return None;
        }
        let (key, after) = rest.split_once('=')?;
        let after = after.trim_start();
        let (value, next) = if let Some(q) = after.strip_prefix('"') {
            let mut out = String::new();
            let mut chars = q.char_indices();
            let mut end = None;
            while let Some((i, c)) = chars.next() {
                match c {
                    '\\' => {
                        if let Some((_, e)) = chars.next() {
                            out.push(e);
                        }
                    }
                    '"' => {
                        end = Some(i + 1);
                        break;
                    }
                    c => out.push(c),
                }
            }
            (out, &q[end?..])
        } else {
            let end = after.find(';').unwrap_or(after.len());
            (after[..end].trim().to_string(), &after[end..])
        };
        if key.trim().eq_ignore_ascii_case(name) {
            return Some(value);
        }
        rest = next;
    }
}

/// Why a body is not the multipart message its `Content-Type` says.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct MultipartError(pub String);

fn bad(m: impl Into<String>) -> MultipartError {
    MultipartError(m.into())
}

/// RFC 2046: 1 to 70 characters of `bchars`, not ending in a space.
fn check_boundary(b: &str) -> Result<(), MultipartError> {
    let ok = |c: char| c.is_ascii_alphanumeric() || "'()+_,-./:=? ".contains(c);
    if b.is_empty() || b.len() > 70 || b.ends_with(' ') || !b.chars().all(ok) {
        return Err(bad(format!(
            "the boundary {b:?} is not a valid MIME boundary"
        )));
    }
    Ok(())
}

fn find(hay: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    if needle.is_empty() || from > hay.len() {
        return None;
    }
    // Jump from one occurrence of the first byte to the next: a part's body rarely holds it.
    let (first, rest) = (needle[0], &needle[1..]);
    let mut i = from;
    while i + needle.len() <= hay.len() {
        let p = hay[i..=hay.len() - needle.len()]
            .iter()
            .position(|&c| c == first)?;
        let at = i + p;
        if &hay[at + 1..at + needle.len()] == rest {
            return Some(at);
        }
        i = at + 1;
    }
    None
}

/// The parts of `body`, a `multipart/*` message whose `Content-Type` is `content_type`.
/// Lines end in CRLF; a bare LF is accepted too (some servers write one), the preamble
/// before the first boundary and the epilogue after the closing one are ignored. A message
/// without its closing boundary is refused: it was cut short.
pub fn parse(content_type: &str, body: &[u8]) -> Result<Vec<Part>, MultipartError> {
    let mt = media_type(content_type);
    if !mt.starts_with("multipart/") {
        return Err(bad(format!(
            "the answer is {:?}, not multipart/related",
            if mt.is_empty() { "untyped" } else { &mt }
        )));
    }
    let boundary = parameter(content_type, "boundary")
        .ok_or_else(|| bad("the multipart Content-Type names no boundary"))?;
    check_boundary(&boundary)?;
    let delim = format!("--{boundary}").into_bytes();
    // The first delimiter: at the very start, or after a line break.
    let mut at = if body.starts_with(&delim) {
        0
    } else {
        let mut lf = delim.clone();
        lf.insert(0, b'\n');
        find(body, &lf, 0)
            .map(|p| p + 1)
            .ok_or_else(|| bad("no part: the boundary never occurs in the answer"))?
    };
    let mut marker = delim.clone();
    marker.insert(0, b'\n');
    let mut parts = Vec::new();
    loop {
        let after = at + delim.len();
        let tail = &body[after..];
        if tail.starts_with(b"--") {
            return Ok(parts);
        }
        // Transport padding (spaces, tabs) and the line break after the delimiter.
        let pad = tail
            .iter()
            .take_while(|c| **c == b' ' || **c == b'\t')
            .count();
        let start = after
            + pad
            + match &tail[pad..] {
                [b'\r', b'\n', ..] => 2,
                [b'\n', ..] => 1,
                _ => return Err(bad("a boundary line does not end in a line break")),
            };
        let next = find(body, &marker, start)
            .ok_or_else(|| bad("the answer ends inside a part (no closing boundary)"))?;
        // The line break before the next delimiter belongs to the delimiter.
        let end = if next > start && body[next - 1] == b'\r' {
            next - 1
        } else {
            next
        };
        parts.push(part(&body[start..end.max(start)])?);
        at = next + 1;
    }
}

/// One part: headers up to the first empty line, then the body.
fn part(raw: &[u8]) -> Result<Part, MultipartError> {
    let mut headers = Vec::new();
    let mut pos = 0;
    loop {
        // A part may be headers alone, or nothing at all (RFC 2046: the body is optional).
        let eol = find(raw, b"\n", pos).unwrap_or(raw.len());
        let line = &raw[pos..eol];
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        pos = (eol + 1).min(raw.len());
        if line.is_empty() {
            break;
        }
        let text = std::str::from_utf8(line).map_err(|_| bad("a part header is not text"))?;
        let (k, v) = text
            .split_once(':')
            .ok_or_else(|| bad(format!("a part header without a colon: {text:?}")))?;
        headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
    }
    Ok(Part {
        headers,
        body: raw[pos..].to_vec(),
    })
}

/// A `multipart/related; type="<part_type>"` body of `bodies` under `boundary`: each part
/// with its `Content-Type`, CRLF line ends. The caller picks a boundary none of the bodies
/// contains ([`boundary_for`]).
pub fn write(boundary: &str, part_type: &str, bodies: &[Vec<u8>]) -> Vec<u8> {
    let size: usize = bodies.iter().map(|b| b.len() + boundary.len() + 64).sum();
    let mut out = Vec::with_capacity(size + boundary.len() + 8);
    for b in bodies {
        out.extend_from_slice(
            format!("--{boundary}\r\nContent-Type: {part_type}\r\n\r\n").as_bytes(),
        );
        out.extend_from_slice(b);
        out.extend_from_slice(b"\r\n");
    }
    out.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    out
}

/// A fresh boundary that occurs in none of `bodies` (a random one almost never does; the
/// check makes it never).
pub fn boundary_for(bodies: &[Vec<u8>]) -> String {
    loop {
        let b = format!("ablation-{}", uuid::Uuid::new_v4().simple());
        if bodies.iter().all(|x| find(x, b.as_bytes(), 0).is_none()) {
            return b;
        }
    }
}

#[cfg(test)]
#[path = "multipart_tests.rs"]
mod tests;
