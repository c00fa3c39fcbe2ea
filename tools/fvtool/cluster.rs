//! Rendering under mpirun (paper section 4.4): each rank renders its static share of the bricks
//! (`Part`), and the fixed-point partial films are summed to rank 0 with one MPI reduction,
//! which makes the image bit-identical to the single-process one. Built with the `mpi` feature;
//! without it, a launch by mpirun with more than one rank is refused (each rank would render
//! the whole image), and `--part` with `fvtool composite` does the same job by files.

use anyhow::Result;
use freevoxel::cluster::partition::Part;
use freevoxel::render::splat::Film;
use freevoxel::render::stream::StreamStats;
use freevoxel::store::cache::CacheStats;

/// The rank count the environment says this process was launched with (OpenMPI, MPICH, PMIx).
fn launched_size() -> Option<u32> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"].iter().find_map(|k| std::env::var(k).ok()?.parse().ok())
}

/// The per-rank numbers gathered to rank 0.
const STAT_NAMES: [&str; 6] = ["bricks_rendered", "blocks_splatted", "planes_requested", "bytes_read", "bytes_decoded", "microseconds_render"];

fn stat_values(st: &StreamStats, cache: &CacheStats) -> [u64; 6] {
    [st.bricks_rendered, st.blocks_splatted, st.planes_requested, cache.bytes_read, cache.bytes_decoded, (st.seconds_render * 1e6) as u64]
}

fn stats_json(all: &[u64]) -> serde_json::Value {
    all.chunks_exact(STAT_NAMES.len())
        .enumerate()
        .map(|(rank, v)| {
            let mut m = serde_json::Map::new();
            m.insert("rank".into(), rank.into());
            for (k, x) in STAT_NAMES.iter().zip(v) {
                m.insert((*k).into(), (*x).into());
            }
            serde_json::Value::Object(m)
        })
        .collect()
}

#[cfg(feature = "mpi")]
mod imp {
    use super::*;
    use anyhow::{anyhow, bail};
    use mpi::collective::SystemOperation;
    use mpi::topology::SimpleCommunicator;
    use mpi::traits::*;

    pub struct Cluster {
        world: SimpleCommunicator,
        _universe: mpi::environment::Universe,
    }

    impl Cluster {
        /// Joins the MPI job if mpirun launched this process; None when run alone.
        pub fn join() -> Result<Option<Cluster>> {
            if launched_size().is_none() {
                return Ok(None);
            }
            let universe = mpi::initialize().ok_or_else(|| anyhow!("MPI was already initialised"))?;
            let world = universe.world();
            if world.size() == 1 {
                return Ok(None);
            }
            Ok(Some(Cluster { world, _universe: universe }))
        }

        pub fn part(&self) -> Part {
            Part { rank: self.world.rank() as u32, ranks: self.world.size() as u32 }
        }

        pub fn is_root(&self) -> bool {
            self.world.rank() == 0
        }

        /// Ends every rank of the job (MPI_Abort), exit status 1.
        pub fn abort(&self) -> ! {
            self.world.abort(1)
        }

        /// Every rank's outcome: if any rank failed, all stop. A failed rank prints its error
        /// before the collective call, so that it is out before mpirun ends the job on the
        /// first non-zero exit.
        pub fn settle<T>(&self, mine: Result<T>) -> Result<T> {
            let (rank, size) = (self.world.rank(), self.world.size());
            if let Err(e) = &mine {
                eprintln!("fvtool: error: rank {rank} of {size}: {e:#}");
            }
            let failed = mine.is_err() as u8;
            let mut any = 0u8;
            self.world.all_reduce_into(&failed, &mut any, SystemOperation::max());
            match mine {
                Err(_) => bail!("rank {rank} of {size} failed (its error is above)"),
                Ok(_) if any != 0 => bail!("rank {rank} of {size}: stopped because another rank failed (its error is above)"),
                Ok(v) => Ok(v),
            }
        }

        /// Sums the films to rank 0 (Some there, None elsewhere). The sum of u64 counts wraps
        /// as the film's own additions do, so any reduction order gives the same bytes.
        pub fn reduce(&self, film: &Film) -> Option<Film> {
            let root = self.world.process_at_rank(0);
            if self.is_root() {
                let mut sum = Film::new(film.width, film.height);
                root.reduce_into_root(&film.counts[..], &mut sum.counts[..], SystemOperation::sum());
                Some(sum)
            } else {
                root.reduce_into(&film.counts[..], SystemOperation::sum());
                None
            }
        }

        /// Each rank's work, gathered to rank 0 as JSON.
        pub fn gather_stats(&self, st: &StreamStats, cache: &CacheStats) -> Option<serde_json::Value> {
            let mine = stat_values(st, cache);
            let root = self.world.process_at_rank(0);
            if self.is_root() {
                let mut all = vec![0u64; mine.len() * self.world.size() as usize];
                root.gather_into_root(&mine[..], &mut all[..]);
                Some(stats_json(&all))
            } else {
                root.gather_into(&mine[..]);
                None
            }
        }
    }
}

#[cfg(not(feature = "mpi"))]
mod imp {
    use super::*;

    /// No MPI in this build: never constructed.
    pub enum Cluster {}

    impl Cluster {
        pub fn join() -> Result<Option<Cluster>> {
            match launched_size() {
                Some(n) if n > 1 => anyhow::bail!(
                    "launched as one of {n} MPI ranks, but this fvtool was built without the mpi feature \
                     (every rank would render the whole image): rebuild with `cargo build --release --features mpi`, \
                     or give each process --part RANK/{n} and sum the partials with fvtool composite"
                ),
                _ => Ok(None),
            }
        }
        pub fn abort(&self) -> ! {
            match *self {}
        }
        pub fn part(&self) -> Part {
            match *self {}
        }
        pub fn is_root(&self) -> bool {
            match *self {}
        }
        pub fn settle<T>(&self, _: Result<T>) -> Result<T> {
            match *self {}
        }
        pub fn reduce(&self, _: &Film) -> Option<Film> {
            match *self {}
        }
        pub fn gather_stats(&self, _: &StreamStats, _: &CacheStats) -> Option<serde_json::Value> {
            let _ = (stat_values, stats_json);
            match *self {}
        }
    }
}

pub use imp::Cluster;
