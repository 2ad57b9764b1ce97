//! Reaction generation (`sample --given`): the held person comes back exactly, holding nothing is
//! plain sampling, the generated person follows the held one only through the motion
//! cross-attention, and the GPU samples what the CPU samples.

use duet_tests::*;
use engine::{Device, Tensor};
use model::denoiser::{Arch, Config, Denoiser, Target, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use model::diffusion::{self, Diffusion, Inpaint, Request, Sampler};

fn tiny(dev: &Device, arch: Arch) -> Denoiser {
    let m = Denoiser::build(dev, &Config::named("tiny").unwrap(), arch);
    // Zero-initialised layers randomised too, so that the motion cross-attention is live.
    m.params.init(dev, 13, true);
    m
}

/// Two texts per interaction, person 1 of each first.
fn texts(dev: &Device, n: usize) -> TextBatch {
    let l = 3;
    TextBatch { tokens: dev.tensor(&[2 * n, l, TEXT_IN], &random(2 * n * l * TEXT_IN, 40, 1.0)), lengths: vec![l; 2 * n] }
}

/// Held motion of 2n sequences of `f` frames (normalised, from `seed`), holding `rows`.
fn held(dev: &Device, lengths: &[usize], f: usize, rows: &[usize], seed: u64, passes: usize) -> (Inpaint, Vec<f32>) {
    let seqs = 2 * lengths.len();
    let motion = random(seqs * f * MOTION_DIM, seed, 1.5);
    let flags: Vec<bool> = (0..seqs).map(|s| rows.contains(&s)).collect();
    let seq_lengths: Vec<usize> = lengths.iter().chain(lengths).copied().collect();
    (Inpaint::new(dev, dev.tensor(&[seqs, f, MOTION_DIM], &motion), &flags, &seq_lengths, passes), motion)
}

fn sample(m: &Denoiser, lengths: &[usize], sampler: Sampler, stop: Option<usize>, given: Option<&Inpaint>) -> (Vec<f32>, Vec<f32>) {
    let dev = m.device();
    let diff = Diffusion::new(dev);
    let text = texts(dev, lengths.len());
    let req = Request { lengths, seed: 4, indices: &(0..lengths.len() as u64).collect::<Vec<_>>(), sampler, text: &text, guidance: None, stop_after: stop, given };
    let (xm, xs) = diffusion::sample(m, &diff, &req, |_, _| {});
    (xm.to_vec(), xs.to_vec())
}

/// Sequence `s`'s first `len` frames of a [seqs, f, 263] tensor.
fn rows(x: &[f32], f: usize, s: usize, len: usize) -> &[f32] {
    &x[s * f * MOTION_DIM..(s * f + len) * MOTION_DIM]
}

fn held_rows_end_exactly_at_the_given_motion(dev: &Device) {
    let m = tiny(dev, Arch::Twin);
    let lengths = [5, 8];
    // Person 1 of interaction 0 and person 2 of interaction 1 (rows 0 and 3 of 4).
    for passes in [1, 2] {
        let (given, motion) = held(dev, &lengths, 8, &[0, 3], 21, passes);
        let (xm, _) = sample(&m, &lengths, Sampler::Ddim { steps: 6 }, None, Some(&given));
        for (s, len) in [(0, 5), (3, 8)] {
            assert_eq!(rows(&xm, 8, s, len), rows(&motion, 8, s, len), "{} passes {passes}: held row {s}", dev.describe());
        }
        // The free rows are generated: not the held values.
        assert!(rows(&xm, 8, 1, 5).iter().zip(rows(&motion, 8, 1, 5)).any(|(a, b)| (a - b).abs() > 1e-2));
    }
    // DDPM's last step too (a predictor of zeros keeps all 1000 steps cheap).
    let diff = Diffusion::new(dev);
    let (given, motion) = held(dev, &[4], 4, &[1], 22, 2);
    let zeros = |xm: &Tensor, xs: &Tensor, _t: usize| (dev.zeros(xm.shape()), dev.zeros(xs.shape()));
    let (xm, _) = diffusion::run_sampler(dev, &diff, &[1, 2], 2, 4, Sampler::Ddpm, Target::X0, None, None, Some(&given), zeros, |_, _| {});
    assert_eq!(rows(&xm.to_vec(), 4, 1, 4), rows(&motion, 4, 1, 4), "{} DDPM: held row", dev.describe());
}

test_device!(held_rows_end_exactly_at_the_given_motion, held_rows_end_exactly_at_the_given_motion_cpu, held_rows_end_exactly_at_the_given_motion_gpu);

fn holding_nothing_is_plain_sampling(dev: &Device) {
    let m = tiny(dev, Arch::Twin);
    for (sampler, stop) in [(Sampler::Ddim { steps: 5 }, None), (Sampler::Ddpm, Some(6))] {
        let (none, _) = held(dev, &[6, 6], 6, &[], 23, 1);
        assert_eq!(sample(&m, &[6, 6], sampler, stop, Some(&none)), sample(&m, &[6, 6], sampler, stop, None), "{} {sampler:?}", dev.describe());
    }
}

test_device!(holding_nothing_is_plain_sampling, holding_nothing_is_plain_sampling_cpu, holding_nothing_is_plain_sampling_gpu);

#[test]
fn the_generated_person_follows_the_given_one_only_through_motion_cross_attention() {
    let dev = cpu();
    for arch in [Arch::Twin, Arch::TwinNoCross] {
        let m = tiny(&dev, arch);
        // Person 1 held with two different motions; person 2 (row 1) generated.
        let generated = |seed: u64| {
            let (given, _) = held(&dev, &[6], 6, &[0], seed, 1);
            sample(&m, &[6], Sampler::Ddim { steps: 5 }, None, Some(&given))
        };
        let ((ma, sa), (mb, sb)) = (generated(24), generated(25));
        let change = rows(&ma, 6, 1, 6).iter().zip(rows(&mb, 6, 1, 6)).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let state_change = sa[STATE_DIM..].iter().zip(&sb[STATE_DIM..]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        match arch {
            Arch::Twin => assert!(change > 1e-2, "twin: the generated person ignores the given one (max change {change})"),
            _ => assert!(change < 1e-6 && state_change < 1e-6, "twin-no-cross: the generated person changed by {change} (state {state_change}) with the given one"),
        }
    }
}

#[test]
fn inpainting_matches_the_cpu_on_gpu() {
    for (sampler, passes) in [(Sampler::Ddpm, 1), (Sampler::Ddpm, 3), (Sampler::Ddim { steps: 50 }, 2)] {
        let run = |dev: &Device| {
            let m = tiny(dev, Arch::Twin);
            let (given, _) = held(dev, &[6, 4], 6, &[0, 3], 26, passes);
            sample(&m, &[6, 4], sampler, Some(4), Some(&given))
        };
        let ((cm, cs), (gm, gs)) = (run(&cpu()), run(&gpu()));
        assert_close(&format!("{sampler:?} x {passes} motion"), &gm, &cm, 1e-5, 1e-4);
        assert_close(&format!("{sampler:?} x {passes} state"), &gs, &cs, 1e-5, 1e-4);
    }
}
