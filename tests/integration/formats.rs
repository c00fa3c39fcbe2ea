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

/// A small CT series written with dicom-rs: slices of `cols` x `rows` i16 pixels whose value
/// encodes (x, y, slice), RescaleIntercept -1024, at the given positions along z.
#[cfg(feature = "dicom")]
mod dicom_fixture {
    use dicom_core::{DataElement, PrimitiveValue, VR};
    use dicom_dictionary_std::{tags, uids};
    use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
    use std::path::Path;

    pub struct Slice<'a> {
        pub file: &'a str,
        pub series: &'a str,
        pub z: f64,
        pub instance: i32,
        pub cols: u16,
        pub rows: u16,
        pub syntax: &'a str,
    }

    /// The stored value at pixel (x, y) of the slice at position z (before rescaling).
    pub fn stored(x: usize, y: usize, z: f64) -> i16 {
        (1024 + x as i32 + 10 * y as i32 + 100 * z.round() as i32) as i16
    }

    pub fn write(dir: &Path, s: &Slice) {
        let mut obj = InMemDicomObject::new_empty();
        let sop = format!("2.25.{}{}", 1000 + s.instance, (s.z * 10.0).round() as i64 + 5000);
        let mut put = |tag, vr, v: PrimitiveValue| {
            obj.put(DataElement::new(tag, vr, v));
        };
        put(tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE.into());
        put(tags::SOP_INSTANCE_UID, VR::UI, sop.as_str().into());
        put(tags::MODALITY, VR::CS, "CT".into());
        put(tags::SERIES_INSTANCE_UID, VR::UI, s.series.into());
        put(tags::SERIES_DESCRIPTION, VR::LO, "fixture".into());
        put(tags::INSTANCE_NUMBER, VR::IS, s.instance.to_string().as_str().into());
        put(tags::IMAGE_POSITION_PATIENT, VR::DS, PrimitiveValue::Strs(["-10".to_string(), "-20".to_string(), format!("{}", s.z)].into_iter().collect()));
        put(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, PrimitiveValue::Strs(["1", "0", "0", "0", "1", "0"].map(String::from).into_iter().collect()));
        put(tags::PIXEL_SPACING, VR::DS, PrimitiveValue::Strs(["0.5", "0.75"].map(String::from).into_iter().collect()));
        put(tags::ROWS, VR::US, PrimitiveValue::from(s.rows));
        put(tags::COLUMNS, VR::US, PrimitiveValue::from(s.cols));
        put(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16));
        put(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2".into());
        put(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16));
        put(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16));
        put(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16));
        put(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(1u16));
        put(tags::RESCALE_INTERCEPT, VR::DS, "-1024".into());
        put(tags::RESCALE_SLOPE, VR::DS, "1".into());
        let px: Vec<i16> = (0..s.rows as usize).flat_map(|y| (0..s.cols as usize).map(move |x| (x, y))).map(|(x, y)| stored(x, y, s.z)).collect();
        if s.syntax == uids::JPEG2000_LOSSLESS {
            let fragments = dicom_core::value::PixelFragmentSequence::new(vec![], vec![vec![0u8; 16]]);
            obj.put(DataElement::new(tags::PIXEL_DATA, VR::OB, dicom_core::value::Value::from(fragments)));
        } else {
            obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::I16(px.into_iter().collect())));
        }
        let file = obj.with_meta(FileMetaTableBuilder::new().transfer_syntax(s.syntax)).unwrap();
        file.write_to_file(dir.join(s.file)).unwrap();
    }

    /// A series of `zs.len()` slices at these positions, files named in reverse order of
    /// position and instance numbers shuffled, so that only the positions give the order.
    pub fn series(dir: &Path, uid: &str, zs: &[f64], syntax: &str) {
        series_of(dir, uid, zs, syntax, 4, 3);
    }

    pub fn series_of(dir: &Path, uid: &str, zs: &[f64], syntax: &str, cols: u16, rows: u16) {
        for (i, &z) in zs.iter().enumerate() {
            let name = format!("{uid}-{:02}.dcm", zs.len() - i);
            write(dir, &Slice { file: &name, series: uid, z, instance: ((i * 7) % zs.len()) as i32 + 1, cols, rows, syntax });
        }
    }
}

#[cfg(feature = "dicom")]
#[test]
fn dicom_series_orders_by_position_and_rescales() {
    use dicom_dictionary_std::uids;
    for syntax in [uids::EXPLICIT_VR_LITTLE_ENDIAN, uids::IMPLICIT_VR_LITTLE_ENDIAN, "1.2.840.10008.1.2.2"] {
        let dir = tempfile::tempdir().unwrap();
        let zs = [3.0, 1.0, 4.0, 2.0, 0.0];
        dicom_fixture::series(dir.path(), "1.2.3.4", &zs, syntax);
        std::fs::write(dir.path().join("README.txt"), "not DICOM").unwrap();
        for path in [dir.path().to_path_buf(), dir.path().join("1.2.3.4-03.dcm")] {
            let v = open(&path, &OpenOptions::default()).unwrap_or_else(|e| panic!("{syntax}: {e}"));
            assert_eq!(v.info.dims, [4, 3, 5]);
            assert_eq!(v.info.spacing, [0.75, 0.5, 1.0]);
            for z in 0..5 {
                for y in 0..3 {
                    for x in 0..4 {
                        assert_eq!(v.at(x, y, z), dicom_fixture::stored(x, y, z as f64) as f32 - 1024.0, "{syntax}: voxel ({x}, {y}, {z})");
                    }
                }
            }
        }
    }
}

#[cfg(feature = "dicom")]
#[test]
fn dicom_refuses_what_is_not_one_even_series() {
    use dicom_dictionary_std::uids;
    let le = uids::EXPLICIT_VR_LITTLE_ENDIAN;
    let message = |dir: &Path, opts: &OpenOptions| open(dir, opts).unwrap_err().to_string();
    // Two series: refused, listed; --series picks one.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "1.2.3.4", &[0.0, 1.0, 2.0], le);
    dicom_fixture::series(dir.path(), "1.2.3.5", &[0.0, 2.0], le);
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("2 series") && e.contains("1.2.3.4 (3 slices, fixture)") && e.contains("1.2.3.5 (2 slices"), "{e}");
    let v = open(dir.path(), &OpenOptions { series: Some("1.2.3.5".into()), ..Default::default() }).unwrap();
    assert_eq!((v.info.dims, v.info.spacing[2]), ([4, 3, 2], 2.0));
    // One file of a folder of several series names its own.
    let v = open(&dir.path().join("1.2.3.5-01.dcm"), &OpenOptions::default()).unwrap();
    assert_eq!(v.info.dims, [4, 3, 2]);
    let e = message(dir.path(), &OpenOptions { series: Some("9.9".into()), ..Default::default() });
    assert!(e.contains("no series 9.9"), "{e}");
    // A missing slice: refused naming the slices either side; --allow-uneven resamples.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "7", &[0.0, 1.0, 2.0, 4.0, 5.0, 6.0], le);
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("uneven slice gaps") && e.contains("7-04.dcm to 7-03.dcm: 2.0000 (1 slice(s) missing?)") && e.contains("--allow-uneven"), "{e}");
    let mut r = open_volume_with(dir.path(), &OpenOptions { allow_uneven: true, ..Default::default() }).unwrap();
    assert!(r.notes()[0].contains("resampled linearly onto 7 slices"), "{:?}", r.notes());
    let v = Volume::read_all(r.as_mut()).unwrap();
    assert_eq!(v.info.dims, [4, 3, 7]);
    // Slice 3 is halfway between the stored 2 and 4: their mean.
    let mean = (dicom_fixture::stored(1, 2, 2.0) as f32 + dicom_fixture::stored(1, 2, 4.0) as f32) / 2.0 - 1024.0;
    assert_eq!(v.at(1, 2, 3), mean);
    assert_eq!(v.at(1, 2, 6), dicom_fixture::stored(1, 2, 6.0) as f32 - 1024.0);
    // A duplicated slice.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "8", &[0.0, 1.0, 1.0, 2.0], le);
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("at the same position") && e.contains("duplicated"), "{e}");
    // A slice of another size.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "9", &[0.0, 1.0, 2.0], le);
    dicom_fixture::write(dir.path(), &dicom_fixture::Slice { file: "odd.dcm", series: "9", z: 3.0, instance: 4, cols: 5, rows: 3, syntax: le });
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("odd.dcm: slice size 5x3 differs"), "{e}");
    // A transfer syntax this build cannot decode, named.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "10", &[0.0, 1.0], uids::JPEG2000_LOSSLESS);
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("transfer syntax") && e.contains("JPEG 2000"), "{e}");
    // A truncated slice: the error names its file.
    let dir = tempfile::tempdir().unwrap();
    dicom_fixture::series(dir.path(), "11", &[0.0, 1.0, 2.0], le);
    let f = dir.path().join("11-02.dcm");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() - 7]).unwrap();
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("11-02.dcm"), "{e}");
    // A folder with no DICOM in it.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.dcm"), "not DICOM").unwrap();
    let e = message(dir.path(), &OpenOptions::default());
    assert!(e.contains("not a DICOM file") || e.contains("no DICOM files"), "{e}");
}

/// TIFF pages written with the tiff crate.
mod tiff_fixture {
    use std::path::Path;
    use tiff::encoder::{colortype, Compression, DeflateLevel, Rational, TiffEncoder};
    use tiff::tags::{ResolutionUnit, Tag};

    pub fn value(x: usize, y: usize, z: usize) -> f32 {
        (x + 10 * y + 100 * z) as f32 - 300.0
    }

    /// One i16 file of `nz` pages (deflate), 0.5 mm pixels (in centimetres), ImageJ's spacing.
    pub fn multipage(path: &Path, nz: usize) {
        let mut e = TiffEncoder::new(std::fs::File::create(path).unwrap()).unwrap().with_compression(Compression::Deflate(DeflateLevel::Fast));
        for z in 0..nz {
            let mut img = e.new_image::<colortype::GrayI16>(4, 3).unwrap();
            img.resolution(ResolutionUnit::Centimeter, Rational { n: 20, d: 1 });
            img.encoder().write_tag(Tag::ImageDescription, format!("ImageJ=1.53\nimages={nz}\nslices={nz}\nspacing=2.5\nunit=mm\n").as_str()).unwrap();
            let px: Vec<i16> = (0..12).map(|i| value(i % 4, i / 4, z) as i16).collect();
            img.write_data(&px).unwrap();
        }
    }

    /// A single-page f32 slice (LZW), or of another width.
    pub fn slice(path: &Path, z: usize, width: u32) {
        let mut e = TiffEncoder::new(std::fs::File::create(path).unwrap()).unwrap().with_compression(Compression::Lzw);
        let px: Vec<f32> = (0..3 * width as usize).map(|i| value(i % width as usize, i / width as usize, z)).collect();
        e.write_image::<colortype::Gray32Float>(width, 3, &px).unwrap();
    }

    /// A single-page 8-bit palette image of indices 0..12 (PackBits) with this palette.
    pub fn palette(path: &Path, grey: bool) {
        let mut e = TiffEncoder::new(std::fs::File::create(path).unwrap()).unwrap().with_compression(Compression::Packbits);
        let mut img = e.new_image::<colortype::Gray8>(4, 3).unwrap();
        img.encoder().write_tag(Tag::PhotometricInterpretation, 3u16).unwrap();
        let ramp: Vec<u16> = (0..256u16).map(|i| i * 257).collect();
        let map: Vec<u16> = ramp.iter().chain(&ramp).chain(ramp.iter().map(|&v| if grey { v } else { 65535 - v }).collect::<Vec<_>>().iter()).copied().collect();
        img.encoder().write_tag(Tag::ColorMap, &map[..]).unwrap();
        img.write_data(&(0..12u8).collect::<Vec<_>>()).unwrap();
    }

    pub fn rgb(path: &Path) {
        let mut e = TiffEncoder::new(std::fs::File::create(path).unwrap()).unwrap();
        e.write_image::<colortype::RGB8>(2, 2, &[0u8; 12]).unwrap();
    }
}

#[test]
fn tiff_stacks_of_pages_and_of_files() {
    let dir = tempfile::tempdir().unwrap();
    let multi = dir.path().join("stack.tif");
    tiff_fixture::multipage(&multi, 5);
    let mut r = open_volume_with(&multi, &OpenOptions::default()).unwrap();
    assert!(r.notes().is_empty(), "{:?}", r.notes());
    let v = Volume::read_all(r.as_mut()).unwrap();
    assert_eq!((v.info.dims, v.info.spacing), ([4, 3, 5], [0.5, 0.5, 2.5]));
    assert!((0..60).all(|i| v.data[i] == tiff_fixture::value(i % 4, (i / 4) % 3, i / 12)));
    // A folder of slices in the natural order of their names, which lack the slice spacing.
    let folder = dir.path().join("slices");
    std::fs::create_dir(&folder).unwrap();
    for z in 0..12 {
        tiff_fixture::slice(&folder.join(format!("s{}.tif", z + 1)), z, 4);
    }
    std::fs::write(folder.join("notes.txt"), "not a slice").unwrap();
    let mut r = open_volume_with(&folder, &OpenOptions::default()).unwrap();
    assert!(r.notes().iter().any(|n| n.contains("no spacing between slices")), "{:?}", r.notes());
    let v = Volume::read_all(r.as_mut()).unwrap();
    assert_eq!(v.info.dims, [4, 3, 12]);
    assert!((0..144).all(|i| v.data[i] == tiff_fixture::value(i % 4, (i / 4) % 3, i / 12)));
    // A grey palette is read as its index.
    let grey = dir.path().join("grey.tif");
    tiff_fixture::palette(&grey, true);
    let v = open(&grey, &OpenOptions::default()).unwrap();
    assert_eq!(v.data, (0..12).map(|i| i as f32).collect::<Vec<_>>());
}

#[test]
fn tiff_refuses_mixed_slices_and_colour() {
    let dir = tempfile::tempdir().unwrap();
    for z in 0..3 {
        tiff_fixture::slice(&dir.path().join(format!("a{z}.tif")), z, if z == 2 { 5 } else { 4 });
    }
    let e = open(dir.path(), &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("a2.tif") && e.contains("5x3 pixels, but the stack's slices are 4x3"), "{e}");
    let colour = dir.path().join("colour.tif");
    tiff_fixture::palette(&colour, false);
    let e = open(&colour, &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("colour palette"), "{e}");
    let rgb = dir.path().join("rgb.tif");
    tiff_fixture::rgb(&rgb);
    let e = open(&rgb, &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("rgb.tif") && e.contains("grey scalar images only"), "{e}");
    let cut = dir.path().join("cut.tif");
    tiff_fixture::multipage(&cut, 3);
    let bytes = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = open(&cut, &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("cut.tif"), "{e}");
    let empty = tempfile::tempdir().unwrap();
    std::fs::write(empty.path().join("x.tif"), b"II*\0garbage").unwrap();
    let e = open(empty.path(), &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("x.tif"), "{e}");
}

#[cfg(feature = "zarr")]
mod zarr_cases {
    use super::*;
    use freevoxel::model::volume::VolumeInfo;
    use freevoxel::store::ome_zarr::write_ome_zarr;
    use std::sync::Arc;
    use zarrs::array::{codec, data_type, ArrayBuilder, ArraySubset};
    use zarrs::filesystem::FilesystemStore;
    use zarrs::group::GroupBuilder;

    fn ramp(dims: [usize; 3]) -> Volume {
        let data = (0..dims.iter().product::<usize>()).map(|i| ((i * 37) % 1001) as f32 - 500.0).collect();
        Volume::new(VolumeInfo { dims, spacing: [0.5, 0.75, 2.0], origin: [0.0; 3] }, data).unwrap()
    }

    #[test]
    fn written_ome_zarr_reads_back_at_every_scale() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("v.ome.zarr");
        // Odd sides over a chunk: partial chunks and partial mean blocks.
        let v = ramp([131, 67, 5]);
        write_ome_zarr(&out, &mut v.slabs(), "ramp", &|_, _| {}).unwrap();
        let back = open(&out, &OpenOptions::default()).unwrap();
        same_voxels(&back, &v);
        assert_eq!(back.info.spacing, v.info.spacing);
        let s1 = open(&out, &OpenOptions { scale: 1, ..Default::default() }).unwrap();
        assert_eq!((s1.info.dims, s1.info.spacing), ([66, 34, 3], [1.0, 1.5, 4.0]));
        // Scale 1 is the mean of each 2x2x2 block (of what exists at the odd edges).
        for &(x, y, z) in &[(0, 0, 0), (5, 7, 1), (65, 33, 2), (65, 0, 0), (0, 33, 1)] {
            let (mut sum, mut n) = (0f64, 0f64);
            for zz in 2 * z..(2 * z + 2).min(5) {
                for yy in 2 * y..(2 * y + 2).min(67) {
                    for xx in 2 * x..(2 * x + 2).min(131) {
                        sum += v.at(xx, yy, zz) as f64;
                        n += 1.0;
                    }
                }
            }
            assert!((s1.at(x, y, z) as f64 - sum / n).abs() < 1e-3, "({x}, {y}, {z}): {} against {}", s1.at(x, y, z), sum / n);
        }
        let e = open(&out, &OpenOptions { scale: 9, ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("--scale 9") && e.contains("stores 3 scale(s)"), "{e}");
        // A second conversion replaces the image whole; a file in the way is refused.
        write_ome_zarr(&out, &mut ramp([3, 3, 3]).slabs(), "small", &|_, _| {}).unwrap();
        assert_eq!(open(&out, &OpenOptions::default()).unwrap().info.dims, [3, 3, 3]);
        let file = dir.path().join("plain.zarr");
        std::fs::write(&file, "x").unwrap();
        let e = write_ome_zarr(&file, &mut ramp([3, 3, 3]).slabs(), "x", &|_, _| {}).unwrap_err().to_string();
        assert!(e.contains("not a Zarr folder"), "{e}");
    }

    /// An OME-Zarr 0.5 image (Zarr v3) of axes c, z, y, x in one sharded array.
    fn v3_image(dir: &Path) -> Volume {
        let store = Arc::new(FilesystemStore::new(dir).unwrap());
        let mut g = GroupBuilder::new().build(store.clone(), "/").unwrap();
        let ome = serde_json::json!({"version": "0.5", "multiscales": [{
            "axes": [{"name": "c", "type": "channel"}, {"name": "z", "type": "space"}, {"name": "y", "type": "space"}, {"name": "x", "type": "space"}],
            "datasets": [{"path": "s0", "coordinateTransformations": [{"type": "scale", "scale": [1.0, 3.0, 2.0, 1.5]}]}]
        }]});
        g.attributes_mut().insert("ome".into(), ome);
        g.store_metadata().unwrap();
        let a = ArrayBuilder::new(vec![2, 6, 5, 7], vec![1, 4, 4, 4], data_type::int16(), 0i16)
            .subchunk_shape(vec![1, 2, 2, 2])
            .bytes_to_bytes_codecs(vec![Arc::new(codec::GzipCodec::new(5).unwrap())])
            .build(store, "/s0")
            .unwrap();
        a.store_metadata().unwrap();
        let n = 2 * 6 * 5 * 7;
        let px: Vec<i16> = (0..n as i16).map(|i| i * 3 - 200).collect();
        a.store_array_subset(&ArraySubset::new_with_ranges(&[0..2, 0..6, 0..5, 0..7]), &px[..]).unwrap();
        let data = px[n / 2..].iter().map(|&v| v as f32).collect();
        Volume::new(VolumeInfo { dims: [7, 5, 6], spacing: [1.5, 2.0, 3.0], origin: [0.0; 3] }, data).unwrap()
    }

    #[test]
    fn sharded_v3_image_with_a_channel_axis() {
        let dir = tempfile::tempdir().unwrap();
        let expected = v3_image(dir.path());
        let v = open(dir.path(), &OpenOptions { channel: 1, ..Default::default() }).unwrap();
        same_voxels(&v, &expected);
        assert_eq!(v.info.spacing, expected.info.spacing);
        let e = open(dir.path(), &OpenOptions { channel: 2, ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("--channel 2") && e.contains("axis 'c' has 2 entries"), "{e}");
    }

    #[test]
    fn plain_arrays_and_broken_ones() {
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(FilesystemStore::new(dir.path()).unwrap());
        // A 3-D array without names: z, y, x, with a note.
        let a = ArrayBuilder::new(vec![3, 4, 5], vec![2, 4, 5], data_type::float32(), 0f32).bytes_to_bytes_codecs(vec![Arc::new(codec::ZstdCodec::new(3, false))]).build(store.clone(), "/").unwrap();
        a.store_metadata().unwrap();
        let px: Vec<f32> = (0..60).map(|i| i as f32 * 0.5).collect();
        a.store_array_subset(&ArraySubset::new_with_ranges(&[0..3, 0..4, 0..5]), &px[..]).unwrap();
        let mut r = open_volume_with(dir.path(), &OpenOptions::default()).unwrap();
        assert!(r.notes()[0].contains("without axis names"), "{:?}", r.notes());
        let v = Volume::read_all(r.as_mut()).unwrap();
        assert_eq!((v.info.dims, &v.data), ([5, 4, 3], &px));
        // --axes xyz reads the same array transposed.
        let t = open(dir.path(), &OpenOptions { axes: Some("xyz".into()), ..Default::default() }).unwrap();
        assert_eq!(t.info.dims, [3, 4, 5]);
        assert_eq!(t.at(2, 1, 4), px[4 + 5 * (1 + 4 * 2)]);
        // A corrupt chunk: the error names the array and the slices.
        let chunk = walk(dir.path()).into_iter().find(|p| p.starts_with(dir.path().join("c"))).expect("a chunk file");
        std::fs::write(&chunk, b"not zstd").unwrap();
        let e = open(dir.path(), &OpenOptions::default()).unwrap_err().to_string();
        assert!(e.contains("slices 0..2") || e.contains("slices 2..3"), "{e}");
        // A group without OME metadata, and a 4-D array without names.
        let g = tempfile::tempdir().unwrap();
        let gs = Arc::new(FilesystemStore::new(g.path()).unwrap());
        GroupBuilder::new().build(gs.clone(), "/").unwrap().store_metadata().unwrap();
        let e = open(g.path(), &OpenOptions::default()).unwrap_err().to_string();
        assert!(e.contains("without OME-Zarr 'multiscales'"), "{e}");
        let f = tempfile::tempdir().unwrap();
        let fs = Arc::new(FilesystemStore::new(f.path()).unwrap());
        ArrayBuilder::new(vec![2, 3, 4, 5], vec![1, 3, 4, 5], data_type::uint8(), 0u8).build(fs, "/").unwrap().store_metadata().unwrap();
        let e = open(f.path(), &OpenOptions::default()).unwrap_err().to_string();
        assert!(e.contains("--axes"), "{e}");
        assert_eq!(open(f.path(), &OpenOptions { axes: Some("czyx".into()), channel: 1, ..Default::default() }).unwrap().info.dims, [5, 4, 3]);
        // A data type that is not a number.
        let b = tempfile::tempdir().unwrap();
        let bs = Arc::new(FilesystemStore::new(b.path()).unwrap());
        ArrayBuilder::new(vec![2, 2, 2], vec![2, 2, 2], data_type::bool(), zarrs::array::FillValue::from(vec![0u8])).build(bs, "/").unwrap().store_metadata().unwrap();
        let e = open(b.path(), &OpenOptions::default()).unwrap_err().to_string();
        assert!(e.contains("data type 'bool'"), "{e}");
    }

    fn walk(dir: &Path) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
        out.sort();
        out
    }
}

fn fvtool(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_fvtool")).args(args).output().expect("run fvtool")
}

fn ok(args: &[&str]) -> String {
    let o = fvtool(args);
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "{args:?}: {e}");
    String::from_utf8_lossy(&o.stdout).to_string() + &e
}

#[cfg(all(feature = "dicom", feature = "zarr"))]
#[test]
fn the_command_line_packs_every_format_as_its_nrrd_twin() {
    use dicom_dictionary_std::uids;
    let dir = tempfile::tempdir().unwrap();
    let series = dir.path().join("series");
    std::fs::create_dir(&series).unwrap();
    let zs: Vec<f64> = (0..20).map(|z| z as f64).collect();
    dicom_fixture::series_of(&series, "1.2.3", &zs, uids::EXPLICIT_VR_LITTLE_ENDIAN, 24, 20);
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let s = series.to_str().unwrap();
    ok(&["convert", s, "-o", &p("twin.nhdr")]);
    ok(&["convert", s, "-o", &p("twin.ome.zarr")]);
    let json: serde_json::Value = serde_json::from_str(ok(&["info", s, "--json"]).lines().next().unwrap()).unwrap();
    assert_eq!((json["format"].as_str(), json["dims"].clone()), (Some("dicom"), serde_json::json!([24, 20, 20])));
    let mut packs = Vec::new();
    for (i, input) in [s.to_string(), p("twin.nhdr"), p("twin.ome.zarr"), p("series/1.2.3-05.dcm")].iter().enumerate() {
        let out = p(&format!("{i}.fv"));
        ok(&["pack", input, "--tf", "ct-bone", "--brick", "8", "-o", &out]);
        packs.push(std::fs::read(&out).unwrap());
    }
    assert!(packs.iter().all(|b| *b == packs[0]), "the packs differ");
    // Two series in one folder: refused by name, nothing written.
    dicom_fixture::series_of(&series, "1.2.4", &zs[..3], uids::EXPLICIT_VR_LITTLE_ENDIAN, 24, 20);
    let out = p("mixed.fv");
    let o = fvtool(&["pack", s, "--tf", "ct-bone", "-o", &out]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("pick one with --series") && e.contains("1.2.4 (3 slices"), "{e}");
    assert!(!Path::new(&out).exists());
    ok(&["pack", s, "--series", "1.2.3", "--tf", "ct-bone", "--brick", "8", "-o", &out]);
    assert_eq!(std::fs::read(&out).unwrap(), packs[0]);
}

#[cfg(feature = "dicom")]
#[test]
fn a_failed_conversion_or_pack_leaves_no_output() {
    use dicom_dictionary_std::uids;
    let dir = tempfile::tempdir().unwrap();
    let series = dir.path().join("series");
    std::fs::create_dir(&series).unwrap();
    let zs: Vec<f64> = (0..6).map(|z| z as f64).collect();
    dicom_fixture::series_of(&series, "5", &zs, uids::EXPLICIT_VR_LITTLE_ENDIAN, 16, 16);
    // The last slice in position order (the first file by name) loses its pixels' end: the
    // failure comes after the outputs were begun.
    let f = series.join("5-01.dcm");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() - 100]).unwrap();
    let s = series.to_str().unwrap();
    for (args, out) in [
        (vec!["convert", s, "-o"], "v.ome.zarr"),
        (vec!["convert", s, "-o"], "v.nhdr"),
        (vec!["pack", s, "--tf", "ct-bone", "-o"], "v.fv"),
    ] {
        let path = dir.path().join(out);
        let mut a = args.clone();
        a.push(path.to_str().unwrap());
        let o = fvtool(&a);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("5-01.dcm") && !e.contains("panicked"), "{a:?}: {e}");
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).filter(|n| n != "series").collect();
        assert!(left.is_empty(), "{a:?} left {left:?}");
    }
}

#[test]
fn a_path_of_no_known_format_is_named() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
    let e = open(dir.path(), &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("unknown volume format") && e.contains("a folder of DICOM or TIFF slices"), "{e}");
    let e = open(&dir.path().join("missing.tif"), &OpenOptions::default()).unwrap_err().to_string();
    assert!(e.contains("missing.tif") && e.contains("No such file"), "{e}");
}

mod random_metadata {
    use freevoxel::model::volume::{plan_series, read_multiscales, Slice};
    use proptest::prelude::*;
    use std::path::{Path, PathBuf};

    /// JSON built from the words OME-Zarr metadata uses, nested a few levels: it reaches the
    /// reader's branches more often than arbitrary bytes would.
    fn json() -> impl Strategy<Value = serde_json::Value> {
        let leaf = prop_oneof![
            Just(serde_json::Value::Null),
            any::<bool>().prop_map(serde_json::Value::from),
            any::<f64>().prop_map(|v| serde_json::json!(v)),
            (-3i64..300).prop_map(serde_json::Value::from),
            prop::sample::select(vec!["z", "y", "x", "c", "t", "space", "time", "channel", "scale", "translation", "s0", "0", "../x", ""]).prop_map(serde_json::Value::from),
        ];
        leaf.prop_recursive(4, 48, 6, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..5).prop_map(serde_json::Value::Array),
                prop::collection::vec((prop::sample::select(vec!["multiscales", "ome", "datasets", "axes", "path", "name", "type", "coordinateTransformations", "scale", "translation", "version"]), inner), 0..5)
                    .prop_map(|kv| serde_json::Value::Object(kv.into_iter().map(|(k, v)| (k.to_string(), v)).collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn ome_metadata_is_read_or_refused(attrs in json(), scale in 0usize..3) {
            if let serde_json::Value::Object(m) = &attrs {
                let _ = read_multiscales(m, scale);
            }
            let wrapped = serde_json::json!({"multiscales": [attrs.clone()], "ome": {"multiscales": [attrs]}});
            let _ = read_multiscales(wrapped.as_object().unwrap(), scale);
        }

        #[test]
        fn series_are_planned_or_refused(recs in prop::collection::vec((0usize..5000, 0usize..5000, prop::array::uniform11(prop_oneof![any::<f64>(), -3.0f64..3.0, Just(0.0), Just(1.0)])), 0..12), uneven in any::<bool>()) {
            let slices: Vec<Slice> = recs.iter().enumerate().map(|(i, (rows, cols, v))| Slice {
                file: PathBuf::from(format!("s{i}.dcm")),
                series: "1".into(),
                description: String::new(),
                rows: *rows,
                cols: *cols,
                pixel_spacing: [v[0], v[1]],
                position: [v[2], v[3], v[4]],
                orientation: [v[5], v[6], v[7], v[8], v[9], v[10]],
            }).collect();
            if let Ok(plan) = plan_series(Path::new("random"), slices, uneven) {
                prop_assert!(plan.info.spacing.iter().all(|s| s.is_finite() && *s > 0.0));
                prop_assert!(plan.depth.windows(2).all(|w| w[0] < w[1]));
            }
        }
    }
}

#[test]
fn a_format_flag_for_another_format_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let stack = dir.path().join("s.tif");
    tiff_fixture::multipage(&stack, 2);
    let s = stack.to_str().unwrap();
    for (flags, needle) in [(vec!["--series", "1.2"], "--series is for a DICOM series"), (vec!["--scale", "1"], "--scale is for Zarr"), (vec!["--axes", "zyx"], "--axes is for Zarr")] {
        let mut args = vec!["info", s];
        args.extend(flags);
        let o = fvtool(&args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(needle), "{args:?}: {e}");
    }
    ok(&["info", s]);
}
