//! Every reader on a real file, every encoding on small files made here, and bad input.

use crate::util::data_file;
use freevoxel::model::volume::{load_volume, Endian, RawOptions, SampleType, VolumeError};
use std::io::Write;
use std::path::Path;

fn write(path: &Path, bytes: &[u8]) {
    std::fs::File::create(path).unwrap().write_all(bytes).unwrap();
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// 4x3x2 samples 0..24 as i16, in the given byte order.
fn samples(big: bool) -> Vec<u8> {
    (0..24i16).map(|v| v * 100 - 1000).flat_map(|v| if big { v.to_be_bytes() } else { v.to_le_bytes() }).collect()
}

fn expect_samples(v: &freevoxel::model::volume::Volume) {
    assert_eq!(v.info.dims, [4, 3, 2]);
    for (i, &s) in v.data.iter().enumerate() {
        assert_eq!(s, i as f32 * 100.0 - 1000.0);
    }
}

#[test]
fn real_nifti_gz_bonsai() {
    let v = load_volume(&data_file("bonsai.nii.gz"), None).unwrap();
    assert_eq!(v.info.dims, [256, 256, 256]);
    assert_eq!(v.info.spacing, [1.0; 3]);
    let (lo, hi) = v.range();
    assert_eq!((lo, hi), (0.0, 255.0));
}

#[test]
fn real_nrrd_attached_gzip_float_stent() {
    let v = load_volume(&data_file("stent.nrrd"), None).unwrap();
    assert_eq!(v.info.dims, [128, 128, 256]);
    let (lo, hi) = v.range();
    assert!(lo < hi);
}

#[test]
fn real_nrrd_detached_big_endian_u16_tooth() {
    let v = load_volume(&data_file("tooth.nhdr"), None).unwrap();
    assert_eq!(v.info.dims, [103, 94, 161]);
    let (lo, hi) = v.range();
    // Read little-endian by mistake, most samples would be multiples of 256.
    let mult256 = v.data.iter().filter(|&&s| s as u32 % 256 == 0).count();
    assert!(mult256 < v.data.len() / 10, "{mult256} of {} samples are multiples of 256", v.data.len());
    assert!(lo >= 0.0 && hi <= 65535.0 && hi > lo);
}

#[test]
fn real_raw_neghip() {
    let opts = RawOptions { dims: [64; 3], dtype: SampleType::U8, endian: Endian::Little, spacing: [1.0; 3], skip: 0 };
    let v = load_volume(&data_file("neghip_64x64x64_uint8.raw"), Some(&opts)).unwrap();
    assert_eq!(v.data.len(), 64 * 64 * 64);
    assert!(v.range().1 > 200.0);
}

#[test]
fn nrrd_every_encoding_and_byte_order() {
    let dir = tempfile::tempdir().unwrap();
    for big in [false, true] {
        let endian = if big { "big" } else { "little" };
        let header = |enc: &str, file: Option<&str>| {
            let mut h = format!("NRRD0004\n# test\ntype: short\ndimension: 3\nsizes: 4 3 2\nspacings: 0.5 1 2\nendian: {endian}\nencoding: {enc}\nspace origin: (1,2,3)\nkinds: domain domain domain\n");
            if let Some(f) = file {
                h += &format!("data file: {f}\n");
            }
            h + "\n"
        };
        // Attached raw and gzip.
        for enc in ["raw", "gzip"] {
            let p = dir.path().join(format!("a_{enc}_{endian}.nrrd"));
            let mut b = header(enc, None).into_bytes();
            b.extend(if enc == "raw" { samples(big) } else { gzip(&samples(big)) });
            write(&p, &b);
            let v = load_volume(&p, None).unwrap();
            expect_samples(&v);
            assert_eq!(v.info.spacing, [0.5, 1.0, 2.0]);
            assert_eq!(v.info.origin, [1.0, 2.0, 3.0]);
        }
        // Detached raw and gzip.
        for enc in ["raw", "gzip"] {
            let data = format!("d_{enc}_{endian}.bin");
            write(&dir.path().join(&data), &if enc == "raw" { samples(big) } else { gzip(&samples(big)) });
            let p = dir.path().join(format!("d_{enc}_{endian}.nhdr"));
            write(&p, header(enc, Some(&data)).as_bytes());
            expect_samples(&load_volume(&p, None).unwrap());
        }
    }
}

fn nifti_bytes(big: bool, datatype: i16, slope: f32, inter: f32, payload: &[u8]) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    let i32b = |v: i32| if big { v.to_be_bytes() } else { v.to_le_bytes() };
    let i16b = |v: i16| if big { v.to_be_bytes() } else { v.to_le_bytes() };
    let f32b = |v: f32| if big { v.to_be_bytes() } else { v.to_le_bytes() };
    h[0..4].copy_from_slice(&i32b(348));
    for (k, d) in [3i16, 4, 3, 2, 1, 1, 1, 1].iter().enumerate() {
        h[40 + 2 * k..42 + 2 * k].copy_from_slice(&i16b(*d));
    }
    h[70..72].copy_from_slice(&i16b(datatype));
    for (k, p) in [1.0f32, 0.8, 0.9, 2.5].iter().enumerate() {
        h[76 + 4 * k..80 + 4 * k].copy_from_slice(&f32b(*p));
    }
    h[108..112].copy_from_slice(&f32b(352.0));
    h[112..116].copy_from_slice(&f32b(slope));
    h[116..120].copy_from_slice(&f32b(inter));
    h[344..348].copy_from_slice(b"n+1\0");
    h.extend_from_slice(payload);
    h
}

#[test]
fn nifti_both_byte_orders_gzip_and_scaling() {
    let dir = tempfile::tempdir().unwrap();
    for big in [false, true] {
        let b = nifti_bytes(big, 4, 0.0, 0.0, &samples(big));
        let p = dir.path().join(format!("v{big}.nii"));
        write(&p, &b);
        let v = load_volume(&p, None).unwrap();
        expect_samples(&v);
        assert_eq!(v.info.spacing, [0.800000011920929, 0.8999999761581421, 2.5]);
        let pz = dir.path().join(format!("v{big}.nii.gz"));
        write(&pz, &gzip(&b));
        expect_samples(&load_volume(&pz, None).unwrap());
    }
    // scl_slope and scl_inter: value = raw * 2 + 5.
    let b = nifti_bytes(false, 4, 2.0, 5.0, &samples(false));
    let p = dir.path().join("scaled.nii");
    write(&p, &b);
    let v = load_volume(&p, None).unwrap();
    assert_eq!(v.data[3], (300.0 - 1000.0) * 2.0 + 5.0);
}

#[test]
fn truncated_files_are_errors_naming_the_shortfall() {
    let dir = tempfile::tempdir().unwrap();
    let mut b = b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nendian: little\nencoding: raw\n\n".to_vec();
    b.extend(&samples(false)[..40]);
    let p = dir.path().join("t.nrrd");
    write(&p, &b);
    assert!(matches!(load_volume(&p, None), Err(VolumeError::Truncated { got: 40, expected: 48, .. })));
    // Truncated gzip stream: found while decoding.
    let mut g = b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nendian: little\nencoding: gzip\n\n".to_vec();
    let z = gzip(&samples(false)[..30]);
    g.extend(&z);
    let p = dir.path().join("tg.nrrd");
    write(&p, &g);
    let e = load_volume(&p, None).unwrap_err();
    assert!(matches!(e, VolumeError::Truncated { .. }), "{e}");
    // NIfTI cut in its header and in its data.
    let n = nifti_bytes(false, 4, 0.0, 0.0, &samples(false));
    for cut in [100, 360] {
        let p = dir.path().join(format!("t{cut}.nii"));
        write(&p, &n[..cut]);
        let e = load_volume(&p, None).unwrap_err();
        assert!(matches!(e, VolumeError::Truncated { .. }), "{e}");
    }
}

#[test]
fn dims_that_do_not_match_the_data_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.raw");
    write(&p, &samples(false));
    for dims in [[4, 3, 3], [2, 3, 2]] {
        let opts = RawOptions { dims, dtype: SampleType::I16, endian: Endian::Little, spacing: [1.0; 3], skip: 0 };
        let e = load_volume(&p, Some(&opts)).unwrap_err();
        assert!(matches!(e, VolumeError::Truncated { .. } | VolumeError::SizeMismatch { .. }), "{e}");
    }
    // Absurd sizes are refused before anything is allocated.
    let h = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 100000 100000 100000\nencoding: raw\n\n";
    let p = dir.path().join("huge.nrrd");
    write(&p, h);
    assert!(matches!(load_volume(&p, None), Err(VolumeError::Dims { .. })));
    let h = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 0 2\nencoding: raw\n\n";
    write(&p, h);
    assert!(matches!(load_volume(&p, None), Err(VolumeError::Dims { .. })));
}

#[test]
fn nan_in_a_float_volume_is_an_error_with_its_position() {
    let dir = tempfile::tempdir().unwrap();
    let mut vals = vec![0.5f32; 24];
    vals[4 * 2 + 12] = f32::NAN; // voxel (0, 2, 1)
    let vals: Vec<f32> = vals;
    let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    let p = dir.path().join("nan.raw");
    write(&p, &bytes);
    let opts = RawOptions { dims: [4, 3, 2], dtype: SampleType::F32, endian: Endian::Little, spacing: [1.0; 3], skip: 0 };
    match load_volume(&p, Some(&opts)) {
        Err(VolumeError::NonFinite { x, y, z, .. }) => assert_eq!((x, y, z), (0, 2, 1)),
        other => panic!("expected a NonFinite error, got {other:?}"),
    }
}

#[test]
fn unsupported_nrrd_fields_are_named() {
    let dir = tempfile::tempdir().unwrap();
    for (field, what) in [("encoding: bzip2", "encoding"), ("block size: 4", "block size"), ("dimension: 2\nsizes: 4 3", "dimension 2")] {
        let h = if field.starts_with("dimension") {
            format!("NRRD0004\ntype: uchar\n{field}\nencoding: raw\n\n")
        } else {
            format!("NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 3 2\n{field}\nencoding: raw\n\n")
        };
        let p = dir.path().join("u.nrrd");
        write(&p, h.as_bytes());
        let e = load_volume(&p, None).unwrap_err();
        assert!(matches!(e, VolumeError::Unsupported { .. }), "{field}: {e}");
        assert!(e.to_string().contains(what), "{e}");
    }
}
