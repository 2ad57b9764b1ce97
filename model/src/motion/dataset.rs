//! On-disk layout of an interaction data set (synthetic or converted from NTU RGB+D), or of the
//! single-person set that pretrains the denoiser, and the code that writes and reads it.
//!
//! ```text
//! DIR/manifest.json           the Manifest below
//! DIR/norm.json               per-dimension mean/std of the train split (see normalize.rs);
//!                             interaction sets only
//! DIR/<split>/<id>/features.npy  [P, F, 263] f32, raw (unnormalised) features, slot order
//! DIR/<split>/<id>/state.npy     [P, 4] f32, initial state (x, z, cos heading, sin heading)
//! DIR/<split>/<id>/joints.npy    [P, F+1, 22, 3] f32, joint positions in metres
//! DIR/<split>/<id>/meta.json     class, sentences per slot (used by `engine-cli render`)
//! ```
//!
//! P is the manifest's `persons`: 2 ([`SampleArrays`]) or 1 ([`SoloArrays`]).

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
/// - `format`: always [`FORMAT`]; `source`: "synthetic", "ntu" or "synthetic-solo"; `seed`: the
///   synthetic seed.
/// - `fps`, `joints`, `feature_dim`, `state_dim`: 20, 22, 263 and 4.
/// - `persons`: 2 for interaction sets, 1 for single-person sets (`source` "synthetic-solo"),
///   which have no norm.json: training normalises them with an interaction set's statistics.
/// - `hash`: SHA-256 (hex) over every sample's id, class, actor slot and array bytes, in the
///   order they were written: two data sets with the same hash hold the same data.
/// - `classes`: the 26 classes (id = index, NTU action number, name, symmetric flag and the
///   active / passive sentences); in a single-person set its motion programs (NTU action 0,
///   symmetric, both sentences the program's first phrasing).
/// - `samples`: one [`SampleEntry`] per sample, train first, then val, then test.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub source: String,
    pub seed: Option<u64>,
    pub fps: f64,
    pub joints: usize,
    pub feature_dim: usize,
    pub state_dim: usize,
    /// Manifests written before single-person sets existed are all of interactions.
    #[serde(default = "two_persons")]
    pub persons: usize,
    pub hash: String,
    pub classes: Vec<ClassEntry>,
    pub samples: Vec<SampleEntry>,
}

fn two_persons() -> usize {
    2
}

/// `source` of the synthetic single-person set.
pub const SOLO_SOURCE: &str = "synthetic-solo";

impl Manifest {
    /// An interaction manifest in the current format over `samples`, with the 26 classes.
    pub fn new(source: &str, seed: Option<u64>, fps: f64, hash: String, samples: Vec<SampleEntry>) -> Manifest {
        Manifest {
            format: FORMAT.to_string(),
            source: source.to_string(),
            seed,
            fps,
            joints: NUM_JOINTS,
            feature_dim: FEATURE_DIM,
            state_dim: STATE_DIM,
            persons: 2,
            hash,
            classes: class_entries(),
            samples,
        }
    }

    /// The manifest of the synthetic single-person set, whose classes are its motion programs.
    pub fn solo(seed: u64, fps: f64, hash: String, classes: Vec<ClassEntry>, samples: Vec<SampleEntry>) -> Manifest {
        Manifest { persons: 1, source: SOLO_SOURCE.to_string(), classes, ..Manifest::new("", Some(seed), fps, hash, samples) }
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
///   sentence twice for a symmetric class, and in a single-person set the phrasing drawn).
/// - `actor_slot`: which person (0 or 1, the first axis of the arrays) is the actor; `null` for
///   symmetric classes and for real data, where it is unknown. Ground truth: a PIT trainer may
///   only look at it for annotated samples.
/// - `annotation_rank`: rank of the sample within its class and split; "K annotated pairs per
///   class" means the samples with `annotation_rank < K`. 0 in a single-person set (no roles).
/// - `performers`: performer (subject) ids of slot 0 and slot 1 (the same id twice in a
///   single-person set).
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
    /// Caption of slot 0 and slot 1 (a single-person sample's sentence twice; the preview shows
    /// one caption per person drawn).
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

    /// Writes the three arrays into `dir` and feeds their bytes to `hasher`.
    pub fn write(&self, dir: &Path, hasher: &mut Sha256) -> Result<()> {
        write_arrays(dir, &self.features, &self.state, &self.joints, hasher)
    }

    /// Reads a sample folder, checking shapes against each other and against `frames` if given,
    /// and every value against [`bounds`].
    pub fn read(dir: &Path, frames: Option<usize>) -> Result<Self> {
        let (features, state, joints) = read_arrays::<2>(dir, frames)?;
        Ok(Self { features, state, joints })
    }
}

/// The arrays of one single-person sample: the same files as [`SampleArrays`] with P = 1.
pub struct SoloArrays {
    pub features: Vec<FeatureFrame>,
    pub state: [f32; STATE_DIM],
    pub joints: Vec<Pose>,
}

impl SoloArrays {
    /// Features of one placed person.
    pub fn from_joints(joints: Vec<Pose>) -> Result<Self> {
        let p = features::encode(&joints)?;
        Ok(Self { features: p.features, state: p.state, joints })
    }

    pub fn frames(&self) -> usize {
        self.features.len()
    }

    /// Writes the three arrays into `dir` and feeds their bytes to `hasher`.
    pub fn write(&self, dir: &Path, hasher: &mut Sha256) -> Result<()> {
        let joints = std::slice::from_ref(&self.joints);
        write_arrays(dir, std::slice::from_ref(&self.features), &[self.state], joints, hasher)
    }

    /// Reads a sample folder with the checks of [`SampleArrays::read`].
    pub fn read(dir: &Path, frames: Option<usize>) -> Result<Self> {
        let ([features], [state], [joints]) = read_arrays::<1>(dir, frames)?;
        Ok(Self { features, state, joints })
    }
}

/// Writes features.npy, state.npy and joints.npy of the persons given, in order, into `dir`,
/// and feeds their bytes to `hasher`.
fn write_arrays(dir: &Path, feats: &[Vec<FeatureFrame>], state: &[[f32; STATE_DIM]], joints: &[Vec<Pose>], hasher: &mut Sha256) -> Result<()> {
    let (p, f) = (feats.len(), feats[0].len());
    let feats: Vec<f32> = feats.iter().flat_map(|p| p.iter().flatten().copied()).collect();
    let state: Vec<f32> = state.iter().flatten().copied().collect();
    let joints: Vec<f32> =
        joints.iter().flat_map(|p| p.iter().flat_map(|pose| pose.iter().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32]))).collect();
    let arrays = [
        Array::new(vec![p, f, FEATURE_DIM], feats)?,
        Array::new(vec![p, STATE_DIM], state)?,
        Array::new(vec![p, f + 1, NUM_JOINTS, 3], joints)?,
    ];
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (name, a) in ["features.npy", "state.npy", "joints.npy"].iter().zip(arrays.iter()) {
        let bytes = npy::to_bytes(a);
        hasher.update(&bytes);
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Features, states and joints of the `P` persons of a sample.
type PersonsArrays<const P: usize> = ([Vec<FeatureFrame>; P], [[f32; STATE_DIM]; P], [Vec<Pose>; P]);

/// Reads the arrays of a sample folder of `P` persons (joints empty where it has no
/// joints.npy), shapes checked against `P`, each other and `frames` if given, values against
/// [`bounds`].
fn read_arrays<const P: usize>(dir: &Path, frames: Option<usize>) -> Result<PersonsArrays<P>> {
    let feats_path = dir.join("features.npy");
    let state_path = dir.join("state.npy");
    let feats = npy::read_shaped(&feats_path, &[Some(P), frames, Some(FEATURE_DIM)])?;
    let f = feats.shape[1];
    let state = npy::read_shaped(&state_path, &[Some(P), Some(STATE_DIM)])?;
    let joints_path = dir.join("joints.npy");
    let joints = if joints_path.exists() {
        let j = npy::read_shaped(&joints_path, &[Some(P), Some(f + 1), Some(NUM_JOINTS), Some(3)])?;
        let joints: [Vec<Pose>; P] = std::array::from_fn(|p| {
            (0..=f)
                .map(|t| {
                    std::array::from_fn(|k| {
                        let o = ((p * (f + 1) + t) * NUM_JOINTS + k) * 3;
                        glam::DVec3::new(j.data[o] as f64, j.data[o + 1] as f64, j.data[o + 2] as f64)
                    })
                })
                .collect()
        });
        bounds::check_joints(&joints, &joints_path.display().to_string())?;
        joints
    } else {
        std::array::from_fn(|_| Vec::new())
    };
    let features: [Vec<FeatureFrame>; P] = std::array::from_fn(|p| {
        (0..f)
            .map(|t| {
                let o = (p * f + t) * FEATURE_DIM;
                std::array::from_fn(|i| feats.data[o + i])
            })
            .collect()
    });
    let state: [[f32; STATE_DIM]; P] = std::array::from_fn(|p| std::array::from_fn(|i| state.data[STATE_DIM * p + i]));
    bounds::check_features(&features, &feats_path.display().to_string())?;
    bounds::check_states(&state, &state_path.display().to_string())?;
    Ok((features, state, joints))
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

/// Reads the manifest of a two-person interaction set; a single-person set is refused.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let (m, path) = read_any_manifest(dir)?;
    if m.persons == 1 {
        bail!("{}: a single-person set (source '{}'), where this needs a two-person interaction set; a single-person set has no norm.json of its own: training normalises it with an interaction set's norm.json (`--norm DIR`)", path.display(), m.source);
    }
    if m.persons != 2 {
        bail!("{}: {} persons per sample, expected 2", path.display(), m.persons);
    }
    Ok(m)
}

/// Reads the manifest of a single-person set (`engine-cli data synth-solo`).
pub fn read_solo_manifest(dir: &Path) -> Result<Manifest> {
    let (m, path) = read_any_manifest(dir)?;
    if m.persons != 1 {
        bail!("{}: {} persons per sample, expected a single-person set (`engine-cli data synth-solo`)", path.display(), m.persons);
    }
    Ok(m)
}

/// The manifest in `dir` in the current format, of either kind of set, and its path for messages.
pub fn read_any_manifest(dir: &Path) -> Result<(Manifest, std::path::PathBuf)> {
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
    Ok((m, path))
}
