//! Any bytes as the headers of a series of slices (size, pixel spacing, position, orientation,
//! as DICOM gives them): checked, ordered and spaced, with and without resampling. Errors, never
//! a panic. (Parsing the files is dicom-rs's; this is what is done with what it parses.)
#![no_main]

use freevoxel::model::volume::{plan_series, Slice};
use libfuzzer_sys::fuzz_target;
use std::path::{Path, PathBuf};

fuzz_target!(|data: &[u8]| {
    // 12 floats and two sizes a slice; floats from 4 bytes each (any bit pattern: NaN, inf).
    const REC: usize = 2 + 2 + 11 * 4;
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64;
    let slices: Vec<Slice> = data
        .chunks_exact(REC)
        .take(64)
        .enumerate()
        .map(|(i, r)| {
            let v: Vec<f64> = (0..11).map(|k| f(&r[4 + 4 * k..])).collect();
            Slice {
                file: PathBuf::from(format!("s{i}.dcm")),
                series: "1".into(),
                description: String::new(),
                rows: u16::from_le_bytes([r[0], r[1]]) as usize,
                cols: u16::from_le_bytes([r[2], r[3]]) as usize,
                pixel_spacing: [v[0], v[1]],
                position: [v[2], v[3], v[4]],
                orientation: [v[5], v[6], v[7], v[8], v[9], v[10]],
            }
        })
        .collect();
    for uneven in [false, true] {
        let _ = plan_series(Path::new("fuzz"), slices.clone(), uneven);
    }
});
