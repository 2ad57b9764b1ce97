//! The twin denoiser, its baselines and the DDPM sampler: GPU vs CPU, the symmetries the method
//! relies on, padding, a short training run and `train` + `sample` end to end. Every parameter
//! (the zero-initialised outputs included) is set to seeded random values first, so that no
//! output layer makes a check pass trivially.

use duet_tests::{assert_close, cpu, gpu, random, test_device, ScratchDir};
use engine::{Device, Tape};
use model::denoiser::{Arch, Config, Denoiser, Target, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use model::diffusion::{self, Clean, Diffusion, LossWeights, Request, Sampler};

const ARCHS: [Arch; 3] = [Arch::Twin, Arch::TwinNoCross, Arch::Single];

fn tiny(dev: &Device, arch: Arch) -> Denoiser {
    randomised(dev, &Config::named("tiny").unwrap(), arch)
}

fn randomised(dev: &Device, cfg: &Config, arch: Arch) -> Denoiser {
    let m = Denoiser::build(dev, cfg, arch);
    m.params.init(dev, 7, true);
    m
}

/// Inputs of B interactions of F frames: host motion [2B, F, 263], state [2B, 4], texts.
struct Inputs {
    motion: Vec<f32>,
    state: Vec<f32>,
    text: Vec<f32>,
    text_len: Vec<usize>,
    text_l: usize,
    lengths: Vec<usize>,
    t: Vec<u32>,
    b: usize,
    f: usize,
}

fn inputs(arch: Arch, b: usize, f: usize, lengths: Vec<usize>, seed: u64) -> Inputs {
    let texts = b * arch.texts_per_pair();
    let text_l = 5;
    let text_len: Vec<usize> = (0..texts).map(|i| 5 - i % 3).collect();
    let mut text = random(texts * text_l * TEXT_IN, seed + 2, 1.0);
    // Padded token rows are zero, as the encoder gives them.
    for (i, &n) in text_len.iter().enumerate() {
        text[(i * text_l + n) * TEXT_IN..(i + 1) * text_l * TEXT_IN].fill(0.0);
    }
    Inputs {
        motion: random(2 * b * f * MOTION_DIM, seed, 1.0),
        state: random(2 * b * STATE_DIM, seed + 1, 1.0),
        text,
        text_len,
        text_l,
        lengths,
        t: (0..b as u32).map(|i| 17 + 400 * i).collect(),
        b,
        f,
    }
}

impl Inputs {
    fn text(&self, dev: &Device) -> TextBatch {
        TextBatch { tokens: dev.tensor(&[self.text_len.len(), self.text_l, TEXT_IN], &self.text), lengths: self.text_len.clone() }
    }
}

/// The forward pass's (motion eps, state eps) on the host.
fn forward(m: &Denoiser, x: &Inputs) -> (Vec<f32>, Vec<f32>) {
    forward_as(m, x, &x.t)
}

/// [`forward`] with the timesteps given per text row as `m` wants them (a `solo` model takes the
/// 2B sequences as 2B samples, so one t per sequence).
fn forward_as(m: &Denoiser, x: &Inputs, t: &[u32]) -> (Vec<f32>, Vec<f32>) {
    let dev = m.device();
    let tape = Tape::no_grad(dev);
    let v = m.params.bind(&tape);
    let prep = m.prepare(&tape, &v);
    let ctx = m.encode_text(&tape, &v, &x.text(dev));
    let masks = m.masks(dev, &x.lengths, x.f);
    let motion = tape.constant(&dev.tensor(&[2 * x.b, x.f, MOTION_DIM], &x.motion));
    let state = tape.constant(&dev.tensor(&[2 * x.b, STATE_DIM], &x.state));
    let time = tape.constant(&m.time_features(dev, t));
    let (em, es) = m.forward(&tape, &v, &prep, &motion, &state, &time, &masks, &ctx);
    (em.value().to_vec(), es.value().to_vec())
}

#[test]
fn parameter_counts_match_the_peer() {
    let dev = cpu();
    let small = Denoiser::build(&dev, &Config::named("small").unwrap(), Arch::Twin);
    let n = small.params.count();
    // twin.py's small config has 4,167,563 parameters (our pooled-text head is the same size).
    assert_eq!(n, 4_167_563, "small twin has {n} parameters");
    let paper = Denoiser::build(&dev, &Config::named("paper").unwrap(), Arch::Twin);
    let n = paper.params.count() as f64 / 1e6;
    assert!((n - 112.0).abs() < 2.0, "paper twin has {n:.1} M parameters");
    assert!(small.params.names.iter().any(|s| s == "blocks.3.motion_cross_attn.q.weight"));
}

#[test]
fn forward_matches_the_cpu_on_gpu() {
    for arch in ARCHS {
        let x = inputs(arch, 2, 6, vec![6, 4, 6, 3], 11);
        let (cm, cs) = forward(&tiny(&cpu(), arch), &x);
        let (gm, gs) = forward(&tiny(&gpu(), arch), &x);
        assert_close(&format!("{arch} motion eps"), &gm, &cm, 1e-6, 1e-4);
        assert_close(&format!("{arch} state eps"), &gs, &cs, 1e-6, 1e-4);
    }
    // The twin with its person embedding (randomised, as every parameter here).
    let with = Config { person_embedding: true, ..Config::named("tiny").unwrap() };
    let x = inputs(Arch::Twin, 2, 6, vec![6, 4, 6, 3], 13);
    let ((cm, cs), (gm, gs)) = (forward(&randomised(&cpu(), &with, Arch::Twin), &x), forward(&randomised(&gpu(), &with, Arch::Twin), &x));
    assert_close("twin with person embedding, motion", &gm, &cm, 1e-6, 1e-4);
    assert_close("twin with person embedding, state", &gs, &cs, 1e-6, 1e-4);
}

/// Loss and every parameter's gradient on one backend.
fn grads(dev: &Device, arch: Arch) -> (f32, Vec<(String, Vec<f32>)>) {
    let m = tiny(dev, arch);
    let x = inputs(arch, 2, 5, vec![5, 3, 5, 3], 5);
    let diff = Diffusion::new(dev);
    let tape = Tape::new(dev);
    let v = m.params.bind(&tape);
    let prep = m.prepare(&tape, &v);
    let ctx = m.encode_text(&tape, &v, &x.text(dev));
    let masks = m.masks(dev, &x.lengths, x.f);
    let clean = Clean { motion: dev.tensor(&[2 * x.b, x.f, MOTION_DIM], &x.motion), state: dev.tensor(&[2 * x.b, STATE_DIM], &x.state), lengths: x.lengths.clone() };
    let noise = diffusion::training_noise(dev, clean.motion.shape(), 3, 9);
    let loss = diffusion::loss(&m, &diff, &tape, &v, &prep, &clean, &x.t, &noise, &masks, &ctx, LossWeights { state: 1.5, velocity: 0.7, path: 0.2, root: diffusion::ROOT_AS_IS });
    let g = tape.backward(&loss);
    let out = m.params.names.iter().zip(&v).map(|(n, var)| (n.clone(), g.get(var).unwrap_or_else(|| panic!("{arch}: no gradient for {n}")).to_vec())).collect();
    (loss.value().to_scalar(), out)
}

#[test]
fn gradients_match_the_cpu_on_gpu() {
    for arch in ARCHS {
        let (lc, gc) = grads(&cpu(), arch);
        let (lg, gg) = grads(&gpu(), arch);
        assert_close(&format!("{arch} loss"), &[lg], &[lc], 1e-6, 1e-4);
        for ((name, c), (_, g)) in gc.iter().zip(&gg) {
            assert_close(&format!("{arch} d{name}"), g, c, 1e-6, 1e-3);
        }
    }
}

/// The same interactions with person 1 and person 2 exchanged (and their texts and lengths).
fn swapped(x: &Inputs) -> Inputs {
    let (b, f) = (x.b, x.f);
    let half = |v: &[f32], per: usize| -> Vec<f32> { [&v[b * per..], &v[..b * per]].concat() };
    let tl = x.text_l * TEXT_IN;
    Inputs {
        motion: half(&x.motion, f * MOTION_DIM),
        state: half(&x.state, STATE_DIM),
        text: half(&x.text, tl),
        text_len: [&x.text_len[b..], &x.text_len[..b]].concat(),
        text_l: x.text_l,
        lengths: [&x.lengths[b..], &x.lengths[..b]].concat(),
        t: x.t.clone(),
        b,
        f,
    }
}

#[test]
fn swapping_the_persons_swaps_the_outputs() {
    for arch in [Arch::Twin, Arch::TwinNoCross] {
        let m = tiny(&cpu(), arch);
        let x = inputs(arch, 2, 6, vec![6, 4, 5, 4], 21);
        let (m1, s1) = forward(&m, &x);
        let (m2, s2) = forward(&m, &swapped(&x));
        let n = 2 * x.f * MOTION_DIM;
        assert_eq!([&m1[n..], &m1[..n]].concat(), m2, "{arch}: motion outputs are not swapped exactly");
        assert_eq!([&s1[2 * STATE_DIM..], &s1[..2 * STATE_DIM]].concat(), s2, "{arch}: state outputs are not swapped exactly");
    }
}

#[test]
fn only_the_twin_lets_one_person_see_the_other() {
    for (arch, coupled) in [(Arch::Twin, true), (Arch::TwinNoCross, false)] {
        let m = tiny(&cpu(), arch);
        let x = inputs(arch, 1, 5, vec![5, 5], 31);
        let (a, _) = forward(&m, &x);
        let mut y = inputs(arch, 1, 5, vec![5, 5], 31);
        // Change person 2 (the second half of the motion rows) only.
        let n = x.f * MOTION_DIM;
        y.motion[n..].copy_from_slice(&random(n, 99, 1.0));
        let (b, _) = forward(&m, &y);
        let diff = a[..n].iter().zip(&b[..n]).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        if coupled {
            assert!(diff > 1e-3, "{arch}: person 1's output ignores person 2 (max change {diff:e})");
        } else {
            assert_eq!(diff, 0.0, "{arch}: person 1's output depends on person 2");
        }
    }
}

#[test]
fn padding_does_not_change_the_real_frames() {
    for arch in ARCHS {
        let m = tiny(&cpu(), arch);
        let (b, short, long) = (2, 4, 7);
        let lengths = vec![short, short - 1, short, short - 1];
        let a = inputs(arch, b, short, lengths.clone(), 41);
        // The same inputs padded with noise to 7 frames.
        let mut p = inputs(arch, b, long, lengths.clone(), 42);
        for s in 0..2 * b {
            let src = &a.motion[s * short * MOTION_DIM..(s + 1) * short * MOTION_DIM];
            p.motion[s * long * MOTION_DIM..s * long * MOTION_DIM + src.len()].copy_from_slice(src);
        }
        p.state = a.state.clone();
        p.text = a.text.clone();
        let (ma, sa) = forward(&m, &a);
        let (mp, sp) = forward(&m, &p);
        assert_close(&format!("{arch} state eps"), &sp, &sa, 1e-6, 1e-5);
        for s in 0..2 * b {
            let l = lengths[s] * MOTION_DIM;
            let got = &mp[s * long * MOTION_DIM..s * long * MOTION_DIM + l];
            let want = &ma[s * short * MOTION_DIM..s * short * MOTION_DIM + l];
            assert_close(&format!("{arch} valid frames of sequence {s}"), got, want, 1e-6, 1e-5);
        }
    }
}

fn sample_steps(dev: &Device, sampler: Sampler, steps: usize, guidance: bool) -> (Vec<f32>, Vec<f32>) {
    let m = tiny(dev, Arch::Twin);
    let x = inputs(Arch::Twin, 2, 6, vec![6; 4], 51);
    let text = x.text(dev);
    let diff = Diffusion::new(dev);
    let req = Request { lengths: &[6, 6], seed: 5, indices: &[0, 1], sampler, text: &text, guidance: guidance.then_some(2.5), stop_after: Some(steps), given: None };
    let (xm, xs) = diffusion::sample(&m, &diff, &req, |_, _| {});
    (xm.to_vec(), xs.to_vec())
}

#[test]
fn ddpm_sampler_matches_the_cpu_on_gpu() {
    for (sampler, guidance) in [(Sampler::Ddpm, false), (Sampler::Ddpm, true), (Sampler::Ddim { steps: 50 }, false)] {
        let (cm, cs) = sample_steps(&cpu(), sampler, 4, guidance);
        let (gm, gs) = sample_steps(&gpu(), sampler, 4, guidance);
        assert_close(&format!("{sampler:?} guidance {guidance} motion"), &gm, &cm, 1e-6, 1e-4);
        assert_close(&format!("{sampler:?} guidance {guidance} state"), &gs, &cs, 1e-6, 1e-4);
    }
}

fn guidance_as_one_batch_is_the_mix_of_two_passes(dev: &Device) {
    // `sample` runs both branches as one batch; a predictor that runs the conditional and the
    // all-masked text apart and mixes them by hand must give the same steps, for every
    // architecture's text and person layout, unequal lengths included.
    for arch in ARCHS {
        let m = tiny(dev, arch);
        let x = inputs(arch, 2, 6, vec![6, 4, 6, 3], 31);
        let lengths = [6, 4];
        let text = x.text(dev);
        let masked = TextBatch { tokens: dev.zeros(text.tokens.shape()), lengths: vec![0; text.lengths.len()] };
        let diff = Diffusion::new(dev);
        let (sampler, scale) = (Sampler::Ddim { steps: 20 }, 2.5f32);
        let req = Request { lengths: &lengths, seed: 3, indices: &(0..lengths.len() as u64).collect::<Vec<_>>(), sampler, text: &text, guidance: Some(scale), stop_after: Some(3), given: None };
        let (gm, gs) = diffusion::sample(&m, &diff, &req, |_, _| {});

        let tape = Tape::no_grad(dev);
        let v = m.params.bind(&tape);
        let prep = m.prepare(&tape, &v);
        let (cond, uncond) = (m.encode_text(&tape, &v, &text), m.encode_text(&tape, &v, &masked));
        let masks = m.masks(dev, &[6, 4, 6, 4], 6);
        let sin = tape.constant(m.time_table());
        let mixed = |xm: &engine::Tensor, xs: &engine::Tensor, t: usize| {
            let time = tape.slice(&sin, 0, t, 1);
            let run = |ctx| m.forward(&tape, &v, &prep, &tape.constant(xm), &tape.constant(xs), &time, &masks, ctx);
            let ((cm, cs), (um, us)) = (run(&cond), run(&uncond));
            let mix = |c: &engine::Var, u: &engine::Var| dev.add(&dev.scale(c.value(), scale), &dev.scale(u.value(), 1.0 - scale));
            (mix(&cm, &um), mix(&cs, &us))
        };
        let seeds: Vec<u64> = (0..2).flat_map(|p| (0..2).map(move |k| diffusion::noise_seed(3, k, p))).collect();
        let (wm, ws) = diffusion::run_sampler(dev, &diff, &seeds, 2, 6, sampler, m.cfg.target, None, Some(3), None, mixed, |_, _| {});
        assert_close(&format!("{} {arch} guided motion", dev.describe()), &gm.to_vec(), &wm.to_vec(), 1e-5, 1e-4);
        assert_close(&format!("{} {arch} guided state", dev.describe()), &gs.to_vec(), &ws.to_vec(), 1e-5, 1e-4);
        // Guidance changes the result (the masked branch is not the conditional one).
        let plain = Request { guidance: None, ..req };
        assert!(diffusion::sample(&m, &diff, &plain, |_, _| {}).0.to_vec().iter().zip(gm.to_vec()).any(|(a, b)| (a - b).abs() > 1e-3), "{arch}: guidance had no effect");
    }
}
test_device!(guidance_as_one_batch_is_the_mix_of_two_passes, guidance_as_one_batch_is_the_mix_of_two_passes_cpu, guidance_as_one_batch_is_the_mix_of_two_passes_gpu);

/// A tiny model (predicting `target`) whose every parameter is zero: its network predicts zero.
fn zero_tiny(dev: &Device, target: Target) -> Denoiser {
    let cfg = Config { target, ..Config::named("tiny").unwrap() };
    let m = Denoiser::build(dev, &cfg, Arch::Twin);
    for t in &m.params.tensors {
        dev.write(t, &vec![0.0; t.numel()]);
    }
    m
}

#[test]
fn the_loss_is_the_masked_mse_of_the_target_with_the_state_weighed_apart() {
    // With a network that predicts 0 the loss is, per interaction, the sum over both persons of
    // the mean square of the target over the valid frames, plus state_weight times the mean
    // square of its state, plus velocity_weight times the mean square change between its
    // consecutive valid frames, plus path_weight times the mean square running sum of the root's
    // two ground-velocity channels (x0 only); the padded frames and t do not enter.
    let dev = cpu();
    let x = inputs(Arch::Twin, 2, 5, vec![5, 3, 2, 4], 8);
    let diff = Diffusion::new(&dev);
    let clean = Clean { motion: dev.tensor(&[4, 5, MOTION_DIM], &x.motion), state: dev.tensor(&[4, STATE_DIM], &x.state), lengths: x.lengths.clone() };
    let noise = diffusion::training_noise(&dev, clean.motion.shape(), 3, 9);
    for target in [Target::X0, Target::Eps] {
        let m = zero_tiny(&dev, target);
        let tape = Tape::no_grad(&dev);
        let v = m.params.bind(&tape);
        let prep = m.prepare(&tape, &v);
        let ctx = m.encode_text(&tape, &v, &x.text(&dev));
        let masks = m.masks(&dev, &x.lengths, x.f);
        let got = diffusion::loss(&m, &diff, &tape, &v, &prep, &clean, &[999, 0], &noise, &masks, &ctx, LossWeights { state: 2.5, velocity: 0.5, path: 0.3, root: diffusion::ROOT_AS_IS }).value().to_scalar() as f64;
        let (wm, ws) = match target {
            Target::X0 => (x.motion.clone(), x.state.clone()),
            Target::Eps => (noise.0.to_vec(), noise.1.to_vec()),
        };
        let mut want = 0.0;
        for s in 0..4 {
            let l = x.lengths[s];
            let motion = wm[s * 5 * MOTION_DIM..(s * 5 + l) * MOTION_DIM].iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / (l * MOTION_DIM) as f64;
            let state = ws[s * STATE_DIM..(s + 1) * STATE_DIM].iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / STATE_DIM as f64;
            // The change between consecutive valid frames, for x0 targets only.
            let velocity = match target {
                Target::X0 if l > 1 => (0..(l - 1) * MOTION_DIM).map(|i| (wm[s * 5 * MOTION_DIM + MOTION_DIM + i] as f64 - wm[s * 5 * MOTION_DIM + i] as f64).powi(2)).sum::<f64>() / ((l - 1) * MOTION_DIM) as f64,
                _ => 0.0,
            };
            // The root's path as decoding integrates it (from the origin, heading 0), at every
            // frame after the first of the l valid ones.
            let path = match target {
                Target::X0 => {
                    let frames: Vec<[f32; MOTION_DIM]> = (0..l).map(|u| std::array::from_fn(|c| wm[(s * 5 + u) * MOTION_DIM + c])).collect();
                    let mut padded = frames.clone();
                    padded.push([0.0; MOTION_DIM]);
                    let track = model::motion::features::root_track(&padded, &[0.0, 0.0, 1.0, 0.0]);
                    track[1..].iter().map(|(p, _)| p.x * p.x + p.z * p.z).sum::<f64>() / (2 * l) as f64
                }
                _ => 0.0,
            };
            want += (motion + 2.5 * state + 0.5 * velocity + 0.3 * path) / 2.0;
        }
        assert!((got - want).abs() < 1e-5 * want, "{target:?}: loss {got}, want {want}");
    }
}

#[test]
fn narrow_configs_predict_x0_and_the_paper_config_the_noise() {
    assert_eq!(Config::named("tiny").unwrap().target, Target::X0);
    assert_eq!(Config::named("small").unwrap().target, Target::X0);
    assert_eq!(Config::named("paper").unwrap().target, Target::Eps);
}

#[test]
fn tiny_training_drops_the_loss() {
    use model::text::SentenceFeatures;
    use model::train::{Item, TrainSet, Trainer};
    let dev = cpu();
    // Four interactions: smooth motions, two texts.
    let f = 8;
    let items = (0..4)
        .map(|i| {
            let motion = (0..2 * f * MOTION_DIM).map(|k| ((k % MOTION_DIM) as f32 * 0.05 + i as f32 + (k / MOTION_DIM) as f32 * 0.1).sin()).collect();
            Item { frames: f, motion, state: random(2 * STATE_DIM, i, 1.0), texts: vec![i as usize % 2, 1 - i as usize % 2] }
        })
        .collect();
    let sentences = (0..2).map(|s| SentenceFeatures { tokens: random(3 * TEXT_IN, 70 + s, 1.0), len: 3, pooled: vec![0.0; TEXT_IN] }).collect();
    let set = TrainSet { items, sentences };
    let m = Denoiser::new(&dev, &Config::named("tiny").unwrap(), Arch::Twin, 1);
    let mut tr = Trainer::new(m, 3);
    let start = tr.validation_loss(&set, 4);
    for _ in 0..300 {
        tr.step(&set, 4, 1e-2, 0.0).unwrap();
    }
    let end = tr.validation_loss(&set, 4);
    eprintln!("validation loss {start:.4} -> {end:.4}");
    assert!(end < 0.5 * start, "training did not lower the loss enough: {start} -> {end}");
}

fn train_args(data: &std::path::Path, out: &std::path::Path, steps: u64) -> model::train::TrainArgs {
    model::train::TrainArgs { config: "tiny".into(), steps, batch: 2, cond_drop: 0.2, val_every: 3, ckpt_every: 4, ..model::train::TrainArgs::with_defaults(data, out) }
}

fn sample_args(ckpt: &std::path::Path, out: &std::path::Path) -> model::sample::SampleArgs {
    model::sample::SampleArgs {
        checkpoint: Some(ckpt.to_path_buf()),
        text: None,
        actor: Some("a person pushes the other person".into()),
        receiver: Some("a person is pushed by the other person".into()),
        actor_person: None,
        frames: Some(12),
        count: 1,
        seed: 0,
        sampler: "ddim".into(),
        steps: Some(5),
        guidance: Some(2.0),
        out: out.to_path_buf(),
        backend: "cpu".into(),
        text_model: None,
        given: None,
        given_role: "actor".into(),
        given_person: None,
        resample: 1,
    }
}

#[test]
fn init_lr_scale_slows_the_loaded_tensors_and_survives_resume() {
    let root = ScratchDir::new("denoiser-init-lr");
    let data = root.join("data");
    model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [6, 2, 0], seed: 3 }, false).unwrap();
    let source = root.join("no-cross");
    model::train::run(model::train::TrainArgs { arch: "twin-no-cross".into(), ..train_args(&data, &source, 2) }).unwrap();
    let scaled = |out: &std::path::Path, steps| model::train::TrainArgs { init: Some(source.clone()), init_lr_scale: 0.01, ..train_args(&data, out, steps) };
    let run = root.join("run");
    model::train::run(scaled(&run, 4)).unwrap();
    // Resumed at step 2, the run takes the same steps 3 and 4 (the scale comes back with it).
    let log = |dir: &std::path::Path| std::fs::read_to_string(dir.join("train-log.jsonl")).unwrap();
    let again = root.join("again");
    model::train::run(scaled(&again, 2)).unwrap();
    model::train::run(model::train::TrainArgs { resume: true, init: None, ..scaled(&again, 4) }).unwrap();
    assert_eq!(log(&again), log(&run), "the resumed run's loss curve differs");
    // Steps 3 and 4 move a weight by about 2 lr at most (lr = 2e-4): a loaded one by a hundredth
    // of that, one of the motion cross-attention (new, not in the source) by the full rate.
    let weights = |dir: std::path::PathBuf| engine::checkpoint::read_safetensors(&dir.join("model.safetensors")).unwrap().tensors;
    let (source_names, mid, end) = (weights(source.join("ckpt-2")), weights(again.join("ckpt-2")), weights(run.join("ckpt-4")));
    let (mut loaded, mut fresh) = (0.0f32, 0.0f32);
    for ((name, _, a), (_, _, b)) in mid.iter().zip(&end) {
        let moved = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        if source_names.iter().any(|(n, _, _)| n == name) {
            loaded = loaded.max(moved);
        } else {
            fresh = fresh.max(moved);
        }
    }
    assert!(loaded > 0.0 && loaded < 1e-5, "a loaded tensor moved by {loaded} in 2 steps");
    assert!(fresh > 1e-4, "the new tensors moved by at most {fresh} in 2 steps");
    // Without --init the flag has nothing to apply to.
    let err = model::train::run(model::train::TrainArgs { init: None, ..scaled(&root.join("bare"), 2) }).unwrap_err().to_string();
    assert!(err.contains("--init-lr-scale") && err.contains("--init"), "{err}");
}

#[test]
fn a_person_embedding_trains_from_a_twin_resumes_and_samples() {
    let root = ScratchDir::new("denoiser-person");
    let data = root.join("data");
    model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [6, 2, 0], seed: 3 }, false).unwrap();
    // A twin made with --no-person-embedding (the paper's), then one from it with the default.
    let source = root.join("twin");
    model::train::run(model::train::TrainArgs { person_embedding: false, ..train_args(&data, &source, 2) }).unwrap();
    let plain = engine::checkpoint::read_safetensors(&source.join("ckpt-2").join("model.safetensors")).unwrap();
    assert!(plain.tensors.iter().all(|(n, _, _)| n != "person") && plain.metadata["config"].contains("\"person_embedding\":false"), "{}", plain.metadata["config"]);
    // `info` tells the two apart from the headers (the scripts ask it before resuming).
    let info_lines = |ckpt: &std::path::Path| model::info::lines(&model::info::read(&model::info::InfoArgs { checkpoint: ckpt.to_path_buf(), json: false }).unwrap());
    let lines = info_lines(&source);
    for want in ["config.person_embedding: false", "arch: twin", "step: 2", "config.name: tiny", "train.batch: 2"] {
        assert!(lines.iter().any(|l| l == want), "no '{want}' in {lines:?}");
    }
    let run = root.join("run");
    let with = |steps| model::train::TrainArgs { init: Some(source.clone()), ..train_args(&data, &run, steps) };
    assert!(with(2).person_embedding, "the twins get the embedding by default");
    model::train::run(with(2)).unwrap();
    let file = engine::checkpoint::read_safetensors(&run.join("ckpt-2").join("model.safetensors")).unwrap();
    assert!(file.tensors.iter().any(|(n, shape, _)| n == "person" && shape == &[2, Config::named("tiny").unwrap().d]), "the checkpoint holds the embedding");
    assert!(file.metadata["config"].contains("\"person_embedding\":true"), "{}", file.metadata["config"]);
    assert!(info_lines(&run).iter().any(|l| l == "config.person_embedding: true"));
    // Resumed as it was started it goes on; with --no-person-embedding it is refused, saying which.
    model::train::run(model::train::TrainArgs { resume: true, init: None, ..with(3) }).unwrap();
    let err = format!("{:#}", model::train::run(model::train::TrainArgs { resume: true, person_embedding: false, ..train_args(&data, &run, 4) }).unwrap_err());
    assert!(err.contains("--no-person-embedding") && err.contains("with a person embedding"), "{err}");
    let out = root.join("sample");
    model::sample::run(sample_args(&run, &out)).unwrap();
    assert!(out.join("joints.npy").is_file());
    // Only the twins take one: the default leaves `single` (its own person tokens) as it was.
    let out = root.join("single");
    model::train::run(model::train::TrainArgs { arch: "single".into(), ..train_args(&data, &out, 1) }).unwrap();
    let file = engine::checkpoint::read_safetensors(&out.join("ckpt-1").join("model.safetensors")).unwrap();
    assert!(file.metadata["config"].contains("\"person_embedding\":false"), "{}", file.metadata["config"]);
}

#[test]
fn a_weight_average_is_the_sampled_model_and_resumes_exactly() {
    let root = ScratchDir::new("denoiser-ema");
    let data = root.join("data");
    model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [6, 2, 0], seed: 3 }, false).unwrap();
    // Validation at step 4, where the checkpoint is written.
    let plain_args = |out: &std::path::Path, steps| model::train::TrainArgs { val_every: 4, ema: 0.0, ..train_args(&data, out, steps) };
    let defaults = model::train::TrainArgs::with_defaults(&data, &root);
    assert_eq!((defaults.ema, defaults.path_weight), (0.999, 10.0), "train keeps the average and the path term by default");
    let with = |out: &std::path::Path, steps| model::train::TrainArgs { ema: 0.5, ..plain_args(out, steps) };
    let (run, plain) = (root.join("run"), root.join("plain"));
    model::train::run(with(&run, 4)).unwrap();
    model::train::run(plain_args(&plain, 4)).unwrap();
    let read = |p: std::path::PathBuf| engine::checkpoint::read_safetensors(&p).unwrap();
    let log = |dir: &std::path::Path| std::fs::read_to_string(dir.join("train-log.jsonl")).unwrap();
    let entries = |dir: &std::path::Path, key: &str| -> Vec<f32> {
        log(dir).lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()[key].as_f64()).map(|v| v as f32).collect()
    };
    // The average does not change the training itself: the same losses, the same raw weights.
    assert_eq!(entries(&run, "loss"), entries(&plain, "loss"));
    // The validation loss is of the weights each checkpoint's model holds: the average with it.
    let val_loss_of = |ckpt: std::path::PathBuf| {
        let dev = cpu();
        let (m, _, _) = model::sample::load_model(&dev, &ckpt).unwrap();
        let args = plain_args(&plain, 4);
        let (_, val, norm) = model::train::load_data(&data, None, Arch::Twin, &m.cfg, &args.labels, &model::train::default_text_model()).unwrap();
        let mut tr = model::train::Trainer::new(m, args.seed);
        tr.weights = model::train::loss_weights(&args, &norm);
        tr.validation_loss(&val, args.batch)
    };
    for dir in [&run, &plain] {
        assert_eq!(entries(dir, "val_loss"), vec![val_loss_of(dir.join("ckpt-4"))], "{}: the logged validation loss is not its model's", dir.display());
    }
    assert_ne!(entries(&run, "val_loss"), entries(&plain, "val_loss"));
    let (averaged, train, raw) = (read(run.join("ckpt-4/model.safetensors")), read(run.join("ckpt-4/train.safetensors")), read(plain.join("ckpt-4/model.safetensors")));
    assert_eq!(train.metadata.get("ema").map(String::as_str), Some("0.5"));
    let mut moved = 0.0f32;
    for (name, shape, want) in &raw.tensors {
        let (_, s, got) = train.tensors.iter().find(|(n, _, _)| *n == format!("raw.{name}")).expect("raw weights kept");
        assert!(s == shape && got == want, "raw.{name} differs from the run without an average");
        // model.safetensors holds the average of the weights after each step, not the last ones.
        let (_, _, avg) = averaged.tensors.iter().find(|(n, _, _)| n == name).unwrap();
        moved = moved.max(avg.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
    }
    assert!(moved > 1e-6, "model.safetensors holds the raw weights, not their average");
    // The step-4 average from step 2's checkpoint resumed equals the uninterrupted one.
    let again = root.join("again");
    model::train::run(with(&again, 2)).unwrap();
    model::train::run(model::train::TrainArgs { resume: true, ..with(&again, 4) }).unwrap();
    assert_eq!(log(&again), log(&run), "the resumed run's loss curve differs");
    assert_eq!(read(again.join("ckpt-4/model.safetensors")).tensors, averaged.tensors, "the resumed average differs");
    // Resuming with or without the average as the run was not started is refused, naming it.
    let err = format!("{:#}", model::train::run(model::train::TrainArgs { resume: true, ..plain_args(&again, 5) }).unwrap_err());
    assert!(err.contains("keeps a weight average") && err.contains("--ema"), "{err}");
    let err = format!("{:#}", model::train::run(model::train::TrainArgs { resume: true, ..with(&plain, 5) }).unwrap_err());
    assert!(err.contains("keeps no weight average") && err.contains("--ema 0"), "{err}");
    // Another config is refused, naming the first field that differs.
    let err = format!("{:#}", model::train::run(model::train::TrainArgs { config: "small".into(), resume: true, ..with(&again, 5) }).unwrap_err());
    assert!(err.contains("--config small") && err.contains("its blocks = 2, this run's blocks = 4"), "{err}");
    let err = model::train::run(model::train::TrainArgs { ema: 1.0, ..train_args(&data, &root.join("bad"), 1) }).unwrap_err().to_string();
    assert!(err.contains("--ema 1"), "{err}");
    // `sample` reads the average.
    let out = root.join("sample");
    model::sample::run(sample_args(&run, &out)).unwrap();
    assert!(out.join("joints.npy").is_file());
}

#[test]
fn train_then_sample_end_to_end() {
    let root = ScratchDir::new("denoiser-e2e");
    let data = root.join("data");
    model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [6, 2, 0], seed: 3 }, false).unwrap();
    let run = root.join("run");
    model::train::run(train_args(&data, &run, 6)).unwrap();
    assert!(run.join("ckpt-4/model.safetensors").is_file() && run.join("ckpt-6/train.safetensors").is_file(), "checkpoints missing");

    // Resuming from step 4 replays steps 5 and 6 exactly.
    let log = |dir: &std::path::Path| std::fs::read_to_string(dir.join("train-log.jsonl")).unwrap();
    let first = log(&run);
    let again = root.join("again");
    model::train::run(train_args(&data, &again, 4)).unwrap();
    model::train::run(model::train::TrainArgs { resume: true, ..train_args(&data, &again, 6) }).unwrap();
    assert_eq!(log(&again), first, "the resumed run's loss curve differs");
    assert!(model::train::run(train_args(&data, &run, 8)).unwrap_err().to_string().contains("--resume"));
    // A run does not go on with other normalisation statistics (here: a norm.json changed since).
    let norm_path = data.join("norm.json");
    let kept = std::fs::read_to_string(&norm_path).unwrap();
    let mut changed = model::motion::normalize::read(&data).unwrap();
    changed.state_std[0] *= 2.0;
    std::fs::write(&norm_path, serde_json::to_string(&changed).unwrap()).unwrap();
    let err = format!("{:#}", model::train::run(model::train::TrainArgs { resume: true, ..train_args(&data, &again, 8) }).unwrap_err());
    assert!(err.contains("other normalisation statistics"), "{err}");
    std::fs::write(&norm_path, kept).unwrap();

    let out = root.join("sample");
    model::sample::run(sample_args(&run, &out)).unwrap();
    for f in ["joints.npy", "joints_raw.npy", "features.npy", "state.npy", "person1.bvh", "person2.bvh", "preview.gif", "preview.png"] {
        assert!(out.join(f).is_file(), "sample did not write {f}");
    }
    let joints = model::motion::npy::read(&out.join("joints.npy")).unwrap();
    assert_eq!(joints.shape, vec![2, 13, 22, 3]);
    // joints.npy and the BVH files hold the same skeleton, frame by frame within 1 mm.
    for p in 0..2 {
        let (bvh, _) = model::motion::bvh::read_person(&out.join(format!("person{}.bvh", p + 1))).unwrap();
        let worst = bvh.iter().flatten().enumerate().map(|(i, v)| {
            let w = &joints.data[(p * 13 * 22 + i) * 3..(p * 13 * 22 + i) * 3 + 3];
            (*v - glam::DVec3::new(w[0] as f64, w[1] as f64, w[2] as f64)).length()
        }).fold(0.0, f64::max);
        assert!(worst < 1e-3, "person {p}: person{}.bvh is {worst} m from joints.npy", p + 1);
    }
    // The model file alone as F16 (`export --f16`): half the size, and it samples what the
    // checkpoint samples up to the rounding.
    let f16 = root.join("export/model.safetensors");
    model::export::run(model::export::ExportArgs { checkpoint: run.clone(), out: f16.clone(), f16: true }).unwrap();
    let size = |p: &std::path::Path| std::fs::metadata(p).unwrap().len() as f64;
    assert!(size(&f16) < 0.6 * size(&run.join("ckpt-6/model.safetensors")), "the F16 file is not about half the size");
    model::sample::run(model::sample::SampleArgs { checkpoint: Some(f16), ..sample_args(&run, &root.join("from-f16")) }).unwrap();
    let (a, b) = (model::motion::npy::read(&out.join("features.npy")).unwrap().data, model::motion::npy::read(&root.join("from-f16/features.npy")).unwrap().data);
    assert_close("features sampled from the F16 file", &b, &a, 0.02, 0.02);
    // meta.json names the actor; --actor-person 2 gives person 2 the active sentence.
    let meta = |dir: &std::path::Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap() };
    let m = meta(&out);
    assert_eq!((m["actor_slot"].as_u64(), m["sentences"][0].as_str()), (Some(0), Some("a person pushes the other person")), "{m}");
    let swapped = root.join("swapped");
    model::sample::run(model::sample::SampleArgs { actor_person: Some(2), ..sample_args(&run, &swapped) }).unwrap();
    let m = meta(&swapped);
    assert_eq!((m["actor_slot"].as_u64(), m["sentences"][1].as_str()), (Some(1), Some("a person pushes the other person")), "{m}");
    // Bad flags get clear errors.
    let err = |a: model::sample::SampleArgs| model::sample::run(a).unwrap_err().to_string();
    assert!(err(model::sample::SampleArgs { actor: None, receiver: None, text: Some("two people shake hands".into()), actor_person: Some(2), ..sample_args(&run, &out) }).contains("--actor-person"));
    assert!(err(model::sample::SampleArgs { frames: Some(500), ..sample_args(&run, &out) }).contains("--frames"));
    assert!(err(model::sample::SampleArgs { actor: None, receiver: None, text: Some(" ".into()), ..sample_args(&run, &out) }).contains("empty"));
    assert!(err(model::sample::SampleArgs { sampler: "ddpm".into(), ..sample_args(&run, &out) }).contains("ddim"));

    // Reaction generation: a CMU clip from Debian's assimp-testmodels held fixed as person 1.
    let clip = std::path::Path::new("/usr/share/assimp/models/BVH/01_01.bvh");
    assert!(clip.is_file(), "{} is missing: run scripts/setup.sh (it installs Debian's assimp-testmodels)", clip.display());
    let given = |dir: &str| model::sample::SampleArgs { given: Some(clip.to_path_buf()), ..sample_args(&run, &root.join(dir)) };
    model::sample::run(given("given")).unwrap();
    let want = model::motion::features::encode(&model::motion::bvh::load(clip, 20.0).unwrap()[..13]).unwrap();
    let npy = |f: &str| model::motion::npy::read(&root.join("given").join(f)).unwrap();
    let (feats, state, raw) = (npy("features.npy"), npy("state.npy"), npy("joints_raw.npy"));
    assert_eq!(feats.data[..12 * MOTION_DIM], want.features.concat()[..], "the given person's features are the clip's own");
    assert_eq!(state.data[..STATE_DIM], want.state[..], "the given person stands where the clip does");
    let decoded: Vec<f32> = model::motion::features::decode(&want.features, &want.state).iter().flatten().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32]).collect();
    assert_close("the given person's joints", &raw.data[..decoded.len()], &decoded, 1e-5, 1e-5);
    assert!(root.join("given/preview.gif").is_file() && root.join("given/person2.bvh").is_file());
    assert_eq!(meta(&root.join("given"))["actor_slot"].as_u64(), Some(0));
    model::sample::run(model::sample::SampleArgs { given_role: "receiver".into(), ..given("given-receiver") }).unwrap();
    let m = meta(&root.join("given-receiver"));
    assert_eq!((m["actor_slot"].as_u64(), m["sentences"][0].as_str()), (Some(1), Some("a person is pushed by the other person")), "{m}");
    // One person's features [F, 263] with its state [4] beside them work too.
    let solo = root.join("solo");
    std::fs::create_dir_all(&solo).unwrap();
    model::motion::npy::write(&solo.join("features.npy"), &model::motion::npy::Array::new(vec![40, MOTION_DIM], model::motion::features::encode(&model::motion::bvh::load(clip, 20.0).unwrap()[..41]).unwrap().features.concat()).unwrap()).unwrap();
    model::motion::npy::write(&solo.join("state.npy"), &model::motion::npy::Array::new(vec![STATE_DIM], want.state.to_vec()).unwrap()).unwrap();
    model::sample::run(model::sample::SampleArgs { given: Some(solo.join("features.npy")), frames: Some(30), ..given("given-features") }).unwrap();
    assert_eq!(npy("features.npy").shape, vec![2, 12, MOTION_DIM]);
    assert_eq!(model::motion::npy::read(&root.join("given-features/features.npy")).unwrap().shape, vec![2, 30, MOTION_DIM]);
    let short = root.join("short.npy");
    let poses: Vec<f32> = model::motion::bvh::load(clip, 20.0).unwrap()[..15].iter().flatten().flat_map(|v| [v.x as f32, v.y as f32, v.z as f32]).collect();
    model::motion::npy::write(&short, &model::motion::npy::Array::new(vec![15, 22, 3], poses).unwrap()).unwrap();
    let e = err(model::sample::SampleArgs { given: Some(short.clone()), ..given("x") });
    assert!(e.contains("short.npy") && e.contains("at least 1 s"), "{e}");
    let e = err(model::sample::SampleArgs { given: Some(out.join("joints.npy")), ..given("x") });
    assert!(e.contains("--given-person"), "{e}");
    let e = err(model::sample::SampleArgs { given: Some(data.join("manifest.json")), ..given("x") });
    assert!(e.contains("manifest.json") && e.contains("expected a .bvh"), "{e}");
    assert!(err(model::sample::SampleArgs { frames: Some(5000), ..given("x") }).contains("--frames"));

    let minilm = model::train::default_text_model().join("model.safetensors");
    // Another model's file is refused (here for its I64 tensor, before the metadata check).
    let e = err(sample_args(&minilm, &out));
    assert!(e.contains("model.safetensors") && (e.contains("not a duet denoiser") || e.contains("expected F32")), "{e}");

    // A checkpoint trained without condition drop refuses guidance.
    let plain = root.join("plain");
    model::train::run(model::train::TrainArgs { cond_drop: 0.0, ..train_args(&data, &plain, 2) }).unwrap();
    assert!(err(sample_args(&plain, &out)).contains("--cond-drop"));

    // `single`: one shared text, no role control.
    let single = root.join("single");
    model::train::run(model::train::TrainArgs { arch: "single".into(), ..train_args(&data, &single, 2) }).unwrap();
    assert!(err(sample_args(&single, &out)).contains("single"));
    let s_out = root.join("single-sample");
    model::sample::run(model::sample::SampleArgs { actor: None, receiver: None, text: Some("two people shake hands".into()), guidance: None, count: 2, ..sample_args(&single, &s_out) }).unwrap();
    assert!(s_out.join("sample-001/preview.gif").is_file());
    // It has no person to hold fixed.
    let e = err(model::sample::SampleArgs { checkpoint: Some(single), actor: None, receiver: None, text: Some("two people shake hands".into()), ..given("x") });
    assert!(e.contains("`single`") && e.contains("--given"), "{e}");
}

#[test]
fn role_labels_and_nan_loss() {
    let root = ScratchDir::new("denoiser-roles");
    let data = root.join("data");
    let manifest = model::motion::synth::write_dataset(&data, &model::motion::synth::SynthConfig { counts: [6, 2, 0], seed: 4 }, false).unwrap();
    // Labels for every asymmetric sample, the actor slot flipped: accepted.
    let samples: serde_json::Map<String, serde_json::Value> = manifest
        .samples
        .iter()
        .filter(|e| !e.symmetric)
        .map(|e| (e.id.clone(), serde_json::json!({"actor_slot": 1 - e.actor_slot.unwrap(), "confidence": 0.9})))
        .collect();
    let roles = root.join("roles.json");
    std::fs::write(&roles, serde_json::json!({"dataset": manifest.hash, "samples": samples}).to_string()).unwrap();
    let labelled = |out: &str, labels: &std::path::Path| model::train::TrainArgs { labels: labels.display().to_string(), ..train_args(&data, &root.join(out), 2) };
    model::train::run(labelled("roles", &roles)).unwrap();
    // Another data set's labels are refused.
    let stale = root.join("stale.json");
    std::fs::write(&stale, serde_json::json!({"dataset": "0123", "samples": {}}).to_string()).unwrap();
    let e = model::train::run(labelled("stale", &stale)).unwrap_err().to_string();
    assert!(e.contains("hash"), "{e}");
    let unknown = root.join("unknown.json");
    std::fs::write(&unknown, serde_json::json!({"dataset": manifest.hash, "samples": {"nope": {"actor_slot": 0, "confidence": 1.0}}}).to_string()).unwrap();
    let e = model::train::run(labelled("unknown", &unknown)).unwrap_err().to_string();
    assert!(e.contains("nope"), "{e}");

    // An absurd learning rate blows the loss up: training stops and keeps the good checkpoint.
    let run = root.join("nan");
    let e = model::train::run(model::train::TrainArgs { lr: 1e30, ckpt_every: 1, ..train_args(&data, &run, 5) }).unwrap_err().to_string();
    assert!(e.contains("the last good checkpoint is") && e.contains("ckpt-1"), "{e}");
    assert_eq!(std::fs::read_to_string(run.join("latest")).unwrap().trim(), "ckpt-1");
}

#[test]
fn samplers_recover_the_data_with_an_oracle_denoiser() {
    // With the exact prediction for a single data point (x0 itself, or the noise
    // eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)), both samplers must end at that point
    // for either target: this checks the schedule, the updates and the DDIM coefficients.
    let dev = cpu();
    let diff = Diffusion::new(&dev);
    let (seqs, f) = (2, 3);
    let x0m = random(seqs * f * MOTION_DIM, 61, 1.5);
    let x0s = random(seqs * STATE_DIM, 62, 1.5);
    let (tm, ts) = (dev.tensor(&[seqs, f, MOTION_DIM], &x0m), dev.tensor(&[seqs, STATE_DIM], &x0s));
    let eps_oracle = |xm: &engine::Tensor, xs: &engine::Tensor, t: usize| {
        let ab = diff.schedule.alphas_cumprod[t];
        let (a, b) = (ab.sqrt() as f32, (1.0 - ab).sqrt() as f32);
        (dev.scale(&dev.sub(xm, &dev.scale(&tm, a)), 1.0 / b), dev.scale(&dev.sub(xs, &dev.scale(&ts, a)), 1.0 / b))
    };
    let x0_oracle = |_: &engine::Tensor, _: &engine::Tensor, _: usize| (tm.clone(), ts.clone());
    for sampler in [Sampler::Ddpm, Sampler::Ddim { steps: 50 }] {
        for target in [Target::Eps, Target::X0] {
            let (m, s) = match target {
                Target::Eps => diffusion::run_sampler(&dev, &diff, &[9, 10], 2, f, sampler, target, None, None, None, eps_oracle, |_, _| {}),
                Target::X0 => diffusion::run_sampler(&dev, &diff, &[9, 10], 2, f, sampler, target, None, None, None, x0_oracle, |_, _| {}),
            };
            assert_close(&format!("{sampler:?} {target:?} motion"), &m.to_vec(), &x0m, 1e-3, 1e-3);
            assert_close(&format!("{sampler:?} {target:?} state"), &s.to_vec(), &x0s, 1e-3, 1e-3);
        }
    }
}

#[test]
fn sampling_reads_nothing_back_and_allocates_nothing_once_warm_on_gpu() {
    // A device of its own: the shared one's counters move with the other tests.
    gpu();
    let dev = Device::gpu().unwrap();
    let g = dev.as_gpu().unwrap().clone();
    let m = tiny(&dev, Arch::Twin);
    let x = inputs(Arch::Twin, 2, 6, vec![6; 4], 51);
    let text = x.text(&dev);
    let diff = Diffusion::new(&dev);
    // And with a person held fixed (reaction generation, two passes a step).
    let held = diffusion::Inpaint::new(&dev, dev.tensor(&[4, 6, MOTION_DIM], &random(4 * 6 * MOTION_DIM, 52, 1.0)), &[true, false, false, true], &[6; 4], 2);
    for given in [None, Some(&held)] {
        let run = |steps: usize| {
            let req = Request { lengths: &[6, 6], seed: 5, indices: &[0, 1], sampler: Sampler::Ddpm, text: &text, guidance: None, stop_after: Some(steps), given };
            diffusion::sample(&m, &diff, &req, |_, _| {}).0.to_vec()
        };
        run(3);
        let before = g.stats();
        run(8);
        let after = g.stats();
        let what = if given.is_some() { "inpainting" } else { "sampling" };
        assert_eq!(after.buffers_created, before.buffers_created, "{what} allocated new buffers once warm");
        // One submit per STEPS_PER_SUBMIT steps plus the final read: a read inside the loop would add more.
        let submits = after.submits - before.submits;
        assert!(submits <= (8 / diffusion::STEPS_PER_SUBMIT + 1) as u64, "{what}: {submits} submits for 8 steps");
    }
}

/// Writes `m`'s weights to DIR/model.safetensors, with duet's checkpoint metadata (format, arch,
/// config, `norm_hash` as the statistics' data set) or none (a bare weight file), leaving out the
/// tensors `skip` names and adding `extra`.
fn save_weights(dir: &std::path::Path, m: &Denoiser, meta: Option<(&Config, &str)>, skip: &str, extra: Option<(&str, &engine::Tensor)>) -> std::path::PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let named = m.params.named();
    let mut tensors: Vec<(String, &engine::Tensor)> = named.iter().filter(|(n, _)| skip.is_empty() || !n.contains(skip)).map(|(n, t)| (n.clone(), t)).collect();
    tensors.extend(extra.map(|(n, t)| (n.to_string(), t)));
    let mut metadata = engine::checkpoint::Metadata::new();
    if let Some((cfg, hash)) = meta {
        let norm = norm_of(hash);
        metadata = model::train::model_metadata(m, &norm, 0.0, 0).unwrap();
        metadata.insert("config".into(), serde_json::to_string(cfg).unwrap());
    }
    let path = dir.join("model.safetensors");
    engine::checkpoint::write_safetensors(&path, &tensors, &metadata).unwrap();
    path
}

/// Feature statistics of a made-up data set `hash` (only their equality matters here).
fn norm_of(hash: &str) -> model::motion::normalize::Norm {
    model::motion::normalize::Norm { feature_mean: vec![0.0; MOTION_DIM], feature_std: vec![1.0; MOTION_DIM], state_mean: vec![0.0; STATE_DIM], state_std: vec![1.0; STATE_DIM], pair_frame: true, std_floor: 0.01, train_samples: 1, train_frames: 1, dataset_hash: hash.into() }
}

#[test]
fn a_twin_initialised_from_a_twin_without_cross_attention_starts_identical() {
    // The twin is the single-person model plus the motion cross-attention, whose zero output
    // keeps the start identical.
    let dev = cpu();
    let base = tiny(&dev, Arch::TwinNoCross);
    let dir = ScratchDir::new("denoiser-init");
    let file = save_weights(&dir, &base, None, "", None);
    let twin = Denoiser::new(&dev, &Config::named("tiny").unwrap(), Arch::Twin, 3);
    let done = model::train::init_from(&twin, &file, None).unwrap();
    assert_eq!(done.loaded.len(), base.params.names.len(), "every tensor of the base model is copied");
    let x = inputs(Arch::Twin, 2, 5, vec![5, 4, 5, 4], 81);
    let (a, sa) = forward(&base, &x);
    let (b, sb) = forward(&twin, &x);
    assert_close("motion eps", &b, &a, 1e-6, 1e-5);
    assert_close("state eps", &sb, &sa, 1e-6, 1e-5);
}

#[test]
fn a_twin_initialised_from_solo_is_the_solo_model_applied_to_each_person() {
    // The paper's pretraining: every shared part comes from the single-person model; only the
    // motion cross-attention is new, and its zero-initialised output layer leaves the twin at
    // step 0 equal to the solo model run on each person alone (its own text, the pair's t).
    let dev = cpu();
    let cfg = Config::named("tiny").unwrap();
    let solo = tiny(&dev, Arch::Solo);
    let dir = ScratchDir::new("denoiser-init-solo");
    let file = save_weights(&dir, &solo, Some((&cfg, "data-a")), "", None);
    let twin = Denoiser::new(&dev, &cfg, Arch::Twin, 3);
    let done = model::train::init_from(&twin, &file, Some(&norm_of("data-a"))).unwrap();
    assert_eq!(done.loaded.len(), solo.params.names.len(), "every tensor of the solo model is copied");
    assert!(!done.fresh.is_empty() && done.fresh.iter().all(|n| n.contains(".motion_cross_attn.")), "new tensors: {:?}", done.fresh);
    assert_eq!(done.loaded.len() + done.fresh.len(), twin.params.names.len());
    let x = inputs(Arch::Twin, 2, 5, vec![5, 4, 5, 4], 83);
    let (a, sa) = forward_as(&solo, &x, &[x.t.clone(), x.t.clone()].concat());
    let (b, sb) = forward(&twin, &x);
    assert_close("motion", &b, &a, 1e-6, 1e-5);
    assert_close("state", &sb, &sa, 1e-6, 1e-5);
    // And the twin differs from it once the cross-attention is trained (here: randomised).
    twin.params.init(&dev, 9, true);
    model::train::init_from(&twin, &file, Some(&norm_of("data-a"))).unwrap();
    let (c, _) = forward(&twin, &x);
    assert!(c.iter().zip(&a).any(|(c, a)| (c - a).abs() > 1e-3), "the motion cross-attention, when not zero, changes the output");
}

#[test]
fn a_person_embedding_starts_at_zero_from_init_and_then_tells_the_twins_apart() {
    // `train --init TWIN` (the embedding is on by default): the embedding is the one new tensor and starts at
    // zero, so the model starts as the twin it came from (which swaps its outputs exactly with
    // the persons); once trained (here: randomised) person 1 and person 2 differ, so the same
    // inputs swapped no longer give the outputs swapped.
    let dev = cpu();
    let cfg = Config::named("tiny").unwrap();
    let base = tiny(&dev, Arch::Twin);
    let dir = ScratchDir::new("denoiser-init-person");
    let file = save_weights(&dir, &base, Some((&cfg, "data-a")), "", None);
    let with = Config { person_embedding: true, ..cfg.clone() };
    let m = Denoiser::new(&dev, &with, Arch::Twin, 3);
    let done = model::train::init_from(&m, &file, Some(&norm_of("data-a"))).unwrap();
    assert_eq!(done.fresh, ["person"], "only the embedding is new");
    let x = inputs(Arch::Twin, 2, 5, vec![5, 4, 5, 4], 87);
    let (a, sa) = forward(&base, &x);
    let (b, sb) = forward(&m, &x);
    assert_eq!((&b, &sb), (&a, &sa), "a zero embedding leaves the twin as it was");
    dev.write(&m.params.tensors[m.params.names.iter().position(|n| n == "person").unwrap()], &random(2 * with.d, 5, 0.5));
    let (c, sc) = forward(&m, &x);
    let (d, sd) = forward(&m, &swapped(&x));
    let n = 2 * x.f * MOTION_DIM;
    assert!([&c[n..], &c[..n]].concat().iter().zip(&d).any(|(c, d)| (c - d).abs() > 1e-3), "with an embedding the persons are told apart");
    assert!([&sc[2 * STATE_DIM..], &sc[..2 * STATE_DIM]].concat().iter().zip(&sd).any(|(c, d)| (c - d).abs() > 1e-3));
    // A model without one does not take an embedding from its --init source.
    let file = save_weights(&dir.join("with"), &m, Some((&with, "data-a")), "", None);
    let e = format!("{:#}", model::train::init_from(&base, &file, Some(&norm_of("data-a"))).err().expect("refused"));
    assert!(e.contains("person") && e.contains("not part of"), "{e}");
}

#[test]
fn init_refuses_another_config_target_statistics_or_tensor_set() {
    let dev = cpu();
    let tiny_cfg = Config::named("tiny").unwrap();
    let solo = tiny(&dev, Arch::Solo);
    let dir = ScratchDir::new("denoiser-init-refused");
    let err = |m: &Denoiser, file: &std::path::Path, hash: &str| format!("{:#}", model::train::init_from(m, file, Some(&norm_of(hash))).err().expect("refused"));
    let twin = Denoiser::build(&dev, &tiny_cfg, Arch::Twin);
    // Another width or depth: the first differing field is named.
    let mut deeper = tiny_cfg.clone();
    deeper.blocks += 1;
    let e = err(&Denoiser::build(&dev, &deeper, Arch::Twin), &save_weights(&dir.join("a"), &solo, Some((&tiny_cfg, "h")), "", None), "h");
    assert!(e.contains(&format!("whose blocks = {}; this model's (tiny) has blocks = {}", tiny_cfg.blocks, deeper.blocks)), "{e}");
    // Another target.
    let mut eps = tiny_cfg.clone();
    eps.target = if tiny_cfg.target == Target::X0 { Target::Eps } else { Target::X0 };
    let e = err(&twin, &save_weights(&dir.join("b"), &solo, Some((&eps, "h")), "", None), "h");
    assert!(e.contains("predicts"), "{e}");
    // Other statistics.
    let e = err(&twin, &save_weights(&dir.join("c"), &solo, Some((&tiny_cfg, "other-data")), "", None), "h");
    assert!(e.contains("normalisation statistics"), "{e}");
    // Bare files get the same checks on names and shapes.
    let e = err(&twin, &save_weights(&dir.join("d"), &solo, None, "blocks.1.self_attn", None), "h");
    assert!(e.contains("blocks.1.self_attn") && e.contains("missing"), "{e}");
    let person = dev.zeros(&[2, tiny_cfg.d]);
    let e = err(&twin, &save_weights(&dir.join("e"), &solo, None, "", Some(("person", &person))), "h");
    assert!(e.contains("person") && e.contains("not part of"), "{e}");
    let wrong = dev.zeros(&[3, 3]);
    let e = err(&twin, &save_weights(&dir.join("f"), &solo, None, "motion_out.bias", Some(("motion_out.bias", &wrong))), "h");
    assert!(e.contains("motion_out.bias") && e.contains("shape"), "{e}");
}

#[test]
fn gradients_match_finite_differences() {
    // The largest-gradient entry of parameters from every part of the network, on the CPU in
    // f32: central differences with h = 1e-2 agree to about 1e-3 of the gradient here.
    let dev = cpu();
    for arch in ARCHS {
        let m = tiny(&dev, arch);
        let x = inputs(arch, 2, 4, vec![4, 3, 4, 3], 91);
        let diff = Diffusion::new(&dev);
        let clean = Clean { motion: dev.tensor(&[4, 4, MOTION_DIM], &x.motion), state: dev.tensor(&[4, STATE_DIM], &x.state), lengths: x.lengths.clone() };
        let noise = diffusion::training_noise(&dev, clean.motion.shape(), 3, 9);
        let loss = |tape: &Tape| {
            let v = m.params.bind(tape);
            let prep = m.prepare(tape, &v);
            let ctx = m.encode_text(tape, &v, &x.text(&dev));
            let masks = m.masks(&dev, &x.lengths, x.f);
            (diffusion::loss(&m, &diff, tape, &v, &prep, &clean, &x.t, &noise, &masks, &ctx, LossWeights { state: 1.5, velocity: 0.7, path: 0.2, root: diffusion::ROOT_AS_IS }), v)
        };
        let tape = Tape::new(&dev);
        let (l, v) = loss(&tape);
        let grads = tape.backward(&l);
        let mut names = vec!["blocks.0.self_attn.q.weight", "blocks.1.text_cross_attn.k.weight", "blocks.1.text_cross_attn.v.bias", "blocks.0.ff.style.emb.weight", "blocks.1.ff.style.out.weight", "text_layers.0.norm1.weight", "text_proj.weight", "time_embed.0.weight", "pos", "state_in.weight", "motion_out.bias"];
        match arch {
            Arch::Twin => names.push("blocks.1.motion_cross_attn.kv_norm.weight"),
            Arch::Single => names.push("person"),
            Arch::TwinNoCross | Arch::Solo => {}
        }
        for name in names {
            let i = m.params.names.iter().position(|n| n == name).unwrap_or_else(|| panic!("{arch}: no parameter {name}"));
            let t = &m.params.tensors[i];
            let g = grads.get(&v[i]).unwrap().to_vec();
            let mut vals = t.to_vec();
            // The entry with the largest gradient, so that the check is not about rounding.
            let k = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
            let h = 1e-2;
            let at = |vals: &Vec<f32>| {
                dev.write(t, vals);
                loss(&Tape::no_grad(&dev)).0.value().to_scalar() as f64
            };
            let orig = vals[k];
            vals[k] = orig + h;
            let up = at(&vals);
            vals[k] = orig - h;
            let down = at(&vals);
            vals[k] = orig;
            dev.write(t, &vals);
            let fd = (up - down) / (2.0 * h as f64);
            assert!(g[k].abs() > 1e-5, "{arch} {name}: gradient {} is too small to check", g[k]);
            let err = (fd - g[k] as f64).abs();
            assert!(err <= 5e-3 * g[k].abs() as f64 + 2e-5, "{arch} {name}[{k}]: backward {} vs finite difference {fd}", g[k]);
        }
    }
}

#[test]
fn checkpoints_of_an_older_format_are_refused() {
    use engine::checkpoint::Metadata;
    use model::train::{check_format, FORMAT};
    let meta = |f: &str| Metadata::from([("format".to_string(), f.to_string())]);
    assert!(check_format(&meta(FORMAT), "m").is_ok());
    for old in ["duet-denoiser/1", "duet-denoiser/2"] {
        let e = check_format(&meta(old), "runs/x/model.safetensors").unwrap_err().to_string();
        assert!(e.contains("runs/x/model.safetensors") && e.contains(old) && e.contains("train it again"), "{e}");
    }
    let other = check_format(&Metadata::new(), "m").unwrap_err().to_string();
    assert!(other.contains("not a duet denoiser checkpoint"), "{other}");
}

#[test]
fn condition_drop_takes_both_texts_of_an_interaction_at_the_rate_asked() {
    let (mut pairs, mut dropped) = (0, 0);
    for step in 0..400 {
        let d = model::train::draw(1, step, &[60; 100], 16, 2, 0.1);
        for j in 0..16 {
            assert_eq!(d.drop[j], d.drop[16 + j], "step {step}: one text of interaction {j} dropped alone");
            pairs += 1;
            dropped += d.drop[j] as usize;
        }
    }
    let rate = dropped as f64 / pairs as f64;
    // 6400 draws: the standard error of the rate is 0.004.
    assert!((rate - 0.1).abs() < 0.015, "pairs dropped at rate {rate}, asked 0.1");
}

#[test]
fn batches_are_of_similar_lengths_and_every_item_comes_once_per_epoch() {
    use model::denoiser::SplitMix;
    let mut r = SplitMix::derive(9, 0, 0);
    let lengths: Vec<usize> = (0..4000).map(|_| 40 + r.below(61)).collect();
    // 1000 steps of 32 are 8 epochs of 4000, and whole pools (8 steps each).
    let mut seen = vec![0usize; lengths.len()];
    let (mut padded, mut used) = (0usize, 0usize);
    for step in 0..1000 {
        let d = model::train::draw(5, step, &lengths, 32, 2, 0.0);
        assert_eq!(d.idx.len(), 32);
        let longest = d.idx.iter().map(|&i| lengths[i]).max().unwrap();
        padded += 32 * longest;
        used += d.idx.iter().map(|&i| lengths[i]).sum::<usize>();
        d.idx.iter().for_each(|&i| seen[i] += 1);
        assert_eq!(d.idx, model::train::draw(5, step, &lengths, 32, 2, 0.0).idx, "step {step} drawn twice differs");
    }
    assert!(seen.iter().all(|&c| c == 8), "items seen {:?} to {:?} times in 8 epochs", seen.iter().min(), seen.iter().max());
    // Random batches of 32 from 40..=100 pad to about 98 frames, 30% more than they hold.
    let waste = padded as f64 / used as f64 - 1.0;
    assert!(waste < 0.08, "batches pad {:.1}% more frames than they hold", 100.0 * waste);
    // The pools' batches come in a shuffled order, not shortest first.
    let firsts: Vec<usize> = (0..8).map(|s| lengths[model::train::draw(5, s, &lengths, 32, 2, 0.0).idx[0]]).collect();
    assert!(firsts.windows(2).any(|w| w[0] > w[1]), "pool batches in length order: {firsts:?}");
}

#[test]
fn a_set_smaller_than_a_pool_still_draws_each_item_once_per_batch() {
    let lengths = [40, 90, 55, 70, 61, 45, 99, 80];
    for step in 0..20 {
        let mut idx = model::train::draw(2, step, &lengths, 8, 1, 0.0).idx;
        idx.sort();
        assert_eq!(idx, (0..8).collect::<Vec<_>>(), "step {step}");
    }
}
