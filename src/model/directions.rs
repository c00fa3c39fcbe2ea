//! The 26 lattice directions `{-1,0,1}^3 \ {0}` and the two ways of looking up an arbitrary
//! direction among them (DESIGN 2): the nearest one (the paper) and bilinear interpolation of
//! optical depth on the cube-face lattice.
//!
//! The order of [`DIRECTIONS`] is part of the on-disk format of later stages: index `i` always
//! means the same vector. Never reorder it.

use glam::DVec3;

pub const COUNT: usize = 26;

/// Direction `i` is the `i`-th vector of `{-1,0,1}^3 \ {0}` with x varying fastest, then y,
/// then z (so index 0 is (-1,-1,-1), 12 is (1,0,0)... see the test).
pub const DIRECTIONS: [[i32; 3]; COUNT] = {
    let mut out = [[0i32; 3]; COUNT];
    let mut n = 0;
    let mut z = -1;
    while z <= 1 {
        let mut y = -1;
        while y <= 1 {
            let mut x = -1;
            while x <= 1 {
                if !(x == 0 && y == 0 && z == 0) {
                    out[n] = [x, y, z];
                    n += 1;
                }
                x += 1;
            }
            y += 1;
        }
        z += 1;
    }
    out
};

/// Index of a lattice vector, or None if it is not one.
pub fn index_of(d: [i32; 3]) -> Option<usize> {
    if d.iter().any(|c| !(-1..=1).contains(c)) || d == [0, 0, 0] {
        return None;
    }
    let lin = ((d[0] + 1) + 3 * (d[1] + 1) + 9 * (d[2] + 1)) as usize;
    Some(if lin > 13 { lin - 1 } else { lin })
}

/// How a view direction is looked up among the lattice directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lookup {
    Nearest,
    Interpolate,
}

/// Up to four lattice directions and weights (summing to 1) whose weighted optical depths give
/// the optical depth along `dir`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DirectionWeights {
    pub index: [u8; 4],
    pub weight: [f64; 4],
    pub count: u8,
}

impl DirectionWeights {
    pub fn single(i: usize) -> Self {
        DirectionWeights { index: [i as u8, 0, 0, 0], weight: [1.0, 0.0, 0.0, 0.0], count: 1 }
    }

    pub fn iter(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        (0..self.count as usize).map(move |k| (self.index[k] as usize, self.weight[k]))
    }

    /// Weighted optical depth from per-direction optical depths.
    #[inline]
    pub fn tau(&self, tau_of: impl Fn(usize) -> f64) -> f64 {
        self.iter().map(|(i, w)| w * tau_of(i)).sum()
    }
}

/// The lattice direction closest in angle to `dir` (index space; need not be normalised).
/// Ties go to the lower index, so the choice is deterministic.
pub fn nearest(dir: DVec3) -> usize {
    let mut best = 0;
    let mut best_cos = f64::NEG_INFINITY;
    for (i, d) in DIRECTIONS.iter().enumerate() {
        let v = DVec3::new(d[0] as f64, d[1] as f64, d[2] as f64);
        let c = v.dot(dir) / v.length();
        if c > best_cos + 1e-12 {
            best_cos = c;
            best = i;
        }
    }
    best
}

/// Bilinear weights on the face of the cube that `dir` points through. Each face carries a
/// 3x3 grid of lattice directions (face centre, edge midpoints, corners), at face coordinates
/// (u, w) in {-1, 0, 1}^2; `dir` meets the face at u = d_b/|d_a|, w = d_c/|d_a|. On an edge
/// between faces only the shared directions have weight, so the lookup is continuous in `dir`.
pub fn interpolate(dir: DVec3) -> DirectionWeights {
    let c = dir.to_array();
    let a = (0..3).max_by(|&i, &j| c[i].abs().total_cmp(&c[j].abs()).then(j.cmp(&i))).unwrap();
    let m = c[a].abs();
    if m == 0.0 || !m.is_finite() {
        return DirectionWeights::single(nearest(DVec3::Z));
    }
    let b = (a + 1) % 3;
    let cc = (a + 2) % 3;
    let u = (c[b] / m).clamp(-1.0, 1.0);
    let w = (c[cc] / m).clamp(-1.0, 1.0);
    let cell = |t: f64| if t >= 0.0 { (0i32, 1i32, t) } else { (-1, 0, t + 1.0) };
    let (u0, u1, fu) = cell(u);
    let (w0, w1, fw) = cell(w);
    let sa = if c[a] >= 0.0 { 1 } else { -1 };
    let mut out = DirectionWeights { index: [0; 4], weight: [0.0; 4], count: 0 };
    for (ub, wu) in [(u0, 1.0 - fu), (u1, fu)] {
        for (wb, ww) in [(w0, 1.0 - fw), (w1, fw)] {
            let weight = wu * ww;
            if weight <= 0.0 {
                continue;
            }
            let mut v = [0i32; 3];
            v[a] = sa;
            v[b] = ub;
            v[cc] = wb;
            let k = out.count as usize;
            out.index[k] = index_of(v).expect("face lattice point is a lattice direction") as u8;
            out.weight[k] = weight;
            out.count += 1;
        }
    }
    out
}

/// Looks `dir` up by `mode`.
pub fn lookup(dir: DVec3, mode: Lookup) -> DirectionWeights {
    match mode {
        Lookup::Nearest => DirectionWeights::single(nearest(dir)),
        Lookup::Interpolate => interpolate(dir),
    }
}

/// Lattice vector `i` as a float vector.
pub fn vector(i: usize) -> DVec3 {
    let d = DIRECTIONS[i];
    DVec3::new(d[0] as f64, d[1] as f64, d[2] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn index_round_trips() {
        for (i, d) in DIRECTIONS.iter().enumerate() {
            assert_eq!(index_of(*d), Some(i));
        }
        assert_eq!(DIRECTIONS[0], [-1, -1, -1]);
        assert_eq!(DIRECTIONS[13], [1, 0, 0]);
        assert_eq!(DIRECTIONS[25], [1, 1, 1]);
        assert_eq!(index_of([0, 0, 0]), None);
    }

    #[test]
    fn lattice_directions_look_up_to_themselves() {
        for i in 0..COUNT {
            let v = vector(i) * 0.7;
            assert_eq!(nearest(v), i);
            let w = interpolate(v);
            let total: f64 = w.iter().map(|(_, w)| w).sum();
            assert!((total - 1.0).abs() < 1e-12);
            let main = w.iter().find(|&(j, _)| j == i).map(|(_, w)| w).unwrap_or(0.0);
            assert!((main - 1.0).abs() < 1e-12, "direction {i}: {w:?}");
        }
    }

    #[test]
    fn interpolation_is_continuous_across_face_edges() {
        // Just either side of the edge between the +x and +y faces.
        let e = 1e-9;
        let a = interpolate(DVec3::new(1.0, 1.0 - e, 0.3));
        let b = interpolate(DVec3::new(1.0 - e, 1.0, 0.3));
        let tau = |w: &DirectionWeights| w.tau(|i| i as f64 * 1.7 + (i * i) as f64 * 0.1);
        assert!((tau(&a) - tau(&b)).abs() < 1e-6);
    }
}
