//! Every non-matmul kernel on each backend against the f64 oracle, over random inputs and
//! awkward shapes, with the per-tensor tolerance of DESIGN.md and normalised MSE: one test per
//! backend, so that the CPU half runs on a machine without any adapter.

use duet_tests::*;
use engine::ops::adam::AdamStep;
use engine::ops::attention::AttentionInputs;
use engine::ops::attention_block::KeysFrom;
use engine::ops::matmul::{Matmul, Norm};
use engine::{Device, Tensor};

const ATOL: f64 = 1e-6;
const RTOL: f64 = 1e-4;

/// Runs `op` on `dev` over seeded random inputs of the given (shape, scale) and compares each
/// output tensor with the oracle's, computed from the same host values.
fn check(dev: &Device, name: &str, inputs: &[(&[usize], f32)], op: impl Fn(&Device, &[Tensor]) -> Vec<Tensor>, want: impl Fn(&[Vec<f32>]) -> Vec<Vec<f64>>) {
    let data: Vec<Vec<f32>> = inputs.iter().enumerate().map(|(i, (shape, scale))| random(shape.iter().product(), 1000 + i as u64, *scale)).collect();
    let tensors: Vec<Tensor> = inputs.iter().zip(&data).map(|((s, _), v)| dev.tensor(s, v)).collect();
    let got = op(dev, &tensors);
    let want = want(&data);
    assert_eq!(got.len(), want.len(), "{name}: outputs");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_oracle(&format!("{} {name} output {i} {:?}", dev.describe(), g.shape()), &g.to_vec(), w, ATOL, RTOL);
    }
}

const SIZES: &[usize] = &[1, 7, 33, 65, 127];

fn unary_ops(dev: &Device) {
    for &n in SIZES {
        let s: &[usize] = &[3, n];
        check(dev, "gelu", &[(s, 6.0)], |d, x| vec![d.gelu(&x[0])], |x| vec![oracle::map(&x[0], oracle::gelu)]);
        check(dev, "silu", &[(s, 8.0)], |d, x| vec![d.silu(&x[0])], |x| vec![oracle::map(&x[0], oracle::silu)]);
        check(dev, "sin", &[(s, 4.0)], |d, x| vec![d.sin(&x[0])], |x| vec![oracle::map(&x[0], |v| (v as f64).sin())]);
        check(dev, "cos", &[(s, 4.0)], |d, x| vec![d.cos(&x[0])], |x| vec![oracle::map(&x[0], |v| (v as f64).cos())]);
        check(dev, "affine", &[(&[n, 2], 3.0)], |d, x| vec![d.affine(&x[0], -1.5, 0.25)], |x| vec![oracle::map(&x[0], |v| -1.5 * v as f64 + 0.25)]);
        check(dev, "gelu_backward", &[(s, 6.0), (s, 1.0)], |d, x| vec![d.gelu_backward(&x[0], &x[1])], |x| vec![oracle::map_backward(&x[0], &x[1], oracle::gelu_grad)]);
        check(dev, "silu_backward", &[(s, 8.0), (s, 1.0)], |d, x| vec![d.silu_backward(&x[0], &x[1])], |x| vec![oracle::map_backward(&x[0], &x[1], oracle::silu_grad)]);
    }
}
test_device!(unary_ops, unary_ops_cpu, unary_ops_gpu);

/// SiLU and sigmoid far into the tails, where e^{-x} leaves f32's range (|x| > 88): the kernels
/// clamp its argument as the CPU does, instead of relying on infinity.
fn silu_and_sigmoid_tails(dev: &Device) {
    let xs: Vec<f32> = [0.0f32, 1.0, 20.0, 87.0, 88.0, 88.5, 89.0, 100.0, 150.0, 1e3, 1e4].iter().flat_map(|&x| [x, -x]).collect();
    let n = xs.len();
    let x = dev.tensor(&[1, n, 1], &xs);
    let ones = dev.full(&[1, n, 1], 1.0);
    let (zero, one) = (dev.zeros(&[1, 1, 1]), dev.full(&[1, 1, 1], 1.0));
    let (dy, _, _) = dev.scale_shift_silu_backward(&x, &one, &zero, &ones);
    let outputs = [
        ("silu", dev.silu(&x), oracle::map(&xs, oracle::silu)),
        ("silu_backward", dev.silu_backward(&x, &ones), oracle::map(&xs, oracle::silu_grad)),
        ("scale_shift_silu", dev.scale_shift_silu(&x, &one, &zero), oracle::map(&xs, oracle::silu)),
        ("scale_shift_silu_backward dy", dy, oracle::map(&xs, oracle::silu_grad)),
    ];
    for (name, got, want) in outputs {
        let got = got.to_vec();
        assert!(got.iter().all(|v| v.is_finite()), "{}: {name} of {xs:?} gave {got:?}", dev.describe());
        assert_oracle(&format!("{} {name} of |x| up to 1e4", dev.describe()), &got, &want, ATOL, RTOL);
    }
}
test_device!(silu_and_sigmoid_tails, silu_and_sigmoid_tails_cpu, silu_and_sigmoid_tails_gpu);

fn scale_shift_silu_forward_and_backward(dev: &Device) {
    for (s, l, d) in [(1, 1, 1), (3, 7, 33), (4, 65, 16), (2, 3, 127), (2, 0, 5)] {
        let dims = (s, l, d);
        check(dev, "scale_shift_silu", &[(&[s, l, d], 3.0), (&[s, 1, d], 1.5), (&[s, 1, d], 1.0), (&[s, l, d], 1.0)], |dev, x| {
            let (dy, ds, dh) = dev.scale_shift_silu_backward(&x[0], &x[1], &x[2], &x[3]);
            vec![dev.scale_shift_silu(&x[0], &x[1], &x[2]), dy, ds, dh]
        }, |x| {
            let (dy, ds, dh) = oracle::scale_shift_silu_backward(&x[0], dims, &x[1], &x[2], &x[3]);
            vec![oracle::scale_shift_silu(&x[0], dims, &x[1], &x[2]), dy, ds, dh]
        });
    }
}
test_device!(scale_shift_silu_forward_and_backward, scale_shift_silu_forward_and_backward_cpu, scale_shift_silu_forward_and_backward_gpu);

/// The sampling path's fused layer norm and stylization gives exactly the two ops' values.
fn layer_norm_scale_shift_silu_equals_its_two_ops(dev: &Device) {
    let (s, l, d) = (3, 5, 37);
    let x = dev.tensor(&[s, l, d], &random(s * l * d, 1, 3.0));
    let (g, b) = (dev.tensor(&[d], &random(d, 2, 1.0)), dev.tensor(&[d], &random(d, 3, 1.0)));
    let (a, c) = (dev.tensor(&[s, 1, d], &random(s * d, 4, 1.5)), dev.tensor(&[s, 1, d], &random(s * d, 5, 1.0)));
    for affine in [Some((&g, &b)), None] {
        let fused = dev.layer_norm_scale_shift_silu(&x, affine, 1e-5, &a, &c).to_vec();
        let two = dev.scale_shift_silu(&dev.layer_norm_with_stats(&x, affine, 1e-5).0, &a, &c).to_vec();
        assert!(fused == two, "{}: fused layer norm + stylization (affine {}) differs from the two ops", dev.describe(), affine.is_some());
    }
}
test_device!(layer_norm_scale_shift_silu_equals_its_two_ops, layer_norm_scale_shift_silu_equals_its_two_ops_cpu, layer_norm_scale_shift_silu_equals_its_two_ops_gpu);

fn scale_shift_silu_equals_its_separate_ops(dev: &Device) {
    let (y, a, b) = (dev.tensor(&[3, 5, 7], &random(105, 1, 3.0)), dev.tensor(&[3, 1, 7], &random(21, 2, 1.5)), dev.tensor(&[3, 1, 7], &random(21, 3, 1.0)));
    let fused = dev.scale_shift_silu(&y, &a, &b).to_vec();
    let separate = dev.silu(&dev.add(&dev.mul(&y, &a), &b)).to_vec();
    assert_close(&format!("{}: fused vs separate", dev.describe()), &fused, &separate, 1e-6, 1e-5);
}
test_device!(scale_shift_silu_equals_its_separate_ops, scale_shift_silu_equals_its_separate_ops_cpu, scale_shift_silu_equals_its_separate_ops_gpu);

fn gelu_matches_exact_erf_within_1e6(dev: &Device) {
    let xs: Vec<f32> = (0..4001).map(|i| -8.0 + i as f32 * 0.004).collect();
    let got = dev.gelu(&dev.tensor(&[xs.len()], &xs)).to_vec();
    for (x, y) in xs.iter().zip(got) {
        let want = oracle::gelu(*x);
        assert!((y as f64 - want).abs() < 1e-6, "{}: gelu({x}) = {y}, exact {want}", dev.describe());
    }
}
test_device!(gelu_matches_exact_erf_within_1e6, gelu_matches_exact_erf_within_1e6_cpu, gelu_matches_exact_erf_within_1e6_gpu);

fn broadcasting_binary_ops(dev: &Device) {
    // A per-sequence [2B, 1, D] scale over [2B, F+1, D], a row vector, a column, a scalar.
    let cases: &[(&[usize], &[usize])] = &[
        (&[6, 33, 7], &[6, 1, 7]),
        (&[6, 33, 7], &[7]),
        (&[65, 7], &[65, 1]),
        (&[2, 3, 5, 7], &[1]),
        (&[1, 127], &[33, 1]),
        (&[2, 1, 5], &[1, 4, 1]),
        (&[127], &[127]),
    ];
    for &(a, b) in cases {
        let op = |f: fn(f64, f64) -> f64, sa: &'static [usize], sb: &'static [usize]| move |x: &[Vec<f32>]| vec![oracle::binary(&x[0], sa, &x[1], sb, f).1];
        check(dev, "add", &[(a, 1.0), (b, 1.0)], |d, x| vec![d.add(&x[0], &x[1])], op(|p, q| p + q, a, b));
        check(dev, "sub", &[(b, 1.0), (a, 1.0)], |d, x| vec![d.sub(&x[0], &x[1])], op(|p, q| p - q, b, a));
        check(dev, "mul", &[(a, 2.0), (b, 2.0)], |d, x| vec![d.mul(&x[0], &x[1])], op(|p, q| p * q, a, b));
        // The broadcast itself and its gradient, the sum back down to the smaller shape.
        let out = oracle::broadcast_shape(a, b);
        if out.iter().product::<usize>() == a.iter().product::<usize>() {
            let shape_only = vec![0.0; out.iter().product()];
            check(dev, "expand", &[(b, 1.0)], |d, x| vec![d.expand(&x[0], &out)], |x| vec![oracle::binary(&shape_only, &out, &x[0], b, |_, q| q).1]);
            check(dev, "sum_to", &[(&out, 1.0)], |d, x| vec![d.sum_to(&x[0], b)], |x| vec![oracle::sum_to(&x[0], &out, b)]);
        }
    }
}
test_device!(broadcasting_binary_ops, broadcasting_binary_ops_cpu, broadcasting_binary_ops_gpu);

fn broadcast_is_exact(c: &Device) {
    let a = c.tensor(&[2, 3], &[1., 2., 3., 4., 5., 6.]);
    let b = c.tensor(&[2, 1], &[10., 20.]);
    assert_eq!(c.add(&a, &b).to_vec(), vec![11., 12., 13., 24., 25., 26.]);
    let r = c.tensor(&[3], &[1., 0., -1.]);
    assert_eq!(c.mul(&a, &r).to_vec(), vec![1., 0., -3., 4., 0., -6.]);
}
test_device!(broadcast_is_exact, broadcast_is_exact_cpu, broadcast_is_exact_gpu);

fn reductions(dev: &Device) {
    for &n in SIZES {
        for ax in 0..3 {
            let (s1, s2): (&[usize], &[usize]) = (&[3, n, 5], &[n, 4, 2]);
            check(dev, "sum", &[(s1, 1.0)], |d, x| vec![d.sum(&x[0], ax as isize)], |x| vec![oracle::reduce(&x[0], s1, ax, false)]);
            check(dev, "mean", &[(s2, 1.0)], |d, x| vec![d.mean(&x[0], ax as isize)], |x| vec![oracle::reduce(&x[0], s2, ax, true)]);
        }
        check(dev, "softmax", &[(&[5, n], 10.0)], |d, x| vec![d.softmax(&x[0])], |x| vec![oracle::softmax(&x[0], n)]);
    }
    // Long reductions (bias-gradient sized), over the leading and the last axis.
    check(dev, "sum long", &[(&[7680, 3], 1.0)], |d, x| vec![d.sum(&x[0], 0)], |x| vec![oracle::reduce(&x[0], &[7680, 3], 0, false)]);
    check(dev, "sum long rows", &[(&[3, 70_000], 1.0)], |d, x| vec![d.sum(&x[0], 1)], |x| vec![oracle::reduce(&x[0], &[3, 70_000], 1, false)]);
}
test_device!(reductions, reductions_cpu, reductions_gpu);

fn layer_norm(dev: &Device) {
    for &n in SIZES {
        let rows = 7;
        check(dev, "layer_norm affine", &[(&[rows, n], 3.0), (&[n], 1.0), (&[n], 1.0), (&[rows, n], 1.0)], |d, x| {
            let (y, s) = d.layer_norm_with_stats(&x[0], Some((&x[1], &x[2])), 1e-5);
            let (dx, p) = d.layer_norm_backward(&x[0], Some(&x[1]), &s, &x[3]);
            let (dg, db) = p.unwrap();
            vec![y, s, dx, dg, db]
        }, |x| {
            let (y, s) = oracle::layer_norm(&x[0], n, Some((&x[1], &x[2])), 1e-5);
            let (dx, dg, db) = oracle::layer_norm_backward(&x[0], n, Some(&x[1]), &x[3], 1e-5);
            vec![y, s, dx, dg, db]
        });
        let s: &[usize] = &[2, 3, n];
        check(dev, "layer_norm plain", &[(s, 1.0), (s, 1.0)], |d, x| {
            let (y, st) = d.layer_norm_with_stats(&x[0], None, 1e-12);
            let (dx, p) = d.layer_norm_backward(&x[0], None, &st, &x[1]);
            assert!(p.is_none());
            vec![y, dx]
        }, |x| vec![oracle::layer_norm(&x[0], n, None, 1e-12).0, oracle::layer_norm_backward(&x[0], n, None, &x[1], 1e-12).0]);
    }
    // Many rows: the parameter gradients are long sums.
    check(dev, "layer_norm long", &[(&[3000, 24], 2.0), (&[24], 1.0), (&[24], 1.0), (&[3000, 24], 1.0)], |d, x| {
        let (_, s) = d.layer_norm_with_stats(&x[0], Some((&x[1], &x[2])), 1e-5);
        let (dx, p) = d.layer_norm_backward(&x[0], Some(&x[1]), &s, &x[3]);
        let (dg, db) = p.unwrap();
        vec![dx, dg, db]
    }, |x| {
        let (dx, dg, db) = oracle::layer_norm_backward(&x[0], 24, Some(&x[1]), &x[3], 1e-5);
        vec![dx, dg, db]
    });
}
test_device!(layer_norm, layer_norm_cpu, layer_norm_gpu);

/// Cross-entropy forward (loss and probabilities), its backward and `softmax_rows` against the
/// oracle over random logits, for C from 1 to 64 (the rows' labels cover every class); the GPU's
/// also against the CPU's.
fn cross_entropy(dev: &Device) {
    for classes in [1usize, 2, 7, 26, 33, 64] {
        let rows = 70;
        let labels: Vec<u32> = (0..rows).map(|r| ((r * 7 + 3) % classes) as u32).collect();
        let run = |d: &Device, x: &[Tensor]| {
            let (loss, probs) = d.cross_entropy(&x[0], &d.ids(&labels));
            let dx = d.cross_entropy_backward(&probs, &d.ids(&labels), &x[1]);
            vec![loss, probs, dx, d.softmax_rows(&x[0])]
        };
        let name = format!("cross_entropy [{rows}, {classes}]");
        check(dev, &name, &[(&[rows, classes], 6.0), (&[rows], 1.0)], run, |x| {
            let (loss, probs) = oracle::cross_entropy(&x[0], classes, &labels);
            let dx = oracle::cross_entropy_backward(&x[0], classes, &labels, &x[1]);
            vec![loss, probs.clone(), dx, probs]
        });
        if dev.is_gpu() {
            let x = [random(rows * classes, 1000, 6.0), random(rows, 1001, 1.0)];
            let on = |d: &Device| run(d, &[d.tensor(&[rows, classes], &x[0]), d.tensor(&[rows], &x[1])]);
            for (i, (g, c)) in on(dev).iter().zip(on(&cpu())).enumerate() {
                assert_close(&format!("{name} output {i}: GPU vs CPU"), &g.to_vec(), &c.to_vec(), 1e-6, 1e-4);
            }
        }
    }
}
test_device!(cross_entropy, cross_entropy_cpu, cross_entropy_gpu);

/// Checks each value on its own: |got - want| <= 1e-6 + 1e-5 |want| (hand-made cases whose
/// values span many scales, where a per-tensor bound would hide a small wrong loss).
fn assert_each(name: &str, got: &[f32], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{name}: {} values vs {} expected", got.len(), want.len());
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!((g as f64 - w).abs() <= 1e-6 + 1e-5 * w.abs(), "{name}: value {i} is {g}, want {w}");
    }
}

/// Hand-computed values, logits of ±80 (whose naive e^x overflows f32) and a single class.
fn cross_entropy_known_values_and_large_logits(dev: &Device) {
    let name = |what: &str| format!("{} cross_entropy {what}", dev.describe());
    // Logits [0, ln 3]: probabilities [1/4, 3/4]; label 1: loss ln 4 - ln 3 = ln(4/3) and
    // gradient [1/4, -1/4]; label 0: loss ln 4 and gradient [-3/4, 3/4] (times g).
    let l3 = 3f32.ln();
    let x = dev.tensor(&[2, 2], &[0.0, l3, 0.0, l3]);
    let labels = dev.ids(&[1, 0]);
    let (loss, probs) = dev.cross_entropy(&x, &labels);
    assert_each(&name("ln(4/3), ln 4"), &loss.to_vec(), &[(4.0f64 / 3.0).ln(), 4f64.ln()]);
    assert_each(&name("probabilities [1/4, 3/4]"), &probs.to_vec(), &[0.25, 0.75, 0.25, 0.75]);
    let dx = dev.cross_entropy_backward(&probs, &labels, &dev.tensor(&[2], &[1.0, 2.0]));
    assert_each(&name("gradient"), &dx.to_vec(), &[0.25, -0.25, -1.5, 1.5]);

    // Large logits: the loss is exact to f32 rounding however far apart the logits are. (An
    // f32 e^x overflows from x ≈ 88.7 and underflows to zero below about -103: the last four
    // rows break a softmax taken without the row max.)
    let rows: &[([f32; 3], u32)] = &[
        ([80.0, -80.0, 0.0], 0),      // loss ≈ e^-80
        ([80.0, -80.0, 0.0], 1),      // 160
        ([-80.0, 80.0, 0.0], 2),      // 80
        ([80.0, 80.0, 80.0], 2),      // ln 3
        ([-80.0, -80.0, -80.0], 1),   // ln 3
        ([88.0, 87.0, -88.0], 1),     // 1 + ln(1 + e^-1)
        ([100.0, 90.0, 0.0], 1),      // 10 + ln(1 + e^-10)
        ([-120.0, -120.0, -121.0], 2), // 1 + ln(2 + e^-1)
        ([-1e4, 0.0, 1e4], 2),        // 0
        ([-1e4, 0.0, 1e4], 0),        // 2e4
    ];
    let xs: Vec<f32> = rows.iter().flat_map(|(r, _)| *r).collect();
    let ls: Vec<u32> = rows.iter().map(|(_, l)| *l).collect();
    let (loss, probs) = dev.cross_entropy(&dev.tensor(&[rows.len(), 3], &xs), &dev.ids(&ls));
    let (want_loss, want_probs) = oracle::cross_entropy(&xs, 3, &ls);
    let (loss, probs) = (loss.to_vec(), probs.to_vec());
    assert!(loss.iter().chain(&probs).all(|v| v.is_finite()), "{}: {loss:?} {probs:?}", name("large logits"));
    assert_each(&name("large-logit losses"), &loss, &want_loss);
    assert_each(&name("large-logit probabilities"), &probs, &want_probs);
    assert_each(&name("ln 3 by hand"), &loss[3..5], &[3f64.ln(), 3f64.ln()]);
    assert_each(&name("160 by hand"), &loss[1..2], &[160.0]);

    // One class: probability 1, loss 0, no gradient, whatever the logit.
    let x = dev.tensor(&[4, 1], &[-80.0, 0.0, 3.5, 80.0]);
    let labels = dev.ids(&[0; 4]);
    let (loss, probs) = dev.cross_entropy(&x, &labels);
    assert_eq!(loss.to_vec(), vec![0.0; 4], "{}", name("C=1 loss"));
    assert_eq!(probs.to_vec(), vec![1.0; 4], "{}", name("C=1 probabilities"));
    let dx = dev.cross_entropy_backward(&probs, &labels, &dev.tensor(&[4], &[1.0, -2.0, 3.0, 0.5]));
    assert_eq!(dx.to_vec(), vec![0.0; 4], "{}", name("C=1 gradient"));
    assert_eq!(dev.softmax_rows(&x).to_vec(), vec![1.0; 4], "{}", name("C=1 softmax_rows"));

    // No rows.
    let (loss, probs) = dev.cross_entropy(&dev.tensor(&[0, 5], &[]), &dev.ids(&[]));
    assert!(loss.to_vec().is_empty() && probs.shape() == [0, 5]);
}
test_device!(cross_entropy_known_values_and_large_logits, cross_entropy_known_values_and_large_logits_cpu, cross_entropy_known_values_and_large_logits_gpu);

/// A label past the classes: the CPU refuses it before computing; the GPU (whose ids cannot be
/// read inside an op) poisons that row's loss and gradient with NaN and leaves the others.
#[test]
#[should_panic(expected = "cross_entropy: label 3 at row 1 is not below the 3 classes")]
fn cross_entropy_rejects_a_label_past_the_classes_cpu() {
    let d = cpu();
    d.cross_entropy(&d.tensor(&[2, 3], &[0.0; 6]), &d.ids(&[0, 3]));
}

#[test]
#[should_panic(expected = "cross_entropy_backward: label 5 at row 0 is not below the 3 classes")]
fn cross_entropy_backward_rejects_a_label_past_the_classes_cpu() {
    let d = cpu();
    d.cross_entropy_backward(&d.tensor(&[1, 3], &[0.2, 0.3, 0.5]), &d.ids(&[5]), &d.tensor(&[1], &[1.0]));
}

#[test]
fn cross_entropy_poisons_a_label_past_the_classes_gpu() {
    let d = gpu();
    let (loss, probs) = d.cross_entropy(&d.tensor(&[2, 3], &[0.0; 6]), &d.ids(&[0, 3]));
    let loss = loss.to_vec();
    assert!((loss[0] - 3f32.ln()).abs() < 1e-6 && loss[1].is_nan(), "GPU loss {loss:?}");
    let dx = d.cross_entropy_backward(&probs, &d.ids(&[0, 3]), &d.tensor(&[2], &[1.0, 1.0])).to_vec();
    assert!(dx[..3].iter().all(|v| v.is_finite()) && dx[3..].iter().all(|v| v.is_nan()), "GPU gradient {dx:?}");
}

fn slice_concat_gather(dev: &Device) {
    for &n in SIZES {
        let s: &[usize] = &[3, n, 4];
        check(dev, "slice", &[(s, 1.0)], |d, x| vec![d.slice(&x[0], 1, n / 2, n - n / 2), d.slice(&x[0], -1, 1, 2), d.slice(&x[0], 0, 2, 1)], |x| {
            vec![oracle::slice(&x[0], s, 1, n / 2, n - n / 2), oracle::slice(&x[0], s, 2, 1, 2), oracle::slice(&x[0], s, 0, 2, 1)]
        });
        let (a, b, c): (&[usize], &[usize], &[usize]) = (&[2, n, 3], &[2, 5, 3], &[2, 1, 3]);
        check(dev, "concat", &[(a, 1.0), (b, 1.0), (c, 1.0)], |d, x| {
            vec![d.concat(&[&x[0], &x[1], &x[2]], 1), d.concat(&[&x[0], &x[0]], 0), d.concat(&[&x[1], &x[1]], -1)]
        }, |x| {
            vec![
                oracle::concat(&[(&x[0], a), (&x[1], b), (&x[2], c)], 1),
                oracle::concat(&[(&x[0], a), (&x[0], a)], 0),
                oracle::concat(&[(&x[1], b), (&x[1], b)], 2),
            ]
        });
        let part: &[usize] = &[3, n - n / 2, 4];
        check(dev, "unslice", &[(part, 1.0)], |d, x| vec![d.unslice(&x[0], s, 1, n / 2)], |x| vec![oracle::unslice(&x[0], s, 1, n / 2)]);
    }
    let ids = [0u32, 6, 3, 3, 1, 6];
    check(dev, "gather_rows", &[(&[7, 33], 1.0)], |d, x| vec![d.gather_rows(&x[0], &d.ids(&ids))], |x| vec![oracle::gather_rows(&x[0], 33, &ids)]);
    check(dev, "scatter_rows_add", &[(&[6, 33], 1.0)], |d, x| vec![d.scatter_rows_add(&x[0], &d.ids(&ids), 7)], |x| vec![oracle::scatter_rows_add(&x[0], 33, &ids, 7)]);
}
test_device!(slice_concat_gather, slice_concat_gather_cpu, slice_concat_gather_gpu);

fn concat_then_slice_is_identity(c: &Device) {
    let a = c.tensor(&[2, 2], &[1., 2., 3., 4.]);
    let b = c.tensor(&[2, 1], &[9., 8.]);
    let ab = c.concat(&[&a, &b], 1);
    assert_eq!(ab.to_vec(), vec![1., 2., 9., 3., 4., 8.]);
    assert_eq!(c.slice(&ab, 1, 2, 1).to_vec(), vec![9., 8.]);
}
test_device!(concat_then_slice_is_identity, concat_then_slice_is_identity_cpu, concat_then_slice_is_identity_gpu);

/// Attention and its backward with valid-key counts, Q and K of different lengths, a batch
/// entry with no valid key, and no queries at all (the key gradients must still be zero).
fn attention_masks(dev: &Device) {
    let cases: &[(usize, usize, usize, usize, &[u32])] = &[
        // (batch, lq, lk, heads, valid)
        (2, 7, 7, 4, &[7, 3]),
        (3, 33, 5, 2, &[5, 1, 0]),
        (1, 1, 65, 1, &[65]),
        (2, 65, 127, 4, &[100, 127]),
        (2, 0, 9, 2, &[9, 4]),
    ];
    for &(b, lq, lk, heads, valid) in cases {
        for dh in [8usize, 32, 64] {
            let w = heads * dh;
            let a = oracle::Attn { b, lq, lk, heads, dh };
            check(dev, &format!("attention b{b} lq{lq} lk{lk} h{heads} dh{dh}"), &[(&[b, lq, w], 2.0), (&[b, lk, w], 2.0), (&[b, lk, w], 1.0), (&[b, lq, w], 1.0)], |d, x| {
                let ids = d.ids(valid);
                let inputs = AttentionInputs::plain(&x[0], &x[1], &x[2]);
                let (o, lse) = d.attention_with_lse(&inputs, &ids, heads);
                let (dq, dk, dv) = d.attention_backward(&inputs, &o, &lse, &x[3], &ids, heads);
                vec![o, lse, dq, dk, dv]
            }, |x| {
                let (o, lse) = oracle::attention(&x[0], &x[1], &x[2], a, valid);
                let (dq, dk, dv) = oracle::attention_backward(&x[0], &x[1], &x[2], &x[3], a, valid);
                vec![o, lse, dq, dk, dv]
            });
        }
    }
}
test_device!(attention_masks, attention_masks_cpu, attention_masks_gpu);

/// Attention reading column blocks of wider tensors, with the halves of the batch swapped for
/// the keys, gives what the plain op gives on the blocks copied out and the key entries
/// reordered, forward and backward (whose dk and dv go back to the keys' own entries).
fn attention_on_column_blocks(d: &Device) {
    let (b, lq, lk, heads, dh) = (4usize, 9usize, 6usize, 2usize, 8usize);
    let w = heads * dh;
    let (q_cols, kv_cols) = (w + 5, 2 * w + 3);
    let q_wide = d.tensor(&[b, lq, q_cols], &random(b * lq * q_cols, 1, 2.0));
    let kv_wide = d.tensor(&[b, lk, kv_cols], &random(b * lk * kv_cols, 2, 2.0));
    let d_o = d.tensor(&[b, lq, w], &random(b * lq * w, 3, 1.0));
    let valid = d.ids(&[6, 2, 5, 0]);
    for swap in [false, true] {
        let x = AttentionInputs { q: &q_wide, q_off: 5, k: &kv_wide, k_off: 1, v: &kv_wide, v_off: 1 + w, width: w, swap_halves: swap };
        let (o, lse) = d.attention_with_lse(&x, &valid, heads);
        let (dq, dk, dv) = d.attention_backward(&x, &o, &lse, &d_o, &valid, heads);

        let swapped = |t: &Tensor| if swap { d.concat(&[&d.slice(t, 0, b / 2, b / 2), &d.slice(t, 0, 0, b / 2)], 0) } else { d.slice(t, 0, 0, b) };
        let q = d.slice(&q_wide, -1, 5, w);
        let (k, v) = (swapped(&d.slice(&kv_wide, -1, 1, w)), swapped(&d.slice(&kv_wide, -1, 1 + w, w)));
        let plain = AttentionInputs::plain(&q, &k, &v);
        let (o2, lse2) = d.attention_with_lse(&plain, &valid, heads);
        let (dq2, dk2, dv2) = d.attention_backward(&plain, &o2, &lse2, &d_o, &valid, heads);
        let name = format!("{} attention on column blocks, swap {swap}", d.describe());
        for (what, got, want) in [("out", o, o2), ("lse", lse, lse2), ("dq", dq, dq2), ("dk", dk, swapped(&dk2)), ("dv", dv, swapped(&dv2))] {
            assert_close(&format!("{name}: {what}"), &got.to_vec(), &want.to_vec(), 1e-6, 1e-5);
        }
    }
}
test_device!(attention_on_column_blocks, attention_on_column_blocks_cpu, attention_on_column_blocks_gpu);

/// An attention sub-layer in one op (`norm_matmul_attention`, on the CPU a few entries at a
/// time in a scratch) gives what its separate ops give, for each source of keys: its own
/// fused q/k/v, the other person's rows, given text keys. The shapes put a run of entries past
/// one chunk and across the persons' halves, one entry with no valid keys, head widths of
/// both vector widths, and (70 frames) keys past the kernel's 64, where the op runs the
/// separate ops itself.
fn attention_sublayer_equals_its_separate_ops(dev: &Device) {
    for (ci, &(b, l, d, heads, lt)) in [(6usize, 61usize, 128usize, 4usize, 20usize), (2, 9, 64, 4, 7), (4, 70, 32, 2, 5)].iter().enumerate() {
        let seed = 50 * ci as u64;
        let t = |shape: &[usize], i: u64, scale: f32| dev.tensor(shape, &random(shape.iter().product(), seed + i, scale));
        let x = t(&[b, l, d], 1, 2.0);
        let (g, beta, g2, beta2) = (t(&[d], 2, 1.0), t(&[d], 3, 1.0), t(&[d], 4, 1.0), t(&[d], 5, 1.0));
        let (w, bias, w3, b3, w2, b2) = (t(&[d, d], 6, 0.3), t(&[d], 7, 1.0), t(&[d, 3 * d], 8, 0.3), t(&[3 * d], 9, 1.0), t(&[d, 2 * d], 10, 0.3), t(&[2 * d], 11, 1.0));
        let (k, v) = (t(&[b, lt, d], 12, 1.0), t(&[b, lt, d], 13, 1.0));
        let norm = Norm { affine: Some((&g, &beta)), eps: 1e-5, style: None };
        let kv_norm = Norm { affine: Some((&g2, &beta2)), eps: 1e-5, style: None };
        let lens: Vec<u32> = (0..b).map(|i| if i == 1 { 0 } else { (l - 2 * i) as u32 }).collect();
        let text_lens: Vec<u32> = (0..b).map(|i| (lt - i % lt) as u32).collect();
        let (valid, text_valid) = (dev.ids(&lens), dev.ids(&text_lens));
        let opt = |bias| Matmul { ta: false, tb: false, bias: Some(bias), residual: None };
        let folded = dev.fold_queries(&w, &bias, &k, heads);
        if matches!(dev, Device::Cpu(_)) && cfg!(target_arch = "x86_64") {
            // Each of these shapes gains from the fold (heads·Lk well below D + Lk).
            assert!(folded.is_some(), "{}: the text queries were not folded for [{b}, {l}, {d}], {lt} keys in {heads} heads", dev.describe());
        }
        let cases: [(&str, &Tensor, &Tensor, KeysFrom, &engine::Ids, Tensor); 4] = [
            ("its own q/k/v", &w3, &b3, KeysFrom::Fused, &valid, {
                let qkv = dev.norm_matmul(&x, norm, &w3, opt(&b3));
                dev.attention_with_lse(&AttentionInputs::fused_qkv(&qkv), &valid, heads).0
            }),
            ("the other person's rows", &w, &bias, KeysFrom::OtherPerson { norm: kv_norm, w: &w2, b: Some(&b2) }, &valid, {
                let (q, kv) = (dev.norm_matmul(&x, norm, &w, opt(&bias)), dev.norm_matmul(&x, kv_norm, &w2, opt(&b2)));
                dev.attention_with_lse(&AttentionInputs::fused_kv(&q, &kv, true), &valid, heads).0
            }),
            ("given keys", &w, &bias, KeysFrom::Given { k: &k, v: &v, folded: None }, &text_valid, {
                let q = dev.norm_matmul(&x, norm, &w, opt(&bias));
                dev.attention(&q, &k, &v, &text_valid, heads)
            }),
            ("given keys with the queries folded into them", &w, &bias, KeysFrom::Given { k: &k, v: &v, folded: folded.as_ref() }, &text_valid, {
                let q = dev.norm_matmul(&x, norm, &w, opt(&bias));
                dev.attention(&q, &k, &v, &text_valid, heads)
            }),
        ];
        for (what, w, bias, keys, valid, want) in cases {
            let got = dev.norm_matmul_attention(&x, norm, w, Some(bias), keys, valid, heads);
            assert_eq!(got.shape(), [b, l, d]);
            assert_close(&format!("{}: attention sub-layer over {what}, [{b}, {l}, {d}] in {heads} heads", dev.describe()), &got.to_vec(), &want.to_vec(), 1e-6, 1e-5);
        }
    }
}
test_device!(attention_sublayer_equals_its_separate_ops, attention_sublayer_equals_its_separate_ops_cpu, attention_sublayer_equals_its_separate_ops_gpu);

fn attention_ignores_padded_keys_and_zeroes_empty_rows(d: &Device) {
    let (b, l, w) = (2, 6, 8);
    let q = d.tensor(&[b, l, w], &random(b * l * w, 1, 1.0));
    let k = random(b * l * w, 2, 1.0);
    let v = random(b * l * w, 3, 1.0);
    let valid = d.ids(&[4, 0]);
    let base = d.attention(&q, &d.tensor(&[b, l, w], &k), &d.tensor(&[b, l, w], &v), &valid, 2).to_vec();
    // Garbage (huge values) in the padded keys and values must not change anything.
    let (mut k2, mut v2) = (k.clone(), v.clone());
    for j in 4..l {
        for c in 0..w {
            k2[j * w + c] = 1e4;
            v2[j * w + c] = -1e4;
        }
    }
    k2[l * w..].fill(3e3);
    let masked = d.attention(&q, &d.tensor(&[b, l, w], &k2), &d.tensor(&[b, l, w], &v2), &valid, 2).to_vec();
    assert_close(&format!("{} padded keys", d.describe()), &masked, &base, 1e-6, 1e-5);
    assert!(base[l * w..].iter().all(|&x| x == 0.0), "{}: batch entry with no valid key must give zeros", d.describe());
    assert!(base.iter().all(|x| x.is_finite()));
}
test_device!(attention_ignores_padded_keys_and_zeroes_empty_rows, attention_ignores_padded_keys_and_zeroes_empty_rows_cpu, attention_ignores_padded_keys_and_zeroes_empty_rows_gpu);

/// The optimizer's kernels: sums of squares, the clip factor and an AdamW step with weight
/// decay, on a parameter long enough to be split into chunks on the CPU.
fn adamw_step(dev: &Device) {
    let n = 100_003;
    let (p, m, g) = (random(n, 1, 1.0), random(n, 2, 0.1), random(n, 3, 2.0));
    let v: Vec<f32> = random(n, 4, 0.1).iter().map(|x| x * x).collect();
    let small = random(77, 5, 3.0);
    let (pt, mt, vt) = (dev.tensor(&[n], &p), dev.tensor(&[n], &m), dev.tensor(&[n], &v));
    let acc = dev.zeros(&[4]);
    dev.sumsq_into(&dev.tensor(&[n], &g), &acc, 0);
    dev.sumsq_into(&dev.tensor(&[77], &small), &acc, 1);
    dev.clip_factor(&acc, 2, 50.0);
    let (factor, norm) = oracle::clip_factor(&[oracle::sumsq(&g), oracle::sumsq(&small)], 50.0);
    assert!(factor < 1.0, "the test should clip");
    assert_oracle(&format!("{} sums of squares, clip factor, norm", dev.describe()), &acc.to_vec(), &[oracle::sumsq(&g), oracle::sumsq(&small), factor, norm], ATOL, RTOL);
    let h = oracle::Adam { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, t: 3 };
    let step = AdamStep { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, bc1: 1.0 - 0.9f32.powi(3), bc2: 1.0 - 0.999f32.powi(3) };
    dev.adamw_update(&pt, &mt, &vt, &dev.tensor(&[n], &g), &acc, 2, &step);
    let (wp, wm, wv) = oracle::adamw(&p, &m, &v, &g, factor, h);
    for (name, got, want) in [("p", pt, wp), ("m", mt, wm), ("v", vt, wv)] {
        assert_oracle(&format!("{} AdamW {name}", dev.describe()), &got.to_vec(), &want, ATOL, RTOL);
    }
}
test_device!(adamw_step, adamw_step_cpu, adamw_step_gpu);

#[test]
fn pool_reuses_buffers_after_warm_up_gpu() {
    gpu();
    // A device of its own: tests running beside this one on the shared device create buffers.
    let g = Device::gpu().unwrap_or_else(|e| panic!("GPU test needs an adapter: {e}"));
    let gp = g.as_gpu().unwrap();
    let x = g.tensor(&[64, 48], &random(64 * 48, 5, 1.0));
    let step = || {
        let y = g.gelu(&g.affine(&x, 2.0, 1.0));
        let z = g.add(&y, &x);
        g.layer_norm(&z, None, 1e-5).to_vec()
    };
    step();
    let before = gp.stats().buffers_created;
    for _ in 0..5 {
        step();
    }
    assert_eq!(gp.stats().buffers_created, before, "a warm step must allocate no new buffers");
}

fn empty_tensors_read_back_empty(d: &Device) {
    assert!(d.zeros(&[0, 5]).to_vec().is_empty(), "{}", d.describe());
    assert!(d.ids(&[]).to_vec().is_empty(), "{}", d.describe());
    let a = d.tensor(&[3, 0], &[]);
    assert_eq!(d.add(&a, &a).shape(), &[3, 0]);
}
test_device!(empty_tensors_read_back_empty, empty_tensors_read_back_empty_cpu, empty_tensors_read_back_empty_gpu);
