//! The counter-based RNG and the DDPM kernels on each backend against the oracle's
//! definitions (pcg4d bit for bit, Box-Muller and the DDPM formulas in f64).

use duet_tests::*;
use engine::ops::ddpm::{Schedule, Update};
use engine::ops::rng::{normal_at, pcg4d, row_seeds};
use engine::Device;
use model::denoiser::Target;
use model::diffusion::{self, Sampler};

fn rng_u32_stream_is_bit_exact(dev: &Device) {
    for (seed, stream) in [(0u64, 0u32), (42, 7), (u64::MAX - 3, 999)] {
        let got = dev.rand_u32(10_000, seed, stream).to_vec();
        let want: Vec<u32> = (0..10_000).flat_map(|i| oracle::pcg4d([i, stream, seed as u32, (seed >> 32) as u32])).collect();
        assert_eq!(got, want, "{}: seed {seed} stream {stream}", dev.describe());
    }
    assert_ne!(pcg4d([0, 0, 0, 0]), pcg4d([1, 0, 0, 0]));
}
test_device!(rng_u32_stream_is_bit_exact, rng_u32_stream_is_bit_exact_cpu, rng_u32_stream_is_bit_exact_gpu);

fn row_seeded_normals_match_the_oracle(dev: &Device) {
    let seeds = [5u64, 1 << 33 | 9, 12];
    let got = dev.randn_rows(&[3, 7, 263], &row_seeds(dev, &seeds), 4).to_vec();
    let want: Vec<f64> = (0..3 * 7 * 263).map(|i| oracle::normal((i % (7 * 263)) as u32, 4, seeds[i / (7 * 263)])).collect();
    assert_oracle(&format!("{} randn_rows", dev.describe()), &got, &want, 2e-6, 0.0);
}
test_device!(row_seeded_normals_match_the_oracle, row_seeded_normals_match_the_oracle_cpu, row_seeded_normals_match_the_oracle_gpu);

fn rng_normals_match_and_are_standard(dev: &Device) {
    let n = 200_000;
    let a = dev.randn(&[n], 1234, 5).to_vec();
    // The f32 polynomials for ln and cos against Box-Muller in f64.
    let want: Vec<f64> = (0..n as u32).map(|i| oracle::normal(i, 5, 1234)).collect();
    assert_oracle(&format!("{} randn", dev.describe()), &a, &want, 2e-6, 0.0);
    assert_eq!(a[17], normal_at(17, 5, 1234));
    let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
    // Standard error of the mean is 1/sqrt(n) ~ 0.0022; of the variance ~ sqrt(2/n) ~ 0.0032.
    assert!(mean.abs() < 0.01, "mean {mean}");
    assert!((var - 1.0).abs() < 0.015, "variance {var}");
    let lag1 = a.windows(2).map(|w| (w[0] as f64 - mean) * (w[1] as f64 - mean)).sum::<f64>() / n as f64;
    assert!(lag1.abs() < 0.01, "neighbouring counters correlate: {lag1}");
    // Different streams and seeds give different noise.
    assert_ne!(dev.randn(&[8], 1234, 6).to_vec(), dev.randn(&[8], 1234, 5).to_vec());
    assert_ne!(dev.randn(&[8], 1235, 5).to_vec(), dev.randn(&[8], 1234, 5).to_vec());
}
test_device!(rng_normals_match_and_are_standard, rng_normals_match_and_are_standard_cpu, rng_normals_match_and_are_standard_gpu);

#[test]
fn schedule_is_as_written() {
    let s = Schedule::linear(1000, 1e-4, 0.02);
    assert!((s.betas[0] - 1e-4).abs() < 1e-15 && (s.betas[999] - 0.02).abs() < 1e-15);
    let t = s.table();
    // sigma_0 = 0 (abar_{-1} = 1); sigma_t^2 = b_t (1 - abar_{t-1}) / (1 - abar_t).
    assert_eq!(t[4], 0.0);
    let (b, ab, abp) = (s.betas[500], s.alphas_cumprod[500], s.alphas_cumprod[499]);
    assert!((t[500 * 8 + 4] as f64 - (b * (1.0 - abp) / (1.0 - ab)).sqrt()).abs() < 1e-7);
    assert!((t[999 * 8] as f64 - s.alphas_cumprod[999].sqrt()).abs() < 1e-9);
}

fn sampler_update_matches_the_oracle(dev: &Device) {
    // Both persons (groups) of 3 interactions, one or two prediction branches, with and
    // without noise, one seed per row or one for all.
    let shape = [6, 61, 263];
    let n: usize = shape.iter().product();
    let x = random(n, 1, 3.0);
    for branches in [1, 2] {
        let pred = random(branches * n, 2, 1.0);
        let pshape = [branches * 6, 61, 263];
        for (sigma, seeds) in [(0.3, &[77u64, 78, 1 << 40, 3, 5, 6][..]), (0.2, &[77][..]), (0.0, &[9][..])] {
            let up = Update { a: 1.01, w: [-0.5, 0.25], sigma, stream: 17 };
            let got = dev.sampler_update(&dev.tensor(&shape, &x), &dev.tensor(&pshape, &pred), branches, 2, up, &row_seeds(dev, seeds)).to_vec();
            let want = oracle::sampler_update(&x, &pred, branches, 2, 1.01, [-0.5, 0.25], sigma as f64, seeds, 17);
            assert_oracle(&format!("{} sampler_update, {branches} branch(es), sigma {sigma}, {} seeds", dev.describe(), seeds.len()), &got, &want, 1e-6, 1e-4);
        }
    }
}
test_device!(sampler_update_matches_the_oracle, sampler_update_matches_the_oracle_cpu, sampler_update_matches_the_oracle_gpu);

fn ddpm_steps_are_the_textbook_update(dev: &Device) {
    // The coefficients the sampler derives, for a noise and for an x_0 prediction, give
    // DESIGN.md's reverse step x_{t-1} = (x_t - b_t / sqrt(1 - abar_t) eps) / sqrt(a_t) + sigma_t z.
    let s = Schedule::linear(1000, 1e-4, 0.02);
    let shape = [4, 61, 263];
    let n: usize = shape.iter().product();
    let x = random(n, 1, 3.0);
    let p = random(n, 2, 1.0);
    let seeds = [77u64, 78, 1 << 40, 3];
    for t in [999usize, 500, 1, 0] {
        for target in [Target::Eps, Target::X0] {
            let (a, b, sigma) = diffusion::step_coefficients(&s, Sampler::Ddpm, t, t.checked_sub(1), target);
            let up = Update { a: a as f32, w: [b as f32, 0.0], sigma: sigma as f32, stream: t as u32 };
            let got = dev.sampler_update(&dev.tensor(&shape, &x), &dev.tensor(&shape, &p), 1, 2, up, &row_seeds(dev, &seeds)).to_vec();
            let eps = match target {
                Target::Eps => p.clone(),
                Target::X0 => oracle::eps_from_x0(&x, &p, t),
            };
            assert_oracle(&format!("{} DDPM step t={t}, {target:?}", dev.describe()), &got, &oracle::ddpm_step(&x, &eps, t, &seeds, t as u32), 1e-5, 1e-4);
        }
    }
}
test_device!(ddpm_steps_are_the_textbook_update, ddpm_steps_are_the_textbook_update_cpu, ddpm_steps_are_the_textbook_update_gpu);

fn q_sample_uses_each_sequences_t(dev: &Device) {
    let s = Schedule::linear(1000, 1e-4, 0.02);
    let shape = [3, 7, 5];
    let x0 = random(105, 3, 1.0);
    let e = random(105, 4, 1.0);
    let ts = [0u32, 999, 321];
    let got = dev.q_sample(&dev.tensor(&shape, &x0), &dev.tensor(&shape, &e), &dev.ids(&ts), &dev.schedule_table(&s)).to_vec();
    assert_oracle(&format!("{} q_sample", dev.describe()), &got, &oracle::q_sample(&x0, &e, &ts), 1e-6, 1e-4);
}
test_device!(q_sample_uses_each_sequences_t, q_sample_uses_each_sequences_t_cpu, q_sample_uses_each_sequences_t_gpu);

#[test]
fn rng_polynomials_match_libm() {
    // normal_at's own ln and cos (shared with the GPU) against f64 libm over many counters.
    for i in 0..100_000u32 {
        let r = pcg4d([i, 3, 9, 0]);
        let u1 = ((r[0] >> 8) as f64 + 1.0) / 16777216.0;
        let u2 = (r[1] >> 8) as f64 / 16777216.0;
        let want = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        let got = normal_at(i, 3, 9) as f64;
        assert!((got - want).abs() < 2e-6, "counter {i}: {got} vs {want}");
    }
}

fn timestep_embedding_follows_the_formula(d: &Device) {
    use engine::ops::ddpm::timestep_table;
    let (steps, dim) = (1000, 128);
    let table = timestep_table(steps, dim);
    let ts = [0u32, 1, 500, 999];
    let got = d.timestep_embedding(&d.tensor(&[steps, dim], &table), &d.ids(&ts)).to_vec();
    for (r, &t) in ts.iter().enumerate() {
        for i in [0usize, 1, 17, 63] {
            let a = t as f64 * 10000f64.powf(-(i as f64) / 64.0);
            assert!((got[r * dim + i] as f64 - a.cos()).abs() < 1e-6, "{}: cos t={t} i={i}", d.describe());
            assert!((got[r * dim + 64 + i] as f64 - a.sin()).abs() < 1e-6, "{}: sin t={t} i={i}", d.describe());
        }
    }
}
test_device!(timestep_embedding_follows_the_formula, timestep_embedding_follows_the_formula_cpu, timestep_embedding_follows_the_formula_gpu);
