//! The synthetic single-person set (`engine-cli data synth-solo`): determinism by seed, sentences
//! that name nobody else and are not the interaction set's, performers outside the interaction
//! set's, the files' shapes and rigid bones, motions that do what their names say, and the
//! two-person commands refusing it.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use model::motion::classes::CLASSES;
use model::motion::cli::{run_data, DataCommand};
use model::motion::dataset::{self, Manifest, SampleArrays, SoloArrays};
use model::motion::skeleton::{bone_lengths, HEAD, L_ANKLE, L_HIP, NUM_JOINTS, R_ANKLE, R_HIP, R_WRIST};
use model::motion::synth::{self, SynthConfig, SOLO_PROGRAMS};
use model::motion::{npy, probe};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-solo-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(dir: &Path, counts: [usize; 3], seed: u64) -> Manifest {
    synth::write_solo_dataset(dir, &SynthConfig { counts, seed }, false).unwrap()
}

fn all_sentences() -> Vec<&'static str> {
    SOLO_PROGRAMS.iter().flat_map(|p| p.phrasings.iter().copied()).collect()
}

#[test]
fn same_seed_same_data_other_seed_other_data() {
    let (a, b, c) = (temp_dir("a"), temp_dir("b"), temp_dir("c"));
    let ma = write(&a, [44, 4, 4], 3);
    let mb = write(&b, [44, 4, 4], 3);
    let mc = write(&c, [44, 4, 4], 4);
    assert_eq!(ma, mb);
    assert_eq!(ma.hash.len(), 64);
    assert_ne!(ma.hash, mc.hash);
    let e = &ma.samples[9];
    for f in ["features.npy", "state.npy", "joints.npy", "meta.json"] {
        assert_eq!(std::fs::read(a.join(&e.path).join(f)).unwrap(), std::fs::read(b.join(&e.path).join(f)).unwrap(), "{f}");
    }
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn sentences_are_many_distinct_and_name_nobody_else() {
    let sentences = all_sentences();
    let distinct: HashSet<&str> = sentences.iter().copied().collect();
    assert_eq!(distinct.len(), sentences.len(), "a phrasing is used twice");
    assert!(distinct.len() >= 40, "only {} sentences", distinct.len());
    let roles: HashSet<&str> = CLASSES.iter().flat_map(|c| [c.active, c.passive]).collect();
    for s in &sentences {
        assert!(s.starts_with("a person "), "'{s}' is not about one person");
        for part in ["other", "someone", "partner", "him", "her"] {
            assert!(!s.contains(part), "'{s}' contains '{part}'");
        }
        for word in s.split(|c: char| !c.is_ascii_alphabetic()) {
            assert!(!["people", "each", "them", "his", "anybody", "somebody"].contains(&word), "'{s}' has the word '{word}'");
        }
        assert!(!roles.contains(s), "'{s}' is an interaction sentence");
    }
    for p in &SOLO_PROGRAMS {
        assert!(p.phrasings.len() >= 2, "{}: a single phrasing", p.name);
    }
}

#[test]
fn performers_are_not_the_interaction_sets_and_splits_are_disjoint() {
    let pools: Vec<_> = (0..3).map(synth::solo_split_performers).collect();
    for (s, pool) in pools.iter().enumerate() {
        assert!(!pool.is_empty());
        assert!(pool.clone().all(|p| p >= synth::NUM_PERFORMERS), "split {s}: {pool:?} overlaps the interaction set's performers 0-39");
        for other in &pools[s + 1..] {
            assert!(pool.clone().all(|p| !other.contains(&p)), "{pool:?} and {other:?} overlap");
        }
    }
    let dir = temp_dir("performers");
    let m = write(&dir, [42, 10, 10], 2);
    for e in &m.samples {
        let pool = &pools[dataset::SPLITS.iter().position(|s| *s == e.split).unwrap()];
        assert_eq!(e.performers[0], e.performers[1], "{}", e.id);
        assert!(pool.contains(&(e.performers[0] as usize)), "{}: performer {} outside {pool:?}", e.id, e.performers[0]);
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn small_set_round_trips_with_one_person_and_rigid_bones() {
    let dir = temp_dir("roundtrip");
    let m = write(&dir, [30, 5, 5], 7);
    assert_eq!(dataset::read_solo_manifest(&dir).unwrap(), m);
    assert_eq!((m.persons, m.source.as_str(), m.fps, m.classes.len()), (1, "synthetic-solo", 20.0, SOLO_PROGRAMS.len()));
    assert!(!dir.join("norm.json").exists());
    let count = |s: &str| m.samples.iter().filter(|e| e.split == s).count();
    assert_eq!((count("train"), count("val"), count("test")), (30, 5, 5));
    for e in &m.samples {
        let prog = &SOLO_PROGRAMS[e.class_id];
        assert_eq!((e.class_name.as_str(), e.symmetric, e.actor_slot), (prog.name, true, None));
        assert!(prog.phrasings.contains(&e.sentence_actor.as_str()) && e.sentence_receiver == e.sentence_actor, "{}: {}", e.id, e.sentence_actor);
        assert_eq!(m.classes[e.class_id].active, prog.phrasings[0]);
        assert!((40..=100).contains(&e.frames), "{}: {} frames", e.id, e.frames);
        let folder = dir.join(&e.path);
        assert_eq!(npy::read(&folder.join("features.npy")).unwrap().shape, vec![1, e.frames, 263]);
        assert_eq!(npy::read(&folder.join("state.npy")).unwrap().shape, vec![1, 4]);
        assert_eq!(npy::read(&folder.join("joints.npy")).unwrap().shape, vec![1, e.frames + 1, NUM_JOINTS, 3]);
        let s = SoloArrays::read(&folder, Some(e.frames)).unwrap();
        assert_eq!((s.frames(), s.joints.len()), (e.frames, e.frames + 1));
        let rest = bone_lengths(&s.joints[0]);
        for (t, pose) in s.joints.iter().enumerate() {
            for (j, (l, l0)) in bone_lengths(pose).iter().zip(&rest).enumerate() {
                assert!((l - l0).abs() < 1e-4, "{}: bone {j} is {l0:.5} m at frame 0, {l:.5} at frame {t}", e.id);
            }
        }
        let lowest = s.joints.iter().flatten().map(|v| v.y).fold(f64::INFINITY, f64::min);
        assert!(lowest.abs() < 1e-6, "{}: lowest joint at {lowest} m, not on the floor", e.id);
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(folder.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["sentences"][0], e.sentence_actor.as_str());
    }
    // The two-person reader names the file and the shape it found.
    let first = dir.join(&m.samples[0].path);
    let err = SampleArrays::read(&first, None).err().expect("a one-person folder read as a pair").to_string();
    assert!(err.contains("features.npy") && err.contains("expected [2, N, 263]"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn two_person_commands_refuse_a_solo_set() {
    let dir = temp_dir("refuse");
    write(&dir, [3, 1, 1], 1);
    let err = run_data(DataCommand::Normalize { data: dir.clone() }).unwrap_err().to_string();
    let manifest = dir.join("manifest.json").display().to_string();
    assert!(err.contains(&manifest) && err.contains("single-person") && err.contains("interaction set's norm.json"), "{err}");
    assert!(!dir.join("norm.json").exists(), "normalize wrote norm.json anyway");
    let err = probe::run(&dir).expect_err("probe of a single-person set").to_string();
    assert!(err.contains(&manifest) && err.contains("single-person"), "{err}");
    // And the reader of single-person sets refuses an interaction set.
    let pairs = temp_dir("pairs");
    synth::write_dataset(&pairs, &SynthConfig { counts: [2, 1, 1], seed: 1 }, false).unwrap();
    let err = dataset::read_solo_manifest(&pairs).unwrap_err().to_string();
    assert!(err.contains("2 persons") && err.contains("synth-solo"), "{err}");
    for d in [dir, pairs] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn manifests_without_persons_are_of_pairs() {
    let m = Manifest::new("synthetic", Some(1), 20.0, "0".repeat(64), Vec::new());
    let mut json: serde_json::Value = serde_json::to_value(&m).unwrap();
    assert_eq!(json["persons"], 2);
    json.as_object_mut().unwrap().remove("persons");
    let old: Manifest = serde_json::from_value(json).unwrap();
    assert_eq!(old.persons, 2);
}

/// The joints of the first sample of the train split performing the program named `name`.
fn performance(name: &str, seed: u64) -> Vec<model::motion::skeleton::Pose> {
    let class = SOLO_PROGRAMS.iter().position(|p| p.name == name).unwrap_or_else(|| panic!("no program '{name}'"));
    synth::make_solo_sample(seed, 0, class).unwrap().arrays.joints
}

fn floor_distance(a: glam::DVec3, b: glam::DVec3) -> f64 {
    ((a.x - b.x).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

#[test]
fn motions_do_what_their_names_say() {
    for seed in 1..4 {
        let walk = performance("walk forward", seed);
        let travelled = floor_distance(walk[0][0], walk.last().unwrap()[0]);
        assert!(travelled > 1.2, "seed {seed}: a walk of {travelled:.2} m");
        let run = performance("run", seed);
        let speed = run.windows(11).map(|w| floor_distance(w[0][0], w[10][0]) / 0.5).fold(0.0, f64::max);
        assert!(speed > 1.8, "seed {seed}: a run at most {speed:.2} m/s");
        let jump = performance("jump in place", seed);
        let air = jump.iter().map(|p| p[L_ANKLE].y.min(p[R_ANKLE].y)).fold(0.0, f64::max) - jump[0][L_ANKLE].y.min(jump[0][R_ANKLE].y);
        assert!(air > 0.1, "seed {seed}: both feet at most {air:.2} m off the floor");
        let raise = performance("raise right hand", seed);
        assert!(raise.iter().any(|p| p[R_WRIST].y > p[HEAD].y + 0.15), "seed {seed}: the right hand never above the head");
        let squat = performance("squat and stand up", seed);
        let low = squat.iter().map(|p| p[0].y).fold(f64::INFINITY, f64::min);
        let (start, end) = (squat[0][0].y, squat.last().unwrap()[0].y);
        assert!(low < 0.65 * start && low < 0.65 * end, "seed {seed}: the pelvis goes from {start:.2} to {low:.2} m and ends at {end:.2}");
        for (name, side) in [("sidestep left", 1.0), ("sidestep right", -1.0)] {
            let step = performance(name, seed);
            let left = (step[0][L_HIP] - step[0][R_HIP]).normalize();
            let moved = (step.last().unwrap()[0] - step[0][0]).dot(left) * side;
            assert!(moved > 0.5, "seed {seed}: {name} moves {moved:.2} m that way");
        }
        let fall = performance("fall backwards", seed);
        let head = fall.last().unwrap()[HEAD].y;
        assert!(head < 0.8, "seed {seed}: the head ends {head:.2} m high after a fall");
    }
    // Per-sample variation: two performances of one program differ.
    assert_ne!(performance("wave", 1), performance("wave", 2));
}
