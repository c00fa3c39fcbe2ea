//! How the directions are shared out among passes, from the memory budget alone (never the
//! thread count: the file's bytes depend on the job alone).

use crate::store::format::VOXEL_RECORD_LEN;
use super::PackOptions;
use super::groups::{BATCH_BYTES_PER_CELL, SWEEP_BATCH};

/// Which directions sweep in pass 1, which in the later groups, and how the groups run.
pub(super) struct Plan {
    /// Slices a group holds in flight at once.
    pub(super) batch: usize,
    /// The ascending directions swept in pass 1, beside the voxels.
    pub(super) first_group: Vec<usize>,
    /// The later groups: their directions, and whether they sweep in descending z.
    pub(super) groups: Vec<(Vec<usize>, bool)>,
    /// The later groups in waves run side by side (indices into `groups`).
    pub(super) waves: Vec<Vec<usize>>,
}

impl Plan {
    /// For slices of `slice` voxels.
    pub(super) fn new(slice: usize, opts: &PackOptions) -> Plan {
        let b = opts.brick as usize;
        // Directions with d_z <= 0 sweep in ascending z, d_z = +1 in descending z. A direction
        // in flight holds at most two f64 state slices, a slice of records and accumulators, and
        // one slab of stored attenuation per level (a third more for the levels above 0): as many
        // share a group as the budget allows. Denser sets keep up to `order` state slices and the
        // shared extinction window.
        let set = opts.directions;
        let per_direction = slice as u64 * (8 * (1 + set.order() as u64) + 24 + 8) + (slice * b * opts.quant.bytes()) as u64 * 4 / 3;
        let group = ((opts.memory_budget / per_direction.max(1)) as usize).clamp(1, set.count());
        // A group in flight holds a batch of slices besides.
        let batch = ((opts.memory_budget / 8) / (slice as u64 * BATCH_BYTES_PER_CELL).max(1)).clamp(1, SWEEP_BATCH as u64) as usize;
        let batch_bytes = batch as u64 * slice as u64 * BATCH_BYTES_PER_CELL;
        // Pass 1 holds a slab of voxel records per level and two batches (one classified, one
        // being swept): the ascending directions that still fit beside them are swept in pass 1,
        // from the slices as they are read.
        let voxel_bytes = (slice * b * VOXEL_RECORD_LEN) as u64 * 4 / 3 + 2 * batch_bytes;
        let in_pass1 = (opts.memory_budget.saturating_sub(voxel_bytes) / per_direction.max(1)) as usize;
        let ascending: Vec<usize> = (0..set.count()).filter(|&d| set.vector(d)[2] <= 0).collect();
        let descending: Vec<usize> = (0..set.count()).filter(|&d| set.vector(d)[2] > 0).collect();
        let first_group: Vec<usize> = ascending[..in_pass1.min(group).min(ascending.len())].to_vec();
        // The directions after pass 1 split into at least two groups where there are enough, so
        // that a wave has two streams with no barrier between them (two measured quicker than
        // one or three); a fixed number, not the thread count.
        let per_group = |n: usize| group.min(n.div_ceil(2)).max(1);
        let mut groups: Vec<(Vec<usize>, bool)> = Vec::new();
        let rest = &ascending[first_group.len()..];
        for chunk in rest.chunks(per_group(rest.len())) {
            groups.push((chunk.to_vec(), false));
        }
        for chunk in descending.chunks(per_group(descending.len())) {
            groups.push((chunk.to_vec(), true));
        }
        // Groups after pass 1 run side by side, in waves of as many as the budget holds (at
        // least one).
        let mut waves: Vec<Vec<usize>> = Vec::new();
        let mut held = u64::MAX;
        for (g, (dirs, _)) in groups.iter().enumerate() {
            let bytes = dirs.len() as u64 * per_direction + batch_bytes;
            if held.saturating_add(bytes) > opts.memory_budget {
                waves.push(Vec::new());
                held = 0;
            }
            waves.last_mut().expect("a wave").push(g);
            held += bytes;
        }
        Plan { batch, first_group, groups, waves }
    }
}
