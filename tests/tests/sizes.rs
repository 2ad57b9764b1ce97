//! The denoiser at the device's size limits: `paper` runs within WebGPU's default limits (its
//! forward pass, loss and gradients on the GPU equal the CPU's), and batch sizes are planned
//! against the device before any op runs.

use duet_tests::{assert_close, cpu, gpu, random};
use engine::gpu::WEBGPU_MAX_BINDING_BYTES;
use engine::{Device, Tape};
use model::denoiser::{Arch, Config, Denoiser, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use model::diffusion::{self, Clean, Diffusion};

/// One `paper` interaction of 3 frames (person 2 padded to 2): (motion eps, state eps, loss,
/// every parameter's gradient by name). Small enough for lavapipe: the 112 M parameters act on
/// 8 token rows and the stylization on 2.
#[allow(clippy::type_complexity)]
fn paper_pass(dev: &Device) -> (Vec<f32>, Vec<f32>, f32, Vec<(String, Vec<f32>)>) {
    let m = Denoiser::build(dev, &Config::named("paper").unwrap(), Arch::Twin);
    // Random zero-initialised outputs too, so that every gradient is non-trivial.
    m.params.init(dev, 3, true);
    let (f, l) = (3, 4);
    let lengths = vec![3, 2];
    let mut tokens = random(2 * l * TEXT_IN, 21, 1.0);
    tokens[(l + 3) * TEXT_IN..].fill(0.0);
    let text = TextBatch { tokens: dev.tensor(&[2, l, TEXT_IN], &tokens), lengths: vec![4, 3] };
    let clean = Clean { motion: dev.tensor(&[2, f, MOTION_DIM], &random(2 * f * MOTION_DIM, 22, 1.0)), state: dev.tensor(&[2, STATE_DIM], &random(2 * STATE_DIM, 23, 1.0)), lengths: lengths.clone() };
    let t = [417];

    let tape = Tape::no_grad(dev);
    let v = m.params.bind(&tape);
    let prep = m.prepare(&tape, &v);
    let ctx = m.encode_text(&tape, &v, &text);
    let masks = m.masks(dev, &lengths, f);
    let (em, es) = m.forward(&tape, &v, &prep, &tape.constant(&clean.motion), &tape.constant(&clean.state), &tape.constant(&m.time_features(dev, &t)), &masks, &ctx);
    let (em, es) = (em.value().to_vec(), es.value().to_vec());
    drop((tape, v, prep, ctx));

    let diff = Diffusion::new(dev);
    let tape = Tape::new(dev);
    let v = m.params.bind(&tape);
    let prep = m.prepare(&tape, &v);
    let ctx = m.encode_text(&tape, &v, &text);
    let noise = diffusion::training_noise(dev, clean.motion.shape(), 5, 6);
    let loss = diffusion::loss(&m, &diff, &tape, &v, &prep, &clean, &t, &noise, &masks, &ctx, model::train::DEFAULT_WEIGHTS);
    let g = tape.backward(&loss);
    let grads = m.params.names.iter().zip(&v).map(|(n, var)| (n.clone(), g.get(var).unwrap_or_else(|| panic!("no gradient for {n}")).to_vec())).collect();
    (em, es, loss.value().to_scalar(), grads)
}

#[test]
fn paper_forward_loss_and_gradients_match_the_cpu_on_gpu() {
    // The CPU pass first, dropped before the GPU's is built (each holds ~1 GB).
    let (cm, cs, cl, cg) = paper_pass(&cpu());
    let (gm, gs, gl, gg) = paper_pass(&gpu());
    assert_close("paper motion eps", &gm, &cm, 1e-6, 1e-4);
    assert_close("paper state eps", &gs, &cs, 1e-6, 1e-4);
    assert_close("paper loss", &[gl], &[cl], 1e-6, 1e-4);
    assert_eq!(gg.len(), cg.len());
    for ((name, c), (_, g)) in cg.iter().zip(&gg) {
        assert_close(&format!("paper d{name}"), g, c, 1e-6, 1e-3);
    }
}

#[test]
fn the_fused_stylization_weight_stays_within_webgpu_binding_limits() {
    let dev = cpu();
    for (name, parts) in [("tiny", 1), ("small", 1), ("paper", 2)] {
        for arch in [Arch::Twin, Arch::TwinNoCross] {
            let cfg = Config::named(name).unwrap();
            let m = Denoiser::build(&dev, &cfg, arch);
            let total = cfg.blocks * arch.sublayers();
            let per = m.style_sublayers_per_part();
            let bytes = (cfg.emb() * per * 2 * cfg.d * 4) as u64;
            assert!(bytes <= WEBGPU_MAX_BINDING_BYTES, "{name} {arch}: a part of {per} sub-layers is {} MiB", bytes >> 20);
            // tiny and small keep one matmul for all sub-layers; paper splits evenly.
            assert_eq!(total.div_ceil(per), parts, "{name} {arch}: {per} of {total} sub-layers per part");
        }
    }
}

#[test]
fn batches_are_planned_against_the_device_gpu() {
    let (g, c) = (gpu(), cpu());
    let m = Denoiser::build(&g, &Config::named("tiny").unwrap(), Arch::Twin);
    let most = m.max_batch(&g, 60, 20);
    // tiny's widest frame tensor is the 263 motion features: 128 MiB holds ~127 k rows of 61 x 2.
    assert!((1000..1100).contains(&most), "tiny at 60 frames: {most} interactions fit");
    m.check_batch(&g, most, 60, 20, "--count").unwrap();
    let err = m.check_batch(&g, most + 1, 60, 20, "--count").unwrap_err().to_string();
    assert!(err.contains("frame activations") && err.contains(&format!("--count {most} or less")), "{err}");
    // The CPU has no binding limit.
    Denoiser::build(&c, &Config::named("tiny").unwrap(), Arch::Twin).check_batch(&c, most + 1, 60, 20, "--count").unwrap();
    // When not even one interaction fits, the error names the frames or the text instead.
    let err = m.check_batch(&g, 1, 1 << 20, 20, "--batch").unwrap_err().to_string();
    assert!(err.contains("--frames") && !err.contains("--batch"), "{err}");
    let err = m.check_batch(&g, 1, 60, 1 << 20, "--batch").unwrap_err().to_string();
    assert!(err.contains("text of at most"), "{err}");
    assert_eq!(m.max_batch(&g, 60, 1 << 20), 0);
}

#[test]
fn train_refuses_a_batch_the_gpu_cannot_hold_before_any_step_gpu() {
    gpu();
    let root = std::env::temp_dir().join(format!("duet-sizes-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = root.join("data");
    model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [4, 1, 0], seed: 2 }, false).unwrap();
    let out = root.join("run");
    let args = model::train::TrainArgs { config: "tiny".into(), steps: 1, batch: 100_000, backend: "gpu".into(), val_every: 0, ..model::train::TrainArgs::with_defaults(&data, &out) };
    let err = model::train::run(args).unwrap_err().to_string();
    assert!(err.contains("--batch") && err.contains("or less"), "{err}");
    assert!(!out.join("train-log.jsonl").exists(), "a step ran before the batch was refused");
    let _ = std::fs::remove_dir_all(&root);
}
