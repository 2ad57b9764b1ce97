//! Every non-matmul kernel against its CPU reference on the GPU adapter (lavapipe on CI), over
//! random inputs and awkward shapes, with the per-tensor tolerance of DESIGN.md.

use duet_tests::*;
use engine::{Device, Tensor};

const ATOL: f32 = 1e-6;
const RTOL: f32 = 1e-4;

/// Runs `op` on both backends with the same inputs and compares every output tensor.
fn check(name: &str, inputs: &[(&[usize], f32)], op: impl Fn(&Device, &[Tensor]) -> Vec<Tensor>) {
    let (g, c) = (gpu(), cpu());
    let data: Vec<(Vec<usize>, Vec<f32>)> = inputs
        .iter()
        .enumerate()
        .map(|(i, (shape, scale))| (shape.to_vec(), random(shape.iter().product(), 1000 + i as u64, *scale)))
        .collect();
    let make = |d: &Device| data.iter().map(|(s, v)| d.tensor(s, v)).collect::<Vec<_>>();
    let got = op(&g, &make(&g));
    let want = op(&c, &make(&c));
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        assert_eq!(a.shape(), b.shape(), "{name} output {i}: shapes differ");
        assert_close(&format!("{name} output {i} {:?}", a.shape()), &a.to_vec(), &b.to_vec(), ATOL, RTOL);
    }
}

const SIZES: &[usize] = &[1, 7, 33, 65, 127];

#[test]
fn unary_ops() {
    for &n in SIZES {
        check("gelu", &[(&[3, n], 6.0)], |d, x| vec![d.gelu(&x[0])]);
        check("silu", &[(&[3, n], 8.0)], |d, x| vec![d.silu(&x[0])]);
        check("affine", &[(&[n, 2], 3.0)], |d, x| vec![d.affine(&x[0], -1.5, 0.25)]);
    }
}

#[test]
fn scale_shift_silu_forward_and_backward() {
    for (s, l, d) in [(1, 1, 1), (3, 7, 33), (4, 65, 16), (2, 3, 127)] {
        check("scale_shift_silu", &[(&[s, l, d], 3.0), (&[s, 1, d], 1.5), (&[s, 1, d], 1.0), (&[s, l, d], 1.0)], |dev, x| {
            let (dy, ds, dh) = dev.scale_shift_silu_backward(&x[0], &x[1], &x[2], &x[3]);
            vec![dev.scale_shift_silu(&x[0], &x[1], &x[2]), dy, ds, dh]
        });
    }
}

#[test]
fn scale_shift_silu_equals_its_separate_ops() {
    for dev in [gpu(), cpu()] {
        let (y, a, b) = (dev.tensor(&[3, 5, 7], &random(105, 1, 3.0)), dev.tensor(&[3, 1, 7], &random(21, 2, 1.5)), dev.tensor(&[3, 1, 7], &random(21, 3, 1.0)));
        let fused = dev.scale_shift_silu(&y, &a, &b).to_vec();
        let separate = dev.silu(&dev.add(&dev.mul(&y, &a), &b)).to_vec();
        assert_close(&format!("{}: fused vs separate", dev.describe()), &fused, &separate, 1e-6, 1e-5);
    }
}

#[test]
fn gelu_matches_exact_erf_within_1e6() {
    let xs: Vec<f32> = (0..4001).map(|i| -8.0 + i as f32 * 0.004).collect();
    for dev in [gpu(), cpu()] {
        let got = dev.gelu(&dev.tensor(&[xs.len()], &xs)).to_vec();
        for (x, y) in xs.iter().zip(got) {
            let want = engine::ops::elementwise::gelu_ref(*x);
            assert!((y - want).abs() < 1e-6, "{}: gelu({x}) = {y}, exact {want}", dev.describe());
        }
    }
}

#[test]
fn broadcasting_binary_ops() {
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
    for (a, b) in cases {
        check("add", &[(a, 1.0), (b, 1.0)], |d, x| vec![d.add(&x[0], &x[1])]);
        check("sub", &[(b, 1.0), (a, 1.0)], |d, x| vec![d.sub(&x[0], &x[1])]);
        check("mul", &[(a, 2.0), (b, 2.0)], |d, x| vec![d.mul(&x[0], &x[1])]);
    }
}

#[test]
fn broadcast_is_exact_on_the_cpu() {
    let c = cpu();
    let a = c.tensor(&[2, 3], &[1., 2., 3., 4., 5., 6.]);
    let b = c.tensor(&[2, 1], &[10., 20.]);
    assert_eq!(c.add(&a, &b).to_vec(), vec![11., 12., 13., 24., 25., 26.]);
    let r = c.tensor(&[3], &[1., 0., -1.]);
    assert_eq!(c.mul(&a, &r).to_vec(), vec![1., 0., -3., 4., 0., -6.]);
}

#[test]
fn reductions() {
    for &n in SIZES {
        for ax in 0..3 {
            check("sum", &[(&[3, n, 5], 1.0)], |d, x| vec![d.sum(&x[0], ax)]);
            check("mean", &[(&[n, 4, 2], 1.0)], |d, x| vec![d.mean(&x[0], ax)]);
        }
        check("softmax", &[(&[5, n], 10.0)], |d, x| vec![d.softmax(&x[0])]);
    }
    // A long reduction (bias-gradient sized).
    check("sum long", &[(&[7680, 3], 1.0)], |d, x| vec![d.sum(&x[0], 0)]);
}

#[test]
fn layer_norm() {
    for &n in SIZES {
        check("layer_norm affine", &[(&[7, n], 3.0), (&[n], 1.0), (&[n], 1.0)], |d, x| {
            let (y, s) = d.layer_norm_with_stats(&x[0], Some((&x[1], &x[2])), 1e-5);
            vec![y, s]
        });
        check("layer_norm plain", &[(&[2, 3, n], 1.0)], |d, x| vec![d.layer_norm(&x[0], None, 1e-12)]);
    }
}

#[test]
fn slice_concat_gather() {
    for &n in SIZES {
        check("slice", &[(&[3, n, 4], 1.0)], |d, x| vec![d.slice(&x[0], 1, n / 2, n - n / 2), d.slice(&x[0], -1, 1, 2), d.slice(&x[0], 0, 2, 1)]);
        check("concat", &[(&[2, n, 3], 1.0), (&[2, 5, 3], 1.0), (&[2, 1, 3], 1.0)], |d, x| {
            vec![d.concat(&[&x[0], &x[1], &x[2]], 1), d.concat(&[&x[0], &x[0]], 0), d.concat(&[&x[1], &x[1]], -1)]
        });
    }
    let ids = [0u32, 6, 3, 3, 1, 6];
    check("gather_rows", &[(&[7, 33], 1.0)], |d, x| vec![d.gather_rows(&x[0], &d.ids(&ids))]);
}

#[test]
fn concat_then_slice_is_identity() {
    let c = cpu();
    let a = c.tensor(&[2, 2], &[1., 2., 3., 4.]);
    let b = c.tensor(&[2, 1], &[9., 8.]);
    let ab = c.concat(&[&a, &b], 1);
    assert_eq!(ab.to_vec(), vec![1., 2., 9., 3., 4., 8.]);
    assert_eq!(c.slice(&ab, 1, 2, 1).to_vec(), vec![9., 8.]);
}

/// Attention with valid-key counts, Q and K of different lengths, a batch entry with no valid key.
#[test]
fn attention_masks() {
    let cases: &[(usize, usize, usize, usize, &[u32])] = &[
        // (batch, lq, lk, heads x dh packed as width, valid)
        (2, 7, 7, 4, &[7, 3]),
        (3, 33, 5, 2, &[5, 1, 0]),
        (1, 1, 65, 1, &[65]),
        (2, 65, 127, 4, &[100, 127]),
    ];
    for &(b, lq, lk, heads, valid) in cases {
        for dh in [8usize, 32, 64] {
            let w = heads * dh;
            check(&format!("attention b{b} lq{lq} lk{lk} h{heads} dh{dh}"), &[(&[b, lq, w], 2.0), (&[b, lk, w], 2.0), (&[b, lk, w], 1.0)], |d, x| {
                let (o, lse) = d.attention_with_lse(&x[0], &x[1], &x[2], &d.ids(valid), heads);
                vec![o, lse]
            });
        }
    }
}

#[test]
fn attention_ignores_padded_keys_and_zeroes_empty_rows() {
    for d in [cpu(), gpu()] {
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
}

#[test]
fn pool_reuses_buffers_after_warm_up() {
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

#[test]
fn empty_tensors_read_back_empty() {
    for d in [cpu(), gpu()] {
        assert!(d.zeros(&[0, 5]).to_vec().is_empty(), "{}", d.describe());
        assert!(d.ids(&[]).to_vec().is_empty(), "{}", d.describe());
        let a = d.tensor(&[3, 0], &[]);
        assert_eq!(d.add(&a, &a).shape(), &[3, 0]);
    }
}
