//! The FreeVoxel renderer over level 0 in memory (DESIGN 2).
//!
//! Every voxel's contribution `c_v * alpha_v * A_v(d) * kernel` is computed from the voxel
//! alone, so workers take chunks of voxels in whatever order they get them, splat into private
//! fixed-point films, and the films are summed: the same bytes for any order and thread count.

use crate::model::attenuation::FreeVoxels;
use crate::render::FrameContext;
use crate::render::RenderError;
use crate::render::SplatOptions;
use super::camera::Camera;
use super::splat::Film;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Voxels per work item handed to a worker.
pub(crate) const CHUNK: usize = 4096;

/// Renders level 0 in memory. `order`, if given, is the sequence of active-voxel ranks to
/// splat (any permutation, for testing order independence); otherwise rank order.
pub fn render(fv: &FreeVoxels, camera: &Camera, opts: &SplatOptions, order: Option<&[u32]>) -> Result<Film, RenderError> {
    let ctx = FrameContext::new(fv, camera, opts)?;
    let n = order.map_or(fv.len(), |o| o.len());
    let threads = if opts.threads == 0 { rayon::current_num_threads() } else { opts.threads };
    let next = AtomicUsize::new(0);
    let work = |film: &mut Film| {
        let mut scratch = crate::render::splat::Scratch::default();
        loop {
            let start = next.fetch_add(CHUNK, Ordering::Relaxed);
            if start >= n {
                break;
            }
            for i in start..(start + CHUNK).min(n) {
                let r = order.map_or(i, |o| o[i] as usize);
                ctx.splat_voxel(fv, r, film, &mut scratch);
            }
        }
    };
    let mut films: Vec<Film> = (0..threads.max(1)).map(|_| Film::new(camera.width, camera.height)).collect();
    std::thread::scope(|s| {
        for film in films.iter_mut() {
            s.spawn(|| work(film));
        }
    });
    let mut out = films.pop().expect("at least one film");
    for f in &films {
        out.merge(f);
    }
    Ok(out)
}
