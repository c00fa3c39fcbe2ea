//! Static distribution of bricks among ranks (paper section 4.4, figure 5).
//!
//! The bricks of each level are dealt round-robin, in index order, to R ranks: a rank renders
//! the same bricks in every frame, reads only those, and needs nothing from the other ranks
//! while it renders. Because the image is a sum of per-block contributions, the partial images
//! of the ranks add up to the single-process image, bit for bit (the fixed-point film's sum is
//! exact and commutative).
//!
//! Two exceptions read bricks that are not a rank's own, and every rank reads them for itself
//! (so still no communication): the eye-inside division reads level-0 extinction along the eye
//! ray, and view-refined attenuation reads one whole coarse level.

use crate::store::format::Layout;

/// Rank `rank` of `ranks`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub struct Part {
    pub rank: u32,
    pub ranks: u32,
}

impl Part {
    /// The whole job: one rank.
    pub const WHOLE: Part = Part { rank: 0, ranks: 1 };

    pub fn new(rank: u32, ranks: u32) -> Result<Part, String> {
        if ranks == 0 {
            return Err("a job has at least one rank".into());
        }
        if rank >= ranks {
            return Err(format!("rank {rank} is out of range for {ranks} ranks (ranks count from 0)"));
        }
        Ok(Part { rank, ranks })
    }

    /// Parses `r/R`.
    pub fn parse(s: &str) -> Result<Part, String> {
        let (r, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: expected RANK/RANKS, as 0/4"))?;
        let r: u32 = r.trim().parse().map_err(|_| format!("{s:?}: rank {r:?} is not a whole number"))?;
        let n: u32 = n.trim().parse().map_err(|_| format!("{s:?}: rank count {n:?} is not a whole number"))?;
        Part::new(r, n)
    }

    /// Whether this rank renders `brick`.
    pub fn owns(&self, layout: &Layout, brick: u64) -> bool {
        owner(layout, brick, self.ranks) == self.rank
    }
}

/// The rank that renders `brick` among `ranks`: round-robin over the bricks of its level in
/// index order (x fastest), each level starting one rank further on, so that the single brick
/// of the top level and the first bricks of the others do not all land on rank 0.
pub fn owner(layout: &Layout, brick: u64, ranks: u32) -> u32 {
    let (l, c) = layout.brick_at(brick);
    let lb = layout.level_bricks[l];
    let local = c[0] + lb[0] * (c[1] + lb[1] * c[2]);
    ((local + l as u64) % ranks as u64) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_brick_has_exactly_one_owner_and_ranks_get_even_shares() {
        let layout = Layout::new([100, 37, 64], 8).unwrap();
        let total = *layout.level_start.last().unwrap();
        for ranks in [1u32, 2, 3, 7, 16] {
            let mut count = vec![0u64; ranks as usize];
            for b in 0..total {
                let owners: Vec<u32> = (0..ranks).filter(|&r| Part { rank: r, ranks }.owns(&layout, b)).collect();
                assert_eq!(owners.len(), 1, "brick {b} with {ranks} ranks: owners {owners:?}");
                count[owners[0] as usize] += 1;
            }
            // Round-robin within each level: shares differ by at most one brick per level.
            let (lo, hi) = (count.iter().min().unwrap(), count.iter().max().unwrap());
            assert!(hi - lo <= layout.levels() as u64, "{ranks} ranks: {count:?}");
        }
    }

    #[test]
    fn parse_names_what_is_wrong() {
        assert_eq!(Part::parse("2/4").unwrap(), Part { rank: 2, ranks: 4 });
        assert!(Part::parse("4/4").unwrap_err().contains("out of range"));
        assert!(Part::parse("0/0").unwrap_err().contains("at least one"));
        assert!(Part::parse("a/4").unwrap_err().contains("\"a\""));
        assert!(Part::parse("3").unwrap_err().contains("RANK/RANKS"));
    }
}
