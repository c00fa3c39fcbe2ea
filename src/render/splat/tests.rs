use super::*;

fn total(f: &Film) -> f64 {
    f.to_rgb().iter().step_by(3).map(|&v| v as f64).sum()
}

#[test]
fn a_splat_deposits_exactly_its_energy() {
    let mut scratch = Scratch::default();
    for (cx, cy, s) in [(10.3, 11.7, 1.3), (10.5, 10.5, 0.05), (11.99, 12.01, 2.5)] {
        let mut f = Film::new(24, 24);
        let fp = Footprint::new(cx, cy, [s * s, 0.2 * s * s, s * s]);
        splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [0.75, 0.0, 0.0], &mut scratch);
        assert!((total(&f) - 0.75).abs() < 1e-8, "{cx} {cy} {s}: {}", total(&f));
    }
}

#[test]
fn splats_of_a_pixel_aligned_layer_sum_to_one() {
    // Voxel centres on pixel centres: every pixel receives the whole normalised stencil.
    let mut f = Film::new(20, 20);
    let mut scratch = Scratch::default();
    for y in 0..20 {
        for x in 0..20 {
            let fp = Footprint::new(x as f64 + 0.5, y as f64 + 0.5, [0.36, 0.0, 0.36]);
            splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [1.0; 3], &mut scratch);
        }
    }
    let v = f.to_rgb()[3 * (10 + 20 * 10)];
    assert!((v - 1.0).abs() < 1e-7, "{v}");
}

#[test]
fn recurrent_weights_match_a_direct_exp_per_pixel() {
    // Round, elongated and tilted footprints, small and large, at odd sub-pixel centres;
    // tall ones run through several row restarts (47 and 139 rows).
    let mut scratch = Scratch::default();
    for (k, cov) in [[0.3, 0.0, 0.3], [1.7, 0.4, 0.9], [6.0, -5.2, 5.0], [0.05, 0.0, 0.05], [12.0, 3.0, 2.0], [2.0, 1.9, 2.0], [1.0, 0.3, 60.0], [30.0, -20.0, 540.0]]
        .into_iter()
        .enumerate()
    {
        let fp = Footprint::new(20.37 + k as f64 * 0.11, 19.81 - k as f64 * 0.07, cov);
        let [a, b, c] = cov;
        let det = a * c - b * b;
        let (ia, ib, ic) = (c / det, -b / det, a / det);
        let (x0, x1, y0, y1) = fp.extent();
        let direct = |x: i64, y: i64| {
            let (dx, dy) = (x as f64 + 0.5 - fp.cx, y as f64 + 0.5 - fp.cy);
            let q = ia * dx * dx + 2.0 * ib * dx * dy + ic * dy * dy;
            if q <= CUTOFF * CUTOFF { (-0.5 * q).exp() } else { 0.0 }
        };
        let total: f64 = (y0..y1).flat_map(|y| (x0..x1).map(move |x| (x, y))).map(|(x, y)| direct(x, y)).sum();
        let mut got = std::collections::HashMap::new();
        for_each_weight(&fp, 256, 256, &mut scratch, |i, w| {
            got.insert(i, w);
        });
        for y in y0..y1 {
            for x in x0..x1 {
                let want = direct(x, y) / total;
                let g = if (0..256).contains(&x) && (0..256).contains(&y) { got.get(&(x as usize + 256 * y as usize)).copied().unwrap_or(0.0) } else { continue };
                assert!((g - want).abs() <= 1e-12 * want.max(1e-300) + 1e-300, "{cov:?} at ({x}, {y}): {g} vs {want}");
            }
        }
    }
}

#[test]
fn the_vector_accumulation_adds_the_scalar_counts() {
    // Rows of 1 to 11 pixels (tails of every length), weights at the edges of rounding,
    // counts near wrapping: the dispatched path (AVX2 for long rows where present) and the
    // AVX2 loop at every length against the scalar.
    let weights: Vec<f64> = (0..13 * 11).map(|i| [0.25, 1e-9, 0.0, 0.5, 0.99, 1.0, 0.123456789, 3.5e-3][i % 8] * (1.0 + i as f64 * 1e-3)).collect();
    for len in 1..=11 {
        for rows in [1, 2, 5] {
            let box_rows = FootprintRows { weights: &weights, cols: 13, len, rows, first: 3 * 2, stride: 3 * 17 };
            let e = [FIXED_SCALE * 0.7, FIXED_SCALE * 1e-6, FIXED_SCALE * 2.5];
            let start: Vec<u64> = (0..3 * 17 * 6).map(|i| if i % 5 == 0 { u64::MAX - i as u64 } else { i as u64 * 977 }).collect();
            let (mut fast, mut twin) = (start.clone(), start.clone());
            accumulate(&mut fast, &box_rows, e);
            accumulate_scalar(&mut twin, &box_rows, e);
            assert_eq!(fast, twin, "{len} pixels, {rows} rows");
            assert!(fast != start, "{len} pixels, {rows} rows: nothing added");
            // The vector loop itself at every length, short rows included.
            let mut vector = start.clone();
            if crate::simd::accumulate_avx2(&mut vector, &box_rows, e) {
                assert_eq!(vector, twin, "AVX2, {len} pixels, {rows} rows");
            }
        }
    }
}

#[test]
fn footprint_centres_are_held_to_phases_and_a_phase_fixes_the_box() {
    let shape = Shape::of([1.7, 0.4, 0.9]);
    let half = 0.5 / PHASES as f64;
    for k in 0..2000 {
        // Centres inside, beside and far outside the image, both signs, ties at half a phase.
        let (cx, cy) = ((k as f64 * 0.7371).sin() * 40.0 + 0.013 * k as f64, (k as f64 * 0.3119).cos() * 35.0 - 7.0);
        let fp = Footprint::at(cx, cy, shape);
        assert!((fp.cx - cx).abs() <= half && (fp.cy - cy).abs() <= half, "{cx} {cy} -> {} {}", fp.cx, fp.cy);
        assert_eq!((fp.cx * PHASES as f64).fract(), 0.0);
        // The same phase a whole number of pixels away: the same box, moved by as many.
        let (dx, dy) = ((k % 13) as i64 - 6, (k % 7) as i64 - 3);
        let moved = Footprint::at(fp.cx + dx as f64, fp.cy + dy as f64, shape);
        assert_eq!(moved.phase, fp.phase);
        let (a, b) = (fp.extent(), moved.extent());
        assert_eq!((b.0 - a.0, b.1 - a.1, b.2 - a.2, b.3 - a.3), (dx, dx, dy, dy));
    }
    let tie = Footprint::at(3.0 + half, 2.0 - half, shape);
    assert_eq!((tie.cx, tie.cy), (3.0 + 2.0 * half, 2.0));
    // Larger footprints take fewer phases, in proportion to their deviations, so that a
    // table of a shape's phases stays within TABLE_WEIGHTS; the phase still fixes the box.
    for (cov, want) in [([1.7, 0.4, 0.9], 64), ([3.0, 0.2, 2.5], 64), ([4.0, 0.0, 4.0], 32), ([9.0, 1.0, 8.0], 32), ([40.0, 3.0, 30.0], 16), ([400.0, 0.0, 300.0], 4)] {
        let shape = Shape::of(cov);
        assert_eq!(shape.phases(), want, "{cov:?}");
        let p = want as f64;
        for k in 0..500 {
            let (cx, cy) = ((k as f64 * 0.7371).sin() * 40.0, (k as f64 * 0.3119).cos() * 35.0 - 7.0);
            let fp = Footprint::at(cx, cy, shape);
            assert!((fp.cx - cx).abs() <= 0.5 / p && (fp.cy - cy).abs() <= 0.5 / p, "{cov:?}: {cx} {cy} -> {} {}", fp.cx, fp.cy);
            assert_eq!((fp.cx * p).fract(), 0.0);
            let (x0, x1, y0, y1) = fp.extent();
            assert!(((x1 - x0) * (y1 - y0)) as usize * want as usize * want as usize <= TABLE_WEIGHTS, "{cov:?}");
            let moved = Footprint::at(fp.cx - 3.0, fp.cy + 2.0, shape);
            let (a, b) = (fp.extent(), moved.extent());
            assert_eq!((moved.phase, b.0 - a.0, b.2 - a.2), (fp.phase, -3, 2));
        }
    }
}

#[test]
fn phase_weights_add_the_counts_of_weights_computed_each_time() {
    // Shapes of the fast path's sizes (512^2 and 1024^2 kernels, tilted), coarser levels'
    // (fewer phases), one too large for the table even at one phase a pixel (computed each
    // time), shapes changing under one table, centres on and off the image: the same
    // counts, pixel for pixel.
    let shapes = [[0.6, 0.1, 0.5], [2.3, -0.7, 1.9], [0.35, 0.0, 0.35], [40.0, 3.0, 30.0], [9.0, 1.0, 8.0], [24000.0, 0.0, 21000.0], [2.3, -0.7, 1.9]];
    let (mut direct, mut cached) = (Film::new(61, 47), Film::new(61, 47));
    let (mut s1, mut s2) = (Scratch::default(), Scratch::default());
    let mut table = PhaseWeights::default();
    for (n, cov) in shapes.iter().enumerate() {
        let shape = Shape::of(*cov);
        for k in 0..if cov[0] > 1e4 { 3 } else { 3000 } {
            let (cx, cy) = ((k as f64 * 0.61803).fract() * 75.0 - 7.0, (k as f64 * 0.41421 + n as f64 * 0.1).fract() * 60.0 - 6.0);
            let fp = Footprint::at(cx, cy, shape);
            let e = [0.3 + 1e-3 * (k % 17) as f64, 0.2, 0.7];
            splat_footprint(&mut direct, &fp, 1.3, e, &mut s1);
            splat_footprint_cached(&mut cached, &fp, 1.3, e, &mut table, &mut s2);
        }
        assert_eq!(direct.counts, cached.counts, "shape {n}");
    }
    assert!(direct.counts.iter().any(|&c| c > 0));
    // The largest shape's box is over the table's limit at one phase; the others' phases fit.
    let table_of = |cov| {
        let shape = Shape::of(cov);
        let (x0, x1, y0, y1) = Footprint::at(10.0, 10.0, shape).extent();
        ((x1 - x0) * (y1 - y0)) as usize * (shape.phases() * shape.phases()) as usize
    };
    assert!(table_of(shapes[5]) > TABLE_WEIGHTS && Shape::of(shapes[5]).phases() == 1);
    assert!(shapes[..5].iter().all(|&cov| table_of(cov) <= TABLE_WEIGHTS));
}

#[test]
fn rounding_counts_by_the_bias_is_rounding_half_to_even() {
    for x in [0.0, 0.49, 0.5, 1.5, 2.5, 1e-9, 3.7, 123456.5, 4294967296.3, 1.5e15, 4503599627370495.0] {
        assert_eq!(round_counts(x), x.round_ties_even() as u64, "{x}");
    }
    // Past the stated range: meaningless, but the same bits every time.
    assert_eq!(round_counts(f64::NAN), round_counts(f64::NAN));
    assert_eq!(round_counts(1e300), round_counts(1e300));
}

#[test]
fn a_direct_splat_equals_its_weights_added_pixel_by_pixel() {
    // The brute-force twin: each normalised weight times the energy, through Film::add.
    // Both round each channel of each pixel once, so counts agree within one.
    let mut scratch = Scratch::default();
    let cases = [(5.3, 7.9, [0.4, 0.1, 0.5]), (0.2, 0.1, [2.0, -1.0, 3.0]), (15.9, 3.1, [9.0, 2.0, 1.0]), (8.0, 8.0, [0.01, 0.0, 0.01]), (-1.2, 4.0, [3.0, 0.0, 3.0])];
    for (cx, cy, cov) in cases {
        let fp = Footprint::new(cx, cy, cov);
        let (energy, area) = ([0.7, 0.25, 1e-6], 1.3);
        let mut direct = Film::new(16, 12);
        splat(&mut direct, &Kernel::Screen { footprint: fp, area }, energy, &mut scratch);
        let mut twin = Film::new(16, 12);
        for_each_weight(&fp, 16, 12, &mut scratch, |i, w| twin.add(i, [energy[0] * area * w, energy[1] * area * w, energy[2] * area * w]));
        for (k, (a, b)) in direct.counts.iter().zip(&twin.counts).enumerate() {
            assert!(a.abs_diff(*b) <= 1, "{cov:?} at ({cx}, {cy}), count {k}: {a} vs {b}");
        }
        assert!(direct.counts.iter().any(|&c| c > 0), "{cov:?}: nothing deposited");
    }
}

#[test]
fn floor_and_ceil_without_the_library_match_it() {
    for x in [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999999, -2.999999, 1e15 + 0.5, -1e15 - 0.5, 123.0, -7.25] {
        assert_eq!(floor_i64(x), x.floor() as i64, "floor {x}");
        assert_eq!(ceil_i64(x), x.ceil() as i64, "ceil {x}");
    }
}

#[test]
fn erfc_is_accurate() {
    for (x, want) in [(0.0, 1.0), (0.5, 0.4795001221869535), (-1.0, 1.8427007929497148), (2.0, 0.004677734981047266)] {
        assert!((erfc(x) - want).abs() < 2e-7, "erfc({x})");
    }
}

#[test]
fn a_film_read_while_clearing_reads_as_it_does_and_is_left_zeroed() {
    let mut f = Film::new(300, 200);
    let mut scratch = Scratch::default();
    for k in 0..40 {
        let fp = Footprint::new(7.3 * k as f64, 4.9 * k as f64, [2.0, 0.3, 1.5]);
        splat(&mut f, &Kernel::Screen { footprint: fp, area: 1.0 }, [0.5, 0.25, 1.0], &mut scratch);
    }
    let want = f.to_rgb();
    assert!(want.iter().any(|&v| v > 0.0));
    let again = f.clone();
    assert_eq!(f.to_rgb_clearing(), want);
    assert!(f.counts.iter().all(|&c| c == 0));
    // Into a lent buffer of another frame's values, shorter and longer: the same values.
    for len in [17, 300 * 200 * 3 + 99] {
        let (mut g, mut out) = (again.clone(), vec![9.5f32; len]);
        g.to_rgb_clearing_into(&mut out);
        assert_eq!(out, want);
        assert!(g.counts.iter().all(|&c| c == 0));
    }
    // A zeroed film is reused as it is; any other is cleared.
    let dirty = Film { counts: vec![7; 300 * 200 * 3], ..f.clone() };
    assert_eq!(Film::reusing(300, 200, dirty.counts, false), Film::new(300, 200));
    assert_eq!(Film::reusing(300, 200, f.counts, true), Film::new(300, 200));
}

#[test]
fn fixed_point_sum_is_order_independent() {
    let vals: Vec<f64> = (0..1000).map(|i| ((i * 7919) % 1000) as f64 * 1e-3 + 1e-9).collect();
    let mut a = Film::new(1, 1);
    let mut b = Film::new(1, 1);
    for v in &vals {
        a.add(0, [*v; 3]);
    }
    for v in vals.iter().rev() {
        b.add(0, [*v; 3]);
    }
    assert_eq!(a, b);
}
