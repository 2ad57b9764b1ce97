//! `engine-cli sample`: generate interactions from a trained checkpoint and write them as the
//! data set layout (`features.npy`, `state.npy`, `joints.npy`), one BVH per person and a GIF
//! preview captioned with the texts. joints.npy and the BVH files hold the same rigid skeleton
//! fitted to the decoded positions ([`bvh::rigid_fit`]: constant bone lengths); the decoded
//! positions themselves are in `joints_raw.npy`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::checkpoint;
use engine::{Backend, Device};

use crate::denoiser::{Arch, Denoiser, MOTION_DIM, STATE_DIM};
use crate::diffusion::{self, Diffusion, Request, Sampler, STEPS};
use crate::motion::dataset::{self, SampleMeta};
use crate::motion::features::{self, FeatureFrame};
use crate::motion::normalize::Norm;
use crate::motion::npy::{self, Array};
use crate::motion::skeleton::{Pose, NUM_JOINTS};
use crate::motion::{bounds, bvh, render, synth};
use crate::text::{SentenceFeatures, TextEncoder};
use crate::train::{self, text_batch};

#[derive(Args, Clone, Debug)]
pub struct SampleArgs {
    /// A run folder (its latest checkpoint), a ckpt-STEP folder or a model.safetensors file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// One text for both persons (symmetric actions, and the `single` architecture).
    #[arg(long)]
    pub text: Option<String>,
    /// The actor's text (person --actor-person); needs --receiver.
    #[arg(long)]
    pub actor: Option<String>,
    /// The receiver's text (the other person); needs --actor.
    #[arg(long)]
    pub receiver: Option<String>,
    /// Which person acts, 1 or 2 (default 1); with --actor and --receiver only.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub actor_person: Option<u8>,
    /// Feature frames per person (at 20 fps).
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Interactions to sample as one batch.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// DDPM (all 1000 steps) or DDIM (deterministic, --steps).
    #[arg(long, default_value = "ddpm", value_parser = crate::diffusion::Sampler::NAMES)]
    pub sampler: String,
    /// Denoising steps: 1000 for ddpm; any count up to 1000 for ddim (default 50).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Classifier-free guidance scale (needs a checkpoint trained with --cond-drop > 0).
    #[arg(long)]
    pub guidance: Option<f32>,
    /// Output folder (one sample-NNN folder per interaction when --count > 1).
    #[arg(long)]
    pub out: PathBuf,
    /// Where the models run.
    #[arg(long, default_value = "cpu", value_parser = engine::Backend::NAMES)]
    pub backend: String,
    /// Folder of the MiniLM text encoder.
    #[arg(long)]
    pub text_model: Option<PathBuf>,
}

/// A checkpoint's model on `dev`, with the normalisation and condition-drop rate it was trained with.
pub fn load_model(dev: &Device, path: &Path) -> Result<(Denoiser, Norm, f32)> {
    let paths = checkpoint::resolve_checkpoint(path)?;
    let file = checkpoint::read_safetensors(&paths.model)?;
    let name = paths.model.display().to_string();
    train::check_format(&file.metadata, &name)?;
    let (cfg, arch) = Denoiser::check_meta(&file.metadata).with_context(|| name.clone())?;
    let model = Denoiser::build(dev, &cfg, arch);
    file.load_into(dev, &model.params.named(), false)?;
    let norm: Norm = serde_json::from_str(file.metadata.get("norm").map_or("", |s| s.as_str())).with_context(|| format!("{name}: metadata 'norm' is missing or invalid"))?;
    let cond_drop: f32 = file.metadata.get("cond_drop").and_then(|s| s.parse().ok()).ok_or_else(|| anyhow!("{name}: metadata 'cond_drop' is missing"))?;
    Ok((model, norm, cond_drop))
}

/// The texts of each person from the flags.
fn texts(args: &SampleArgs, arch: Arch) -> Result<[String; 2]> {
    if args.actor_person.is_some() && args.actor.is_none() {
        bail!("--actor-person names who says the --actor text: give --actor and --receiver with it");
    }
    let pair = match (&args.text, &args.actor, &args.receiver) {
        (Some(t), None, None) => [t.clone(), t.clone()],
        (None, Some(a), Some(r)) if arch == Arch::Single => bail!("the checkpoint is a `single` model, which has no role control: give one --text instead of --actor '{a}' --receiver '{r}'"),
        (None, Some(a), Some(r)) if args.actor_person == Some(2) => [r.clone(), a.clone()],
        (None, Some(a), Some(r)) => [a.clone(), r.clone()],
        (None, Some(_), None) | (None, None, Some(_)) => bail!("--actor and --receiver go together"),
        (None, None, None) => bail!("give --text, or --actor and --receiver"),
        _ => bail!("give either --text or --actor/--receiver, not both"),
    };
    if pair.iter().any(|t| t.trim().is_empty()) {
        bail!("the text must not be empty");
    }
    Ok(pair)
}

pub fn run(args: SampleArgs) -> Result<()> {
    let backend: Backend = args.backend.parse().map_err(|e| anyhow!("--backend: {e}"))?;
    let sampler = match (args.sampler.as_str(), args.steps) {
        ("ddpm", None | Some(STEPS)) => Sampler::Ddpm,
        ("ddpm", Some(s)) => bail!("--sampler ddpm runs all {STEPS} steps (got --steps {s}); use --sampler ddim for fewer"),
        ("ddim", s) => match s.unwrap_or(50) {
            s @ 1..=STEPS => Sampler::Ddim { steps: s },
            s => bail!("--steps {s} must be between 1 and {STEPS}"),
        },
        (s, _) => bail!("unknown --sampler '{s}': use ddpm or ddim"),
    };
    if args.count == 0 {
        bail!("--count must be at least 1");
    }
    let dev = Device::open(backend)?;
    let (model, norm, cond_drop) = load_model(&dev, &args.checkpoint)?;
    if args.frames == 0 || args.frames > model.cfg.max_frames {
        bail!("--frames {} must be between 1 and the model's maximum of {}", args.frames, model.cfg.max_frames);
    }
    if let Some(g) = args.guidance {
        if cond_drop <= 0.0 {
            bail!("--guidance needs a checkpoint trained with --cond-drop > 0; {} was trained with --cond-drop 0", args.checkpoint.display());
        }
        if !g.is_finite() {
            bail!("--guidance {g} is not a number");
        }
    }
    let pair = texts(&args, model.arch)?;

    let encoder = TextEncoder::load(&args.text_model.clone().unwrap_or_else(train::default_text_model), &Device::cpu())?;
    let wanted: Vec<&str> = if model.arch == Arch::Single { vec![&pair[0]] } else { vec![&pair[0], &pair[1]] };
    let enc = encoder.encode(&wanted)?;
    let feats: Vec<SentenceFeatures> = enc.token_rows().into_iter().zip(enc.lengths.iter()).zip(enc.pooled).map(|((tokens, &len), pooled)| SentenceFeatures { tokens, len, pooled }).collect();
    let texts: Vec<&SentenceFeatures> = feats.iter().collect();
    let items: Vec<Wanted> = (0..args.count).map(|_| Wanted { texts: texts.clone(), frames: args.frames }).collect();
    let diff = Diffusion::new(&dev);
    // As many interactions per sampler run as the device's binding limit allows; the results
    // do not depend on the split.
    let text_len = enc.lengths.iter().copied().max().unwrap_or(0);
    let fits = model.max_batch(&dev, args.frames, text_len);
    if fits == 0 {
        model.check_batch(&dev, 1, args.frames, text_len, "--count")?;
    }
    let opts = Options { seed: args.seed, sampler, guidance: args.guidance, batch: args.count.min(fits.max(1)) };

    let start = Instant::now();
    let out = generate(&model, &diff, &norm, &items, &opts)?;
    let total = diffusion::timesteps(sampler).len();
    println!("sampled {} interaction(s) of {} frames with {} steps in {:.1} s on {}", args.count, args.frames, total, start.elapsed().as_secs_f64(), dev.describe());
    for (k, g) in out.iter().enumerate() {
        let dir = if args.count == 1 { args.out.clone() } else { args.out.join(format!("sample-{k:03}")) };
        let actor = args.actor.is_some().then(|| args.actor_person.unwrap_or(1) - 1);
        write_sample(&dir, g, k, &pair, actor)?;
        println!("wrote {}", dir.display());
    }
    Ok(())
}

/// One interaction to generate: its texts as the architecture wants them (person 1's, person
/// 2's; one for `single`) and its feature frames.
pub struct Wanted<'a> {
    pub texts: Vec<&'a SentenceFeatures>,
    pub frames: usize,
}

/// The sampling flags of the commands that generate test items (`quality`, `eval`).
#[derive(Args, Clone, Debug)]
pub struct GenerationArgs {
    /// DDIM (deterministic, --steps) or DDPM (all 1000 steps, the paper's setting).
    #[arg(long, default_value = "ddim", value_parser = crate::diffusion::Sampler::NAMES)]
    pub sampler: String,
    /// DDIM steps.
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// Classifier-free guidance scale (a checkpoint trained with --cond-drop > 0).
    #[arg(long)]
    pub guidance: Option<f32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Interactions per sampler run.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Where the models run.
    #[arg(long, default_value = "cpu", value_parser = engine::Backend::NAMES)]
    pub backend: String,
    /// Folder of the MiniLM text encoder.
    #[arg(long)]
    pub text_model: Option<PathBuf>,
}

impl GenerationArgs {
    /// DDIM with `steps` steps and `batch` interactions per run, on the CPU, seed 0, no guidance.
    pub fn ddim(steps: usize, batch: usize) -> GenerationArgs {
        GenerationArgs { sampler: "ddim".into(), steps, guidance: None, seed: 0, batch, backend: "cpu".into(), text_model: None }
    }

    /// The backend and the sampler the flags name.
    pub fn resolve(&self) -> Result<(Backend, Sampler)> {
        if self.batch == 0 {
            bail!("--batch must be at least 1");
        }
        let backend: Backend = self.backend.parse().map_err(|e| anyhow!("--backend: {e}"))?;
        Ok((backend, Sampler::from_flags(&self.sampler, self.steps)?))
    }

    /// The text encoder of --text-model (or the default one), on the CPU.
    pub fn text_encoder(&self) -> Result<TextEncoder> {
        Ok(TextEncoder::load(&self.text_model.clone().unwrap_or_else(train::default_text_model), &Device::cpu())?)
    }
}

/// How to sample.
pub struct Options {
    pub seed: u64,
    pub sampler: Sampler,
    /// Classifier-free guidance scale.
    pub guidance: Option<f32>,
    /// Interactions per sampler run; the results do not depend on it.
    pub batch: usize,
}

/// One generated interaction, denormalised: per person its feature frames and initial state.
#[derive(Clone)]
pub struct Generated {
    pub features: [Vec<FeatureFrame>; 2],
    pub state: [[f32; STATE_DIM]; 2],
}

impl Generated {
    /// Joint positions of both persons as the features give them (bone lengths not enforced).
    pub fn raw_joints(&self) -> [Vec<Pose>; 2] {
        std::array::from_fn(|p| features::decode(&self.features[p], &self.state[p]))
    }
}

/// Samples every wanted interaction (interaction k's noise depends only on (seed, k)), in
/// batches of `opts.batch`, with a progress bar over all steps.
pub fn generate(model: &Denoiser, diff: &Diffusion, norm: &Norm, items: &[Wanted], opts: &Options) -> Result<Vec<Generated>> {
    let dev = model.device();
    let per = model.arch.texts_per_pair();
    let steps = diffusion::timesteps(opts.sampler).len();
    let batches = items.len().div_ceil(opts.batch.max(1));
    let bar = indicatif::ProgressBar::new((steps * batches) as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("sample {bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let mut out = Vec::with_capacity(items.len());
    for (bi, chunk) in items.chunks(opts.batch.max(1)).enumerate() {
        assert!(chunk.iter().all(|w| w.texts.len() == per), "generate: each interaction needs {per} texts");
        // Text k of every interaction, person 1 first.
        let per_seq: Vec<Option<&SentenceFeatures>> = (0..per).flat_map(|k| chunk.iter().map(move |w| Some(w.texts[k]))).collect();
        let text = text_batch(dev, &per_seq);
        let empty = text_batch(dev, &vec![None; per_seq.len()]);
        let lengths: Vec<usize> = chunk.iter().map(|w| w.frames).collect();
        let first = (bi * opts.batch.max(1)) as u64;
        let req = Request { lengths: &lengths, seed: opts.seed, first, sampler: opts.sampler, text: &text, guidance: opts.guidance.map(|g| (g, &empty)), stop_after: None };
        let (xm, xs) = diffusion::sample(model, diff, &req, |done, _| bar.set_position((bi * steps + done) as u64));
        let (motion, state) = (xm.to_vec(), xs.to_vec());
        let f = req.frames();
        let n = chunk.len();
        for (k, w) in chunk.iter().enumerate() {
            let person = |p: usize| -> (Vec<FeatureFrame>, [f32; STATE_DIM]) {
                let s = p * n + k;
                let frames = (0..w.frames).map(|t| std::array::from_fn(|i| motion[(s * f + t) * MOTION_DIM + i] * norm.feature_std[i] + norm.feature_mean[i])).collect();
                (frames, std::array::from_fn(|i| state[s * STATE_DIM + i] * norm.state_std[i] + norm.state_mean[i]))
            };
            let ((f1, s1), (f2, s2)) = (person(0), person(1));
            if f1.iter().chain(&f2).flatten().chain(&s1).chain(&s2).any(|v| !v.is_finite()) {
                bar.abandon();
                bail!("interaction {} of the sample contains NaN or infinite values: the checkpoint is probably broken", first as usize + k);
            }
            out.push(Generated { features: [f1, f2], state: [s1, s2] });
        }
    }
    bar.finish_and_clear();
    Ok(out)
}

/// Writes one generated interaction's files into `dir`.
fn write_sample(dir: &Path, g: &Generated, k: usize, captions: &[String; 2], actor_slot: Option<u8>) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let f = g.features[0].len();
    let feats: Vec<f32> = g.features.iter().flatten().flatten().copied().collect();
    let states: Vec<f32> = g.state.iter().flatten().copied().collect();
    let raw = g.raw_joints();
    // A diverged model can write motion far outside any plausible range: refuse it here.
    bounds::check_joints(&raw, &format!("generated interaction {k}")).context("the checkpoint is probably broken")?;
    // joints.npy and the BVH files hold the rigid fit; the decoded positions stay beside them.
    let persons: Vec<Vec<Pose>> = raw.iter().map(|p| bvh::rigid_fit(p)).collect();
    let flat = |clips: &[Vec<Pose>]| -> Vec<f32> { clips.iter().flat_map(|p| p.iter().flat_map(|pose| pose.iter().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32]))).collect() };
    npy::write(&dir.join("features.npy"), &Array::new(vec![2, f, MOTION_DIM], feats)?)?;
    npy::write(&dir.join("state.npy"), &Array::new(vec![2, STATE_DIM], states)?)?;
    npy::write(&dir.join("joints.npy"), &Array::new(vec![2, f + 1, NUM_JOINTS, 3], flat(&persons))?)?;
    npy::write(&dir.join("joints_raw.npy"), &Array::new(vec![2, f + 1, NUM_JOINTS, 3], flat(&raw))?)?;
    bvh::write_interaction(dir, &persons, synth::FPS)?;
    let meta = SampleMeta { id: format!("sample-{k:03}"), class_name: "generated".into(), sentences: captions.clone(), actor_slot };
    dataset::write_json(&dir.join("meta.json"), &meta)?;
    let scene = render::Scene { persons, captions: captions.to_vec(), title: format!("generated {k}") };
    render::write_gif(&scene, &dir.join("preview.gif"))
}
