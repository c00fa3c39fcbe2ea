use crate::model::octree::{AttFilter, AttRec};
use super::*;
use super::pyramid::{AttPyramid, AttStore, Pyramid, Replay, Topology};

/// Level-0 slices of random blocks that emit (weights and attenuation random, some
/// slices and rows empty), fed to the generic pyramid sparse and to the shared topology
/// with a direction's `AttPyramid`: the same slabs, in the same order, the same stored
/// bytes at every record (attenuation is at least 0.05, so every record stores a non-zero
/// value and the generic pyramid's zeros mark where there are none).
#[test]
fn the_shared_topology_gives_the_generic_pyramid_s_slabs() {
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut rand = move || {
        seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = seed;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    for (dims, brick, quant, density) in [([37u64, 21, 45], 4u64, Quant::U8, 0.3), ([16, 16, 16], 2, Quant::U16, 0.05), ([9, 33, 70], 8, Quant::U8, 0.9), ([64, 8, 5], 4, Quant::U16, 0.5)] {
        let layout = Layout::new(dims, brick).unwrap();
        let [nx, ny, nz] = dims.map(|d| d as usize);
        let pnx = layout.level_dims.get(1).map_or(0, |d| d[0] as usize);
        let mut generic = Pyramid::new(AttStore(AttFilter(Filter::EnergyPreserving), quant), &layout);
        let mut topology = Topology::new(&layout);
        let mut direction = AttPyramid::new(quant, &layout);
        type Slabs = Vec<(usize, usize, Vec<u8>)>;
        let (mut want, mut got): (Slabs, Slabs) = (Vec::new(), Vec::new());
        for z in 0..nz {
            // Some slices and some rows are empty.
            let slice_empty = rand() < 0.1;
            let (mut idx, mut parent, mut w, mut a) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for y in 0..ny {
                let row_empty = rand() < 0.2;
                for x in 0..nx {
                    if !slice_empty && !row_empty && rand() < density {
                        idx.push((x + nx * y) as u32);
                        parent.push((x / 2 + pnx * (y / 2)) as u32);
                        w.push(((rand() * 3.0) as f32 + 1e-3) as f64);
                        a.push(0.05 + 0.95 * rand());
                    }
                }
            }
            let recs: Vec<AttRec> = a.iter().zip(&w).map(|(&a, &w)| AttRec { tau: 0.0, a, w }).collect();
            let last = z + 1 == nz;
            generic.push_sparse(z, &idx, &parent, &recs, &mut |l, s, buf| want.push((l, s, buf.to_vec())));
            if last {
                generic.finish(&mut |l, s, buf| want.push((l, s, buf.to_vec())));
            }
            let mut flushes = Vec::new();
            topology.push(0, z, &parent, &w, &mut flushes);
            if last {
                topology.finish(&mut flushes);
            }
            let mut replay = Replay { flushes: &flushes, next: 0 };
            direction.push(0, z, &idx, &parent, &w, &a, &mut replay, &mut |l, s, buf| got.push((l, s, buf.to_vec())));
            if last {
                direction.finish(&mut replay, &mut |l, s, buf| got.push((l, s, buf.to_vec())));
            }
            assert_eq!(replay.next, flushes.len(), "slice {z}: every flush replayed");
        }
        assert_eq!(want.len(), got.len(), "{dims:?}: slabs");
        let k = quant.bytes();
        let mut records = 0;
        for ((wl, ws, wb), (gl, gs, gb)) in want.iter().zip(&got) {
            assert_eq!((wl, ws, wb.len()), (gl, gs, gb.len()), "{dims:?}: slab order");
            for (i, (wr, gr)) in wb.chunks_exact(k).zip(gb.chunks_exact(k)).enumerate() {
                if wr.iter().any(|&v| v != 0) {
                    records += 1;
                    assert_eq!(wr, gr, "{dims:?}: level {wl} slab {ws} record {i}");
                }
            }
        }
        assert!(records > 100, "{dims:?}: {records} records compared");
        assert!(want.iter().any(|(l, _, _)| *l + 1 == layout.levels()), "{dims:?}: the top level was reached");
    }
}

#[test]
fn the_options_builder_refuses_what_a_pack_would_and_names_it() {
    assert!(PackOptions::builder().build().is_ok());
    for (opts, needle) in [
        (PackOptions::builder().brick(3), "brick size 3"),
        (PackOptions::builder().brick(512), "brick size 512"),
        (PackOptions::builder().zstd_level(0), "zstd level 0"),
        (PackOptions::builder().classify_samples(9), "not 9"),
    ] {
        let e = opts.build().unwrap_err().to_string();
        assert!(e.contains(needle), "{e:?} lacks {needle:?}");
    }
}
