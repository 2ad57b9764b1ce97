//! `engine-cli role-swap`: does naming the actor swap the roles in the motion? For each
//! asymmetric class the model samples one interaction per seed with the actor's sentence given
//! to person 1 and again given to person 2, and the role evaluator (not the generator) says
//! which person acts. A model that ignores `--actor-person` scores 50% over both directions.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use crate::diffusion::Diffusion;
use crate::eval::evaluator::{argmax, Evaluator, Kind};
use crate::motion::classes::CLASSES;
use crate::sample::{self, GenerationArgs, Options, Wanted};

#[derive(Args, Clone, Debug)]
pub struct RoleSwapArgs {
    /// The generator (default: the shipped default model).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The role evaluator (default: the one shipped beside the default model).
    #[arg(long)]
    pub evaluator: Option<PathBuf>,
    /// Asymmetric class names, comma-separated (default: all 17).
    #[arg(long, value_delimiter = ',')]
    pub classes: Vec<String>,
    /// Seeds 0..N per class and direction.
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Feature frames per interaction (20 fps).
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    #[command(flatten)]
    pub sampling: GenerationArgs,
}

/// The role evaluator shipped beside the default model.
pub const DEFAULT_ROLE_EVALUATOR: &str = "role-evaluator.safetensors";

/// One class: of `seeds` interactions per direction, how many the evaluator found acting as named.
#[derive(Clone, Debug)]
pub struct ClassSwap {
    pub class: String,
    pub seeds: usize,
    /// The actor named as person 1, found as person 1.
    pub found_as_1: usize,
    /// The actor named as person 2, found as person 2.
    pub found_as_2: usize,
}

pub fn swap_rates(args: &RoleSwapArgs) -> Result<Vec<ClassSwap>> {
    let (backend, sampler) = args.sampling.resolve()?;
    let classes: Vec<usize> = if args.classes.is_empty() {
        (0..CLASSES.len()).filter(|&c| !CLASSES[c].symmetric).collect()
    } else {
        args.classes
            .iter()
            .map(|name| match CLASSES.iter().position(|c| crate::motion::classes::names_class(name, c.name)) {
                Some(c) if !CLASSES[c].symmetric => Ok(c),
                Some(_) => bail!("--classes: '{name}' is symmetric: both persons do the same, there is no actor"),
                None => bail!("--classes: no class '{name}'; the asymmetric ones are {}", CLASSES.iter().filter(|c| !c.symmetric).map(|c| c.name).collect::<Vec<_>>().join(", ")),
            })
            .collect::<Result<_>>()?
    };
    let dev = engine::Device::open(backend)?;
    let checkpoint = match &args.checkpoint {
        Some(p) => p.clone(),
        None => sample::default_model()?,
    };
    let (model, norm, _) = sample::load_pair_model(&dev, &checkpoint)?;
    if model.arch.texts_per_pair() != 2 {
        bail!("{}: a {} model takes one text for both persons, so it has no roles to swap", checkpoint.display(), model.arch);
    }
    let evaluator = match &args.evaluator {
        Some(p) => p.clone(),
        None => checkpoint.parent().map(|d| d.join(DEFAULT_ROLE_EVALUATOR)).filter(|p| p.is_file()).ok_or_else(|| anyhow::anyhow!("no --evaluator given and no {DEFAULT_ROLE_EVALUATOR} beside {}", checkpoint.display()))?,
    };
    // The evaluator's data set is the generator's (the shipped pair is trained on one set).
    let meta = engine::checkpoint::read_safetensors(&engine::checkpoint::resolve_checkpoint(&evaluator)?.model)?.metadata;
    let (role, eval_norm, _) = Evaluator::load(&dev, &evaluator, meta.get("dataset").map_or("", String::as_str))?;
    if role.kind != Kind::Role {
        bail!("{}: a {} evaluator, not a role evaluator", evaluator.display(), role.kind.name());
    }
    let enc = args.sampling.text_encoder()?;
    let sentences: Vec<&str> = classes.iter().flat_map(|&c| [CLASSES[c].active, CLASSES[c].passive]).collect();
    let e = enc.encode(&sentences)?;
    let feats = e.into_features();
    let diff = Diffusion::new(&dev);
    let frames = args.frames.min(model.cfg.max_frames);
    let mut out = Vec::new();
    for (k, &c) in classes.iter().enumerate() {
        let (active, passive) = (&feats[2 * k], &feats[2 * k + 1]);
        let mut found = [0usize; 2];
        for (actor, found) in found.iter_mut().enumerate() {
            let texts = if actor == 0 { vec![active, passive] } else { vec![passive, active] };
            // Seed s is interaction s of one request: the same noise in both directions.
            let wanted: Vec<Wanted> = (0..args.seeds).map(|_| Wanted { texts: texts.clone(), frames, given: None }).collect();
            let opts = Options { seed: args.sampling.seed, sampler, guidance: args.sampling.guidance, batch: args.sampling.batch, passes: 1 };
            let generated = sample::generate(&model, &diff, &norm, &wanted, &opts)?;
            let refs: Vec<_> = generated.iter().collect();
            let (logits, _) = role.infer(&refs, &eval_norm, 32);
            *found = logits.iter().filter(|l| argmax(l) == actor).count();
        }
        out.push(ClassSwap { class: CLASSES[c].name.to_string(), seeds: args.seeds as usize, found_as_1: found[0], found_as_2: found[1] });
    }
    Ok(out)
}

pub fn run(args: RoleSwapArgs) -> Result<()> {
    let rates = swap_rates(&args)?;
    println!("{:<22} {:>12} {:>12}", "class", "actor = 1", "actor = 2");
    for r in &rates {
        println!("{:<22} {:>9}/{:<2} {:>9}/{:<2}", r.class, r.found_as_1, r.seeds, r.found_as_2, r.seeds);
    }
    let (a, b, n) = rates.iter().fold((0, 0, 0), |(a, b, n), r| (a + r.found_as_1, b + r.found_as_2, n + r.seeds));
    println!("{:<22} {:>8.1}% {:>11.1}%", "all", 100.0 * a as f64 / n.max(1) as f64, 100.0 * b as f64 / n.max(1) as f64);
    Ok(())
}
