//! The counter-based RNG and the DDPM kernels against their CPU twins.

use duet_tests::*;
use engine::ops::ddpm::Schedule;
use engine::ops::rng::{normal_at, pcg4d};

#[test]
fn rng_u32_stream_is_bit_identical() {
    let (g, c) = (gpu(), cpu());
    for (seed, stream) in [(0u64, 0u32), (42, 7), (u64::MAX - 3, 999)] {
        let a = g.rand_u32(10_000, seed, stream).to_vec();
        let b = c.rand_u32(10_000, seed, stream).to_vec();
        assert_eq!(a, b, "seed {seed} stream {stream}");
    }
    assert_ne!(pcg4d([0, 0, 0, 0]), pcg4d([1, 0, 0, 0]));
}

#[test]
fn rng_normals_match_and_are_standard() {
    let (g, c) = (gpu(), cpu());
    let n = 200_000;
    let a = g.randn(&[n], 1234, 5).to_vec();
    let b = c.randn(&[n], 1234, 5).to_vec();
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(worst <= 1e-6, "GPU and CPU normals differ by {worst:e}");
    assert_eq!(b[17], normal_at(17, 5, 1234));
    let mean = a.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
    // Standard error of the mean is 1/sqrt(n) ~ 0.0022; of the variance ~ sqrt(2/n) ~ 0.0032.
    assert!(mean.abs() < 0.01, "mean {mean}");
    assert!((var - 1.0).abs() < 0.015, "variance {var}");
    let lag1 = a.windows(2).map(|w| (w[0] as f64 - mean) * (w[1] as f64 - mean)).sum::<f64>() / n as f64;
    assert!(lag1.abs() < 0.01, "neighbouring counters correlate: {lag1}");
    // Different streams and seeds give different noise.
    assert_ne!(c.randn(&[8], 1234, 6).to_vec(), c.randn(&[8], 1234, 5).to_vec());
    assert_ne!(c.randn(&[8], 1235, 5).to_vec(), c.randn(&[8], 1234, 5).to_vec());
}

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

#[test]
fn ddpm_step_matches_cpu_and_formula() {
    let (g, c) = (gpu(), cpu());
    let s = Schedule::linear(1000, 1e-4, 0.02);
    let shape = [4, 61, 263];
    let n: usize = shape.iter().product();
    let x = random(n, 1, 3.0);
    let e = random(n, 2, 1.0);
    for t in [999usize, 500, 1, 0] {
        let run = |d: &engine::Device| d.ddpm_step(&d.tensor(&shape, &x), &d.tensor(&shape, &e), &d.schedule_table(&s), t, &engine::ops::rng::row_seeds(d, &[77]), t as u32).to_vec();
        let (a, b) = (run(&g), run(&c));
        assert_close(&format!("ddpm_step t={t}"), &a, &b, 1e-6, 1e-4);
        // Against the formula in f64 for one element.
        let i = 12345;
        let (bt, abt) = (s.betas[t], s.alphas_cumprod[t]);
        let abp = if t == 0 { 1.0 } else { s.alphas_cumprod[t - 1] };
        let z = if t == 0 { 0.0 } else { normal_at(i as u32, t as u32, 77) as f64 };
        let want = (x[i] as f64 - bt / (1.0 - abt).sqrt() * e[i] as f64) / (1.0 - bt).sqrt() + (bt * (1.0 - abp) / (1.0 - abt)).sqrt() * z;
        assert!((b[i] as f64 - want).abs() < 1e-5, "t={t}: {} vs {want}", b[i]);
    }
}

#[test]
fn q_sample_uses_each_sequences_t() {
    let (g, c) = (gpu(), cpu());
    let s = Schedule::linear(1000, 1e-4, 0.02);
    let shape = [3, 7, 5];
    let x0 = random(105, 3, 1.0);
    let e = random(105, 4, 1.0);
    let ts = [0u32, 999, 321];
    let run = |d: &engine::Device| d.q_sample(&d.tensor(&shape, &x0), &d.tensor(&shape, &e), &d.ids(&ts), &d.schedule_table(&s)).to_vec();
    let (a, b) = (run(&g), run(&c));
    assert_close("q_sample", &a, &b, 1e-6, 1e-4);
    for (seq, &t) in ts.iter().enumerate() {
        let i = seq * 35 + 10;
        let ab = s.alphas_cumprod[t as usize];
        let want = ab.sqrt() * x0[i] as f64 + (1.0 - ab).sqrt() * e[i] as f64;
        assert!((b[i] as f64 - want).abs() < 1e-6, "sequence {seq}: {} vs {want}", b[i]);
    }
}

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

#[test]
fn timestep_embedding_follows_the_formula() {
    use engine::ops::ddpm::timestep_table;
    let (steps, dim) = (1000, 128);
    let table = timestep_table(steps, dim);
    let ts = [0u32, 1, 500, 999];
    for d in [gpu(), cpu()] {
        let got = d.timestep_embedding(&d.tensor(&[steps, dim], &table), &d.ids(&ts)).to_vec();
        for (r, &t) in ts.iter().enumerate() {
            for i in [0usize, 1, 17, 63] {
                let a = t as f64 * 10000f64.powf(-(i as f64) / 64.0);
                assert!((got[r * dim + i] as f64 - a.cos()).abs() < 1e-6, "{}: cos t={t} i={i}", d.describe());
                assert!((got[r * dim + 64 + i] as f64 - a.sin()).abs() < 1e-6, "{}: sin t={t} i={i}", d.describe());
            }
        }
    }
}
