//! `engine-cli data probe`: how far a linear model gets at telling a data set's classes apart.
//! Each sample becomes the per-dimension mean and standard deviation over time of both persons'
//! features plus both initial states; ridge regression onto the one-hot class, trained on the
//! train split with the regularisation chosen on the val split, is scored on the test split. A
//! benchmark whose probe scores ~100% cannot separate good generators from rough ones.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use serde::Serialize;

use super::dataset::{self, SampleArrays};
use super::features::{FEATURE_DIM, STATE_DIM};

/// Length of a sample's summary: mean and std of 263 features for 2 persons, and 2 states.
pub const SUMMARY_DIM: usize = 2 * 2 * FEATURE_DIM + 2 * STATE_DIM;

/// Ridge strengths tried, as multiples of the number of training samples.
const LAMBDAS: [f64; 9] = [1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0];

#[derive(Debug, Serialize)]
pub struct ClassAccuracy {
    pub class: String,
    pub test_samples: usize,
    pub accuracy: f64,
}

#[derive(Debug, Serialize)]
pub struct ProbeReport {
    pub train_samples: usize,
    pub val_samples: usize,
    pub test_samples: usize,
    /// The chosen ridge strength (times the number of training samples) and its val accuracy.
    pub lambda: f64,
    pub val_accuracy: f64,
    pub test_accuracy: f64,
    /// The nearest class centroid (standardised summaries) on the test split, for scale.
    pub centroid_accuracy: f64,
    pub classes: Vec<ClassAccuracy>,
    /// The most frequent mistakes on the test split: (true class, predicted class, count).
    pub confusions: Vec<(String, String, usize)>,
}

/// The summary of one sample (slot order: person 1's then person 2's figures).
pub fn summary(a: &SampleArrays) -> Vec<f64> {
    let mut out = Vec::with_capacity(SUMMARY_DIM);
    for p in &a.features {
        let n = p.len().max(1) as f64;
        let mean: Vec<f64> = (0..FEATURE_DIM).map(|d| p.iter().map(|f| f[d] as f64).sum::<f64>() / n).collect();
        let std = (0..FEATURE_DIM).map(|d| (p.iter().map(|f| (f[d] as f64 - mean[d]).powi(2)).sum::<f64>() / n).sqrt());
        out.extend_from_slice(&mean);
        out.extend(std);
    }
    out.extend(a.state.iter().flatten().map(|&v| v as f64));
    out
}

/// Summaries standardised with the train split's mean and std (constant dimensions become 0).
struct Standardiser {
    mean: Vec<f64>,
    inv_std: Vec<f64>,
}

impl Standardiser {
    fn fit(rows: &[Vec<f64>]) -> Self {
        let n = rows.len() as f64;
        let mean: Vec<f64> = (0..SUMMARY_DIM).map(|d| rows.iter().map(|r| r[d]).sum::<f64>() / n).collect();
        let inv_std = (0..SUMMARY_DIM)
            .map(|d| {
                let s = (rows.iter().map(|r| (r[d] - mean[d]).powi(2)).sum::<f64>() / n).sqrt();
                if s > 1e-9 { 1.0 / s } else { 0.0 }
            })
            .collect();
        Self { mean, inv_std }
    }

    fn apply(&self, rows: &mut [Vec<f64>]) {
        for r in rows {
            for (d, v) in r.iter_mut().enumerate() {
                *v = (*v - self.mean[d]) * self.inv_std[d];
            }
        }
    }
}

/// In-place Cholesky factorisation of a symmetric positive definite `n`×`n` matrix (lower).
fn cholesky(a: &mut [f64], n: usize) -> Result<()> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d <= 0.0 {
            bail!("the probe's normal equations are not positive definite (pivot {j})");
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    Ok(())
}

/// Solves L Lᵀ x = b for each of the `m` columns of `b` (row-major n×m), in place.
fn cholesky_solve(l: &[f64], n: usize, b: &mut [f64], m: usize) {
    for c in 0..m {
        for i in 0..n {
            let mut s = b[i * m + c];
            for k in 0..i {
                s -= l[i * n + k] * b[k * m + c];
            }
            b[i * m + c] = s / l[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = b[i * m + c];
            for k in i + 1..n {
                s -= l[k * n + i] * b[k * m + c];
            }
            b[i * m + c] = s / l[i * n + i];
        }
    }
}

/// Ridge regression of one-hot classes on standardised summaries.
struct Ridge {
    /// Xᵀ X and Xᵀ (Y − ȳ) of the training rows.
    gram: Vec<f64>,
    cross: Vec<f64>,
    class_mean: Vec<f64>,
    classes: usize,
    rows: usize,
}

impl Ridge {
    fn new(x: &[Vec<f64>], y: &[usize], classes: usize) -> Self {
        let d = SUMMARY_DIM;
        let n = x.len();
        let mut class_mean = vec![0.0; classes];
        for &c in y {
            class_mean[c] += 1.0 / n as f64;
        }
        let mut gram = vec![0.0; d * d];
        let mut cross = vec![0.0; d * classes];
        for (r, &c) in x.iter().zip(y) {
            for i in 0..d {
                let ri = r[i];
                if ri == 0.0 {
                    continue;
                }
                let row = &mut gram[i * d..i * d + i + 1];
                for (g, &rj) in row.iter_mut().zip(&r[..=i]) {
                    *g += ri * rj;
                }
                for k in 0..classes {
                    cross[i * classes + k] += ri * ((k == c) as u8 as f64 - class_mean[k]);
                }
            }
        }
        Self { gram, cross, class_mean, classes, rows: n }
    }

    /// The weights (d × classes) for ridge strength `lambda` × rows.
    fn weights(&self, lambda: f64) -> Result<Vec<f64>> {
        let d = SUMMARY_DIM;
        let mut a = self.gram.clone();
        for i in 0..d {
            a[i * d + i] += lambda * self.rows as f64;
        }
        cholesky(&mut a, d)?;
        let mut w = self.cross.clone();
        cholesky_solve(&a, d, &mut w, self.classes);
        Ok(w)
    }

    fn predict(&self, w: &[f64], x: &[f64]) -> usize {
        (0..self.classes)
            .map(|k| (k, self.class_mean[k] + x.iter().enumerate().map(|(i, v)| v * w[i * self.classes + k]).sum::<f64>()))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |(k, _)| k)
    }
}

fn accuracy(predicted: &[usize], truth: &[usize]) -> f64 {
    predicted.iter().zip(truth).filter(|(p, t)| p == t).count() as f64 / truth.len().max(1) as f64
}

/// Reads every sample of `split` as (summary, class id).
fn read_split(data: &Path, m: &dataset::Manifest, split: &str) -> Result<(Vec<Vec<f64>>, Vec<usize>)> {
    let mut x = Vec::new();
    let mut y = Vec::new();
    for e in m.samples.iter().filter(|e| e.split == split) {
        x.push(summary(&SampleArrays::read(&data.join(&e.path), Some(e.frames))?));
        y.push(e.class_id);
    }
    Ok((x, y))
}

/// Trains the probe on `data`'s train split, picks its strength on val and scores test.
pub fn run(data: &Path) -> Result<ProbeReport> {
    let m = dataset::read_manifest(data)?;
    let (mut train_x, train_y) = read_split(data, &m, "train")?;
    let (mut val_x, val_y) = read_split(data, &m, "val")?;
    let (mut test_x, test_y) = read_split(data, &m, "test")?;
    for (name, n) in [("train", train_x.len()), ("val", val_x.len()), ("test", test_x.len())] {
        if n == 0 {
            bail!("{}: the probe needs samples in the {name} split, found none", data.display());
        }
    }
    let classes = m.classes.len();
    let standard = Standardiser::fit(&train_x);
    for rows in [&mut train_x, &mut val_x, &mut test_x] {
        standard.apply(rows);
    }
    let ridge = Ridge::new(&train_x, &train_y, classes);
    let mut best: Option<(f64, f64, Vec<f64>)> = None;
    for &lambda in &LAMBDAS {
        let w = ridge.weights(lambda)?;
        let predicted: Vec<usize> = val_x.iter().map(|x| ridge.predict(&w, x)).collect();
        let acc = accuracy(&predicted, &val_y);
        // Ties go to the stronger regularisation, which comes later.
        if best.as_ref().is_none_or(|b| acc >= b.1) {
            best = Some((lambda, acc, w));
        }
    }
    let (lambda, val_accuracy, w) = best.expect("LAMBDAS is not empty");
    let predicted: Vec<usize> = test_x.iter().map(|x| ridge.predict(&w, x)).collect();

    let mut centroids = vec![vec![0.0; SUMMARY_DIM]; classes];
    let mut counts = vec![0usize; classes];
    for (x, &c) in train_x.iter().zip(&train_y) {
        counts[c] += 1;
        for (s, v) in centroids[c].iter_mut().zip(x) {
            *s += v;
        }
    }
    for (c, n) in centroids.iter_mut().zip(&counts) {
        c.iter_mut().for_each(|s| *s /= (*n).max(1) as f64);
    }
    let nearest = |x: &Vec<f64>| {
        let dist = |c: &Vec<f64>| c.iter().zip(x).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
        (0..classes).filter(|&k| counts[k] > 0).min_by(|&a, &b| dist(&centroids[a]).total_cmp(&dist(&centroids[b]))).unwrap_or(0)
    };
    let centroid_predicted: Vec<usize> = test_x.iter().map(nearest).collect();

    let per_class = m
        .classes
        .iter()
        .enumerate()
        .filter_map(|(k, c)| {
            let idx: Vec<usize> = (0..test_y.len()).filter(|&i| test_y[i] == k).collect();
            (!idx.is_empty()).then(|| ClassAccuracy {
                class: c.name.clone(),
                test_samples: idx.len(),
                accuracy: idx.iter().filter(|&&i| predicted[i] == k).count() as f64 / idx.len() as f64,
            })
        })
        .collect();
    let mut mistakes: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for (&p, &t) in predicted.iter().zip(&test_y) {
        if p != t {
            *mistakes.entry((t, p)).or_default() += 1;
        }
    }
    let mut confusions: Vec<(String, String, usize)> = mistakes.into_iter().map(|((t, p), n)| (m.classes[t].name.clone(), m.classes[p].name.clone(), n)).collect();
    confusions.sort_by_key(|c| std::cmp::Reverse(c.2));
    confusions.truncate(10);
    Ok(ProbeReport {
        confusions,
        train_samples: train_x.len(),
        val_samples: val_x.len(),
        test_samples: test_x.len(),
        lambda,
        val_accuracy,
        test_accuracy: accuracy(&predicted, &test_y),
        centroid_accuracy: accuracy(&centroid_predicted, &test_y),
        classes: per_class,
    })
}

pub fn print(r: &ProbeReport) {
    println!("linear probe: ridge on per-dimension mean and std over time of both persons' features and both states");
    println!("{} train / {} val / {} test samples; ridge strength {} x train samples (val accuracy {:.1}%)", r.train_samples, r.val_samples, r.test_samples, r.lambda, 100.0 * r.val_accuracy);
    println!("{:<28} {:>5} {:>9}", "class", "n", "accuracy");
    for c in &r.classes {
        println!("{:<28} {:>5} {:>8.1}%", c.class, c.test_samples, 100.0 * c.accuracy);
    }
    let lowest = r.classes.iter().map(|c| c.accuracy).fold(1.0, f64::min);
    println!("{:<28} {:>5} {:>8.1}%", "all", r.test_samples, 100.0 * r.test_accuracy);
    println!("lowest class {:.1}%; nearest class centroid {:.1}%", 100.0 * lowest, 100.0 * r.centroid_accuracy);
    if !r.confusions.is_empty() {
        let list: Vec<String> = r.confusions.iter().map(|(t, p, n)| format!("{t} as {p} ({n})")).collect();
        println!("most confused: {}", list.join(", "));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_small_system() {
        // A = [[4, 2], [2, 3]], b = A [1, -2] = [0, -4].
        let mut a = vec![4.0, 2.0, 2.0, 3.0];
        cholesky(&mut a, 2).unwrap();
        let mut b = vec![0.0, -4.0];
        cholesky_solve(&a, 2, &mut b, 1);
        assert!((b[0] - 1.0).abs() < 1e-12 && (b[1] + 2.0).abs() < 1e-12, "{b:?}");
        assert!(cholesky(&mut [1.0, 2.0, 2.0, 1.0], 2).is_err());
    }
}
