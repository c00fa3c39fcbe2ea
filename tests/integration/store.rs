//! The .fv file: round trip, level 0 against the in-memory model, the hierarchy filters,
//! determinism, atomic output, and corruption of every part.

use crate::util::*;
use freevoxel::model::directions::{self, COUNT};
use freevoxel::model::synth::{Synth, SynthKind};
use freevoxel::model::tf::CompiledTf;
use freevoxel::model::volume::{SlabReader, Volume, VolumeError, VolumeInfo};
use freevoxel::store::format::*;
use freevoxel::store::pack::{pack, PackOptions};
use freevoxel::store::reader::FvFile;
use std::path::{Path, PathBuf};

/// Streams an in-memory volume, optionally failing at slice `fail_at`.
struct MemReader {
    vol: Volume,
    z: usize,
    fail_at: Option<usize>,
}

impl SlabReader for MemReader {
    fn info(&self) -> &VolumeInfo {
        &self.vol.info
    }
    fn path(&self) -> &Path {
        Path::new("<memory>")
    }
    fn remaining_slices(&self) -> usize {
        self.vol.info.dims[2] - self.z
    }
    fn read_slices(&mut self, out: &mut [f32]) -> Result<(), VolumeError> {
        let s = self.vol.info.slice_len();
        if self.fail_at.is_some_and(|f| self.z + out.len() / s > f) {
            return Err(VolumeError::Invalid("injected read failure".into()));
        }
        out.copy_from_slice(&self.vol.data[self.z * s..self.z * s + out.len()]);
        self.z += out.len() / s;
        Ok(())
    }
}

fn pack_volume(vol: &Volume, tf: &CompiledTf, out: &Path, opts: &PackOptions) -> Result<(), freevoxel::store::pack::PackError> {
    let mut r = MemReader { vol: vol.clone(), z: 0, fail_at: None };
    pack(&mut r, tf, out, opts, &|_, _| {}).map(|_| ())
}

fn scene() -> Volume {
    // Anisotropic, non-cubic, dims not multiples of the brick.
    let mut v = volume([37, 29, 23], [1.0, 0.8, 1.3], |x, y, z| {
        let b = |cx: f64, cy: f64, cz: f64, r: f64| (-((x - cx).powi(2) + (y - cy).powi(2) + (z - cz).powi(2)) / (r * r)).exp();
        0.9 * b(18.0, 14.0, 11.0, 8.0) + 0.7 * b(8.0, 20.0, 6.0, 4.0) + 1.0 * b(28.0, 8.0, 17.0, 3.0)
    });
    v.info.origin = [2.0, -1.0, 0.5];
    v
}

fn tmp(dir: &tempfile::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

#[test]
fn level_zero_from_the_file_equals_the_in_memory_model_within_quantisation() {
    let vol = scene();
    let (fv, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    for quant in [Quant::U8, Quant::U16] {
        let path = tmp(&dir, "s.fv");
        let opts = PackOptions { brick: 8, quant, ..PackOptions::default() };
        pack_volume(&vol, &ctf, &path, &opts).unwrap();
        let f = FvFile::open(&path).unwrap();
        // Round trip of the header fields.
        assert_eq!(f.header.dims, [37, 29, 23]);
        assert_eq!(f.header.spacing, vol.info.spacing);
        assert_eq!(f.header.origin, vol.info.origin);
        assert_eq!((f.header.brick, f.header.quant, f.header.filter), (8, quant, Filter::EnergyPreserving));
        assert_eq!(f.tf, smooth_tf(0.4));
        assert_eq!(f.header.levels as usize, f.layout.levels());
        let edge = (vol.info.spacing[0] * vol.info.spacing[1] * vol.info.spacing[2]).cbrt();
        let step = 0.5 / quant.max() + 1e-6;
        let mut checked = 0;
        for r in 0..fv.len() {
            let c = fv.coord(r);
            let bc = c.map(|v| (v / 8) as u64);
            let brick = f.layout.brick_index(0, bc);
            let local = (c[0] % 8) + 8 * ((c[1] % 8) + 8 * (c[2] % 8));
            let alpha = 1.0 - (-(fv.sigma[r] as f64) * edge).exp();
            let want_e: Vec<f64> = fv.colour[r].iter().map(|&k| k as f64 * alpha).collect();
            if want_e.iter().all(|&e| e == 0.0) {
                continue;
            }
            let vox = f.voxels(brick).unwrap();
            let sigma = fv.sigma[r] as f64;
            // Half floats: 11 significant bits, subnormal steps of 2^-24.
            assert!((vox.sigma(local) as f64 - sigma).abs() <= sigma * 1e-3 + 3e-8, "extinction at {c:?}");
            for k in 0..3 {
                assert!((vox.emission(local)[k] as f64 - want_e[k]).abs() <= want_e[k] * 1e-3 + 1e-7, "emission at {c:?}");
            }
            let n = fv.normal[r];
            let m = vox.normal(local);
            if n != [0.0; 3] {
                assert!(n[0] * m[0] + n[1] * m[1] + n[2] * m[2] > 0.995, "normal at {c:?}");
            }
            for d in (0..COUNT).step_by(5) {
                let a = f.attenuation(brick, d).unwrap()[local] as f64;
                let want = (-(fv.tau[d][r] as f64)).exp();
                assert!((a - want).abs() <= step, "{quant:?} direction {d} at {c:?}: {a} vs {want}");
                let bound = f.entries[brick as usize].amax[d] as f64 / 65535.0;
                assert!(bound + 1e-9 >= want, "amax {bound} below {want}");
            }
            checked += 1;
        }
        assert!(checked > 1000, "only {checked} voxels checked");
    }
}

#[test]
fn denser_sets_store_the_march_along_each_direction() {
    use freevoxel::testing::tau_direct_rational;
    use freevoxel::model::directions::Set;
    let vol = scene();
    let (fv, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    for order in [2, 4] {
        let set = Set::of_order(order).unwrap();
        let path = tmp(&dir, &format!("o{order}.fv"));
        pack_volume(&vol, &ctf, &path, &PackOptions { brick: 8, quant: Quant::U16, directions: set, memory_budget: 1 << 20, ..PackOptions::default() }).unwrap();
        let f = FvFile::open(&path).unwrap();
        assert_eq!(f.header.directions, set);
        assert!(f.entries.iter().all(|e| e.amax.len() == set.count() && e.frames.len() == 1 + set.count()));
        let full = f.entries.iter().filter(|e| !e.is_empty()).count() as u64;
        assert_eq!(f.verify().unwrap(), full * (1 + set.count() as u64));
        let step = 0.5 / 65535.0 + 1e-6;
        let mut checked = 0;
        for r in (0..fv.len()).step_by(7) {
            let c = fv.coord(r);
            let brick = f.layout.brick_index(0, [c[0] as u64 / 8, c[1] as u64 / 8, c[2] as u64 / 8]);
            let local = c[0] % 8 + 8 * (c[1] % 8 + 8 * (c[2] % 8));
            if f.voxels(brick).unwrap().emission(local) == [0.0; 3] {
                continue;
            }
            for d in (r % 5..set.count()).step_by(11) {
                let want = (-tau_direct_rational(&fv.sigma_grid, &vol.info, c, set.vector(d), order)).exp();
                let a = f.attenuation(brick, d).unwrap()[local] as f64;
                assert!((a - want).abs() <= step, "order {order} direction {d} {:?} at {c:?}: {a} vs {want}", set.vector(d));
                assert!(f.entries[brick as usize].amax[d] as f64 / 65535.0 + 1e-9 >= want);
            }
            checked += 1;
        }
        assert!(checked > 300, "only {checked} voxels checked");
        // Through the cache, every direction is its own plane (keys beyond 255 included).
        let shared = std::sync::Arc::new(FvFile::open(&path).unwrap());
        let cache = freevoxel::store::cache::BrickCache::new(shared.clone(), 1 << 30);
        let brick = f.entries.iter().position(|e| !e.is_empty()).unwrap() as u64;
        let v = f.voxels(brick).unwrap();
        for d in 0..set.count() {
            assert_eq!(*cache.tau(brick, d).unwrap(), f.tau_plane(brick, d, &v).unwrap(), "direction {d}");
        }
        let (a, b) = (cache.voxels(brick).unwrap(), f.voxels(brick).unwrap());
        assert!((0..a.len()).all(|i| a.sigma(i) == b.sigma(i)) && a.active() == b.active());
        // The paper's directions within the denser set hold the paper's values.
        let paper = Set::PAPER;
        for d in [0, 4, 13, 25] {
            let v = paper.vector(d).map(|c| c * order as i32);
            let k = set.index_of(v).unwrap();
            let r = fv.len() / 2;
            let c = fv.coord(r);
            let brick = f.layout.brick_index(0, [c[0] as u64 / 8, c[1] as u64 / 8, c[2] as u64 / 8]);
            let local = c[0] % 8 + 8 * (c[1] % 8 + 8 * (c[2] % 8));
            let want = (-(fv.tau[d][r] as f64)).exp();
            assert!((f.attenuation(brick, k).unwrap()[local] as f64 - want).abs() <= step);
        }
    }
}

#[test]
fn a_dense_file_is_checked_like_any_other() {
    use freevoxel::model::directions::Set;
    let vol = scene();
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    let path = tmp(&dir, "d.fv");
    pack_volume(&vol, &ctf, &path, &PackOptions { brick: 8, directions: Set::of_order(3).unwrap(), ..PackOptions::default() }).unwrap();
    let good = std::fs::read(&path).unwrap();
    let f = FvFile::from_bytes(Path::new("x"), Box::new(good.clone())).unwrap();
    assert_eq!(f.header.index_len, f.header.brick_count * index_entry_len(218) as u64);
    // The last direction's frame is checksummed and named.
    let brick = f.entries.iter().position(|e| !e.is_empty()).unwrap();
    let r = f.entries[brick].frames[218];
    let mut b = good.clone();
    b[r.offset as usize + r.len as usize / 2] ^= 0x10;
    let e = check(b).unwrap_err();
    assert!(e.contains(&format!("brick {brick}")) && e.contains("checksum"), "{e}");
    // A direction set the reader does not know, correctly signed: refused by name.
    for order in [0u32, 5, 26, u32::MAX] {
        let mut b = good.clone();
        b[36..40].copy_from_slice(&order.to_le_bytes());
        let hash = xxhash_rust::xxh3::xxh3_64(&b[..248]);
        b[248..256].copy_from_slice(&hash.to_le_bytes());
        let e = check(b).unwrap_err();
        assert!(e.contains("direction set"), "order {order}: {e}");
    }
    // Truncation anywhere.
    for k in 0..32 {
        let cut = k * good.len() / 32;
        assert!(check(good[..cut].to_vec()).is_err(), "truncated at {cut}");
    }
}

#[test]
fn the_hierarchy_filters_do_what_they_say() {
    let vol = scene();
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    for filter in [Filter::EnergyPreserving, Filter::Geometric] {
        let path = tmp(&dir, "h.fv");
        pack_volume(&vol, &ctf, &path, &PackOptions { brick: 8, quant: Quant::U16, filter, ..PackOptions::default() }).unwrap();
        let f = FvFile::open(&path).unwrap();
        let block = |l: usize, c: [u64; 3]| -> Option<([f32; 3], Vec<f32>)> {
            let bc = c.map(|v| v / 8);
            let i = f.layout.brick_index(l, bc);
            if f.entries[i as usize].is_empty() {
                return Some(([0.0; 3], vec![0.0; COUNT]));
            }
            let local = (c[0] % 8 + 8 * (c[1] % 8 + 8 * (c[2] % 8))) as usize;
            let e = f.voxels(i).unwrap().emission(local);
            Some((e, (0..COUNT).map(|d| f.attenuation(i, d).unwrap()[local]).collect()))
        };
        let d1 = f.layout.level_dims[1];
        let d0 = f.layout.level_dims[0];
        let mut checked = 0;
        for pz in 0..d1[2] {
            for py in 0..d1[1] {
                for px in 0..d1[0] {
                    let (ep, ap) = block(1, [px, py, pz]).unwrap();
                    let mut kids = Vec::new();
                    for k in 0..8u64 {
                        let c = [2 * px + (k & 1), 2 * py + (k >> 1 & 1), 2 * pz + (k >> 2 & 1)];
                        if c[0] < d0[0] && c[1] < d0[1] && c[2] < d0[2] {
                            kids.push(block(0, c).unwrap());
                        }
                    }
                    let w: Vec<f64> = kids.iter().map(|(e, _)| e.iter().map(|&v| v as f64).sum()).collect();
                    let wsum: f64 = w.iter().sum();
                    // Emission: a quarter of the children's sum (the block's kernel is 2x wider).
                    for ch in 0..3 {
                        let want: f64 = kids.iter().map(|(e, _)| e[ch] as f64).sum::<f64>() / 4.0;
                        assert!((ep[ch] as f64 - want).abs() <= 2e-3 * want + 1e-6);
                    }
                    if wsum <= 1e-3 || filter == Filter::Geometric {
                        continue;
                    }
                    // Energy-preserving: e_p A_p = (1/4) sum e_c A_c for every direction.
                    for d in 0..COUNT {
                        let want: f64 = kids.iter().zip(&w).map(|((_, a), w)| w * a[d] as f64).sum::<f64>() / wsum;
                        assert!((ap[d] as f64 - want).abs() < 3e-4 + 1e-3 * want, "direction {d}: {} vs {want}", ap[d]);
                    }
                    checked += 1;
                }
            }
        }
        if filter == Filter::EnergyPreserving {
            assert!(checked > 50, "{checked}");
        }
    }
}

#[test]
fn packing_is_deterministic_across_thread_counts() {
    let vol = scene();
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    // The paper's 26 directions and a denser set (its sweeps keep several slices of state).
    for directions in [freevoxel::model::directions::Set::PAPER, freevoxel::model::directions::Set::of_order(3).unwrap()] {
        let mut bytes = Vec::new();
        for threads in [1, 2, 3] {
            let path = tmp(&dir, &format!("t{threads}.fv"));
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| pack_volume(&vol, &ctf, &path, &PackOptions { brick: 8, directions, ..PackOptions::default() })).unwrap();
            bytes.push(std::fs::read(&path).unwrap());
        }
        assert_eq!(bytes[0], bytes[1], "{directions:?}");
        assert_eq!(bytes[0], bytes[2], "{directions:?}");
    }
}

#[test]
fn the_memory_budget_changes_the_passes_not_the_content() {
    let vol = scene();
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    let slice = vol.info.slice_len() as u64;
    // The default: pass 1 (voxels and the 17 directions with d_z <= 0), then the 9 with
    // d_z = +1 in a pass over the scratch file. About 8 directions' worth (src/store/pack.rs:
    // 48 + 8 * 4 / 3 bytes a slice cell a direction; pass 1's voxels 80 * 4 / 3 and two
    // one-slice batches of 40): 4 in pass 1, then groups of 8, one at a time (13 ascending:
    // 8 + 5; 9 descending: 8 + 1). One byte: one direction a pass, none in pass 1.
    let budgets = [512 << 20, slice * 8 * 59, 1];
    let mut files = Vec::new();
    for (k, budget) in budgets.into_iter().enumerate() {
        let path = tmp(&dir, &format!("b{k}.fv"));
        let mut r = MemReader { vol: vol.clone(), z: 0, fail_at: None };
        let report = pack(&mut r, &ctf, &path, &PackOptions { brick: 8, memory_budget: budget, ..PackOptions::default() }, &|_, _| {}).unwrap();
        files.push((report.pass_seconds.len(), FvFile::open(&path).unwrap()));
    }
    let passes: Vec<usize> = files.iter().map(|f| f.0).collect();
    assert_eq!(passes, [2, 5, 27]);
    let a = &files[0].1;
    for (_, f) in &files[1..] {
        for (i, (ea, eb)) in a.entries.iter().zip(&f.entries).enumerate() {
            assert_eq!((ea.flags, ea.emax, &ea.amax), (eb.flags, eb.emax, &eb.amax), "brick {i}");
            if !ea.is_empty() {
                for slot in 0..a.header.frames_per_brick() {
                    assert_eq!(a.frame(i as u64, slot).unwrap(), f.frame(i as u64, slot).unwrap(), "brick {i} frame {slot}");
                }
            }
        }
    }
}

#[test]
fn a_failed_pack_leaves_nothing_behind() {
    let vol = scene();
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    let out = tmp(&dir, "fail.fv");
    let mut r = MemReader { vol, z: 0, fail_at: Some(11) };
    let e = pack(&mut r, &ctf, &out, &PackOptions { brick: 8, ..PackOptions::default() }, &|_, _| {}).unwrap_err();
    assert!(e.to_string().contains("injected"), "{e}");
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn synthetic_volumes_stream_and_pack() {
    let dir = tempfile::tempdir().unwrap();
    let tf = smooth_tf(0.3).compile(1.0).unwrap();
    for kind in [SynthKind::Shells, SynthKind::Blobs, SynthKind::MarschnerLobb] {
        let mut s = Synth::new(kind, 20).unwrap();
        let path = tmp(&dir, "synth.fv");
        let report = pack(&mut s, &tf, &path, &PackOptions { brick: 8, ..PackOptions::default() }, &|_, _| {}).unwrap();
        assert!(report.bricks > 8);
        let f = FvFile::open(&path).unwrap();
        f.verify().unwrap();
    }
}

/// A small packed file for corruption tests, and its bytes.
fn small_file() -> Vec<u8> {
    let vol = blobs(12);
    let (_, ctf) = build(&vol, &smooth_tf(0.4));
    let dir = tempfile::tempdir().unwrap();
    let path = tmp(&dir, "c.fv");
    pack_volume(&vol, &ctf, &path, &PackOptions { brick: 4, ..PackOptions::default() }).unwrap();
    std::fs::read(path).unwrap()
}

fn check(bytes: Vec<u8>) -> Result<u64, String> {
    let f = FvFile::from_bytes(Path::new("corrupt.fv"), Box::new(bytes)).map_err(|e| e.to_string())?;
    f.verify().map_err(|e| e.to_string())
}

#[test]
fn corrupt_header_bytes_are_caught() {
    let good = small_file();
    assert!(check(good.clone()).is_ok());
    for i in 0..HEADER_LEN {
        let mut b = good.clone();
        b[i] = b[i].wrapping_add(1);
        let e = check(b).unwrap_err();
        assert!(e.contains("corrupt") || e.contains("unsupported"), "byte {i}: {e}");
    }
}

#[test]
fn corrupt_index_and_frames_are_caught_and_named() {
    let good = small_file();
    let f = FvFile::from_bytes(Path::new("x"), Box::new(good.clone())).unwrap();
    let (index_offset, index_len, tf_offset) = (f.header.index_offset as usize, f.header.index_len as usize, f.header.tf_offset as usize);
    // The index is checksummed: any byte of it.
    for i in (index_offset..index_offset + index_len).step_by(37) {
        let mut b = good.clone();
        b[i] ^= 0x40;
        assert!(check(b).unwrap_err().contains("index"), "index byte {i}");
    }
    // Transfer function bytes.
    let mut b = good.clone();
    b[tf_offset + 3] ^= 1;
    assert!(check(b).unwrap_err().contains("transfer function"));
    // Frames: every frame is checksummed, and the error names the brick.
    let brick = f.entries.iter().position(|e| !e.is_empty()).unwrap();
    for slot in [0, 1, 26] {
        let r = f.entries[brick].frames[slot];
        let mut b = good.clone();
        b[r.offset as usize + r.len as usize / 2] ^= 0x10;
        let e = check(b).unwrap_err();
        assert!(e.contains(&format!("brick {brick}")) && e.contains("checksum"), "{e}");
    }
}

/// Writes `entry` over index position `brick` of `b` and re-signs the index and the header,
/// as a careful forger would.
fn forge(b: &mut [u8], f: &FvFile, brick: usize, entry: &IndexEntry) {
    let o = f.header.index_offset as usize + brick * INDEX_ENTRY_LEN;
    let mut enc = Vec::new();
    entry.encode(&mut enc);
    b[o..o + INDEX_ENTRY_LEN].copy_from_slice(&enc);
    let mut h = f.header.clone();
    h.index_hash = xxhash_rust::xxh3::xxh3_64(&b[f.header.index_offset as usize..(f.header.index_offset + f.header.index_len) as usize]);
    b[..HEADER_LEN].copy_from_slice(&h.encode());
}

#[test]
fn a_consistently_signed_impossible_classification_is_caught() {
    // The samples per axis a file says it was classified with, rewritten and re-signed.
    let good = small_file();
    let f = FvFile::from_bytes(Path::new("x"), Box::new(good.clone())).unwrap();
    assert_eq!(f.classify_samples, freevoxel::model::classify::DEFAULT_SAMPLES);
    let (o, n) = (f.header.tf_offset as usize, f.header.tf_len as usize);
    let key = b"\"classify_samples\":";
    let at = o + good[o..o + n].windows(key.len()).position(|w| w == key).expect("the key is written") + key.len();
    for bad in [b'0', b'9'] {
        let mut b = good.clone();
        b[at] = bad;
        let mut h = f.header.clone();
        h.tf_hash = xxhash_rust::xxh3::xxh3_64(&b[o..o + n]);
        b[..HEADER_LEN].copy_from_slice(&h.encode());
        let e = check(b).unwrap_err();
        assert!(e.contains("transfer function") && e.contains("classify_samples"), "{e}");
    }
}

#[test]
fn a_consistent_lie_in_the_index_is_caught() {
    // Rewrite an index entry to point outside the payload and fix the checksums: the reader
    // must still refuse it.
    let good = small_file();
    let f = FvFile::from_bytes(Path::new("x"), Box::new(good.clone())).unwrap();
    let brick = f.entries.iter().position(|e| !e.is_empty()).unwrap();
    let mut lies: Vec<(&str, Box<dyn Fn(&mut IndexEntry)>)> = vec![
        ("past the payload", Box::new(|e: &mut IndexEntry| e.frames[3].offset = u64::MAX - 3)),
        ("zero length", Box::new(|e: &mut IndexEntry| e.frames[0].len = 0)),
        ("wrong level", Box::new(|e: &mut IndexEntry| e.level = 1)),
        ("wrong coord", Box::new(|e: &mut IndexEntry| e.coord[1] += 1)),
        ("bad emax", Box::new(|e: &mut IndexEntry| e.emax = f32::NAN)),
        ("huge frame", Box::new(|e: &mut IndexEntry| e.frames[2].len = u32::MAX)),
    ];
    for (what, lie) in lies.drain(..) {
        let mut entry = f.entries[brick].clone();
        lie(&mut entry);
        let mut b = good.clone();
        forge(&mut b, &f, brick, &entry);
        let e = check(b).unwrap_err();
        assert!(e.contains("corrupt index"), "{what}: {e}");
    }
    // A direction frame that holds a value too many or too few for the blocks that emit,
    // correctly checksummed.
    let emitting = f.voxels(brick as u64).unwrap().active().len();
    let slot = (1..f.header.frames_per_brick()).max_by_key(|&s| f.entries[brick].frames[s].len).unwrap();
    for values in [emitting + 1, emitting - 1] {
        let mut entry = f.entries[brick].clone();
        let r = entry.frames[slot];
        let mut b = good.clone();
        // Written over the true frame, which it must fit.
        let forged = zstd::bulk::compress(&vec![7u8; values], 19).unwrap();
        assert!(forged.len() <= r.len as usize, "{} bytes forged over {}", forged.len(), r.len);
        b[r.offset as usize..r.offset as usize + forged.len()].copy_from_slice(&forged);
        entry.frames[slot] = FrameRef { offset: r.offset, len: forged.len() as u32, hash: xxhash_rust::xxh3::xxh3_64(&forged) };
        forge(&mut b, &f, brick, &entry);
        let e = check(b).unwrap_err();
        assert!(e.contains(&format!("{values} bytes for {emitting} blocks with emission")) && e.contains(&format!("brick {brick}")) && e.contains(&format!("frame {slot}")), "{e}");
    }
    // Voxel frames that lie about their palette, correctly compressed and checksummed.
    let n = (f.header.brick as usize).pow(3);
    let stored = zstd::bulk::decompress(f.raw_frame(brick as u64, 0).unwrap(), 12 * n + 4).unwrap();
    let k = u32::from_le_bytes(stored[..4].try_into().unwrap()) as usize;
    assert!((1..=256).contains(&k), "the test wants one-byte indices: {k} entries");
    let lies: Vec<(&str, Box<dyn Fn(&mut Vec<u8>)>)> = vec![
        ("palette of 0 entries", Box::new(|s: &mut Vec<u8>| s[..4].copy_from_slice(&0u32.to_le_bytes()))),
        ("needs", Box::new(|s: &mut Vec<u8>| s.truncate(s.len() - 1))),
        ("indexes palette entry", Box::new(move |s: &mut Vec<u8>| s[4 + 8 * k + 5] = k as u8)),
        // An infinite red emission in the palette: refused once expanded, by block.
        ("emission inf", Box::new(|s: &mut Vec<u8>| s[4..6].copy_from_slice(&0x7c00u16.to_le_bytes()))),
    ];
    for (what, lie) in lies {
        let mut s = stored.clone();
        lie(&mut s);
        // Written over the true frame, which it must fit.
        let bytes = zstd::bulk::compress(&s, 19).unwrap();
        let r = f.entries[brick].frames[0];
        assert!(bytes.len() <= r.len as usize, "{what}: {} bytes forged over {}", bytes.len(), r.len);
        let mut b = good.clone();
        b[r.offset as usize..r.offset as usize + bytes.len()].copy_from_slice(&bytes);
        let mut entry = f.entries[brick].clone();
        entry.frames[0] = FrameRef { offset: r.offset, len: bytes.len() as u32, hash: xxhash_rust::xxh3::xxh3_64(&bytes) };
        forge(&mut b, &f, brick, &entry);
        let e = check(b).unwrap_err();
        assert!(e.contains(what) && e.contains(&format!("brick {brick}")) && e.contains("frame 0"), "{what}: {e}");
    }
}

#[test]
fn truncation_anywhere_is_an_error_not_a_panic() {
    let good = small_file();
    let n = good.len();
    let cuts: Vec<usize> = (0..64).map(|k| k * n / 64).chain([1, HEADER_LEN - 1, HEADER_LEN, n - 1]).collect();
    for cut in cuts {
        assert!(check(good[..cut].to_vec()).is_err(), "truncated at {cut} of {n}");
    }
    let _ = directions::COUNT;
}

#[test]
fn packs_side_by_side_from_readers_that_use_the_pool_finish() {
    // Synthetic volumes are generated on the thread pool. Four packs at once, each with such a
    // reader: a pack that waited for its reader on a pool worker could leave no worker to
    // generate the slices (a deadlock once seen in `cargo test`). Each must finish.
    let dir = tempfile::tempdir().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    for k in 0..4 {
        let (tx, path) = (tx.clone(), tmp(&dir, &format!("side{k}.fv")));
        std::thread::spawn(move || {
            let mut s = Synth::new(SynthKind::MarschnerLobb, 40).unwrap();
            let tf = freevoxel::model::tf::TransferFunction::preset("ramp").unwrap().resolve(0.0, 1.0).compile(1.0).unwrap();
            let r = pack(&mut s, &tf, &path, &PackOptions { brick: 8, ..PackOptions::default() }, &|_, _| {});
            let _ = tx.send(r.map(|_| ()).map_err(|e| e.to_string()));
        });
    }
    for _ in 0..4 {
        let r = rx.recv_timeout(std::time::Duration::from_secs(60)).expect("a pack finished within a minute");
        r.unwrap();
    }
}

#[test]
fn a_slice_too_large_to_index_is_refused_before_anything_is_read() {
    // 65536 x 65537 voxels a slice (over 2^32, under the format's 2^40 voxels): pack says so,
    // reads nothing and leaves nothing behind.
    struct Huge(VolumeInfo);
    impl SlabReader for Huge {
        fn info(&self) -> &VolumeInfo {
            &self.0
        }
        fn path(&self) -> &Path {
            Path::new("<huge>")
        }
        fn remaining_slices(&self) -> usize {
            self.0.dims[2]
        }
        fn read_slices(&mut self, _: &mut [f32]) -> Result<(), VolumeError> {
            panic!("nothing should be read");
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let out = tmp(&dir, "huge.fv");
    let mut r = Huge(VolumeInfo { dims: [65536, 65537, 1], spacing: [1.0; 3], origin: [0.0; 3] });
    let tf = freevoxel::model::tf::TransferFunction::preset("ramp").unwrap().resolve(0.0, 1.0).compile(1.0).unwrap();
    let e = pack(&mut r, &tf, &out, &PackOptions::default(), &|_, _| {}).unwrap_err().to_string();
    assert!(e.contains("65536x65537") && e.contains("2^32"), "{e}");
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}
