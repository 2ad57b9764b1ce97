//! DDPM as DESIGN.md writes it ("Diffusion, precisely"): T = 1000, betas linear 1e-4..0.02,
//! fixed small posterior variance, one t per interaction shared by both persons, no clipping of
//! x_0. The network predicts the noise (eq. 4) or, for configs narrower than the features, x_0
//! ([`Target`]); the samplers take either. The training loss and the DDPM / DDIM samplers with
//! optional classifier-free guidance. The sampler's state stays on the device: noise comes from
//! the device RNG inside `sampler_update`, nothing is read back until the end.

use crate::denoiser::{repeat_per_person, Denoiser, Masks, Prepared, SplitMix, Target, TextBatch, TextContext, MOTION_DIM, STATE_DIM};
use engine::ops::ddpm::{Schedule, Update};
use engine::ops::rng::row_seeds;
use engine::{Device, Tape, Tensor, Var};

pub const STEPS: usize = 1000;

/// Rows of the stylization product a sampler computes at once (steps × texts), and the most
/// steps it covers: enough rows for a compute-bound product, little memory (sampling 16
/// interactions, 32 texts, that product took 2.7-2.9% of the step in 128 rows, 2.3-2.5% in 512
/// and 2.4-2.8% in 1024).
const STYLE_ROWS: usize = 512;
const MAX_STYLE_STEPS: usize = 32;

/// Sampling steps recorded into one GPU submission.
pub const STEPS_PER_SUBMIT: usize = 4;

pub struct Diffusion {
    pub schedule: Schedule,
    /// The schedule's [T, 8] table on the device.
    pub table: Tensor,
}

impl Diffusion {
    pub fn new(dev: &Device) -> Diffusion {
        let schedule = Schedule::linear(STEPS, 1e-4, 0.02);
        let table = dev.schedule_table(&schedule);
        Diffusion { schedule, table }
    }
}

/// Clean data of a batch: normalised motion [2B, F, 263] and state [2B, 4], person 1 of every
/// interaction first, and the valid frames of each of the 2B sequences (B of each for `solo`).
pub struct Clean {
    pub motion: Tensor,
    pub state: Tensor,
    pub lengths: Vec<usize>,
}

/// How the parts of the loss are weighed (README: "Departures from the paper").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    /// The initial state's (placement's) MSE beside the motion's, per person.
    pub state: f32,
    /// The MSE of the frame-to-frame change of the predicted x_0 (x_0 targets only): the
    /// network's x_0 is what the last sampling steps return, and a per-frame error in it is
    /// jitter.
    pub velocity: f32,
    /// The MSE of the root's path in metres (x_0 targets only): where the root is at each frame,
    /// in the person's own starting frame, integrated from its yaw rate and ground velocity as
    /// decoding does. The walk is the sum of ~80 per-frame velocities, so a shortfall of a tenth
    /// in every frame, which the per-value MSE barely sees, moves the start of a pair by a
    /// quarter of a metre.
    pub path: f32,
    /// Mean and std of the yaw-rate and ground-velocity channels (0, 1, 2), which turn their
    /// normalised values back into radians and metres for the path.
    pub root: [(f32, f32); 3],
}

/// Statistics that leave the root channels as they are (for weights without a path term).
pub const ROOT_AS_IS: [(f32, f32); 3] = [(0.0, 1.0); 3];

/// Per-element loss weights: each person's masked MSE over its valid frames' 263 values, plus
/// `w.state` times the MSE of its 4 state values, plus `w.velocity` times the masked MSE of the
/// change between consecutive valid frames, plus `w.path` times the MSE of the root's path
/// (metres) over the valid frames; summed over the `persons` persons of a sample,
/// averaged over samples. The state is weighed on its own: as 4 more values of a mean over
/// ~263·F, the placement of the two persons had almost no part in the loss.
fn loss_weights(dev: &Device, lengths: &[usize], persons: usize, frames: usize, w: LossWeights) -> (Tensor, Tensor, Tensor, Tensor) {
    let b = lengths.len() / persons;
    let mut wm = vec![0f32; lengths.len() * frames];
    let mut ws = vec![0f32; lengths.len()];
    let steps = frames.saturating_sub(1);
    let mut wv = vec![0f32; lengths.len() * steps];
    let mut wp = vec![0f32; lengths.len() * frames];
    for (s, &l) in lengths.iter().enumerate() {
        let l = l.min(frames);
        wm[s * frames..s * frames + l].fill((1.0 / (b as f64 * (l * MOTION_DIM) as f64)) as f32);
        ws[s] = (w.state as f64 / (b as f64 * STATE_DIM as f64)) as f32;
        if l > 1 {
            wv[s * steps..s * steps + l - 1].fill((w.velocity as f64 / (b as f64 * ((l - 1) * MOTION_DIM) as f64)) as f32);
        }
        wp[s * frames..s * frames + l].fill((w.path as f64 / (b as f64 * (l * 2) as f64)) as f32);
    }
    (dev.tensor(&[lengths.len(), frames], &wm), dev.tensor(&[lengths.len(), 1], &ws), dev.tensor(&[lengths.len(), steps], &wv), dev.tensor(&[lengths.len(), frames], &wp))
}

/// The root's path as [S, F, 2] from motion [S, F, 263]: after frame f the root has moved by
/// the sum over frames u <= f of its ground velocity turned by its heading then, the heading
/// being -2 · (the sum of the yaw rates up to u), as `features::root_track` integrates them.
fn root_path(tape: &Tape, motion: &Var, root: &[(f32, f32); 3]) -> Var {
    let (s, f) = (motion.shape()[0], motion.shape()[1]);
    let upper: Vec<f32> = (0..f * f).map(|i| if i / f <= i % f { 1.0 } else { 0.0 }).collect();
    let upper = tape.constant(&tape.device().tensor(&[f, f], &upper));
    // Running sums over frames as one product with a triangle of ones: [S, F] -> [S, F].
    let running = |x: &Var| tape.matmul(x, &upper, false, false, None);
    let channel = |c: usize, a: f32| tape.affine(&tape.reshape(&tape.slice(motion, 2, c, 1), &[s, f]), a * root[c].1, a * root[c].0);
    let heading = running(&channel(0, -2.0));
    let (cos, sin) = (tape.cos(&heading), tape.sin(&heading));
    let (vx, vz) = (channel(1, 1.0), channel(2, 1.0));
    let dx = tape.add(&tape.mul(&cos, &vx), &tape.mul(&sin, &vz));
    let dz = tape.sub(&tape.mul(&cos, &vz), &tape.mul(&sin, &vx));
    tape.concat(&[&tape.reshape(&running(&dx), &[s, f, 1]), &tape.reshape(&running(&dz), &[s, f, 1])], 2)
}

/// The noise of one training step, from the device RNG (streams 2·stream and 2·stream + 1).
pub fn training_noise(dev: &Device, shape_motion: &[usize], seed: u64, stream: u32) -> (Tensor, Tensor) {
    (dev.randn(shape_motion, seed, stream.wrapping_mul(2)), dev.randn(&[shape_motion[0], STATE_DIM], seed, stream.wrapping_mul(2).wrapping_add(1)))
}

/// The network's prediction on the clean batch noised at `t[b]` (shared by both persons of
/// interaction b) with `noise`, and what it should predict (the noise, or x_0): motion, state.
#[allow(clippy::too_many_arguments)]
fn predict<'a>(model: &Denoiser, diff: &Diffusion, tape: &Tape, v: &[Var], prep: &Prepared, x0: &'a Clean, t: &[u32], noise: &'a (Tensor, Tensor), masks: &Masks, text: &TextContext) -> (Var, Var, &'a Tensor, &'a Tensor) {
    let dev = tape.device();
    let ts = dev.ids(&repeat_per_person(t, model.arch.persons()));
    let xt_m = dev.q_sample(&x0.motion, &noise.0, &ts, &diff.table);
    let xt_s = dev.q_sample(&x0.state, &noise.1, &ts, &diff.table);
    let time = tape.constant(&model.time_features(dev, t));
    let (pm, ps) = model.forward(tape, v, prep, &tape.constant(&xt_m), &tape.constant(&xt_s), &time, masks, text);
    let (want_m, want_s) = match model.cfg.target {
        Target::Eps => (&noise.0, &noise.1),
        Target::X0 => (&x0.motion, &x0.state),
    };
    (pm, ps, want_m, want_s)
}

/// Eq. 4: noise the clean batch at `t[b]` (shared by both persons of interaction b) with
/// `noise` and return the masked MSE of the network's prediction of its target (the noise, or
/// x_0), as a [1] variable.
#[allow(clippy::too_many_arguments)]
pub fn loss(model: &Denoiser, diff: &Diffusion, tape: &Tape, v: &[Var], prep: &Prepared, x0: &Clean, t: &[u32], noise: &(Tensor, Tensor), masks: &Masks, text: &TextContext, weights: LossWeights) -> Var {
    let dev = tape.device();
    let (b2, f) = (x0.motion.shape()[0], x0.motion.shape()[1]);
    let (pm, ps, want_m, want_s) = predict(model, diff, tape, v, prep, x0, t, noise, masks, text);
    let (wm, ws, wv, wp) = loss_weights(dev, &x0.lengths, model.arch.persons(), f, weights);
    let want_m = tape.constant(want_m);
    let lm = tape.weighted_mse(&pm, &want_m, &tape.constant(&wm));
    let ps = tape.reshape(&ps, &[b2, 1, STATE_DIM]);
    let ls = tape.weighted_mse(&ps, &tape.constant(&want_s.reshape(&[b2, 1, STATE_DIM])), &tape.constant(&ws));
    let mut loss = tape.add(&lm, &ls);
    if model.cfg.target != Target::X0 {
        return loss;
    }
    if weights.velocity != 0.0 && f >= 2 {
        let change = |x: &Var| tape.sub(&tape.slice(x, 1, 1, f - 1), &tape.slice(x, 1, 0, f - 1));
        loss = tape.add(&loss, &tape.weighted_mse(&change(&pm), &change(&want_m), &tape.constant(&wv)));
    }
    if weights.path != 0.0 {
        loss = tape.add(&loss, &tape.weighted_mse(&root_path(tape, &pm, &weights.root), &root_path(tape, &want_m, &weights.root), &tape.constant(&wp)));
    }
    loss
}

/// The terms of [`loss`] per interaction: a [B] variable whose sum is [`loss`] of the same
/// batch, t and noise. Role labelling compares and picks assignments with it.
#[allow(clippy::too_many_arguments)]
pub fn interaction_losses(model: &Denoiser, diff: &Diffusion, tape: &Tape, v: &[Var], prep: &Prepared, x0: &Clean, t: &[u32], noise: &(Tensor, Tensor), masks: &Masks, text: &TextContext, weights: LossWeights) -> Var {
    let dev = tape.device();
    let (b2, f) = (x0.motion.shape()[0], x0.motion.shape()[1]);
    let b = b2 / 2;
    let (pm, ps, want_m, want_s) = predict(model, diff, tape, v, prep, x0, t, noise, masks, text);
    let (wm, ws, wv, wp) = loss_weights(dev, &x0.lengths, 2, f, weights);
    // Σ w·(pred − want)² over everything but the sequence axis: [2B].
    let per_sequence = |pred: &Var, want: &Var, w: &Tensor| {
        let d = tape.sub(pred, want);
        let n = pred.shape()[1];
        let weighted = tape.mul(&tape.mul(&d, &d), &tape.constant(&w.reshape(&[b2, n, 1])));
        tape.reshape(&tape.sum(&tape.sum(&weighted, 2), 1), &[b2])
    };
    let want_m = tape.constant(want_m);
    let mut seq = tape.add(&per_sequence(&pm, &want_m, &wm), &per_sequence(&tape.reshape(&ps, &[b2, 1, STATE_DIM]), &tape.constant(&want_s.reshape(&[b2, 1, STATE_DIM])), &ws));
    if weights.velocity != 0.0 && model.cfg.target == Target::X0 && f >= 2 {
        let change = |x: &Var| tape.sub(&tape.slice(x, 1, 1, f - 1), &tape.slice(x, 1, 0, f - 1));
        seq = tape.add(&seq, &per_sequence(&change(&pm), &change(&want_m), &wv));
    }
    if weights.path != 0.0 && model.cfg.target == Target::X0 {
        seq = tape.add(&seq, &per_sequence(&root_path(tape, &pm, &weights.root), &root_path(tape, &want_m, &weights.root), &wp));
    }
    // Person 1's sequences come first, then person 2's.
    tape.add(&tape.slice(&seq, 0, 0, b), &tape.slice(&seq, 0, b, b))
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampler {
    /// All T ancestral steps.
    Ddpm,
    /// Deterministic DDIM (eta = 0) on `steps` evenly spaced timesteps.
    Ddim { steps: usize },
}

impl Sampler {
    /// The names `--sampler` accepts.
    pub const NAMES: [&'static str; 2] = ["ddim", "ddpm"];

    /// The sampler of the `--sampler NAME --steps K` flags of `quality` and `eval` (K: DDIM's).
    pub fn from_flags(name: &str, steps: usize) -> anyhow::Result<Sampler> {
        match name {
            "ddpm" => Ok(Sampler::Ddpm),
            "ddim" if (1..=STEPS).contains(&steps) => Ok(Sampler::Ddim { steps }),
            "ddim" => anyhow::bail!("--steps {steps} must be between 1 and {STEPS}"),
            s => anyhow::bail!("unknown --sampler '{s}': use ddim or ddpm"),
        }
    }
}

/// What to sample: one interaction per entry of `lengths`, each of its own number of frames
/// (padded to the longest, and masked).
pub struct Request<'a> {
    /// Feature frames of each interaction.
    pub lengths: &'a [usize],
    pub seed: u64,
    /// Each interaction's index in the whole request, when a large request is sampled in
    /// batches: interaction k's noise depends only on (seed, indices[k]), never on the batch.
    pub indices: &'a [u64],
    pub sampler: Sampler,
    /// Texts as the architecture wants them (2·count, or count for `single`).
    pub text: &'a TextBatch,
    /// Classifier-free guidance at this scale: the unconditional branch (all texts masked) runs
    /// beside the conditional one, as one batch.
    pub guidance: Option<f32>,
    /// Stop after this many steps (tests and benchmarks time or compare a prefix).
    pub stop_after: Option<usize>,
    /// Persons held fixed (reaction generation), or none.
    pub given: Option<&'a Inpaint>,
}

/// Persons held fixed while the others are generated (`sample --given`): the inpainting form of
/// DDPM sampling. After every step the held rows of x_t are replaced by their forward-diffused
/// value q(x_t | x_0) with fresh noise, and at the end by x_0 itself; only the motion is held, the
/// initial states of both persons are generated (the placement of the given person in the pair's
/// frame is the model's to choose; `sample` moves the result back to the given clip's own).
pub struct Inpaint {
    /// Normalised x_0 [2B, F, 263] of the held rows (anything elsewhere).
    pub motion: Tensor,
    /// [2B, F, 1]: 1 on the valid frames of the held rows, 0 elsewhere.
    pub held: Tensor,
    /// 1 − held.
    pub free: Tensor,
    /// Passes per step (RePaint's resampling): after each but the last, the step's result is
    /// noised back to the step's t and the step is taken again, so the generated person can
    /// follow the held one. 1: plain inpainting.
    pub passes: usize,
}

/// The most `Inpaint::passes` the noise streams leave room for.
pub const MAX_PASSES: usize = 16;

impl Inpaint {
    /// Rows `held_rows` of the [2B, F, 263] normalised motion `motion` held over their first
    /// `lengths[row]` frames.
    pub fn new(dev: &Device, motion: Tensor, held_rows: &[bool], lengths: &[usize], passes: usize) -> Inpaint {
        let f = motion.shape()[1];
        assert!(held_rows.len() == motion.shape()[0] && lengths.len() == held_rows.len(), "Inpaint: one flag and one length per sequence");
        assert!((1..=MAX_PASSES).contains(&passes), "Inpaint: passes must be 1..={MAX_PASSES}");
        let held: Vec<f32> = held_rows.iter().zip(lengths).flat_map(|(&h, &l)| (0..f).map(move |j| (h && j < l) as u32 as f32)).collect();
        let free: Vec<f32> = held.iter().map(|h| 1.0 - h).collect();
        Inpaint { motion, held: dev.tensor(&[held_rows.len(), f, 1], &held), free: dev.tensor(&[held_rows.len(), f, 1], &free), passes }
    }

    /// `x` with the held rows replaced by q(x_t | x_0) at `ab` = ᾱ_t (x_0 itself at ᾱ = 1): an
    /// exact select, x·free + target·held.
    fn hold(&self, dev: &Device, x: &Tensor, ab: f64, seeds: &engine::Ids, stream: u32) -> Tensor {
        let target = if ab >= 1.0 {
            self.motion.clone()
        } else {
            let noise = dev.randn_rows(self.motion.shape(), seeds, stream);
            dev.add(&dev.scale(&self.motion, ab.sqrt() as f32), &dev.scale(&noise, (1.0 - ab).sqrt() as f32))
        };
        dev.add(&dev.mul(x, &self.free), &dev.mul(&target, &self.held))
    }
}

/// Noise streams of the inpainting passes, after those of plain sampling (0 .. 2 + 2T): for
/// step t and pass r, `k` = 0, 1 the DDPM noise of motion and state (pass 0 uses plain
/// sampling's own, so one pass with nothing held is plain sampling), 2 the held rows' q noise,
/// 3, 4 the noise that takes motion and state back to t; 5 (at the first t) the held rows' x_T.
fn pass_stream(t: usize, pass: usize, k: u32) -> u32 {
    (2 + 2 * STEPS + 8 * (t * MAX_PASSES + pass)) as u32 + k
}

impl Request<'_> {
    /// Frames of the batch: the longest interaction's.
    pub fn frames(&self) -> usize {
        self.lengths.iter().copied().max().unwrap_or(0)
    }
}

/// The noise seed of person `person` (0, 1) of interaction `index` of a request under `seed`.
pub fn noise_seed(seed: u64, index: u64, person: u64) -> u64 {
    SplitMix::derive(seed, 5, 2 * index + person).next_u64()
}

/// The timesteps a sampler visits, from high to low.
pub fn timesteps(sampler: Sampler) -> Vec<usize> {
    match sampler {
        Sampler::Ddpm => (0..STEPS).rev().collect(),
        Sampler::Ddim { steps } => {
            let k = steps.clamp(1, STEPS);
            let mut ts: Vec<usize> = (0..k).map(|i| (i * STEPS) / k).collect();
            ts.dedup();
            ts.reverse();
            ts
        }
    }
}

/// Runs the sampler; `progress(done, total)` is called after each step is recorded (on the GPU
/// the work is submitted but not awaited). Returns normalised motion [2B, F, 263] and state [2B, 4]
/// ([B, ..] for `solo`).
pub fn sample(model: &Denoiser, diff: &Diffusion, req: &Request, progress: impl FnMut(usize, usize)) -> (Tensor, Tensor) {
    let dev = model.device();
    let tape = Tape::no_grad(dev);
    let v = model.params.bind(&tape);
    let prep = model.prepare(&tape, &v);
    let count = req.lengths.len();
    let per = model.arch.texts_per_pair();
    assert_eq!(req.text.lengths.len(), count * per, "sample: {} texts for {count} interactions", req.text.lengths.len());
    let frames = req.frames();
    // With guidance both branches run as one batch of 2·count interactions laid out per person
    // (and per text group): [conditional, unconditional], the layout `sampler_update` reads.
    let branches = if req.guidance.is_some() { 2 } else { 1 };
    let both;
    let text = if branches == 2 {
        both = with_unconditional(dev, req.text, per, count);
        &both
    } else {
        req.text
    };
    let text = model.encode_text(&tape, &v, text);
    let persons = model.arch.persons();
    let seq_lengths: Vec<usize> = (0..persons * branches).flat_map(|_| req.lengths.iter().copied()).collect();
    let masks = model.masks(dev, &seq_lengths, frames);
    // Person p's rows of x, once per branch.
    let duplicate = (branches == 2).then(|| dev.ids(&(0..persons * branches * count).map(|r| ((r / (branches * count)) * count + r % count) as u32).collect::<Vec<_>>()));
    let branch_rows = |x: &Tensor| match &duplicate {
        Some(ids) => {
            let width = x.numel() / x.shape()[0];
            let mut shape = x.shape().to_vec();
            shape[0] *= 2;
            dev.gather_rows(&x.reshape(&[x.shape()[0], width]), ids).reshape(&shape)
        }
        None => x.clone(),
    };
    // The stylization inputs of STYLE_ROWS / S steps at a time, in one product (see
    // `styles_of_steps`); the timestep features of every step gathered once (no upload in the loop).
    let order = timesteps(req.sampler);
    let texts = text.emb.shape()[0];
    let chunk = (STYLE_ROWS / texts).clamp(1, MAX_STYLE_STEPS);
    let times = tape.constant(&dev.gather_rows(model.time_table(), &dev.ids(&order.iter().map(|&t| t as u32).collect::<Vec<_>>())));
    let mut position = vec![0; STEPS];
    for (i, &t) in order.iter().enumerate() {
        position[t] = i;
    }
    let styles: std::cell::RefCell<Option<(usize, Vec<Var>)>> = Default::default();
    let predict = |xm: &Tensor, xs: &Tensor, t: usize| -> (Tensor, Tensor) {
        let (k, c) = (position[t] / chunk, position[t] % chunk);
        let mut cached = styles.borrow_mut();
        if cached.as_ref().is_none_or(|(at, _)| *at != k) {
            let steps = tape.slice(&times, 0, k * chunk, chunk.min(order.len() - k * chunk));
            *cached = Some((k, model.styles_of_steps(&tape, &v, &prep, &steps, &text)));
        }
        let style = model.step_styles(&tape, &cached.as_ref().unwrap().1, c, texts);
        let (m, s) = model.forward_styled(&tape, &v, &prep, &tape.constant(&branch_rows(xm)), &tape.constant(&branch_rows(xs)), &style, &masks, &text);
        (m.value().clone(), s.value().clone())
    };
    assert_eq!(req.indices.len(), count, "sample: {} noise indices for {count} interactions", req.indices.len());
    let seeds: Vec<u64> = (0..persons as u64).flat_map(|p| req.indices.iter().map(move |&i| noise_seed(req.seed, i, p))).collect();
    run_sampler(dev, diff, &seeds, persons, frames, req.sampler, model.cfg.target, req.guidance, req.stop_after, req.given, predict, progress)
}

/// `text` ([groups·count] texts, group-major) with an all-masked copy of each group after it:
/// [groups, 2, count] texts, the unconditional branch of classifier-free guidance. The masked
/// texts keep the token length so that both branches form one batch; with no valid token their
/// values never count.
fn with_unconditional(dev: &Device, text: &TextBatch, groups: usize, count: usize) -> TextBatch {
    let (l, width) = (text.tokens.shape()[1], text.tokens.shape()[2]);
    let masked = dev.zeros(&[count, l, width]);
    let parts: Vec<Tensor> = (0..groups).flat_map(|g| [dev.slice(&text.tokens, 0, g * count, count), masked.clone()]).collect();
    let lengths = (0..groups).flat_map(|g| text.lengths[g * count..(g + 1) * count].iter().copied().chain(std::iter::repeat_n(0, count))).collect();
    TextBatch { tokens: dev.concat(&parts.iter().collect::<Vec<_>>(), 0), lengths }
}

/// The sampling loop around any predictor `predict(x_motion, x_state, t)` of `target` for one
/// sequence per noise seed (see [`noise_seed`]), `persons` per sample (2, or 1 for `solo`): x_T from the device RNG (streams 0 and 1), then
/// DDPM steps (noise streams 2 + 2t and 3 + 2t) or DDIM steps, holding the rows of `given` fixed.
/// With `guidance` the predictor returns both branches, [person, conditional | unconditional,
/// sequences/persons, ..], mixed as p_u + s (p_c - p_u) inside the update. Frame j of a sequence draws
/// the same noise whatever the padding, the batch size or the other sequences.
#[allow(clippy::too_many_arguments)]
pub fn run_sampler(dev: &Device, diff: &Diffusion, seeds: &[u64], persons: usize, frames: usize, sampler: Sampler, target: Target, guidance: Option<f32>, stop_after: Option<usize>, given: Option<&Inpaint>, predict: impl Fn(&Tensor, &Tensor, usize) -> (Tensor, Tensor), mut progress: impl FnMut(usize, usize)) -> (Tensor, Tensor) {
    let seqs = seeds.len();
    let seeds = row_seeds(dev, seeds);
    let mut xm = dev.randn_rows(&[seqs, frames, MOTION_DIM], &seeds, 0);
    let mut xs = dev.randn_rows(&[seqs, STATE_DIM], &seeds, 1);
    let ts = timesteps(sampler);
    let run = stop_after.unwrap_or(ts.len()).min(ts.len());
    let abar = |t: Option<usize>| t.map_or(1.0, |t| diff.schedule.alphas_cumprod[t]);
    // a x + b y for two tensors of one shape.
    let mix = |x: &Tensor, a: f32, y: &Tensor, b: f32| dev.add(&dev.scale(x, a), &dev.scale(y, b));
    if let Some(g) = given {
        xm = g.hold(dev, &xm, abar(ts.first().copied()), &seeds, pass_stream(ts[0], 0, 5));
    }
    let passes = given.map_or(1, |g| g.passes);
    let branches = if guidance.is_some() { 2 } else { 1 };
    for (i, &t) in ts.iter().take(run).enumerate() {
        let prev = ts.get(i + 1).copied();
        let (a, b, sigma) = step_coefficients(&diff.schedule, sampler, t, prev, target);
        // p_u + s (p_c - p_u) = s p_c + (1 - s) p_u, the same for either target (both are linear in x_t's noise).
        let w = guidance.map_or([b, 0.0], |s| [b * s as f64, b * (1.0 - s as f64)]).map(|w| w as f32);
        for pass in 0..passes {
            let (pm, ps) = predict(&xm, &xs, t);
            let (sm, ss) = if pass == 0 { (2 + 2 * t as u32, 3 + 2 * t as u32) } else { (pass_stream(t, pass, 0), pass_stream(t, pass, 1)) };
            let update = |stream: u32| Update { a: a as f32, w, sigma: sigma as f32, stream };
            xm = dev.sampler_update(&xm, &pm, branches, persons, update(sm), &seeds);
            xs = dev.sampler_update(&xs, &ps, branches, persons, update(ss), &seeds);
            let Some(g) = given else { continue };
            // The step reached `prev` (None: x_0, after t = 0 or DDIM's last step).
            xm = g.hold(dev, &xm, abar(prev), &seeds, pass_stream(t, pass, 2));
            if pass + 1 < passes {
                // Back to t: x_t = sqrt(abar_t / abar_prev) x_prev + sqrt(1 - abar_t / abar_prev) noise.
                let ratio = abar(Some(t)) / abar(prev);
                let (a, b) = (ratio.sqrt() as f32, (1.0 - ratio).sqrt() as f32);
                xm = mix(&xm, a, &dev.randn_rows(xm.shape(), &seeds, pass_stream(t, pass, 3)), b);
                xs = mix(&xs, a, &dev.randn_rows(xs.shape(), &seeds, pass_stream(t, pass, 4)), b);
            }
        }
        // Several steps per submit: the GPU runs them while the next ones are recorded.
        if (i + 1) % STEPS_PER_SUBMIT == 0 {
            dev.flush();
        }
        progress(i + 1, run);
    }
    (xm, xs)
}

/// One sampler step from t to `prev` (None: to x_0) as x_prev = a x_t + b p + sigma z, p the
/// prediction of `target`, z standard normal:
/// DDPM: x_prev = (x_t - b_t / sqrt(1 - abar_t) eps) / sqrt(a_t) + sigma_t z (sigma_t the fixed
/// small variance, 0 at t = 0), with eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t) for x0;
/// DDIM: see [`ddim_coefficients`] (sigma 0).
pub fn step_coefficients(s: &Schedule, sampler: Sampler, t: usize, prev: Option<usize>, target: Target) -> (f64, f64, f64) {
    match sampler {
        Sampler::Ddim { .. } => {
            let (a, b) = ddim_coefficients(s, t, prev, target);
            (a, b, 0.0)
        }
        Sampler::Ddpm => {
            let (beta, ab) = (s.betas[t], s.alphas_cumprod[t]);
            let ab_prev = if t == 0 { 1.0 } else { s.alphas_cumprod[t - 1] };
            let sigma = (beta * (1.0 - ab_prev) / (1.0 - ab)).sqrt();
            let (c2, c3) = (beta / (1.0 - ab).sqrt(), 1.0 / (1.0 - beta).sqrt());
            match target {
                Target::Eps => (c3, -c3 * c2, sigma),
                Target::X0 => (c3 * (1.0 - c2 / (1.0 - ab).sqrt()), c3 * c2 * ab.sqrt() / (1.0 - ab).sqrt(), sigma),
            }
        }
    }
}

/// DDIM (eta = 0) from t to `prev` (None: to x_0) as x_prev = a x_t + b p, p the prediction of
/// `target`: x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps, where
/// eps: x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t);
/// x0:  eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t).
pub fn ddim_coefficients(s: &Schedule, t: usize, prev: Option<usize>, target: Target) -> (f64, f64) {
    let ab = s.alphas_cumprod[t];
    let ab_prev = prev.map_or(1.0, |p| s.alphas_cumprod[p]);
    let (a, b) = match target {
        Target::Eps => {
            let a = (ab_prev / ab).sqrt();
            (a, (1.0 - ab_prev).sqrt() - a * (1.0 - ab).sqrt())
        }
        Target::X0 => {
            let a = ((1.0 - ab_prev) / (1.0 - ab)).sqrt();
            (a, ab_prev.sqrt() - a * ab.sqrt())
        }
    };
    (a, b)
}
