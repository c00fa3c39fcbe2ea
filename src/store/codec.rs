//! The two filters between a frame's blocks and zstd (docs/format.md, "Frames"), both lossless.
//!
//! - Voxel frames are stored as a palette: the distinct (emission, extinction) values of the
//!   brick, ascending, and one index per block. At level 0 those four halves are a function
//!   of the scalar alone, so a brick holds about as many distinct values as distinct scalars,
//!   and the index plane compresses like the scalar does instead of like four noisy planes.
//! - Direction frames hold a value only for the blocks that emit (which the voxel frame says:
//!   the others are never splatted, so their attenuation is never read), each stored as its
//!   difference from the one before: consecutive emitting blocks are mostly neighbours along
//!   a row of material, and differ by little. A brick a fifth of whose blocks emit (bonsai)
//!   compresses a fifth of the bytes.
//!
//! Decoding is checked: any bytes either decode to a frame of the right size or give an
//! error that says what is wrong; nothing here panics or allocates more than the frame.

use super::format::{Quant, VOXEL_RECORD_LEN};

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
pub(crate) fn palette_encode(planar: &[u8], n: usize) -> Vec<u8> {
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
pub(crate) fn palette_decode(stored: &[u8], n: usize) -> Result<Vec<u8>, String> {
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

/// Codes a direction frame (format version 3): the values of the brick's active blocks
/// (`values`, `q.bytes()` each, little-endian, in block order), each stored as its difference
/// from the one before (the first from 0), modulo 2^8 or 2^16. Every byte string of the right
/// length decodes.
pub(crate) fn sequence_encode(values: &mut [u8], q: Quant) {
    match q {
        Quant::U8 => {
            let mut prev = 0u8;
            for v in values.iter_mut() {
                let a = *v;
                *v = a.wrapping_sub(prev);
                prev = a;
            }
        }
        Quant::U16 => {
            let mut prev = 0u16;
            for c in values.chunks_exact_mut(2) {
                let a = u16::from_le_bytes([c[0], c[1]]);
                c.copy_from_slice(&a.wrapping_sub(prev).to_le_bytes());
                prev = a;
            }
        }
    }
}

/// Undoes [`sequence_encode`] and places the values at the `active` blocks (increasing, below
/// `n`) of a plane of `n` blocks, the others 0. The stored frame must hold exactly one value
/// per active block.
pub(crate) fn sequence_decode(stored: &[u8], active: &[u32], n: usize, q: Quant) -> Result<Vec<u8>, String> {
    let k = q.bytes();
    if stored.len() != active.len() * k {
        return Err(format!("{} bytes for {} blocks with emission: needs {}", stored.len(), active.len(), active.len() * k));
    }
    let mut plane = vec![0u8; n * k];
    match q {
        Quant::U8 => {
            let mut prev = 0u8;
            for (&i, &d) in active.iter().zip(stored) {
                prev = prev.wrapping_add(d);
                plane[i as usize] = prev;
            }
        }
        Quant::U16 => {
            let mut prev = 0u16;
            for (&i, c) in active.iter().zip(stored.chunks_exact(2)) {
                prev = prev.wrapping_add(u16::from_le_bytes([c[0], c[1]]));
                plane[2 * i as usize..2 * i as usize + 2].copy_from_slice(&prev.to_le_bytes());
            }
        }
    }
    Ok(plane)
}

/// Whether block `i` of a planar voxel frame of `n` blocks (as decoded) emits: one of its
/// emission halves is not zero (either sign). Direction frames hold values for these blocks.
#[inline]
pub(crate) fn emits(planar: &[u8], n: usize, i: usize) -> bool {
    (0..3).any(|c| planar[2 * (c * n + i)] != 0 || planar[2 * (c * n + i) + 1] & 0x7f != 0)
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

    proptest! {
        #[test]
        fn sequences_round_trip_at_the_active_blocks(plane in proptest::collection::vec(any::<u8>(), 64), mask in proptest::collection::vec(any::<bool>(), 32)) {
            for q in [Quant::U8, Quant::U16] {
                let k = q.bytes();
                let n = 64 / k;
                let active: Vec<u32> = (0..n as u32).filter(|&i| mask[i as usize % 32]).collect();
                let mut values: Vec<u8> = active.iter().flat_map(|&i| plane[k * i as usize..k * i as usize + k].to_vec()).collect();
                sequence_encode(&mut values, q);
                let back = sequence_decode(&values, &active, n, q).unwrap();
                for i in 0..n {
                    let want = if active.contains(&(i as u32)) { &plane[k * i..k * i + k] } else { &[0u8, 0][..k] };
                    prop_assert_eq!(&back[k * i..k * i + k], want);
                }
            }
        }
    }

    #[test]
    fn a_sequence_of_the_wrong_length_is_refused() {
        let active = [1u32, 5, 6];
        assert!(sequence_decode(&[1, 2], &active, 8, Quant::U8).unwrap_err().contains("2 bytes for 3 blocks with emission: needs 3"));
        assert!(sequence_decode(&[1, 2, 3, 4], &active, 8, Quant::U8).is_err());
        assert!(sequence_decode(&[0; 6], &active, 8, Quant::U16).is_ok());
        let mut v = vec![10, 11, 9, 255, 0];
        sequence_encode(&mut v, Quant::U8);
        assert_eq!(v, vec![10, 1, 254, 246, 1]);
    }

}
