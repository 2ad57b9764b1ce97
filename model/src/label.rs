//! `engine-cli label`: role pseudo-labels by Permutation Invariant Training (DESIGN.md, "Role
//! pseudo-labels"; the paper's eq. 5). A twin denoiser is trained from scratch with learnable
//! condition vectors in place of the sentences: two per asymmetric class (w1, w2), one per
//! symmetric class. Each vector is one token of the text encoder's width, fed where the MiniLM
//! token features go. For an asymmetric pair the loss is the smaller of the two assignments of
//! (person 1, person 2) to (w1, w2), and only the better assignment is trained. A few annotated
//! pairs per class then say which of w1, w2 is the actor, and every training pair is labelled by
//! the assignment with the lower loss on fixed noise. Those annotated pairs also anchor the
//! training: half of each batch is drawn from them, and they train under their known assignment
//! (w1 on the actor), which steers the split toward the roles from the start (a departure from
//! eq. 5, measured in the README: 81.1% -> 95.1% agreement).
//!
//! Nothing here reads a sample's true actor slot except alignment, for the annotated pairs
//! (annotation rank below `--annotated`), and the report, which scores the labels.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::checkpoint::{self, Metadata};
use engine::optim::{AdamConfig, AdamW};
use engine::{Backend, Device, Tape, Tensor, Var};
use serde::Serialize;

use crate::denoiser::{Arch, Config, Denoiser, SplitMix, TEXT_IN};
use crate::diffusion::{self, Diffusion, LossWeights, STEPS};
use crate::motion::dataset::{self, Manifest};
use crate::motion::normalize;
use crate::train::{self, Item, RoleFile, RoleLabel, DEFAULT_WEIGHTS};

#[derive(Args, Clone, Debug)]
pub struct LabelArgs {
    /// Data set folder (manifest.json, norm.json, samples).
    #[arg(long)]
    pub data: PathBuf,
    /// Annotated pairs per class (those of annotation rank below K) that decide which condition
    /// vector is the actor.
    #[arg(long, default_value_t = 5)]
    pub annotated: usize,
    /// The roles.json to write; the labelling model goes to the run folder beside it
    /// (roles.json -> roles-run/).
    #[arg(long)]
    pub out: PathBuf,
    /// Model size.
    #[arg(long, default_value = "small", value_parser = crate::denoiser::Config::NAMES)]
    pub config: String,
    /// Training steps (the default fits the default set's labelling in 30 minutes on 2 cores).
    #[arg(long, default_value_t = 2000)]
    pub steps: u64,
    /// Interactions per step (each runs under both assignments).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-4)]
    pub lr: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Share of each training batch drawn from the annotated pairs, which train under their
    /// known assignment (w1 on the actor) and so steer which way w1 and w2 split from the start.
    #[arg(long, default_value_t = 0.5)]
    pub anchor_share: f32,
    /// Draws of (t, noise) per pair when labelling, with t spread evenly over --t-range.
    #[arg(long, default_value_t = 6)]
    pub noise_draws: usize,
    /// The diffusion steps labelling draws t from, LO,HI (of 0..1000): the middle of the
    /// schedule tells the roles apart best (README, "Role labels").
    #[arg(long, default_value = "200,650")]
    pub t_range: String,
    /// Where the model runs (on machines without a GPU the cpu backend is the faster one).
    #[arg(long, default_value = "cpu", value_parser = engine::Backend::NAMES)]
    pub backend: String,
    /// Continue the labelling model in the run folder from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
}

/// The loss weights of labelling: the motion and its frame-to-frame change, not the initial
/// state. The state holds each person's position and heading in the data's arbitrary world
/// frame, and a condition vector that learns "the person facing this way" splits every pair
/// consistently without saying who acts: with the state in the loss, labels agreed with the
/// true roles in 58% of pairs (README, "Role labels").
pub const LABEL_WEIGHTS: LossWeights = LossWeights { state: 0.0, velocity: DEFAULT_WEIGHTS.velocity, path: 0.0, root: DEFAULT_WEIGHTS.root };

/// The condition vectors are stored divided by this and multiplied back when used, so that
/// Adam (whose step is the same for any gradient scale) moves them this many times faster than
/// the network's weights.
pub const CONDITION_SCALE: f32 = 10.0;

/// The labelling model: a twin denoiser and its condition vectors.
pub struct Labeller {
    pub model: Denoiser,
    /// [vectors, 1, 384]: per asymmetric class w1 then w2, per symmetric class one vector.
    pub conditions: Tensor,
    /// Per class, its (slot-1 vector, slot-2 vector) under assignment A (w1 on person 1).
    pub vectors: Vec<(usize, usize)>,
    pub symmetric: Vec<bool>,
    pub adam: AdamW,
    pub diff: Diffusion,
    pub seed: u64,
    pub step: u64,
}

/// The condition-vector index of each class: (w1, w2) for an asymmetric class, (w, w) for a
/// symmetric one.
pub fn condition_vectors(symmetric: &[bool]) -> Vec<(usize, usize)> {
    let mut next = 0;
    symmetric
        .iter()
        .map(|&sym| {
            let v = if sym { (next, next) } else { (next, next + 1) };
            next += if sym { 1 } else { 2 };
            v
        })
        .collect()
}

impl Labeller {
    pub fn new(dev: &Device, cfg: &Config, symmetric: Vec<bool>, seed: u64) -> Labeller {
        let model = Denoiser::new(dev, cfg, Arch::Twin, seed);
        let vectors = condition_vectors(&symmetric);
        let count = vectors.iter().map(|v| v.1 + 1).max().unwrap_or(0);
        // Every vector its own draw: equal w1 and w2 would never separate, the twin being
        // exactly swap-equivariant.
        let mut r = SplitMix::derive(seed, 40, 0);
        let values: Vec<f32> = (0..count * TEXT_IN).map(|_| (r.normal() / CONDITION_SCALE as f64) as f32).collect();
        let conditions = dev.tensor(&[count, 1, TEXT_IN], &values);
        let mut params = model.params.tensors.clone();
        params.push(conditions.clone());
        let adam = AdamW::new(dev, &params, AdamConfig { max_grad_norm: 0.5, ..Default::default() });
        Labeller { diff: Diffusion::new(dev), model, conditions, vectors, symmetric, adam, seed, step: 0 }
    }

    /// The trained tensors by checkpoint name: the denoiser's, then the condition vectors.
    fn named(&self) -> Vec<(String, Tensor)> {
        let mut named = self.model.params.named();
        named.push(("conditions".to_string(), self.conditions.clone()));
        named
    }

    /// The condition ids of the texts of `classes` under each assignment, in text order
    /// (person 1 of every interaction, then person 2): assignment A for all, then B for all.
    fn text_ids(&self, classes: &[usize]) -> Vec<u32> {
        let a = classes.iter().map(|&c| self.vectors[c]);
        let b = classes.iter().map(|&c| (self.vectors[c].1, self.vectors[c].0));
        let both: Vec<(usize, usize)> = a.chain(b).collect();
        both.iter().map(|v| v.0 as u32).chain(both.iter().map(|v| v.1 as u32)).collect()
    }

    /// Per interaction of `idx`, the losses under assignment A (w1 on person 1) and B (swapped),
    /// both with the same t and noise: ([B], [B]) on `tape`, and the bound parameters.
    pub fn assignment_losses(&self, tape: &Tape, items: &[Item], classes: &[usize], idx: &[usize], t: &[u32], stream: u32) -> (Var, Var, Vec<Var>, Var) {
        let dev = tape.device();
        let b = idx.len();
        let twice: Vec<usize> = idx.iter().chain(idx).copied().collect();
        let clean = train::clean_batch(dev, items, &twice);
        // One noise draw for B interactions, repeated for the second assignment.
        let f = clean.motion.shape()[1];
        let (nm, ns) = diffusion::training_noise(dev, &[2 * b, f, crate::denoiser::MOTION_DIM], self.seed, stream);
        let halves = |x: &Tensor| {
            let (p1, p2) = (dev.slice(x, 0, 0, b), dev.slice(x, 0, b, b));
            dev.concat(&[&p1, &p1, &p2, &p2], 0)
        };
        let noise = (halves(&nm), halves(&ns));
        let v = self.model.params.bind(tape);
        let conditions = tape.param(&self.conditions);
        let ids = dev.ids(&self.text_ids(&idx.iter().map(|&i| classes[i]).collect::<Vec<_>>()));
        let rows = tape.gather_rows(&tape.reshape(&conditions, &[self.conditions.shape()[0], TEXT_IN]), &ids);
        let tokens = tape.reshape(&tape.affine(&rows, CONDITION_SCALE, 0.0), &[4 * b, 1, TEXT_IN]);
        let prep = self.model.prepare(tape, &v);
        let ctx = self.model.encode_tokens(tape, &v, &tokens, &vec![1; 4 * b]);
        let masks = self.model.masks(dev, &clean.lengths, f);
        let t2: Vec<u32> = t.iter().chain(t).copied().collect();
        let all = diffusion::interaction_losses(&self.model, &self.diff, tape, &v, &prep, &clean, &t2, &noise, &masks, &ctx, LABEL_WEIGHTS);
        // The weights normalise by the 2B interactions of the doubled batch: scale back to B.
        let all = tape.affine(&all, 2.0, 0.0);
        (tape.slice(&all, 0, 0, b), tape.slice(&all, 0, b, b), v, conditions)
    }

    /// The PIT loss of one batch: the mean over its interactions of the better assignment's loss.
    pub fn pit_loss(&self, tape: &Tape, items: &[Item], classes: &[usize], idx: &[usize], t: &[u32], stream: u32) -> (Var, Vec<Var>) {
        self.anchored_pit_loss(tape, items, classes, idx, t, stream, &vec![None; idx.len()])
    }

    /// [`Labeller::pit_loss`] where the interactions with a known actor slot (`actor`, per
    /// entry of `idx`: the annotated pairs) take the assignment that gives w1 to their actor
    /// instead of the better one: 0/1 masks over the two losses, no read-back.
    #[allow(clippy::too_many_arguments)]
    pub fn anchored_pit_loss(&self, tape: &Tape, items: &[Item], classes: &[usize], idx: &[usize], t: &[u32], stream: u32, actor: &[Option<u8>]) -> (Var, Vec<Var>) {
        let (la, lb, mut v, conditions) = self.assignment_losses(tape, items, classes, idx, t, stream);
        v.push(conditions);
        let best = tape.min(&la, &lb);
        if actor.iter().all(Option::is_none) {
            return (tape.sum_all(&best), v);
        }
        let dev = tape.device();
        let mask = |want: Option<u8>| tape.constant(&dev.tensor(&[idx.len()], &actor.iter().map(|&a| (a == want) as u8 as f32).collect::<Vec<_>>()));
        // Assignment A puts w1 on person 1: the one for a pair whose actor is person 1.
        let loss = tape.add(&tape.add(&tape.mul(&best, &mask(None)), &tape.mul(&la, &mask(Some(0)))), &tape.mul(&lb, &mask(Some(1))));
        (tape.sum_all(&loss), v)
    }

    /// One training step on `items`; returns the loss before the update. `known` holds the
    /// actor slot of the annotated items (None for the others): a share `anchor_share` of each
    /// batch is drawn from them, and they train under their known assignment.
    pub fn step(&mut self, items: &[Item], classes: &[usize], known: &[Option<u8>], batch: usize, anchor_share: f32, lr: f32) -> Result<f32> {
        let dev = self.model.device().clone();
        let lengths: Vec<usize> = items.iter().map(|it| it.frames).collect();
        let mut d = train::draw(self.seed, self.step, &lengths, batch, 2, 0.0);
        // Anchors within the batch's lengths where there are any, so that they keep its padding small.
        let (lo, hi) = d.idx.iter().fold((usize::MAX, 0), |(lo, hi), &i| (lo.min(lengths[i]), hi.max(lengths[i])));
        let mut anchors: Vec<usize> = (0..items.len()).filter(|&i| known[i].is_some() && (lo..=hi).contains(&lengths[i])).collect();
        if anchors.is_empty() {
            anchors = (0..items.len()).filter(|&i| known[i].is_some()).collect();
        }
        if !anchors.is_empty() {
            let mut r = SplitMix::derive(self.seed, 41, self.step);
            let n = ((anchor_share * batch as f32).round() as usize).min(batch);
            for slot in d.idx.iter_mut().take(n) {
                *slot = anchors[r.below(anchors.len())];
            }
        }
        let actor: Vec<Option<u8>> = d.idx.iter().map(|&i| known[i]).collect();
        let tape = Tape::new(&dev);
        let (loss, v) = self.anchored_pit_loss(&tape, items, classes, &d.idx, &d.t, self.step as u32, &actor);
        let value = train::apply_step(&dev, &mut self.adam, &tape, &loss, &v, lr, self.step)?;
        self.step += 1;
        Ok(value)
    }

    /// Per item of `which`, the losses of assignments A and B averaged over `draws` draws of
    /// (t, noise) fixed by the seed and the item, t spread evenly over `t_range`; also each
    /// draw's own (A, B) for the report.
    pub fn assess(&self, items: &[Item], classes: &[usize], which: &[usize], draws: usize, t_range: (u32, u32), batch: usize) -> Vec<Assessment> {
        let dev = self.model.device().clone();
        let t_of = |m: usize| if draws <= 1 { (t_range.0 + t_range.1) / 2 } else { t_range.0 + ((t_range.1 - t_range.0) as usize * m / (draws - 1)) as u32 };
        let mut out: Vec<Assessment> = which.iter().map(|_| Assessment { per_draw: Vec::with_capacity(draws), ..Default::default() }).collect();
        for m in 0..draws {
            for start in (0..which.len()).step_by(batch.max(1)) {
                let chunk: Vec<usize> = which[start..(start + batch).min(which.len())].to_vec();
                let t = vec![t_of(m); chunk.len()];
                let tape = Tape::no_grad(&dev);
                // The noise stream is fixed by the draw and the first item: independent of --batch
                // only through the item order, which is the data set's.
                let stream = u32::MAX - (m * which.len() + start) as u32;
                let (la, lb, _, _) = self.assignment_losses(&tape, items, classes, &chunk, &t, stream);
                let (la, lb) = (la.value().to_vec(), lb.value().to_vec());
                for (k, _) in chunk.iter().enumerate() {
                    let o = &mut out[start + k];
                    o.per_draw.push((t_of(m), la[k], lb[k]));
                    o.a += la[k] as f64 / draws as f64;
                    o.b += lb[k] as f64 / draws as f64;
                }
            }
        }
        out
    }
}

/// How one pair fits the two assignments.
#[derive(Clone, Debug, Default)]
pub struct Assessment {
    /// Mean loss with w1 on person 1 (A) and with w1 on person 2 (B).
    pub a: f64,
    pub b: f64,
    /// (t, loss A, loss B) of each draw.
    pub per_draw: Vec<(u32, f32, f32)>,
}

impl Assessment {
    /// The slot that gets w1 under the better assignment.
    pub fn slot_of_w1(&self) -> u8 {
        (self.b < self.a) as u8
    }

    /// The loss margin relative to the mean of the two: 0 when they cannot be told apart.
    pub fn confidence(&self) -> f64 {
        (self.a - self.b).abs() / (0.5 * (self.a + self.b)).max(1e-12)
    }
}

/// Per asymmetric class, whether w1 is the actor: the majority of the annotated pairs'
/// votes (a pair votes "yes" when the slot w1 takes is its true actor slot); ties say yes.
pub fn align(manifest: &Manifest, train_ids: &[usize], assessed: &BTreeMap<usize, Assessment>, annotated: usize) -> Result<BTreeMap<usize, bool>> {
    let mut votes: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
    for &i in train_ids {
        let e = &manifest.samples[i];
        if e.symmetric || e.annotation_rank >= annotated {
            continue;
        }
        let Some(actor) = e.actor_slot else {
            bail!("sample {} (class {}) is annotated (rank {}) but has no actor_slot in the manifest", e.id, e.class_name, e.annotation_rank);
        };
        let a = &assessed[&i];
        let v = votes.entry(e.class_id).or_default();
        if a.slot_of_w1() == actor {
            v.0 += 1;
        } else {
            v.1 += 1;
        }
    }
    Ok(votes.into_iter().map(|(c, (yes, no))| (c, yes >= no)).collect())
}

#[derive(Debug, Serialize)]
pub struct ClassReport {
    pub class: String,
    pub pairs: usize,
    /// Share of pairs whose label is the true actor slot (None without true slots).
    pub agreement: Option<f64>,
    pub low_margin: usize,
}

/// Margins below this (relative loss difference) are reported as low.
pub const LOW_MARGIN: f64 = 0.005;

fn parse_range(s: &str) -> Result<(u32, u32)> {
    let (lo, hi) = s.split_once(',').ok_or_else(|| anyhow!("--t-range '{s}': give LO,HI, e.g. 100,700"))?;
    let (lo, hi): (u32, u32) = (lo.trim().parse().with_context(|| format!("--t-range '{s}'"))?, hi.trim().parse().with_context(|| format!("--t-range '{s}'"))?);
    if lo > hi || hi as usize >= STEPS {
        bail!("--t-range {lo},{hi}: need LO <= HI < {STEPS}");
    }
    Ok((lo, hi))
}

/// The run folder of the labelling model for `out` (roles.json -> roles-run).
pub fn run_folder(out: &Path) -> PathBuf {
    let stem = out.file_stem().map_or("roles".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}-run"))
}

fn save(lab: &Labeller, run: &Path, norm: &normalize::Norm, args: &LabelArgs) -> Result<PathBuf> {
    let mut meta = train::model_metadata(&lab.model, norm, 0.0, lab.step)?;
    meta.insert("purpose".into(), "role labelling (PIT); not a generator".into());
    meta.insert("vectors".into(), serde_json::to_string(&lab.vectors)?);
    let train_meta = Metadata::from([
        ("step".to_string(), lab.step.to_string()),
        ("seed".to_string(), lab.seed.to_string()),
        ("batch".to_string(), args.batch.to_string()),
        ("lr".to_string(), args.lr.to_string()),
    ]);
    train::save_with_moments(run, lab.step, &lab.named(), &lab.adam, &meta, &train_meta, &[])
}

fn restore(lab: &mut Labeller, run: &Path) -> Result<PathBuf> {
    let paths = checkpoint::resolve_checkpoint(run)?;
    let dev = lab.model.device().clone();
    let mf = checkpoint::read_safetensors(&paths.model)?;
    train::check_format(&mf.metadata, &paths.model.display().to_string()).context("--resume")?;
    let (cfg, _) = Denoiser::check_meta(&mf.metadata).with_context(|| paths.model.display().to_string())?;
    if cfg != lab.model.cfg {
        bail!("--resume: {} is a {} labelling model, but --config {} was given", paths.model.display(), cfg.name, lab.model.cfg.name);
    }
    let named = lab.named();
    lab.step = train::load_with_moments(&dev, &paths, &mf, checkpoint::read_safetensors(&paths.train)?, &named, &mut lab.adam, &[])?.0;
    Ok(paths.dir)
}

/// The labels and the report of a finished (or loaded) labelling model.
pub struct Outcome {
    pub roles: RoleFile,
    pub classes: Vec<ClassReport>,
    /// Agreement by the t of single draws, for the pairs with true slots: (t, agreement).
    pub by_t: Vec<(u32, f64)>,
}

pub fn run(args: LabelArgs) -> Result<()> {
    let started = Instant::now();
    let out = label(&args)?;
    let text = serde_json::to_string_pretty(&out.roles)?;
    let tmp = args.out.with_extension("json.partial");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &args.out).with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("{:<28} {:>6} {:>10} {:>11}", "class", "pairs", "agreement", "low margin");
    let (mut n, mut agree, mut low, mut scored) = (0usize, 0.0, 0usize, 0usize);
    for c in &out.classes {
        let a = c.agreement.map_or("-".to_string(), |a| format!("{:.1}%", 100.0 * a));
        println!("{:<28} {:>6} {:>10} {:>11}", c.class, c.pairs, a, c.low_margin);
        n += c.pairs;
        low += c.low_margin;
        if let Some(a) = c.agreement {
            agree += a * c.pairs as f64;
            scored += c.pairs;
        }
    }
    let overall = if scored > 0 { format!("{:.1}%", 100.0 * agree / scored as f64) } else { "-".into() };
    println!("{:<28} {:>6} {:>10} {:>11}", "all", n, overall, low);
    if !out.by_t.is_empty() {
        let list: Vec<String> = out.by_t.iter().map(|(t, a)| format!("t={t}: {:.1}%", 100.0 * a)).collect();
        println!("agreement of single draws by t: {}", list.join(", "));
    }
    // The CPU's name (as lscpu gives it) with the time: the budget is per machine.
    println!("wrote {} ({} pairs) in {:.0} s, {}", args.out.display(), out.roles.samples.len(), started.elapsed().as_secs_f64(), engine::cpu_model_name());
    Ok(())
}

/// Trains (or resumes) the labelling model and labels every asymmetric training pair.
pub fn label(args: &LabelArgs) -> Result<Outcome> {
    let backend: Backend = args.backend.parse().map_err(|e| anyhow!("--backend: {e}"))?;
    let cfg = Config::named(&args.config)?;
    let t_range = parse_range(&args.t_range)?;
    if args.batch == 0 || args.noise_draws == 0 || args.annotated == 0 {
        bail!("--batch, --noise-draws and --annotated must be at least 1");
    }
    if !(0.0..=1.0).contains(&args.anchor_share) {
        bail!("--anchor-share {} must be between 0 and 1", args.anchor_share);
    }
    let manifest = dataset::read_manifest(&args.data)?;
    let norm = normalize::read(&args.data)?;
    if norm.dataset_hash != manifest.hash {
        bail!("{}: norm.json belongs to another data set; run `engine-cli data normalize --data {}`", args.data.display(), args.data.display());
    }
    // The items in train-split order, each with its class; their texts are never used.
    let train_ids: Vec<usize> = (0..manifest.samples.len()).filter(|&i| manifest.samples[i].split == "train").collect();
    if train_ids.is_empty() {
        bail!("{}: the data set has no train samples", args.data.display());
    }
    let no_texts = manifest.samples.iter().map(|e| (e.id.clone(), [e.sentence_actor.clone(), e.sentence_actor.clone()])).collect();
    let items = train::load_split(&args.data, &manifest, &norm, "train", Arch::Twin, cfg.max_frames, &no_texts, &mut Default::default(), usize::MAX)?;
    let classes: Vec<usize> = train_ids.iter().map(|&i| manifest.samples[i].class_id).collect();
    // The annotated pairs' actor slots, the only ones training reads.
    let known: Vec<Option<u8>> = train_ids
        .iter()
        .map(|&i| {
            let e = &manifest.samples[i];
            if e.symmetric || e.annotation_rank >= args.annotated { None } else { e.actor_slot }
        })
        .collect();
    let symmetric: Vec<bool> = manifest.classes.iter().map(|c| c.symmetric).collect();

    let dev = Device::open(backend)?;
    let mut lab = Labeller::new(&dev, &cfg, symmetric, args.seed);
    let frames = items.iter().map(|i| i.frames).max().unwrap_or(1);
    // Training runs 2·batch interactions (both assignments), labelling chunks of 2·batch pairs: 4·batch.
    lab.model.check_batch(&dev, 4 * args.batch, frames, 1, "--batch")?;
    let run = run_folder(&args.out);
    let has_ckpt = run.join(checkpoint::LATEST).is_file();
    if has_ckpt && !args.resume {
        bail!("{} already holds a labelling run; pass --resume to continue it or choose another --out", run.display());
    }
    if args.resume && !has_ckpt {
        bail!("--resume: {} has no checkpoint", run.display());
    }
    std::fs::create_dir_all(&run).with_context(|| format!("cannot create {}", run.display()))?;
    if args.resume {
        let dir = restore(&mut lab, &run)?;
        println!("resumed from {} at step {}", dir.display(), lab.step);
    }
    let stop = train::stop_on_ctrl_c();
    println!("labelling model: twin {} with {} condition vectors, {} train pairs, batch {} (x2 assignments), on {}", cfg.name, lab.conditions.shape()[0], items.len(), args.batch, dev.describe());
    let bar = indicatif::ProgressBar::new(args.steps);
    bar.set_style(indicatif::ProgressStyle::with_template("label {bar:30} {pos}/{len} {msg}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    bar.set_position(lab.step);
    let (start, start_step) = (Instant::now(), lab.step);
    let mut avg: Option<f32> = None;
    let ckpt_every = (args.steps / 10).max(100);
    while lab.step < args.steps {
        let loss = lab.step(&items, &classes, &known, args.batch, args.anchor_share, args.lr)?;
        avg = Some(avg.map_or(loss, |a| 0.98 * a + 0.02 * loss));
        let rate = (lab.step - start_step) as f64 / start.elapsed().as_secs_f64();
        bar.set_position(lab.step);
        bar.set_message(format!("loss {:.4}  {rate:.2} steps/s", avg.unwrap()));
        if bar.is_hidden() && (lab.step.is_multiple_of((args.steps / 20).max(1)) || lab.step == args.steps) {
            println!("step {}/{}: loss {:.4}, {rate:.2} steps/s, ETA {:.0} s", lab.step, args.steps, avg.unwrap(), (args.steps - lab.step) as f64 / rate.max(1e-9));
        }
        let interrupted = stop.load(Ordering::SeqCst);
        if lab.step.is_multiple_of(ckpt_every) || lab.step == args.steps || interrupted {
            let dir = save(&lab, &run, &norm, args)?;
            if interrupted {
                bar.abandon();
                bail!("interrupted: saved {} at step {}; continue with --resume (no labels written)", dir.display(), lab.step);
            }
        }
    }
    bar.finish();

    // Label every asymmetric training pair from its mean losses over the fixed draws.
    let asym: Vec<usize> = (0..items.len()).filter(|&k| !lab.symmetric[classes[k]]).collect();
    println!("labelling {} pairs with {} draws each (t {}..={})", asym.len(), args.noise_draws, t_range.0, t_range.1);
    let assessed_list = lab.assess(&items, &classes, &asym, args.noise_draws, t_range, 2 * args.batch);
    let assessed: BTreeMap<usize, Assessment> = asym.iter().map(|&k| train_ids[k]).zip(assessed_list).collect();
    let w1_is_actor = align(&manifest, &train_ids, &assessed, args.annotated)?;
    let actor_of = |i: usize, slot_of_w1: u8| -> u8 {
        let c = manifest.samples[i].class_id;
        if *w1_is_actor.get(&c).unwrap_or(&true) { slot_of_w1 } else { 1 - slot_of_w1 }
    };
    let mut samples = BTreeMap::new();
    for (&i, a) in &assessed {
        samples.insert(manifest.samples[i].id.clone(), RoleLabel { actor_slot: actor_of(i, a.slot_of_w1()), confidence: a.confidence() as f32 });
    }

    // The report: agreement with the true slots where the data set has them.
    let mut classes_out = Vec::new();
    for (c, info) in manifest.classes.iter().enumerate().filter(|(c, _)| !lab.symmetric[*c]) {
        let of_class: Vec<(&usize, &Assessment)> = assessed.iter().filter(|(i, _)| manifest.samples[**i].class_id == c).collect();
        let truth: Vec<Option<u8>> = of_class.iter().map(|(i, _)| manifest.samples[**i].actor_slot).collect();
        let agreement = truth.iter().all(Option::is_some).then(|| {
            of_class.iter().zip(&truth).filter(|((i, a), t)| Some(actor_of(**i, a.slot_of_w1())) == **t).count() as f64 / of_class.len().max(1) as f64
        });
        classes_out.push(ClassReport { class: info.name.clone(), pairs: of_class.len(), agreement, low_margin: of_class.iter().filter(|(_, a)| a.confidence() < LOW_MARGIN).count() });
    }
    let mut by_t = Vec::new();
    if assessed.keys().all(|&i| manifest.samples[i].actor_slot.is_some()) {
        for m in 0..args.noise_draws {
            let mut right = 0usize;
            for (&i, a) in &assessed {
                let (_, la, lb) = a.per_draw[m];
                right += (actor_of(i, (lb < la) as u8) == manifest.samples[i].actor_slot.unwrap()) as usize;
            }
            let t = assessed.values().next().map_or(0, |a| a.per_draw[m].0);
            by_t.push((t, right as f64 / assessed.len().max(1) as f64));
        }
    }
    Ok(Outcome { roles: RoleFile { dataset: manifest.hash.clone(), samples }, classes: classes_out, by_t })
}
