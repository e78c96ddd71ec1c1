//! Deliveries to hospital systems: [`dicomweb`], the DICOMweb client (STOW-RS, WADO-RS,
//! QIDO-RS) for the PACS `--dicomweb-url` names.

pub mod dicomweb;
