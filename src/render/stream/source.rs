//! Where the streaming renderer's bricks come from: the [`BrickSource`] trait (the cache, or in
//! tests something that records or fails on purpose), and [`CachedFile`], a file's brick cache
//! with the frame-to-frame memory that makes warm frames quick.

use crate::store::cache::{BrickCache, CacheStats};
use crate::store::reader::{BrickVoxels, FvFile, ReadError};
use super::reuse::{Buffers, FrameMemory};
use std::sync::Arc;

/// Where decoded bricks come from: the cache, or (in tests) something that fails on purpose.
pub trait BrickSource: Sync {
    /// The file.
    fn file(&self) -> &FvFile;
    /// Brick `brick`'s voxel frame.
    fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError>;
    /// Brick `brick`'s optical depth toward stored direction `d`, per block.
    fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError>;
    /// The cache's counters, if there is a cache.
    fn cache_stats(&self) -> Option<CacheStats> {
        None
    }
    /// The extinction grid of level `level` for view-refined attenuation, from the bricks
    /// that `bricks` lists (None: every brick with material): `build` makes it; a source may
    /// keep it for the next frames (it depends on the file and the bricks alone).
    fn refine_grid(&self, level: usize, bricks: Option<&[u64]>, build: &dyn Fn() -> Result<Vec<f32>, ReadError>) -> Result<Arc<Vec<f32>>, ReadError> {
        let _ = (level, bricks);
        build().map(Arc::new)
    }
    /// Buffers a finished frame hands back; a source may keep them for the next frame.
    fn keep_buffers(&self, buffers: Buffers) {
        let _ = buffers;
    }
    /// What the last frame handed back (nothing, unless the source keeps them).
    fn take_buffers(&self) -> Buffers {
        Buffers::default()
    }
}

/// A cache alone keeps nothing between frames.
impl BrickSource for BrickCache {
    fn file(&self) -> &FvFile {
        BrickCache::file(self)
    }
    fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError> {
        BrickCache::voxels(self, brick)
    }
    fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError> {
        BrickCache::tau(self, brick, d)
    }
    fn cache_stats(&self) -> Option<CacheStats> {
        Some(self.stats())
    }
}

/// A packed file as the renderer reads it frame after frame: its brick cache (under a byte
/// budget) and what each frame leaves for the next ([`FrameMemory`]).
pub struct CachedFile {
    cache: BrickCache,
    memory: FrameMemory,
}

impl CachedFile {
    /// The file behind a cache of `budget_bytes` decoded bytes.
    pub fn new(file: Arc<FvFile>, budget_bytes: u64) -> Self {
        CachedFile { cache: BrickCache::new(file, budget_bytes), memory: FrameMemory::default() }
    }

    /// The brick cache.
    pub fn cache(&self) -> &BrickCache {
        &self.cache
    }

    /// What the last frame left for the next.
    pub fn memory(&self) -> &FrameMemory {
        &self.memory
    }

    /// The cache's counters.
    pub fn stats(&self) -> CacheStats {
        self.cache.stats()
    }

    /// See [`FrameMemory::keep_film`].
    pub fn keep_film(&self, counts: Vec<u64>, zeroed: bool) {
        self.memory.keep_film(counts, zeroed)
    }
}

impl BrickSource for CachedFile {
    fn file(&self) -> &FvFile {
        self.cache.file()
    }
    fn voxels(&self, brick: u64) -> Result<Arc<BrickVoxels>, ReadError> {
        self.cache.voxels(brick)
    }
    fn tau(&self, brick: u64, d: usize) -> Result<Arc<Vec<f32>>, ReadError> {
        self.cache.tau(brick, d)
    }
    fn cache_stats(&self) -> Option<CacheStats> {
        Some(self.cache.stats())
    }
    fn refine_grid(&self, level: usize, bricks: Option<&[u64]>, build: &dyn Fn() -> Result<Vec<f32>, ReadError>) -> Result<Arc<Vec<f32>>, ReadError> {
        self.memory.grid((level, bricks.map(|b| b.to_vec())), build)
    }
    fn keep_buffers(&self, buffers: Buffers) {
        self.memory.keep_buffers(buffers)
    }
    fn take_buffers(&self) -> Buffers {
        self.memory.take_buffers()
    }
}

