//! Static distribution of bricks among ranks (paper section 4.4, figure 5).
//!
//! The bricks of each level are dealt to R ranks once, from the index alone: a rank renders
//! the same bricks in every frame, reads only those, and needs nothing from the other ranks
//! while it renders. Two deals:
//! - round-robin (the paper's): in index order;
//! - weighted: largest voxel frame first, each to the rank with the least so far (greedy LPT),
//!   which evens out bricks that are nearly empty against full ones, and does not line ranks up
//!   in columns when a level's brick rows are a multiple of R (round-robin in x-fastest order
//!   then gives rank r every brick with x = r mod R). `fvtool balance` measures both. Because the image is a sum of per-block contributions, the partial images
//! of the ranks add up to the single-process image, bit for bit (the fixed-point film's sum is
//! exact and commutative).
//!
//! Two exceptions read bricks that are not a rank's own, and every rank reads them for itself
//! (so still no communication): the eye-inside division reads level-0 extinction along the eye
//! ray, and view-refined attenuation reads one whole coarse level.

use crate::store::format::{IndexEntry, Layout};

/// Rank `rank` of `ranks`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub struct Part {
    /// This rank, from 0.
    pub rank: u32,
    /// Ranks in the job.
    pub ranks: u32,
}

/// A rank's share that cannot be.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
#[allow(missing_docs, reason = "a variant's fields are what its message names")]
pub enum PartError {
    /// Zero ranks.
    #[error("a job has at least one rank")]
    NoRanks,
    /// A rank past the last.
    #[error("rank {rank} is out of range for {ranks} ranks (ranks count from 0)")]
    OutOfRange { rank: u32, ranks: u32 },
    /// Not `RANK/RANKS`.
    #[error("{text:?}: {detail}")]
    Syntax { text: String, detail: String },
}

impl Part {
    /// The whole job: one rank.
    pub const WHOLE: Part = Part { rank: 0, ranks: 1 };

    /// Rank `rank` of `ranks`.
    pub fn new(rank: u32, ranks: u32) -> Result<Part, PartError> {
        if ranks == 0 {
            return Err(PartError::NoRanks);
        }
        if rank >= ranks {
            return Err(PartError::OutOfRange { rank, ranks });
        }
        Ok(Part { rank, ranks })
    }

    /// Parses `r/R`.
    pub fn parse(s: &str) -> Result<Part, PartError> {
        let syntax = |detail: String| PartError::Syntax { text: s.to_string(), detail };
        let (r, n) = s.split_once('/').ok_or_else(|| syntax("expected RANK/RANKS, as 0/4".into()))?;
        let r: u32 = r.trim().parse().map_err(|_| syntax(format!("rank {r:?} is not a whole number")))?;
        let n: u32 = n.trim().parse().map_err(|_| syntax(format!("rank count {n:?} is not a whole number")))?;
        Part::new(r, n)
    }

    /// Whether this rank renders `brick` under `assignment` (made for this rank count).
    pub fn owns(&self, assignment: &Assignment, brick: u64) -> bool {
        debug_assert_eq!(assignment.ranks, self.ranks);
        assignment.owner(brick) == self.rank
    }
}

/// How bricks are dealt to ranks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, serde::Serialize)]
pub enum Distribution {
    /// In index order (paper figure 5).
    RoundRobin,
    /// Largest voxel frame first, to the least-loaded rank.
    #[default]
    Weighted,
}

/// The owner of every brick of a file among some number of ranks.
#[derive(Clone, Debug)]
pub struct Assignment {
    /// Ranks dealt to.
    pub ranks: u32,
    owner: Vec<u32>,
}

impl Assignment {
    /// Deals the bricks of `entries` to `ranks` ranks, as `how` says.
    pub fn new(layout: &Layout, entries: &[IndexEntry], ranks: u32, how: Distribution) -> Assignment {
        let ranks = ranks.max(1);
        let total = entries.len() as u64;
        let owner = match how {
            Distribution::RoundRobin => (0..total).map(|b| owner(layout, b, ranks)).collect(),
            Distribution::Weighted => {
                let mut owner = vec![0u32; entries.len()];
                for l in 0..layout.levels() {
                    let (start, end) = (layout.level_start[l], layout.level_start[l + 1]);
                    let mut bricks: Vec<u64> = (start..end).collect();
                    // Heaviest first; ties in index order, so every rank computes the same deal.
                    bricks.sort_by_key(|&b| (std::cmp::Reverse(entries[b as usize].frames[0].len), b));
                    let mut heap: std::collections::BinaryHeap<std::cmp::Reverse<(u64, u32)>> = (0..ranks).map(|r| std::cmp::Reverse((0u64, r))).collect();
                    for b in bricks {
                        let std::cmp::Reverse((load, r)) = heap.pop().expect("at least one rank");
                        owner[b as usize] = r;
                        // Empty bricks weigh nothing but still need an owner: count them as one
                        // byte so they spread too.
                        heap.push(std::cmp::Reverse((load + entries[b as usize].frames[0].len.max(1) as u64, r)));
                    }
                }
                owner
            }
        };
        Assignment { ranks, owner }
    }

    /// The rank that renders `brick`.
    pub fn owner(&self, brick: u64) -> u32 {
        self.owner[brick as usize]
    }
}

/// The rank that renders `brick` among `ranks` under round-robin: round-robin over the bricks of its level in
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
        let entries: Vec<IndexEntry> = (0..total).map(|b| IndexEntry::empty(layout.brick_at(b).0 as u8, [0; 3], crate::model::directions::Set::PAPER)).collect();
        for ranks in [1u32, 2, 3, 7, 16] {
            let rr = Assignment::new(&layout, &entries, ranks, Distribution::RoundRobin);
            let mut count = vec![0u64; ranks as usize];
            for b in 0..total {
                let owners: Vec<u32> = (0..ranks).filter(|&r| Part { rank: r, ranks }.owns(&rr, b)).collect();
                assert_eq!(owners.len(), 1, "brick {b} with {ranks} ranks: owners {owners:?}");
                count[owners[0] as usize] += 1;
            }
            // Round-robin within each level: shares differ by at most one brick per level.
            let (lo, hi) = (count.iter().min().unwrap(), count.iter().max().unwrap());
            assert!(hi - lo <= layout.levels() as u64, "{ranks} ranks: {count:?}");
        }
    }

    #[test]
    fn the_weighted_deal_evens_out_unequal_bricks() {
        // One level of 64 bricks whose voxel frames weigh 1..=64: 8 ranks get within one
        // brick's weight of each other, and the deal depends on nothing but the index.
        let layout = Layout::new([32, 32, 32], 8).unwrap();
        let total = *layout.level_start.last().unwrap();
        let mut entries: Vec<IndexEntry> = (0..total).map(|b| IndexEntry::empty(layout.brick_at(b).0 as u8, [0; 3], crate::model::directions::Set::PAPER)).collect();
        for (b, e) in entries.iter_mut().enumerate().take(64) {
            e.frames[0].len = (b as u32 * 37) % 64 + 1;
        }
        let w = Assignment::new(&layout, &entries, 8, Distribution::Weighted);
        let mut load = [0u64; 8];
        for b in 0..64 {
            load[w.owner(b) as usize] += entries[b as usize].frames[0].len as u64;
        }
        let (lo, hi) = (load.iter().min().unwrap(), load.iter().max().unwrap());
        assert!(hi - lo <= 8, "{load:?}");
        assert_eq!(w.owner, Assignment::new(&layout, &entries, 8, Distribution::Weighted).owner);
    }

    #[test]
    fn parse_names_what_is_wrong() {
        assert_eq!(Part::parse("2/4").unwrap(), Part { rank: 2, ranks: 4 });
        assert!(Part::parse("4/4").unwrap_err().to_string().contains("out of range"));
        assert!(Part::parse("0/0").unwrap_err().to_string().contains("at least one"));
        assert!(Part::parse("a/4").unwrap_err().to_string().contains("\"a\""));
        assert!(Part::parse("3").unwrap_err().to_string().contains("RANK/RANKS"));
    }
}
