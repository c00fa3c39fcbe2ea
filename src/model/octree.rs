//! The octree's hierarchy filter (DESIGN 2): how a block of level `L + 1` is made from its
//! eight children of level `L`, for the voxel records (emission, extinction, normal) and for
//! the attenuation of each stored direction. Pure arithmetic; how records are stored and
//! streamed into levels is the packer's (`store::pack`).

/// The hierarchy filter for attenuation (DESIGN 2). Stored in the `.fv` header: the values are
/// the format's and are never reused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Filter {
    /// The paper's: geometric mean of the children's attenuation (mean optical depth).
    Geometric = 1,
    /// Emission-weighted arithmetic mean of the children's attenuation: keeps each block's
    /// contribution `e * A` equal to the scaled sum of its children's.
    EnergyPreserving = 2,
}

/// Combines child records into parents, for one kind of record.
pub(crate) trait Hierarchy: Sync {
    type Rec: Copy + Default + Send + Sync;
    type Acc: Copy + Default + Send + Sync;
    fn add(&self, acc: &mut Self::Acc, child: &Self::Rec);
    fn finish(&self, acc: &Self::Acc) -> Self::Rec;
    /// Whether a record that stores nothing also counts for nothing in its parent, so that
    /// levels can be fed only their records that store something.
    fn sparse(&self) -> bool;
    /// Whether an accumulator has had nothing but such records (its parent stores nothing).
    fn blank(&self, acc: &Self::Acc) -> bool;
}

/// Voxel record: premultiplied emission, extinction, unit normal.
#[derive(Clone, Copy, Default)]
pub(crate) struct VoxelRec {
    pub(crate) e: [f32; 3],
    pub(crate) sigma: f32,
    pub(crate) n: [f32; 3],
}

#[derive(Clone, Copy, Default)]
pub(crate) struct VoxelAcc {
    e: [f64; 3],
    sigma: f64,
    nw: [f64; 3],
}

/// The voxel records' filter: emission summed (a parent's splat is twice as wide), extinction
/// averaged, normals weighted by emission.
pub(crate) struct VoxelFilter;
impl Hierarchy for VoxelFilter {
    type Rec = VoxelRec;
    type Acc = VoxelAcc;
    fn add(&self, acc: &mut VoxelAcc, c: &VoxelRec) {
        let w = (c.e[0] + c.e[1] + c.e[2]) as f64;
        for k in 0..3 {
            acc.e[k] += c.e[k] as f64;
            acc.nw[k] += c.n[k] as f64 * w;
        }
        acc.sigma += c.sigma as f64;
    }
    fn finish(&self, a: &VoxelAcc) -> VoxelRec {
        // A block's splat is 2x wider, so its emission is a quarter of its children's sum.
        let len = (a.nw[0] * a.nw[0] + a.nw[1] * a.nw[1] + a.nw[2] * a.nw[2]).sqrt();
        let n = if len > 1e-12 { [(a.nw[0] / len) as f32, (a.nw[1] / len) as f32, (a.nw[2] / len) as f32] } else { [0.0; 3] };
        // Extinction: the mean over the block's 8 child cells (outside the volume counts as 0).
        VoxelRec { e: [(a.e[0] / 4.0) as f32, (a.e[1] / 4.0) as f32, (a.e[2] / 4.0) as f32], sigma: (a.sigma / 8.0) as f32, n }
    }
    fn sparse(&self) -> bool {
        // A record without extinction has no emission and adds zeros.
        true
    }
    fn blank(&self, a: &VoxelAcc) -> bool {
        a.sigma == 0.0 && a.e == [0.0; 3] && a.nw == [0.0; 3]
    }
}

/// Attenuation record for one direction: optical depth, attenuation (computed only where the
/// block emits: elsewhere it is never stored nor weighted), and the block's emission weight.
#[derive(Clone, Copy, Default)]
pub(crate) struct AttRec {
    pub(crate) tau: f64,
    pub(crate) a: f64,
    pub(crate) w: f64,
}

#[derive(Clone, Copy, Default)]
pub(crate) struct AttAcc {
    tau_sum: f64,
    count: f64,
    wa: f64,
    w: f64,
}

/// One direction's attenuation filter.
pub(crate) struct AttFilter(pub(crate) Filter);
impl Hierarchy for AttFilter {
    type Rec = AttRec;
    type Acc = AttAcc;
    fn add(&self, acc: &mut AttAcc, c: &AttRec) {
        if self.0 == Filter::EnergyPreserving {
            // Only emitting children count; a parent with none is empty and never stored.
            if c.w > 0.0 {
                acc.wa += c.w * c.a;
                acc.w += c.w;
            }
            return;
        }
        acc.tau_sum += c.tau;
        acc.count += 1.0;
        acc.w += c.w;
    }
    fn finish(&self, a: &AttAcc) -> AttRec {
        let w = a.w / 4.0;
        let mean_tau = if a.count > 0.0 { a.tau_sum / a.count } else { 0.0 };
        match self.0 {
            Filter::EnergyPreserving if a.w > 0.0 => {
                // The optical depth is only counted by the geometric mean: not computed here.
                AttRec { tau: 0.0, a: a.wa / a.w, w }
            }
            Filter::EnergyPreserving => AttRec::default(),
            Filter::Geometric => AttRec { tau: mean_tau, a: if w > 0.0 { (-mean_tau).exp() } else { 0.0 }, w },
        }
    }
    fn sparse(&self) -> bool {
        // The geometric mean counts every child, emitting or not.
        self.0 == Filter::EnergyPreserving
    }
    fn blank(&self, a: &AttAcc) -> bool {
        a.w == 0.0 && a.wa == 0.0
    }
}
