//! The web page (#18) in a real browser: `scripts/web.sh --build-only` builds it (wasm32 + the
//! page + the default model), `tests/web/drive.py` serves it on 127.0.0.1 and drives headless
//! Chromium over the DevTools protocol (WebGPU through Chromium's SwiftShader). The page's
//! tokenizer must give the reference ids, a short DDIM sample through its Sample button must
//! equal the native CPU backend's for the same seed and texts, and its canvas must show both
//! persons. Needs what scripts/setup.sh installs (Chromium, the wasm32 target, wasm-bindgen).

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

use duet_tests::*;
use engine::Device;
use model::diffusion::{Diffusion, Sampler};
use model::sample::{self, Options, Wanted};
use model::text::TextEncoder;
use serde_json::Value;

const ACTOR: &str = "a person pushes the other person";
const RECEIVER: &str = "a person is pushed by the other person";
const STEPS: usize = 8;
const FRAMES: usize = 40;
const SEED: u64 = 3;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs `cmd` in the workspace, failing the test with its output when it fails.
fn run(cmd: &mut Command, what: &str) -> String {
    let out = cmd.current_dir(root()).output().unwrap_or_else(|e| panic!("{what}: cannot start ({e}); run scripts/setup.sh"));
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{what} failed ({}):\n{stdout}\n{stderr}", out.status);
    stdout.into_owned()
}

/// The same interaction sampled natively on the CPU backend: both persons' fitted joints.
fn native_joints() -> Vec<f32> {
    let dev = Device::cpu();
    let path = sample::default_model().unwrap_or_else(|e| panic!("{e}"));
    let (m, norm, _) = sample::load_model(&dev, &path).unwrap_or_else(|e| panic!("{e:#}"));
    let enc = TextEncoder::load(&model::train::default_text_model(), &dev).unwrap_or_else(|e| panic!("{e}"));
    let feats = enc.encode(&[ACTOR, RECEIVER]).unwrap().into_features();
    let wanted = [Wanted { texts: vec![&feats[0], &feats[1]], frames: FRAMES, given: None }];
    let opts = Options { seed: SEED, sampler: Sampler::Ddim { steps: STEPS }, guidance: None, batch: 1, passes: 1 };
    let g = sample::generate(&m, &Diffusion::new(&dev), &norm, &wanted, &opts).unwrap();
    let (_, fitted) = g[0].fitted_joints(0).unwrap();
    sample::joints_array(&fitted).unwrap().data
}

/// Builds web/dist once per test process (the tests serve it side by side).
fn build() {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        run(Command::new("bash").args(["scripts/web.sh", "--build-only"]), "scripts/web.sh --build-only");
    });
}

/// The page in headless Chromium (`extra`: drive.py's flags): the awaited value and the console.
fn drive(expr: &str, extra: &[&str]) -> (Value, Value) {
    build();
    let out = run(Command::new("python3").args(["tests/web/drive.py", "--root", "web/dist", "--timeout", "500"]).args(extra).args(["--eval", expr]), "the page in headless Chromium");
    let mut out: Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("drive.py printed no JSON ({e}): {out}"));
    (out["value"].take(), out["console"].take())
}

#[test]
fn a_browser_without_webgpu_is_told_so_plainly() {
    let (v, console) = drive("window.duetPage.ready.then(() => 'loaded', e => [String(e), document.querySelector('#status').textContent, document.querySelector('#sample').disabled])", &["--no-webgpu"]);
    assert!(v[1].as_str().is_some_and(|s| s.starts_with("This browser has no WebGPU")), "the page's status without WebGPU: {v}; console {console}");
    assert_eq!(v[2], true, "the Sample button must stay disabled without WebGPU");
}

#[test]
fn the_web_page_samples_in_chromium_what_the_cpu_backend_samples() {
    let sentences = serde_json::to_string(&reference_sentences()).unwrap();
    let expr = format!(
        "(async () => {{ const p = window.duetPage; const adapter = await p.ready; \
         const ids = {sentences}.map(s => p.tokenize(s)); \
         const seen = new Set(); const poll = setInterval(() => seen.add(document.querySelector('#status').textContent), 50); \
         const r = await p.run({{actor: {ACTOR:?}, receiver: {RECEIVER:?}, sampler: 'ddim', steps: {STEPS}, frames: {FRAMES}, seed: {SEED}}}); \
         clearInterval(poll); \
         return {{adapter, ids, progress: [...seen], poses: r.poses, joints: r.joints, seconds: r.seconds, colours: p.colourCounts()}}; }})()"
    );
    let (v, console) = drive(&expr, &[]);
    eprintln!("adapter {}, {} DDIM steps of {FRAMES} frames in {:.2} s in the page; console {console}", v["adapter"], STEPS, v["seconds"]);

    let ids: Vec<Vec<u32>> = serde_json::from_value(v["ids"].clone()).unwrap_or_else(|e| panic!("the page's token ids ({e}): {}", v["ids"]));
    let reference = reference_sentences();
    check_reference_ids(&|s| ids[reference.iter().position(|r| r == s).unwrap()].clone());

    // The status follows the GPU's progress while it samples.
    let steps: Vec<&str> = v["progress"].as_array().unwrap().iter().filter_map(|s| s.as_str()).filter(|s| s.starts_with("step ")).collect();
    assert!(steps.len() >= 2, "the page showed no progress while sampling (status seen: {})", v["progress"]);

    assert_eq!(v["poses"], FRAMES + 1, "poses per person; console {console}");
    let web: Vec<f32> = serde_json::from_value(v["joints"].clone()).unwrap();
    let native = native_joints();
    let worst = web.iter().zip(&native).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    eprintln!("joints: max |page - CPU backend| = {worst:.2e} m");
    assert_close("the page's joints vs the CPU backend's", &web, &native, 1e-5, 1e-4);

    // Both stick figures are drawn, in their colours.
    let (blue, orange) = (v["colours"]["person1"].as_u64().unwrap(), v["colours"]["person2"].as_u64().unwrap());
    eprintln!("canvas: {blue} pixels of person 1's blue, {orange} of person 2's orange");
    assert!(blue > 300 && orange > 300, "the canvas does not show both persons ({blue} blue, {orange} orange pixels); console {console}");
}
