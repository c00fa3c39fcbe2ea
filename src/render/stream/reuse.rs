//! What one frame leaves for the next, outside the brick cache's budget: the extinction grid
//! of refined attenuation (it depends on the file and the bricks alone) and the large scratch
//! buffers (depth fields, films). Owned here once, by the streaming renderer's source
//! ([`super::CachedFile`]); the cache itself holds bricks and nothing else.

use crate::model::attenuation::refined::GridSpans;
use crate::render::frame::SpareField;
use std::sync::{Arc, Mutex};

/// A frame's large scratch buffers (refined depth fields, films), handed from one frame to
/// the next: fresh pages fault in one at a time, and at 256^3 a field's 16 384 faults cost
/// several times what zeroing the reused buffer does. A film is zeroed before reuse; a field's contents
/// count only as far as its tag says (how an orthographic sweep of `fields_grid` left it).
#[derive(Debug, Default)]
pub struct Buffers {
    /// Depth fields, each with how it was swept, and the grid they were swept from (held, so
    /// that no other grid can take its place in memory while the tags refer to it).
    pub fields: Vec<SpareField>,
    /// See `fields`.
    pub fields_grid: Option<Arc<Vec<f32>>>,
    /// That grid's spans along each slice axis, built by the first sweep that asked.
    pub spans: GridSpans,
    /// Films' counts, each with whether it is known to be all zero (the workers' are, after
    /// the merge; `Film::reusing` zeroes what is not).
    pub films: Vec<(Vec<u64>, bool)>,
}

/// The key of a kept grid: its level, and the bricks it was built from (None for all).
pub type GridKey = (usize, Option<Vec<u64>>);

/// Frame-to-frame state of one file's frames: see the module's doc.
#[derive(Default)]
pub struct FrameMemory {
    /// The last extinction grid built for view-refined attenuation, with its key: one per
    /// file and level, kept for the next frame (its size is bounded by the renderer's grid
    /// limit).
    grid: Mutex<Option<(GridKey, Arc<Vec<f32>>)>>,
    /// Large per-frame buffers a finished frame handed back, for the next one to reuse.
    spare: Mutex<Buffers>,
}

impl FrameMemory {
    /// Keeps a finished frame's buffers for the next frame (replacing any kept before: one
    /// frame's worth at most).
    pub(crate) fn keep_buffers(&self, buffers: Buffers) {
        *self.spare.lock().expect("buffer lock") = buffers;
    }

    /// Takes back a finished frame's film (its counts, `zeroed` if known to be all zero, as
    /// `Film::to_rgb_clearing` leaves them; else `Film::reusing` zeroes them) for the next
    /// frame to splat into, as the frame's other films are. At most 16 are kept.
    pub fn keep_film(&self, counts: Vec<u64>, zeroed: bool) {
        let mut spare = self.spare.lock().expect("buffer lock");
        if spare.films.len() < 16 {
            spare.films.push((counts, zeroed));
        }
    }

    /// The buffers the last frame left, if any (taken: a frame owns them while it runs).
    pub(crate) fn take_buffers(&self) -> Buffers {
        std::mem::take(&mut *self.spare.lock().expect("buffer lock"))
    }

    /// The grid of `level` (a level, and the bricks it was built from; None for all) kept
    /// from an earlier frame, or the one `build` makes (then kept in its place). A failed
    /// build keeps nothing.
    pub fn grid<E>(&self, level: GridKey, build: &dyn Fn() -> Result<Vec<f32>, E>) -> Result<Arc<Vec<f32>>, E> {
        if let Some((l, g)) = self.grid.lock().expect("grid lock").as_ref() {
            if *l == level {
                return Ok(g.clone());
            }
        }
        let g = Arc::new(build()?);
        *self.grid.lock().expect("grid lock") = Some((level, g.clone()));
        Ok(g)
    }

}
