//! Opening one DICOM file from memory, with or without preamble and file meta, safely.
//!
//! dicom-rs allocates each element's value from the length its header claims, so a few
//! hundred hostile bytes could make it allocate gigabytes. Before handing the bytes over, a
//! walk over the element headers checks that every defined length fits in what is left of
//! the file. The parse itself runs with logging switched off (so that nothing read from the
//! file can reach the logs) and behind `catch_unwind`, so that no file can take the process
//! down.

use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry, VirtualVr};
use dicom_core::{Tag, VR};
use dicom_dictionary_std::StandardDataDictionary;
use dicom_object::file::ReadPreamble;
use dicom_object::{InMemDicomObject, OpenFileOptions};
use dicom_transfer_syntax_registry::entries;

use super::error::ImagingError;

const IMPLICIT_LE: &str = "1.2.840.10008.1.2";
const EXPLICIT_LE: &str = "1.2.840.10008.1.2.1";

/// Where the data set starts and how it is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// 128-byte preamble (or none), "DICM", file meta: dicom-rs reads the meta itself.
    WithMeta { at: usize },
    /// A bare data set (no preamble, no meta), explicit or implicit VR little endian.
    Bare { explicit: bool },
}

/// Whether these bytes look like a DICOM file (with or without file meta).
pub fn looks_like_dicom(b: &[u8]) -> bool {
    layout(b).is_some()
}

fn layout(b: &[u8]) -> Option<Layout> {
    if b.len() >= 132 && &b[128..132] == b"DICM" {
        return Some(Layout::WithMeta { at: 128 });
    }
    if b.len() >= 4 && &b[0..4] == b"DICM" {
        return Some(Layout::WithMeta { at: 0 });
    }
    // A bare data set starts with a group 0008 element (little endian): Specific Character
    // Set, Instance Creation Date, SOP Class UID...
    if b.len() >= 8 && b[0] == 0x08 && b[1] == 0x00 {
        let explicit = b[4].is_ascii_uppercase() && b[5].is_ascii_uppercase();
        return Some(Layout::Bare { explicit });
    }
    None
}

/// Every value representation of the standard.
const VRS: [&[u8; 2]; 34] = [
    b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FD", b"FL", b"IS", b"LO", b"LT", b"OB",
    b"OD", b"OF", b"OL", b"OV", b"OW", b"PN", b"SH", b"SL", b"SQ", b"SS", b"ST", b"SV", b"TM",
    b"UC", b"UI", b"UL", b"UN", b"UR", b"US", b"UT", b"UV",
];

fn u16le(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32le(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Checks that no element of a little-endian data set claims more bytes than remain, so that
/// whatever the parser allocates is bounded by the file's size. Sequences and items are
/// walked into. Stops early (and lets the parser judge) only at the end of the file or inside
/// an undefined-length UN element; returns where it stopped and the transfer syntax if it
/// walked a file meta group (`meta_only`).
fn check_lengths(
    b: &[u8],
    mut explicit: bool,
    meta_only: bool,
) -> Result<(usize, Option<String>), ImagingError> {
    let mut pos = 0usize;
    let mut ts = None;
    while pos + 8 <= b.len() {
        let (group, elem) = (u16le(b, pos), u16le(b, pos + 2));
        if meta_only && group != 0x0002 {
            break;
        }
        let mut is_seq = false;
        let (len, head) = if group == 0xFFFE {
            (u32le(b, pos + 4), 8)
        } else if explicit {
            let vr = [b[pos + 4], b[pos + 5]];
            if !VRS.contains(&&vr) {
                return Err(ImagingError::corrupt(format!(
                    "DICOM element ({group:04X},{elem:04X}) at byte {pos} has no valid value representation: the file is corrupt"
                )));
            }
            is_seq = &vr == b"SQ";
            let long = matches!(
                &vr,
                b"OB"
                    | b"OD"
                    | b"OF"
                    | b"OL"
                    | b"OV"
                    | b"OW"
                    | b"SQ"
                    | b"UC"
                    | b"UR"
                    | b"UT"
                    | b"UN"
                    | b"SV"
                    | b"UV"
            );
            if long {
                if pos + 12 > b.len() {
                    break;
                }
                let len = u32le(b, pos + 8);
                if &vr == b"UN" && len == u32::MAX {
                    // Implicit VR inside: beyond this walk.
                    break;
                }
                (len, 12)
            } else {
                (u32::from(u16le(b, pos + 6)), 8)
            }
        } else {
            (u32le(b, pos + 4), 8)
        };
        pos += head;
        let undefined = len == u32::MAX;
        let item = group == 0xFFFE && elem == 0xE000;
        // Implicit VR: the dictionary says which elements are sequences, as it tells the parser.
        let implicit_seq = !explicit
            && group != 0xFFFE
            && matches!(
                StandardDataDictionary
                    .by_tag(Tag(group, elem))
                    .map(|e| e.vr()),
                Some(VirtualVr::Exact(VR::SQ))
            );
        if undefined || item || is_seq || implicit_seq {
            // Contents follow inline and are walked in turn.
            continue;
        }
        if len as usize > b.len() - pos {
            return Err(ImagingError::corrupt(format!(
                "DICOM element ({group:04X},{elem:04X}) claims {len} bytes but only {} remain: the file is truncated or corrupt",
                b.len() - pos
            )));
        }
        if meta_only && (group, elem) == (0x0002, 0x0010) {
            let v = String::from_utf8_lossy(&b[pos..pos + len as usize]);
            ts = Some(v.trim_end_matches(['\0', ' ']).to_string());
            explicit = true;
        }
        pos += len as usize;
    }
    Ok((pos, ts))
}

/// Parses a DICOM file held in memory into its data set.
pub fn open(bytes: &[u8]) -> Result<InMemDicomObject, ImagingError> {
    let lay = layout(bytes).ok_or_else(|| ImagingError::unsupported("not a DICOM file"))?;
    match lay {
        Layout::WithMeta { at } => {
            let after = &bytes[at + 4..];
            let (meta_end, ts) = check_lengths(after, true, true)?;
            match ts.as_deref() {
                Some(IMPLICIT_LE) => {
                    check_lengths(&after[meta_end..], false, false)?;
                }
                Some(EXPLICIT_LE) => {
                    check_lengths(&after[meta_end..], true, false)?;
                }
                Some(other) => {
                    return Err(ImagingError::unsupported(format!(
                        "DICOM transfer syntax {other} is not read: an RT Structure Set is expected in implicit or explicit VR little endian"
                    )))
                }
                None => {
                    return Err(ImagingError::corrupt(
                        "DICOM file meta without a transfer syntax (0002,0010)",
                    ))
                }
            }
            guarded(|| {
                OpenFileOptions::new()
                    .read_preamble(ReadPreamble::Never)
                    .from_reader(&bytes[at..])
                    .map(|f| f.into_inner())
                    .map_err(|e| e.to_string())
            })
        }
        Layout::Bare { explicit } => {
            check_lengths(bytes, explicit, false)?;
            guarded(|| {
                let ts = if explicit {
                    entries::EXPLICIT_VR_LITTLE_ENDIAN.erased()
                } else {
                    entries::IMPLICIT_VR_LITTLE_ENDIAN.erased()
                };
                InMemDicomObject::read_dataset_with_ts(bytes, &ts).map_err(|e| e.to_string())
            })
        }
    }
}

/// Runs a parse with logging off and panics caught; its errors become a "corrupt file".
fn guarded(
    f: impl FnOnce() -> Result<InMemDicomObject, String> + std::panic::UnwindSafe,
) -> Result<InMemDicomObject, ImagingError> {
    let r = tracing::subscriber::with_default(tracing::subscriber::NoSubscriber::default(), || {
        std::panic::catch_unwind(f)
    });
    match r {
        Ok(Ok(obj)) => Ok(obj),
        Ok(Err(e)) => Err(ImagingError::corrupt(format!(
            "not a readable DICOM data set: {e}"
        ))),
        Err(_) => Err(ImagingError::corrupt(
            "not a readable DICOM data set (the parser gave up)",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_length_past_the_end_is_refused_before_parsing() {
        // (0008,0016) UI with a 2-byte length of 64, in a 12-byte file; then an OB claiming 4 GB.
        let mut b = vec![
            0x08, 0x00, 0x16, 0x00, b'U', b'I', 64, 0, b'1', b'.', b'2', 0,
        ];
        assert!(check_lengths(&b, true, false).is_err());
        b = vec![
            0x08, 0x00, 0x16, 0x00, b'O', b'B', 0, 0, 0xF0, 0xFF, 0xFF, 0xFF, 1, 2,
        ];
        let e = open(&b).unwrap_err();
        assert!(e.to_string().contains("claims"), "{e}");
    }
}
