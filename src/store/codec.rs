//! The two filters between a frame's blocks and zstd (docs/format.md, "Frames"), both lossless.
//!
//! - Voxel frames are stored as a palette: the distinct (emission, extinction) values of the
//!   brick, ascending, and one index per block. At level 0 those four halves are a function
//!   of the scalar alone, so a brick holds about as many distinct values as distinct scalars,
//!   and the index plane compresses like the scalar does instead of like four noisy planes.
//! - Direction frames are stored as a delta along x between neighbours that both hold a
//!   value, in an alphabet that keeps zero for "no value": neighbours along a row of
//!   translucent material differ by little, and blocks that store nothing still cost nothing.
//!
//! Decoding is checked: any bytes either decode to a frame of the right size or give an
//! error that says what is wrong; nothing here panics or allocates more than the frame.

use super::format::{Quant, VOXEL_RECORD_LEN};

/// Largest stored (decompressed) voxel frame of `n` blocks: the palette count, a palette of
/// `n` entries, 2-byte indices and the normals.
pub const fn voxel_frame_capacity(n: usize) -> usize {
    4 + 8 * n + 2 * n + 2 * n
}

/// Bytes per palette index for a palette of `k` entries.
fn index_width(k: usize) -> usize {
    if k <= 256 {
        1
    } else {
        2
    }
}

/// The key of block `i` of a planar voxel frame of `n` blocks: its four halves (red lowest).
#[inline]
fn key(planar: &[u8], n: usize, i: usize) -> u64 {
    (0..4).fold(0u64, |k, c| k | (u16::from_le_bytes([planar[2 * (c * n + i)], planar[2 * (c * n + i) + 1]]) as u64) << (16 * c))
}

/// Palette-codes a planar voxel frame of `n` blocks (`VOXEL_RECORD_LEN * n` bytes: three
/// emission planes and the extinction plane of halves, then the normals). The palette is the
/// distinct keys in ascending order, so the output depends on the blocks alone.
pub fn palette_encode(planar: &[u8], n: usize) -> Vec<u8> {
    assert_eq!(planar.len(), VOXEL_RECORD_LEN * n, "a voxel frame of {n} blocks");
    // Distinct keys by open addressing (a slot holds id + 1 of its key; 0 is free).
    let bits = (2 * n).next_power_of_two().trailing_zeros().max(4);
    let mask = (1usize << bits) - 1;
    let mut slots: Vec<u32> = vec![0; mask + 1];
    let mut keys: Vec<u64> = Vec::new();
    let mut ids: Vec<u32> = Vec::with_capacity(n);
    let mut last: Option<(u64, u32)> = None;
    for i in 0..n {
        let k = key(planar, n, i);
        // Runs of one value (empty space, saturated material) skip the table.
        if let Some((lk, lid)) = last {
            if lk == k {
                ids.push(lid);
                continue;
            }
        }
        let mut s = (k.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - bits)) as usize;
        let id = loop {
            match slots[s] {
                0 => {
                    keys.push(k);
                    slots[s] = keys.len() as u32;
                    break keys.len() as u32 - 1;
                }
                sid if keys[sid as usize - 1] == k => break sid - 1,
                _ => s = (s + 1) & mask,
            }
        };
        ids.push(id);
        last = Some((k, id));
    }
    // Ranks in ascending key order.
    let mut order: Vec<u32> = (0..keys.len() as u32).collect();
    order.sort_unstable_by_key(|&id| keys[id as usize]);
    let mut rank = vec![0u32; keys.len()];
    for (r, &id) in order.iter().enumerate() {
        rank[id as usize] = r as u32;
    }
    let k = keys.len();
    let w = index_width(k);
    let mut out = Vec::with_capacity(4 + 8 * k + w * n + 2 * n);
    out.extend_from_slice(&(k as u32).to_le_bytes());
    for c in 0..4 {
        for &id in &order {
            out.extend_from_slice(&((keys[id as usize] >> (16 * c)) as u16).to_le_bytes());
        }
    }
    if w == 1 {
        out.extend(ids.iter().map(|&id| rank[id as usize] as u8));
    } else {
        for &id in &ids {
            out.extend_from_slice(&(rank[id as usize] as u16).to_le_bytes());
        }
    }
    out.extend_from_slice(&planar[8 * n..]);
    out
}

/// Expands a palette-coded voxel frame of `n` blocks back into the planar frame
/// (`VOXEL_RECORD_LEN * n` bytes). The values themselves are checked by the caller.
pub fn palette_decode(stored: &[u8], n: usize) -> Result<Vec<u8>, String> {
    if stored.len() < 4 {
        return Err(format!("a palette-coded voxel frame of {} bytes (at least 4)", stored.len()));
    }
    let k = u32::from_le_bytes([stored[0], stored[1], stored[2], stored[3]]) as usize;
    if k == 0 || k > n {
        return Err(format!("a palette of {k} entries for {n} blocks (1 to {n})"));
    }
    let w = index_width(k);
    let want = 4 + 8 * k + w * n + 2 * n;
    if stored.len() != want {
        return Err(format!("decompresses to {} bytes, a palette of {k} entries needs {want}", stored.len()));
    }
    let palette = &stored[4..4 + 8 * k];
    let index = &stored[4 + 8 * k..4 + 8 * k + w * n];
    let mut idx: Vec<u16> = Vec::with_capacity(n);
    if w == 1 {
        idx.extend(index.iter().map(|&v| v as u16));
    } else {
        idx.extend(index.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])));
    }
    if let Some((i, &v)) = idx.iter().enumerate().find(|&(_, &v)| v as usize >= k) {
        return Err(format!("block {i} indexes palette entry {v} of {k}"));
    }
    let mut out = vec![0u8; VOXEL_RECORD_LEN * n];
    for c in 0..4 {
        let table = &palette[2 * c * k..2 * (c + 1) * k];
        let plane = &mut out[2 * c * n..2 * (c + 1) * n];
        for (o, &v) in plane.chunks_exact_mut(2).zip(&idx) {
            o.copy_from_slice(&table[2 * v as usize..2 * v as usize + 2]);
        }
    }
    out[8 * n..].copy_from_slice(&stored[4 + 8 * k + w * n..]);
    Ok(out)
}

/// Delta-codes a direction frame in place: rows of `row` blocks (x fastest); within a row,
/// a block whose value and left neighbour's value are both non-zero stores
/// `((a - left) mod M) + 1` (`M` the quantisation's largest value), any other block its value.
pub fn delta_encode(plane: &mut [u8], row: usize, q: Quant) {
    // From a copy, so that each block sees its neighbour's value and the loop vectorises.
    let src = plane.to_vec();
    match q {
        Quant::U8 => {
            for (out, r) in plane.chunks_exact_mut(row).zip(src.chunks_exact(row)) {
                for (o, (&a, &p)) in out[1..].iter_mut().zip(r[1..].iter().zip(r)) {
                    // (a - p) mod 255 + 1 for a, p in 1..=255, without a division.
                    let t = a as u16 + 255 - p as u16;
                    let d = if t >= 255 { t - 254 } else { t + 1 };
                    *o = if a != 0 && p != 0 { d as u8 } else { a };
                }
            }
        }
        Quant::U16 => {
            let at = |r: &[u8], x: usize| u16::from_le_bytes([r[2 * x], r[2 * x + 1]]) as u32;
            for (out, r) in plane.chunks_exact_mut(2 * row).zip(src.chunks_exact(2 * row)) {
                for x in 1..row {
                    let (a, p) = (at(r, x), at(r, x - 1));
                    if a != 0 && p != 0 {
                        out[2 * x..2 * x + 2].copy_from_slice(&(((a + 65535 - p) % 65535 + 1) as u16).to_le_bytes());
                    }
                }
            }
        }
    }
}

/// Undoes [`delta_encode`] in place. Every byte string decodes (the alphabet has no holes).
pub fn delta_decode(plane: &mut [u8], row: usize, q: Quant) {
    match q {
        Quant::U8 => {
            for r in plane.chunks_exact_mut(row) {
                for x in 1..r.len() {
                    let (v, p) = (r[x] as u32, r[x - 1] as u32);
                    if v != 0 && p != 0 {
                        r[x] = ((v + p - 2) % 255 + 1) as u8;
                    }
                }
            }
        }
        Quant::U16 => {
            for r in plane.chunks_exact_mut(2 * row) {
                let at = |r: &[u8], x: usize| u16::from_le_bytes([r[2 * x], r[2 * x + 1]]) as u32;
                for x in 1..row {
                    let (v, p) = (at(r, x), at(r, x - 1));
                    if v != 0 && p != 0 {
                        r[2 * x..2 * x + 2].copy_from_slice(&(((v + p - 2) % 65535 + 1) as u16).to_le_bytes());
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A planar frame of `n` blocks from per-block keys and normals.
    fn planar(keys: &[u64], normals: &[u16]) -> Vec<u8> {
        let n = keys.len();
        let mut out = vec![0u8; VOXEL_RECORD_LEN * n];
        for (i, &k) in keys.iter().enumerate() {
            for c in 0..4 {
                out[2 * (c * n + i)..2 * (c * n + i) + 2].copy_from_slice(&((k >> (16 * c)) as u16).to_le_bytes());
            }
            out[8 * n + 2 * i..8 * n + 2 * i + 2].copy_from_slice(&normals[i].to_le_bytes());
        }
        out
    }

    proptest! {
        #[test]
        fn palettes_round_trip_with_one_and_two_byte_indices(
            values in proptest::collection::vec(any::<u64>(), 1..40),
            picks in proptest::collection::vec((any::<prop::sample::Index>(), any::<u16>()), 1..700),
        ) {
            let keys: Vec<u64> = picks.iter().map(|(i, _)| values[i.index(values.len())]).collect();
            let normals: Vec<u16> = picks.iter().map(|&(_, m)| m).collect();
            let raw = planar(&keys, &normals);
            let enc = palette_encode(&raw, keys.len());
            prop_assert_eq!(palette_decode(&enc, keys.len()).unwrap(), raw);
        }

        #[test]
        fn deltas_round_trip(plane in proptest::collection::vec(prop_oneof![Just(0u8), any::<u8>()], 64)) {
            for q in [Quant::U8, Quant::U16] {
                let mut p = plane.clone();
                delta_encode(&mut p, 16 / q.bytes(), q);
                delta_decode(&mut p, 16 / q.bytes(), q);
                prop_assert_eq!(&p, &plane);
            }
        }
    }

    #[test]
    fn a_palette_is_ascending_and_indices_widen_past_256_entries() {
        // 300 distinct keys, given in descending order.
        let keys: Vec<u64> = (0..600u64).map(|i| (299 - i / 2) * 0x0001_0003_0005_0007).collect();
        let raw = planar(&keys, &vec![0; keys.len()]);
        let enc = palette_encode(&raw, keys.len());
        assert_eq!(u32::from_le_bytes(enc[..4].try_into().unwrap()), 300);
        assert_eq!(enc.len(), 4 + 8 * 300 + 2 * 600 + 2 * 600);
        let reds: Vec<u16> = enc[4..4 + 600].chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        assert!(reds.windows(2).all(|w| w[0] < w[1]), "ascending");
        assert_eq!(palette_decode(&enc, 600).unwrap(), raw);
        // One value: one entry, one-byte indices, all zero.
        let raw = planar(&[5; 64], &[9; 64]);
        let enc = palette_encode(&raw, 64);
        assert_eq!(enc.len(), 4 + 8 + 64 + 128);
        assert!(enc[12..76].iter().all(|&b| b == 0));
    }

    #[test]
    fn a_lying_palette_is_refused_by_what_is_wrong() {
        let keys: Vec<u64> = (0..64).map(|i| i % 3).collect();
        let good = palette_encode(&planar(&keys, &[0; 64]), 64);
        let with = |f: &dyn Fn(&mut Vec<u8>)| {
            let mut b = good.clone();
            f(&mut b);
            palette_decode(&b, 64).unwrap_err()
        };
        assert!(with(&|b| b[..4].copy_from_slice(&0u32.to_le_bytes())).contains("palette of 0 entries"));
        assert!(with(&|b| b[..4].copy_from_slice(&65u32.to_le_bytes())).contains("palette of 65 entries for 64 blocks"));
        assert!(with(&|b| b[..4].copy_from_slice(&4u32.to_le_bytes())).contains("needs"));
        assert!(with(&|b| b.truncate(3)).contains("at least 4"));
        assert!(with(&|b| b.push(0)).contains("needs"));
        assert!(with(&|b| b[4 + 24 + 10] = 3).contains("block 10 indexes palette entry 3 of 3"));
    }

    #[test]
    fn deltas_keep_zero_for_no_value_and_store_small_steps_near_one() {
        let mut p = vec![0, 10, 11, 9, 0, 255, 1, 0];
        delta_encode(&mut p, 8, Quant::U8);
        assert_eq!(p, vec![0, 10, 2, 254, 0, 255, 2, 0]);
        delta_decode(&mut p, 8, Quant::U8);
        assert_eq!(p, vec![0, 10, 11, 9, 0, 255, 1, 0]);
        // Rows are independent: the first block of a row stores its value.
        let mut p = vec![7, 8, 7, 8];
        delta_encode(&mut p, 2, Quant::U8);
        assert_eq!(p, vec![7, 2, 7, 2]);
        let mut p: Vec<u8> = [1u16, 65535, 3].iter().flat_map(|v| v.to_le_bytes()).collect();
        delta_encode(&mut p, 3, Quant::U16);
        let got: Vec<u16> = p.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        assert_eq!(got, vec![1, 65535, 4]);
    }
}
