//! `engine-cli train`: DDPM training of the denoiser on an interaction data set.
//!
//! Everything random in a step (which samples, t, the noise, the condition drop) is a function
//! of (seed, step), so `--resume` continues exactly: the checkpoint holds the parameters, the
//! AdamW moments and the step.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::checkpoint::{self, Metadata};
use engine::optim::{AdamConfig, AdamW, Ema};
use engine::{Backend, Device, Tape, Tensor};
use serde::{Deserialize, Serialize};

use crate::denoiser::{Arch, Config, Denoiser, SplitMix, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use crate::diffusion::{self, Clean, Diffusion, LossWeights, STEPS};
use crate::motion::dataset::{self, Manifest, SampleArrays, SampleEntry, SoloArrays};
use crate::motion::features::pair_frame;
use crate::motion::normalize::{self, Norm};
use crate::text::{self, SentenceFeatures, TextEncoder};

/// The checkpoint format; 3 since the config names the prediction target (x_0 or the noise) and
/// the state stores the heading as (cos, sin).
pub const FORMAT: &str = "duet-denoiser/3";

/// Checks that a checkpoint's metadata has this build's format (`name` for the message).
pub fn check_format(meta: &Metadata, name: &str) -> Result<()> {
    match meta.get("format").map(String::as_str) {
        Some(FORMAT) => Ok(()),
        Some(old @ ("duet-denoiser/1" | "duet-denoiser/2")) => bail!("{name}: written by an older duet (format {old}; {FORMAT} predicts x_0 in the narrow configs and reads the heading as (cos, sin)): its weights do not fit this build; make the data set again and train it again"),
        _ => bail!("{name}: not a duet denoiser checkpoint (metadata format is not {FORMAT})"),
    }
}

/// The raw weights' names in train.safetensors of a run with `--ema` (its model.safetensors holds the average).
const RAW_PREFIX: &str = "raw.";

/// The defaults of `--state-weight` and `--velocity-weight` (README: "Departures from the
/// paper"), and a trainer's weights until `train` sets them from its flags: the path term needs
/// the data's statistics ([`loss_weights`]), so it is off here and `--path-weight` has its own
/// default.
pub const DEFAULT_WEIGHTS: LossWeights = LossWeights { state: 1.0, velocity: 10.0, path: 0.0, root: diffusion::ROOT_AS_IS };
/// `--path-weight`'s default: from scratch at the demo's settings, with the weight average, it
/// placed 23 of 26 classes within 0.2 m at 1500 steps against 17 without (README: "Motion
/// quality").
pub const DEFAULT_PATH_WEIGHT: f32 = 10.0;
/// `--ema`'s default: the weight average held the placement that single checkpoints swing
/// around (README: "Motion quality").
pub const DEFAULT_EMA: f32 = 0.999;

/// The loss weights of a run's flags, the path term in metres by the statistics of its data.
pub fn loss_weights(args: &TrainArgs, norm: &Norm) -> LossWeights {
    let root = std::array::from_fn(|c| (norm.feature_mean[c], norm.feature_std[c]));
    LossWeights { state: args.state_weight, velocity: args.velocity_weight, path: args.path_weight, root }
}

#[derive(Args, Clone, Debug)]
pub struct TrainArgs {
    /// Data set folder (manifest.json, norm.json, samples).
    #[arg(long)]
    pub data: PathBuf,
    /// The denoiser: the twin, the twin without motion cross-attention, or one transformer over both persons.
    #[arg(long, default_value = "twin", value_parser = crate::denoiser::Arch::NAMES)]
    pub arch: String,
    /// Model size.
    #[arg(long, default_value = "small", value_parser = crate::denoiser::Config::NAMES)]
    pub config: String,
    /// Run folder for checkpoints (runs/NAME).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 10000)]
    pub steps: u64,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-4)]
    pub lr: f32,
    /// Which sentence each person gets: `oracle` (the data set's true actor slots) or a
    /// roles.json file of role pseudo-labels.
    #[arg(long, default_value = "oracle")]
    pub labels: String,
    /// Probability of replacing both texts of an interaction by the all-masked text
    /// (classifier-free guidance).
    #[arg(long, default_value_t = 0.0)]
    pub cond_drop: f32,
    /// Weight of the initial-state (placement) loss beside the motion loss: each person's state
    /// MSE times this, added to its motion MSE.
    #[arg(long, default_value_t = DEFAULT_WEIGHTS.state)]
    pub state_weight: f32,
    /// Weight of the loss on the frame-to-frame change of the predicted motion (x0 configs).
    #[arg(long, default_value_t = DEFAULT_WEIGHTS.velocity)]
    pub velocity_weight: f32,
    /// Weight of the MSE of the root's path in metres (x_0 targets only): where each person's
    /// root is at each frame, integrated from its yaw rate and ground velocity, which decides
    /// how far each walks (e.g. 100 when continuing a trained model; 0: none).
    #[arg(long, default_value_t = DEFAULT_PATH_WEIGHT)]
    pub path_weight: f32,
    /// Continue the run in --out from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Where the model runs (on machines without a GPU the cpu backend is the faster one).
    #[arg(long, default_value = "cpu", value_parser = engine::Backend::NAMES)]
    pub backend: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Validation loss every K steps (0: never).
    #[arg(long, default_value_t = 500)]
    pub val_every: u64,
    /// Checkpoint every K steps (and always at the end).
    #[arg(long, default_value_t = 1000)]
    pub ckpt_every: u64,
    /// Folder of the MiniLM text encoder.
    #[arg(long)]
    pub text_model: Option<PathBuf>,
    /// Start from another checkpoint's weights (a `solo` or `twin-no-cross` model for the twin):
    /// every tensor is copied by name; the motion cross-attention, whose output starts at zero,
    /// keeps its fresh initialisation. Another config, prediction target or normalisation is refused.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Learning rate of the tensors --init copied, as a multiple of --lr (the new motion
    /// cross-attention keeps --lr): below 1 the pretrained weights stay nearer where they start
    /// while the new module learns.
    #[arg(long, default_value_t = 1.0)]
    pub init_lr_scale: f32,
    /// Normalise with this interaction set's statistics (its norm.json) instead of --data's: a
    /// `solo` run on a single-person set takes them from the interaction set the twin will train
    /// on, so that its weights carry over in the same units.
    #[arg(long)]
    pub norm: Option<PathBuf>,
    /// Keep an exponential moving average of the weights with this decay per step (0: none),
    /// warmed up as (1 + step) / (10 + step) while that is smaller. Checkpoints hold the average
    /// in model.safetensors, which `sample`, `eval`, `quality` and `--init` read, and the raw
    /// weights beside the optimizer state for --resume.
    #[arg(long, default_value_t = DEFAULT_EMA)]
    pub ema: f32,
    /// Leave out the twins' person embedding. By default the twins (`twin`, `twin-no-cross`) get
    /// a learned embedding of their person index, which starts at zero (so an --init model
    /// without one starts unchanged); the paper's twins share every weight and have none.
    #[arg(long = "no-person-embedding", action = clap::ArgAction::SetFalse)]
    pub person_embedding: bool,
}

impl TrainArgs {
    /// The flags' defaults for a run on `data` into `out` (as `engine-cli train --data --out`).
    pub fn with_defaults(data: &Path, out: &Path) -> TrainArgs {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: TrainArgs,
        }
        <Cli as clap::Parser>::parse_from([std::ffi::OsStr::new("train"), "--data".as_ref(), data.as_os_str(), "--out".as_ref(), out.as_os_str()]).args
    }
}

/// `roles.json`: which slot is the actor, per sample, for the data set with this hash.
#[derive(Serialize, Deserialize, Debug)]
pub struct RoleFile {
    pub dataset: String,
    pub samples: BTreeMap<String, RoleLabel>,
}

#[derive(Serialize, Deserialize, Debug, Clone, Copy)]
pub struct RoleLabel {
    pub actor_slot: u8,
    pub confidence: f32,
}

/// One training interaction (or person, for `solo`) in memory: normalised arrays and the texts
/// it is conditioned on.
pub struct Item {
    pub frames: usize,
    /// [P, F, 263] normalised, slot order (P = 2 persons, 1 for `solo`).
    pub motion: Vec<f32>,
    /// [P, 4] normalised.
    pub state: Vec<f32>,
    /// Index into the sentence table per text (two for the twins, one for `single`).
    pub texts: Vec<usize>,
}

/// Samples and the token features of every sentence they use.
pub struct TrainSet {
    pub items: Vec<Item>,
    pub sentences: Vec<SentenceFeatures>,
}

/// The default location of the text encoder: models/ at the workspace root.
pub fn default_text_model() -> PathBuf {
    let here = PathBuf::from(text::MODEL_DIR);
    if here.is_dir() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(text::MODEL_DIR)
}

/// A roles.json (`--labels PATH`) checked to belong to the data set of `manifest`.
pub fn read_roles(path: &Path, manifest: &Manifest) -> Result<RoleFile> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--labels: cannot read {}", path.display()))?;
    let roles: RoleFile = serde_json::from_str(&text).with_context(|| format!("--labels {}: not a roles.json file", path.display()))?;
    if roles.dataset != manifest.hash {
        bail!("--labels {}: labels are for data set {}, but the data has hash {}", path.display(), roles.dataset, manifest.hash);
    }
    Ok(roles)
}

/// The sentence of each slot: from the true actor slots, or a role file checked against the data.
fn slot_sentences(manifest: &Manifest, labels: &str) -> Result<HashMap<String, [String; 2]>> {
    let entries = manifest.samples.iter();
    if labels == "oracle" {
        if let Some(e) = manifest.samples.iter().find(|e| !e.symmetric && e.actor_slot.is_none()) {
            bail!("--labels oracle: the data set ({}) does not say which person is the actor (sample {}, class {}); make role labels with `engine-cli label --data DIR --out roles.json` and pass --labels roles.json", manifest.source, e.id, e.class_name);
        }
        return Ok(entries.map(|e| (e.id.clone(), e.slot_sentences().map(str::to_string))).collect());
    }
    let path = Path::new(labels);
    let roles = read_roles(path, manifest)?;
    let known: HashMap<&str, &SampleEntry> = manifest.samples.iter().map(|e| (e.id.as_str(), e)).collect();
    if let Some(id) = roles.samples.keys().find(|id| !known.contains_key(id.as_str())) {
        bail!("--labels {}: sample {id} is not in the data set", path.display());
    }
    let mut out = HashMap::new();
    for e in manifest.samples.iter() {
        let s = if e.symmetric {
            [e.sentence_actor.clone(), e.sentence_actor.clone()]
        } else {
            match roles.samples.get(&e.id) {
                Some(r) if r.actor_slot <= 1 => {
                    let (a, p) = (e.sentence_actor.clone(), e.sentence_receiver.clone());
                    if r.actor_slot == 0 {
                        [a, p]
                    } else {
                        [p, a]
                    }
                }
                Some(r) => bail!("--labels {}: sample {}: actor_slot {} is not 0 or 1", path.display(), e.id, r.actor_slot),
                None if e.split == "train" => bail!("--labels {}: no label for train sample {} (class {})", path.display(), e.id, e.class_name),
                None => e.slot_sentences().map(str::to_string),
            }
        };
        out.insert(e.id.clone(), s);
    }
    Ok(out)
}

/// The initial state every person of a single-person set gets: at the origin, facing +x. Its
/// placement says nothing about an interaction; a constant keeps the state token in the
/// network (the twin's shares its weights) without teaching it a placement.
pub const SOLO_STATE: [f32; STATE_DIM] = [0.0, 0.0, 0.0, 1.0];

/// Reads one split, normalised, with each item's sentences resolved through `sentence_ids`
/// (one person per item from a single-person set).
#[allow(clippy::too_many_arguments)]
pub(crate) fn load_split(dir: &Path, manifest: &Manifest, norm: &Norm, split: &str, arch: Arch, max_frames: usize, texts: &HashMap<String, [String; 2]>, sentence_ids: &mut HashMap<String, usize>, limit: usize) -> Result<Vec<Item>> {
    let mut items = Vec::new();
    for e in manifest.samples.iter().filter(|e| e.split == split).take(limit) {
        let path = dir.join(&e.path);
        let (features, states) = if manifest.persons == 1 {
            let a = SoloArrays::read(&path, Some(e.frames)).with_context(|| format!("sample {}", e.id))?;
            (vec![a.features], vec![SOLO_STATE])
        } else {
            let a = SampleArrays::read(&path, Some(e.frames)).with_context(|| format!("sample {}", e.id))?;
            let [f1, f2] = a.features;
            (vec![f1, f2], pair_frame(&a.state).to_vec())
        };
        let f = features[0].len().min(max_frames);
        if f == 0 {
            bail!("sample {} has no frames", e.id);
        }
        let mut motion = Vec::with_capacity(features.len() * f * MOTION_DIM);
        let mut state = Vec::with_capacity(features.len() * STATE_DIM);
        for person in &features {
            for fr in &person[..f] {
                motion.extend(fr.iter().enumerate().map(|(k, &x)| (x - norm.feature_mean[k]) / norm.feature_std[k]));
            }
        }
        for st in states {
            state.extend(st.iter().enumerate().map(|(k, &x)| (x - norm.state_mean[k]) / norm.state_std[k]));
        }
        let pair = &texts[&e.id];
        let wanted: Vec<&str> = if arch.texts_per_pair() == 1 { vec![e.sentence_actor.as_str()] } else { vec![&pair[0], &pair[1]] };
        let ids = wanted
            .into_iter()
            .map(|s| {
                let n = sentence_ids.len();
                *sentence_ids.entry(s.to_string()).or_insert(n)
            })
            .collect();
        items.push(Item { frames: f, motion, state, texts: ids });
    }
    Ok(items)
}

/// A batch of items on the device, the texts of the dropped conditions replaced by empty ones.
pub fn make_batch(dev: &Device, set: &TrainSet, idx: &[usize], drop: &[bool]) -> (Clean, TextBatch) {
    let b = idx.len();
    let clean = clean_batch(dev, &set.items, idx);
    // Texts in sequence order: text k of every interaction, k = 0 (person 1) then 1.
    let per = set.items[idx[0]].texts.len();
    let texts: Vec<Option<&SentenceFeatures>> = (0..per)
        .flat_map(|k| idx.iter().enumerate().map(move |(j, &i)| (k, j, i)))
        .map(|(k, j, i)| (!drop[k * b + j]).then(|| &set.sentences[set.items[i].texts[k]]))
        .collect();
    (clean, text_batch(dev, &texts))
}

/// The motion and states of items `idx` on the device: person 1 of every interaction, then
/// person 2 (one person per item for `solo`), padded to the longest.
pub fn clean_batch(dev: &Device, items: &[Item], idx: &[usize]) -> Clean {
    let b = idx.len();
    let f = idx.iter().map(|&i| items[i].frames).max().unwrap_or(1);
    let persons = idx.first().map_or(2, |&i| items[i].state.len() / STATE_DIM);
    let mut motion = vec![0f32; persons * b * f * MOTION_DIM];
    let mut state = vec![0f32; persons * b * STATE_DIM];
    let mut lengths = vec![0usize; persons * b];
    for (j, &i) in idx.iter().enumerate() {
        let it = &items[i];
        assert_eq!(it.state.len(), persons * STATE_DIM, "clean_batch: items of {persons} and {} persons in one batch", it.state.len() / STATE_DIM);
        for p in 0..persons {
            let s = p * b + j;
            let src = &it.motion[p * it.frames * MOTION_DIM..(p + 1) * it.frames * MOTION_DIM];
            motion[s * f * MOTION_DIM..s * f * MOTION_DIM + src.len()].copy_from_slice(src);
            state[s * STATE_DIM..(s + 1) * STATE_DIM].copy_from_slice(&it.state[p * STATE_DIM..(p + 1) * STATE_DIM]);
            lengths[s] = it.frames;
        }
    }
    Clean { motion: dev.tensor(&[persons * b, f, MOTION_DIM], &motion), state: dev.tensor(&[persons * b, STATE_DIM], &state), lengths }
}

/// Pads token features into [S, L, 384]; None is the all-masked text (length 0).
pub fn text_batch(dev: &Device, texts: &[Option<&SentenceFeatures>]) -> TextBatch {
    let l = texts.iter().map(|t| t.map_or(0, |t| t.len)).max().unwrap_or(0).max(1);
    let mut tokens = vec![0f32; texts.len() * l * TEXT_IN];
    let lengths = texts
        .iter()
        .enumerate()
        .map(|(i, t)| match t {
            Some(t) => {
                tokens[i * l * TEXT_IN..i * l * TEXT_IN + t.tokens.len()].copy_from_slice(&t.tokens);
                t.len
            }
            None => 0,
        })
        .collect();
    TextBatch { tokens: dev.tensor(&[texts.len(), l, TEXT_IN], &tokens), lengths }
}

/// What one step draws from (seed, step): the samples (shuffled epochs, in batches of similar
/// lengths), t per interaction and which texts are dropped (both texts of an interaction
/// together, as sampling's unconditional branch masks both).
pub struct StepDraw {
    pub idx: Vec<usize>,
    pub t: Vec<u32>,
    pub drop: Vec<bool>,
}

/// Steps that share one pool of samples: the pool's batches are taken from the shuffled epochs
/// together, sorted by length and dealt out in a shuffled order. A batch is padded to its longest
/// item, so on the default set (40 to 100 frames) random batches of 32 pad to about 100 frames for
/// a mean of 76; batches from a sorted pool of 256 pad to about their own mean (README,
/// "Departures": the time this saves). A pool holds at most the whole set, so that a small set's
/// batch does not repeat one item.
pub const POOL_STEPS: usize = 8;

/// The draw of step `step` over items of `lengths` frames (`lengths.len()` items; every item
/// comes once per epoch of the shuffled order, as a pool's positions are consecutive).
pub fn draw(seed: u64, step: u64, lengths: &[usize], batch: usize, texts: usize, cond_drop: f32) -> StepDraw {
    let n = lengths.len() as u64;
    let pool_steps = (lengths.len() / batch.max(1)).clamp(1, POOL_STEPS) as u64;
    let pool = step / pool_steps;
    let first = pool * pool_steps * batch as u64;
    let mut perm_epoch = u64::MAX;
    let mut perm: Vec<usize> = Vec::new();
    let mut items: Vec<usize> = (first..first + pool_steps * batch as u64)
        .map(|p| {
            let epoch = p / n;
            if epoch != perm_epoch {
                perm = (0..lengths.len()).collect();
                SplitMix::derive(seed, 1, epoch).shuffle(&mut perm);
                perm_epoch = epoch;
            }
            perm[(p % n) as usize]
        })
        .collect();
    // Stable: items of one length keep their shuffled order.
    items.sort_by_key(|&i| lengths[i]);
    let mut order: Vec<usize> = (0..pool_steps as usize).collect();
    SplitMix::derive(seed, 6, pool).shuffle(&mut order);
    let k = order[(step % pool_steps) as usize];
    let idx = items[k * batch..(k + 1) * batch].to_vec();
    let mut r = SplitMix::derive(seed, 2, step);
    let t = (0..batch).map(|_| r.below(STEPS) as u32).collect();
    let mut r = SplitMix::derive(seed, 3, step);
    let pairs: Vec<bool> = (0..batch).map(|_| (r.unit() as f32) < cond_drop).collect();
    let drop = (0..texts).flat_map(|_| pairs.iter().copied()).collect();
    StepDraw { idx, t, drop }
}

/// Backpropagates `loss` to `vars` and updates them with `adam`; returns the loss of step
/// `step`, or an error when it is not finite.
pub fn apply_step(dev: &Device, adam: &mut AdamW, tape: &Tape, loss: &engine::Var, vars: &[engine::Var], lr: f32, step: u64) -> Result<f32> {
    let grads = tape.backward(loss);
    let g: Vec<Option<Tensor>> = vars.iter().map(|x| grads.get(x).cloned()).collect();
    adam.update(dev, &g, lr);
    // Read only now, so that the GPU runs the whole step without waiting in the middle; a bad
    // step has then touched the parameters, but they are never saved.
    let value = loss.value().to_scalar();
    if !value.is_finite() {
        bail!("the loss became {value} at step {}; stopping without saving", step + 1);
    }
    Ok(value)
}

/// The model, its optimizer and the diffusion table, ready to step.
pub struct Trainer {
    pub model: Denoiser,
    pub adam: AdamW,
    pub diff: Diffusion,
    pub seed: u64,
    pub step: u64,
    /// `--state-weight`, `--velocity-weight` and `--path-weight` (see [`loss_weights`]).
    pub weights: LossWeights,
    /// For a run started from --init: the tensors it did not load (they learn at the full rate).
    pub init_fresh: Option<Vec<String>>,
    /// `--ema`: the average of the weights, updated after every step.
    pub ema: Option<Ema>,
}

impl Trainer {
    pub fn new(model: Denoiser, seed: u64) -> Trainer {
        let dev = model.device().clone();
        let adam = AdamW::new(&dev, &model.params.tensors, AdamConfig { max_grad_norm: 0.5, ..Default::default() });
        Trainer { diff: Diffusion::new(&dev), model, adam, seed, step: 0, weights: DEFAULT_WEIGHTS, init_fresh: None, ema: None }
    }

    /// Every tensor but `fresh` (those --init did not load) learns at `scale` times the rate.
    pub fn scale_loaded_lr(&mut self, fresh: Vec<String>, scale: f32) {
        for (i, name) in self.model.params.names.iter().enumerate() {
            self.adam.set_lr_scale(i, if fresh.contains(name) { 1.0 } else { scale });
        }
        self.init_fresh = Some(fresh);
    }

    /// One step on `set`; returns the loss before the update, or an error when it is not finite
    /// (the step then does not count, and the parameters must not be saved).
    pub fn step(&mut self, set: &TrainSet, batch: usize, lr: f32, cond_drop: f32) -> Result<f32> {
        let dev = self.model.device().clone();
        let texts = self.model.arch.texts_per_pair();
        let lengths: Vec<usize> = set.items.iter().map(|it| it.frames).collect();
        let d = draw(self.seed, self.step, &lengths, batch, texts, cond_drop);
        let (clean, text) = make_batch(&dev, set, &d.idx, &d.drop);
        let tape = Tape::new(&dev);
        let (loss, v) = self.loss(&tape, &self.model.params.tensors, &clean, &text, &d.t, self.step as u32);
        let value = apply_step(&dev, &mut self.adam, &tape, &loss, &v, lr, self.step)?;
        if let Some(ema) = &self.ema {
            ema.update(&dev, &self.model.params.tensors, self.step);
        }
        self.step += 1;
        Ok(value)
    }

    /// The loss of one batch with the model's parameters set to `weights` (its own, or the
    /// average), and the parameter variables it was computed from.
    pub fn loss(&self, tape: &Tape, weights: &[Tensor], clean: &Clean, text: &TextBatch, t: &[u32], stream: u32) -> (engine::Var, Vec<engine::Var>) {
        let dev = tape.device();
        let v: Vec<engine::Var> = weights.iter().map(|w| tape.param(w)).collect();
        let prep = self.model.prepare(tape, &v);
        let ctx = self.model.encode_text(tape, &v, text);
        let masks = self.model.masks(dev, &clean.lengths, clean.motion.shape()[1]);
        let noise = diffusion::training_noise(dev, clean.motion.shape(), self.seed, stream);
        (diffusion::loss(&self.model, &self.diff, tape, &v, &prep, clean, t, &noise, &masks, &ctx, self.weights), v)
    }

    /// Mean loss over `set` in batches, with t and noise fixed by the item index (comparable
    /// from one evaluation to the next), of the weights a checkpoint's model holds: the average
    /// with `--ema`, else the raw weights.
    pub fn validation_loss(&self, set: &TrainSet, batch: usize) -> f32 {
        let dev = self.model.device().clone();
        let weights = self.ema.as_ref().map_or(&self.model.params.tensors, |e| &e.avg);
        let mut total = 0.0;
        let n = set.items.len();
        for start in (0..n).step_by(batch.max(1)) {
            let idx: Vec<usize> = (start..(start + batch).min(n)).collect();
            let t: Vec<u32> = idx.iter().map(|&i| SplitMix::derive(self.seed ^ 0x5A5A, 4, i as u64).below(STEPS) as u32).collect();
            let drop = vec![false; idx.len() * self.model.arch.texts_per_pair()];
            let (clean, text) = make_batch(&dev, set, &idx, &drop);
            let tape = Tape::no_grad(&dev);
            let l = self.loss(&tape, weights, &clean, &text, &t, u32::MAX - start as u32).0.value().to_scalar();
            total += l as f64 * idx.len() as f64;
        }
        (total / n.max(1) as f64) as f32
    }
}

/// The checkpoint metadata that `sample` needs besides the weights.
pub fn model_metadata(model: &Denoiser, norm: &Norm, cond_drop: f32, step: u64) -> Result<Metadata> {
    Ok(Metadata::from([
        ("format".to_string(), FORMAT.to_string()),
        ("arch".to_string(), model.arch.name().to_string()),
        ("config".to_string(), serde_json::to_string(&model.cfg)?),
        ("cond_drop".to_string(), cond_drop.to_string()),
        ("norm".to_string(), serde_json::to_string(norm)?),
        ("step".to_string(), step.to_string()),
    ]))
}

fn save(tr: &Trainer, run: &Path, norm: &Norm, args: &TrainArgs) -> Result<PathBuf> {
    let mut train_meta = Metadata::from([
        ("step".to_string(), tr.step.to_string()),
        ("seed".to_string(), tr.seed.to_string()),
        ("batch".to_string(), args.batch.to_string()),
        ("lr".to_string(), args.lr.to_string()),
        ("labels".to_string(), args.labels.clone()),
        ("state_weight".to_string(), args.state_weight.to_string()),
        ("velocity_weight".to_string(), args.velocity_weight.to_string()),
        ("path_weight".to_string(), args.path_weight.to_string()),
        ("data".to_string(), args.data.display().to_string()),
    ]);
    if let Some(fresh) = &tr.init_fresh {
        train_meta.insert("init_lr_scale".to_string(), args.init_lr_scale.to_string());
        train_meta.insert("init_fresh".to_string(), fresh.join(","));
    }
    let model_meta = model_metadata(&tr.model, norm, args.cond_drop, tr.step)?;
    save_with_average(run, tr.step, &tr.model.params.named(), &tr.adam, tr.ema.as_ref(), &model_meta, train_meta)
}

/// Tensors under their names, as checkpoints store them.
type NamedTensors = Vec<(String, Tensor)>;

/// For a run with `--ema`: the average under the parameters' names (its model) and the raw
/// weights under [`RAW_PREFIX`]ed ones (kept with the optimizer state).
fn averaged_and_raw(named: &[(String, Tensor)], ema: &Ema) -> (NamedTensors, NamedTensors) {
    let averaged = named.iter().map(|(n, _)| n.clone()).zip(ema.avg.iter().cloned()).collect();
    let raw = named.iter().map(|(n, t)| (format!("{RAW_PREFIX}{n}"), t.clone())).collect();
    (averaged, raw)
}

/// [`save_with_moments`] for a run that may keep a weight average: with `ema`, the average is
/// the model and the raw weights go with the optimizer state (train metadata `ema`).
pub fn save_with_average(run: &Path, step: u64, named: &[(String, Tensor)], adam: &AdamW, ema: Option<&Ema>, model_meta: &Metadata, mut train_meta: Metadata) -> Result<PathBuf> {
    match ema {
        Some(ema) => {
            train_meta.insert("ema".to_string(), ema.decay.to_string());
            let (averaged, raw) = averaged_and_raw(named, ema);
            save_with_moments(run, step, &averaged, adam, model_meta, &train_meta, &raw)
        }
        None => save_with_moments(run, step, named, adam, model_meta, &train_meta, &[]),
    }
}

/// [`load_with_moments`] of a checkpoint [`save_with_average`] wrote, into the weights `named`
/// and, with `ema`, the average; refuses a run that keeps an average when `ema` is None and the
/// other way round.
pub fn load_with_average(dev: &Device, paths: &checkpoint::CheckpointPaths, model: &checkpoint::TensorFile, tf: checkpoint::TensorFile, named: &[(String, Tensor)], adam: &mut AdamW, ema: Option<&Ema>) -> Result<(u64, Metadata)> {
    let kept = tf.metadata.get("ema").cloned();
    match (ema, kept) {
        // model.safetensors holds the average; the raw weights are in train.safetensors.
        (Some(ema), Some(_)) => {
            let (averaged, raw) = averaged_and_raw(named, ema);
            load_with_moments(dev, paths, model, tf, &averaged, adam, &raw)
        }
        (None, None) => load_with_moments(dev, paths, model, tf, named, adam, &[]),
        (Some(_), None) => bail!("--resume: {} keeps no weight average (started with --ema 0, or before the average became the default): pass --ema 0", paths.dir.display()),
        (None, Some(decay)) => bail!("--resume: {} keeps a weight average: pass its --ema ({decay}), not --ema 0", paths.dir.display()),
    }
}

/// Saves parameters `named` (model.safetensors) and their AdamW moments (train.safetensors,
/// `adam.m.NAME` / `adam.v.NAME`, and `extra`) as checkpoint `step` of the run folder `run`.
pub fn save_with_moments(run: &Path, step: u64, named: &[(String, Tensor)], adam: &AdamW, model_meta: &Metadata, train_meta: &Metadata, extra: &[(String, Tensor)]) -> Result<PathBuf> {
    let model: Vec<(String, &Tensor)> = named.iter().map(|(n, t)| (n.clone(), t)).collect();
    let mut moments: Vec<(String, &Tensor)> = extra.iter().map(|(n, t)| (n.clone(), t)).collect();
    for (i, (n, _)) in named.iter().enumerate() {
        moments.push((format!("adam.m.{n}"), &adam.m[i]));
        moments.push((format!("adam.v.{n}"), &adam.v[i]));
    }
    Ok(checkpoint::save_checkpoint(run, step, &model, model_meta, &moments, train_meta)?.dir)
}

/// Loads what [`save_with_moments`] wrote: the parameters from `model` and the moments and
/// `extra` from `train` (paths.train; both already read, so that the caller could check their
/// metadata); sets the optimizer's step and returns it with the training metadata.
pub fn load_with_moments(dev: &Device, paths: &checkpoint::CheckpointPaths, model: &checkpoint::TensorFile, tf: checkpoint::TensorFile, named: &[(String, Tensor)], adam: &mut AdamW, extra: &[(String, Tensor)]) -> Result<(u64, Metadata)> {
    model.load_into(dev, named, false)?;
    let mut moments = extra.to_vec();
    for (i, (n, _)) in named.iter().enumerate() {
        moments.push((format!("adam.m.{n}"), adam.m[i].clone()));
        moments.push((format!("adam.v.{n}"), adam.v[i].clone()));
    }
    tf.load_into(dev, &moments, false)?;
    let step = tf.metadata.get("step").ok_or_else(|| anyhow!("{}: metadata has no 'step'", paths.train.display()))?;
    let step: u64 = step.parse().with_context(|| format!("{}: bad step", paths.train.display()))?;
    adam.step = step;
    Ok((step, tf.metadata))
}

/// What `--init` copied: the tensors loaded, and this model's own ones left at their
/// initialisation (the twin's motion cross-attention, when it starts from a `solo` or
/// `twin-no-cross` model).
pub struct Initialised {
    pub loaded: Vec<String>,
    pub fresh: Vec<String>,
}

/// The only parameters a model may have that its `--init` source lacks: the motion
/// cross-attention, the one module the twin adds to the single-person block (its output layer
/// starts at zero, so the twin at step 0 is the source applied to each person), and the person
/// embedding (it starts at zero too).
fn new_at_init(name: &str, model: &Denoiser) -> bool {
    name.contains(".motion_cross_attn.") || (name == "person" && model.cfg.person_embedding)
}

/// Copies the tensors of `path`'s checkpoint (a run, a ckpt folder, or a bare weight file) into
/// `model` by name. Refused, with the first mismatch named: another config (width, depth, ...) or
/// prediction target, statistics other than `norm` (the run's; the weights would read other
/// units), a tensor this model lacks, a tensor of another shape, or a missing tensor other than
/// the motion cross-attention's. A bare file does not say its target: a warning says it is assumed.
pub fn init_from(model: &Denoiser, path: &Path, norm: Option<&Norm>) -> Result<Initialised> {
    let paths = checkpoint::resolve_checkpoint(path).context("--init")?;
    let file = checkpoint::read_safetensors(&paths.model).context("--init")?;
    let name = paths.model.display().to_string();
    if file.metadata.contains_key("format") {
        check_format(&file.metadata, &name).context("--init")?;
        let (cfg, arch) = Denoiser::check_meta(&file.metadata).with_context(|| format!("--init {name}"))?;
        // Weights trained for another target would start from the wrong output.
        if cfg.target != model.cfg.target {
            bail!("--init {name}: that model predicts {:?}, this one {:?}", cfg.target, model.cfg.target);
        }
        // A person embedding may be added (it starts at zero).
        let ours_but_theirs_embedding = Config { person_embedding: cfg.person_embedding, ..model.cfg.clone() };
        if let Some((field, theirs, ours)) = first_difference(&cfg, &ours_but_theirs_embedding) {
            bail!("--init {name}: a {arch} model of config {} whose {field} = {theirs}; this model's ({}) has {field} = {ours}", cfg.name, model.cfg.name);
        }
        let theirs: Option<Norm> = file.metadata.get("norm").and_then(|s| serde_json::from_str(s).ok());
        if let (Some(theirs), Some(ours)) = (theirs, norm) {
            if theirs != *ours {
                bail!("--init {name}: trained with other normalisation statistics (of data set {}) than this run's (of {}): the weights would read other units; train it with --norm naming this run's data set", theirs.dataset_hash, ours.dataset_hash);
            }
        }
    } else {
        eprintln!("warning: --init {name}: a bare weight file, which does not say what it predicts; assuming {:?} as this {} model does", model.cfg.target, model.cfg.name);
    }
    let ours = model.params.named();
    if let Some((n, _, _)) = file.tensors.iter().find(|(n, _, _)| !ours.iter().any(|(o, _)| o == n)) {
        bail!("--init {name}: tensor {n} is not part of this {} {} model (another architecture or depth?)", model.arch, model.cfg.name);
    }
    let fresh: Vec<String> = ours.iter().map(|(n, _)| n.clone()).filter(|n| file.tensors.iter().all(|(f, _, _)| f != n)).collect();
    if let Some(n) = fresh.iter().find(|n| !new_at_init(n, model)) {
        bail!("--init {name}: this model's tensor {n} is missing from it (another depth or architecture?)");
    }
    if fresh.len() == ours.len() {
        bail!("--init {}: no tensor of that checkpoint belongs to this model", path.display());
    }
    let loaded = file.load_into(model.device(), &ours, true).context("--init")?;
    Ok(Initialised { loaded, fresh })
}

/// The first field (in declaration order) in which two configs differ, with both values.
fn first_difference(a: &Config, b: &Config) -> Option<(String, String, String)> {
    let (serde_json::Value::Object(a), serde_json::Value::Object(b)) = (serde_json::to_value(a).ok()?, serde_json::to_value(b).ok()?) else { return None };
    a.iter().filter(|(k, _)| k.as_str() != "name").find(|(k, v)| b.get(*k) != Some(v)).map(|(k, v)| (k.clone(), v.to_string(), b.get(k).map_or("absent".into(), |w| w.to_string())))
}

/// Names with every block index replaced by `*`, each once: `blocks.*.motion_cross_attn.q.weight`.
fn grouped(names: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for n in names {
        let g = n.split('.').map(|p| if p.parse::<usize>().is_ok() { "*" } else { p }).collect::<Vec<_>>().join(".");
        if !out.contains(&g) {
            out.push(g);
        }
    }
    out
}

/// Restores parameters, moments and step from the run's latest checkpoint; returns its folder
/// and training metadata.
fn restore(tr: &mut Trainer, run: &Path, norm: &Norm) -> Result<(PathBuf, Metadata)> {
    let paths = checkpoint::resolve_checkpoint(run)?;
    let dev = tr.model.device().clone();
    let mf = checkpoint::read_safetensors(&paths.model)?;
    check_format(&mf.metadata, &paths.model.display().to_string()).context("--resume")?;
    let (cfg, arch) = Denoiser::check_meta(&mf.metadata).with_context(|| paths.model.display().to_string())?;
    if cfg.person_embedding != tr.model.cfg.person_embedding && arch == tr.model.arch && cfg.name == tr.model.cfg.name {
        let (how, fix) = if cfg.person_embedding { ("with", "leave out") } else { ("without", "pass") };
        bail!("--resume: {} was trained {how} a person embedding: {fix} --no-person-embedding", paths.model.display());
    }
    if cfg != tr.model.cfg || arch != tr.model.arch {
        let field = first_difference(&cfg, &tr.model.cfg).map(|(f, theirs, ours)| format!("; its {f} = {theirs}, this run's {f} = {ours}")).unwrap_or_default();
        bail!("--resume: {} is a {} {} model predicting {:?}, but --arch {} --config {} (predicting {:?}) was given{field}", paths.model.display(), arch, cfg.name, cfg.target, tr.model.arch, tr.model.cfg.name, tr.model.cfg.target);
    }
    // Training on with other statistics would feed the weights differently scaled data.
    let was: Option<Norm> = mf.metadata.get("norm").and_then(|s| serde_json::from_str(s).ok());
    if was.as_ref() != Some(norm) {
        bail!("--resume: {} was trained with other normalisation statistics than the data set's norm.json (another data set, or states in the world frame from before the pair frame); start a new run", paths.model.display());
    }
    let tf = checkpoint::read_safetensors(&paths.train)?;
    let (step, meta) = load_with_average(&dev, &paths, &mf, tf, &tr.model.params.named(), &mut tr.adam, tr.ema.as_ref())?;
    tr.step = step;
    tr.seed = meta.get("seed").ok_or_else(|| anyhow!("{}: metadata has no 'seed'", paths.train.display()))?.parse().with_context(|| format!("{}: bad seed", paths.train.display()))?;
    Ok((paths.dir, meta))
}

/// A flag that Ctrl-C sets, so that a training loop can save a checkpoint before it stops.
pub fn stop_on_ctrl_c() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    #[cfg(not(target_arch = "wasm32"))]
    let flag = stop.clone();
    // A second Ctrl-C (or a handler that cannot be installed) falls back to the default.
    #[cfg(not(target_arch = "wasm32"))]
    if let Err(e) = ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)) {
        eprintln!("warning: Ctrl-C will not save a checkpoint ({e})");
    }
    stop
}

/// The run folder's train-log.jsonl, opened for appending, and its path.
pub fn open_log(run: &Path) -> Result<(std::fs::File, PathBuf)> {
    let path = run.join("train-log.jsonl");
    let file = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
    Ok((file, path))
}

/// Loads the data set as the run wants it: train and (up to 64) validation items with texts,
/// normalised with the statistics of `norm_from` (an interaction set), else of `data`.
pub fn load_data(data: &Path, norm_from: Option<&Path>, arch: Arch, cfg: &Config, labels: &str, text_model: &Path) -> Result<(TrainSet, TrainSet, Norm)> {
    let (manifest, _) = dataset::read_any_manifest(data)?;
    match (manifest.persons, arch) {
        (1, Arch::Solo) | (2, Arch::Twin | Arch::TwinNoCross | Arch::Single) => {}
        (1, _) => bail!("{}: a single-person set (one person per sample): train it with --arch solo, then the twin on an interaction set with --init", data.display()),
        (_, Arch::Solo) => bail!("--arch solo trains on a single-person set (`engine-cli data synth-solo`); {} holds interactions of {} persons", data.display(), manifest.persons),
        (n, _) => bail!("{}: samples of {n} persons; duet's models take 1 or 2", data.display()),
    }
    if manifest.persons == 1 && norm_from.is_none() {
        bail!("--arch solo: a single-person set is normalised with the statistics of the interaction set the twin will train on, so that the weights carry over in the same units: pass --norm DIR (e.g. --norm data/synth)");
    }
    // The statistics must be of an interaction set (--data's own, or --norm's).
    let (stats, hash) = match norm_from {
        Some(dir) => (dir, dataset::read_manifest(dir).context("--norm")?.hash),
        None => (data, manifest.hash.clone()),
    };
    let norm = normalize::read(stats)?;
    if norm.dataset_hash != hash {
        bail!("{}: norm.json belongs to another data set (hash {}, manifest {hash}); run `engine-cli data normalize --data {}`", stats.display(), norm.dataset_hash, stats.display());
    }
    let texts = slot_sentences(&manifest, labels)?;
    let mut ids = HashMap::new();
    let train = load_split(data, &manifest, &norm, "train", arch, cfg.max_frames, &texts, &mut ids, usize::MAX)?;
    if train.is_empty() {
        bail!("{}: the data set has no train samples", data.display());
    }
    let val = load_split(data, &manifest, &norm, "val", arch, cfg.max_frames, &texts, &mut ids, 64)?;
    let mut sentences: Vec<(&String, &usize)> = ids.iter().collect();
    sentences.sort_by_key(|(_, &i)| i);
    let list: Vec<&str> = sentences.iter().map(|(s, _)| s.as_str()).collect();
    let encoder = TextEncoder::load(text_model, &Device::cpu())?;
    let feats = encoder.cached_features(&text::cache_file(data), &list)?.features;
    Ok((TrainSet { items: train, sentences: feats.clone() }, TrainSet { items: val, sentences: feats }, norm))
}

pub fn run(args: TrainArgs) -> Result<()> {
    let backend: Backend = args.backend.parse().map_err(|e| anyhow!("--backend: {e}"))?;
    let mut cfg = Config::named(&args.config)?;
    let arch: Arch = args.arch.parse()?;
    // Only the twins take one: `single` has its own person tokens, `solo` one person.
    cfg.person_embedding = args.person_embedding && matches!(arch, Arch::Twin | Arch::TwinNoCross);
    if args.batch == 0 || args.steps == 0 || args.ckpt_every == 0 {
        bail!("--batch, --steps and --ckpt-every must be at least 1");
    }
    if !(0.0..1.0).contains(&args.cond_drop) {
        bail!("--cond-drop {} must be in [0, 1)", args.cond_drop);
    }
    for (flag, w) in [("--state-weight", args.state_weight), ("--velocity-weight", args.velocity_weight), ("--path-weight", args.path_weight)] {
        if !(w >= 0.0 && w.is_finite()) {
            bail!("{flag} {w} must be a number of at least 0");
        }
    }
    if !(0.0..1.0).contains(&args.ema) {
        bail!("--ema {} must be in [0, 1) (e.g. 0.999; 0 keeps no average)", args.ema);
    }
    if !(args.lr > 0.0 && args.lr.is_finite()) {
        bail!("--lr {} must be a positive number", args.lr);
    }
    if !(args.init_lr_scale > 0.0 && args.init_lr_scale.is_finite()) {
        bail!("--init-lr-scale {} must be a positive number", args.init_lr_scale);
    }
    if args.init_lr_scale != 1.0 && args.init.is_none() && !args.resume {
        bail!("--init-lr-scale {} applies to the tensors --init loads: pass --init", args.init_lr_scale);
    }
    let has_ckpt = args.out.join(checkpoint::LATEST).is_file();
    if has_ckpt && !args.resume {
        bail!("{} already holds a run; pass --resume to continue it or choose another --out", args.out.display());
    }
    if args.resume && !has_ckpt {
        bail!("--resume: {} has no checkpoint (no 'latest' file)", args.out.display());
    }
    let dev = Device::open(backend)?;
    let text_model = args.text_model.clone().unwrap_or_else(default_text_model);
    let (set, val, norm) = load_data(&args.data, args.norm.as_deref(), arch, &cfg, &args.labels, &text_model)?;
    let model = Denoiser::new(&dev, &cfg, arch, args.seed);
    // A batch too large for the device is refused here, before any step runs.
    let frames = set.items.iter().chain(&val.items).map(|i| i.frames).max().unwrap_or(1);
    let text_len = set.sentences.iter().map(|s| s.len).max().unwrap_or(0);
    model.check_batch(&dev, args.batch, frames, text_len, "--batch")?;
    let mut tr = Trainer::new(model, args.seed);
    tr.weights = loss_weights(&args, &norm);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut last = None;
    if let (Some(init), false) = (&args.init, args.resume) {
        let done = init_from(&tr.model, init, Some(&norm))?;
        println!("initialised {} of {} tensors from {}", done.loaded.len(), tr.model.params.names.len(), init.display());
        if !done.fresh.is_empty() {
            println!("new, at their initialisation ({} tensors): {}", done.fresh.len(), grouped(&done.fresh).join(", "));
        }
        if args.init_lr_scale != 1.0 {
            println!("the loaded tensors learn at {} x --lr", args.init_lr_scale);
        }
        tr.scale_loaded_lr(done.fresh, args.init_lr_scale);
    }
    // The average starts at the weights a new run starts from (a resumed run loads its own).
    if args.ema > 0.0 {
        tr.ema = Some(Ema::new(&dev, &tr.model.params.tensors, args.ema));
    }
    if args.resume {
        let (dir, meta) = restore(&mut tr, &args.out, &norm)?;
        println!("resumed from {} at step {}", dir.display(), tr.step);
        // The run stays exact only with the settings it was started with.
        match meta.get("init_fresh") {
            Some(fresh) => tr.scale_loaded_lr(fresh.split(',').filter(|n| !n.is_empty()).map(String::from).collect(), args.init_lr_scale),
            None if args.init_lr_scale != 1.0 => bail!("--init-lr-scale: the run in {} was not started from --init", args.out.display()),
            None => {}
        }
        for (key, now) in [("batch", args.batch.to_string()), ("lr", args.lr.to_string()), ("labels", args.labels.clone()), ("state-weight", args.state_weight.to_string()), ("velocity-weight", args.velocity_weight.to_string()), ("path-weight", args.path_weight.to_string()), ("init-lr-scale", args.init_lr_scale.to_string()), ("ema", args.ema.to_string())] {
            match meta.get(&key.replace('-', "_")) {
                Some(was) if *was != now => eprintln!("warning: --{key} {now} differs from the run's {was}; the continuation is not the same as an uninterrupted run"),
                _ => {}
            }
        }
        last = Some(dir);
    }
    println!(
        "training {} {} ({:.2} M parameters) on {} train / {} val {}, batch {}, on {}",
        arch,
        cfg.name,
        tr.model.params.count() as f64 / 1e6,
        set.items.len(),
        val.items.len(),
        if arch == Arch::Solo { "persons" } else { "interactions" },
        args.batch,
        dev.describe()
    );

    let stop = stop_on_ctrl_c();
    let (mut log, log_path) = open_log(&args.out)?;
    let bar = indicatif::ProgressBar::new(args.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template("train {bar:30} {pos}/{len} {msg}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(tr.step);
    let (start, start_step) = (Instant::now(), tr.step);
    let mut avg: Option<f32> = None;
    use std::io::Write;
    while tr.step < args.steps {
        let loss = match tr.step(&set, args.batch, args.lr, args.cond_drop) {
            Ok(l) => l,
            Err(e) => {
                bar.abandon();
                let keep = last.as_ref().map_or("no checkpoint was written yet".to_string(), |d: &PathBuf| format!("the last good checkpoint is {}", d.display()));
                bail!("{e}; {keep}");
            }
        };
        avg = Some(avg.map_or(loss, |a| 0.98 * a + 0.02 * loss));
        let rate = (tr.step - start_step) as f64 / start.elapsed().as_secs_f64();
        bar.set_position(tr.step);
        bar.set_message(format!("loss {loss:.4} (avg {:.4})  {rate:.2} steps/s", avg.unwrap()));
        // Without a terminal the bar is hidden: log a plain line now and then instead.
        if bar.is_hidden() && (tr.step.is_multiple_of((args.steps / 20).max(1)) || tr.step == args.steps) {
            let eta = (args.steps - tr.step) as f64 / rate.max(1e-9);
            println!("step {}/{}: loss {loss:.4} (avg {:.4}), {rate:.2} steps/s, ETA {eta:.0} s", tr.step, args.steps, avg.unwrap());
        }
        let mut entry = serde_json::json!({"step": tr.step, "loss": loss});
        if args.val_every > 0 && tr.step.is_multiple_of(args.val_every) && !val.items.is_empty() {
            let vl = tr.validation_loss(&val, args.batch);
            entry["val_loss"] = vl.into();
            bar.suspend(|| println!("step {}: train loss {:.4}, validation loss {vl:.4}", tr.step, avg.unwrap()));
        }
        writeln!(log, "{entry}").with_context(|| format!("cannot write {}", log_path.display()))?;
        let interrupted = stop.load(Ordering::SeqCst);
        if tr.step.is_multiple_of(args.ckpt_every) || tr.step == args.steps || interrupted {
            last = Some(save(&tr, &args.out, &norm, &args)?);
        }
        if interrupted {
            bar.abandon();
            println!("interrupted: saved {} at step {}; continue with --resume", last.unwrap().display(), tr.step);
            return Ok(());
        }
    }
    bar.finish();
    match last {
        Some(d) if tr.step == start_step => println!("nothing to do: the run is already at step {}, checkpoint {}", tr.step, d.display()),
        Some(d) => println!("done: {} steps, checkpoint {}", tr.step, d.display()),
        None => println!("nothing to do: the run is already at step {}", tr.step),
    }
    Ok(())
}
