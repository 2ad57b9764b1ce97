//! The synthetic two-person interaction set: the 26 classes as motion programs on the 22-joint
//! skeleton, 40 performers split by performer, the actor's slot drawn 50/50 per sample; and the
//! single-person set that pretrains the denoiser ([`solo`]).

mod body;
mod programs;
mod rng;
mod script;
mod solo;

use std::path::Path;

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};

pub use programs::{generate, Interaction};
pub use rng::Rng;
pub use script::{Style, FPS};
pub use solo::{make_solo_sample, solo_split_performers, write_solo_dataset, SoloProgram, SoloSample, SOLO_PROGRAMS};

use super::classes::{CLASSES, NUM_CLASSES};
use super::dataset::{self, Manifest, SampleArrays, SampleEntry, SampleMeta, SPLITS};
use super::normalize;
use super::skeleton;

pub const NUM_PERFORMERS: usize = 40;

/// Performer ids of each split: 30 / 5 / 5.
pub fn split_performers(split: usize) -> std::ops::Range<usize> {
    match split {
        0 => 0..30,
        1 => 30..35,
        _ => 35..NUM_PERFORMERS,
    }
}

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub counts: [usize; 3],
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self { counts: [4000, 600, 600], seed: 1 }
    }
}

/// One sample, fully determined by (seed, split, index).
pub struct Sample {
    pub entry: SampleEntry,
    pub arrays: SampleArrays,
    /// Contact frame (in the sample's frames) for classes with a clear contact.
    pub contact: Option<usize>,
}

/// Generates sample `index` of `split`; `annotation_rank` is filled in later.
pub fn make_sample(seed: u64, split: usize, index: usize) -> Result<Sample> {
    let mut rng = Rng::derive(seed, 10 + split as u64, index as u64);
    let class = index % NUM_CLASSES;
    let pool = split_performers(split);
    let p0 = pool.start + rng.below(pool.len());
    let mut p1 = pool.start + rng.below(pool.len() - 1);
    if p1 >= p0 {
        p1 += 1;
    }
    let styles = [Style::performer(seed, p0), Style::performer(seed, p1)];
    let inter = generate(class, [&styles[0], &styles[1]], &mut rng);
    let info = &CLASSES[class];
    let swap = rng.chance(0.5);
    let [actor, receiver] = inter.persons;
    let mut persons = if swap { [receiver, actor] } else { [actor, receiver] };
    skeleton::place_on_floor(&mut persons);
    let arrays = SampleArrays::from_joints(persons)?;
    let performers = if swap { [p1 as u32, p0 as u32] } else { [p0 as u32, p1 as u32] };
    let id = format!("{}{index:05}", SPLITS[split]);
    let entry = SampleEntry {
        path: format!("{}/{id}", SPLITS[split]),
        id,
        split: SPLITS[split].to_string(),
        class_id: class,
        class_name: info.name.to_string(),
        symmetric: info.symmetric,
        sentence_actor: info.active.to_string(),
        sentence_receiver: info.passive.to_string(),
        actor_slot: (!info.symmetric).then_some(swap as u8),
        annotation_rank: 0,
        performers,
        frames: arrays.frames(),
    };
    Ok(Sample { entry, arrays, contact: inter.contact })
}

/// A bar over `total` samples headed `label`, hidden unless `show`.
fn progress_bar(total: usize, show: bool, label: &str) -> ProgressBar {
    let bar = if show { ProgressBar::new(total as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template(&format!("{label} {{bar:40}} {{pos}}/{{len}} samples  {{elapsed}} elapsed, ETA {{eta}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Writes a sample's folder under `out`: its arrays (by `write_arrays`) and meta.json, its
/// identity and array bytes fed to the data set's hash.
fn write_sample_folder(out: &Path, entry: &SampleEntry, hasher: &mut Sha256, write_arrays: impl FnOnce(&Path, &mut Sha256) -> Result<()>) -> Result<()> {
    dataset::hash_entry(hasher, entry);
    let dir = out.join(&entry.path);
    write_arrays(&dir, hasher)?;
    let meta = SampleMeta { id: entry.id.clone(), class_name: entry.class_name.clone(), sentences: entry.slot_sentences().map(str::to_string), actor_slot: entry.actor_slot };
    dataset::write_json(&dir.join("meta.json"), &meta)
}

/// Writes the whole data set into `out` (manifest.json, norm.json and one folder per sample).
pub fn write_dataset(out: &Path, cfg: &SynthConfig, show_progress: bool) -> Result<Manifest> {
    if cfg.counts[0] == 0 {
        bail!("--train must be at least 1 (the normalisation needs train samples)");
    }
    let total: usize = cfg.counts.iter().sum();
    let bar = progress_bar(total, show_progress, "synth");
    let mut entries = Vec::with_capacity(total);
    let mut hasher = Sha256::new();
    for (split, &count) in cfg.counts.iter().enumerate() {
        for index in 0..count {
            let s = make_sample(cfg.seed, split, index)?;
            write_sample_folder(out, &s.entry, &mut hasher, |dir, h| s.arrays.write(dir, h))?;
            entries.push(s.entry);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    dataset::assign_ranks(&mut entries, cfg.seed);
    let manifest = Manifest::new("synthetic", Some(cfg.seed), script::FPS, dataset::hex(&hasher.finalize()), entries);
    dataset::write_json(&out.join("manifest.json"), &manifest)?;
    normalize::write(out, &manifest)?;
    Ok(manifest)
}
