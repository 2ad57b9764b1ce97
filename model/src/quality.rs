//! `engine-cli quality`: how generated motion compares with the data, measured on the network's
//! raw output (no smoothing after sampling). Test items are generated with their own texts and
//! lengths and measured beside the test split's own motion, per class and overall: joint speed
//! and acceleration, bone-length spread, the rigid fit's residual, foot skating, the two
//! persons' placement at frame 0 (pelvis distance, facing), their closest approach and
//! interpenetration.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use engine::Device;
use glam::DVec3;
use serde::Serialize;

use crate::denoiser::Arch;
use crate::diffusion::{Diffusion, Sampler};
use crate::motion::dataset::{self, SampleArrays};
use crate::motion::features::{self, FeatureFrame, STATE_DIM};
use crate::motion::skeleton::{bone_lengths, Pose, FOOT_LEFT, FOOT_RIGHT, NUM_JOINTS};
use crate::motion::{bvh, synth};
use crate::sample::{self, Generated, GenerationArgs, Options, Wanted};
use crate::text;

#[derive(Args, Clone, Debug)]
pub struct QualityArgs {
    /// A run folder (its latest checkpoint), a ckpt-STEP folder or a model.safetensors file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The data set whose test split is generated and measured.
    #[arg(long)]
    pub data: PathBuf,
    /// Test items to generate, spread over the classes; beyond the split's size the items
    /// repeat, each time with fresh noise.
    #[arg(long, default_value_t = 100)]
    pub samples: usize,
    /// Only these classes of the data set, comma-separated (default: all): their test items are
    /// generated and measured, and the test split's figures are over them too.
    #[arg(long, value_delimiter = ',')]
    pub classes: Vec<String>,
    #[command(flatten)]
    pub sampling: GenerationArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The figures of a set of interactions, each interaction weighing the same.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Figures {
    pub count: usize,
    /// Mean joint speed, m/s.
    pub joint_speed: f64,
    /// Mean joint acceleration, m/s².
    pub joint_accel: f64,
    /// Relative spread (std / mean over time) of each bone's length in the raw positions: mean
    /// over bones, and the largest.
    pub bone_spread_mean: f64,
    pub bone_spread_max: f64,
    /// Mean distance between the rigid fit (joints.npy) and the raw positions, m.
    pub fit_residual: f64,
    /// Mean horizontal speed of the foot joints on frames labelled as in contact, m/s.
    pub foot_skate: f64,
    /// Distance between the two pelvises at frame 0, m.
    pub start_distance: f64,
    /// The smallest distance between the two pelvises over the frames, m: with the frame-0
    /// distance it tells a start placed wrong from a walk of the wrong length.
    pub closest_distance: f64,
    /// Angle between each person's heading and the direction to the other at frame 0, degrees.
    pub facing_deg: f64,
    /// Share of frames where a joint of one person comes within 10 cm of one of the other's.
    pub interpenetration: f64,
}

/// Per-interaction values, averaged into [`Figures`].
#[derive(Clone, Copy, Default)]
struct One {
    speed: f64,
    accel: f64,
    spread_mean: f64,
    spread_max: f64,
    residual: f64,
    skate: f64,
    distance: f64,
    closest: f64,
    facing: f64,
    interpenetration: f64,
}

const CONTACT_CLOSER_THAN: f64 = 0.10;

/// Measures one interaction from its features and states (raw joints decoded as `sample` does).
fn measure(feats: &[Vec<FeatureFrame>; 2], state: &[[f32; STATE_DIM]; 2]) -> One {
    let fps = synth::FPS;
    let joints: [Vec<Pose>; 2] = std::array::from_fn(|p| features::decode(&feats[p], &state[p]));
    let mut o = One::default();
    let (mut n_speed, mut n_accel, mut n_skate, mut skate) = (0usize, 0usize, 0usize, 0.0);
    for (p, clip) in joints.iter().enumerate() {
        for w in clip.windows(2) {
            o.speed += (0..NUM_JOINTS).map(|j| (w[1][j] - w[0][j]).length() * fps).sum::<f64>();
            n_speed += NUM_JOINTS;
        }
        for w in clip.windows(3) {
            o.accel += (0..NUM_JOINTS).map(|j| (w[2][j] - 2.0 * w[1][j] + w[0][j]).length() * fps * fps).sum::<f64>();
            n_accel += NUM_JOINTS;
        }
        let lengths: Vec<[f64; NUM_JOINTS]> = clip.iter().map(bone_lengths).collect();
        let mut spreads = Vec::with_capacity(NUM_JOINTS - 1);
        for b in 1..NUM_JOINTS {
            let n = lengths.len() as f64;
            let mean = lengths.iter().map(|l| l[b]).sum::<f64>() / n;
            let var = lengths.iter().map(|l| (l[b] - mean).powi(2)).sum::<f64>() / n;
            spreads.push(if mean > 1e-9 { var.sqrt() / mean } else { 0.0 });
        }
        o.spread_mean += spreads.iter().sum::<f64>() / spreads.len() as f64 / 2.0;
        o.spread_max = o.spread_max.max(spreads.iter().copied().fold(0.0, f64::max));
        let fit = bvh::rigid_fit(clip);
        o.residual += fit.iter().zip(clip).map(|(a, b)| (0..NUM_JOINTS).map(|j| (a[j] - b[j]).length()).sum::<f64>()).sum::<f64>() / (clip.len() * NUM_JOINTS) as f64 / 2.0;
        // Contact labels k = 0..4 of feature frame t describe the step t -> t + 1 of these joints.
        for (t, f) in feats[p].iter().enumerate() {
            for (k, &j) in FOOT_LEFT.iter().chain(FOOT_RIGHT.iter()).enumerate() {
                if f[259 + k] > 0.5 && t + 1 < clip.len() {
                    let d = clip[t + 1][j] - clip[t][j];
                    skate += DVec3::new(d.x, 0.0, d.z).length() * fps;
                    n_skate += 1;
                }
            }
        }
    }
    o.speed /= n_speed.max(1) as f64;
    o.accel /= n_accel.max(1) as f64;
    o.skate = skate / n_skate.max(1) as f64;
    let (r1, r2) = (joints[0][0][0], joints[1][0][0]);
    let between = DVec3::new(r2.x - r1.x, 0.0, r2.z - r1.z);
    o.distance = between.length();
    for (p, towards) in [(0, between), (1, -between)] {
        let yaw = features::state_yaw(&state[p]);
        let heading = DVec3::new(yaw.sin(), 0.0, yaw.cos());
        let cos = heading.dot(towards.normalize_or_zero()).clamp(-1.0, 1.0);
        o.facing += cos.acos().to_degrees() / 2.0;
    }
    let frames = joints[0].len().min(joints[1].len());
    o.closest = (0..frames).map(|t| DVec3::new(joints[1][t][0].x - joints[0][t][0].x, 0.0, joints[1][t][0].z - joints[0][t][0].z).length()).fold(f64::INFINITY, f64::min);
    let close = (0..frames).filter(|&t| joints[0][t].iter().any(|a| joints[1][t].iter().any(|b| (*a - *b).length() < CONTACT_CLOSER_THAN))).count();
    o.interpenetration = close as f64 / frames.max(1) as f64;
    o
}

fn average(items: &[One]) -> Figures {
    let n = items.len().max(1) as f64;
    let mean = |f: fn(&One) -> f64| items.iter().map(f).sum::<f64>() / n;
    Figures {
        count: items.len(),
        joint_speed: mean(|o| o.speed),
        joint_accel: mean(|o| o.accel),
        bone_spread_mean: mean(|o| o.spread_mean),
        bone_spread_max: items.iter().map(|o| o.spread_max).fold(0.0, f64::max),
        fit_residual: mean(|o| o.residual),
        foot_skate: mean(|o| o.skate),
        start_distance: mean(|o| o.distance),
        closest_distance: mean(|o| o.closest),
        facing_deg: mean(|o| o.facing),
        interpenetration: mean(|o| o.interpenetration),
    }
}

#[derive(Debug, Serialize)]
pub struct ClassRow {
    pub class: String,
    pub generated: Figures,
    pub data: Figures,
}

/// The report: overall and per class, the generated items beside the whole test split.
#[derive(Debug, Serialize)]
pub struct Report {
    pub checkpoint: String,
    pub sampler: String,
    pub overall: ClassRow,
    pub classes: Vec<ClassRow>,
    /// Generated vs the test split: the largest per-class gap of the mean frame-0 distance (m)
    /// and the mean per-class gap of the mean facing angle (degrees).
    pub placement: PlacementGaps,
    /// The same gaps scored by real motion: as many train-split items per class as were
    /// generated, against the same test split. With a few test items per class the class means
    /// are noisy, and this is the gap a generator that matched the data exactly would show.
    pub placement_of_real_motion: PlacementGaps,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct PlacementGaps {
    pub worst_distance_gap: f64,
    pub mean_facing_gap: f64,
}

impl PlacementGaps {
    /// The gaps of each class's figures (`pairs` of candidate, reference) against the reference.
    fn of<'a>(pairs: impl Iterator<Item = (&'a Figures, &'a Figures)>) -> PlacementGaps {
        let (mut worst, mut facing, mut n) = (0.0f64, 0.0, 0usize);
        for (c, r) in pairs {
            worst = worst.max((c.start_distance - r.start_distance).abs());
            facing += (c.facing_deg - r.facing_deg).abs();
            n += 1;
        }
        PlacementGaps { worst_distance_gap: worst, mean_facing_gap: facing / n.max(1) as f64 }
    }
}

/// The ids of the classes `--classes` names (a name, or one of its '/'-separated parts, e.g.
/// "punch" of "punch/slap"), or None for all classes.
fn class_ids(manifest: &dataset::Manifest, names: &[String]) -> Result<Option<Vec<usize>>> {
    if names.is_empty() {
        return Ok(None);
    }
    let ids = names
        .iter()
        .map(|name| {
            let name = name.trim();
            match manifest.classes.iter().find(|c| crate::motion::classes::names_class(name, &c.name)) {
                Some(c) => Ok(c.id),
                None => bail!("--classes: no class '{name}'; this data set's are {}", manifest.classes.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")),
            }
        })
        .collect::<Result<_>>()?;
    Ok(Some(ids))
}

/// `count` items spread over the classes: round robin over the classes in manifest order, a
/// class's items repeating once all of them are taken.
fn pick<T: Clone>(by_class: &BTreeMap<usize, Vec<T>>, count: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(count);
    let mut round = 0;
    while out.len() < count && by_class.values().any(|v| !v.is_empty()) {
        for items in by_class.values().filter(|v| !v.is_empty()) {
            if out.len() < count {
                out.push(items[round % items.len()].clone());
            }
        }
        round += 1;
    }
    out
}

/// The figures of one interaction given by its (raw) features and initial states.
pub fn measure_one(feats: &[Vec<FeatureFrame>; 2], state: &[[f32; STATE_DIM]; 2]) -> Figures {
    average(&[measure(feats, state)])
}

pub fn run(args: QualityArgs) -> Result<()> {
    let report = report(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// Generates the test items and measures them beside the test split.
pub fn report(args: &QualityArgs) -> Result<Report> {
    let (backend, sampler) = args.sampling.resolve()?;
    if args.samples == 0 {
        bail!("--samples must be at least 1");
    }
    let dev = Device::open(backend)?;
    let (model, norm, _) = sample::load_pair_model(&dev, &args.checkpoint)?;
    let manifest = dataset::read_manifest(&args.data)?;
    let wanted_classes = class_ids(&manifest, &args.classes).map_err(|e| anyhow::anyhow!("{}: {e}", args.data.display()))?;
    let test: Vec<_> = manifest.samples.iter().filter(|e| e.split == "test" && wanted_classes.as_ref().is_none_or(|w| w.contains(&e.class_id))).collect();
    if test.is_empty() {
        bail!("{}: the data set has no test samples{}", args.data.display(), if args.classes.is_empty() { "" } else { " of those classes" });
    }
    let mut by_class: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, e) in test.iter().enumerate() {
        by_class.entry(e.class_id).or_default().push(i);
    }
    let chosen = pick(&by_class, args.samples);

    // The data's figures over the whole test split, measured like the generated ones.
    let mut data: Vec<(usize, One)> = Vec::with_capacity(test.len());
    for e in &test {
        let a = SampleArrays::read(&args.data.join(&e.path), Some(e.frames))?;
        data.push((e.class_id, measure(&a.features, &a.state)));
    }

    // The texts each item was trained with: per slot, or the actor's sentence for `single`.
    let per = model.arch.texts_per_pair();
    let sentences: Vec<&str> = chosen.iter().flat_map(|&i| if model.arch == Arch::Single { vec![test[i].sentence_actor.as_str()] } else { test[i].slot_sentences().to_vec() }).collect();
    let encoder = args.sampling.text_encoder()?;
    let feats = encoder.cached_features(&text::cache_file(&args.data), &sentences)?.features;
    let max = model.cfg.max_frames;
    let wanted: Vec<Wanted> = chosen.iter().enumerate().map(|(k, &i)| Wanted { texts: feats[per * k..per * (k + 1)].iter().collect(), frames: test[i].frames.min(max), given: None }).collect();
    let diff = Diffusion::new(&dev);
    let longest = wanted.iter().map(|w| w.frames).max().unwrap_or(1);
    let text_len = feats.iter().map(|f| f.len).max().unwrap_or(0);
    model.check_batch(&dev, 1, longest, text_len, "--batch")?;
    let batch = args.sampling.batch.min(sample::batch_that_fits(&model, &dev, longest, text_len, args.sampling.guidance).max(1));
    let opts = Options { seed: args.sampling.seed, sampler, guidance: args.sampling.guidance, batch, passes: 1 };
    let out: Vec<Generated> = sample::generate(&model, &diff, &norm, &wanted, &opts)?;
    let generated: Vec<(usize, One)> = chosen.iter().zip(&out).map(|(&i, g)| (test[i].class_id, measure(&g.features, &g.state))).collect();

    let of = |set: &[(usize, One)], class: Option<usize>| -> Figures {
        let items: Vec<One> = set.iter().filter(|(c, _)| class.is_none_or(|k| *c == k)).map(|(_, o)| *o).collect();
        average(&items)
    };
    // Per class generated, beside the test split and beside real motion: as many train items of
    // the class as were generated.
    let mut classes = Vec::new();
    let mut real_figures = Vec::new();
    for &c in by_class.keys() {
        let g = of(&generated, Some(c));
        if g.count == 0 {
            continue;
        }
        let mut items = Vec::new();
        for e in manifest.samples.iter().filter(|e| e.split == "train" && e.class_id == c).take(g.count) {
            let a = SampleArrays::read(&args.data.join(&e.path), Some(e.frames))?;
            items.push(measure(&a.features, &a.state));
        }
        real_figures.push(average(&items));
        classes.push(ClassRow { class: manifest.classes[c].name.clone(), generated: g, data: of(&data, Some(c)) });
    }
    let placement = PlacementGaps::of(classes.iter().map(|r| (&r.generated, &r.data)));
    let placement_of_real_motion = PlacementGaps::of(real_figures.iter().zip(&classes).filter(|(f, _)| f.count > 0).map(|(f, r)| (f, &r.data)));
    Ok(Report {
        checkpoint: args.checkpoint.display().to_string(),
        sampler: match sampler {
            Sampler::Ddpm => "ddpm".into(),
            Sampler::Ddim { steps } => format!("ddim {steps}"),
        },
        overall: ClassRow { class: "all".into(), generated: of(&generated, None), data: of(&data, None) },
        classes,
        placement,
        placement_of_real_motion,
    })
}

fn print_table(r: &Report) {
    println!("{} ({}), generated / test data; raw output, no filtering", r.checkpoint, r.sampler);
    println!(
        "{:<28} {:>5} {:>13} {:>13} {:>13} {:>11} {:>13} {:>13} {:>13} {:>13} {:>11}",
        "class", "n", "speed m/s", "accel m/s2", "bone spread", "fit res m", "skate m/s", "dist0 m", "closest m", "facing deg", "interpen"
    );
    let row = |name: &str, g: &Figures, d: &Figures| {
        println!(
            "{:<28} {:>5} {:>6.2}/{:<6.2} {:>6.2}/{:<6.2} {:>6.3}/{:<6.3} {:>11.3} {:>6.2}/{:<6.2} {:>6.2}/{:<6.2} {:>6.2}/{:<6.2} {:>6.1}/{:<6.1} {:>5.2}/{:<5.2}",
            name, g.count, g.joint_speed, d.joint_speed, g.joint_accel, d.joint_accel, g.bone_spread_mean, d.bone_spread_mean, g.fit_residual, g.foot_skate, d.foot_skate, g.start_distance, d.start_distance, g.closest_distance, d.closest_distance, g.facing_deg, d.facing_deg, g.interpenetration, d.interpenetration
        );
    };
    for c in &r.classes {
        row(&c.class, &c.generated, &c.data);
    }
    row("all", &r.overall.generated, &r.overall.data);
    let (g, d) = (&r.overall.generated, &r.overall.data);
    println!(
        "acceleration {:.2}x the data's, speed {:.2}x; bone spread max {:.3}; frame-0 distance gap per class at most {:.2} m; facing gap {:.1} deg on average",
        g.joint_accel / d.joint_accel.max(1e-12),
        g.joint_speed / d.joint_speed.max(1e-12),
        g.bone_spread_max,
        r.placement.worst_distance_gap,
        r.placement.mean_facing_gap
    );
    println!(
        "real motion (train items, as many per class) against the same test split: frame-0 distance gap at most {:.2} m, facing gap {:.1} deg on average",
        r.placement_of_real_motion.worst_distance_gap, r.placement_of_real_motion.mean_facing_gap
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_closest_approach_is_where_hugs_meet_and_the_start_where_walks_apart_begin() {
        // On the synthetic set's own motion: a hug starts apart and ends in contact; walking apart
        // is closest at its start.
        let dir = std::env::temp_dir().join(format!("duet-quality-closest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        synth::write_dataset(&dir, &synth::SynthConfig { counts: [26, 0, 52], seed: 4 }, false).unwrap();
        let manifest = dataset::read_manifest(&dir).unwrap();
        let (mut hugs, mut apart) = (0, 0);
        for e in manifest.samples.iter().filter(|e| e.class_name == "hugging" || e.class_name == "walking apart") {
            let a = SampleArrays::read(&dir.join(&e.path), Some(e.frames)).unwrap();
            let f = measure_one(&a.features, &a.state);
            assert!(f.closest_distance <= f.start_distance + 1e-9, "{}: closest {} beyond the start {}", e.id, f.closest_distance, f.start_distance);
            if e.class_name == "hugging" {
                assert!(f.closest_distance < 0.5 && f.start_distance > f.closest_distance + 0.3, "{}: hug from {:.2} m to {:.2} m", e.id, f.start_distance, f.closest_distance);
                hugs += 1;
            } else {
                assert!((f.start_distance - f.closest_distance).abs() < 0.05, "{}: walking apart from {:.2} m, closest {:.2} m", e.id, f.start_distance, f.closest_distance);
                apart += 1;
            }
        }
        assert!(hugs > 0 && apart > 0, "{hugs} hugs, {apart} walks apart in the set");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn classes_are_named_whole_or_by_a_part_and_unknown_ones_are_listed() {
        let m = dataset::Manifest::new("synthetic", Some(1), 20.0, String::new(), vec![]);
        assert_eq!(class_ids(&m, &[]).unwrap(), None);
        let id = |name: &str| m.classes.iter().find(|c| c.name == name).unwrap().id;
        let got = class_ids(&m, &["follow".into(), " slap".into()]).unwrap();
        assert_eq!(got, Some(vec![id("follow"), id("punch/slap")]));
        let err = class_ids(&m, &["dance".into()]).unwrap_err().to_string();
        assert!(err.contains("'dance'") && err.contains("exchange things"), "{err}");
    }

    #[test]
    fn pick_goes_round_the_classes_and_repeats_their_items() {
        let by_class: BTreeMap<usize, Vec<&str>> = [(0, vec!["a0", "a1"]), (1, vec!["b0"]), (2, vec![])].into_iter().collect();
        assert_eq!(pick(&by_class, 2), ["a0", "b0"]);
        assert_eq!(pick(&by_class, 5), ["a0", "b0", "a1", "b0", "a0"]);
        assert!(pick(&BTreeMap::<usize, Vec<&str>>::new(), 3).is_empty());
    }

    #[test]
    fn placement_gaps_are_the_worst_distance_and_the_mean_facing_gap() {
        let f = |d: f64, a: f64| Figures { start_distance: d, facing_deg: a, ..Figures::default() };
        let (c, r) = ([f(1.0, 10.0), f(2.5, 0.0)], [f(1.5, 4.0), f(2.4, 2.0)]);
        let g = PlacementGaps::of(c.iter().zip(&r));
        assert!((g.worst_distance_gap - 0.5).abs() < 1e-12 && (g.mean_facing_gap - 4.0).abs() < 1e-12, "{g:?}");
    }
}
