//! The brick cache: decoded frames (a brick's voxels, or one direction plane) kept in LRU order
//! under a byte budget, shared by every loader and worker.
//!
//! Invariant: `bytes` is the sum of the decoded sizes of the entries held, and is at most the
//! budget after every insertion (an entry larger than the whole budget is handed out but not
//! kept). Decoding happens outside the lock, so loaders decode in parallel; two threads that
//! miss on the same frame both decode it and the second insertion is dropped. The cache never
//! changes what is decoded, only whether it is decoded again, so the image does not depend on
//! the budget.

use super::reader::{BrickVoxels, FvFile, ReadError};
use std::sync::{Arc, Mutex};

/// Which frame: a brick's voxel frame (slot 0) or direction `d` (slot `1 + d`).
pub type FrameKey = (u64, u16);

/// A decoded frame.
#[derive(Clone)]
pub enum Decoded {
    /// A brick's voxel frame.
    Voxels(Arc<BrickVoxels>),
    /// Optical depth toward one direction, per block.
    Tau(Arc<Vec<f32>>),
}

/// Counters, summed over the cache's life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CacheStats {
    /// Frames found, frames decoded, frames dropped for the budget.
    pub hits: u64,
    /// See `hits`.
    pub misses: u64,
    /// See `hits`.
    pub evictions: u64,
    /// Compressed bytes read from the file.
    pub bytes_read: u64,
    /// Bytes produced by decompression.
    pub bytes_decoded: u64,
    /// Largest number of decoded bytes held at once.
    pub peak_bytes: u64,
}

struct Inner {
    lru: lru::LruCache<FrameKey, (Decoded, u64)>,
    bytes: u64,
    stats: CacheStats,
}

/// Decoded frames under a byte budget (see the module's doc).
pub struct BrickCache {
    file: Arc<FvFile>,
    budget: u64,
    inner: Mutex<Inner>,
}

impl BrickCache {
    /// An empty cache of `file`'s frames, holding at most `budget_bytes` decoded bytes.
    pub fn new(file: Arc<FvFile>, budget_bytes: u64) -> Self {
        BrickCache { file, budget: budget_bytes, inner: Mutex::new(Inner { lru: lru::LruCache::unbounded(), bytes: 0, stats: CacheStats::default() }) }
    }

    /// The file.
    pub fn file(&self) -> &FvFile {
        &self.file
    }

    /// The counters so far.
    pub fn stats(&self) -> CacheStats {
        self.inner.lock().expect("cache lock").stats
    }

    fn get(&self, key: FrameKey, decode: impl FnOnce() -> Result<(Decoded, u64, u64), ReadError>) -> Result<Decoded, ReadError> {
        {
            let mut g = self.inner.lock().expect("cache lock");
            if let Some((d, _)) = g.lru.get(&key) {
                let d = d.clone();
                g.stats.hits += 1;
                return Ok(d);
            }
            g.stats.misses += 1;
        }
        let (decoded, size, read) = decode()?;
        let mut g = self.inner.lock().expect("cache lock");
        g.stats.bytes_read += read;
        g.stats.bytes_decoded += size;
        if size <= self.budget && !g.lru.contains(&key) {
            g.lru.put(key, (decoded.clone(), size));
            g.bytes += size;
            while g.bytes > self.budget {
                let Some((_, (_, s))) = g.lru.pop_lru() else { break };
                g.bytes -= s;
                g.stats.evictions += 1;
            }
            g.stats.peak_bytes = g.stats.peak_bytes.max(g.bytes);
        }
        Ok(decoded)
    }

    /// Brick `brick`'s voxel frame, decoded once while it stays in the cache.
    pub fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError> {
        let f = &self.file;
        match self.get((brick, 0), || {
            let read = f.entries[brick as usize].frames[0].len as u64;
            let v = f.voxels(brick)?;
            let size = v.bytes();
            Ok((Decoded::Voxels(Arc::new(v)), size, read))
        })? {
            Decoded::Voxels(v) => Ok(v),
            Decoded::Tau(_) => unreachable!("slot 0 holds voxels"),
        }
    }

    /// Optical depth toward lattice direction `d` of every block of a brick.
    pub fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError> {
        let f = &self.file;
        match self.get((brick, 1 + d as u16), || {
            let read = f.entries[brick as usize].frames[1 + d].len as u64;
            let tau = f.tau_plane(brick, d, &*self.voxels(brick)?)?;
            let size = (tau.len() * 4) as u64;
            Ok((Decoded::Tau(Arc::new(tau)), size, read))
        })? {
            Decoded::Tau(t) => Ok(t),
            Decoded::Voxels(_) => unreachable!("slots 1.. hold planes"),
        }
    }
}
