//! Single-person pretraining from the command line: `data synth-solo`, `train --arch solo` with
//! the interaction set's statistics (and its resume), `sample` of one person, `train --arch twin
//! --init` from it, and the errors that keep the two kinds of data and model apart.

use std::path::{Path, PathBuf};
use std::process::Command;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn cli(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_engine-cli")).args(args).output().expect("run engine-cli");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn ok(args: &[&str]) -> String {
    let (success, log) = cli(args);
    assert!(success, "engine-cli {} failed:\n{log}", args.join(" "));
    log
}

fn refused(args: &[&str], wanted: &str) {
    let (success, log) = cli(args);
    assert!(!success && log.contains(wanted), "engine-cli {} should fail saying '{wanted}':\n{log}", args.join(" "));
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn npy_shape(path: &Path) -> Vec<usize> {
    model::motion::npy::read(path).unwrap().shape
}

#[test]
fn solo_pretraining_samples_one_person_and_starts_the_twin() {
    let dir = temp_dir("pretraining");
    let (pairs, solo, run) = (dir.join("pairs"), dir.join("solo"), dir.join("solo-run"));
    ok(&["data", "synth", "--out", s(&pairs), "--train", "26", "--val", "4", "--test", "4", "--seed", "5"]);
    ok(&["data", "synth-solo", "--out", s(&solo), "--train", "24", "--val", "4", "--test", "4", "--seed", "5"]);
    let train = |steps: &str, extra: &[&str]| {
        let mut args = vec!["train", "--data", s(&solo), "--arch", "solo", "--config", "tiny", "--norm", s(&pairs), "--steps", steps, "--batch", "4", "--val-every", "5", "--ckpt-every", "5", "--out", s(&run)];
        args.extend_from_slice(extra);
        ok(&args)
    };
    let log = train("10", &[]);
    assert!(log.contains("training solo tiny") && log.contains("on 24 train / 4 val persons"), "{log}");
    let log = train("15", &["--resume"]);
    assert!(log.contains("resumed from") && log.contains("at step 10") && log.contains("done: 15 steps"), "{log}");

    // One person per sample, written like an interaction's files.
    let out = dir.join("sample");
    let log = ok(&["sample", "--checkpoint", s(&run), "--text", "a person waves the right hand", "--sampler", "ddim", "--steps", "4", "--frames", "30", "--out", s(&out)]);
    assert!(log.contains("sampled 1 person(s) of 30 frames"), "{log}");
    assert_eq!(npy_shape(&out.join("features.npy")), [1, 30, 263]);
    assert_eq!(npy_shape(&out.join("state.npy")), [1, 4]);
    assert_eq!(npy_shape(&out.join("joints.npy")), [1, 31, 22, 3]);
    assert!(out.join("person1.bvh").is_file() && !out.join("person2.bvh").exists() && out.join("preview.gif").is_file());

    // The twin starts from it: everything but the motion cross-attention is copied.
    let twin = dir.join("twin");
    let log = ok(&["train", "--data", s(&pairs), "--arch", "twin", "--config", "tiny", "--init", s(&run), "--steps", "2", "--batch", "4", "--val-every", "0", "--out", s(&twin)]);
    assert!(log.contains("initialised ") && log.contains("new, at their initialisation") && log.contains("blocks.*.motion_cross_attn.q.weight"), "{log}");

    // What does not fit together is refused, saying why.
    refused(&["train", "--data", s(&solo), "--arch", "solo", "--config", "tiny", "--steps", "1", "--out", s(&dir.join("x"))], "--norm");
    refused(&["train", "--data", s(&solo), "--arch", "twin", "--config", "tiny", "--norm", s(&pairs), "--steps", "1", "--out", s(&dir.join("y"))], "--arch solo");
    refused(&["train", "--data", s(&pairs), "--arch", "solo", "--config", "tiny", "--steps", "1", "--out", s(&dir.join("z"))], "single-person set");
    refused(&["train", "--data", s(&pairs), "--arch", "twin", "--config", "small", "--init", s(&run), "--steps", "1", "--out", s(&dir.join("w"))], "--init");
    refused(&["sample", "--checkpoint", s(&run), "--actor", "a person pushes the other person", "--receiver", "a person is pushed by the other person", "--out", s(&dir.join("v"))], "one --text");
    refused(&["role-swap", "--checkpoint", s(&run), "--seeds", "1"], "`solo` model");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The committed solo model (weights/solo, `scripts/train-default.sh`'s pretraining) is a `solo`
/// `small` in the default set's units, and it initialises the default twin: every tensor but
/// the motion cross-attention's comes from it.
#[test]
fn the_committed_solo_model_initialises_the_default_twin() {
    use model::denoiser::{Arch, Denoiser};
    let solo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/solo/model.safetensors");
    let meta = engine::checkpoint::read_safetensors(&solo).unwrap_or_else(|e| panic!("{}: {e}", solo.display())).metadata;
    let (cfg, arch) = Denoiser::check_meta(&meta).unwrap();
    assert!(arch == Arch::Solo && cfg.name == "small", "{}: a {arch} {} model, not the solo small", solo.display(), cfg.name);
    let norm: model::motion::normalize::Norm = serde_json::from_str(&meta["norm"]).unwrap();
    // The shipped default twin was trained on the default set: the same statistics, the same units.
    let shipped = engine::checkpoint::read_safetensors(&model::sample::default_model().unwrap()).unwrap().metadata;
    let default_norm: model::motion::normalize::Norm = serde_json::from_str(&shipped["norm"]).unwrap();
    assert_eq!(norm.dataset_hash, default_norm.dataset_hash, "{}: not in the default set's units", solo.display());
    let twin = Denoiser::new(&engine::Device::cpu(), &cfg, Arch::Twin, 0);
    let init = model::train::init_from(&twin, &solo, Some(&norm)).unwrap();
    assert!(init.fresh.iter().all(|n| n.contains(".motion_cross_attn.")), "fresh after --init: {:?}", init.fresh);
    assert_eq!(init.loaded.len() + init.fresh.len(), twin.params.named().len());
    assert!(init.loaded.len() > init.fresh.len(), "only {} tensors loaded", init.loaded.len());
}
