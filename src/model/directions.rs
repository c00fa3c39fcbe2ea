//! The 26 lattice directions `{-1,0,1}^3 \ {0}` and the two ways of looking up an arbitrary
//! direction among them (DESIGN 2): the nearest one (the paper) and bilinear interpolation of
//! optical depth on the cube-face lattice.
//!
//! The order of [`DIRECTIONS`] is part of the on-disk format of later stages: index `i` always
//! means the same vector. Never reorder it.

use glam::DVec3;

/// The paper's lattice directions: the 26 neighbours of a voxel.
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
    /// The nearest stored direction (the paper's).
    Nearest,
    /// Bilinear in optical depth between the stored directions around the view's.
    Interpolate,
}

/// Up to four lattice directions and weights (summing to 1) whose weighted optical depths give
/// the optical depth along `dir`. Indices are within the [`Set`] that produced them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DirectionWeights {
    /// The directions (the first `count` of them) and their weights.
    pub index: [u16; 4],
    /// See `index`.
    pub weight: [f64; 4],
    /// See `index`.
    pub count: u8,
}

impl DirectionWeights {
    /// Direction `i` alone.
    pub fn single(i: usize) -> Self {
        DirectionWeights { index: [i as u16, 0, 0, 0], weight: [1.0, 0.0, 0.0, 0.0], count: 1 }
    }

    /// The directions and their weights.
    pub fn iter(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        (0..self.count as usize).map(move |k| (self.index[k] as usize, self.weight[k]))
    }

    /// Weighted optical depth from per-direction optical depths.
    #[inline]
    pub fn tau(&self, tau_of: impl Fn(usize) -> f64) -> f64 {
        self.iter().map(|(i, w)| w * tau_of(i)).sum()
    }
}

/// Largest order of a direction set (386 directions).
pub(crate) const MAX_ORDER: usize = 4;

/// The cube-face lattice of order `m`: the integer vectors whose largest component
/// magnitude is exactly `m`, i.e. the lattice points on the surface of the cube `[-m, m]^3`.
/// Order 1 is the paper's 26 directions ([`DIRECTIONS`], same indices); order 2 has 98,
/// order 3 218, order 4 386. Vectors are indexed with x varying fastest, then y, then z, over
/// the cube, skipping its interior: the same rule as [`DIRECTIONS`], so never reordered.
///
/// Direction `d` of order `m` is swept in steps of `d / m`: one voxel along its dominant axis
/// and a fraction `k / m` along the others (attenuation.rs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Set {
    order: u8,
}

struct SetTable {
    vectors: Vec<[i32; 3]>,
    /// The vectors normalised.
    units: Vec<DVec3>,
    /// (2m+1)^3 cube cell -> index + 1, 0 for the interior.
    index: Vec<u16>,
}

fn table(order: usize) -> &'static SetTable {
    static TABLES: [std::sync::OnceLock<SetTable>; MAX_ORDER] = [const { std::sync::OnceLock::new() }; MAX_ORDER];
    TABLES[order - 1].get_or_init(|| {
        let m = order as i32;
        let side = (2 * m + 1) as usize;
        let mut vectors = Vec::new();
        let mut index = vec![0u16; side * side * side];
        for z in -m..=m {
            for y in -m..=m {
                for x in -m..=m {
                    if x.abs().max(y.abs()).max(z.abs()) == m {
                        vectors.push([x, y, z]);
                        index[(x + m) as usize + side * ((y + m) as usize + side * (z + m) as usize)] = vectors.len() as u16;
                    }
                }
            }
        }
        let units = vectors.iter().map(|v| DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64).normalize()).collect();
        SetTable { vectors, units, index }
    })
}

impl Set {
    /// The paper's 26 directions.
    pub const PAPER: Set = Set { order: 1 };

    /// The set of order `m` (1..=4).
    pub fn of_order(m: usize) -> Option<Set> {
        (1..=MAX_ORDER).contains(&m).then_some(Set { order: m as u8 })
    }

    /// The set's order (1: the paper's 26).
    pub fn order(self) -> usize {
        self.order as usize
    }

    /// Number of directions: `(2m+1)^3 - (2m-1)^3`.
    pub fn count(self) -> usize {
        let m = self.order as usize;
        (2 * m + 1).pow(3) - (2 * m - 1).pow(3)
    }

    /// Integer vector of direction `i`.
    pub fn vector(self, i: usize) -> [i32; 3] {
        table(self.order()).vectors[i]
    }

    #[cfg(test)]
    /// All vectors, in index order.
    pub(crate) fn vectors(self) -> &'static [[i32; 3]] {
        &table(self.order()).vectors
    }

    /// Index of an integer vector of this set, or None if it is not one.
    pub fn index_of(self, d: [i32; 3]) -> Option<usize> {
        let m = self.order as i32;
        if d.iter().any(|c| !(-m..=m).contains(c)) {
            return None;
        }
        let side = (2 * m + 1) as usize;
        let k = table(self.order()).index[(d[0] + m) as usize + side * ((d[1] + m) as usize + side * (d[2] + m) as usize)];
        (k > 0).then(|| k as usize - 1)
    }

    /// Direction `i` as a float vector (not normalised).
    pub fn float(self, i: usize) -> DVec3 {
        let d = self.vector(i);
        DVec3::new(d[0] as f64, d[1] as f64, d[2] as f64)
    }

    /// The direction closest in angle to `dir` (index space; need not be normalised). It lies
    /// on the face `dir` points through, within one lattice step of where `dir` meets it (a
    /// test holds this to the search over the whole set); ties go to the lower index.
    pub fn nearest(self, dir: DVec3) -> usize {
        let Some((a, b, c, sa, u, w)) = face_coords(dir, self.order()) else { return self.nearest_exhaustive(DVec3::Z) };
        let m = self.order as i32;
        let (u0, w0) = (u.floor() as i32, w.floor() as i32);
        let mut best = (f64::NEG_INFINITY, usize::MAX);
        let unit = dir.normalize();
        for ub in (u0 - 1).max(-m)..=(u0 + 2).min(m) {
            for wb in (w0 - 1).max(-m)..=(w0 + 2).min(m) {
                let mut v = [0i32; 3];
                v[a] = sa * m;
                v[b] = ub;
                v[c] = wb;
                let i = self.index_of(v).expect("a face point is in the set");
                let cos = table(self.order()).units[i].dot(unit);
                if cos > best.0 + 1e-12 || ((cos - best.0).abs() <= 1e-12 && i < best.1) {
                    best = (cos, i);
                }
            }
        }
        best.1
    }

    /// The brute-force twin of [`Set::nearest`]: every direction of the set.
    pub(crate) fn nearest_exhaustive(self, dir: DVec3) -> usize {
        let unit = dir.normalize();
        let mut best = (f64::NEG_INFINITY, 0);
        for (i, u) in table(self.order()).units.iter().enumerate() {
            let cos = u.dot(unit);
            if cos > best.0 + 1e-12 {
                best = (cos, i);
            }
        }
        best.1
    }

    /// Bilinear weights on the face of the cube that `dir` points through. Each face carries a
    /// (2m+1)^2 grid of directions at face coordinates (u, w) in {-m..m}^2; `dir` meets the
    /// face at u = m d_b/|d_a|, w = m d_c/|d_a|. On an edge between faces only the shared
    /// directions have weight, so the lookup is continuous in `dir`.
    pub fn interpolate(self, dir: DVec3) -> DirectionWeights {
        let Some((a, b, cc, sa, u, w)) = face_coords(dir, self.order()) else { return DirectionWeights::single(self.nearest_exhaustive(DVec3::Z)) };
        let m = self.order as i32;
        let cell = |t: f64| {
            let lo = (t.floor() as i32).clamp(-m, m - 1);
            (lo, lo + 1, t - lo as f64)
        };
        let (u0, u1, fu) = cell(u);
        let (w0, w1, fw) = cell(w);
        let mut out = DirectionWeights { index: [0; 4], weight: [0.0; 4], count: 0 };
        for (ub, wu) in [(u0, 1.0 - fu), (u1, fu)] {
            for (wb, ww) in [(w0, 1.0 - fw), (w1, fw)] {
                let weight = wu * ww;
                if weight <= 0.0 {
                    continue;
                }
                let mut v = [0i32; 3];
                v[a] = sa * m;
                v[b] = ub;
                v[cc] = wb;
                let k = out.count as usize;
                out.index[k] = self.index_of(v).expect("face lattice point is a lattice direction") as u16;
                out.weight[k] = weight;
                out.count += 1;
            }
        }
        out
    }

    /// Looks `dir` up by `mode`.
    pub fn lookup(self, dir: DVec3, mode: Lookup) -> DirectionWeights {
        match mode {
            Lookup::Nearest => DirectionWeights::single(self.nearest(dir)),
            Lookup::Interpolate => self.interpolate(dir),
        }
    }
}

/// The face `dir` points through: dominant axis a (ties to the lower axis), the other two
/// axes b, c, the sign of d_a, and the face coordinates scaled to the order-m grid. None for
/// a zero or non-finite direction.
fn face_coords(dir: DVec3, m: usize) -> Option<(usize, usize, usize, i32, f64, f64)> {
    let c = dir.to_array();
    let a = (0..3).max_by(|&i, &j| c[i].abs().total_cmp(&c[j].abs()).then(j.cmp(&i))).unwrap();
    let mag = c[a].abs();
    if mag == 0.0 || !mag.is_finite() || c.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let b = (a + 1) % 3;
    let cc = (a + 2) % 3;
    let m = m as f64;
    let u = (c[b] / mag).clamp(-1.0, 1.0) * m;
    let w = (c[cc] / mag).clamp(-1.0, 1.0) * m;
    Some((a, b, cc, if c[a] >= 0.0 { 1 } else { -1 }, u, w))
}

/// The lattice direction (of the paper's 26) closest in angle to `dir`.
pub fn nearest(dir: DVec3) -> usize {
    Set::PAPER.nearest(dir)
}

/// Bilinear lookup among the paper's 26 ([`Set::interpolate`]).
pub fn interpolate(dir: DVec3) -> DirectionWeights {
    Set::PAPER.interpolate(dir)
}

/// Looks `dir` up among the paper's 26 by `mode`.
pub fn lookup(dir: DVec3, mode: Lookup) -> DirectionWeights {
    Set::PAPER.lookup(dir, mode)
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
    fn sets_count_and_index_like_the_paper() {
        let counts: Vec<usize> = (1..=MAX_ORDER).map(|m| Set::of_order(m).unwrap().count()).collect();
        assert_eq!(counts, [26, 98, 218, 386]);
        assert_eq!(Set::PAPER.vectors(), &DIRECTIONS[..]);
        for m in 1..=MAX_ORDER {
            let s = Set::of_order(m).unwrap();
            assert_eq!(s.vectors().len(), s.count());
            for (i, v) in s.vectors().iter().enumerate() {
                assert_eq!(s.index_of(*v), Some(i));
                assert_eq!(v.iter().map(|c| c.abs()).max(), Some(m as i32));
            }
            assert_eq!(s.index_of([0, 0, 0]), None);
            assert_eq!(s.index_of([m as i32 + 1, 0, 0]), None);
        }
        assert!(Set::of_order(0).is_none() && Set::of_order(5).is_none());
    }

    #[test]
    fn nearest_searches_like_the_whole_set() {
        // A fixed pseudo-random spread of directions, plus directions on faces' edges.
        let mut x = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut dirs: Vec<DVec3> = (0..4000).map(|_| DVec3::new(next(), next(), next())).collect();
        dirs.extend([DVec3::new(1.0, 1.0, 0.2), DVec3::new(-1.0, 0.3, 1.0), DVec3::new(1.0, 1.0, 1.0), DVec3::new(0.0, 0.0, -1.0)]);
        for m in 1..=MAX_ORDER {
            let s = Set::of_order(m).unwrap();
            for &d in &dirs {
                let (fast, slow) = (s.nearest(d), s.nearest_exhaustive(d));
                let cos = |i: usize| s.float(i).normalize().dot(d.normalize());
                assert!(fast == slow || (cos(fast) - cos(slow)).abs() < 1e-12, "order {m}, {d:?}: {fast} vs {slow}");
            }
        }
    }

    #[test]
    fn denser_sets_look_their_directions_up_to_themselves() {
        for m in 2..=MAX_ORDER {
            let s = Set::of_order(m).unwrap();
            for i in 0..s.count() {
                let v = s.float(i) * 0.3;
                assert_eq!(s.nearest(v), i);
                let w = s.interpolate(v);
                assert!((w.iter().map(|(_, w)| w).sum::<f64>() - 1.0).abs() < 1e-12);
                assert_eq!(w.iter().find(|&(j, _)| j == i).map(|(_, w)| w), Some(1.0), "order {m} direction {i}: {w:?}");
            }
            // Continuity across the edge between the +x and +y faces.
            let e = 1e-9;
            let a = s.interpolate(DVec3::new(1.0, 1.0 - e, 0.3));
            let b = s.interpolate(DVec3::new(1.0 - e, 1.0, 0.3));
            let tau = |w: &DirectionWeights| w.tau(|i| i as f64 * 1.7 + (i * i) as f64 * 0.1);
            assert!((tau(&a) - tau(&b)).abs() < 1e-5, "order {m}");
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
