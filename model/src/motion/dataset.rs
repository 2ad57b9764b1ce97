//! On-disk layout of an interaction data set (synthetic or converted from NTU RGB+D) and the
//! code that writes and reads it.
//!
//! ```text
//! DIR/manifest.json           the Manifest below
//! DIR/norm.json               per-dimension mean/std of the train split (see normalize.rs)
//! DIR/<split>/<id>/features.npy  [2, F, 263] f32, raw (unnormalised) features, slot order
//! DIR/<split>/<id>/state.npy     [2, 4] f32, initial state (x, z, cos heading, sin heading)
//! DIR/<split>/<id>/joints.npy    [2, F+1, 22, 3] f32, joint positions in metres
//! DIR/<split>/<id>/meta.json     class, sentences per slot (used by `engine-cli render`)
//! ```

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::bounds;
use super::classes::{ClassInfo, CLASSES};
use super::features::{self, FeatureFrame, PersonFeatures, FEATURE_DIM, STATE_DIM};
use super::npy::{self, Array};
use super::skeleton::{Pose, NUM_JOINTS};
use super::synth::Rng;

pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// 2 since the state stores the heading as (cos, sin) instead of a quaternion's (w, y); 3 since
/// the synthetic generator varies how each action is performed.
pub const FORMAT: &str = "duet-interactions/3";

/// `manifest.json`: everything a training loader needs to enumerate and label the samples.
///
/// - `format`: always [`FORMAT`]; `source`: "synthetic" or "ntu"; `seed`: the synthetic seed.
/// - `fps`, `joints`, `feature_dim`, `state_dim`: 20, 22, 263 and 4.
/// - `hash`: SHA-256 (hex) over every sample's id, class, actor slot and array bytes, in the
///   order they were written: two data sets with the same hash hold the same data.
/// - `classes`: the 26 classes (id = index, NTU action number, name, symmetric flag and the
///   active / passive sentences).
/// - `samples`: one [`SampleEntry`] per interaction, train first, then val, then test.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub source: String,
    pub seed: Option<u64>,
    pub fps: f64,
    pub joints: usize,
    pub feature_dim: usize,
    pub state_dim: usize,
    pub hash: String,
    pub classes: Vec<ClassEntry>,
    pub samples: Vec<SampleEntry>,
}

impl Manifest {
    /// A manifest in the current format over `samples`, with the 26 classes.
    pub fn new(source: &str, seed: Option<u64>, fps: f64, hash: String, samples: Vec<SampleEntry>) -> Manifest {
        Manifest {
            format: FORMAT.to_string(),
            source: source.to_string(),
            seed,
            fps,
            joints: NUM_JOINTS,
            feature_dim: FEATURE_DIM,
            state_dim: STATE_DIM,
            hash,
            classes: class_entries(),
            samples,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ClassEntry {
    pub id: usize,
    pub ntu_action: u32,
    pub name: String,
    pub symmetric: bool,
    pub active: String,
    pub passive: String,
}

/// One interaction of the manifest.
///
/// - `id`: stable name (synthetic: split plus index, e.g. "train00042"; NTU: the file stem).
/// - `split`: "train", "val" or "test" (split by performer).
/// - `class_id` / `class_name` / `symmetric`: the class (an index into `classes`).
/// - `sentence_actor` / `sentence_receiver`: the active and passive sentences (the same
///   sentence twice for a symmetric class).
/// - `actor_slot`: which person (0 or 1, the first axis of the arrays) is the actor; `null` for
///   symmetric classes and for real data, where it is unknown. Ground truth: a PIT trainer may
///   only look at it for annotated samples.
/// - `annotation_rank`: rank of the sample within its class and split; "K annotated pairs per
///   class" means the samples with `annotation_rank < K`.
/// - `performers`: performer (subject) ids of slot 0 and slot 1.
/// - `frames`: F, the number of feature frames (joints have F + 1).
/// - `path`: the sample's folder relative to the data set folder.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SampleEntry {
    pub id: String,
    pub split: String,
    pub class_id: usize,
    pub class_name: String,
    pub symmetric: bool,
    pub sentence_actor: String,
    pub sentence_receiver: String,
    pub actor_slot: Option<u8>,
    pub annotation_rank: usize,
    pub performers: [u32; 2],
    pub frames: usize,
    pub path: String,
}

impl SampleEntry {
    /// The sentence each slot gets under the true roles (actor active, receiver passive).
    pub fn slot_sentences(&self) -> [&str; 2] {
        match self.actor_slot {
            Some(1) => [&self.sentence_receiver, &self.sentence_actor],
            _ => [&self.sentence_actor, &self.sentence_receiver],
        }
    }
}

/// `meta.json` of a sample folder: what the preview needs to caption it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SampleMeta {
    pub id: String,
    pub class_name: String,
    /// Caption of slot 0 and slot 1.
    pub sentences: [String; 2],
    pub actor_slot: Option<u8>,
}

pub fn class_entries() -> Vec<ClassEntry> {
    CLASSES
        .iter()
        .enumerate()
        .map(|(id, c): (usize, &ClassInfo)| ClassEntry {
            id,
            ntu_action: c.ntu_action,
            name: c.name.to_string(),
            symmetric: c.symmetric,
            active: c.active.to_string(),
            passive: c.passive.to_string(),
        })
        .collect()
}

/// The arrays of one two-person sample, slot order.
pub struct SampleArrays {
    pub features: [Vec<FeatureFrame>; 2],
    pub state: [[f32; STATE_DIM]; 2],
    pub joints: [Vec<Pose>; 2],
}

impl SampleArrays {
    /// Features of two placed persons (same length, shared world frame).
    pub fn from_joints(joints: [Vec<Pose>; 2]) -> Result<Self> {
        if joints[0].len() != joints[1].len() {
            bail!("persons have different lengths: {} and {} frames", joints[0].len(), joints[1].len());
        }
        let p0: PersonFeatures = features::encode(&joints[0]).context("person 1")?;
        let p1: PersonFeatures = features::encode(&joints[1]).context("person 2")?;
        Ok(Self { features: [p0.features, p1.features], state: [p0.state, p1.state], joints })
    }

    pub fn frames(&self) -> usize {
        self.features[0].len()
    }

    fn arrays(&self) -> Result<[Array; 3]> {
        let f = self.frames();
        let feats: Vec<f32> = self.features.iter().flat_map(|p| p.iter().flatten().copied()).collect();
        let state: Vec<f32> = self.state.iter().flatten().copied().collect();
        let joints: Vec<f32> = self
            .joints
            .iter()
            .flat_map(|p| p.iter().flat_map(|pose| pose.iter().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32])))
            .collect();
        Ok([
            Array::new(vec![2, f, FEATURE_DIM], feats)?,
            Array::new(vec![2, STATE_DIM], state)?,
            Array::new(vec![2, f + 1, NUM_JOINTS, 3], joints)?,
        ])
    }

    /// Writes the three arrays into `dir` and feeds their bytes to `hasher`.
    pub fn write(&self, dir: &Path, hasher: &mut Sha256) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for (name, a) in ["features.npy", "state.npy", "joints.npy"].iter().zip(self.arrays()?.iter()) {
            let bytes = npy::to_bytes(a);
            hasher.update(&bytes);
            let path = dir.join(name);
            std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(())
    }

    /// Reads a sample folder, checking shapes against each other and against `frames` if given,
    /// and every value against [`bounds`].
    pub fn read(dir: &Path, frames: Option<usize>) -> Result<Self> {
        let feats_path = dir.join("features.npy");
        let state_path = dir.join("state.npy");
        let feats = npy::read_shaped(&feats_path, &[Some(2), frames, Some(FEATURE_DIM)])?;
        let f = feats.shape[1];
        let state = npy::read_shaped(&state_path, &[Some(2), Some(STATE_DIM)])?;
        let joints_path = dir.join("joints.npy");
        let joints = if joints_path.exists() {
            let j = npy::read_shaped(&joints_path, &[Some(2), Some(f + 1), Some(NUM_JOINTS), Some(3)])?;
            let person = |p: usize| -> Vec<Pose> {
                (0..=f)
                    .map(|t| {
                        let mut pose = [glam::DVec3::ZERO; NUM_JOINTS];
                        for (k, v) in pose.iter_mut().enumerate() {
                            let o = ((p * (f + 1) + t) * NUM_JOINTS + k) * 3;
                            *v = glam::DVec3::new(j.data[o] as f64, j.data[o + 1] as f64, j.data[o + 2] as f64);
                        }
                        pose
                    })
                    .collect()
            };
            let joints = [person(0), person(1)];
            bounds::check_joints(&joints, &joints_path.display().to_string())?;
            joints
        } else {
            [Vec::new(), Vec::new()]
        };
        let person_feats = |p: usize| -> Vec<FeatureFrame> {
            (0..f)
                .map(|t| {
                    let mut fr = [0f32; FEATURE_DIM];
                    let o = (p * f + t) * FEATURE_DIM;
                    fr.copy_from_slice(&feats.data[o..o + FEATURE_DIM]);
                    fr
                })
                .collect()
        };
        let st = |p: usize| [state.data[4 * p], state.data[4 * p + 1], state.data[4 * p + 2], state.data[4 * p + 3]];
        let (features, state) = ([person_feats(0), person_feats(1)], [st(0), st(1)]);
        bounds::check_features(&features, &feats_path.display().to_string())?;
        bounds::check_states(&state, &state_path.display().to_string())?;
        Ok(Self { features, state, joints })
    }
}

/// Feeds a sample's identity into the data set hash (its arrays follow via [`SampleArrays::write`]).
pub fn hash_entry(hasher: &mut Sha256, e: &SampleEntry) {
    hasher.update(e.id.as_bytes());
    hasher.update([e.class_id as u8, e.actor_slot.map_or(2, |s| s)]);
}

/// Ranks the samples of each (split, class) in a random order fixed by `seed`.
pub fn assign_ranks(entries: &mut [SampleEntry], seed: u64) {
    for (s, split) in SPLITS.iter().enumerate() {
        for class in 0..CLASSES.len() {
            let mut idx: Vec<usize> =
                (0..entries.len()).filter(|&i| entries[i].split == *split && entries[i].class_id == class).collect();
            Rng::derive(seed, 3, (s * CLASSES.len() + class) as u64).shuffle(&mut idx);
            for (rank, i) in idx.into_iter().enumerate() {
                entries[i].annotation_rank = rank;
            }
        }
    }
}

pub fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let m: Manifest = serde_json::from_str(&text).with_context(|| format!("{}: not a valid manifest", path.display()))?;
    if m.format == "duet-interactions/1" {
        bail!("{}: written by an older duet (format duet-interactions/1 stores the heading as a quaternion's (w, y), {FORMAT} as (cos, sin)): make the data set again with `engine-cli data synth` or `data ntu`", path.display());
    }
    if m.format == "duet-interactions/2" {
        bail!("{}: written by an older duet (format duet-interactions/2 comes from the earlier, far more regular synthetic generator): make the data set again with `engine-cli data synth` or `data ntu`", path.display());
    }
    if m.format != FORMAT {
        bail!("{}: format is '{}', expected '{FORMAT}'", path.display(), m.format);
    }
    Ok(m)
}
