//! Sampling interactions of their own lengths: the noise of interaction k depends only on
//! (seed, k) and the frame, so a batch gives the same interactions as sampling them one by one,
//! and the padding of a short interaction never changes a longer one; `generate` batches items
//! of similar lengths and returns each its own.

use duet_tests::*;
use engine::ops::rng::row_seeds;
use engine::Device;
use model::denoiser::{Arch, Config, Denoiser, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use model::diffusion::{self, Diffusion, Request, Sampler};
use model::sample::{self, Options, Wanted};
use model::text::SentenceFeatures;

/// Texts of `lengths.len()` interactions (2 per interaction, person 1 of each first).
fn texts(dev: &Device, which: &[usize]) -> TextBatch {
    let l = 4;
    let all: Vec<Vec<f32>> = (0..8).map(|i| random(l * TEXT_IN, 300 + i as u64, 1.0)).collect();
    let seqs: Vec<usize> = which.iter().map(|&k| 2 * k).chain(which.iter().map(|&k| 2 * k + 1)).collect();
    let tokens: Vec<f32> = seqs.iter().flat_map(|&s| all[s % 8].clone()).collect();
    TextBatch { tokens: dev.tensor(&[seqs.len(), l, TEXT_IN], &tokens), lengths: vec![l; seqs.len()] }
}

/// Interaction k's (motion [2, len, 263], state [2, 4]) of a batch sampled with `lengths`.
fn run(dev: &Device, m: &Denoiser, lengths: &[usize], which: &[usize], first: u64, sampler: Sampler, stop: Option<usize>) -> Vec<(Vec<f32>, Vec<f32>)> {
    let diff = Diffusion::new(dev);
    let text = texts(dev, which);
    let req = Request { lengths, seed: 3, indices: &(first..first + lengths.len() as u64).collect::<Vec<_>>(), sampler, text: &text, guidance: None, stop_after: stop, given: None };
    let (xm, xs) = diffusion::sample(m, &diff, &req, |_, _| {});
    let (xm, xs) = (xm.to_vec(), xs.to_vec());
    let (n, f) = (lengths.len(), req.frames());
    (0..n)
        .map(|k| {
            let mut motion = Vec::new();
            let mut state = Vec::new();
            for p in 0..2 {
                let s = p * n + k;
                motion.extend_from_slice(&xm[s * f * MOTION_DIM..(s * f + lengths[k]) * MOTION_DIM]);
                state.extend_from_slice(&xs[s * STATE_DIM..(s + 1) * STATE_DIM]);
            }
            (motion, state)
        })
        .collect()
}

fn batch_equals_one_by_one(dev: &Device) {
    let m = Denoiser::build(dev, &Config::named("tiny").unwrap(), Arch::Twin);
    m.params.init(dev, 11, true);
    let lengths = [5, 9, 3, 9];
    for (sampler, stop) in [(Sampler::Ddim { steps: 8 }, None), (Sampler::Ddpm, Some(12))] {
        let batch = run(dev, &m, &lengths, &[0, 1, 2, 3], 0, sampler, stop);
        for (k, &len) in lengths.iter().enumerate() {
            let alone = run(dev, &m, &[len], &[k], k as u64, sampler, stop);
            let name = format!("{} {sampler:?}: interaction {k} ({len} frames)", dev.describe());
            assert_close(&format!("{name} motion"), &batch[k].0, &alone[0].0, 1e-5, 1e-4);
            assert_close(&format!("{name} state"), &batch[k].1, &alone[0].1, 1e-5, 1e-4);
        }
        // And the noise really differs between interactions: two of the same texts and length.
        let twins = run(dev, &m, &[5, 5], &[0, 0], 0, sampler, stop);
        assert!(twins[0].0.iter().zip(&twins[1].0).any(|(a, b)| (a - b).abs() > 1e-3), "interactions 0 and 1 drew the same noise");
    }
}

test_device!(batch_equals_one_by_one, a_batch_of_several_lengths_samples_what_each_alone_samples_cpu, a_batch_of_several_lengths_samples_what_each_alone_samples_gpu);

fn rows_of_noise_are_independent(dev: &Device) {
    let seeds = [17u64, 1 << 40 | 5, 99];
    let all = dev.randn_rows(&[3, 6, 263], &row_seeds(dev, &seeds), 4).to_vec();
    for (r, &s) in seeds.iter().enumerate() {
        // A row alone, and a shorter row (less padding): the same values frame by frame.
        let alone = dev.randn_rows(&[1, 6, 263], &row_seeds(dev, &[s]), 4).to_vec();
        assert_eq!(&all[r * 6 * 263..(r + 1) * 6 * 263], &alone[..], "row {r}");
        let short = dev.randn_rows(&[1, 4, 263], &row_seeds(dev, &[s]), 4).to_vec();
        assert_eq!(&all[r * 6 * 263..r * 6 * 263 + 4 * 263], &short[..], "row {r}, 4 frames");
    }
    assert_ne!(all[..263], all[6 * 263..7 * 263], "rows with different seeds agree");
    // One seed for the whole tensor is the plain stream.
    assert_eq!(dev.randn(&[2, 5], 17, 4).to_vec(), dev.randn_rows(&[2, 5], &row_seeds(dev, &[17]), 4).to_vec());
}

test_device!(rows_of_noise_are_independent, rows_of_noise_are_independent_cpu, rows_of_noise_are_independent_gpu);

#[test]
fn batches_are_cut_from_the_items_in_order_of_length() {
    assert_eq!(sample::batches_by_length(&[30, 12, 40, 12, 25], 2), vec![vec![1, 3], vec![4, 0], vec![2]]);
    assert_eq!(sample::batches_by_length(&[5, 3], 16), vec![vec![1, 0]]);
    assert!(sample::batches_by_length(&[], 4).is_empty());
}

/// `generate` samples its items in batches of similar lengths, each interaction with the noise of
/// its own index: in batches of 2 (sorted, so not in the items' order) and one by one it returns,
/// in the items' order, what one sampler run of item k alone with noise index k gives.
fn generate_in_length_batches_returns_each_items_own_interaction(dev: &Device) {
    let path = sample::default_model().unwrap_or_else(|e| panic!("{e}"));
    let (m, norm, _) = sample::load_model(dev, &path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
    let feats: Vec<SentenceFeatures> = (0..2).map(|i| SentenceFeatures { tokens: random(4 * TEXT_IN, 70 + i, 1.0), len: 4, pooled: random(TEXT_IN, 80 + i, 0.05) }).collect();
    let frames = [30, 12, 40, 12, 25];
    let wanted: Vec<Wanted> = frames.iter().map(|&f| Wanted { texts: vec![&feats[0], &feats[1]], frames: f, given: None }).collect();
    let opts = |batch| Options { seed: 2, sampler: Sampler::Ddim { steps: 4 }, guidance: None, batch, passes: 1 };
    let diff = Diffusion::new(dev);
    let (batched, one_by_one) = (sample::generate(&m, &diff, &norm, &wanted, &opts(2)).unwrap(), sample::generate(&m, &diff, &norm, &wanted, &opts(1)).unwrap());
    for k in 0..frames.len() {
        let index = [k as u64];
        let run = sample::start(&m, &diff, &norm, &wanted[k..k + 1], &index, &opts(1), |_, _| {}).unwrap();
        let (motion, state) = (run.motion.to_vec(), run.state.to_vec());
        let alone = run.finish(&motion, &state, &norm).unwrap().remove(0);
        for (how, g) in [("in batches of 2", &batched[k]), ("one by one", &one_by_one[k])] {
            for p in 0..2 {
                assert_eq!(g.features[p].len(), frames[k], "item {k} {how}: {} frames for person {}, not its {}", g.features[p].len(), p + 1, frames[k]);
                let name = format!("{} item {k} ({} frames) {how}, person {}", dev.describe(), frames[k], p + 1);
                assert_close(&format!("{name} features"), &g.features[p].concat(), &alone.features[p].concat(), 1e-4, 1e-3);
                assert_close(&format!("{name} state"), &g.state[p], &alone.state[p], 1e-4, 1e-3);
            }
        }
    }
    // The two items of 12 frames share texts and length: only their noise tells them apart.
    assert!(batched[1].features[0].concat().iter().zip(batched[3].features[0].concat()).any(|(x, y)| (x - y).abs() > 1e-3), "items 1 and 3 drew the same noise");
}

test_device!(generate_in_length_batches_returns_each_items_own_interaction, generate_in_length_batches_returns_each_items_own_interaction_cpu, generate_in_length_batches_returns_each_items_own_interaction_gpu);
