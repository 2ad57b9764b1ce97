//! `engine-cli label`: alignment by the annotated pairs, roles.json that `train --labels`
//! reads, no use of the true actor slots beyond the annotated pairs, and `--labels oracle`
//! refused where the data set has no true slots.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use model::denoiser::{Arch, Config};
use model::label::{self, Assessment, LabelArgs};
use model::motion::dataset;
use model::motion::synth::{self, SynthConfig};
use model::train::{self, RoleFile};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-label-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn args(data: &Path, out: &Path, annotated: usize) -> LabelArgs {
    LabelArgs {
        data: data.to_path_buf(),
        annotated,
        out: out.to_path_buf(),
        config: "tiny".into(),
        steps: 20,
        batch: 4,
        lr: 2e-4,
        seed: 3,
        noise_draws: 2,
        anchor_share: 0.5,
        t_range: "100,700".into(),
        backend: "cpu".into(),
        resume: false,
    }
}

/// An assessment whose better assignment puts w1 on `slot`.
fn prefers(slot: u8) -> Assessment {
    if slot == 0 {
        Assessment { a: 1.0, b: 2.0, per_draw: vec![] }
    } else {
        Assessment { a: 2.0, b: 1.0, per_draw: vec![] }
    }
}

#[test]
fn alignment_follows_the_majority_of_the_annotated_pairs_even_with_one() {
    let d = temp_dir("align");
    let m = synth::write_dataset(&d, &SynthConfig { counts: [26 * 4, 0, 0], seed: 2 }, false).unwrap();
    let train_ids: Vec<usize> = (0..m.samples.len()).collect();
    // w1 goes to the actor in every pair of rank 0, to the receiver in every other pair.
    let assessed: BTreeMap<usize, Assessment> = train_ids
        .iter()
        .filter(|&&i| !m.samples[i].symmetric)
        .map(|&i| {
            let e = &m.samples[i];
            let actor = e.actor_slot.unwrap();
            (i, prefers(if e.annotation_rank == 0 { actor } else { 1 - actor }))
        })
        .collect();
    let k1 = label::align(&m, &train_ids, &assessed, 1).unwrap();
    assert_eq!(k1.len(), 17);
    assert!(k1.values().all(|&w1_is_actor| w1_is_actor), "K = 1: the one annotated pair says w1 is the actor");
    // With all four pairs per class annotated, three say the opposite.
    let k4 = label::align(&m, &train_ids, &assessed, 4).unwrap();
    assert!(k4.values().all(|&w1_is_actor| !w1_is_actor), "K = 4: the majority says w2 is the actor");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn labels_ignore_the_true_slots_beyond_the_annotated_pairs_and_train_reads_them() {
    let root = temp_dir("peek");
    let data = root.join("data");
    let m = synth::write_dataset(&data, &SynthConfig { counts: [52, 0, 26], seed: 4 }, false).unwrap();
    let k = 1;
    let first = root.join("roles.json");
    label::run(args(&data, &first, k)).unwrap();
    // The same data with every true slot outside the annotated pairs removed.
    let mut blind = m.clone();
    for e in blind.samples.iter_mut().filter(|e| e.annotation_rank >= k) {
        e.actor_slot = None;
    }
    std::fs::write(data.join("manifest.json"), serde_json::to_string_pretty(&blind).unwrap()).unwrap();
    let second = root.join("roles-blind.json");
    label::run(args(&data, &second, k)).unwrap();
    assert_eq!(std::fs::read(&first).unwrap(), std::fs::read(&second).unwrap(), "roles.json changed when the unannotated true slots were removed");
    std::fs::write(data.join("manifest.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();

    // Every asymmetric train pair is labelled; the file round-trips and `train` reads it.
    let roles: RoleFile = serde_json::from_str(&std::fs::read_to_string(&first).unwrap()).unwrap();
    assert_eq!(roles.dataset, m.hash);
    let asym: Vec<&str> = m.samples.iter().filter(|e| e.split == "train" && !e.symmetric).map(|e| e.id.as_str()).collect();
    assert_eq!(roles.samples.keys().map(String::as_str).collect::<Vec<_>>(), asym);
    assert!(roles.samples.values().all(|r| r.actor_slot <= 1 && r.confidence >= 0.0));
    let again: RoleFile = serde_json::from_str(&serde_json::to_string(&roles).unwrap()).unwrap();
    assert_eq!(serde_json::to_string(&again).unwrap(), serde_json::to_string(&roles).unwrap());
    let cfg = Config::named("tiny").unwrap();
    let (set, _, _) = train::load_data(&data, None, Arch::Twin, &cfg, first.to_str().unwrap(), &train::default_text_model()).unwrap();
    assert_eq!(set.items.len(), 52);
    // The labelling model is kept beside roles.json, and a second run there is refused.
    assert!(label::run_folder(&first).join("latest").is_file());
    let e = label::run(args(&data, &first, k)).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn oracle_labels_are_refused_without_true_actor_slots() {
    let d = temp_dir("ntu-like");
    let mut m = synth::write_dataset(&d, &SynthConfig { counts: [26, 0, 0], seed: 6 }, false).unwrap();
    // As the NTU converter writes them: the data say only the class.
    for e in m.samples.iter_mut() {
        e.actor_slot = None;
    }
    std::fs::write(d.join("manifest.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let cfg = Config::named("tiny").unwrap();
    let e = train::load_data(&d, None, Arch::Twin, &cfg, "oracle", &train::default_text_model()).err().expect("oracle refused").to_string();
    assert!(e.contains("engine-cli label") && e.contains("actor"), "{e}");
    assert_eq!(dataset::read_manifest(&d).unwrap().samples.len(), 26);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn pit_labels_agree_with_the_true_actors_where_the_roles_are_clear() {
    // Blows and shoves: the actor strikes, the receiver reels after the contact. Actor slots
    // are drawn 50/50, so a labeller that learned nothing scores about half.
    let root = temp_dir("easy");
    let data = root.join("data");
    let mut m = synth::write_dataset(&data, &SynthConfig { counts: [26 * 14, 0, 0], seed: 7 }, false).unwrap();
    let clear = ["punch/slap", "kick", "push", "knock over", "hit with something", "step on foot"];
    m.samples.retain(|e| clear.contains(&e.class_name.as_str()));
    let slots: Vec<u8> = m.samples.iter().map(|e| e.actor_slot.unwrap()).collect();
    let first = slots.iter().filter(|&&s| s == 0).count();
    assert!(first * 3 > slots.len() && first * 3 < 2 * slots.len(), "actor slots {first} of {} in slot 1", slots.len());
    std::fs::write(data.join("manifest.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let out = root.join("roles.json");
    let outcome = label::label(&LabelArgs { steps: EASY_STEPS, batch: 8, noise_draws: 4, annotated: 3, ..args(&data, &out, 3) }).unwrap();
    let (mut right, mut n) = (0.0, 0usize);
    for c in &outcome.classes {
        if c.pairs > 0 {
            right += c.agreement.unwrap() * c.pairs as f64;
            n += c.pairs;
        }
    }
    let agreement = right / n as f64;
    assert_eq!(n, m.samples.len());
    eprintln!("easy set: PIT labels agree with the true actors in {:.1}% of {n} pairs", 100.0 * agreement);
    assert!(agreement > 0.9, "PIT labels agree with the true actors in {:.1}% of {n} pairs", 100.0 * agreement);
    let _ = std::fs::remove_dir_all(&root);
}

/// Labelling model steps of the easy-set test (tiny config, batch 8).
const EASY_STEPS: u64 = 800;

#[test]
fn ctrl_c_saves_a_checkpoint_and_writes_no_labels() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let root = temp_dir("ctrl-c");
    let data = root.join("data");
    synth::write_dataset(&data, &SynthConfig { counts: [52, 0, 0], seed: 4 }, false).unwrap();
    let out = root.join("roles.json");
    let mut child = Command::new(env!("CARGO_BIN_EXE_engine-cli"))
        .args(["label", "--data", data.to_str().unwrap(), "--annotated", "1", "--out", out.to_str().unwrap(), "--config", "tiny", "--steps", "1000000", "--batch", "4"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The handler is in place once the model line is printed; then interrupt as a Ctrl-C would.
    let stdout = BufReader::new(child.stdout.take().unwrap());
    let mut seen = String::new();
    for line in stdout.lines() {
        let line = line.unwrap();
        seen += &line;
        if line.starts_with("labelling model:") {
            assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
            break;
        }
    }
    let result = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(!result.status.success() && err.contains("interrupted: saved") && err.contains("--resume"), "stdout {seen}\nstderr {err}");
    assert!(label::run_folder(&out).join("latest").is_file(), "no checkpoint after Ctrl-C");
    assert!(!out.exists(), "an interrupted run must not write labels");
    let _ = std::fs::remove_dir_all(&root);
}
