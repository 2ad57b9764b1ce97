//! `engine-cli` end to end on a small synthetic set: `data synth`, `data normalize`, `render`
//! (GIF + PNG filmstrip that decode, with both persons drawn) and `bvh`, and clear errors.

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

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Counts of each palette index over all GIF frames, and the frame count.
fn gif_colours(path: &Path) -> (usize, Vec<usize>, (u16, u16)) {
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::Indexed);
    let mut dec = opts.read_info(std::fs::File::open(path).unwrap()).unwrap();
    let size = (dec.width(), dec.height());
    let mut counts = vec![0; 256];
    let mut frames = 0;
    while let Some(f) = dec.read_next_frame().unwrap() {
        frames += 1;
        for &i in f.buffer.iter() {
            counts[i as usize] += 1;
        }
    }
    (frames, counts, size)
}

#[test]
fn synth_render_and_bvh_from_the_command_line() {
    let dir = temp_dir("cli");
    let data = dir.join("data");
    let (ok, out) = cli(&["data", "synth", "--out", s(&data), "--train", "26", "--val", "2", "--test", "2", "--seed", "4"]);
    assert!(ok, "{out}");
    assert!(out.contains("wrote 30 samples") && out.contains("hash "), "{out}");
    std::fs::remove_file(data.join("norm.json")).unwrap();
    let (ok, out) = cli(&["data", "normalize", "--data", s(&data)]);
    assert!(ok && data.join("norm.json").exists(), "{out}");

    let sample = data.join("train/train00002");
    let gif_path = dir.join("push.gif");
    let (ok, out) = cli(&["render", "--motion", s(&sample), "--out", s(&gif_path)]);
    assert!(ok, "{out}");
    let (frames, counts, size) = gif_colours(&gif_path);
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(sample.join("meta.json")).unwrap()).unwrap();
    let manifest = model::motion::dataset::read_manifest(&data).unwrap();
    let entry = manifest.samples.iter().find(|e| e.id == "train00002").unwrap();
    assert_eq!(frames, entry.frames + 1, "one GIF frame per joint frame");
    assert_eq!(size, (640, 480));
    // Background, grid, text, shadow and both persons' two shades are all on screen.
    for (i, what) in ["background", "grid", "text", "shadow", "person 1", "person 1 left", "person 2", "person 2 left"].iter().enumerate() {
        assert!(counts[i] > frames, "{what} (palette {i}) hardly drawn: {} pixels", counts[i]);
    }
    assert!(meta["sentences"][0].as_str().unwrap().contains("push"));
    let png = gif_path.with_extension("png");
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let reader = dec.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (1200, 670));

    // Features alone (no joints.npy) render too, through the decoder.
    let feats_only = dir.join("feats");
    std::fs::create_dir_all(&feats_only).unwrap();
    for f in ["features.npy", "state.npy"] {
        std::fs::copy(sample.join(f), feats_only.join(f)).unwrap();
    }
    let (ok, out) = cli(&["render", "--motion", s(&feats_only.join("features.npy")), "--out", s(&dir.join("f.gif")), "--caption", "left", "--caption", "right"]);
    assert!(ok, "{out}");

    let bvh_dir = dir.join("bvh");
    let (ok, out) = cli(&["bvh", "--motion", s(&sample), "--out", s(&bvh_dir)]);
    assert!(ok && bvh_dir.join("person1.bvh").exists() && bvh_dir.join("person2.bvh").exists(), "{out}");
    let (ok, out) = cli(&["render", "--motion", s(&bvh_dir.join("person2.bvh")), "--out", s(&dir.join("b.gif"))]);
    assert!(ok, "{out}");

    // Errors name what is wrong.
    let (ok, out) = cli(&["render", "--motion", s(&dir.join("missing")), "--out", s(&dir.join("x.gif"))]);
    assert!(!ok && out.contains("missing"), "{out}");
    let (ok, out) = cli(&["render", "--motion", s(&sample), "--out", s(&dir.join("x.gif")), "--caption", "a", "--caption", "b", "--caption", "c"]);
    assert!(!ok && out.contains("--caption"), "{out}");
    let (ok, out) = cli(&["role-swap", "--classes", "hugging"]);
    assert!(!ok && out.contains("symmetric"), "{out}");
    let (ok, out) = cli(&["role-swap", "--classes", "push,nope"]);
    assert!(!ok && out.contains("no class 'nope'") && out.contains("give something"), "{out}");
    let (ok, out) = cli(&["data", "normalize", "--data", s(&dir)]);
    assert!(!ok && out.contains("manifest.json"), "{out}");
    let (ok, out) = cli(&["data", "synth", "--out", s(&dir.join("none")), "--train", "0"]);
    assert!(!ok && out.contains("--train"), "{out}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn flags_with_fixed_choices_list_them_in_help_and_refuse_others() {
    let choices: &[(&str, &str, &str)] = &[
        ("train", "--arch", "twin, twin-no-cross, single, solo"),
        ("train", "--config", "tiny, small, paper"),
        ("train", "--backend", "gpu, cpu"),
        ("label", "--config", "tiny, small, paper"),
        ("label", "--backend", "gpu, cpu"),
        ("sample", "--sampler", "ddim, ddpm"),
        ("sample", "--backend", "gpu, cpu"),
        ("quality", "--sampler", "ddim, ddpm"),
        ("quality", "--backend", "gpu, cpu"),
        ("train-evaluator", "--kind", "recognition, consistency, role"),
        ("train-evaluator", "--config", "tiny, small"),
        ("train-evaluator", "--backend", "gpu, cpu"),
        ("eval", "--sampler", "ddim, ddpm"),
        ("eval", "--backend", "gpu, cpu"),
        ("eval", "--split", "test, val"),
        ("eval", "--given", "actor, receiver"),
        ("sample", "--given-role", "actor, receiver"),
        ("role-swap", "--sampler", "ddim, ddpm"),
        ("role-swap", "--backend", "gpu, cpu"),
    ];
    for (cmd, flag, values) in choices {
        let (ok, help) = cli(&[cmd, "--help"]);
        assert!(ok, "{cmd} --help failed: {help}");
        // The flag's own entry, up to the next flag.
        let entry = help.split(&format!("\n      {flag} <")).nth(1).and_then(|s| s.split("\n      --").next()).unwrap_or_else(|| panic!("{cmd} --help has no {flag}"));
        assert!(entry.contains(&format!("[possible values: {values}]")), "{cmd} {flag}: {entry}");
        let (ok, err) = cli(&[cmd, flag, "nonsense"]);
        assert!(!ok && err.contains("invalid value 'nonsense'") && err.contains(values), "{cmd} {flag} nonsense: {err}");
    }
}
