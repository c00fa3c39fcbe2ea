//! Any bytes as one slice of a DICOM series: parsed by dicom-rs, then checked as a slice
//! (series, geometry, orientation, spacing, transfer syntax). Errors, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = freevoxel::model::volume::check_dicom_header(data);
});
