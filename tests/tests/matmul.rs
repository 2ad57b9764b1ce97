//! Every matmul path against the f64 oracle: both GPU variants (each register tile) and every
//! way the CPU backend splits a product (split K, batch-parallel, rows, columns), over
//! transposes, awkward shapes, batching, a B shared across the batch, and bias.

use duet_tests::*;
use engine::ops::matmul::{cpu_plan, force_register_tile, CpuPlan, CpuSplit, Matmul, Norm};
use engine::{Device, MatmulVariant};
use std::sync::Mutex;

/// The variant is a setting of the shared device: tests that force one take turns.
static VARIANT: Mutex<()> = Mutex::new(());

/// (batch, M, K, N) of a product.
type Shape = (usize, usize, usize, usize);

/// A check of the CPU plan for A and B of these shapes and transposes.
type PlanCheck<'a> = &'a dyn Fn(&[usize], &[usize], bool, bool);

const SHAPES: &[Shape] = &[
    (1, 1, 1, 1),
    (1, 2, 5, 3),
    (1, 7, 33, 65),
    (1, 33, 7, 127),
    (1, 65, 127, 33),
    (1, 127, 65, 7),
    (1, 128, 64, 256),
    (1, 200, 70, 300),
    (1, 16, 128, 1536),
    (2, 17, 1, 9),
    (3, 33, 65, 7),
    (4, 7, 127, 65),
    (3, 7, 20, 9),
    (2, 33, 64, 65),
    // Empty inner size: C = bias (or 0).
    (2, 5, 0, 6),
];

#[allow(clippy::too_many_arguments)]
fn run(dev: &Device, a: (&[usize], &[f32]), b: (&[usize], &[f32]), bias: Option<&[f32]>, residual: Option<(&[usize], &[f32])>, ta: bool, tb: bool) -> Vec<f32> {
    let bias = bias.map(|v| dev.tensor(&[v.len()], v));
    let residual = residual.map(|(s, v)| dev.tensor(s, v));
    dev.matmul(&dev.tensor(a.0, a.1), &dev.tensor(b.0, b.1), Matmul { ta, tb, bias: bias.as_ref(), residual: residual.as_ref() }).to_vec()
}

/// Storage shapes of A and B for a (batch, M, K, N) product.
fn shapes((batch, m, k, n): Shape, ta: bool, tb: bool, shared_b: bool) -> (Vec<usize>, Vec<usize>) {
    let mut sa = if ta { vec![k, m] } else { vec![m, k] };
    let mut sb = if tb { vec![n, k] } else { vec![k, n] };
    if batch > 1 {
        sa.insert(0, batch);
        if !shared_b {
            sb.insert(0, batch);
        }
    }
    (sa, sb)
}

/// Every transpose, shared or batched B, with and without bias, of one product shape on `dev`
/// against the oracle; `plan` (CPU only) must hold for each. Returns the products checked.
fn products(dev: &Device, label: &str, shape: Shape, seed: u64, plan: Option<PlanCheck>) -> usize {
    let mut cases = 0;
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        for shared_b in [false, true] {
            if shared_b && shape.0 == 1 {
                continue;
            }
            let (sa, sb) = shapes(shape, ta, tb, shared_b);
            if let Some(plan) = plan {
                plan(&sa, &sb, ta, tb);
            }
            for (with_bias, with_residual) in [(false, false), (true, false), (false, true), (true, true)] {
                let seed = seed * 64 + cases as u64;
                let av = random(sa.iter().product(), seed, 1.0);
                let bv = random(sb.iter().product(), seed + 1, 1.0);
                let biasv = with_bias.then(|| random(shape.3, seed + 2, 1.0));
                let sc: Vec<usize> = if shape.0 > 1 { vec![shape.0, shape.1, shape.3] } else { vec![shape.1, shape.3] };
                let residualv = with_residual.then(|| random(sc.iter().product(), seed + 3, 1.0));
                let got = run(dev, (&sa, &av), (&sb, &bv), biasv.as_deref(), residualv.as_deref().map(|r| (&sc[..], r)), ta, tb);
                let mut want = oracle::matmul(&av, &sa, &bv, &sb, ta, tb, biasv.as_deref());
                if let Some(r) = &residualv {
                    want.iter_mut().zip(r).for_each(|(w, &r)| *w += r as f64);
                }
                let name = format!("{label} A{sa:?}{} · B{sb:?}{}{}{}", if ta { "ᵀ" } else { "" }, if tb { "ᵀ" } else { "" }, if with_bias { " + bias" } else { "" }, if with_residual { " + residual" } else { "" });
                assert_oracle(&name, &got, &want, 1e-6, 1e-4);
                cases += 1;
            }
        }
    }
    cases
}

fn check(variant: MatmulVariant, tile: Option<usize>) {
    let _turn = VARIANT.lock().unwrap_or_else(|e| e.into_inner());
    let g = gpu();
    g.as_gpu().unwrap().set_matmul_variant(variant);
    force_register_tile(tile);
    let label = format!("{variant:?} (tile {tile:?})");
    let cases: usize = SHAPES.iter().enumerate().map(|(si, &shape)| products(&g, &label, shape, si as u64, None)).sum();
    force_register_tile(None);
    eprintln!("{label}: {cases} products match the oracle");
}

#[test]
fn register_variant_matches_the_oracle_gpu() {
    check(MatmulVariant::Register, None);
}

#[test]
fn register_variant_each_tile_matches_the_oracle_gpu() {
    for rows in [16, 8, 4] {
        check(MatmulVariant::Register, Some(rows));
    }
}

#[test]
fn tiled_variant_matches_the_oracle_gpu() {
    check(MatmulVariant::Tiled, None);
}

/// Operands already in the layout the register kernel reads (A stored transposed with M a
/// multiple of the tile height, B row-major with N % 4 == 0) skip the packing copies; check that
/// path with tiles overhanging N.
#[test]
fn register_variant_direct_operands_gpu() {
    let _turn = VARIANT.lock().unwrap_or_else(|e| e.into_inner());
    let g = gpu();
    g.as_gpu().unwrap().set_matmul_variant(MatmulVariant::Register);
    for (batch, m, k, n) in [(1, 16, 5, 4), (1, 48, 19, 132), (2, 32, 33, 44), (1, 36, 8, 12)] {
        let sa = if batch > 1 { vec![batch, k, m] } else { vec![k, m] };
        let sb = vec![k, n];
        let av = random(sa.iter().product(), 7, 1.0);
        let bv = random(sb.iter().product(), 8, 1.0);
        let got = run(&g, (&sa, &av), (&sb, &bv), None, None, true, false);
        let want = oracle::matmul(&av, &sa, &bv, &sb, true, false, None);
        assert_oracle(&format!("Register direct A{sa:?}ᵀ · B{sb:?}"), &got, &want, 1e-6, 1e-4);
    }
}

#[test]
fn every_shape_matches_the_oracle_cpu() {
    let c = cpu();
    let cases: usize = SHAPES.iter().enumerate().map(|(si, &shape)| products(&c, "CPU", shape, si as u64, None)).sum();
    eprintln!("CPU: {cases} products match the oracle");
}

/// Each way the CPU splits a product, at shapes that take it, for splits into as many parts as
/// 2- to 64-core machines make (the worker team is this machine's either way). The split-K
/// shapes are the ones whose last parts ran past K before parts were counted from K.
#[test]
fn every_cpu_split_matches_the_oracle_cpu() {
    // (parts, (batch, M, K, N), the split, the number of parts it runs in)
    let cases: &[(usize, Shape, CpuSplit, usize)] = &[
        (15, (1, 40, 166, 40), CpuSplit::K, 14),
        (33, (1, 23, 529, 23), CpuSplit::K, 32),
        (64, (1, 16, 1025, 16), CpuSplit::K, 61),
        (2, (1, 16, 1025, 16), CpuSplit::K, 2),
        (7, (1, 64, 4099, 48), CpuSplit::K, 7),
        (4, (5, 64, 70, 80), CpuSplit::Batch, 5),
        (64, (64, 9, 9, 9), CpuSplit::Batch, 64),
        (2, (1, 200, 70, 300), CpuSplit::Rows, 2),
        (15, (1, 300, 70, 250), CpuSplit::Rows, 15),
        // The hand-written kernel's blocks of rows (126 rows of K = 128), the last one short.
        (2, (1, 400, 128, 64), CpuSplit::Rows, 2),
        (33, (2, 600, 30, 40), CpuSplit::Rows, 2 * 32),
        (2, (1, 16, 128, 1536), CpuSplit::Columns, 2),
        (15, (1, 16, 128, 1536), CpuSplit::Columns, 14),
        // Rows enough to split, but many more columns (the stylization product's shape).
        (2, (1, 70, 40, 296), CpuSplit::Columns, 2),
        (64, (3, 20, 200, 300), CpuSplit::Columns, 3 * 19),
        // Past a block of rows (32 of K = 512): units of several panels, the last group short.
        (2, (1, 100, 512, 2064), CpuSplit::Columns, 2),
    ];
    for (ci, &(parts, shape, split, runs)) in cases.iter().enumerate() {
        let dev = Device::cpu_with_matmul_parts(parts);
        let check = |sa: &[usize], sb: &[usize], ta: bool, tb: bool| {
            let CpuPlan { split: s, parts: p, .. } = cpu_plan(sa, sb, ta, tb, parts);
            // Row and column splits run their parts once per batch entry.
            let p = if matches!(s, CpuSplit::Rows | CpuSplit::Columns) { p * shape.0 } else { p };
            assert_eq!((s, p), (split, runs), "{shape:?} (A{sa:?}, B{sb:?}) in {parts} parts");
        };
        let n = products(&dev, &format!("CPU in {parts} parts, {split:?}"), shape, 100 + ci as u64, Some(&check));
        eprintln!("{shape:?} in {parts} parts: {split:?} over {runs} parts, {n} products match the oracle");
    }
}

/// GELU inside the product (sampling's feed-forward) gives exactly GELU after it, with bias and
/// with the residual, for each way the CPU splits a product, and on the GPU.
fn gelu_inside_equals_gelu_after(dev: &Device, shape: Shape, seed: u64) {
    let (sa, sb) = shapes(shape, false, false, false);
    let sc: Vec<usize> = if shape.0 > 1 { vec![shape.0, shape.1, shape.3] } else { vec![shape.1, shape.3] };
    let (a, b) = (dev.tensor(&sa, &random(sa.iter().product(), seed, 1.0)), dev.tensor(&sb, &random(sb.iter().product(), seed + 1, 1.0)));
    let bias = dev.tensor(&[shape.3], &random(shape.3, seed + 2, 1.0));
    let residual = dev.tensor(&sc, &random(sc.iter().product(), seed + 3, 1.0));
    for (bias, residual) in [(None, None), (Some(&bias), None), (Some(&bias), Some(&residual))] {
        let opt = Matmul { ta: false, tb: false, bias, residual };
        let inside = dev.matmul_gelu(&a, &b, opt).to_vec();
        let after = dev.gelu(&dev.matmul(&a, &b, opt)).to_vec();
        assert!(inside == after, "{}: A{sa:?} B{sb:?} (bias {}, residual {}): GELU inside the product differs from GELU after", dev.describe(), bias.is_some(), residual.is_some());
    }
}

/// The sampler's product of normalised rows ([`Device::norm_matmul`]) against the layer norm (or
/// the layer norm and stylization) followed by the product, with and without the norm's affine,
/// a bias and a residual; at 2 parts the shape (3, 41, ..) has a part end inside a sequence.
fn norm_matmul_equals_norm_then_product(dev: &Device) {
    // (6, 61, 128, 64): in 1 or 2 parts, more rows per part than the CPU kernel's block of 126.
    for (ci, &(s, l, k, n)) in [(3usize, 5usize, 37usize, 29usize), (3, 41, 128, 64), (2, 61, 128, 384), (6, 61, 128, 64)].iter().enumerate() {
        let seed = 100 * ci as u64;
        let x = dev.tensor(&[s, l, k], &random(s * l * k, seed + 1, 3.0));
        let (gain, shift_ln) = (dev.tensor(&[k], &random(k, seed + 2, 1.0)), dev.tensor(&[k], &random(k, seed + 3, 1.0)));
        let (scale, shift) = (dev.tensor(&[s, 1, k], &random(s * k, seed + 4, 1.5)), dev.tensor(&[s, 1, k], &random(s * k, seed + 5, 1.0)));
        let w = dev.tensor(&[k, n], &random(k * n, seed + 6, 0.2));
        let (bias, residual) = (dev.tensor(&[n], &random(n, seed + 7, 1.0)), dev.tensor(&[s, l, n], &random(s * l * n, seed + 8, 1.0)));
        for style in [None, Some((&scale, &shift))] {
            for affine in [None, Some((&gain, &shift_ln))] {
                for (bias, residual) in [(None, None), (Some(&bias), Some(&residual))] {
                    let opt = Matmul { ta: false, tb: false, bias, residual };
                    let fused = dev.norm_matmul(&x, Norm { affine, eps: 1e-5, style }, &w, opt);
                    assert_eq!(fused.shape(), [s, l, n]);
                    let normed = match style {
                        Some((a, c)) => dev.layer_norm_scale_shift_silu(&x, affine, 1e-5, a, c),
                        None => dev.layer_norm(&x, affine, 1e-5),
                    };
                    let want = dev.matmul(&normed.reshape(&[s * l, k]), &w, opt).to_vec();
                    let name = format!("{}: norm_matmul [{s}, {l}, {k}]·[{k}, {n}] (style {}, affine {}, bias and residual {})", dev.describe(), style.is_some(), affine.is_some(), bias.is_some());
                    assert_close(&name, &fused.to_vec(), &want, 1e-5, 1e-5);
                }
            }
        }
    }
}
test_device!(norm_matmul_equals_norm_then_product, norm_matmul_equals_norm_then_product_cpu, norm_matmul_equals_norm_then_product_gpu);

/// The same in 1 part and in more parts than threads.
#[test]
fn norm_matmul_equals_norm_then_product_in_1_and_3_parts_cpu() {
    for parts in [1, 3] {
        norm_matmul_equals_norm_then_product(&Device::cpu_with_matmul_parts(parts));
    }
}

#[test]
fn gelu_inside_the_product_equals_gelu_after_cpu() {
    let cases: &[(usize, Shape, CpuSplit)] = &[
        (2, (1, 16, 1025, 16), CpuSplit::K),
        (4, (5, 64, 70, 80), CpuSplit::Batch),
        (2, (1, 200, 70, 300), CpuSplit::Rows),
        (2, (1, 400, 128, 64), CpuSplit::Rows),
        (33, (2, 600, 30, 40), CpuSplit::Rows),
        (2, (1, 16, 128, 1536), CpuSplit::Columns),
        (2, (1, 70, 40, 296), CpuSplit::Columns),
    ];
    for (ci, &(parts, shape, split)) in cases.iter().enumerate() {
        let (sa, sb) = shapes(shape, false, false, false);
        assert_eq!(cpu_plan(&sa, &sb, false, false, parts).split, split, "{shape:?} in {parts} parts");
        gelu_inside_equals_gelu_after(&Device::cpu_with_matmul_parts(parts), shape, 7 + ci as u64);
    }
}

#[test]
fn gelu_inside_the_product_equals_gelu_after_gpu() {
    gelu_inside_equals_gelu_after(&gpu(), (2, 33, 64, 65), 3);
}

/// The CPU kernel keeps B's panels on B across products (a sample's weights): a B written
/// since (an optimiser step), or the same values under another shape, is packed again, in a
/// split by rows (blocks), by columns, and with normalised rows.
#[test]
fn b_written_or_reshaped_between_products_is_packed_again_cpu() {
    let dev = Device::cpu_with_matmul_parts(2);
    for (ci, &(m, k, n)) in [(400usize, 128usize, 64usize), (16, 128, 1536), (100, 512, 2064)].iter().enumerate() {
        let seed = 500 + 10 * ci as u64;
        let (av, bv, bv2) = (random(m * k, seed, 1.0), random(k * n, seed + 1, 1.0), random(k * n, seed + 2, 1.0));
        let (a, b) = (dev.tensor(&[m, k], &av), dev.tensor(&[k, n], &bv));
        let opt = Matmul { ta: false, tb: false, bias: None, residual: None };
        for (label, values) in [("first", &bv), ("again", &bv), ("written", &bv2)] {
            if label == "written" {
                dev.write(&b, values);
            }
            let want = oracle::matmul(&av, &[m, k], values, &[k, n], false, false, None);
            assert_oracle(&format!("[{m}, {k}]·[{k}, {n}], B {label}"), &dev.matmul(&a, &b, opt).to_vec(), &want, 1e-6, 1e-4);
            let normed = dev.layer_norm(&a, None, 1e-5);
            let want = dev.matmul(&normed, &dev.tensor(&[k, n], values), opt).to_vec();
            assert_close(&format!("norm_matmul [{m}, {k}]·[{k}, {n}], B {label}"), &dev.norm_matmul(&a, Norm { affine: None, eps: 1e-5, style: None }, &b, opt).to_vec(), &want, 1e-5, 1e-5);
        }
        // B's values as [k / 2, 2n] (k even): the panels kept for [k, n] do not fit it.
        let a2 = dev.tensor(&[m, k / 2], &av[..m * k / 2]);
        let want = oracle::matmul(&av[..m * k / 2], &[m, k / 2], &bv2, &[k / 2, 2 * n], false, false, None);
        assert_oracle(&format!("[{m}, {}]·B reshaped to [{}, {}]", k / 2, k / 2, 2 * n), &dev.matmul(&a2, &b.reshape(&[k / 2, 2 * n]), opt).to_vec(), &want, 1e-6, 1e-4);
    }
}
