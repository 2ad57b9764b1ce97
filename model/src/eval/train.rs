//! `engine-cli train-evaluator`: trains one evaluator on the training split (never val or
//! test) with softmax cross-entropy and reports its validation accuracy.
//!
//! The consistency evaluator sees true pairs and mismatched pairs 1:1. The mismatches are hard
//! so that it measures how two motions fit, not which class they are: a partner from another
//! sample of the same class (placed where that sample's partner stood), the partner shifted in
//! time, the partner moved or turned, and (asymmetric classes) the two persons' placements
//! swapped. True pairs are cut at a random common start as often as shifted ones are, so that
//! starting mid-motion gives nothing away.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::checkpoint::{self, Metadata};
use engine::optim::{AdamConfig, AdamW, Ema, LrSchedule};
use engine::{Backend, Device, Tape};
use glam::{DQuat, DVec3};
use serde::Serialize;

use super::evaluator::{argmax, softmax, state_at, EvalConfig, Evaluator, Kind};
use crate::denoiser::SplitMix;
use crate::motion::dataset::{self, Manifest, SampleArrays};
use crate::motion::features::{self, state_yaw};
use crate::motion::normalize::{self, Norm};
use crate::sample::Generated;
use crate::train;

#[derive(Args, Clone, Debug)]
pub struct TrainEvaluatorArgs {
    /// Data set folder (manifest.json, norm.json, samples).
    #[arg(long)]
    pub data: PathBuf,
    /// Which evaluator.
    #[arg(long, value_parser = crate::eval::evaluator::Kind::NAMES)]
    pub kind: String,
    /// The evaluator's folder (evals/NAME): checkpoints and the training log.
    #[arg(long)]
    pub out: PathBuf,
    /// Evaluator size.
    #[arg(long, default_value = "small", value_parser = crate::eval::evaluator::EvalConfig::NAMES)]
    pub config: String,
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Peak learning rate (warm-up over the first 5% of steps, then cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Decay of the weight average the evaluator is saved and validated as (0: the last
    /// weights). The last weights of a run swing: a consistency evaluator's share of real test
    /// pairs judged true went 82.7, 85.2, 93.0, 89.5, 80.7% at steps 600 to 3000 of one run.
    #[arg(long, default_value_t = DEFAULT_EMA)]
    pub ema: f32,
    /// Continue the run in --out from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Where the models run.
    #[arg(long, default_value = "cpu", value_parser = engine::Backend::NAMES)]
    pub backend: String,
}

/// `--ema`'s default.
pub const DEFAULT_EMA: f32 = 0.999;

/// One interaction of the data, in world units, with what the evaluators learn from it.
pub struct Example {
    pub pair: Generated,
    pub class: usize,
    pub symmetric: bool,
    pub actor_slot: Option<u8>,
}

/// The examples of one split.
pub fn load_examples(dir: &Path, manifest: &Manifest, split: &str) -> Result<Vec<Example>> {
    manifest
        .samples
        .iter()
        .filter(|e| e.split == split)
        .map(|e| {
            let a = SampleArrays::read(&dir.join(&e.path), Some(e.frames)).with_context(|| format!("sample {}", e.id))?;
            Ok(Example { pair: Generated { features: a.features, state: a.state }, class: e.class_id, symmetric: e.symmetric, actor_slot: e.actor_slot })
        })
        .collect()
}

/// How a mismatched pair was made (the consistency evaluator's negatives).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mismatch {
    /// Person 2 from another sample of the same class, placed where that sample's person 2 stood
    /// relative to its person 1.
    SameClassPartner,
    /// Person 2 shifted in time against person 1.
    TimeShifted,
    /// Person 2 moved and/or turned about its start.
    Replaced,
    /// The two persons' initial placements exchanged (asymmetric classes).
    PlacementSwapped,
}

impl Mismatch {
    pub const ALL: [Mismatch; 4] = [Mismatch::SameClassPartner, Mismatch::TimeShifted, Mismatch::Replaced, Mismatch::PlacementSwapped];
}

/// Frames a cut or shifted pair keeps at least.
pub const MIN_FRAMES: usize = 20;

/// The pair with its persons exchanged.
pub fn swapped(p: &Generated) -> Generated {
    Generated { features: [p.features[1].clone(), p.features[0].clone()], state: [p.state[1], p.state[0]] }
}

/// Person `p`'s motion from frame `start` for `len` frames, re-based on its root at `start`.
fn cut_person(pair: &Generated, p: usize, start: usize, len: usize) -> (Vec<features::FeatureFrame>, [f32; 4]) {
    let (root, yaw) = features::root_track(&pair.features[p][..start + 1], &pair.state[p])[start];
    (pair.features[p][start..start + len].to_vec(), state_at(root, yaw))
}

/// Both persons from frame `start` for `len` frames.
pub fn cut(pair: &Generated, start: usize, len: usize) -> Generated {
    let (f0, s0) = cut_person(pair, 0, start, len);
    let (f1, s1) = cut_person(pair, 1, start, len);
    Generated { features: [f0, f1], state: [s0, s1] }
}

/// Person 2 ahead of person 1 by `shift` frames (behind for a negative shift); None when fewer
/// than [`MIN_FRAMES`] frames would overlap.
pub fn time_shifted(pair: &Generated, shift: isize) -> Option<Generated> {
    let f = pair.features[0].len().min(pair.features[1].len());
    let s = shift.unsigned_abs();
    if f < s + MIN_FRAMES {
        return None;
    }
    let (a, b) = if shift >= 0 { (0, s) } else { (s, 0) };
    let (f0, s0) = cut_person(pair, 0, a, f - s);
    let (f1, s1) = cut_person(pair, 1, b, f - s);
    Some(Generated { features: [f0, f1], state: [s0, s1] })
}

/// Person 2 moved by `offset` (x, z in metres) and turned by `turn` radians about its start.
pub fn replaced(pair: &Generated, offset: (f64, f64), turn: f64) -> Generated {
    let s = pair.state[1];
    let root = DVec3::new(s[0] as f64 + offset.0, 0.0, s[1] as f64 + offset.1);
    Generated { features: pair.features.clone(), state: [pair.state[0], state_at(root, state_yaw(&s) + turn)] }
}

/// The two persons' initial placements exchanged, each keeping its own motion.
pub fn placement_swapped(pair: &Generated) -> Generated {
    Generated { features: pair.features.clone(), state: [pair.state[1], pair.state[0]] }
}

/// Person 1 of `a` with person 2 of `b`, placed relative to `a`'s person 1 as `b`'s person 2
/// stood relative to `b`'s person 1; both cut to the shorter length.
pub fn partner_from(a: &Generated, b: &Generated) -> Generated {
    let f = a.features[0].len().min(b.features[1].len());
    let (pa, ya) = (DVec3::new(a.state[0][0] as f64, 0.0, a.state[0][1] as f64), state_yaw(&a.state[0]));
    let (pb, yb) = (DVec3::new(b.state[0][0] as f64, 0.0, b.state[0][1] as f64), state_yaw(&b.state[0]));
    let (po, yo) = (DVec3::new(b.state[1][0] as f64, 0.0, b.state[1][1] as f64), state_yaw(&b.state[1]));
    let turn = ya - yb;
    let root = pa + DQuat::from_rotation_y(turn) * (po - pb);
    Generated { features: [a.features[0][..f].to_vec(), b.features[1][..f].to_vec()], state: [a.state[0], state_at(root, yo + turn)] }
}

/// Person 2's joints as person 1 sees them, frame by frame: relative to person 1's root and
/// turned into its heading.
fn partner_joints_seen(pair: &Generated) -> Vec<[DVec3; crate::motion::skeleton::NUM_JOINTS]> {
    let track = features::root_track(&pair.features[0], &pair.state[0]);
    let partner = features::decode(&pair.features[1], &pair.state[1]);
    track.iter().zip(&partner).map(|((root, yaw), pose)| pose.map(|j| DQuat::from_rotation_y(-yaw) * (j - *root))).collect()
}

/// How far a mismatched partner is from the true one, as person 1 sees them: the mean distance
/// between their joints over the frames both pairs have (metres). `truth` and `mismatched`
/// share person 1.
pub fn partner_gap(truth: &Generated, mismatched: &Generated) -> f64 {
    let (a, b) = (partner_joints_seen(truth), partner_joints_seen(mismatched));
    let n = a.len().min(b.len());
    let total: f64 = a[..n].iter().zip(&b[..n]).map(|(p, q)| p.iter().zip(q).map(|(x, y)| (*x - *y).length()).sum::<f64>()).sum();
    total / (n * crate::motion::skeleton::NUM_JOINTS).max(1) as f64
}

/// The least distance between a mismatch and the real pairs it was made from. A mismatch keeps
/// one person's motion and replaces or shifts the other's, so it lies near two real pairs: the
/// one whose person 1 it keeps (the partner seen from person 1, [`partner_gap`]) and the one
/// whose person 2 it keeps (person 1 seen from the partner). Closer than this to either, it
/// could be real: a pointing actor shifted in time against a receiver who stands still is the
/// receiver's own pair as the actor sees it, though the receiver sees the arm rise at another
/// time; a same-class partner beside a person 1 who moved as that partner's own did is that
/// partner's pair. Calling those false taught the evaluator to doubt true pairs. A quarter of a
/// metre per joint is about what it resolves: the evaluator trained with 0.1 m judged true 72%
/// of real partners moved by 0.1 m and 43% of those moved by 0.2 m, and accepted 92.5% and
/// 91.5% of the default set's real test pairs (seeds 1 and 2) against 95.0% and 96.3% with
/// 0.25 m (README, "Evaluation").
pub const MIN_PARTNER_GAP: f64 = 0.25;

/// The mismatch `kind` made from example `i` (with random choices from `r`); None when that
/// kind does not apply (a pair too short to shift, a symmetric class for a placement swap, a
/// class with no other sample, a mismatch closer than [`MIN_PARTNER_GAP`] to a real pair).
pub fn mismatch(examples: &[Example], by_class: &[Vec<usize>], i: usize, kind: Mismatch, r: &mut SplitMix) -> Option<Generated> {
    let e = &examples[i];
    // Which person plays "person 2" is drawn, so both slots get mismatched.
    let pair = if r.unit() < 0.5 { swapped(&e.pair) } else { e.pair.clone() };
    // The mismatch, the real pair over the same frames of person 1, and (shifts and same-class
    // partners) the real pair over the same frames of person 2.
    let (made, truth, other_truth) = match kind {
        Mismatch::SameClassPartner => {
            let others = &by_class[e.class];
            if others.len() < 2 {
                return None;
            }
            let mut j = i;
            while j == i {
                j = others[r.below(others.len())];
            }
            let other = if r.unit() < 0.5 { swapped(&examples[j].pair) } else { examples[j].pair.clone() };
            let made = partner_from(&pair, &other);
            let f = made.features[0].len();
            (made, cut(&pair, 0, f), Some(cut(&other, 0, f)))
        }
        Mismatch::TimeShifted => {
            // 1 to 2.5 s: shorter shifts of a steady motion (walking side by side) look true.
            let s = 20 + r.below(31) as isize;
            let shift = if r.unit() < 0.5 { s } else { -s };
            let made = time_shifted(&pair, shift)?;
            let (f, s) = (made.features[0].len(), s as usize);
            let (first, second) = if shift >= 0 { (0, s) } else { (s, 0) };
            (made, cut(&pair, first, f), Some(cut(&pair, second, f)))
        }
        Mismatch::Replaced => {
            let (mut offset, mut turn) = ((0.0, 0.0), 0.0);
            let what = r.below(3);
            if what != 1 {
                let (dist, dir) = (0.5 + r.unit(), r.unit() * std::f64::consts::TAU);
                offset = (dist * dir.cos(), dist * dir.sin());
            }
            if what != 0 {
                let a = (60.0 + 120.0 * r.unit()).to_radians();
                turn = if r.unit() < 0.5 { a } else { -a };
            }
            // Moved half a metre or turned 60 degrees at least: never the truth.
            return Some(replaced(&pair, offset, turn));
        }
        // Two persons facing each other squarely swap into the same pair, turned about: the
        // gap below leaves those out.
        Mismatch::PlacementSwapped if !e.symmetric => (placement_swapped(&pair), pair, None),
        Mismatch::PlacementSwapped => return None,
    };
    let seen_from_partner = other_truth.map_or(f64::INFINITY, |o| partner_gap(&swapped(&o), &swapped(&made)));
    (partner_gap(&truth, &made).min(seen_from_partner) >= MIN_PARTNER_GAP).then_some(made)
}

/// A true pair as the consistency evaluator is shown it: slots in random order, and half the
/// time cut at a random common start (as shifted pairs are).
fn true_pair(e: &Example, r: &mut SplitMix) -> Generated {
    let pair = if r.unit() < 0.5 { swapped(&e.pair) } else { e.pair.clone() };
    let f = pair.features[0].len().min(pair.features[1].len());
    if r.unit() < 0.5 && f > MIN_FRAMES + 10 {
        let start = 10 + r.below((f - MIN_FRAMES - 10).min(31));
        return cut(&pair, start, f - start);
    }
    pair
}

/// Draws of a mismatch kind before falling back to a moved or turned partner.
const MISMATCH_DRAWS: usize = 16;

/// What one batch shows the evaluator and the classes it should answer.
pub struct Shown {
    pub pairs: Vec<Generated>,
    pub labels: Vec<u32>,
    /// For consistency: which mismatch each negative is (None for true pairs).
    pub mismatch: Vec<Option<Mismatch>>,
}

/// The examples an evaluator of `kind` learns from: the role evaluator only from asymmetric
/// pairs whose actor is known.
pub fn usable(kind: Kind, examples: &[Example]) -> Vec<usize> {
    (0..examples.len()).filter(|&i| kind != Kind::Role || (!examples[i].symmetric && examples[i].actor_slot.is_some())).collect()
}

/// The pairs and labels for examples `idx` (indices into `examples`), random choices from `r`.
/// Every evaluator sees the persons in random slot order: none of the data's classes depends
/// on it, and the role evaluator's label follows the actor.
pub fn show(kind: Kind, examples: &[Example], by_class: &[Vec<usize>], idx: &[usize], r: &mut SplitMix) -> Shown {
    let mut s = Shown { pairs: Vec::new(), labels: Vec::new(), mismatch: Vec::new() };
    for (j, &i) in idx.iter().enumerate() {
        let e = &examples[i];
        match kind {
            Kind::Recognition => {
                s.pairs.push(if r.unit() < 0.5 { swapped(&e.pair) } else { e.pair.clone() });
                s.labels.push(e.class as u32);
            }
            Kind::Role => {
                let actor = e.actor_slot.expect("role examples have an actor");
                let swap = r.unit() < 0.5;
                s.pairs.push(if swap { swapped(&e.pair) } else { e.pair.clone() });
                s.labels.push((actor ^ swap as u8) as u32);
            }
            Kind::Consistency if j % 2 == 0 => {
                s.pairs.push(true_pair(e, r));
                s.labels.push(1);
                s.mismatch.push(None);
            }
            Kind::Consistency => {
                // Draw kinds until one applies, each draw uniform over all kinds, so that every
                // kind that applies to this pair is as likely (placement swaps and shifts do not
                // apply to all). A moved or turned partner always applies.
                let (m, p) = (0..MISMATCH_DRAWS)
                    .find_map(|_| {
                        let m = Mismatch::ALL[r.below(Mismatch::ALL.len())];
                        mismatch(examples, by_class, i, m, r).map(|p| (m, p))
                    })
                    .unwrap_or_else(|| (Mismatch::Replaced, mismatch(examples, by_class, i, Mismatch::Replaced, r).expect("a moved or turned partner can always be made")));
                s.pairs.push(p);
                s.labels.push(0);
                s.mismatch.push(Some(m));
            }
        }
    }
    s
}

/// The examples of each class, by index.
pub fn by_class(examples: &[Example]) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); crate::motion::classes::NUM_CLASSES];
    for (i, e) in examples.iter().enumerate() {
        out[e.class].push(i);
    }
    out
}

/// Validation figures of an evaluator.
#[derive(Clone, Debug, Serialize)]
pub struct Validation {
    pub accuracy: f64,
    pub items: usize,
    /// Consistency: the share of true pairs called true, and of each mismatch called false.
    pub true_accepted: Option<f64>,
    pub rejected: Vec<(Mismatch, f64)>,
}

/// Accuracy on the validation examples, shown with fixed random choices (the same every time).
pub fn validate(ev: &Evaluator, norm: &Norm, examples: &[Example], seed: u64) -> Validation {
    let idx = usable(ev.kind, examples);
    let classes = by_class(examples);
    let mut r = SplitMix::derive(seed, 70, 0);
    // Consistency: every example once as a true pair and once mismatched.
    let idx: Vec<usize> = if ev.kind == Kind::Consistency { idx.iter().flat_map(|&i| [i, i]).collect() } else { idx };
    let shown = show(ev.kind, examples, &classes, &idx, &mut r);
    let refs: Vec<&Generated> = shown.pairs.iter().collect();
    let (logits, _) = ev.infer(&refs, norm, 32);
    let right: Vec<bool> = logits.iter().zip(&shown.labels).map(|(l, &y)| argmax(l) == y as usize).collect();
    let share = |f: &dyn Fn(usize) -> bool| -> Option<f64> {
        let hits: Vec<bool> = (0..right.len()).filter(|&k| f(k)).map(|k| right[k]).collect();
        (!hits.is_empty()).then(|| hits.iter().filter(|&&h| h).count() as f64 / hits.len() as f64)
    };
    let accuracy = share(&|_| true).unwrap_or(0.0);
    let (mut true_accepted, mut rejected) = (None, Vec::new());
    if ev.kind == Kind::Consistency {
        true_accepted = share(&|k| shown.mismatch[k].is_none());
        rejected = Mismatch::ALL.iter().filter_map(|&m| share(&|k| shown.mismatch[k] == Some(m)).map(|a| (m, a))).collect();
    }
    Validation { accuracy, items: right.len(), true_accepted, rejected }
}

/// Probability that each pair is a true pair, by a consistency evaluator.
pub fn true_probability(ev: &Evaluator, norm: &Norm, pairs: &[&Generated]) -> Vec<f64> {
    ev.infer(pairs, norm, 32).0.iter().map(|l| softmax(l)[1]).collect()
}

/// The evaluator and its optimizer, ready to step.
pub struct EvalTrainer {
    pub ev: Evaluator,
    pub adam: AdamW,
    pub seed: u64,
    pub step: u64,
    /// The average of the weights (`--ema`), updated after every step.
    pub ema: Option<Ema>,
}

impl EvalTrainer {
    /// A trainer of `ev`; with `ema` > 0 it keeps a weight average of that decay.
    pub fn new(ev: Evaluator, seed: u64, ema: f32) -> EvalTrainer {
        let adam = AdamW::new(ev.device(), &ev.params.tensors, AdamConfig { weight_decay: 0.01, max_grad_norm: 1.0, ..Default::default() });
        let ema = (ema > 0.0).then(|| Ema::new(ev.device(), &ev.params.tensors, ema));
        EvalTrainer { ev, adam, seed, step: 0, ema }
    }

    /// Runs `f` on the evaluator as it is saved: with the weight average in place of the
    /// weights when there is one.
    pub fn with_saved_weights<T>(&mut self, f: impl FnOnce(&Evaluator) -> T) -> T {
        let Some(ema) = self.ema.as_mut() else { return f(&self.ev) };
        std::mem::swap(&mut self.ev.params.tensors, &mut ema.avg);
        let out = f(&self.ev);
        std::mem::swap(&mut self.ev.params.tensors, &mut self.ema.as_mut().expect("the average is still here").avg);
        out
    }

    /// One step on a batch drawn from (seed, step); returns its mean cross-entropy.
    pub fn step(&mut self, examples: &[Example], usable: &[usize], classes: &[Vec<usize>], norm: &Norm, batch: usize, lr: f32) -> Result<f32> {
        let dev = self.ev.device().clone();
        let lengths: Vec<usize> = usable.iter().map(|&k| examples[k].pair.features.iter().map(Vec::len).min().unwrap_or(0)).collect();
        let idx: Vec<usize> = train::draw(self.seed, self.step, &lengths, batch, 0, 0.0).idx.iter().map(|&k| usable[k]).collect();
        let mut r = SplitMix::derive(self.seed, 71, self.step);
        let shown = show(self.ev.kind, examples, classes, &idx, &mut r);
        let refs: Vec<&Generated> = shown.pairs.iter().collect();
        let tape = Tape::new(&dev);
        let v = self.ev.params.bind(&tape);
        let (_, logits) = self.ev.forward(&tape, &v, &self.ev.batch(&refs, norm));
        let losses = tape.cross_entropy(&logits, &dev.ids(&shown.labels));
        let mean = tape.affine(&tape.sum_all(&losses), 1.0 / idx.len() as f32, 0.0);
        let value = train::apply_step(&dev, &mut self.adam, &tape, &mean, &v, lr, self.step)?;
        if let Some(ema) = &self.ema {
            ema.update(&dev, &self.ev.params.tensors, self.step);
        }
        self.step += 1;
        Ok(value)
    }
}

fn save(tr: &EvalTrainer, run: &Path, dataset: &str, norm: &Norm, args: &TrainEvaluatorArgs, val: Option<&Validation>) -> Result<PathBuf> {
    let mut meta = tr.ev.metadata(dataset, norm)?;
    meta.insert("step".into(), tr.step.to_string());
    if let Some(v) = val {
        meta.insert("val_accuracy".into(), v.accuracy.to_string());
    }
    let train_meta = Metadata::from([
        ("step".to_string(), tr.step.to_string()),
        ("seed".to_string(), tr.seed.to_string()),
        ("batch".to_string(), args.batch.to_string()),
        ("lr".to_string(), args.lr.to_string()),
        ("steps".to_string(), args.steps.to_string()),
    ]);
    train::save_with_average(run, tr.step, &tr.ev.params.named(), &tr.adam, tr.ema.as_ref(), &meta, train_meta)
}

fn restore(tr: &mut EvalTrainer, run: &Path, dataset: &str) -> Result<PathBuf> {
    let paths = checkpoint::resolve_checkpoint(run)?;
    let mf = checkpoint::read_safetensors(&paths.model)?;
    let name = paths.model.display().to_string();
    let (kind, cfg) = Evaluator::check_meta(&mf.metadata, &name).context("--resume")?;
    if kind != tr.ev.kind || cfg != tr.ev.cfg {
        bail!("--resume: {name} is a {} {} evaluator, but --kind {} --config {} was given", cfg.name, kind.name(), tr.ev.kind.name(), tr.ev.cfg.name);
    }
    if mf.metadata.get("dataset").map(String::as_str) != Some(dataset) {
        bail!("--resume: {name} was trained on another data set");
    }
    let dev = tr.ev.device().clone();
    let tf = checkpoint::read_safetensors(&paths.train)?;
    tr.step = train::load_with_average(&dev, &paths, &mf, tf, &tr.ev.params.named(), &mut tr.adam, tr.ema.as_ref())?.0;
    Ok(paths.dir)
}

pub fn run(args: TrainEvaluatorArgs) -> Result<()> {
    let started = Instant::now();
    let backend: Backend = args.backend.parse().map_err(|e| anyhow!("--backend: {e}"))?;
    let kind: Kind = args.kind.parse()?;
    let cfg = EvalConfig::named(&args.config)?;
    if args.batch < 2 || args.steps == 0 {
        bail!("--batch must be at least 2 and --steps at least 1");
    }
    if !(args.lr > 0.0 && args.lr.is_finite()) {
        bail!("--lr {} must be a positive number", args.lr);
    }
    if !(0.0..1.0).contains(&args.ema) {
        bail!("--ema {} must be at least 0 and below 1", args.ema);
    }
    let manifest = dataset::read_manifest(&args.data)?;
    let norm = normalize::read(&args.data)?;
    if norm.dataset_hash != manifest.hash {
        bail!("{}: norm.json belongs to another data set; run `engine-cli data normalize --data {}`", args.data.display(), args.data.display());
    }
    let has_ckpt = args.out.join(checkpoint::LATEST).is_file();
    if has_ckpt && !args.resume {
        bail!("{} already holds an evaluator; pass --resume to continue it or choose another --out", args.out.display());
    }
    if args.resume && !has_ckpt {
        bail!("--resume: {} has no checkpoint (no 'latest' file)", args.out.display());
    }
    let train_set = load_examples(&args.data, &manifest, "train")?;
    let val_set = load_examples(&args.data, &manifest, "val")?;
    let usable_train = usable(kind, &train_set);
    if usable_train.is_empty() {
        bail!("{}: no train samples a {} evaluator can learn from (the role evaluator needs asymmetric samples with a known actor)", args.data.display(), kind.name());
    }
    let classes = by_class(&train_set);
    let dev = Device::open(backend)?;
    let mut tr = EvalTrainer::new(Evaluator::new(&dev, kind, &cfg, args.seed), args.seed, args.ema);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    if args.resume {
        let dir = restore(&mut tr, &args.out, &manifest.hash)?;
        println!("resumed from {} at step {}", dir.display(), tr.step);
    }
    println!("training a {} evaluator ({}, {:.3} M parameters) on {} train pairs ({} val), batch {}, on {}", kind.name(), cfg.name, tr.ev.params.count() as f64 / 1e6, usable_train.len(), usable(kind, &val_set).len(), args.batch, dev.describe());
    let schedule = LrSchedule { base: args.lr, warmup: (args.steps / 20).max(1), cosine_total: Some(args.steps), min_lr: args.lr / 10.0 };

    let stop = train::stop_on_ctrl_c();
    let (mut log, log_path) = train::open_log(&args.out)?;
    let bar = indicatif::ProgressBar::new(args.steps);
    bar.set_style(indicatif::ProgressStyle::with_template("train-evaluator {bar:30} {pos}/{len} {msg}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    bar.set_position(tr.step);
    let (start, start_step) = (Instant::now(), tr.step);
    let mut avg: Option<f32> = None;
    let every = (args.steps / 5).max(100);
    use std::io::Write;
    while tr.step < args.steps {
        let loss = tr.step(&train_set, &usable_train, &classes, &norm, args.batch, schedule.at(tr.step))?;
        avg = Some(avg.map_or(loss, |a| 0.98 * a + 0.02 * loss));
        let rate = (tr.step - start_step) as f64 / start.elapsed().as_secs_f64();
        bar.set_position(tr.step);
        bar.set_message(format!("loss {:.4}  {rate:.2} steps/s", avg.unwrap()));
        if bar.is_hidden() && (tr.step.is_multiple_of((args.steps / 20).max(1)) || tr.step == args.steps) {
            println!("step {}/{}: loss {:.4}, {rate:.2} steps/s, ETA {:.0} s", tr.step, args.steps, avg.unwrap(), (args.steps - tr.step) as f64 / rate.max(1e-9));
        }
        writeln!(log, "{}", serde_json::json!({"step": tr.step, "loss": loss})).with_context(|| format!("cannot write {}", log_path.display()))?;
        let interrupted = stop.load(Ordering::SeqCst);
        if tr.step.is_multiple_of(every) || tr.step == args.steps || interrupted {
            let val = (tr.step == args.steps && !val_set.is_empty()).then(|| tr.with_saved_weights(|ev| validate(ev, &norm, &val_set, args.seed)));
            let dir = save(&tr, &args.out, &manifest.hash, &norm, &args, val.as_ref())?;
            if interrupted {
                bar.abandon();
                println!("interrupted: saved {} at step {}; continue with --resume", dir.display(), tr.step);
                return Ok(());
            }
            if let Some(v) = val {
                bar.finish();
                print_validation(kind, &v);
                writeln!(log, "{}", serde_json::json!({"step": tr.step, "validation": v}))?;
                println!("saved {} in {:.0} s, {}", dir.display(), started.elapsed().as_secs_f64(), engine::cpu_model_name());
            }
        }
    }
    if tr.step == start_step {
        println!("nothing to do: the evaluator is already at step {}", tr.step);
    }
    Ok(())
}

fn print_validation(kind: Kind, v: &Validation) {
    println!("{} evaluator: validation accuracy {:.1}% over {} items", kind.name(), 100.0 * v.accuracy, v.items);
    if let Some(t) = v.true_accepted {
        let parts: Vec<String> = v.rejected.iter().map(|(m, a)| format!("{m:?} {:.1}%", 100.0 * a)).collect();
        println!("  true pairs accepted {:.1}%; mismatches rejected: {}", 100.0 * t, parts.join(", "));
    }
}
