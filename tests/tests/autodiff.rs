//! Tape gradients of every op on each backend: against central finite differences of that
//! backend's forward pass, the GPU's also against the CPU backward, and the matmul's (whose
//! backward is made of matmuls on the tape) against the oracle.
//!
//! The loss is L = Σ y·R for the op's output y and a fixed random R. Finite differences use
//! step 1e-2 on inputs of scale ~1 with f32 forward passes, so they carry ~1e-4 truncation and
//! rounding error: they are checked to max|fd - tape| <= 2e-3 + 1e-2 · max|tape| over up to 24
//! sampled entries per input. GPU vs CPU gradients use the per-tensor tolerance of DESIGN.md
//! with rtol 1e-3 (gradients are long reductions).

use duet_tests::*;
use engine::{Device, Ids, Tape, Tensor, Var};

type Op = dyn Fn(&Tape, &[Var]) -> Var;

fn loss_of(dev: &Device, inputs: &[Tensor], r: &[f32], op: &Op) -> f64 {
    let tape = Tape::no_grad(dev);
    let vars: Vec<Var> = inputs.iter().map(|t| tape.constant(t)).collect();
    let y = op(&tape, &vars).value().to_vec();
    y.iter().zip(r).map(|(&a, &b)| a as f64 * b as f64).sum()
}

/// Tape gradients of L = Σ y·R for each input.
fn tape_grads(dev: &Device, data: &[(Vec<usize>, Vec<f32>)], r_seed: u64, op: &Op) -> (Vec<Vec<f32>>, Vec<f32>) {
    let tape = Tape::new(dev);
    let vars: Vec<Var> = data.iter().map(|(s, v)| tape.param(&dev.tensor(s, v))).collect();
    let y = op(&tape, &vars);
    let r = random(y.value().numel(), r_seed, 1.0);
    let rv = tape.constant(&dev.tensor(y.shape(), &r));
    let loss = tape.sum_all(&tape.mul(&y, &rv));
    let grads = tape.backward(&loss);
    let g = vars
        .iter()
        .zip(data)
        .map(|(v, (s, _))| grads.get(v).map(|g| g.to_vec()).unwrap_or_else(|| vec![0.0; s.iter().product()]))
        .collect();
    (g, r)
}

fn grad_check(dev: &Device, name: &str, inputs: &[(&[usize], f32)], op: &Op) {
    let data: Vec<(Vec<usize>, Vec<f32>)> = inputs
        .iter()
        .enumerate()
        .map(|(i, (s, scale))| (s.to_vec(), random(s.iter().product(), 500 + i as u64, *scale)))
        .collect();
    let (grads, r) = tape_grads(dev, &data, 99, op);
    // Finite differences of this backend's forward pass.
    let eps = 1e-2f32;
    for (k, (shape, values)) in data.iter().enumerate() {
        let n = values.len();
        let picks: Vec<usize> = if n <= 24 { (0..n).collect() } else { (0..24).map(|j| (j * 7919 + 13) % n).collect() };
        let (mut fd, mut an) = (Vec::new(), Vec::new());
        for &i in &picks {
            let eval = |delta: f32| {
                let ts: Vec<Tensor> = data
                    .iter()
                    .enumerate()
                    .map(|(j, (s, v))| {
                        let mut v = v.clone();
                        if j == k {
                            v[i] += delta;
                        }
                        dev.tensor(s, &v)
                    })
                    .collect();
                loss_of(dev, &ts, &r, op)
            };
            fd.push(((eval(eps) - eval(-eps)) / (2.0 * eps as f64)) as f32);
            an.push(grads[k][i]);
        }
        assert_close(&format!("{} {name}: d/d input {k} {shape:?}, tape vs finite differences", dev.describe()), &an, &fd, 2e-3, 1e-2);
    }
    // The GPU backward against the CPU backward, more tightly than finite differences can.
    if dev.is_gpu() {
        let (cpu_grads, _) = tape_grads(&cpu(), &data, 99, op);
        for (k, (g, w)) in grads.iter().zip(&cpu_grads).enumerate() {
            assert_close(&format!("{name}: d/d input {k}, GPU vs CPU"), g, w, 1e-6, 1e-3);
        }
    }
}

fn matmul_gradients(dev: &Device) {
    grad_check(dev, "linear+bias", &[(&[7, 5], 1.0), (&[5, 33], 1.0), (&[33], 1.0)], &|t, x| t.linear(&x[0], &x[1], Some(&x[2])));
    grad_check(dev, "linear 3d", &[(&[2, 3, 5], 1.0), (&[5, 4], 1.0)], &|t, x| t.linear(&x[0], &x[1], None));
    grad_check(dev, "residual + linear+bias", &[(&[2, 3, 4], 1.0), (&[2, 3, 5], 1.0), (&[5, 4], 1.0), (&[4], 1.0)], &|t, x| t.linear_add(&x[0], &x[1], &x[2], Some(&x[3])));
    grad_check(dev, "residual + linear", &[(&[7, 33], 1.0), (&[7, 5], 1.0), (&[5, 33], 1.0)], &|t, x| t.linear_add(&x[0], &x[1], &x[2], None));
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let a: &[usize] = if ta { &[5, 7] } else { &[7, 5] };
        let b: &[usize] = if tb { &[6, 5] } else { &[5, 6] };
        grad_check(dev, &format!("matmul ta={ta} tb={tb}"), &[(a, 1.0), (b, 1.0)], &move |t, x| t.matmul(&x[0], &x[1], ta, tb, None));
        let a3: &[usize] = if ta { &[3, 5, 7] } else { &[3, 7, 5] };
        let b3: &[usize] = if tb { &[3, 6, 5] } else { &[3, 5, 6] };
        grad_check(dev, &format!("batched matmul ta={ta} tb={tb}"), &[(a3, 1.0), (b3, 1.0)], &move |t, x| t.matmul(&x[0], &x[1], ta, tb, None));
        if !ta {
            grad_check(dev, &format!("matmul with shared B tb={tb}"), &[(a3, 1.0), (b, 1.0), (&[6], 1.0)], &move |t, x| t.matmul(&x[0], &x[1], false, tb, Some(&x[2])));
        }
    }
}
test_device!(matmul_gradients, matmul_gradients_cpu, matmul_gradients_gpu);

/// The tape's matmul backward (itself matmuls, with transposes) against the oracle's dA, dB and
/// dbias, at sizes that also take the CPU's split-K path (the weight gradient [40, 300]·[300, 24]).
fn matmul_gradients_match_the_oracle(dev: &Device) {
    // (batch, 1 for rank-2 A; M, K, N; B shared across the batch)
    for (batch, m, k, n, shared) in [(1, 7, 5, 6, false), (3, 7, 5, 6, false), (3, 7, 5, 6, true), (1, 300, 40, 24, false), (4, 70, 33, 20, true)] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            if ta && shared {
                continue; // not supported by the tape (it asserts)
            }
            let mut sa = if ta { vec![k, m] } else { vec![m, k] };
            let mut sb = if tb { vec![n, k] } else { vec![k, n] };
            if batch > 1 {
                sa.insert(0, batch);
                if !shared {
                    sb.insert(0, batch);
                }
            }
            let data = [(sa.clone(), random(sa.iter().product(), 1, 1.0)), (sb.clone(), random(sb.iter().product(), 2, 1.0)), (vec![n], random(n, 3, 1.0))];
            let (grads, r) = tape_grads(dev, &data, 4, &move |t, x| t.matmul(&x[0], &x[1], ta, tb, Some(&x[2])));
            let (da, db, dbias) = oracle::matmul_backward(&data[0].1, &sa, &data[1].1, &sb, ta, tb, &r);
            let name = format!("{} d(A{sa:?}{} · B{sb:?}{} + bias)", dev.describe(), if ta { "ᵀ" } else { "" }, if tb { "ᵀ" } else { "" });
            for (what, got, want) in [("dA", &grads[0], da), ("dB", &grads[1], db), ("dbias", &grads[2], dbias)] {
                assert_oracle(&format!("{name} {what}"), got, &want, 1e-6, 1e-4);
            }
        }
    }
}
test_device!(matmul_gradients_match_the_oracle, matmul_gradients_match_the_oracle_cpu, matmul_gradients_match_the_oracle_gpu);

fn elementwise_gradients(dev: &Device) {
    grad_check(dev, "add broadcast", &[(&[4, 3, 5], 1.0), (&[4, 1, 5], 1.0)], &|t, x| t.add(&x[0], &x[1]));
    grad_check(dev, "sub broadcast", &[(&[5], 1.0), (&[3, 5], 1.0)], &|t, x| t.sub(&x[0], &x[1]));
    grad_check(dev, "mul broadcast", &[(&[4, 3, 5], 1.0), (&[4, 3, 1], 1.0)], &|t, x| t.mul(&x[0], &x[1]));
    grad_check(dev, "mul same", &[(&[33], 1.0), (&[33], 1.0)], &|t, x| t.mul(&x[0], &x[1]));
    grad_check(dev, "min", &[(&[4, 33], 1.0), (&[4, 33], 1.0)], &|t, x| t.min(&x[0], &x[1]));
    grad_check(dev, "affine", &[(&[7, 3], 1.0)], &|t, x| t.affine(&x[0], -2.5, 1.0));
    grad_check(dev, "gelu", &[(&[65], 3.0)], &|t, x| t.gelu(&x[0]));
    grad_check(dev, "silu", &[(&[65], 4.0)], &|t, x| t.silu(&x[0]));
    grad_check(dev, "sin", &[(&[65], 4.0)], &|t, x| t.sin(&x[0]));
    grad_check(dev, "cos", &[(&[65], 4.0)], &|t, x| t.cos(&x[0]));
    grad_check(dev, "scale_shift_silu", &[(&[3, 5, 7], 2.0), (&[3, 1, 7], 1.0), (&[3, 1, 7], 1.0)], &|t, x| t.scale_shift_silu(&x[0], &x[1], &x[2]));
}
test_device!(elementwise_gradients, elementwise_gradients_cpu, elementwise_gradients_gpu);

fn normalisation_and_reduction_gradients(dev: &Device) {
    grad_check(dev, "layer_norm affine", &[(&[6, 33], 2.0), (&[33], 1.0), (&[33], 1.0)], &|t, x| t.layer_norm(&x[0], Some((&x[1], &x[2])), 1e-5));
    grad_check(dev, "layer_norm plain", &[(&[2, 3, 7], 2.0)], &|t, x| t.layer_norm(&x[0], None, 1e-5));
    grad_check(dev, "sum axis 1", &[(&[3, 7, 2], 1.0)], &|t, x| t.sum(&x[0], 1));
    grad_check(dev, "mean axis 0", &[(&[5, 4], 1.0)], &|t, x| t.mean(&x[0], 0));
    grad_check(dev, "sum_all", &[(&[5, 4], 1.0)], &|t, x| t.sum_all(&x[0]));
    grad_check(dev, "weighted_mse", &[(&[2, 5, 3], 1.0), (&[2, 5, 3], 1.0), (&[2, 5], 1.0)], &|t, x| t.weighted_mse(&x[0], &x[1], &x[2]));
}
test_device!(normalisation_and_reduction_gradients, normalisation_and_reduction_gradients_cpu, normalisation_and_reduction_gradients_gpu);

fn attention_gradients(dev: &Device) {
    for (b, lq, lk, heads, dh, valid) in [(2usize, 5usize, 5usize, 2usize, 4usize, vec![5u32, 3]), (3, 4, 7, 1, 8, vec![7, 1, 0]), (1, 6, 3, 4, 2, vec![3])] {
        let w = heads * dh;
        let name = format!("attention b{b} lq{lq} lk{lk} h{heads} valid {valid:?}");
        grad_check(dev, &name, &[(&[b, lq, w], 1.0), (&[b, lk, w], 1.0), (&[b, lk, w], 1.0)], &move |t, x| {
            let ids: Ids = t.device().ids(&valid);
            t.attention(&x[0], &x[1], &x[2], &ids, heads)
        });
    }
}
test_device!(attention_gradients, attention_gradients_cpu, attention_gradients_gpu);

/// The fused forms read q, k and v as column blocks of one tensor (the cross form from the other
/// half of the batch): their gradients land in those blocks (and halves).
fn fused_attention_gradients(dev: &Device) {
    let (b, l, lk, heads, dh) = (4usize, 5usize, 3usize, 2usize, 4usize);
    let w = heads * dh;
    grad_check(dev, "attention_fused_qkv", &[(&[b, l, 3 * w], 1.0)], &move |t, x| t.attention_fused_qkv(&x[0], &t.device().ids(&[5, 2, 4, 1]), heads));
    for swap in [false, true] {
        grad_check(dev, &format!("attention_fused_kv swap {swap}"), &[(&[b, l, w], 1.0), (&[b, lk, 2 * w], 1.0)], &move |t, x| {
            t.attention_fused_kv(&x[0], &x[1], swap, &t.device().ids(&[3, 1, 2, 3]), heads)
        });
    }
}
test_device!(fused_attention_gradients, fused_attention_gradients_cpu, fused_attention_gradients_gpu);

fn cross_entropy_gradients(dev: &Device) {
    grad_check(dev, "cross_entropy", &[(&[6, 5], 3.0)], &|t, x| t.cross_entropy(&x[0], &t.device().ids(&[0, 4, 2, 2, 1, 3])));
    grad_check(dev, "cross_entropy 26 classes", &[(&[3, 26], 4.0)], &|t, x| t.cross_entropy(&x[0], &t.device().ids(&[25, 0, 13])));
    grad_check(dev, "cross_entropy one class", &[(&[4, 1], 3.0)], &|t, x| t.cross_entropy(&x[0], &t.device().ids(&[0; 4])));
    // Through a linear layer into a masked mean, as a classifier's loss is formed.
    grad_check(dev, "linear + cross_entropy masked mean", &[(&[5, 4], 1.0), (&[4, 7], 1.0)], &|t, x| {
        let logits = t.linear(&x[0], &x[1], None);
        let losses = t.cross_entropy(&logits, &t.device().ids(&[6, 0, 3, 3, 1]));
        let w = t.constant(&t.device().tensor(&[5], &[0.25, 0.25, 0.0, 0.25, 0.25]));
        t.sum_all(&t.mul(&losses, &w))
    });
}
test_device!(cross_entropy_gradients, cross_entropy_gradients_cpu, cross_entropy_gradients_gpu);

fn data_movement_gradients(dev: &Device) {
    grad_check(dev, "slice", &[(&[3, 7, 2], 1.0)], &|t, x| t.slice(&x[0], 1, 2, 4));
    grad_check(dev, "concat", &[(&[3, 2, 2], 1.0), (&[3, 5, 2], 1.0)], &|t, x| t.concat(&[&x[0], &x[1]], 1));
    grad_check(dev, "reshape", &[(&[3, 4], 1.0)], &|t, x| t.reshape(&x[0], &[2, 6]));
    grad_check(dev, "gather_rows", &[(&[6, 5], 1.0)], &|t, x| t.gather_rows(&x[0], &t.device().ids(&[0, 5, 2, 2, 4, 0, 0])));
}
test_device!(data_movement_gradients, data_movement_gradients_cpu, data_movement_gradients_gpu);

/// min's value is the smaller input and its gradient goes to that input alone (to the first on
/// a tie), as the PIT loss min(L1, L2) needs.
fn min_routes_the_gradient_to_the_smaller_input(dev: &Device) {
    let tape = Tape::new(dev);
    let a = tape.param(&dev.tensor(&[5], &[1.0, 5.0, -2.0, 3.0, 0.5]));
    let b = tape.param(&dev.tensor(&[5], &[2.0, 4.0, -3.0, 3.0, 0.5]));
    let y = tape.min(&a, &b);
    assert_eq!(y.value().to_vec(), vec![1.0, 4.0, -3.0, 3.0, 0.5]);
    let w = tape.constant(&dev.tensor(&[5], &[1.0, 2.0, 3.0, 4.0, 5.0]));
    let grads = tape.backward(&tape.sum_all(&tape.mul(&y, &w)));
    assert_eq!(grads.get(&a).unwrap().to_vec(), vec![1.0, 0.0, 0.0, 4.0, 5.0]);
    assert_eq!(grads.get(&b).unwrap().to_vec(), vec![0.0, 2.0, 3.0, 0.0, 0.0]);
}
test_device!(min_routes_the_gradient_to_the_smaller_input, min_routes_the_gradient_to_the_smaller_input_cpu, min_routes_the_gradient_to_the_smaller_input_gpu);

fn a_variable_used_twice_accumulates_both_paths(c: &Device) {
    // y = x * x + 3 x: dy/dx = 2x + 3.
    let tape = Tape::new(c);
    let x = tape.param(&c.tensor(&[3], &[1.0, -2.0, 0.5]));
    let y = tape.add(&tape.mul(&x, &x), &tape.affine(&x, 3.0, 0.0));
    let g = tape.backward(&tape.sum_all(&y));
    assert_eq!(g.get(&x).unwrap().to_vec(), vec![5.0, -1.0, 4.0]);
}
test_device!(a_variable_used_twice_accumulates_both_paths, a_variable_used_twice_accumulates_both_paths_cpu, a_variable_used_twice_accumulates_both_paths_gpu);

fn no_grad_tape_records_nothing(c: &Device) {
    let tape = Tape::no_grad(c);
    let x = tape.param(&c.tensor(&[2], &[1.0, 2.0]));
    let y = tape.gelu(&tape.affine(&x, 2.0, 0.0));
    assert_eq!(tape.len(), 0);
    assert_eq!(y.value().to_vec(), c.gelu(&c.tensor(&[2], &[2.0, 4.0])).to_vec());
}
test_device!(no_grad_tape_records_nothing, no_grad_tape_records_nothing_cpu, no_grad_tape_records_nothing_gpu);
