//! How a sweep walks its grid: the slice axis and the rows of each slice, the columns holding
//! material per row (spans, built once per grid and axis), and where a sweep's rows are
//! written.

use crate::model::attenuation::refined::{BATCH, Cells};
use rayon::prelude::*;

/// Per slice `ia` and row `ic` of a sweep's slices, the columns `[lo, hi)` holding material
/// (`lo >= hi`: none).
#[derive(Debug)]
pub(crate) struct Spans {
    pub(crate) data: Vec<(u32, u32)>,
    pub(crate) na: usize,
    pub(crate) nb: usize,
    pub(crate) nc: usize,
}

impl Spans {
    #[inline]
    pub(crate) fn of(&self, ia: usize, ic: usize) -> (u32, u32) {
        self.data[ia * self.nc + ic]
    }

    /// Columns of row `ic` of slice `ia` whose depth `cells` asks for: all of them, or those
    /// within one cell (on every axis) of material.
    pub(crate) fn wanted(&self, cells: Cells, ia: usize, ic: usize) -> (usize, usize) {
        if cells == Cells::All {
            return (0, self.nb);
        }
        let (mut lo, mut hi) = (u32::MAX, 0u32);
        for ja in ia.saturating_sub(1)..(ia + 2).min(self.na) {
            for jc in ic.saturating_sub(1)..(ic + 2).min(self.nc) {
                let (l, h) = self.of(ja, jc);
                if l < h {
                    lo = lo.min(l);
                    hi = hi.max(h);
                }
            }
        }
        if lo >= hi {
            (0, 0)
        } else {
            (lo.saturating_sub(1) as usize, (hi as usize + 1).min(self.nb))
        }
    }
}

/// A grid's spans (per slice and row, the columns holding material) along each slice axis, computed when a sweep first asks: the sweeps of
/// a frame share them (a sweep toward a point uses all three axes), and later frames swept
/// from the same grid reuse them (whoever keeps one must keep it with its grid: it is a pass
/// over the whole grid to build, a sixth of a warm perspective frame on the pelvis).
#[derive(Default)]
pub struct GridSpans([std::sync::OnceLock<Spans>; 3]);

impl GridSpans {
    pub(crate) fn along(&self, ax: &SliceAxes, sigma: &[f32]) -> &Spans {
        self.0[ax.a].get_or_init(|| ax.spans(sigma))
    }
}

impl std::fmt::Debug for GridSpans {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let built: Vec<bool> = self.0.iter().map(|s| s.get().is_some()).collect();
        f.debug_struct("GridSpans").field("built", &built).finish()
    }
}

/// How a sweep left a depth field's buffer, for a later frame's sweep of the same grid to
/// reuse it without zeroing: every cell the sweep does not ask for is still zero.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SweepTag {
    /// An orthographic sweep along this slice axis, for these cells.
    Along(usize, Cells),
    /// A sweep toward a point (any point), for these cells.
    TowardPoint(Cells),
}

/// The storage layout seen by a sweep along axis `a`: slices of `a`, each with rows of `c` made
/// of cells along `b`, where `b` is the faster storage axis of the other two (so rows are
/// contiguous unless `a` is x).
pub(crate) struct SliceAxes {
    pub(crate) a: usize,
    pub(crate) b: usize,
    pub(crate) c: usize,
    pub(crate) dims: [usize; 3],
}

impl SliceAxes {
    pub(crate) fn new(a: usize, dims: [usize; 3]) -> SliceAxes {
        let (b, c) = match a {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        SliceAxes { a, b, c, dims }
    }

    /// Per slice and row, the columns holding material, from one parallel pass over the grid.
    pub(crate) fn spans(&self, sigma: &[f32]) -> Spans {
        let [d0, d1, d2] = self.dims;
        let (na, nc) = (self.dims[self.a], self.dims[self.c]);
        // Each storage z-plane yields its spans: a = z gives one slice's rows; otherwise z is
        // the row index c and the plane gives that row of every slice.
        let per_plane: Vec<Vec<(u32, u32)>> = (0..d2)
            .into_par_iter()
            .map(|z| {
                let plane = &sigma[d0 * d1 * z..d0 * d1 * (z + 1)];
                match self.a {
                    2 | 1 => {
                        // Rows along x: one span per y.
                        (0..d1)
                            .map(|y| {
                                let row = &plane[d0 * y..d0 * (y + 1)];
                                // An empty row is scanned once.
                                match row.iter().position(|&v| v > 0.0) {
                                    Some(lo) => (lo as u32, row.iter().rposition(|&v| v > 0.0).unwrap_or(lo) as u32 + 1),
                                    None => (0, 0),
                                }
                            })
                            .collect()
                    }
                    _ => {
                        // Slices along x, rows along y: per x, the range of y.
                        let mut s = vec![(u32::MAX, 0u32); d0];
                        for y in 0..d1 {
                            for (x, &v) in plane[d0 * y..d0 * (y + 1)].iter().enumerate() {
                                if v > 0.0 {
                                    s[x].0 = s[x].0.min(y as u32);
                                    s[x].1 = y as u32 + 1;
                                }
                            }
                        }
                        s.into_iter().map(|(lo, hi)| if lo >= hi { (0, 0) } else { (lo, hi) }).collect()
                    }
                }
            })
            .collect();
        let mut spans = vec![(0u32, 0u32); na * nc];
        let nb = self.dims[self.b];
        for (z, p) in per_plane.into_iter().enumerate() {
            match self.a {
                // Slice z, rows y.
                2 => spans[z * nc..(z + 1) * nc].copy_from_slice(&p),
                // Row z of slice y (or x).
                _ => {
                    for (ia, s) in p.into_iter().enumerate() {
                        spans[ia * nc + z] = s;
                    }
                }
            }
        }
        Spans { data: spans, na, nb, nc }
    }

    /// Copies the columns `cols(ia, ic)` of each row of the slices `ias` (at most [`BATCH`]) of
    /// `grid`, times `scale`, into `buf` laid out row-major as `[c][k][b]` (row `ic` of the
    /// `k`-th slice at `(ic * BATCH + k) * nb`); the rest of `buf` is left as it was. With the
    /// x-slices' transposed layout, the union of the batch's columns in each row.
    pub(crate) fn gather_cols(&self, grid: &[f32], ias: &[usize], scale: f32, buf: &mut [f32], cols: &(dyn Fn(usize, usize) -> (usize, usize) + Sync)) {
        let [d0, d1, _] = self.dims;
        let nb = self.dims[self.b];
        let a = self.a;
        buf.par_chunks_mut(BATCH * nb).enumerate().for_each(|(ic, rows)| match a {
            0 => {
                // c = z, b = y: each x-run holds all the batch's slices.
                let (lo, hi) = ias.iter().map(|&ia| cols(ia, ic)).filter(|(l, h)| l < h).fold((nb, 0), |(l, h), (l2, h2)| (l.min(l2), h.max(h2)));
                let n = ias.len();
                // A pyramid's slices are consecutive, rising or falling: then the batch is one
                // run of x per y, and eight y at a time are transposed through a block (eight
                // contiguous reads, n writes of eight), not scattered a value at a time.
                let first = ias.first().copied().unwrap_or(0);
                let rising = ias.iter().enumerate().all(|(k, &ia)| ia == first + k);
                let falling = ias.iter().enumerate().all(|(k, &ia)| first >= k && ia == first - k);
                let mut y = lo;
                if n == BATCH && (rising || falling) && lo < hi {
                    let x0 = if rising { first } else { first + 1 - BATCH };
                    let mut blk = [[0f32; BATCH]; 8];
                    while y + 8 <= hi {
                        for (j, b) in blk.iter_mut().enumerate() {
                            b.copy_from_slice(&grid[d0 * (y + j + d1 * ic) + x0..][..BATCH]);
                        }
                        for k in 0..BATCH {
                            let kk = if rising { k } else { BATCH - 1 - k };
                            let out = &mut rows[k * nb + y..][..8];
                            for (o, b) in out.iter_mut().zip(&blk) {
                                *o = b[kk] * scale;
                            }
                        }
                        y += 8;
                    }
                }
                for y in y..hi {
                    let base = d0 * (y + d1 * ic);
                    for (k, &ia) in ias.iter().enumerate() {
                        rows[k * nb + y] = grid[base + ia] * scale;
                    }
                }
            }
            1 => {
                for (k, &ia) in ias.iter().enumerate() {
                    let (lo, hi) = cols(ia, ic);
                    if lo < hi {
                        let src = &grid[d0 * (ia + d1 * ic)..][lo..hi];
                        rows[k * nb + lo..k * nb + hi].iter_mut().zip(src).for_each(|(d, &s)| *d = s * scale);
                    }
                }
            }
            _ => {
                for (k, &ia) in ias.iter().enumerate() {
                    let (lo, hi) = cols(ia, ic);
                    if lo < hi {
                        let src = &grid[d0 * (ic + d1 * ia)..][lo..hi];
                        rows[k * nb + lo..k * nb + hi].iter_mut().zip(src).for_each(|(d, &s)| *d = s * scale);
                    }
                }
            }
        });
    }

    /// Where the rows `ic` of the slices `ias` (at most [`BATCH`], distinct) go in `grid`, a
    /// target per `ic`: with `c` = z, the storage plane `z = ic` (which holds row `ic` of every
    /// slice); with `a` = z, row `ic` of each slice's plane. Tasks over `ic` write their rows
    /// straight into the grid.
    pub(crate) fn out_rows<'g>(&self, grid: &'g mut [f32], ias: &[usize]) -> Vec<RowsOut<'g>> {
        let [d0, d1, _] = self.dims;
        match self.a {
            0 | 1 => grid.chunks_mut(d0 * d1).map(RowsOut::Plane).collect(),
            _ => {
                let mut planes: Vec<Option<&mut [f32]>> = grid.chunks_mut(d0 * d1).map(Some).collect();
                let mut rows: Vec<Vec<&mut [f32]>> = (0..d1).map(|_| Vec::with_capacity(ias.len())).collect();
                for &ia in ias {
                    let plane = planes[ia].take().expect("the slices of a batch are distinct");
                    for (r, row) in rows.iter_mut().zip(plane.chunks_mut(d0)) {
                        r.push(row);
                    }
                }
                rows.into_iter().map(RowsOut::Rows).collect()
            }
        }
    }

    /// Row `ic` of each slice of `ias` (distinct), as `[k][ic]` for the `k`-th slice asked
    /// for: rows are contiguous unless `a` is x, which this is not for.
    pub(crate) fn slice_rows<'g>(&self, grid: &'g mut [f32], ias: &[usize]) -> Vec<Vec<&'g mut [f32]>> {
        let [d0, d1, _] = self.dims;
        assert!(self.a != 0, "rows of x-slices are not contiguous");
        let mut out: Vec<Vec<&mut [f32]>> = ias.iter().map(|_| Vec::new()).collect();
        if self.a == 2 {
            let mut planes: Vec<Option<&mut [f32]>> = grid.chunks_mut(d0 * d1).map(Some).collect();
            for (k, &ia) in ias.iter().enumerate() {
                out[k] = planes[ia].take().expect("distinct slices").chunks_mut(d0).collect();
            }
        } else {
            // c = z: storage plane z holds row z of every y-slice.
            for plane in grid.chunks_mut(d0 * d1) {
                let mut rows: Vec<Option<&mut [f32]>> = plane.chunks_mut(d0).map(Some).collect();
                for (k, &ia) in ias.iter().enumerate() {
                    out[k].push(rows[ia].take().expect("distinct slices"));
                }
            }
        }
        out
    }
}

/// The cells of row `ic` of some slices in a grid (see [`SliceAxes::out_rows`]).
pub(crate) enum RowsOut<'g> {
    /// The storage plane z = ic: row `ic` of slice `ia` is `plane[d0 * ia..]` (a = y) or the
    /// column `plane[d0 * y + ia]` (a = x).
    Plane(&'g mut [f32]),
    /// Row `ic` of each slice, in the order of the slices asked for (a = z).
    Rows(Vec<&'g mut [f32]>),
}

impl RowsOut<'_> {
    /// Writes cells `lo..hi` of `row` as the row of slice `ia`, the `k`-th asked for.
    #[inline]
    pub(crate) fn put(&mut self, ax: &SliceAxes, k: usize, ia: usize, lo: usize, hi: usize, row: &[f32]) {
        let d0 = ax.dims[0];
        match self {
            RowsOut::Plane(plane) if ax.a == 0 => {
                if lo < hi {
                    for (cell, &v) in plane[d0 * lo + ia..].iter_mut().step_by(d0).zip(&row[lo..hi]) {
                        *cell = v;
                    }
                }
            }
            RowsOut::Plane(plane) => plane[d0 * ia + lo..d0 * ia + hi].copy_from_slice(&row[lo..hi]),
            RowsOut::Rows(rows) => rows[k][lo..hi].copy_from_slice(&row[lo..hi]),
        }
    }
}

/// Copies the `n` slices from `src_from` along axis `a` of `src` (`sd` cells) to the slices
/// from `dst_from` of `dst` (`dd` cells; the same as `sd` on the other axes), row by row.
#[expect(clippy::too_many_arguments, reason = "two grids and where along the axis")]
pub(crate) fn copy_slices(src: &[f32], sd: [usize; 3], src_from: usize, dst: &mut [f32], dd: [usize; 3], dst_from: usize, n: usize, a: usize) {
    let (rows_y, rows_z) = (if a == 1 { n } else { dd[1] }, if a == 2 { n } else { dd[2] });
    let (sx, dx, len) = if a == 0 { (src_from, dst_from, n) } else { (0, 0, dd[0]) };
    for z in 0..rows_z {
        for y in 0..rows_y {
            let (sy, sz, dy, dz) = match a {
                1 => (y + src_from, z, y + dst_from, z),
                2 => (y, z + src_from, y, z + dst_from),
                _ => (y, z, y, z),
            };
            dst[dx + dd[0] * (dy + dd[1] * dz)..][..len].copy_from_slice(&src[sx + sd[0] * (sy + sd[1] * sz)..][..len]);
        }
    }
}
