//! The evaluator networks behind the paper's metrics (DESIGN.md, "Metrics"): one transformer
//! encoder over both persons' motions, in three kinds.
//!
//! - `recognition`: global average pooling over all tokens, then the 26 class logits; its
//!   pooled features serve FID and Diversity.
//! - `consistency`: a [CLS] token's output, then (false, true) logits: is this a real pair?
//! - `role`: each person's tokens averaged and scored by one Linear: the two scores are the
//!   logits of "the actor is person 1 / person 2" (asymmetric classes only). Scoring each person
//!   alike makes swapping the persons swap the logits, which one pooled vector over both could
//!   only learn (a tiny one stayed at chance after 200 steps).
//!
//! The 263 features are the same wherever a person stands and faces, so every frame token also
//! carries the other person as seen from this person: their root offset and heading relative to
//! this person's, and their head, wrists and feet in this person's heading frame. Without the
//! placement no evaluator could tell two people facing each other at arm's length from two
//! people a room apart; without the partner's limbs in the same frame, whether a punch lands
//! when the other flinches is spread over two tokens the network must first pair up (a
//! consistency evaluator with the placement alone accepted 76% of true pairs and rejected 61%
//! of partners shifted in time, after 1500 steps on the default set).
//!
//! Sequence layout per interaction: [CLS] (consistency only), person 1's F frame tokens,
//! person 2's F frame tokens, padding; each token is Linear(features + placement) plus a learned
//! position (its frame) and a learned token kind (person 1, person 2, CLS).

use std::path::Path;

use anyhow::{bail, Context, Result};
use engine::checkpoint::{self, Metadata};
use engine::{Device, Ids, Tape, Tensor, Var};
use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::denoiser::{Init, Linear, Norm as LayerNorm, Params, MOTION_DIM, STATE_DIM};
use crate::motion::classes::NUM_CLASSES;
use crate::motion::features;
use crate::motion::normalize::Norm;
use crate::motion::skeleton::{HEAD, L_FOOT, L_WRIST, R_FOOT, R_WRIST};
use crate::sample::Generated;

/// The evaluator checkpoint format.
pub const FORMAT: &str = "duet-evaluator/1";
/// The partner's joints each frame token carries (head, wrists, feet).
pub const PARTNER_JOINTS: [usize; 5] = [HEAD, L_WRIST, R_WRIST, L_FOOT, R_FOOT];
/// Per frame, the other person's root in this person's heading frame (x, z in metres), their
/// heading relative to this person's (cos, sin) and their [`PARTNER_JOINTS`] (x, y, z in this
/// person's heading frame, from this person's root on the ground).
pub const PARTNER_DIM: usize = 4 + 3 * PARTNER_JOINTS.len();
pub const INPUT_DIM: usize = MOTION_DIM + PARTNER_DIM;
const LN_EPS: f32 = 1e-5;
/// Token kinds: person 1, person 2, CLS.
const TOKEN_KINDS: usize = 3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Recognition,
    Consistency,
    Role,
}

impl Kind {
    /// The names `--kind` accepts.
    pub const NAMES: [&'static str; 3] = ["recognition", "consistency", "role"];

    pub const ALL: [Kind; 3] = [Kind::Recognition, Kind::Consistency, Kind::Role];

    pub fn name(self) -> &'static str {
        match self {
            Kind::Recognition => "recognition",
            Kind::Consistency => "consistency",
            Kind::Role => "role",
        }
    }

    /// Logits per interaction.
    pub fn outputs(self) -> usize {
        match self {
            Kind::Recognition => NUM_CLASSES,
            Kind::Consistency | Kind::Role => 2,
        }
    }

    fn uses_cls(self) -> bool {
        self == Kind::Consistency
    }
}

impl std::str::FromStr for Kind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Kind> {
        Kind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| anyhow::anyhow!("unknown --kind '{s}': use recognition, consistency or role"))
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalConfig {
    pub name: String,
    pub d: usize,
    pub layers: usize,
    pub heads: usize,
    pub ff: usize,
    /// Longest motion (frames per person) the positional table covers; longer ones are cut.
    pub max_frames: usize,
}

impl EvalConfig {
    /// The names an evaluator's `--config` accepts.
    pub const NAMES: [&'static str; 2] = ["tiny", "small"];

    pub fn named(name: &str) -> Result<EvalConfig> {
        let (d, layers, heads, ff) = match name {
            "small" => (64, 3, 4, 128),
            "tiny" => (16, 1, 2, 32),
            _ => bail!("unknown evaluator --config '{name}': use tiny or small"),
        };
        Ok(EvalConfig { name: name.to_string(), d, layers, heads, ff, max_frames: 196 })
    }
}

struct Layer {
    norm1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    norm2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
}

pub struct Evaluator {
    pub kind: Kind,
    pub cfg: EvalConfig,
    pub params: Params,
    dev: Device,
    input: Linear,
    pos: usize,
    token_kind: usize,
    layers: Vec<Layer>,
    final_norm: LayerNorm,
    head: Linear,
}

/// Interactions laid out as token sequences for one forward pass.
pub struct Batch {
    /// [B, N, INPUT_DIM].
    tokens: Tensor,
    /// Per token (B·N) its frame and its kind.
    pos_ids: Ids,
    kind_ids: Ids,
    /// Valid tokens per sequence (a prefix).
    valid: Ids,
    /// [B, N, 1]: 1 / valid on valid tokens, 0 on padding (the average pooling).
    pool: Tensor,
    /// Per person [B, N, 1]: 1 / F on that person's tokens (the role evaluator's pooling).
    pool_person: [Tensor; 2],
}

/// Per person and frame, the other person as this person sees it (see [`PARTNER_DIM`]). Both
/// persons are cut to the shorter length.
pub fn partner_view(pair: &Generated) -> [Vec<[f32; PARTNER_DIM]>; 2] {
    let f = pair.features[0].len().min(pair.features[1].len());
    let tracks = [0, 1].map(|p| features::root_track(&pair.features[p][..f], &pair.state[p]));
    let joints = [0, 1].map(|p| features::decode(&pair.features[p][..f], &pair.state[p]));
    [0, 1].map(|p| {
        (0..f)
            .map(|t| {
                let ((me, my_yaw), (other, other_yaw)) = (tracks[p][t], tracks[1 - p][t]);
                let to_local = DQuat::from_rotation_y(-my_yaw);
                let root = to_local * (other - me);
                let rel = other_yaw - my_yaw;
                let mut out = [0f32; PARTNER_DIM];
                out[..4].copy_from_slice(&[root.x as f32, root.z as f32, rel.cos() as f32, rel.sin() as f32]);
                for (k, &j) in PARTNER_JOINTS.iter().enumerate() {
                    let v = to_local * (joints[1 - p][t][j] - me);
                    out[4 + 3 * k..7 + 3 * k].copy_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
                }
                out
            })
            .collect()
    })
}

/// A person placed at (x, z) with heading `yaw` as an initial state.
pub fn state_at(root: DVec3, yaw: f64) -> [f32; STATE_DIM] {
    [root.x as f32, root.z as f32, yaw.cos() as f32, yaw.sin() as f32]
}

impl Evaluator {
    /// A `kind` evaluator with its initial weights drawn from `seed`.
    pub fn new(dev: &Device, kind: Kind, cfg: &EvalConfig, seed: u64) -> Evaluator {
        let e = Evaluator::build(dev, kind, cfg);
        e.params.init(dev, seed, false);
        e
    }

    /// The structure with every parameter allocated (zeros): `params.init` or load weights.
    pub fn build(dev: &Device, kind: Kind, cfg: &EvalConfig) -> Evaluator {
        let mut p = Params::new();
        let d = cfg.d;
        let linear = |p: &mut Params, name: &str, i: usize, o: usize| p.linear(dev, name, i, o);
        let norm = |p: &mut Params, name: &str| p.norm(dev, name, d);
        let input = linear(&mut p, "input", INPUT_DIM, d);
        // Small positional and kind tables: standard-normal rows would drown the features.
        let pos = p.add(dev, "pos".into(), &[cfg.max_frames, d], Init::Uniform { fan_in: 16 * d });
        let token_kind = p.add(dev, "token_kind".into(), &[TOKEN_KINDS, d], Init::Uniform { fan_in: 16 * d });
        let layers = (0..cfg.layers)
            .map(|i| {
                let n = format!("layers.{i}");
                Layer {
                    norm1: norm(&mut p, &format!("{n}.norm1")),
                    q: linear(&mut p, &format!("{n}.attn.q"), d, d),
                    k: linear(&mut p, &format!("{n}.attn.k"), d, d),
                    v: linear(&mut p, &format!("{n}.attn.v"), d, d),
                    out: linear(&mut p, &format!("{n}.attn.out"), d, d),
                    norm2: norm(&mut p, &format!("{n}.norm2")),
                    ff1: linear(&mut p, &format!("{n}.ff1"), d, cfg.ff),
                    ff2: linear(&mut p, &format!("{n}.ff2"), cfg.ff, d),
                }
            })
            .collect();
        let final_norm = norm(&mut p, "final_norm");
        // The role evaluator scores each person: one output, applied to both.
        let head = linear(&mut p, "head", d, if kind == Kind::Role { 1 } else { kind.outputs() });
        Evaluator { kind, cfg: cfg.clone(), params: p, dev: dev.clone(), input, pos, token_kind, layers, final_norm, head }
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Lays out `pairs` (denormalised, as generated or read from the data) as token sequences:
    /// features normalised by the data set's `norm`, the partner view appended.
    pub fn batch(&self, pairs: &[&Generated], norm: &Norm) -> Batch {
        let cls = self.kind.uses_cls() as usize;
        let frames: Vec<usize> = pairs.iter().map(|p| p.features[0].len().min(p.features[1].len()).min(self.cfg.max_frames)).collect();
        let n = cls + 2 * frames.iter().copied().max().unwrap_or(1).max(1);
        let b = pairs.len();
        let mut tokens = vec![0f32; b * n * INPUT_DIM];
        let (mut pos_ids, mut kind_ids) = (vec![0u32; b * n], vec![0u32; b * n]);
        let mut pool = vec![0f32; b * n];
        let mut pool_person = [vec![0f32; b * n], vec![0f32; b * n]];
        let mut valid = Vec::with_capacity(b);
        for (j, (pair, &f)) in pairs.iter().zip(&frames).enumerate() {
            let partner = partner_view(pair);
            if cls == 1 {
                kind_ids[j * n] = 2;
            }
            for (p, (frames, seen)) in pair.features.iter().zip(&partner).enumerate() {
                for (t, (feats, seen)) in frames.iter().zip(seen).take(f).enumerate() {
                    let at = j * n + cls + p * f + t;
                    let row = &mut tokens[at * INPUT_DIM..(at + 1) * INPUT_DIM];
                    for (k, o) in row[..MOTION_DIM].iter_mut().enumerate() {
                        *o = (feats[k] - norm.feature_mean[k]) / norm.feature_std[k];
                    }
                    row[MOTION_DIM..].copy_from_slice(seen);
                    pos_ids[at] = t as u32;
                    kind_ids[at] = p as u32;
                }
            }
            let v = cls + 2 * f;
            pool[j * n..j * n + v].fill(1.0 / v as f32);
            for (p, w) in pool_person.iter_mut().enumerate() {
                w[j * n + cls + p * f..j * n + cls + (p + 1) * f].fill(1.0 / f.max(1) as f32);
            }
            valid.push(v as u32);
        }
        let dev = &self.dev;
        Batch {
            tokens: dev.tensor(&[b, n, INPUT_DIM], &tokens),
            pos_ids: dev.ids(&pos_ids),
            kind_ids: dev.ids(&kind_ids),
            valid: dev.ids(&valid),
            pool: dev.tensor(&[b, n, 1], &pool),
            pool_person: pool_person.map(|w| dev.tensor(&[b, n, 1], &w)),
        }
    }

    fn lin(&self, tape: &Tape, v: &[Var], l: Linear, x: &Var) -> Var {
        tape.linear(x, &v[l.w], Some(&v[l.b]))
    }

    fn norm(&self, tape: &Tape, v: &[Var], n: LayerNorm, x: &Var) -> Var {
        tape.layer_norm(x, Some((&v[n.g], &v[n.b])), LN_EPS)
    }

    /// Pre-norm transformer layers over the batch; returns (pooled features [B, D], logits
    /// [B, outputs]). The features are the average of the final tokens (the CLS token's output
    /// for `consistency`).
    pub fn forward(&self, tape: &Tape, v: &[Var], batch: &Batch) -> (Var, Var) {
        let shape = batch.tokens.shape();
        let (b, n, d) = (shape[0], shape[1], self.cfg.d);
        let x = self.lin(tape, v, self.input, &tape.constant(&batch.tokens));
        let pos = tape.gather_rows(&v[self.pos], &batch.pos_ids);
        let kind = tape.gather_rows(&v[self.token_kind], &batch.kind_ids);
        let mut h = tape.add(&x, &tape.reshape(&tape.add(&pos, &kind), &[b, n, d]));
        for l in &self.layers {
            let y = self.norm(tape, v, l.norm1, &h);
            let a = tape.attention(&self.lin(tape, v, l.q, &y), &self.lin(tape, v, l.k, &y), &self.lin(tape, v, l.v, &y), &batch.valid, self.cfg.heads);
            h = tape.add(&h, &self.lin(tape, v, l.out, &a));
            let y = self.norm(tape, v, l.norm2, &h);
            h = tape.add(&h, &self.lin(tape, v, l.ff2, &tape.gelu(&self.lin(tape, v, l.ff1, &y))));
        }
        let h = self.norm(tape, v, self.final_norm, &h);
        let mean_with = |w: &Tensor| tape.sum(&tape.mul(&h, &tape.constant(w)), 1);
        if self.kind == Kind::Role {
            // [B, 2, D] -> one score per person -> [B, 2].
            let persons = tape.concat(&[&mean_with(&batch.pool_person[0]), &mean_with(&batch.pool_person[1])], 1);
            let logits = tape.reshape(&self.lin(tape, v, self.head, &persons), &[b, 2]);
            return (tape.reshape(&mean_with(&batch.pool), &[b, d]), logits);
        }
        let pooled = if self.kind.uses_cls() { tape.slice(&h, 1, 0, 1) } else { mean_with(&batch.pool) };
        let pooled = tape.reshape(&pooled, &[b, d]);
        let logits = self.lin(tape, v, self.head, &pooled);
        (pooled, logits)
    }

    /// Logits and pooled features of every pair, in batches of `batch` (no gradients).
    pub fn infer(&self, pairs: &[&Generated], norm: &Norm, batch: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let (mut logits, mut feats) = (Vec::with_capacity(pairs.len()), Vec::with_capacity(pairs.len()));
        for chunk in pairs.chunks(batch.max(1)) {
            let tape = Tape::no_grad(&self.dev);
            let v = self.params.bind(&tape);
            let (f, l) = self.forward(&tape, &v, &self.batch(chunk, norm));
            let (f, l) = (f.value().to_vec(), l.value().to_vec());
            logits.extend(l.chunks(self.kind.outputs()).map(<[f32]>::to_vec));
            feats.extend(f.chunks(self.cfg.d).map(<[f32]>::to_vec));
        }
        (logits, feats)
    }

    /// The metadata saved with the weights: what [`Evaluator::load`] checks.
    pub fn metadata(&self, dataset: &str, norm: &Norm) -> Result<Metadata> {
        Ok(Metadata::from([
            ("format".to_string(), FORMAT.to_string()),
            ("kind".to_string(), self.kind.name().to_string()),
            ("config".to_string(), serde_json::to_string(&self.cfg)?),
            ("dataset".to_string(), dataset.to_string()),
            ("norm".to_string(), serde_json::to_string(norm)?),
        ]))
    }

    /// Loads an evaluator (a run folder, a ckpt folder or its model.safetensors) trained on the
    /// data set with hash `dataset`; returns it with the data set's normalisation and the
    /// checkpoint's metadata.
    pub fn load(dev: &Device, path: &Path, dataset: &str) -> Result<(Evaluator, Norm, Metadata)> {
        let paths = checkpoint::resolve_checkpoint(path)?;
        let file = checkpoint::read_safetensors(&paths.model)?;
        let name = paths.model.display().to_string();
        let (kind, cfg) = Evaluator::check_meta(&file.metadata, &name)?;
        let meta = &file.metadata;
        match meta.get("dataset") {
            Some(h) if h == dataset => {}
            Some(h) => bail!("{name}: this evaluator was trained on data set {h}, not on the data set given (hash {dataset}); train one on it with `engine-cli train-evaluator`"),
            None => bail!("{name}: the metadata does not name the data set it was trained on"),
        }
        let norm: Norm = serde_json::from_str(meta.get("norm").map_or("", String::as_str)).with_context(|| format!("{name}: metadata 'norm' is missing or invalid"))?;
        let e = Evaluator::build(dev, kind, &cfg);
        file.load_into(dev, &e.params.named(), false).with_context(|| name.clone())?;
        Ok((e, norm, file.metadata))
    }

    /// The kind and config of an evaluator checkpoint's metadata (`name` for messages).
    pub fn check_meta(meta: &Metadata, name: &str) -> Result<(Kind, EvalConfig)> {
        if meta.get("format").map(String::as_str) != Some(FORMAT) {
            bail!("{name}: not a duet evaluator checkpoint (metadata format is not {FORMAT})");
        }
        let kind: Kind = meta.get("kind").map_or("", String::as_str).parse().with_context(|| format!("{name}: metadata 'kind'"))?;
        let cfg: EvalConfig = serde_json::from_str(meta.get("config").map_or("", String::as_str)).with_context(|| format!("{name}: metadata 'config' is missing or invalid"))?;
        Ok((kind, cfg))
    }
}

/// Softmax of one row of logits.
pub fn softmax(logits: &[f32]) -> Vec<f64> {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let e: Vec<f64> = logits.iter().map(|&l| (l as f64 - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

/// Index of the largest logit.
pub fn argmax(logits: &[f32]) -> usize {
    logits.iter().enumerate().fold((0, f32::NEG_INFINITY), |best, (i, &l)| if l > best.1 { (i, l) } else { best }).0
}
