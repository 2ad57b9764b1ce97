//! Per-dimension mean/std over the train split, stored as `norm.json` next to the manifest and
//! used by training and sampling: `x_norm = (x - mean) / std`.
//!
//! `norm.json` fields: `feature_mean`, `feature_std` (263 each, over every feature frame of both
//! persons of every train sample), `state_mean`, `state_std` (4 each, over both persons' initial
//! states in the pair's own frame, [`pair_frame`]), `pair_frame` (true: the state statistics are
//! of that frame; files without it predate it and are refused), `std_floor` (std values below it are raised to it so that near-constant dimensions
//! such as a rarely used contact flag do not blow up), `train_samples`, `train_frames` and
//! `dataset_hash` (the manifest's hash, to detect stale statistics).

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::dataset::{self, Manifest, SampleArrays};
use super::features::{pair_frame, FEATURE_DIM, STATE_DIM};

pub const STD_FLOOR: f32 = 0.01;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Norm {
    pub feature_mean: Vec<f32>,
    pub feature_std: Vec<f32>,
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    /// The state statistics are of states in the pair frame; false in checkpoints trained before
    /// it, whose states are in the data's world frame.
    #[serde(default)]
    pub pair_frame: bool,
    pub std_floor: f32,
    pub train_samples: usize,
    pub train_frames: usize,
    pub dataset_hash: String,
}

struct Moments {
    n: f64,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Moments {
    fn new(dim: usize) -> Self {
        Self { n: 0.0, sum: vec![0.0; dim], sq: vec![0.0; dim] }
    }

    fn add(&mut self, x: &[f32]) {
        self.n += 1.0;
        for (k, &v) in x.iter().enumerate() {
            self.sum[k] += v as f64;
            self.sq[k] += (v as f64) * (v as f64);
        }
    }

    fn mean_std(&self) -> (Vec<f32>, Vec<f32>) {
        let mean: Vec<f64> = self.sum.iter().map(|s| s / self.n).collect();
        let std = self
            .sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| ((q / self.n - m * m).max(0.0).sqrt() as f32).max(STD_FLOOR))
            .collect();
        (mean.iter().map(|&m| m as f32).collect(), std)
    }
}

/// Computes the statistics of the train split of the data set in `dir`.
pub fn compute(dir: &Path, manifest: &Manifest) -> Result<Norm> {
    let mut feats = Moments::new(FEATURE_DIM);
    let mut states = Moments::new(STATE_DIM);
    let mut samples = 0;
    for e in manifest.samples.iter().filter(|e| e.split == "train") {
        let s = SampleArrays::read(&dir.join(&e.path), Some(e.frames))
            .with_context(|| format!("sample {}", e.id))?;
        for p in 0..2 {
            s.features[p].iter().for_each(|f| feats.add(f));
        }
        pair_frame(&s.state).iter().for_each(|st| states.add(st));
        samples += 1;
    }
    if samples == 0 {
        bail!("{}: the manifest has no train samples to compute mean/std from", dir.display());
    }
    let (feature_mean, feature_std) = feats.mean_std();
    let (state_mean, state_std) = states.mean_std();
    Ok(Norm {
        feature_mean,
        feature_std,
        state_mean,
        state_std,
        pair_frame: true,
        std_floor: STD_FLOOR,
        train_samples: samples,
        train_frames: feats.n as usize / 2,
        dataset_hash: manifest.hash.clone(),
    })
}

/// Computes and writes `DIR/norm.json`.
pub fn write(dir: &Path, manifest: &Manifest) -> Result<Norm> {
    let norm = compute(dir, manifest)?;
    dataset::write_json(&dir.join("norm.json"), &norm)?;
    Ok(norm)
}

pub fn read(dir: &Path) -> Result<Norm> {
    let path = dir.join("norm.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let n: Norm = serde_json::from_str(&text).with_context(|| format!("{}: not a valid norm.json", path.display()))?;
    if n.feature_mean.len() != FEATURE_DIM
        || n.feature_std.len() != FEATURE_DIM
        || n.state_mean.len() != STATE_DIM
        || n.state_std.len() != STATE_DIM
    {
        bail!("{}: expected {FEATURE_DIM} feature and {STATE_DIM} state values per statistic", path.display());
    }
    if !n.pair_frame {
        bail!("{}: computed by an older duet, before the states were put in the pair frame; run `engine-cli data normalize --data {}`", path.display(), dir.display());
    }
    Ok(n)
}
