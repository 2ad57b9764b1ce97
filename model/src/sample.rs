//! `engine-cli sample`: generate interactions from a trained checkpoint and write them as the
//! data set layout (`features.npy`, `state.npy`, `joints.npy`), one BVH per person, a GIF
//! preview captioned with the texts and a 6-frame PNG filmstrip of it. joints.npy and the BVH
//! files hold the same rigid skeleton fitted to the decoded positions ([`bvh::rigid_fit`]:
//! constant bone lengths); the decoded positions themselves are in `joints_raw.npy`.
//!
//! With `--given FILE` one person is not generated but taken from a clip (reaction generation):
//! its motion is held fixed while the other is sampled ([`Inpaint`]), and the pair is placed back
//! where the clip stands.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::checkpoint;
use engine::{Backend, Device, Tensor};

use crate::denoiser::{Arch, Denoiser, MOTION_DIM, STATE_DIM};
use crate::diffusion::{self, Diffusion, Inpaint, Request, Sampler, STEPS};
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
    /// A run folder (its latest checkpoint), a ckpt-STEP folder or a model.safetensors file
    /// (default: the shipped default model, weights/default).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// One text for both persons (symmetric actions, and the `single` architecture), or for the
    /// one person of a `solo` model.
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
    /// Feature frames per person (at 20 fps; default 60, or the --given clip's length).
    #[arg(long)]
    pub frames: Option<usize>,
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
    /// Hold this person's motion fixed and generate the other (person 2): a .bvh (duet's or
    /// CMU's skeleton), a joints or features .npy, or a sample folder. It becomes person 1.
    #[arg(long)]
    pub given: Option<PathBuf>,
    /// The role the --given person plays: it gets that role's text.
    #[arg(long, default_value = "actor", value_parser = GIVEN_ROLES)]
    pub given_role: String,
    /// Which person of a two-person --given file to hold.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub given_person: Option<u8>,
    /// Passes per denoising step with --given (RePaint's resampling; more follow the given
    /// person more closely, at that many times the time).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=diffusion::MAX_PASSES as u64))]
    pub resample: u64,
}

/// Where the default model lives, relative to the repository.
pub const DEFAULT_MODEL_DIR: &str = "weights/default";

/// The default model's file: under the working directory, else beside this build's sources.
pub fn default_model() -> Result<PathBuf> {
    let file = Path::new(DEFAULT_MODEL_DIR).join(engine::checkpoint::MODEL_FILE);
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(&file);
    [file, built].into_iter().find(|p| p.is_file()).ok_or_else(|| anyhow!("no --checkpoint given and no default model in {DEFAULT_MODEL_DIR}/: give --checkpoint RUN (e.g. the demo's runs/demo), or train the default model with scripts/train-default.sh"))
}

/// The names `--given-role` accepts.
pub const GIVEN_ROLES: [&str; 2] = ["actor", "receiver"];

/// The shortest clip `--given` takes, in feature frames (1 s).
pub const MIN_GIVEN_FRAMES: usize = synth::FPS as usize;

/// The person of a `--given` file: its poses at 20 fps where the clip stands.
pub fn load_given(path: &Path, person: Option<u8>) -> Result<Vec<Pose>> {
    let file = path.display();
    let m = crate::motion::cli::load_motion(path).with_context(|| format!("--given {file}: expected a .bvh, a one-person joints or features .npy, or a sample folder"))?;
    let mut persons = m.persons;
    let clip = match (persons.len(), person) {
        (1, None | Some(1)) => persons.remove(0),
        (1, Some(p)) => bail!("--given-person {p}: {} holds one person", m.source),
        (2, Some(p)) => persons.remove(p as usize - 1),
        (n, _) if n > 2 => bail!("--given {file}: {} holds {n} persons; it must hold one or two", m.source),
        (n, _) => bail!("--given {file}: {} holds {n} persons; choose one with --given-person 1|2", m.source),
    };
    if clip.len() < MIN_GIVEN_FRAMES + 1 {
        bail!("--given {file}: {} has {} frames at 20 fps ({:.2} s); the given clip must last at least 1 s", m.source, clip.len(), clip.len().saturating_sub(1) as f64 / synth::FPS);
    }
    Ok(clip)
}

/// A checkpoint's model on `dev`, with the normalisation and condition-drop rate it was trained with.
pub fn load_model(dev: &Device, path: &Path) -> Result<(Denoiser, Norm, f32)> {
    let paths = checkpoint::resolve_checkpoint(path)?;
    model_from_file(dev, checkpoint::read_safetensors(&paths.model)?)
}

/// [`load_model`] of a model that generates both persons of an interaction (every model but
/// `solo`): what `eval`, `quality` and `role-swap` score.
pub fn load_pair_model(dev: &Device, path: &Path) -> Result<(Denoiser, Norm, f32)> {
    let loaded = load_model(dev, path)?;
    if loaded.0.arch == Arch::Solo {
        bail!("{}: a `solo` model generates one person alone; two-person interactions come from a twin, twin-no-cross or single model (a solo model starts a twin: `train --arch twin --init`)", path.display());
    }
    Ok(loaded)
}

/// [`load_model`] of a model.safetensors' contents (a browser fetches them); `name` names it in errors.
pub fn model_from_bytes(dev: &Device, bytes: &[u8], name: &str) -> Result<(Denoiser, Norm, f32)> {
    model_from_file(dev, checkpoint::parse_safetensors(bytes, Path::new(name))?)
}

fn model_from_file(dev: &Device, file: checkpoint::TensorFile) -> Result<(Denoiser, Norm, f32)> {
    let name = file.path.display().to_string();
    train::check_format(&file.metadata, &name)?;
    let (cfg, arch) = Denoiser::check_meta(&file.metadata).with_context(|| name.clone())?;
    let model = Denoiser::build(dev, &cfg, arch);
    file.load_into(dev, &model.params.named(), false)?;
    let norm: Norm = serde_json::from_str(file.metadata.get("norm").map_or("", |s| s.as_str())).with_context(|| format!("{name}: metadata 'norm' is missing or invalid"))?;
    let cond_drop: f32 = file.metadata.get("cond_drop").and_then(|s| s.parse().ok()).ok_or_else(|| anyhow!("{name}: metadata 'cond_drop' is missing"))?;
    Ok((model, norm, cond_drop))
}

/// Which person acts (0, 1), when the flags give roles.
fn actor_slot(args: &SampleArgs) -> Option<u8> {
    let slot = match (&args.given, args.given_role.as_str()) {
        (Some(_), "receiver") => 1,
        (Some(_), _) => 0,
        (None, _) => args.actor_person.unwrap_or(1) - 1,
    };
    args.actor.is_some().then_some(slot)
}

/// The texts of each person from the flags.
fn texts(args: &SampleArgs, arch: Arch) -> Result<[String; 2]> {
    if args.actor_person.is_some() && args.actor.is_none() {
        bail!("--actor-person names who says the --actor text: give --actor and --receiver with it");
    }
    if args.actor_person.is_some() && args.given.is_some() {
        bail!("--actor-person does not go with --given: the given person is person 1, and --given-role says whether it acts");
    }
    let pair = match (&args.text, &args.actor, &args.receiver) {
        (Some(t), None, None) => [t.clone(), t.clone()],
        (None, Some(a), Some(r)) if arch == Arch::Single => bail!("the checkpoint is a `single` model, which has no role control: give one --text instead of --actor '{a}' --receiver '{r}'"),
        (None, Some(a), Some(r)) if actor_slot(args) == Some(1) => [r.clone(), a.clone()],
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
    let given = args.given.as_ref().map(|p| load_given(p, args.given_person)).transpose()?;
    if args.given.is_none() && args.given_person.is_some() {
        bail!("--given-person chooses a person of the --given file: give --given FILE with it");
    }
    let checkpoint = match &args.checkpoint {
        Some(p) => p.clone(),
        None => default_model()?,
    };
    let dev = Device::open(backend)?;
    let (model, norm, cond_drop) = load_model(&dev, &checkpoint)?;
    let max = model.cfg.max_frames;
    if given.is_some() && model.arch == Arch::Single {
        bail!("--given: {} is a `single` model, which generates both persons as one sequence and has none to hold fixed; use a twin or twin-no-cross checkpoint", checkpoint.display());
    }
    if given.is_some() && model.arch == Arch::Solo {
        bail!("--given: {} is a `solo` model, which generates one person alone; use a twin or twin-no-cross checkpoint to answer a given person", checkpoint.display());
    }
    let frames = match (args.frames, &given) {
        (Some(f), Some(g)) if f >= g.len() => bail!("--frames {f}: the --given clip has only {} feature frames ({} poses)", g.len() - 1, g.len()),
        (Some(f), _) => f,
        (None, Some(g)) if g.len() - 1 > max => {
            eprintln!("--given {}: {} feature frames, cut to the model's maximum of {max} (use --frames to choose fewer)", args.given.as_ref().unwrap().display(), g.len() - 1);
            max
        }
        (None, Some(g)) => g.len() - 1,
        (None, None) => 60,
    };
    if frames == 0 || frames > max {
        bail!("--frames {frames} must be between 1 and the model's maximum of {max}");
    }
    let held = given.as_ref().map(|g| features::encode(&g[..frames + 1])).transpose().with_context(|| format!("--given {}", args.given.as_ref().unwrap().display()))?;
    if let Some(g) = args.guidance {
        if cond_drop <= 0.0 {
            bail!("--guidance needs a checkpoint trained with --cond-drop > 0; {} was trained with --cond-drop 0", checkpoint.display());
        }
        if !g.is_finite() {
            bail!("--guidance {g} is not a number");
        }
    }
    if model.arch == Arch::Solo {
        return sample_solo(&args, &model, &norm, frames, sampler);
    }
    let pair = texts(&args, model.arch)?;

    let encoder = TextEncoder::load(&args.text_model.clone().unwrap_or_else(train::default_text_model), &Device::cpu())?;
    let wanted: Vec<&str> = if model.arch == Arch::Single { vec![&pair[0]] } else { vec![&pair[0], &pair[1]] };
    let feats = encoder.encode(&wanted)?.into_features();
    let texts: Vec<&SentenceFeatures> = feats.iter().collect();
    let held_person = held.as_ref().map(|h| GivenPerson { slot: 0, features: &h.features, state: h.state });
    let items: Vec<Wanted> = (0..args.count).map(|_| Wanted { texts: texts.clone(), frames, given: held_person }).collect();
    let diff = Diffusion::new(&dev);
    // As many interactions per sampler run as the device's binding limit allows; the results
    // do not depend on the split.
    let text_len = feats.iter().map(|f| f.len).max().unwrap_or(0);
    let fits = batch_that_fits(&model, &dev, frames, text_len, args.guidance);
    if fits == 0 {
        model.check_batch(&dev, branches(args.guidance), frames, text_len, "--count")?;
    }
    let opts = Options { seed: args.seed, sampler, guidance: args.guidance, batch: args.count.min(fits.max(1)), passes: args.resample as usize };

    let start = Instant::now();
    let out = generate(&model, &diff, &norm, &items, &opts)?;
    let total = diffusion::timesteps(sampler).len();
    let passes = if given.is_some() && args.resample > 1 { format!(" x {} passes", args.resample) } else { String::new() };
    println!("sampled {} interaction(s) of {frames} frames with {total} steps{passes} in {:.1} s on {}", args.count, start.elapsed().as_secs_f64(), dev.describe());
    for (k, g) in out.iter().enumerate() {
        let dir = if args.count == 1 { args.out.clone() } else { args.out.join(format!("sample-{k:03}")) };
        let (raw, fitted) = g.fitted_joints(k)?;
        write_sample(&dir, &g.features, &g.state, (&raw, &fitted), k, &pair, actor_slot(&args), given.is_some().then_some(0))?;
        println!("wrote {}: preview.gif (and its filmstrip preview.png), person1.bvh, person2.bvh, joints.npy (joints_raw.npy before the skeleton fit), features.npy, state.npy, meta.json", dir.display());
    }
    Ok(())
}

/// One interaction to generate: its texts as the architecture wants them (person 1's, person
/// 2's; one for `single`), its feature frames, and a person to hold fixed, if any.
#[derive(Clone)]
pub struct Wanted<'a> {
    pub texts: Vec<&'a SentenceFeatures>,
    pub frames: usize,
    pub given: Option<GivenPerson<'a>>,
}

/// A person whose motion is given (reaction generation): it keeps these features exactly, and
/// the generated pair is moved rigidly so that it keeps this initial state too.
#[derive(Clone, Copy)]
pub struct GivenPerson<'a> {
    /// 0 (person 1) or 1.
    pub slot: usize,
    /// At least the interaction's frames (the first ones are used).
    pub features: &'a [FeatureFrame],
    pub state: [f32; STATE_DIM],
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
    /// Passes per step where a person is given ([`Inpaint::passes`]).
    pub passes: usize,
}

/// Both persons' poses.
pub type Persons = [Vec<Pose>; 2];

/// One generated interaction, denormalised: per person its feature frames and initial state.
#[derive(Clone)]
pub struct Generated {
    pub features: [Vec<FeatureFrame>; 2],
    pub state: [[f32; STATE_DIM]; 2],
}

impl Generated {
    /// Both persons decoded to joint positions and encoded again: the features a real motion with
    /// those joints would have (a real pair comes back unchanged to float precision).
    pub fn reencoded(&self) -> Result<Generated> {
        let [a, b] = [0, 1].map(|p| features::encode(&features::decode(&self.features[p], &self.state[p])));
        let (a, b) = (a?, b?);
        Ok(Generated { features: [a.features, b.features], state: [a.state, b.state] })
    }

    /// Joint positions of both persons as the features give them (bone lengths not enforced).
    pub fn raw_joints(&self) -> Persons {
        std::array::from_fn(|p| features::decode(&self.features[p], &self.state[p]))
    }

    /// The raw joints and the rigid skeleton fitted to them (what joints.npy and the BVH files
    /// hold); refuses motion far outside any plausible range (a diverged model), naming
    /// interaction `k`.
    pub fn fitted_joints(&self, k: usize) -> Result<(Persons, Persons)> {
        let raw = self.raw_joints();
        check_generated(&raw, &format!("generated interaction {k}"))?;
        let fitted = std::array::from_fn(|p| bvh::rigid_fit(&raw[p]));
        Ok((raw, fitted))
    }
}

/// Refuses generated motion far outside any plausible range (a diverged model).
fn check_generated(raw: &[Vec<Pose>], what: &str) -> Result<()> {
    bounds::check_joints(raw, what).context("the checkpoint is probably broken")
}

/// Prediction branches per interaction: 2 with classifier-free guidance (run as one batch).
fn branches(guidance: Option<f32>) -> usize {
    if guidance.is_some() { 2 } else { 1 }
}

/// The most interactions one sampler run takes on `dev` (guidance doubles the batch).
pub fn batch_that_fits(model: &Denoiser, dev: &Device, frames: usize, text_len: usize, guidance: Option<f32>) -> usize {
    model.max_batch(dev, frames, text_len) / branches(guidance)
}

/// `sample` of a `solo` checkpoint: `--count` persons of `--text`, each written as a sample
/// folder of one person (features [1, F, 263], state [1, 4], joints, person1.bvh, the preview).
fn sample_solo(args: &SampleArgs, model: &Denoiser, norm: &Norm, frames: usize, sampler: Sampler) -> Result<()> {
    let text = match (&args.text, &args.actor, &args.receiver, args.actor_person) {
        (Some(t), None, None, None) if t.trim().is_empty() => bail!("the text must not be empty"),
        (Some(t), None, None, None) => t.clone(),
        _ => bail!("the checkpoint is a `solo` model (one person, no roles): give one --text, without --actor, --receiver or --actor-person"),
    };
    let dev = model.device();
    let encoder = TextEncoder::load(&args.text_model.clone().unwrap_or_else(train::default_text_model), &Device::cpu())?;
    let feats = encoder.encode(&[text.as_str()])?.into_features();
    let items: Vec<Wanted> = (0..args.count).map(|_| Wanted { texts: vec![&feats[0]], frames, given: None }).collect();
    let fits = batch_that_fits(model, dev, frames, feats[0].len, args.guidance);
    if fits == 0 {
        model.check_batch(dev, branches(args.guidance), frames, feats[0].len, "--count")?;
    }
    let opts = Options { seed: args.seed, sampler, guidance: args.guidance, batch: args.count.min(fits.max(1)), passes: 1 };
    let start = Instant::now();
    let out = run_batches(model, &Diffusion::new(dev), norm, &items, &opts, |run, motion, state| run.finish_solo(motion, state, norm))?;
    println!("sampled {} person(s) of {frames} frames with {} steps in {:.1} s on {}", args.count, diffusion::timesteps(sampler).len(), start.elapsed().as_secs_f64(), dev.describe());
    for (k, (features, state)) in out.into_iter().enumerate() {
        let dir = if args.count == 1 { args.out.clone() } else { args.out.join(format!("sample-{k:03}")) };
        let raw = vec![features::decode(&features, &state)];
        check_generated(&raw, &format!("generated person {k}"))?;
        let fitted = vec![bvh::rigid_fit(&raw[0])];
        write_sample(&dir, &[features], &[state], (&raw, &fitted), k, &[text.clone(), text.clone()], None, None)?;
        println!("wrote {}: preview.gif (and its filmstrip preview.png), person1.bvh, joints.npy (joints_raw.npy before the skeleton fit), features.npy, state.npy, meta.json", dir.display());
    }
    Ok(())
}

/// Samples every wanted interaction (interaction k's noise depends only on (seed, k)), in
/// batches of `opts.batch`, with a progress bar over all steps.
pub fn generate(model: &Denoiser, diff: &Diffusion, norm: &Norm, items: &[Wanted], opts: &Options) -> Result<Vec<Generated>> {
    run_batches(model, diff, norm, items, opts, |run, motion, state| run.finish(motion, state, norm))
}

/// The batches [`generate`] samples: the items' indices in order of length, cut into runs of
/// `batch`, so that a batch pads its shorter interactions to little more than their own length
/// (each keeps its own noise, [`diffusion::noise_seed`] of its index, so the order changes no
/// result beyond float rounding).
pub fn batches_by_length(frames: &[usize], batch: usize) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order.sort_by_key(|&i| frames[i]);
    order.chunks(batch.max(1)).map(<[usize]>::to_vec).collect()
}

/// [`generate`]'s batching and progress, each sampler run read back and turned into results by
/// `finish`; the results in the items' order.
fn run_batches<T>(model: &Denoiser, diff: &Diffusion, norm: &Norm, items: &[Wanted], opts: &Options, finish: impl Fn(Pending, &[f32], &[f32]) -> Result<Vec<T>>) -> Result<Vec<T>> {
    let steps = diffusion::timesteps(opts.sampler).len();
    let batches = batches_by_length(&items.iter().map(|w| w.frames).collect::<Vec<_>>(), opts.batch);
    let bar = indicatif::ProgressBar::new((steps * batches.len()) as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("sample {bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let mut out: Vec<Option<T>> = (0..items.len()).map(|_| None).collect();
    for (bi, which) in batches.iter().enumerate() {
        let chunk: Vec<Wanted> = which.iter().map(|&i| items[i].clone()).collect();
        let indices: Vec<u64> = which.iter().map(|&i| i as u64).collect();
        let run = start(model, diff, norm, &chunk, &indices, opts, |done, _| bar.set_position((bi * steps + done) as u64))?;
        let (motion, state) = (run.motion.to_vec(), run.state.to_vec());
        match finish(run, &motion, &state) {
            Ok(g) => which.iter().zip(g).for_each(|(&i, g)| out[i] = Some(g)),
            Err(e) => {
                bar.abandon();
                return Err(e);
            }
        }
    }
    bar.finish_and_clear();
    Ok(out.into_iter().map(|g| g.expect("every item is in one batch")).collect())
}

/// One sampler run over some interactions of a request recorded on the device, not yet read back.
pub struct Pending<'a, 'b> {
    chunk: &'b [Wanted<'a>],
    /// The interactions' indices in the whole request.
    indices: &'b [u64],
    frames: usize,
    /// The run's normalised x_0, read back by the caller ([`Tensor::to_vec`], or
    /// [`Tensor::to_vec_async`] in a browser) and handed to [`Pending::finish`].
    pub motion: Tensor,
    pub state: Tensor,
}

/// Records one sampler run of `chunk` (interactions `indices` of the whole request); `progress`
/// hears of each step as it is recorded.
pub fn start<'a, 'b>(model: &Denoiser, diff: &Diffusion, norm: &Norm, chunk: &'b [Wanted<'a>], indices: &'b [u64], opts: &Options, progress: impl FnMut(usize, usize)) -> Result<Pending<'a, 'b>> {
    let dev = model.device();
    let per = model.arch.texts_per_pair();
    assert!(chunk.iter().all(|w| w.texts.len() == per), "generate: each interaction needs {per} texts");
    // Text k of every interaction, person 1 first.
    let per_seq: Vec<Option<&SentenceFeatures>> = (0..per).flat_map(|k| chunk.iter().map(move |w| Some(w.texts[k]))).collect();
    let text = text_batch(dev, &per_seq);
    let lengths: Vec<usize> = chunk.iter().map(|w| w.frames).collect();
    let inpaint = held_rows(model, norm, chunk, opts.passes)?;
    let req = Request { lengths: &lengths, seed: opts.seed, indices, sampler: opts.sampler, text: &text, guidance: opts.guidance, stop_after: None, given: inpaint.as_ref() };
    let (motion, state) = diffusion::sample(model, diff, &req, progress);
    Ok(Pending { chunk, indices, frames: req.frames(), motion, state })
}

impl Pending<'_, '_> {
    /// The interactions from the read-back `motion` and `state`, denormalised.
    pub fn finish(self, motion: &[f32], state: &[f32], norm: &Norm) -> Result<Vec<Generated>> {
        let (f, n) = (self.frames, self.chunk.len());
        let mut out = Vec::with_capacity(n);
        for (k, w) in self.chunk.iter().enumerate() {
            let ((f1, s1), (f2, s2)) = (denormalise(motion, state, norm, k, f, w.frames), denormalise(motion, state, norm, n + k, f, w.frames));
            if f1.iter().chain(&f2).flatten().chain(&s1).chain(&s2).any(|v| !v.is_finite()) {
                bail!("interaction {} of the sample contains NaN or infinite values: the checkpoint is probably broken", self.indices[k]);
            }
            let mut g = Generated { features: [f1, f2], state: [s1, s2] };
            if let Some(held) = &w.given {
                // The held rows came back as the given features up to the normalisation's
                // rounding: return the given ones themselves, where the given clip stands.
                g.features[held.slot] = held.features[..w.frames].to_vec();
                g.state = features::place_pair(&g.state, held.slot, &held.state);
            }
            out.push(g);
        }
        Ok(out)
    }

    /// The persons of a `solo` run (one per wanted item), denormalised.
    pub fn finish_solo(self, motion: &[f32], state: &[f32], norm: &Norm) -> Result<Vec<(Vec<FeatureFrame>, [f32; STATE_DIM])>> {
        let (f, n) = (self.frames, self.chunk.len());
        (0..n)
            .map(|k| {
                let (frames, st) = denormalise(motion, state, norm, k, f, self.chunk[k].frames);
                if frames.iter().flatten().chain(&st).any(|v| !v.is_finite()) {
                    bail!("sample {} contains NaN or infinite values: the checkpoint is probably broken", self.indices[k]);
                }
                Ok((frames, st))
            })
            .collect()
    }
}

/// Sequence `s`'s first `frames` feature frames and its state, out of a run's normalised
/// motion [S, F, 263] and state [S, 4] (person p of interaction k is sequence p·n + k).
fn denormalise(motion: &[f32], state: &[f32], norm: &Norm, s: usize, f: usize, frames: usize) -> (Vec<FeatureFrame>, [f32; STATE_DIM]) {
    let feats = (0..frames).map(|t| std::array::from_fn(|i| motion[(s * f + t) * MOTION_DIM + i] * norm.feature_std[i] + norm.feature_mean[i])).collect();
    (feats, std::array::from_fn(|i| state[s * STATE_DIM + i] * norm.state_std[i] + norm.state_mean[i]))
}

/// The held rows of a batch where any of its interactions has a given person.
fn held_rows(model: &Denoiser, norm: &Norm, chunk: &[Wanted], passes: usize) -> Result<Option<Inpaint>> {
    if chunk.iter().all(|w| w.given.is_none()) {
        return Ok(None);
    }
    if model.arch == Arch::Single {
        bail!("a `single` model generates both persons as one sequence: it cannot hold one fixed");
    }
    let (n, f) = (chunk.len(), chunk.iter().map(|w| w.frames).max().unwrap_or(0));
    let mut motion = vec![0f32; 2 * n * f * MOTION_DIM];
    let mut held = vec![false; 2 * n];
    for (k, w) in chunk.iter().enumerate() {
        let Some(g) = &w.given else { continue };
        assert!(g.slot < 2 && g.features.len() >= w.frames, "generate: a given person needs a slot 0 or 1 and {} frames", w.frames);
        let s = g.slot * n + k;
        held[s] = true;
        for (t, frame) in g.features[..w.frames].iter().enumerate() {
            for (i, v) in frame.iter().enumerate() {
                motion[(s * f + t) * MOTION_DIM + i] = (v - norm.feature_mean[i]) / norm.feature_std[i];
            }
        }
    }
    let lengths: Vec<usize> = chunk.iter().chain(chunk).map(|w| w.frames).collect();
    let dev = model.device();
    Ok(Some(Inpaint::new(dev, dev.tensor(&[2 * n, f, MOTION_DIM], &motion), &held, &lengths, passes)))
}

/// Writes one generated sample's files into `dir`: its persons' features and states, their
/// decoded (raw) and fitted joints, one caption each (the texts of `meta.json`: `texts`);
/// person `given` (if any) was held fixed and is drawn muted.
#[allow(clippy::too_many_arguments)]
fn write_sample(dir: &Path, features: &[Vec<FeatureFrame>], states: &[[f32; STATE_DIM]], (raw, persons): (&[Vec<Pose>], &[Vec<Pose>]), k: usize, texts: &[String; 2], actor_slot: Option<u8>, given: Option<usize>) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let (p, f) = (features.len(), features[0].len());
    let feats: Vec<f32> = features.iter().flatten().flatten().copied().collect();
    let flat_states: Vec<f32> = states.iter().flatten().copied().collect();
    npy::write(&dir.join("features.npy"), &Array::new(vec![p, f, MOTION_DIM], feats)?)?;
    npy::write(&dir.join("state.npy"), &Array::new(vec![p, STATE_DIM], flat_states)?)?;
    npy::write(&dir.join("joints.npy"), &joints_array(persons)?)?;
    npy::write(&dir.join("joints_raw.npy"), &joints_array(raw)?)?;
    bvh::write_interaction(dir, persons, synth::FPS)?;
    let meta = SampleMeta { id: format!("sample-{k:03}"), class_name: "generated".into(), sentences: texts.clone(), actor_slot };
    dataset::write_json(&dir.join("meta.json"), &meta)?;
    let captions = texts.iter().take(p).enumerate().map(|(i, c)| if given == Some(i) { format!("{c} (given)") } else { c.clone() }).collect();
    let scene = render::Scene { persons: persons.to_vec(), captions, title: format!("generated {k}"), given };
    render::write_gif(&scene, &dir.join("preview.gif"))?;
    render::write_filmstrip(&scene, &dir.join("preview.png"))
}

/// The persons' poses as one [P, poses, 22, 3] array, as joints.npy holds them.
pub fn joints_array(persons: &[Vec<Pose>]) -> Result<Array> {
    let values = persons.iter().flat_map(|p| p.iter().flat_map(|pose| pose.iter().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32]))).collect();
    Array::new(vec![persons.len(), persons[0].len(), NUM_JOINTS, 3], values)
}
