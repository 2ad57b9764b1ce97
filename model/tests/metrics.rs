//! The evaluation metrics against hand computations and against an independent route to the
//! same closed form.

use std::time::Instant;

use model::denoiser::SplitMix;
use model::eval::metrics::{accuracy, confidence_interval, diversity, fid, fid_of, symmetric_eigen, Gaussian};

fn normals(rng: &mut SplitMix, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.normal()).collect()
}

fn matmul(a: &[f64], b: &[f64], d: usize) -> Vec<f64> {
    (0..d * d).map(|ij| (0..d).map(|k| a[ij / d * d + k] * b[k * d + ij % d]).sum()).collect()
}

fn transpose(a: &[f64], d: usize) -> Vec<f64> {
    (0..d * d).map(|ij| a[ij % d * d + ij / d]).collect()
}

fn trace(a: &[f64], d: usize) -> f64 {
    (0..d).map(|i| a[i * d + i]).sum()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// n rows of d correlated features: z·A + offset with z standard normal, A a fixed random mix.
fn correlated_rows(seed: u64, n: usize, d: usize) -> Vec<Vec<f32>> {
    let mut rng = SplitMix::new(seed);
    let mix = normals(&mut rng, d * d);
    let offset = normals(&mut rng, d);
    (0..n)
        .map(|_| {
            let z = normals(&mut rng, d);
            (0..d).map(|j| (offset[j] + (0..d).map(|k| z[k] * mix[k * d + j]).sum::<f64>() / (d as f64).sqrt()) as f32).collect()
        })
        .collect()
}

#[test]
fn gaussian_uses_the_n_minus_1_covariance() {
    let g = Gaussian::of(&[vec![1.0, 2.0], vec![3.0, 6.0], vec![5.0, 4.0]]);
    assert_eq!((g.d, g.mean.clone()), (2, vec![3.0, 4.0]));
    assert_eq!(g.cov, vec![4.0, 2.0, 2.0, 4.0]);
}

#[test]
#[should_panic(expected = "row 1 has 3 values")]
fn ragged_rows_are_refused() {
    Gaussian::of(&[vec![1.0, 2.0], vec![3.0, 6.0, 0.0]]);
}

#[test]
fn fid_of_a_set_with_itself_is_zero_and_a_shift_adds_its_square() {
    let rows = correlated_rows(1, 500, 16);
    let g = Gaussian::of(&rows);
    let off: f64 = (0..16 * 16).filter(|ij| ij / 16 != ij % 16).map(|ij| g.cov[ij].powi(2)).sum();
    let diagonal: f64 = (0..16).map(|i| g.cov[i * 17].powi(2)).sum();
    assert!(off > 0.5 * diagonal, "the covariance should be far from diagonal: {off} vs {diagonal}");
    let same = fid_of(&rows, &rows);
    assert!(same.abs() < 1e-6, "FID with itself: {same}");

    let delta: Vec<f32> = (0..16).map(|i| (i as f32 - 7.5) * 0.25).collect();
    let shifted: Vec<Vec<f32>> = rows.iter().map(|r| r.iter().zip(&delta).map(|(x, s)| x + s).collect()).collect();
    let want: f64 = delta.iter().map(|&s| (s as f64).powi(2)).sum();
    let got = fid_of(&rows, &shifted);
    assert!((got - want).abs() <= 1e-6 * want, "shift by δ: FID {got}, |δ|² {want}");
}

/// Gauss–Jordan inverse with partial pivoting.
fn inverse(m: &[f64], d: usize) -> Vec<f64> {
    let mut a = m.to_vec();
    let mut inv: Vec<f64> = (0..d * d).map(|ij| if ij / d == ij % d { 1.0 } else { 0.0 }).collect();
    for col in 0..d {
        let pivot = (col..d).max_by(|&i, &j| a[i * d + col].abs().total_cmp(&a[j * d + col].abs())).unwrap();
        for k in 0..d {
            a.swap(col * d + k, pivot * d + k);
            inv.swap(col * d + k, pivot * d + k);
        }
        let p = a[col * d + col];
        assert!(p.abs() > 1e-300, "singular matrix");
        for k in 0..d {
            a[col * d + k] /= p;
            inv[col * d + k] /= p;
        }
        for r in (0..d).filter(|&r| r != col) {
            let f = a[r * d + col];
            for k in 0..d {
                a[r * d + k] -= f * a[col * d + k];
                inv[r * d + k] -= f * inv[col * d + k];
            }
        }
    }
    inv
}

/// The principal square root of a matrix with positive eigenvalues by the Denman–Beavers
/// iteration: Y → A^{1/2}, Z → A^{-1/2}.
fn denman_beavers_sqrt(a: &[f64], d: usize) -> Vec<f64> {
    let mut y = a.to_vec();
    let mut z: Vec<f64> = (0..d * d).map(|ij| if ij / d == ij % d { 1.0 } else { 0.0 }).collect();
    for _ in 0..100 {
        let (yi, zi) = (inverse(&y, d), inverse(&z, d));
        let next_y: Vec<f64> = y.iter().zip(&zi).map(|(a, b)| 0.5 * (a + b)).collect();
        z = z.iter().zip(&yi).map(|(a, b)| 0.5 * (a + b)).collect();
        let step = max_abs_diff(&next_y, &y);
        y = next_y;
        if step <= 1e-15 * y.iter().fold(0.0, |m, x| f64::max(m, x.abs())) {
            break;
        }
    }
    y
}

/// A·Aᵀ + εI from a fixed random A, with a random mean.
fn random_gaussian(rng: &mut SplitMix, d: usize, scale: f64, eps: f64) -> Gaussian {
    let a: Vec<f64> = normals(rng, d * d).iter().map(|x| x * scale).collect();
    let mut cov = matmul(&a, &transpose(&a, d), d);
    (0..d).for_each(|i| cov[i * d + i] += eps);
    Gaussian { mean: normals(rng, d), cov, d }
}

#[test]
fn fid_matches_the_closed_form_by_denman_beavers() {
    let mut rng = SplitMix::new(7);
    for (d, scale, eps) in [(6, 1.0, 0.1), (8, 0.5, 0.01), (10, 2.0, 0.5)] {
        let (g1, g2) = (random_gaussian(&mut rng, d, scale, eps), random_gaussian(&mut rng, d, 1.0, 0.1));
        let product = matmul(&g1.cov, &g2.cov, d);
        assert!(max_abs_diff(&product, &transpose(&product, d)) > 0.1, "Σ1Σ2 should be far from symmetric");
        let root = denman_beavers_sqrt(&product, d);
        let residual = max_abs_diff(&matmul(&root, &root, d), &product);
        assert!(residual < 1e-9 * trace(&product, d), "Denman–Beavers residual {residual}");
        let mean: f64 = g1.mean.iter().zip(&g2.mean).map(|(x, y)| (x - y).powi(2)).sum();
        let want = mean + trace(&g1.cov, d) + trace(&g2.cov, d) - 2.0 * trace(&root, d);
        let got = fid(&g1, &g2);
        assert!((got - want).abs() <= 1e-8 * want.abs(), "d = {d}: FID {got}, closed form {want}");
    }
}

#[test]
fn symmetric_eigen_reconstructs_and_is_orthonormal() {
    let d = 40;
    let b = normals(&mut SplitMix::new(3), d * d);
    let m: Vec<f64> = (0..d * d).map(|ij| 0.5 * (b[ij] + b[ij % d * d + ij / d])).collect();
    let (values, v) = symmetric_eigen(&m, d);
    assert!(values.windows(2).all(|w| w[0] <= w[1]), "eigenvalues not ascending: {values:?}");
    let scaled: Vec<f64> = (0..d * d).map(|ij| v[ij] * values[ij % d]).collect();
    let rebuilt = matmul(&scaled, &transpose(&v, d), d);
    assert!(max_abs_diff(&rebuilt, &m) < 1e-10, "V diag(λ) Vᵀ − M: {}", max_abs_diff(&rebuilt, &m));
    let identity: Vec<f64> = (0..d * d).map(|ij| if ij / d == ij % d { 1.0 } else { 0.0 }).collect();
    let gram = matmul(&transpose(&v, d), &v, d);
    assert!(max_abs_diff(&gram, &identity) < 1e-10, "VᵀV − I: {}", max_abs_diff(&gram, &identity));
}

#[test]
fn symmetric_eigen_of_a_known_2x2() {
    let (values, v) = symmetric_eigen(&[2.0, 1.0, 1.0, 2.0], 2);
    assert!(max_abs_diff(&values, &[1.0, 3.0]) < 1e-14, "{values:?}");
    // Columns: ±(1, −1)/√2 for 1, ±(1, 1)/√2 for 3.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    assert!((v[0] * v[2] + h * h).abs() < 1e-14 && (v[1] * v[3] - h * h).abs() < 1e-14, "{v:?}");
}

#[test]
fn diversity_of_identical_rows_is_zero_and_reports_its_set_size() {
    let rows = vec![vec![1.0, -2.0, 3.5]; 10];
    assert_eq!(diversity(&rows, 5, 0), (0.0, 5));
    assert_eq!(diversity(&rows, 300, 0), (0.0, 10));
}

#[test]
fn diversity_pairs_two_independent_draws_without_replacement() {
    // Two rows 5 apart, both drawn: the second draw either repeats the first's order (every pair
    // identical, 0) or swaps it (every pair 5 apart), each with probability 1/2.
    let two = [vec![0.0, 0.0], vec![3.0, 4.0]];
    let values: Vec<f64> = (0..400).map(|seed| diversity(&two, 2, seed).0).collect();
    if let Some(v) = values.iter().find(|&&v| v != 0.0 && v != 5.0) {
        panic!("diversity of the two rows: {v}, not 0 or 5");
    }
    let fives = values.iter().filter(|&&v| v == 5.0).count();
    assert!((150..=250).contains(&fives), "{fives} of 400 draws swapped");

    // One odd row among six: without replacement it is in each set at most once, so with S
    // pairs the mean is 0, 1/S or 2/S, and all three occur (2/S only when S < n, since with
    // S = n both sets hold it and the other pairs are all 0).
    let mut rows = vec![vec![1.0f32]; 6];
    rows[0] = vec![0.0];
    for (sets, allowed) in [(6, vec![0.0, 2.0 / 6.0]), (3, vec![0.0, 1.0 / 3.0, 2.0 / 3.0])] {
        let mut seen = vec![false; allowed.len()];
        for seed in 0..400 {
            let v = diversity(&rows, sets, seed).0;
            let k = allowed.iter().position(|a| (a - v).abs() < 1e-12).unwrap_or_else(|| panic!("sets {sets}, seed {seed}: {v}"));
            seen[k] = true;
        }
        assert!(seen.iter().all(|&s| s), "sets {sets}: values seen {seen:?}");
    }

    // A regular simplex with edge 2 (√2 times the unit vectors): a pair is 2 apart unless both
    // draws picked the same vertex, which happens at each position with probability 1/n. So the
    // mean over seeds is 2(1 − 1/n) = 1.6 for n = 5, whether S = n or S < n.
    let simplex: Vec<Vec<f32>> = (0..5).map(|i| (0..5).map(|j| if i == j { 2f32.sqrt() } else { 0.0 }).collect()).collect();
    for sets in [5, 3] {
        let mean = (0..4000).map(|seed| diversity(&simplex, sets, seed).0).sum::<f64>() / 4000.0;
        assert!((mean - 1.6).abs() < 0.03, "sets {sets}: mean diversity {mean} over seeds, want 1.6");
    }
    assert_eq!(diversity(&simplex, 3, 11), diversity(&simplex, 3, 11));
}

#[test]
#[should_panic(expected = "at least 2")]
fn diversity_needs_two_rows() {
    diversity(&[vec![1.0]], 300, 0);
}

#[test]
fn accuracy_counts_equal_labels() {
    assert_eq!(accuracy(&[0, 1, 2, 2], &[0, 1, 1, 2]), 0.75);
    assert_eq!(accuracy(&[1, 0], &[0, 1]), 0.0);
    assert_eq!(accuracy(&[4], &[4]), 1.0);
}

#[test]
#[should_panic(expected = "3 predictions for 2 labels")]
fn accuracy_needs_equal_lengths() {
    accuracy(&[0, 1, 2], &[0, 1]);
}

#[test]
fn confidence_interval_is_motiondiffuse_s() {
    let i = confidence_interval(&[1.0, 2.0, 3.0, 4.0]);
    // Population σ² = 1.25 (ddof 0), not the sample 5/3.
    assert!((i.mean - 2.5).abs() < 1e-15 && (i.half_width - 1.96 * 1.25f64.sqrt() / 2.0).abs() < 1e-15, "{i:?}");
    assert!((i.half_width - 1.095_673).abs() < 1e-6, "{i:?}");
    assert_eq!(format!("{i:.2}"), "2.50 ± 1.10");
    let one = confidence_interval(&[84.125]);
    assert_eq!((one.mean, one.half_width), (84.125, 0.0));
    assert_eq!(format!("{one:.1}"), "84.1 ± 0.0");
}

#[test]
fn fid_of_1000_by_128_runs() {
    let (a, b) = (correlated_rows(5, 1000, 128), correlated_rows(6, 1000, 128));
    let start = Instant::now();
    let between = fid_of(&a, &b);
    let took = start.elapsed();
    let within = fid_of(&a, &correlated_rows(5, 1000, 128));
    println!("fid_of 1000×128: {between:.4} in {:.1} ms", took.as_secs_f64() * 1e3);
    assert!(between.is_finite() && between > 1.0, "different offsets and mixes: {between}");
    assert!(within.abs() < 1e-6, "the same rows: {within}");
}
