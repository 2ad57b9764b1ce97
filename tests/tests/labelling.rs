//! The PIT loss of role labelling on each backend: per-interaction losses add up to the
//! training loss; the PIT loss is the sum of the smaller of the two assignments' losses, and its
//! gradient (network and condition vectors) is that of the chosen branches alone.

use duet_tests::*;
use engine::{Device, Tape, Tensor};
use model::denoiser::{Arch, Config, Denoiser, MOTION_DIM, STATE_DIM};
use model::diffusion::{self, Diffusion, LossWeights};
use model::label::Labeller;
use model::train::{self, Item};

fn item(seed: u64, frames: usize) -> Item {
    Item { frames, motion: random(2 * frames * MOTION_DIM, seed, 1.0), state: random(2 * STATE_DIM, seed + 100, 1.0), texts: vec![] }
}

fn per_interaction_losses_add_up_to_the_training_loss(dev: &Device) {
    let cfg = Config::named("tiny").unwrap();
    let model = Denoiser::new(dev, &cfg, Arch::Twin, 3);
    let items = vec![item(1, 5), item(2, 8), item(3, 3)];
    let clean = train::clean_batch(dev, &items, &[0, 1, 2]);
    let tokens: Vec<f32> = random(6 * 2 * model::denoiser::TEXT_IN, 9, 1.0);
    let text = model::denoiser::TextBatch { tokens: dev.tensor(&[6, 2, model::denoiser::TEXT_IN], &tokens), lengths: vec![2, 1, 2, 2, 0, 1] };
    let diff = Diffusion::new(dev);
    let t = [10, 500, 990];
    let noise = diffusion::training_noise(dev, clean.motion.shape(), 4, 7);
    let weights = LossWeights { state: 2.0, velocity: 3.0, path: 0.4, root: diffusion::ROOT_AS_IS };
    let tape = Tape::no_grad(dev);
    let v = model.params.bind(&tape);
    let prep = model.prepare(&tape, &v);
    let ctx = model.encode_text(&tape, &v, &text);
    let masks = model.masks(dev, &clean.lengths, clean.motion.shape()[1]);
    let whole = diffusion::loss(&model, &diff, &tape, &v, &prep, &clean, &t, &noise, &masks, &ctx, weights).value().to_scalar();
    let parts = diffusion::interaction_losses(&model, &diff, &tape, &v, &prep, &clean, &t, &noise, &masks, &ctx, weights).value().to_vec();
    assert_eq!(parts.len(), 3);
    let sum: f32 = parts.iter().sum();
    assert!((sum - whole).abs() <= 1e-5 * whole.abs().max(1.0), "{} {parts:?} sum {sum} vs loss {whole}", dev.describe());
}
test_device!(per_interaction_losses_add_up_to_the_training_loss, per_interaction_losses_add_up_to_the_training_loss_cpu, per_interaction_losses_add_up_to_the_training_loss_gpu);

fn pit_loss_takes_the_better_assignment_and_trains_only_it(dev: &Device) {
    let cfg = Config::named("tiny").unwrap();
    // Class 0 asymmetric (w1, w2), class 1 symmetric (one vector).
    let lab = Labeller::new(dev, &cfg, vec![false, true], 11);
    // Zero-initialised output layers would hide the text at first (both assignments tie).
    lab.model.params.init(dev, 11, true);
    let items = vec![item(1, 6), item(2, 9), item(3, 4), item(4, 7)];
    let classes = vec![0, 0, 1, 0];
    let (idx, t) = ([0, 1, 2, 3], [50, 300, 600, 900]);

    let tape = Tape::new(dev);
    let (pit, vars) = lab.pit_loss(&tape, &items, &classes, &idx, &t, 5);
    let pit_grads = tape.backward(&pit);

    // The same batch, t and noise: both assignments' losses, and the chosen branches summed
    // through constant 0/1 masks instead of min.
    let tape2 = Tape::new(dev);
    let (la, lb, mut vars2, conditions) = lab.assignment_losses(&tape2, &items, &classes, &idx, &t, 5);
    vars2.push(conditions);
    let (a, b) = (la.value().to_vec(), lb.value().to_vec());
    let want: f32 = a.iter().zip(&b).map(|(x, y)| x.min(*y)).sum();
    let got = pit.value().to_scalar();
    assert!((got - want).abs() <= 1e-5 * want.max(1.0), "{}: PIT loss {got} vs sum of minima {want} (A {a:?}, B {b:?})", dev.describe());
    // The symmetric pair's two assignments are the same.
    assert!((a[2] - b[2]).abs() <= 1e-6 * a[2].max(1.0), "symmetric class: {} vs {}", a[2], b[2]);
    assert!(a.iter().zip(&b).enumerate().any(|(k, (x, y))| k != 2 && x != y), "the asymmetric assignments differ: {a:?} {b:?}");
    let pick_a: Vec<f32> = a.iter().zip(&b).map(|(x, y)| (x <= y) as u8 as f32).collect();
    let pick_b: Vec<f32> = pick_a.iter().map(|p| 1.0 - p).collect();
    let mask = |m: &[f32]| tape2.constant(&dev.tensor(&[m.len()], m));
    let chosen = tape2.add(&tape2.mul(&la, &mask(&pick_a)), &tape2.mul(&lb, &mask(&pick_b)));
    let branch_grads = tape2.backward(&tape2.sum_all(&chosen));
    assert_eq!(vars.len(), vars2.len());
    for (k, (x, y)) in vars.iter().zip(&vars2).enumerate() {
        let g1: Vec<f32> = pit_grads.get(x).map(Tensor::to_vec).unwrap_or_default();
        let g2: Vec<f32> = branch_grads.get(y).map(Tensor::to_vec).unwrap_or_default();
        assert_close(&format!("{}: gradient of parameter {k}, PIT vs the chosen branches", dev.describe()), &g1, &g2, 1e-6, 1e-5);
    }
    // The condition vectors get a gradient (they are parameters, not constants).
    let last = vars.last().unwrap();
    assert!(pit_grads.get(last).map(|g| g.to_vec().iter().any(|v| *v != 0.0)).unwrap_or(false), "no gradient reached the condition vectors");
}
test_device!(pit_loss_takes_the_better_assignment_and_trains_only_it, pit_loss_takes_the_better_assignment_and_trains_only_it_cpu, pit_loss_takes_the_better_assignment_and_trains_only_it_gpu);

fn anchored_pairs_train_under_their_known_assignment(dev: &Device) {
    let cfg = Config::named("tiny").unwrap();
    let lab = Labeller::new(dev, &cfg, vec![false], 12);
    lab.model.params.init(dev, 12, true);
    let items = vec![item(5, 6), item(6, 9), item(7, 5)];
    let (classes, idx, t) = (vec![0, 0, 0], [0, 1, 2], [200, 400, 600]);
    let tape = Tape::new(dev);
    let (la, lb, _, _) = lab.assignment_losses(&tape, &items, &classes, &idx, &t, 9);
    let (a, b) = (la.value().to_vec(), lb.value().to_vec());
    // Pairs 0 and 2 are annotated with the assignment that loses (so min would not pick it).
    let worse = |k: usize| if a[k] <= b[k] { 1u8 } else { 0 };
    let actor = [Some(worse(0)), None, Some(worse(2))];
    let tape = Tape::new(dev);
    let (loss, _) = lab.anchored_pit_loss(&tape, &items, &classes, &idx, &t, 9, &actor);
    let want = a[0].max(b[0]) + a[1].min(b[1]) + a[2].max(b[2]);
    let got = loss.value().to_scalar();
    assert!((got - want).abs() <= 1e-5 * want.max(1.0), "{}: anchored PIT loss {got}, want {want} (A {a:?}, B {b:?})", dev.describe());
}
test_device!(anchored_pairs_train_under_their_known_assignment, anchored_pairs_train_under_their_known_assignment_cpu, anchored_pairs_train_under_their_known_assignment_gpu);
