//! What the RTSTRUCT and SEG exports share: the patient, study, series, frame of reference,
//! equipment and SOP common modules, the UIDs, and writing a Part 10 file (docs/model.md 7.1).

use chrono::{DateTime, Utc};
use dicom_core::value::{DataSetSequence, PrimitiveValue, Value};
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::meta::FileMetaTableBuilder;
use dicom_object::InMemDicomObject;

use crate::imaging::error::ImagingError;
use crate::imaging::source::{derived_uid, ATTRIBUTE_TAGS};
use crate::model::source::{ImageSource, COPIED_ATTRIBUTES};

pub(crate) type Obj = InMemDicomObject;

/// What a DICOM export needs besides the problem and the result.
#[derive(Debug, Clone)]
pub struct DicomExport<'a> {
    /// The source the import wrote into the problem.
    pub source: &'a ImageSource,
    /// What this export's UIDs are derived from (a job's id; the CLI: its input's bytes), so
    /// that the same export twice is the same instance.
    pub key: Vec<u8>,
    /// The export's content date and time.
    pub created: DateTime<Utc>,
}

/// The new UIDs of one exported object.
pub(crate) struct Uids {
    pub series: String,
    pub instance: String,
}

pub(crate) fn put_str(o: &mut Obj, tag: Tag, vr: VR, v: &str) {
    o.put(DataElement::new(tag, vr, PrimitiveValue::from(v)));
}

pub(crate) fn put_strs(o: &mut Obj, tag: Tag, vr: VR, v: Vec<String>) {
    o.put(DataElement::new(
        tag,
        vr,
        PrimitiveValue::Strs(v.into_iter().collect()),
    ));
}

pub(crate) fn put_us(o: &mut Obj, tag: Tag, v: u16) {
    o.put(DataElement::new(tag, VR::US, PrimitiveValue::from(v)));
}

pub(crate) fn put_ds(o: &mut Obj, tag: Tag, v: &[f64]) {
    put_strs(o, tag, VR::DS, v.iter().map(|x| ds(*x)).collect());
}

pub(crate) fn put_is(o: &mut Obj, tag: Tag, v: i64) {
    put_str(o, tag, VR::IS, &v.to_string());
}

pub(crate) fn put_seq(o: &mut Obj, tag: Tag, items: Vec<Obj>) {
    o.put(DataElement::new(
        tag,
        VR::SQ,
        Value::from(DataSetSequence::from(items)),
    ));
}

/// A code sequence item: value, scheme, meaning.
pub(crate) fn code(value: &str, scheme: &str, meaning: &str) -> Obj {
    let mut c = Obj::new_empty();
    put_str(&mut c, tags::CODE_VALUE, VR::SH, value);
    put_str(&mut c, tags::CODING_SCHEME_DESIGNATOR, VR::SH, scheme);
    put_str(&mut c, tags::CODE_MEANING, VR::LO, meaning);
    c
}

/// A decimal string of at most 16 characters (DICOM's limit for DS), as exact as fits.
pub(crate) fn ds(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return "0".into();
    }
    let short = format!("{x}");
    if short.len() <= 16 {
        return short;
    }
    for prec in (0..=15usize).rev() {
        let s = format!("{x:.prec$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        };
        if s.len() <= 16 {
            return if s == "-0" { "0".into() } else { s };
        }
    }
    format!("{x:.6e}")
}

/// The patient, study, series, frame of reference, equipment and SOP common modules of an
/// export of class `sop_class`, with its new series and instance UIDs.
pub(crate) fn common(
    e: &DicomExport,
    sop_class: &str,
    modality: &str,
    what: &str,
    description: &str,
) -> (Obj, Uids) {
    let mut o = Obj::new_empty();
    let src = e.source;
    let attr = |kw: &str| src.attributes.get(kw).unwrap_or("");
    for (kw, (tag, vr)) in COPIED_ATTRIBUTES.iter().zip(ATTRIBUTE_TAGS) {
        let v = attr(kw);
        match *kw {
            // Written below, from the source or made.
            "StudyInstanceUID" => {}
            // Type 3 and type 1C: only where the source had them.
            "SpecificCharacterSet" | "StudyDescription" if v.is_empty() => {}
            _ if vr == VR::CS && v.contains('\\') => {
                put_strs(&mut o, tag, vr, v.split('\\').map(str::to_string).collect())
            }
            _ => put_str(&mut o, tag, vr, v),
        }
    }
    let study = match attr("StudyInstanceUID") {
        "" => derived_uid("study", src.frame_of_reference_uid.as_bytes()),
        s => s.to_string(),
    };
    let uids = Uids {
        series: derived_uid(&format!("{what}-series"), &e.key),
        instance: derived_uid(&format!("{what}-instance"), &e.key),
    };
    let date = e.created.format("%Y%m%d").to_string();
    let time = e.created.format("%H%M%S").to_string();
    put_str(&mut o, tags::SOP_CLASS_UID, VR::UI, sop_class);
    put_str(&mut o, tags::SOP_INSTANCE_UID, VR::UI, &uids.instance);
    put_str(&mut o, tags::INSTANCE_CREATION_DATE, VR::DA, &date);
    put_str(&mut o, tags::INSTANCE_CREATION_TIME, VR::TM, &time);
    put_str(&mut o, tags::STUDY_INSTANCE_UID, VR::UI, &study);
    put_str(&mut o, tags::MODALITY, VR::CS, modality);
    put_str(&mut o, tags::SERIES_INSTANCE_UID, VR::UI, &uids.series);
    put_is(&mut o, tags::SERIES_NUMBER, 1);
    put_str(&mut o, tags::SERIES_DESCRIPTION, VR::LO, description);
    put_str(&mut o, tags::SERIES_DATE, VR::DA, &date);
    put_str(&mut o, tags::SERIES_TIME, VR::TM, &time);
    put_str(&mut o, tags::OPERATORS_NAME, VR::PN, "");
    put_str(
        &mut o,
        tags::FRAME_OF_REFERENCE_UID,
        VR::UI,
        &src.frame_of_reference_uid,
    );
    put_str(&mut o, tags::POSITION_REFERENCE_INDICATOR, VR::LO, "");
    put_str(&mut o, tags::MANUFACTURER, VR::LO, "ablation-planner");
    put_str(
        &mut o,
        tags::MANUFACTURER_MODEL_NAME,
        VR::LO,
        "ablation-planner",
    );
    put_str(&mut o, tags::DEVICE_SERIAL_NUMBER, VR::LO, "1");
    put_str(
        &mut o,
        tags::SOFTWARE_VERSIONS,
        VR::LO,
        env!("CARGO_PKG_VERSION"),
    );
    put_is(&mut o, tags::INSTANCE_NUMBER, 1);
    (o, uids)
}

/// The object as a Part 10 file (preamble, file meta, explicit VR little endian).
pub(crate) fn finish(o: Obj) -> Result<Vec<u8>, ImagingError> {
    let fail = |e: String| ImagingError::new(crate::imaging::ErrorKind::Invalid, "", e);
    let file = o
        .with_meta(
            FileMetaTableBuilder::new()
                .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN)
                .implementation_class_uid(derived_uid("implementation", b"ablation-planner"))
                .implementation_version_name(format!(
                    "ABLATION_{}",
                    env!("CARGO_PKG_VERSION").replace('.', "_")
                )),
        )
        .map_err(|e| fail(format!("DICOM file meta: {e}")))?;
    let mut out = Vec::new();
    file.write_all(&mut out)
        .map_err(|e| fail(format!("DICOM encoding: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::ds;

    #[test]
    fn decimal_strings_fit_in_16_characters() {
        for x in [
            0.0,
            -0.0,
            1.5,
            -123_456.789_012_345_67,
            1.0 / 3.0,
            -2.0 / 3.0 * 1e5,
            1e-12,
            999999.999999999,
        ] {
            let s = ds(x);
            assert!(s.len() <= 16, "{x}: {s}");
            let back: f64 = s.parse().unwrap();
            assert!((back - x).abs() <= 1e-9 * x.abs().max(1.0), "{x}: {s}");
        }
    }
}
