//! `engine-cli eval`: the paper's metrics for one or more generators against the test split
//! (or, `--split val`, the validation split, to choose among checkpoints).
//!
//! Each run splits the test split into two disjoint random halves A and B. The generators
//! produce one interaction per item of A, with its texts (by role) and its length. Then:
//! - Accuracy: the share the recognition evaluator assigns to the item's class;
//! - FID: between the recognition features of the set and of B (for the ground-truth row,
//!   A itself), in the standard form;
//! - Diversity: the mean distance between two random subsets of min(300, |A|) of the set's
//!   features;
//! - MC (MutualConsistency): the share of pairs the consistency evaluator calls true (with
//!   several consistency evaluators, a committee, the mean of their probabilities above 0.5);
//! - Role accuracy: the share of asymmetric pairs whose actor, by the role evaluator, is the
//!   person given the active sentence (ground truth: the data's actor).
//!
//! With `--given actor|receiver` the generators complete test pairs instead (reaction
//! generation): the test pair's person of that role is held fixed and the other is generated, on
//! the asymmetric items only (ground truth and FID reference too).
//!
//! Every figure is the mean over `--runs` runs ± 1.96·σ/√runs (σ the standard deviation over
//! runs, as MotionDiffuse's evaluation reports it). Accuracy, MC and role accuracy are also given per
//! class, pooled over the runs.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use engine::{checkpoint, Device};
use serde::Serialize;

use super::evaluator::{argmax, Evaluator, Kind};
use super::metrics::{self, Interval};
use super::train::{load_examples, true_probability, Example};
use crate::denoiser::{Arch, Denoiser, SplitMix};
use crate::diffusion::{Diffusion, Sampler};
use crate::motion::classes::{CLASSES, NUM_CLASSES};
use crate::motion::dataset::{self, Manifest, SampleEntry};
use crate::motion::normalize::Norm;
use crate::sample::{self, Generated, GenerationArgs, GivenPerson, Options, Wanted};
use crate::text::{self, TextEncoder};
use crate::train::{self, RoleFile};

#[derive(Args, Clone, Debug)]
pub struct EvalArgs {
    /// The data set whose test split is generated and scored.
    #[arg(long)]
    pub data: PathBuf,
    /// The split scored: `test`, or `val` to choose among checkpoints without looking at test.
    #[arg(long, default_value = "test", value_parser = ["test", "val"])]
    pub split: String,
    /// A generator (run folder, ckpt folder or model.safetensors); repeat for several rows.
    #[arg(long, required = true)]
    pub checkpoint: Vec<PathBuf>,
    /// Folder of the evaluators (each in its own subfolder, from `engine-cli train-evaluator`):
    /// recognition and consistency are needed (several consistency folders make a committee:
    /// MC takes the mean of their probabilities), role gives the role-accuracy column.
    #[arg(long)]
    pub evaluators: PathBuf,
    /// Repetitions with different seeds and halves.
    #[arg(long, default_value_t = 4)]
    pub runs: usize,
    /// Items generated per run (at most half the test split, the default).
    #[arg(long)]
    pub samples: Option<usize>,
    #[command(flatten)]
    pub sampling: GenerationArgs,
    /// Actor slots of the test pairs (a roles.json) where the data set does not give them.
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Complete the test pairs of the asymmetric classes: hold the person of this role fixed
    /// and generate the other (`sample --given`); every row, ground truth too, is then over
    /// those items only.
    #[arg(long, value_parser = crate::sample::GIVEN_ROLES)]
    pub given: Option<String>,
    /// Passes per denoising step with --given (`sample --resample`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=crate::diffusion::MAX_PASSES as u64))]
    pub resample: u64,
    /// Score each generated pair decoded to joints and encoded again (the motion the joints and
    /// BVH files show, its redundant feature channels made consistent) instead of the network's
    /// raw features; real pairs are unchanged by it.
    #[arg(long)]
    pub reencode: bool,
    /// Also write the table (Markdown) and the figures (JSON) to FILE.md and FILE.json.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The figures of one run for one row.
#[derive(Clone, Debug, Serialize, Default)]
pub struct RunFigures {
    pub accuracy: f64,
    pub fid: f64,
    pub diversity: f64,
    pub mc: f64,
    pub role_accuracy: Option<f64>,
    /// Per class: items, recognised as the class, judged true pairs, asymmetric items judged,
    /// actor found.
    #[serde(skip)]
    pub counts: Vec<ClassCounts>,
}

#[derive(Clone, Copy, Debug, Default)]
pub struct ClassCounts {
    pub items: usize,
    pub recognised: usize,
    pub consistent: usize,
    pub role_items: usize,
    pub role_found: usize,
}

/// One class's Accuracy, MC and role accuracy over all runs of a row (None: no items).
#[derive(Debug, Serialize)]
pub struct ClassFigures {
    pub class: String,
    pub items: usize,
    pub accuracy: Option<f64>,
    pub mc: Option<f64>,
    pub role_items: usize,
    pub role_accuracy: Option<f64>,
}

/// One row of the table: every run's figures and their intervals.
#[derive(Debug, Serialize)]
pub struct Row {
    pub name: String,
    pub runs: Vec<RunFigures>,
    pub accuracy: Interval,
    pub fid: Interval,
    pub diversity: Interval,
    pub mc: Interval,
    pub role_accuracy: Option<Interval>,
    pub classes: Vec<ClassFigures>,
}

impl Row {
    fn of(name: String, runs: Vec<RunFigures>) -> Row {
        let ci = |f: &dyn Fn(&RunFigures) -> f64| metrics::confidence_interval(&runs.iter().map(f).collect::<Vec<_>>());
        let role: Option<Vec<f64>> = runs.iter().map(|r| r.role_accuracy).collect();
        let share = |part: usize, all: usize| (all > 0).then(|| part as f64 / all as f64);
        let classes = CLASSES
            .iter()
            .enumerate()
            .map(|(c, info)| {
                let sum = |f: fn(&ClassCounts) -> usize| runs.iter().map(|r| f(&r.counts[c])).sum::<usize>();
                let (items, role_items) = (sum(|k| k.items), sum(|k| k.role_items));
                ClassFigures { class: info.name.to_string(), items, accuracy: share(sum(|k| k.recognised), items), mc: share(sum(|k| k.consistent), items), role_items, role_accuracy: share(sum(|k| k.role_found), role_items) }
            })
            .collect();
        Row { name, accuracy: ci(&|r| r.accuracy), fid: ci(&|r| r.fid), diversity: ci(&|r| r.diversity), mc: ci(&|r| r.mc), role_accuracy: role.map(|v| metrics::confidence_interval(&v)), classes, runs }
    }
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub data: String,
    /// The split scored (test, or val).
    pub split: String,
    pub sampler: String,
    pub guidance: Option<f32>,
    /// The role held fixed in completions (`--given`), or none.
    pub given: Option<String>,
    /// Whether generated pairs were scored decoded and encoded again (`--reencode`).
    pub reencoded: bool,
    pub runs: usize,
    /// Interactions per set (half the test split, or --samples).
    pub set_size: usize,
    /// The subset size of Diversity.
    pub diversity_subset: usize,
    pub rows: Vec<Row>,
    pub seconds: f64,
    pub cpu: String,
}

/// The evaluators of a folder, by kind.
pub struct Evaluators {
    pub recognition: Evaluator,
    /// One or more (a committee of training seeds, whose mean probability MC reads).
    pub consistency: Vec<Evaluator>,
    pub role: Option<Evaluator>,
    pub norm: Norm,
}

impl Evaluators {
    /// Loads every evaluator under `dir` (one per subfolder) trained on data set `dataset`:
    /// one recognition, one or more consistency, at most one role evaluator.
    pub fn load(dev: &Device, dir: &Path, dataset: &str) -> Result<Evaluators> {
        let entries = std::fs::read_dir(dir).with_context(|| format!("--evaluators: cannot read {}", dir.display()))?;
        let mut found: HashMap<Kind, Vec<(Evaluator, Norm, PathBuf)>> = HashMap::new();
        // A run folder (`latest`) or an exported model (`model.safetensors`) per evaluator.
        let mut subdirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join(checkpoint::LATEST).is_file() || p.join(checkpoint::MODEL_FILE).is_file()).collect();
        subdirs.sort();
        for path in subdirs {
            let (ev, norm, _) = Evaluator::load(dev, &path, dataset).with_context(|| format!("--evaluators {}", dir.display()))?;
            let same = found.entry(ev.kind).or_default();
            if let Some((_, _, other)) = same.first().filter(|_| ev.kind != Kind::Consistency) {
                bail!("--evaluators {}: two {} evaluators ({} and {}); keep one", dir.display(), ev.kind.name(), other.display(), path.display());
            }
            same.push((ev, norm, path));
        }
        let mut take = |k: Kind| found.remove(&k).unwrap_or_default();
        let missing = |k: Kind| anyhow!("--evaluators {}: no {} evaluator (train one with `engine-cli train-evaluator --kind {} --data DIR --out {}/{}`)", dir.display(), k.name(), k.name(), dir.display(), k.name());
        let (recognition, norm, _) = take(Kind::Recognition).pop().ok_or_else(|| missing(Kind::Recognition))?;
        let consistency: Vec<Evaluator> = take(Kind::Consistency).into_iter().map(|(e, _, _)| e).collect();
        if consistency.is_empty() {
            return Err(missing(Kind::Consistency));
        }
        let role = take(Kind::Role).pop().map(|(e, _, _)| e);
        Ok(Evaluators { recognition, consistency, role, norm })
    }

    /// Probability that each pair is a true pair: the consistency evaluators' mean.
    pub fn true_probability(&self, pairs: &[&Generated]) -> Vec<f64> {
        let mut mean = vec![0.0; pairs.len()];
        for ev in &self.consistency {
            for (m, p) in mean.iter_mut().zip(true_probability(ev, &self.norm, pairs)) {
                *m += p / self.consistency.len() as f64;
            }
        }
        mean
    }

    /// The figures of `pairs` (interaction k meant as class `classes[k]`, with the actor in slot
    /// `actors[k]` for asymmetric classes) against the reference features `reference`.
    pub fn score(&self, pairs: &[&Generated], classes: &[usize], actors: &[Option<u8>], reference: &[Vec<f32>], seed: u64) -> (RunFigures, Vec<Vec<f32>>) {
        let (logits, feats) = self.recognition.infer(pairs, &self.norm, 32);
        let predicted: Vec<usize> = logits.iter().map(|l| argmax(l)).collect();
        let accuracy = metrics::accuracy(&predicted, classes);
        let fid = metrics::fid_of(&feats, reference);
        let (diversity, _) = metrics::diversity(&feats, DIVERSITY_SET, seed);
        let true_prob = self.true_probability(pairs);
        let mc = true_prob.iter().filter(|&&p| p > 0.5).count() as f64 / pairs.len().max(1) as f64;
        let mut counts = vec![ClassCounts::default(); NUM_CLASSES];
        for ((&c, &p), &t) in classes.iter().zip(&predicted).zip(&true_prob) {
            counts[c].items += 1;
            counts[c].recognised += (p == c) as usize;
            counts[c].consistent += (t > 0.5) as usize;
        }
        let role_accuracy = self.role.as_ref().and_then(|role| {
            let asym: Vec<usize> = (0..pairs.len()).filter(|&k| actors[k].is_some()).collect();
            if asym.is_empty() {
                return None;
            }
            let chosen: Vec<&Generated> = asym.iter().map(|&k| pairs[k]).collect();
            let said = role.infer(&chosen, &self.norm, 32).0;
            let found: Vec<bool> = asym.iter().zip(&said).map(|(&k, l)| Some(argmax(l) as u8) == actors[k]).collect();
            for (&k, &f) in asym.iter().zip(&found) {
                counts[classes[k]].role_items += 1;
                counts[classes[k]].role_found += f as usize;
            }
            Some(found.iter().filter(|&&f| f).count() as f64 / asym.len() as f64)
        });
        (RunFigures { accuracy, fid, diversity, mc, role_accuracy, counts }, feats)
    }
}

/// A test item to generate: its pair, its manifest entry (the sentences) and its actor slot.
pub struct Item<'a> {
    pub example: &'a Example,
    pub entry: &'a SampleEntry,
    pub actor: Option<u8>,
}

/// One generator's pair for each item, with the item's texts by role (the actor's sentence to
/// the slot the item's actor is in, slot 1 where unknown; `single` gets the actor's sentence
/// alone) and its length; with `given` (a role), the item's person of that role is held fixed.
#[allow(clippy::too_many_arguments)]
pub fn generate_items<'a>(model: &Denoiser, norm: &Norm, diff: &Diffusion, encoder: &TextEncoder, data: &Path, items: &[Item<'a>], given: Option<&str>, sampling: &GenerationArgs, passes: usize, seed: u64) -> Result<Vec<Generated>> {
    let dev = model.device();
    let sentences: Vec<&str> = items
        .iter()
        .flat_map(|it| {
            let (act, rec) = (it.entry.sentence_actor.as_str(), it.entry.sentence_receiver.as_str());
            match (model.arch, it.actor) {
                (Arch::Single, _) => vec![act],
                (_, Some(1)) => vec![rec, act],
                _ => vec![act, rec],
            }
        })
        .collect();
    let feats = encoder.cached_features(&text::cache_file(data), &sentences)?.features;
    let per = model.arch.texts_per_pair();
    // The held person of a completion: the actor's slot, or the other one.
    let held = |it: &Item<'a>| -> Option<GivenPerson<'a>> {
        let actor = it.actor? as usize;
        let slot = if given? == "receiver" { 1 - actor } else { actor };
        Some(GivenPerson { slot, features: &it.example.pair.features[slot], state: it.example.pair.state[slot] })
    };
    let wanted: Vec<Wanted> = items.iter().enumerate().map(|(k, it)| Wanted { texts: feats[per * k..per * (k + 1)].iter().collect(), frames: it.example.pair.features[0].len().min(model.cfg.max_frames), given: held(it) }).collect();
    let longest = wanted.iter().map(|w| w.frames).max().unwrap_or(1);
    let text_len = feats.iter().map(|f| f.len).max().unwrap_or(0);
    model.check_batch(dev, 1, longest, text_len, "--batch")?;
    let (_, sampler) = sampling.resolve()?;
    let opts = Options { seed, sampler, guidance: sampling.guidance, batch: sampling.batch.min(sample::batch_that_fits(model, dev, longest, text_len, sampling.guidance).max(1)), passes };
    sample::generate(model, diff, norm, &wanted, &opts)
}

/// Diversity's subset size S_d.
pub const DIVERSITY_SET: usize = 300;

/// The actor slot of each example of `split`: the data's, else the labels file's, else none.
pub(crate) fn actor_slots(manifest: &Manifest, split: &str, examples: &[Example], labels: Option<&Path>) -> Result<Vec<Option<u8>>> {
    let roles: Option<RoleFile> = labels.map(|p| train::read_roles(p, manifest)).transpose()?;
    let test: Vec<_> = manifest.samples.iter().filter(|e| e.split == split).collect();
    Ok(examples
        .iter()
        .zip(test)
        .map(|(ex, e)| if ex.symmetric { None } else { ex.actor_slot.or_else(|| roles.as_ref().and_then(|r| r.samples.get(&e.id)).map(|l| l.actor_slot)) })
        .collect())
}

/// The two disjoint halves of `n` items for run `run` (the first holds `size` of them).
fn halves(n: usize, size: usize, seed: u64, run: usize) -> (Vec<usize>, Vec<usize>) {
    let mut perm: Vec<usize> = (0..n).collect();
    SplitMix::derive(seed, 80, run as u64).shuffle(&mut perm);
    let b = perm.split_off(n / 2);
    perm.truncate(size);
    (perm, b)
}

pub fn report(args: &EvalArgs) -> Result<Report> {
    let started = Instant::now();
    let (backend, sampler) = args.sampling.resolve()?;
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let manifest = dataset::read_manifest(&args.data)?;
    let split = args.split.as_str();
    let examples = load_examples(&args.data, &manifest, split)?;
    let slots = actor_slots(&manifest, split, &examples, args.labels.as_deref())?;
    let entries = manifest.samples.iter().filter(|e| e.split == split);
    // Completions need a role to hold: the asymmetric items with a known actor.
    let (test, (test_entries, actors)): (Vec<_>, (Vec<_>, Vec<_>)) = examples.into_iter().zip(entries.zip(slots)).filter(|(_, (_, a))| args.given.is_none() || a.is_some()).unzip();
    if test.len() < 4 {
        bail!("{}: the {split} split has {} samples; the metrics need at least 4", args.data.display(), test.len());
    }
    let half = test.len() / 2;
    let size = args.samples.unwrap_or(half);
    if size == 0 || size > half {
        bail!("--samples {size} must be between 1 and half the {split} split ({half})");
    }
    let dev = Device::open(backend)?;
    let evals = Evaluators::load(&dev, &args.evaluators, &manifest.hash)?;
    let models = args.checkpoint.iter().map(|p| sample::load_pair_model(&dev, p).with_context(|| format!("--checkpoint {}", p.display()))).collect::<Result<Vec<_>>>()?;
    if let (Some(_), Some(p)) = (&args.given, models.iter().zip(&args.checkpoint).find(|((m, _, _), _)| m.arch == Arch::Single).map(|(_, p)| p)) {
        bail!("--given: {} is a `single` model, which has no per-person sequence to hold fixed", p.display());
    }
    let encoder = args.sampling.text_encoder()?;
    let diff = Diffusion::new(&dev);
    let classes: Vec<usize> = test.iter().map(|e| e.class).collect();

    let mut gt_runs = Vec::new();
    let mut gen_runs: Vec<Vec<RunFigures>> = vec![Vec::new(); models.len()];
    for run in 0..args.runs {
        let seed = args.sampling.seed.wrapping_add(run as u64);
        let (a, b) = halves(test.len(), size, args.sampling.seed, run);
        let pairs_of = |idx: &[usize]| -> Vec<&Generated> { idx.iter().map(|&i| &test[i].pair).collect() };
        let reference = evals.recognition.infer(&pairs_of(&b), &evals.norm, 32).1;
        let a_classes: Vec<usize> = a.iter().map(|&i| classes[i]).collect();
        let a_actors: Vec<Option<u8>> = a.iter().map(|&i| actors[i]).collect();
        let (gt, _) = evals.score(&pairs_of(&a), &a_classes, &a_actors, &reference, seed);
        gt_runs.push(gt);
        for (m, (model, norm, _)) in models.iter().enumerate() {
            let items: Vec<Item> = a.iter().map(|&i| Item { example: &test[i], entry: test_entries[i], actor: actors[i] }).collect();
            let mut generated = generate_items(model, norm, &diff, &encoder, &args.data, &items, args.given.as_deref(), &args.sampling, args.resample as usize, seed)?;
            if args.reencode {
                generated = generated.iter().map(Generated::reencoded).collect::<Result<_>>().context("--reencode")?;
            }
            let refs: Vec<&Generated> = generated.iter().collect();
            gen_runs[m].push(evals.score(&refs, &a_classes, &a_actors, &reference, seed).0);
        }
        let per_run = started.elapsed().as_secs_f64() / (run + 1) as f64;
        eprintln!("eval: run {}/{} done, {:.0} s elapsed, ETA {:.0} s", run + 1, args.runs, started.elapsed().as_secs_f64(), per_run * (args.runs - run - 1) as f64);
    }
    let mut rows = vec![Row::of("ground truth".into(), gt_runs)];
    for ((model, _, _), (runs, path)) in models.iter().zip(gen_runs.into_iter().zip(&args.checkpoint)) {
        let held = args.given.as_ref().map_or(String::new(), |g| format!(", given {g}"));
        rows.push(Row::of(format!("{} ({}){held}", model.arch, path.display()), runs));
    }
    Ok(Report {
        data: args.data.display().to_string(),
        split: args.split.clone(),
        sampler: match sampler {
            Sampler::Ddpm => "ddpm 1000".into(),
            Sampler::Ddim { steps } => format!("ddim {steps}"),
        },
        guidance: args.sampling.guidance,
        given: args.given.clone(),
        reencoded: args.reencode,
        runs: args.runs,
        set_size: size,
        diversity_subset: DIVERSITY_SET.min(size),
        rows,
        seconds: started.elapsed().as_secs_f64(),
        cpu: engine::cpu_model_name(),
    })
}

/// The report as a Markdown table.
pub fn markdown(r: &Report) -> String {
    let pct = |i: &Interval| format!("{:.1} ± {:.1}", 100.0 * i.mean, 100.0 * i.half_width);
    let num = |i: &Interval| format!("{:.3} ± {:.3}", i.mean, i.half_width);
    let mut s = String::from("| | Accuracy (%) | FID | Diversity | MC (%) | Role accuracy (%) |\n|---|---|---|---|---|---|\n");
    for row in &r.rows {
        let role = row.role_accuracy.as_ref().map_or("-".to_string(), pct);
        s += &format!("| {} | {} | {} | {} | {} | {} |\n", row.name, pct(&row.accuracy), num(&row.fid), num(&row.diversity), pct(&row.mc), role);
    }
    s += &format!(
        "\n{} runs of {} {}interactions each of the {} split ({}{}{}); ± is 1.96·σ/√runs over the runs; Diversity over subsets of {}; {:.0} s on {}.\n",
        r.runs,
        r.set_size,
        r.given.as_ref().map_or(String::new(), |g| format!("asymmetric pairs (generated: each completed from its {g}), ")),
        r.split,
        r.sampler,
        r.guidance.map_or(String::new(), |g| format!(", guidance {g}")),
        if r.reencoded { "; generated pairs decoded to joints and encoded again" } else { "" },
        r.diversity_subset,
        r.seconds,
        r.cpu
    );
    // Per class, pooled over the runs: Accuracy, MC, and role accuracy where the class has roles.
    s += "\n| class |";
    for row in &r.rows {
        s += &format!(" {} |", row.name);
    }
    s += &format!("\n|---|{}\n", "---|".repeat(r.rows.len()));
    let share = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0}", 100.0 * v));
    for (c, info) in CLASSES.iter().enumerate() {
        s += &format!("| {} |", info.name);
        for row in &r.rows {
            let k = &row.classes[c];
            s += &match k.role_accuracy {
                Some(role) => format!(" {} / {} / {:.0} |", share(k.accuracy), share(k.mc), 100.0 * role),
                None => format!(" {} / {} |", share(k.accuracy), share(k.mc)),
            };
        }
        s += "\n";
    }
    s += "\nPer class, over all runs: Accuracy / MC / role accuracy (%; role accuracy for classes with an actor).\n";
    s
}

/// `--out`'s file with extension `ext`: FILE.md or FILE.json replaced, any other name kept
/// whole (`--out runs/ema0.25` writes `runs/ema0.25.md`, not `runs/ema0.md`).
pub fn out_file(out: &Path, ext: &str) -> PathBuf {
    match out.extension().and_then(|e| e.to_str()) {
        Some("md" | "json") => out.with_extension(ext),
        _ => {
            let mut name = out.as_os_str().to_owned();
            name.push(format!(".{ext}"));
            name.into()
        }
    }
}

pub fn run(args: EvalArgs) -> Result<()> {
    let r = report(&args)?;
    let table = markdown(&r);
    print!("{table}");
    if let Some(out) = &args.out {
        let (md, json) = (out_file(out, "md"), out_file(out, "json"));
        checkpoint::write_atomic(&md, table.as_bytes()).with_context(|| format!("cannot write {}", md.display()))?;
        checkpoint::write_atomic(&json, serde_json::to_string_pretty(&r)?.as_bytes()).with_context(|| format!("cannot write {}", json.display()))?;
        println!("wrote {} and {}", md.display(), json.display());
    }
    Ok(())
}
