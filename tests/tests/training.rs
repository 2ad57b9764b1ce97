//! Training with the tape and AdamW on each backend: a two-layer MLP and a one-block
//! transformer on toy targets drive the loss down by at least 10x; on the GPU they also follow
//! the CPU run step by step.

use duet_tests::*;
use engine::optim::{AdamConfig, AdamW, Ema};
use engine::{Device, Ids, Tape, Tensor, Var};

/// Parameters initialised from seeded uniform values scaled by 1/sqrt(fan_in).
fn init(dev: &Device, shapes: &[&[usize]], seed: u64) -> Vec<Tensor> {
    shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let fan_in = if s.len() == 2 { s[0] } else { 1 };
            let scale = if s.len() == 2 { 1.0 / (fan_in as f32).sqrt() } else { 0.0 };
            dev.tensor(s, &random(s.iter().product(), seed + i as u64, scale))
        })
        .collect()
}

/// Trains for `steps` and returns the loss of every step.
fn train(dev: &Device, params: &[Tensor], steps: usize, lr: f32, forward: &dyn Fn(&Tape, &[Var]) -> Var) -> Vec<f32> {
    let mut opt = AdamW::new(dev, params, AdamConfig { max_grad_norm: 1.0, ..AdamConfig::default() });
    let mut losses = Vec::new();
    for _ in 0..steps {
        let tape = Tape::new(dev);
        let vars: Vec<Var> = params.iter().map(|p| tape.param(p)).collect();
        let loss = forward(&tape, &vars);
        let grads = tape.backward(&loss);
        opt.update(dev, &vars.iter().map(|v| grads.get(v).cloned()).collect::<Vec<_>>(), lr);
        losses.push(loss.value().to_scalar());
    }
    losses
}

/// `losses` (of `run(dev, steps)`) must fall at least 10x; a GPU run's first steps must match
/// the CPU's.
fn check_training(dev: &Device, name: &str, run: impl Fn(&Device, usize) -> Vec<f32>) {
    let losses = run(dev, 300);
    let (first, last) = (losses[0], *losses.last().unwrap());
    eprintln!("{name}: loss {first:.5} -> {last:.6} on {}", dev.describe());
    assert!(last * 10.0 <= first, "{name}: loss went from {first} to {last}, less than 10x down");
    if dev.is_gpu() {
        for (s, (g, c)) in losses.iter().zip(run(&cpu(), 5)).enumerate() {
            assert!((g - c).abs() <= 1e-4 * c.abs().max(1e-3), "{name} step {s}: GPU loss {g} vs CPU {c}");
        }
    }
}

fn mlp_learns_a_toy_function(dev: &Device) {
    let (n, din, hidden, dout) = (64, 8, 32, 4);
    let x = random(n * din, 1, 1.0);
    // Target: a fixed smooth nonlinear map of x.
    let y: Vec<f32> = (0..n * dout)
        .map(|idx| {
            let (i, j) = (idx / dout, idx % dout);
            (0..din).map(|k| x[i * din + k] * (((j + 1) * (k + 2)) as f32 * 0.37).sin()).sum::<f32>().tanh()
        })
        .collect();
    let run = |dev: &Device, steps: usize| {
        let params = init(dev, &[&[din, hidden], &[hidden], &[hidden, dout], &[dout]], 10);
        let (xt, yt) = (dev.tensor(&[n, din], &x), dev.tensor(&[n, dout], &y));
        train(dev, &params, steps, 1e-2, &|t, p| {
            let h = t.gelu(&t.linear(&t.constant(&xt), &p[0], Some(&p[1])));
            let out = t.linear(&h, &p[2], Some(&p[3]));
            let d = t.sub(&out, &t.constant(&yt));
            t.affine(&t.sum_all(&t.mul(&d, &d)), 1.0 / (n * dout) as f32, 0.0)
        })
    };
    check_training(dev, "mlp", run);
}
test_device!(mlp_learns_a_toy_function, mlp_learns_a_toy_function_cpu, mlp_learns_a_toy_function_gpu);

fn one_block_transformer_learns_a_sequence_task(dev: &Device) {
    // Each output position must give the mean over the sequence's valid positions of a linear
    // map of the input, plus its own input: attention has to do the mixing.
    let (b, l, d, heads, ff) = (4, 12, 16, 2, 32);
    let valid = [12u32, 9, 5, 12];
    let x = random(b * l * d, 3, 1.0);
    let mut y = vec![0f32; b * l * d];
    for bi in 0..b {
        let n = valid[bi] as usize;
        for c in 0..d {
            let m: f32 = (0..n).map(|j| x[(bi * l + j) * d + (c * 5 + 3) % d]).sum::<f32>() / n as f32;
            for i in 0..l {
                y[(bi * l + i) * d + c] = m + 0.5 * x[(bi * l + i) * d + c];
            }
        }
    }
    // Loss only on valid positions.
    let w: Vec<f32> = (0..b * l).map(|r| if (r % l) < valid[r / l] as usize { 1.0 / (valid.iter().sum::<u32>() as f32 * d as f32) } else { 0.0 }).collect();
    let run = |dev: &Device, steps: usize| {
        let shapes: &[&[usize]] = &[&[d], &[d], &[d, 3 * d], &[3 * d], &[d, d], &[d], &[d], &[d], &[d, ff], &[ff], &[ff, d], &[d]];
        let params = init(dev, shapes, 20);
        // Layer-norm gains start at 1.
        for i in [0, 6] {
            dev.write(&params[i], &vec![1.0; d]);
        }
        let (xt, yt, wt) = (dev.tensor(&[b, l, d], &x), dev.tensor(&[b, l, d], &y), dev.tensor(&[b, l], &w));
        let ids: Ids = dev.ids(&valid);
        train(dev, &params, steps, 3e-3, &move |t, p| {
            let h0 = t.constant(&xt);
            let n1 = t.layer_norm(&h0, Some((&p[0], &p[1])), 1e-5);
            let qkv = t.linear(&n1, &p[2], Some(&p[3]));
            let (q, k, v) = (t.slice(&qkv, -1, 0, d), t.slice(&qkv, -1, d, d), t.slice(&qkv, -1, 2 * d, d));
            let a = t.attention(&q, &k, &v, &ids, heads);
            let h1 = t.add(&h0, &t.linear(&a, &p[4], Some(&p[5])));
            let n2 = t.layer_norm(&h1, Some((&p[6], &p[7])), 1e-5);
            let f = t.linear(&t.gelu(&t.linear(&n2, &p[8], Some(&p[9]))), &p[10], Some(&p[11]));
            let out = t.add(&h1, &f);
            t.weighted_mse(&out, &t.constant(&yt), &t.constant(&wt))
        })
    };
    check_training(dev, "transformer block", run);
}
test_device!(one_block_transformer_learns_a_sequence_task, one_block_transformer_learns_a_sequence_task_cpu, one_block_transformer_learns_a_sequence_task_gpu);

fn gradient_clipping_bounds_the_update_norm(dev: &Device) {
    // With max_grad_norm 0.5 and a huge gradient, Adam's first step still moves each weight by lr
    // (Adam normalises), but the reported pre-clip norm is the true one.
    let p = dev.tensor(&[4], &[0.0; 4]);
    let mut opt = AdamW::new(dev, std::slice::from_ref(&p), AdamConfig::default());
    let g = dev.tensor(&[4], &[300.0, -400.0, 0.0, 0.0]);
    opt.update(dev, &[Some(g)], 0.1);
    assert!((opt.last_grad_norm() - 500.0).abs() < 1e-2, "{}: norm {}", dev.describe(), opt.last_grad_norm());
    let v = p.to_vec();
    assert!((v[0] + 0.1).abs() < 1e-5 && (v[1] - 0.1).abs() < 1e-5 && v[2] == 0.0, "{}: {v:?}", dev.describe());
    // Second moment holds the clipped gradient: (300 * 0.5/500)^2 * (1 - beta2).
    let m2 = opt.v[0].to_vec()[0];
    assert!((m2 - 0.09 * 0.001).abs() < 1e-7, "{}: v = {m2}", dev.describe());
}
test_device!(gradient_clipping_bounds_the_update_norm, gradient_clipping_bounds_the_update_norm_cpu, gradient_clipping_bounds_the_update_norm_gpu);

fn lr_scale_slows_one_parameter(dev: &Device) {
    // Adam's first step moves a weight by lr whatever the gradient's size: the scaled one by
    // lr times its scale, the other by lr.
    let (a, b) = (dev.tensor(&[2], &[0.0; 2]), dev.tensor(&[2], &[0.0; 2]));
    let mut opt = AdamW::new(dev, &[a.clone(), b.clone()], AdamConfig::default());
    opt.set_lr_scale(1, 0.25);
    let g = || Some(dev.tensor(&[2], &[0.3, -0.2]));
    opt.update(dev, &[g(), g()], 0.1);
    let (va, vb) = (a.to_vec(), b.to_vec());
    assert!((va[0] + 0.1).abs() < 1e-5 && (va[1] - 0.1).abs() < 1e-5, "{}: {va:?}", dev.describe());
    assert!((vb[0] + 0.025).abs() < 1e-5 && (vb[1] - 0.025).abs() < 1e-5, "{}: {vb:?}", dev.describe());
}
test_device!(lr_scale_slows_one_parameter, lr_scale_slows_one_parameter_cpu, lr_scale_slows_one_parameter_gpu);

#[test]
fn lr_schedule_warms_up_and_decays() {
    use engine::optim::LrSchedule;
    let s = LrSchedule { base: 1.0, warmup: 10, cosine_total: Some(110), min_lr: 0.0 };
    assert!((s.at(0) - 0.1).abs() < 1e-6 && (s.at(9) - 1.0).abs() < 1e-6);
    assert!((s.at(60) - 0.5).abs() < 1e-5 && s.at(110) < 1e-6);
    assert_eq!(LrSchedule::constant(2e-4).at(12345), 2e-4);
}

fn weight_average_follows_its_formula(dev: &Device) {
    // Each update moves the average by avg = d·avg + (1 - d)·p towards parameters that change
    // every step, element by element (f64 oracle), d = min(decay, (1 + step) / (10 + step)).
    let n = 70_001;
    let start = random(n, 31, 1.0);
    let p = dev.tensor(&[n], &start);
    let ema = Ema::new(dev, std::slice::from_ref(&p), 0.9);
    assert_eq!((ema.decay_at(0), ema.decay_at(2), ema.decay_at(80), ema.decay_at(1000)), (0.1, 0.25, 0.9, 0.9));
    let mut want: Vec<f64> = start.iter().map(|&v| v as f64).collect();
    for (k, step) in [0u64, 1, 500].into_iter().enumerate() {
        let values = random(n, 40 + k as u64, 2.0);
        dev.write(&p, &values);
        ema.update(dev, std::slice::from_ref(&p), step);
        let d = ema.decay_at(step) as f64;
        for (w, &v) in want.iter_mut().zip(&values) {
            *w = d * *w + (1.0 - d) * v as f64;
        }
    }
    let got = ema.avg[0].to_vec();
    let worst = got.iter().zip(&want).map(|(&g, &w)| (g as f64 - w).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "average off by up to {worst} on {}", dev.describe());
    // The parameters themselves are left as they were.
    assert_eq!(p.to_vec(), random(n, 42, 2.0));
}
test_device!(weight_average_follows_its_formula, weight_average_follows_its_formula_cpu, weight_average_follows_its_formula_gpu);
