//! The evaluators: the placement they see, the mismatched pairs the consistency evaluator learns
//! to reject, a short training on a tiny synthetic set (all three beat chance by a wide margin,
//! time-shifted and re-placed partners rejected), checkpoints tied to their data set, and
//! `engine-cli eval` and `engine-cli consistency-check` end to end.

use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use model::eval::evaluator::{partner_view, state_at, EvalConfig, Evaluator, Kind};
use model::eval::check::{self, ConsistencyCheckArgs};
use model::eval::run::{self, EvalArgs};
use model::eval::train::{self as etrain, TrainEvaluatorArgs};
use model::motion::features::{decode, root_track, state_yaw};
use model::motion::synth::{self, SynthConfig};
use model::motion::{dataset, normalize};
use model::sample::Generated;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-evaluators-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A synthetic interaction of class `class` (a train sample of generator seed `seed`).
fn pair(class: usize, seed: u64) -> Generated {
    let s = synth::make_sample(seed, 0, class).unwrap();
    Generated { features: s.arrays.features, state: s.arrays.state }
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn each_person_sees_the_other_in_its_own_heading_frame_wherever_the_pair_stands() {
    // Standing still: person 1 at the origin facing +z, person 2 two metres ahead facing back.
    let still = vec![[0f32; 263]; 5];
    let p = Generated { features: [still.clone(), still], state: [state_at(DVec3::ZERO, 0.0), state_at(DVec3::new(0.0, 0.0, 2.0), std::f64::consts::PI)] };
    let rel = partner_view(&p);
    for (person, frames) in rel.iter().enumerate() {
        for frame in frames {
            assert!(close(&frame[..4], &[0.0, 2.0, -1.0, 0.0], 1e-5), "person {person} sees {frame:?}, want the other 2 m ahead, facing back");
        }
    }
    // A real pair moved and turned as a whole: the same placement, frame by frame.
    let p = pair(8, 3);
    let (turn, shift) = (0.7, DVec3::new(3.0, 0.0, -1.5));
    let moved = Generated {
        features: p.features.clone(),
        state: std::array::from_fn(|k| {
            let s = p.state[k];
            state_at(DQuat::from_rotation_y(turn) * DVec3::new(s[0] as f64, 0.0, s[1] as f64) + shift, state_yaw(&s) + turn)
        }),
    };
    let (a, b) = (partner_view(&p), partner_view(&moved));
    for person in 0..2 {
        assert!(a[person].iter().zip(&b[person]).all(|(x, y)| close(x, y, 1e-3)), "person {person}: placement changed when the pair moved as a whole");
    }
    assert!(a[0].iter().any(|x| x[0].abs() + x[1].abs() > 0.3), "the synthetic pair stands apart");
}

#[test]
fn mismatched_pairs_change_only_what_they_say() {
    let p = pair(4, 7);
    let f = p.features[0].len();
    // Shifted: person 2 starts where and how it was 15 frames in; person 1 is unchanged.
    let s = etrain::time_shifted(&p, 15).unwrap();
    assert_eq!(s.features[0].len(), f - 15);
    let (was, now) = (decode(&p.features[1], &p.state[1]), decode(&s.features[1], &s.state[1]));
    for j in 0..22 {
        assert!((was[15][j] - now[0][j]).length() < 1e-3, "joint {j}: the shifted partner moved in the world");
    }
    assert_eq!(s.state[0], p.state[0]);
    assert!(etrain::time_shifted(&p, (f - 5) as isize).is_none(), "a shift leaving too few frames is refused");
    // A partner from another pair of the class stands as it stood to its own partner.
    let other = pair(4, 11);
    let m = etrain::partner_from(&p, &other);
    assert!(close(&partner_view(&m)[0][0], &partner_view(&other)[0][0], 1e-4), "the borrowed partner's placement");
    assert_eq!(m.features[0][..], p.features[0][..m.features[0].len()]);
    // Moved by 1 m along x and turned by 90 degrees: person 2's track moves and turns.
    let r = etrain::replaced(&p, (1.0, 0.0), std::f64::consts::FRAC_PI_2);
    let (t0, t1) = (root_track(&p.features[1], &p.state[1]), root_track(&r.features[1], &r.state[1]));
    assert!(((t1[0].0 - t0[0].0) - DVec3::X).length() < 1e-5 && (t1[5].1 - t0[5].1 - std::f64::consts::FRAC_PI_2).abs() < 1e-5);
    let w = etrain::placement_swapped(&p);
    assert_eq!((w.state, &w.features[0]), ([p.state[1], p.state[0]], &p.features[0]));
}

/// A tiny synthetic data set with its normalisation.
fn tiny_set(dir: &Path, per_class: [usize; 3]) -> dataset::Manifest {
    synth::write_dataset(dir, &SynthConfig { counts: per_class.map(|n| 26 * n), seed: 5 }, false).unwrap()
}

fn train_args(data: &Path, out: &Path, kind: &str, steps: u64) -> TrainEvaluatorArgs {
    TrainEvaluatorArgs { data: data.into(), kind: kind.into(), out: out.into(), config: "tiny".into(), steps, batch: 16, lr: 3e-3, seed: 1, ema: etrain::DEFAULT_EMA, resume: false, backend: "cpu".into() }
}

#[test]
fn evaluators_trained_briefly_beat_chance_and_reject_shifted_and_replaced_partners() {
    let d = temp_dir("train");
    let data = d.join("data");
    let m = tiny_set(&data, [10, 3, 2]);
    let norm = normalize::read(&data).unwrap();
    let val = etrain::load_examples(&data, &m, "val").unwrap();
    let evals = d.join("evals");
    for (kind, steps) in [("recognition", 400), ("consistency", 1600), ("role", 200)] {
        etrain::run(train_args(&data, &evals.join(kind), kind, steps)).unwrap();
    }
    let load = |k: &str| Evaluator::load(&engine::Device::cpu(), &evals.join(k), &m.hash).unwrap().0;
    let v = etrain::validate(&load("recognition"), &norm, &val, 1);
    assert!(v.accuracy > 0.3, "recognition: {:.1}% on {} val pairs, chance is 3.8%", 100.0 * v.accuracy, v.items);
    let v = etrain::validate(&load("role"), &norm, &val, 1);
    assert!(v.accuracy > 0.8, "role: {:.1}% on {} val pairs, chance is 50%", 100.0 * v.accuracy, v.items);
    let consistency = load("consistency");
    let v = etrain::validate(&consistency, &norm, &val, 1);
    assert!(v.accuracy > 0.65 && v.true_accepted.unwrap() > 0.6, "consistency: {v:?}");
    // Each val pair against itself with the partner 2 s late, and moved 1 m and turned 90
    // degrees: the mismatched one must look less true, pair by pair.
    let long: Vec<&Generated> = val.iter().map(|e| &e.pair).filter(|p| p.features[0].len() >= 60).collect();
    let shifted: Vec<Generated> = long.iter().map(|p| etrain::time_shifted(p, 40).unwrap()).collect();
    let moved: Vec<Generated> = long.iter().map(|p| etrain::replaced(p, (1.0, 0.0), std::f64::consts::FRAC_PI_2)).collect();
    let p_true = etrain::true_probability(&consistency, &norm, &long);
    for (what, pairs) in [("shifted in time", &shifted), ("moved and turned", &moved)] {
        let p = etrain::true_probability(&consistency, &norm, &pairs.iter().collect::<Vec<_>>());
        let lower = p.iter().zip(&p_true).filter(|(m, t)| m < t).count() as f64 / p.len() as f64;
        println!("partners {what}: judged less true than the real partner in {:.0}% of {} pairs", 100.0 * lower, p.len());
        assert!(lower > if what == "shifted in time" { 0.65 } else { 0.85 }, "partners {what}: judged less true than the real partner in only {:.0}% of {} pairs ({v:?})", 100.0 * lower, p.len());
    }

    // An evaluator of another data set is refused, by name.
    let err = Evaluator::load(&engine::Device::cpu(), &evals.join("role"), "another-hash").err().unwrap();
    assert!(format!("{err:#}").contains("trained on data set"), "{err:#}");
    // A finished run resumes to nothing; a second run into the same folder is refused.
    let again = etrain::run(train_args(&data, &evals.join("role"), "role", 200)).err().unwrap();
    assert!(format!("{again:#}").contains("--resume"), "{again:#}");
    etrain::run(TrainEvaluatorArgs { resume: true, ..train_args(&data, &evals.join("role"), "role", 200) }).unwrap();

    // `eval` end to end with an untrained generator: the ground-truth row scores well, the
    // generated row (noise shaped by a random network) far worse.
    let gen = d.join("gen");
    let mut t = model::train::TrainArgs::with_defaults(&data, &gen);
    // (The paper's twin, without the person embedding: the figures below are this seed's.)
    (t.config, t.steps, t.batch, t.val_every, t.person_embedding) = ("tiny".into(), 1, 2, 0, false);
    model::train::run(t).unwrap();
    let args = EvalArgs {
        data: data.clone(),
        split: "test".into(),
        checkpoint: vec![gen],
        evaluators: evals.clone(),
        runs: 2,
        samples: Some(20),
        sampling: model::sample::GenerationArgs::ddim(5, 8),
        labels: None,
        out: Some(d.join("table")),
        given: None,
        resample: 1,
        reencode: false,
    };
    let r = run::report(&args).unwrap();
    print!("{}", run::markdown(&r));
    let (gt, g) = (&r.rows[0], &r.rows[1]);
    assert_eq!((r.rows.len(), r.set_size, gt.runs.len()), (2, 20, 2));
    assert!(gt.accuracy.mean > 0.3 && gt.mc.mean > 0.6 && gt.role_accuracy.as_ref().unwrap().mean > 0.8, "ground truth: {gt:?}");
    // (Not MC: the untrained generator's two persons barely move, and two persons standing
    // still fit each other; no mismatch is made of a pair that close to its truth.)
    // (FID between halves of 10 items varies by about ±5 from run to run, hence 4x, not more.)
    assert!(g.fid.mean > 4.0 * gt.fid.mean && g.accuracy.mean < gt.accuracy.mean && g.diversity.mean < 0.5 * gt.diversity.mean, "an untrained generator must score worse: {g:?} vs {gt:?}");
    // Per class, pooled over the runs: every item counted once, and with equal run sizes the
    // pooled Accuracy is the mean over the runs.
    for row in [gt, g] {
        assert_eq!(row.classes.iter().map(|c| c.items).sum::<usize>(), 2 * 20);
        let pooled: f64 = row.classes.iter().filter_map(|c| c.accuracy.map(|a| a * c.items as f64)).sum::<f64>() / 40.0;
        assert!((pooled - row.accuracy.mean).abs() < 1e-9, "{}: pooled {pooled} vs mean {}", row.name, row.accuracy.mean);
        let pooled_mc: f64 = row.classes.iter().filter_map(|c| c.mc.map(|m| m * c.items as f64)).sum::<f64>() / 40.0;
        assert!((pooled_mc - row.mc.mean).abs() < 1e-9, "{}: pooled MC {pooled_mc} vs mean {}", row.name, row.mc.mean);
        let role: Vec<_> = row.classes.iter().filter(|c| c.role_items > 0).collect();
        assert!(!role.is_empty() && role.iter().all(|c| c.role_accuracy.is_some()));
    }
    let symmetric_with_roles = gt.classes.iter().zip(model::motion::classes::CLASSES.iter()).filter(|(c, info)| info.symmetric && c.role_items > 0).count();
    assert_eq!(symmetric_with_roles, 0, "symmetric classes carry no role figures");
    // `--split val` scores the validation split (here larger than test: 30 items fit only there).
    let on_val = run::report(&EvalArgs { split: "val".into(), samples: Some(30), runs: 1, checkpoint: vec![], out: None, ..args.clone() }).unwrap();
    assert_eq!((on_val.split.as_str(), on_val.set_size), ("val", 30));
    assert!(run::report(&EvalArgs { samples: Some(30), runs: 1, checkpoint: vec![], out: None, ..args.clone() }).is_err());
    // Completions (`--given actor`) are scored on the asymmetric items only, ground truth too.
    let completed = run::report(&EvalArgs { given: Some("actor".into()), samples: Some(8), out: None, ..args.clone() }).unwrap();
    assert_eq!(completed.given.as_deref(), Some("actor"));
    for row in &completed.rows {
        for (c, info) in row.classes.iter().zip(model::motion::classes::CLASSES.iter()) {
            assert!(c.items == 0 || (!info.symmetric && c.role_items == c.items), "{}: class {} in a completion run: {c:?}", row.name, info.name);
        }
        assert_eq!(row.classes.iter().map(|c| c.items).sum::<usize>(), 2 * 8, "{}", row.name);
    }
    assert!(completed.rows[1].name.ends_with(", given actor"), "{}", completed.rows[1].name);
    // `--reencode` scores the generated pairs as their joints show them; the real pairs are the
    // same (ground-truth row unchanged), and the table says so.
    let decoded = run::report(&EvalArgs { reencode: true, out: None, ..args.clone() }).unwrap();
    assert!(decoded.reencoded && run::markdown(&decoded).contains("decoded to joints and encoded again"));
    assert_eq!(format!("{:?}", decoded.rows[0].accuracy), format!("{:?}", gt.accuracy));
    assert!((decoded.rows[0].mc.mean - gt.mc.mean).abs() < 1e-12 && (decoded.rows[0].fid.mean - gt.fid.mean).abs() < 1e-9);
    run::run(args).unwrap();
    let md = std::fs::read_to_string(d.join("table.md")).unwrap();
    assert!(md.contains("| ground truth |") && md.contains("| twin (") && md.contains("| punch/slap |"), "{md}");

    // `consistency-check`: graded mismatches of real pairs, then the generator's pairs.
    let check = ConsistencyCheckArgs { data: data.clone(), split: "val".into(), evaluators: evals.clone(), checkpoint: vec![d.join("gen")], samples: Some(24), sampling: model::sample::GenerationArgs::ddim(5, 8), labels: None, out: Some(d.join("check.json")) };
    let rows = check::report(&check).unwrap();
    print!("{}", check::markdown(&rows));
    assert_eq!(rows.len(), 1 + check::MOVES.len() + check::TURNS.len() + check::SHIFTS.len() + 1 + 4, "{rows:?}");
    let p = |start: &str| rows.iter().find(|r| r.pairs.starts_with(start)).unwrap_or_else(|| panic!("no row '{start}' in {rows:?}")).mean_probability;
    assert!(p("real pairs") > p("partner moved 0.5 m") + 0.1 && p("real pairs") > p("partner turned 60°") + 0.1, "{rows:?}");
    assert!(rows.iter().all(|r| r.shown > 0 && (0.0..=1.0).contains(&r.judged_true)), "{rows:?}");
    // A real pair decoded and encoded again is the same pair: the re-encoded row measures only
    // what the generator's redundant channels disagree on.
    let real = &val[0].pair;
    let again = real.reencoded().unwrap();
    for p in 0..2 {
        assert!(again.state[p].iter().zip(&real.state[p]).all(|(a, b)| (a - b).abs() < 1e-4), "state {p}: {:?} vs {:?}", again.state[p], real.state[p]);
        let worst = again.features[p].iter().zip(&real.features[p]).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0f32, f32::max);
        assert!(worst < 1e-3, "person {p}: re-encoded features differ by {worst}");
    }
    check::run(check).unwrap();
    assert!(std::fs::read_to_string(d.join("check.json")).unwrap().contains("\"judged_true\""));

    // A second consistency evaluator (another seed) beside the first makes a committee: MC
    // reads the mean of the two probabilities. A second recognition evaluator is refused.
    etrain::run(TrainEvaluatorArgs { seed: 2, ..train_args(&data, &evals.join("consistency-seed2"), "consistency", 200) }).unwrap();
    let dev = engine::Device::cpu();
    let committee = run::Evaluators::load(&dev, &evals, &m.hash).unwrap();
    assert_eq!(committee.consistency.len(), 2);
    let two = etrain::true_probability(&load("consistency-seed2"), &norm, &long);
    let mean = committee.true_probability(&long);
    assert!(p_true.iter().zip(&two).any(|(a, b)| (a - b).abs() > 1e-3), "the two seeds judge alike; the committee test shows nothing");
    for ((a, b), m) in p_true.iter().zip(&two).zip(&mean) {
        assert!((m - 0.5 * (a + b)).abs() < 1e-9, "committee {m} against members {a} and {b}");
    }
    let copy = evals.join("recognition-copy");
    std::fs::create_dir_all(&copy).unwrap();
    std::fs::copy(engine::checkpoint::resolve_checkpoint(&evals.join("recognition")).unwrap().model, copy.join(engine::checkpoint::MODEL_FILE)).unwrap();
    let err = run::Evaluators::load(&dev, &evals, &m.hash).err().unwrap();
    assert!(format!("{err:#}").contains("two recognition evaluators"), "{err:#}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn eval_out_keeps_a_dotted_name_whole() {
    assert_eq!(run::out_file(Path::new("runs/ema0.25"), "md"), Path::new("runs/ema0.25.md"));
    assert_eq!(run::out_file(Path::new("runs/table"), "json"), Path::new("runs/table.json"));
    assert_eq!(run::out_file(Path::new("runs/table.md"), "json"), Path::new("runs/table.json"));
}

#[test]
fn evaluator_configs_and_kinds_are_named() {
    assert!(EvalConfig::named("huge").is_err());
    assert_eq!("consistency".parse::<Kind>().unwrap(), Kind::Consistency);
    assert!("other".parse::<Kind>().is_err());
}

#[test]
fn a_mismatch_as_close_as_a_real_pair_is_not_made() {
    // Two persons who stand still, shifted in time against each other, are the true pair: no
    // negative is made of them. Nor when only one of them stands still: the other, shifted, is
    // where it was as the still one sees it, whichever slot it is in. The pair moving gives
    // shifted negatives.
    let walk = model::motion::classes::CLASSES.iter().position(|c| c.name == "walking apart").unwrap();
    // A long one: shifts of up to 2.5 s leave at least 1 s.
    let moving = (0..).map(|k| synth::make_sample(3, 0, walk + k * model::motion::classes::NUM_CLASSES).unwrap()).find(|s| s.arrays.features[0].len() >= 72).unwrap();
    let pair = Generated { features: moving.arrays.features.clone(), state: moving.arrays.state };
    let mut still = pair.clone();
    for p in 0..2 {
        // No yaw, root or joint velocity: the first pose held.
        let mut frame = pair.features[p][0];
        frame[0..3].fill(0.0);
        frame[193..259].fill(0.0);
        still.features[p] = vec![frame; pair.features[p].len()];
    }
    let mut one_still = pair.clone();
    one_still.features[0] = still.features[0].clone();
    assert_eq!(etrain::partner_gap(&pair, &pair), 0.0);
    let made = |pairs: &[&Generated], kind: etrain::Mismatch| {
        let examples: Vec<etrain::Example> = pairs.iter().map(|&p| etrain::Example { pair: p.clone(), class: walk, symmetric: true, actor_slot: None }).collect();
        let by_class = etrain::by_class(&examples);
        let mut r = model::denoiser::SplitMix::new(9);
        (0..40).filter(|_| etrain::mismatch(&examples, &by_class, 0, kind, &mut r).is_some()).count()
    };
    let shifted = etrain::Mismatch::TimeShifted;
    assert_eq!(made(&[&still], shifted), 0, "persons standing still, shifted in time, made negatives");
    assert_eq!(made(&[&one_still], shifted), 0, "a person walking away from one who stands still, shifted in time, made negatives");
    assert_eq!(made(&[&pair], shifted), 40, "persons walking apart, shifted by 1-2.5 s, did not always make a negative");
    // A same-class pair that differs from this one only in where person 2 stands: person 1
    // with that pair's person 2 is that real pair, though from person 1 its partner stands
    // a metre from the true one. (Walking apart, the two persons move alike, so a person beside
    // a copy of itself is as close to a real pair.)
    let moved = etrain::replaced(&pair, (0.0, 1.0), 0.0);
    assert!(etrain::partner_gap(&pair, &etrain::partner_from(&pair, &moved)) > 2.0 * etrain::MIN_PARTNER_GAP);
    assert_eq!(made(&[&pair, &moved], etrain::Mismatch::SameClassPartner), 0, "a real pair made a same-class negative");
    // Another motion altogether beside person 1 is far from both real pairs.
    let other = crate::pair(model::motion::classes::CLASSES.iter().position(|c| c.name == "kick").unwrap(), 3);
    assert!(made(&[&pair, &other], etrain::Mismatch::SameClassPartner) > 30, "partners from another pair made few negatives");
}

/// The hash of the default set (`engine-cli data synth --train 4000 --val 600 --test 600 --seed 1`),
/// which the committed evaluators and the shipped role evaluator were trained on.
const DEFAULT_SET: &str = "b740a9a5ec209ddd53251738dd87e63ffc23fa53593276d733a2415b9ce6252f";

#[test]
fn the_committed_evaluators_are_the_default_sets_and_judge_its_val_pairs() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights");
    let dev = engine::Device::cpu();
    // The exported layout (one model.safetensors per kind) loads as `eval --evaluators` reads it.
    let evals = run::Evaluators::load(&dev, &weights.join("evaluators"), DEFAULT_SET).unwrap();
    let shipped = Evaluator::load(&dev, &weights.join("default/role-evaluator.safetensors"), DEFAULT_SET);
    assert!(shipped.is_ok(), "the default model's role evaluator is of another data set: {:?}", shipped.err());
    // The set's first 156 val pairs (6 per class), made again in memory: what the evaluators
    // reported on the whole val split at the end of their training (recognition 92.5%, role
    // 99.7%, the three consistency seeds 96.8%, 97.1%, 96.2%), less a margin for the smaller
    // sample.
    let val: Vec<etrain::Example> = (0..156)
        .map(|i| {
            let s = synth::make_sample(1, 1, i).unwrap();
            etrain::Example { pair: Generated { features: s.arrays.features, state: s.arrays.state }, class: s.entry.class_id, symmetric: s.entry.symmetric, actor_slot: s.entry.actor_slot }
        })
        .collect();
    let consistency = evals.consistency.iter().map(|c| (c, 0.85));
    for (ev, floor) in [(&evals.recognition, 0.85), (evals.role.as_ref().unwrap(), 0.95)].into_iter().chain(consistency) {
        let v = etrain::validate(ev, &evals.norm, &val, 1);
        println!("{}: {:.1}% of {} val items", ev.kind.name(), 100.0 * v.accuracy, v.items);
        assert!(v.accuracy > floor, "{}: {:.1}% of {} val items of the default set, below {:.0}%", ev.kind.name(), 100.0 * v.accuracy, v.items, 100.0 * floor);
    }
}

#[test]
fn the_committed_consistency_committee_judges_the_default_sets_real_test_pairs_true() {
    // The benchmark's headroom: MC's ground-truth row at 95% or more. On the AMD EPYC that
    // trained them, the committee of three seeds judged 577 of the 600 real test pairs true
    // (96.2%; seed 1 alone 95.0%, the evaluator before it 89.8%); the floor leaves three pairs
    // to rounding that differs between CPUs' matmul kernels.
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights");
    let dev = engine::Device::cpu();
    let evals = run::Evaluators::load(&dev, &weights.join("evaluators"), DEFAULT_SET).unwrap();
    let test: Vec<Generated> = (0..600)
        .map(|i| {
            let s = synth::make_sample(1, 2, i).unwrap();
            Generated { features: s.arrays.features, state: s.arrays.state }
        })
        .collect();
    let refs: Vec<&Generated> = test.iter().collect();
    assert_eq!(evals.consistency.len(), 3, "weights/evaluators holds a committee of three consistency evaluators");
    let judged_true = evals.true_probability(&refs).iter().filter(|&&p| p > 0.5).count();
    println!("{judged_true} of {} real test pairs judged true", test.len());
    assert!(judged_true >= 574, "{judged_true} of {} real test pairs of the default set judged true, below 95.7%", test.len());
}
