//! The paper's metrics as MotionDiffuse and InterGen compute them over evaluator features: FID,
//! Diversity, accuracy, and the 95% interval over repeated evaluations. Everything is f64 and
//! dependency-free, so figures do not move with a linear-algebra library's version.
//!
//! Features are rows (`&[Vec<f32>]`), one per motion, all of the same length.

use std::fmt;

use crate::denoiser::SplitMix;

/// Off-diagonal Frobenius norm, relative to the whole matrix's, at which Jacobi stops.
const JACOBI_TOL: f64 = 1e-12;
/// Cyclic Jacobi converges quadratically; a few sweeps normally suffice even for d = 128.
const JACOBI_MAX_SWEEPS: usize = 50;

/// Mean and covariance of a set of features.
#[derive(Clone, Debug)]
pub struct Gaussian {
    pub mean: Vec<f64>,
    /// d×d, row-major.
    pub cov: Vec<f64>,
    pub d: usize,
}

impl Gaussian {
    /// Sample mean and covariance with the n−1 denominator (`numpy.cov`, as the standard FID
    /// code's `calculate_activation_statistics`). Panics on fewer than 2 rows or ragged rows.
    pub fn of(features: &[Vec<f32>]) -> Gaussian {
        let (n, d) = shape(features, "Gaussian::of");
        assert!(n >= 2, "Gaussian::of: {n} rows; a sample covariance needs at least 2");
        let mut mean = vec![0.0; d];
        for row in features {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut cov = vec![0.0; d * d];
        let mut c = vec![0.0; d];
        for row in features {
            for ((ci, &x), m) in c.iter_mut().zip(row).zip(&mean) {
                *ci = x as f64 - m;
            }
            for i in 0..d {
                for j in i..d {
                    cov[i * d + j] += c[i] * c[j];
                }
            }
        }
        for i in 0..d {
            for j in i..d {
                let v = cov[i * d + j] / (n - 1) as f64;
                cov[i * d + j] = v;
                cov[j * d + i] = v;
            }
        }
        Gaussian { mean, cov, d }
    }
}

/// Fréchet distance |μ1−μ2|² + Tr(Σ1 + Σ2 − 2(Σ1Σ2)^{1/2}).
///
/// Σ1Σ2 is not symmetric, so instead of a general matrix square root (scipy's `sqrtm` in the
/// standard code) this uses the similar symmetric matrix M = S Σ2 S with S = Σ1^{1/2}: it has
/// the eigenvalues of Σ1Σ2, and Tr (Σ1Σ2)^{1/2} = Σ √λ_i(M). Eigenvalues that rounding made
/// slightly negative count as 0.
pub fn fid(a: &Gaussian, b: &Gaussian) -> f64 {
    assert_eq!(a.d, b.d, "fid: Gaussians of dimension {} and {}", a.d, b.d);
    let d = a.d;
    let s = sqrt_psd(&a.cov, d);
    let mut m = matmul(&matmul(&s, &b.cov, d), &s, d);
    // S Σ2 S is symmetric in exact arithmetic; Jacobi needs it to be so in floating point too.
    for i in 0..d {
        for j in 0..i {
            let v = 0.5 * (m[i * d + j] + m[j * d + i]);
            m[i * d + j] = v;
            m[j * d + i] = v;
        }
    }
    let tr_sqrt: f64 = symmetric_eigen(&m, d).0.iter().map(|l| l.max(0.0).sqrt()).sum();
    let mean: f64 = a.mean.iter().zip(&b.mean).map(|(x, y)| (x - y).powi(2)).sum();
    let trace = |c: &[f64]| (0..d).map(|i| c[i * d + i]).sum::<f64>();
    mean + trace(&a.cov) + trace(&b.cov) - 2.0 * tr_sqrt
}

/// FID between two feature sets.
pub fn fid_of(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    fid(&Gaussian::of(a), &Gaussian::of(b))
}

/// Eigen-decomposition of a symmetric d×d row-major matrix by cyclic Jacobi rotations.
///
/// Returns the eigenvalues in ascending order and V, d×d row-major, whose column k is the unit
/// eigenvector of eigenvalue k: m = V diag(λ) Vᵀ. Only symmetric input is meaningful.
pub fn symmetric_eigen(m: &[f64], d: usize) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(m.len(), d * d, "symmetric_eigen: {} values for a {d}×{d} matrix", m.len());
    assert!(m.iter().all(|x| x.is_finite()), "symmetric_eigen: matrix has non-finite entries");
    let mut a = m.to_vec();
    let mut v = vec![0.0; d * d];
    (0..d).for_each(|i| v[i * d + i] = 1.0);
    let total: f64 = a.iter().map(|x| x * x).sum();
    let mut sweeps = 0;
    loop {
        let off: f64 = (0..d).map(|i| (0..d).filter(|&j| j != i).map(|j| a[i * d + j].powi(2)).sum::<f64>()).sum();
        if off <= JACOBI_TOL * JACOBI_TOL * total {
            break;
        }
        assert!(sweeps < JACOBI_MAX_SWEEPS, "symmetric_eigen: no convergence in {JACOBI_MAX_SWEEPS} sweeps");
        sweeps += 1;
        for p in 0..d {
            for q in p + 1..d {
                let apq = a[p * d + q];
                if apq == 0.0 {
                    continue;
                }
                // The rotation by t = tan φ that zeroes a_pq, the smaller root for stability.
                let theta = (a[q * d + q] - a[p * d + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A ← Jᵀ A J (columns, then rows) and V ← V J. Writing each new column into its
                // row in one pass instead, as symmetry allows, measured slower.
                for k in 0..d {
                    let (kp, kq) = (a[k * d + p], a[k * d + q]);
                    a[k * d + p] = c * kp - s * kq;
                    a[k * d + q] = s * kp + c * kq;
                    let (vp, vq) = (v[k * d + p], v[k * d + q]);
                    v[k * d + p] = c * vp - s * vq;
                    v[k * d + q] = s * vp + c * vq;
                }
                for k in 0..d {
                    let (pk, qk) = (a[p * d + k], a[q * d + k]);
                    a[p * d + k] = c * pk - s * qk;
                    a[q * d + k] = s * pk + c * qk;
                }
                // Zero in exact arithmetic; rounding would leave a trace.
                a[p * d + q] = 0.0;
                a[q * d + p] = 0.0;
            }
        }
    }
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&i, &j| a[i * d + i].total_cmp(&a[j * d + j]));
    let values = order.iter().map(|&k| a[k * d + k]).collect();
    let vectors = (0..d * d).map(|i| v[i / d * d + order[i % d]]).collect();
    (values, vectors)
}

/// MotionDiffuse's Diversity (`calculate_diversity` in text2motion/utils/metrics.py): two index
/// sets of size S_d = min(sets, n), each drawn without replacement and independently of the
/// other, and the mean Euclidean distance between the rows they pair. Returns it and S_d. The
/// draws come from the crate's SplitMix64 under `seed`, so a seed gives the same figure anywhere.
///
/// MotionDiffuse asserts n > S_d (300); here S_d shrinks to n for small sets instead.
pub fn diversity(features: &[Vec<f32>], sets: usize, seed: u64) -> (f64, usize) {
    let (n, _) = shape(features, "diversity");
    assert!(n >= 2, "diversity: {n} rows; it needs at least 2");
    assert!(sets >= 1, "diversity: sets must be at least 1");
    let s = sets.min(n);
    let mut rng = SplitMix::new(seed);
    let first = choose(n, s, &mut rng);
    let second = choose(n, s, &mut rng);
    let total: f64 = first.iter().zip(&second).map(|(&i, &j)| distance(&features[i], &features[j])).sum();
    (total / s as f64, s)
}

/// Share of predictions equal to the wanted labels.
pub fn accuracy(predicted: &[usize], wanted: &[usize]) -> f64 {
    assert_eq!(predicted.len(), wanted.len(), "accuracy: {} predictions for {} labels", predicted.len(), wanted.len());
    assert!(!wanted.is_empty(), "accuracy: no predictions");
    predicted.iter().zip(wanted).filter(|(p, w)| p == w).count() as f64 / wanted.len() as f64
}

/// A mean and the half-width of its 95% confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Interval {
    pub mean: f64,
    pub half_width: f64,
}

/// Mean ± 1.96·σ/√n over repeated evaluations, σ the population standard deviation (ddof 0),
/// exactly MotionDiffuse's `get_metric_statistics` (text2motion/tools/evaluation.py:
/// `np.std(values)` then `1.96 * std / np.sqrt(replication_times)`). One value gives width 0.
pub fn confidence_interval(values: &[f64]) -> Interval {
    assert!(!values.is_empty(), "confidence_interval: no values");
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    Interval { mean, half_width: 1.96 * var.sqrt() / n.sqrt() }
}

/// `84.12 ± 0.53`; the precision (`{:.2}`) applies to both numbers.
impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match f.precision() {
            Some(p) => write!(f, "{:.p$} ± {:.p$}", self.mean, self.half_width),
            None => write!(f, "{} ± {}", self.mean, self.half_width),
        }
    }
}

/// Rows and columns of a feature set, panicking on ragged rows.
fn shape(rows: &[Vec<f32>], what: &str) -> (usize, usize) {
    let d = rows.first().map_or(0, Vec::len);
    if let Some(i) = rows.iter().position(|r| r.len() != d) {
        panic!("{what}: row {i} has {} values, row 0 has {d}", rows[i].len());
    }
    (rows.len(), d)
}

/// k distinct indices below n, uniformly (partial Fisher–Yates), like `np.random.choice(n, k,
/// replace=False)`.
fn choose(n: usize, k: usize, rng: &mut SplitMix) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..k {
        let j = i + rng.below(n - i);
        idx.swap(i, j);
    }
    idx.truncate(k);
    idx
}

fn distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>().sqrt()
}

fn matmul(a: &[f64], b: &[f64], d: usize) -> Vec<f64> {
    let mut c = vec![0.0; d * d];
    for i in 0..d {
        for k in 0..d {
            let aik = a[i * d + k];
            for j in 0..d {
                c[i * d + j] += aik * b[k * d + j];
            }
        }
    }
    c
}

/// The symmetric positive semi-definite square root V diag(√max(λ, 0)) Vᵀ.
fn sqrt_psd(m: &[f64], d: usize) -> Vec<f64> {
    let (values, v) = symmetric_eigen(m, d);
    let roots: Vec<f64> = values.iter().map(|l| l.max(0.0).sqrt()).collect();
    let mut r = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            r[i * d + j] = (0..d).map(|k| v[i * d + k] * roots[k] * v[j * d + k]).sum();
        }
    }
    r
}
