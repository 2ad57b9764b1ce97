//! `engine-cli consistency-check`: how strict the consistency evaluator is, and where generated
//! pairs stand against it.
//!
//! MC is one threshold on one classifier, so a low MC alone does not say whether the generator
//! misses or the evaluator asks too much. This prints the share of pairs judged true (p > 0.5)
//! and the mean probability for the split's real pairs, the same pairs with the partner moved,
//! turned or shifted in time by graded amounts smaller than the training mismatches, a real
//! partner from another pair of the same class at the pair's placement (what fitting the class
//! but not the pair scores), and for each `--checkpoint`: its generated pairs, the same decoded
//! to joints and encoded again (the motion the joints and BVH files show, with the redundant
//! feature channels made consistent), and each generated person beside the true partner at the
//! true placement.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use engine::{checkpoint, Device};
use serde::Serialize;

use super::run::{actor_slots, generate_items, Evaluators, Item};
use super::train::{load_examples, replaced, time_shifted};
use crate::denoiser::SplitMix;
use crate::diffusion::Diffusion;
use crate::motion::dataset;
use crate::sample::{self, Generated, GenerationArgs};

#[derive(Args, Clone, Debug)]
pub struct ConsistencyCheckArgs {
    /// The data set whose split is scored.
    #[arg(long)]
    pub data: PathBuf,
    /// The split scored (`test` to match `eval`'s rows).
    #[arg(long, default_value = "val", value_parser = ["test", "val"])]
    pub split: String,
    /// Folder of the evaluators (`engine-cli eval --evaluators`).
    #[arg(long)]
    pub evaluators: PathBuf,
    /// Generators to place against the real pairs (run folder, ckpt folder or model file).
    #[arg(long)]
    pub checkpoint: Vec<PathBuf>,
    /// Pairs of the split used, spread over it (default: all).
    #[arg(long)]
    pub samples: Option<usize>,
    #[command(flatten)]
    pub sampling: GenerationArgs,
    /// Actor slots of the pairs (a roles.json) where the data set does not give them.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Also write the rows as JSON to FILE.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One kind of pair and how the consistency evaluator judges it.
#[derive(Debug, Serialize)]
pub struct CheckRow {
    pub pairs: String,
    pub shown: usize,
    /// Share with p(true) > 0.5: MC's rule.
    pub judged_true: f64,
    pub mean_probability: f64,
}

/// Distances (m), turns (degrees) and shifts (frames) of the partner: all below the training
/// mismatches (0.5 m, 60 degrees, 20 frames) but the last of each.
pub const MOVES: [f64; 4] = [0.1, 0.2, 0.3, 0.5];
pub const TURNS: [f64; 4] = [10.0, 20.0, 30.0, 60.0];
pub const SHIFTS: [isize; 3] = [4, 8, 16];

pub fn report(args: &ConsistencyCheckArgs) -> Result<Vec<CheckRow>> {
    let (backend, _) = args.sampling.resolve()?;
    let manifest = dataset::read_manifest(&args.data)?;
    let split = args.split.as_str();
    let all = load_examples(&args.data, &manifest, split)?;
    let actors = actor_slots(&manifest, split, &all, args.labels.as_deref())?;
    let entries: Vec<_> = manifest.samples.iter().filter(|e| e.split == split).collect();
    let n = args.samples.unwrap_or(all.len()).min(all.len());
    if n < 2 {
        bail!("--samples {n}: the check needs at least 2 pairs of the {split} split ({} there)", all.len());
    }
    // Spread over the split (which is ordered by class in the synthetic sets).
    let idx: Vec<usize> = (0..n).map(|k| k * all.len() / n).collect();
    let truth: Vec<&Generated> = idx.iter().map(|&i| &all[i].pair).collect();
    let dev = Device::open(backend)?;
    let evals = Evaluators::load(&dev, &args.evaluators, &manifest.hash)?;
    let mut rows = Vec::new();
    let mut judge = |name: String, pairs: &[&Generated]| {
        let p = evals.true_probability(pairs);
        let shown = p.len().max(1) as f64;
        rows.push(CheckRow { pairs: name, shown: p.len(), judged_true: p.iter().filter(|&&x| x > 0.5).count() as f64 / shown, mean_probability: p.iter().sum::<f64>() / shown });
    };
    judge("real pairs".into(), &truth);
    let mut r = SplitMix::derive(args.sampling.seed, 90, 0);
    for d in MOVES {
        let moved: Vec<Generated> = truth.iter().map(|p| {
            let a = r.unit() * std::f64::consts::TAU;
            replaced(p, (d * a.cos(), d * a.sin()), 0.0)
        }).collect();
        judge(format!("partner moved {d} m"), &owned(&moved));
    }
    for deg in TURNS {
        let turned: Vec<Generated> = truth.iter().map(|p| replaced(p, (0.0, 0.0), if r.unit() < 0.5 { deg } else { -deg }.to_radians())).collect();
        judge(format!("partner turned {deg}°"), &owned(&turned));
    }
    for s in SHIFTS {
        let shifted: Vec<Generated> = truth.iter().filter_map(|p| time_shifted(p, if r.unit() < 0.5 { s } else { -s })).collect();
        judge(format!("partner {s} frames early or late"), &owned(&shifted));
    }
    // Person 2 of the next pair of the same class (in split order, wrapping), at this pair's
    // placement, both cut to the shorter length.
    let others: Vec<Generated> = idx
        .iter()
        .filter_map(|&i| {
            let class = all[i].class;
            let j = (1..all.len()).map(|k| (i + k) % all.len()).find(|&j| all[j].class == class)?;
            let f = all[i].pair.features[0].len().min(all[j].pair.features[1].len());
            Some(Generated { features: [all[i].pair.features[0][..f].to_vec(), all[j].pair.features[1][..f].to_vec()], state: all[i].pair.state })
        })
        .collect();
    judge("person 2 of another real pair of the same class, at this pair's placement".into(), &owned(&others));

    if !args.checkpoint.is_empty() {
        let encoder = args.sampling.text_encoder()?;
        let diff = Diffusion::new(&dev);
        let items: Vec<Item> = idx.iter().map(|&i| Item { example: &all[i], entry: entries[i], actor: actors[i] }).collect();
        for path in &args.checkpoint {
            let (model, norm, _) = sample::load_pair_model(&dev, path).with_context(|| format!("--checkpoint {}", path.display()))?;
            let name = path.display();
            let generated = generate_items(&model, &norm, &diff, &encoder, &args.data, &items, None, &args.sampling, 1, args.sampling.seed)?;
            judge(format!("{name}: generated"), &owned(&generated));
            let again = generated.iter().map(Generated::reencoded).collect::<Result<Vec<_>>>().with_context(|| format!("--checkpoint {name}: re-encoding a generated pair"))?;
            judge(format!("{name}: generated, decoded to joints and encoded again"), &owned(&again));
            let with_true = |g: &Generated, t: &Generated, keep: usize| {
                let f = g.features[1 - keep].len().min(t.features[0].len()).min(t.features[1].len());
                let mut features = [t.features[0][..f].to_vec(), t.features[1][..f].to_vec()];
                features[1 - keep] = g.features[1 - keep][..f].to_vec();
                Generated { features, state: t.state }
            };
            for (keep, who) in [(0, "person 2"), (1, "person 1")] {
                let mixed: Vec<Generated> = generated.iter().zip(&truth).map(|(g, t)| with_true(g, t, keep)).collect();
                judge(format!("{name}: generated {who} beside the real partner, at the real placement"), &owned(&mixed));
            }
        }
    }
    Ok(rows)
}

fn owned(v: &[Generated]) -> Vec<&Generated> {
    v.iter().collect()
}

pub fn markdown(rows: &[CheckRow]) -> String {
    let mut s = String::from("| pairs | shown | judged true (%) | mean p(true) |\n|---|---|---|---|\n");
    for r in rows {
        s += &format!("| {} | {} | {:.1} | {:.3} |\n", r.pairs, r.shown, 100.0 * r.judged_true, r.mean_probability);
    }
    s
}

pub fn run(args: ConsistencyCheckArgs) -> Result<()> {
    let rows = report(&args)?;
    print!("{}", markdown(&rows));
    if let Some(out) = &args.out {
        checkpoint::write_atomic(out, serde_json::to_string_pretty(&rows)?.as_bytes()).with_context(|| format!("cannot write {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
