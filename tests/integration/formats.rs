//! DICOM series, TIFF stacks and (OME-)Zarr: each reader against its NRRD or NIfTI twin, on
//! fixtures written here with the same crates (so CI needs nothing outside the repository) and,
//! in the ignored tests, on the shared copies voxel for voxel; and their bad input.

use freevoxel::model::volume::{load_volume, open_volume_with, OpenOptions, Volume, VolumeError};
use std::path::{Path, PathBuf};

fn shared(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(name)
}

fn open(path: &Path, opts: &OpenOptions) -> Result<Volume, VolumeError> {
    let mut r = open_volume_with(path, opts)?;
    Volume::read_all(r.as_mut())
}

fn same_voxels(a: &Volume, b: &Volume) {
    assert_eq!(a.info.dims, b.info.dims);
    if let Some(i) = a.data.iter().zip(&b.data).position(|(x, y)| x != y) {
        panic!("voxel {i} differs: {} against {}", a.data[i], b.data[i]);
    }
}

#[test]
#[ignore = "reads ../shared/data"]
fn shared_copies_equal_their_twins() {
    let cases: [(&str, &str, [f64; 3]); 5] = [
        ("vhf_pelvis_dicom", "vhf_pelvis.nhdr", [1.0; 3]),
        ("engine.tif", "engine.nhdr", [1.0; 3]),
        ("cranium_tiff", "cranium.nhdr", [0.957, 0.957, 0.957]),
        ("vhf_hip_tiff", "vhf_hip.nhdr", [1.0; 3]),
        ("bonsai.ome.zarr", "bonsai.nii.gz", [1.0; 3]),
    ];
    for (copy, twin, spacing) in cases {
        let t = std::time::Instant::now();
        let a = open(&shared(copy), &OpenOptions::default()).unwrap_or_else(|e| panic!("{copy}: {e}"));
        let secs = t.elapsed().as_secs_f64();
        let b = load_volume(&shared(twin), None).unwrap();
        same_voxels(&a, &b);
        for (s, e) in a.info.spacing.iter().zip(spacing) {
            assert!((s - e).abs() < 1e-6, "{copy}: spacing {:?}, expected {spacing:?}", a.info.spacing);
        }
        eprintln!("{copy}: {:?} equal to {twin}, read in {secs:.2} s ({:.1} M voxels/s)", a.info.dims, a.data.len() as f64 / secs / 1e6);
    }
}
