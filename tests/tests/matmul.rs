//! Both GPU matmul variants against the CPU path (gemm), over transposes, awkward shapes,
//! batching, a B shared across the batch, and bias.

use duet_tests::*;
use engine::ops::matmul::{force_register_tile, Matmul};
use engine::{Device, MatmulVariant};
use std::sync::Mutex;

/// The variant is a setting of the shared device: tests that force one take turns.
static VARIANT: Mutex<()> = Mutex::new(());

/// (batch, M, K, N)
const SHAPES: &[(usize, usize, usize, usize)] = &[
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

fn run(dev: &Device, a: (&[usize], &[f32]), b: (&[usize], &[f32]), bias: Option<&[f32]>, ta: bool, tb: bool) -> Vec<f32> {
    let bias = bias.map(|v| dev.tensor(&[v.len()], v));
    dev.matmul(&dev.tensor(a.0, a.1), &dev.tensor(b.0, b.1), Matmul { ta, tb, bias: bias.as_ref() }).to_vec()
}

fn check(variant: MatmulVariant, tile: Option<usize>) {
    let _turn = VARIANT.lock().unwrap_or_else(|e| e.into_inner());
    let g = gpu();
    g.as_gpu().unwrap().set_matmul_variant(variant);
    force_register_tile(tile);
    let c = cpu();
    let mut cases = 0;
    for (si, &(batch, m, k, n)) in SHAPES.iter().enumerate() {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            for shared_b in [false, true] {
                if shared_b && batch == 1 {
                    continue;
                }
                for with_bias in [false, true] {
                    let seed = (si * 64 + cases) as u64;
                    let mut sa = if ta { vec![k, m] } else { vec![m, k] };
                    let mut sb = if tb { vec![n, k] } else { vec![k, n] };
                    if batch > 1 {
                        sa.insert(0, batch);
                        if !shared_b {
                            sb.insert(0, batch);
                        }
                    }
                    let av = random(sa.iter().product(), seed, 1.0);
                    let bv = random(sb.iter().product(), seed + 1, 1.0);
                    let biasv = with_bias.then(|| random(n, seed + 2, 1.0));
                    let got = run(&g, (&sa, &av), (&sb, &bv), biasv.as_deref(), ta, tb);
                    let want = run(&c, (&sa, &av), (&sb, &bv), biasv.as_deref(), ta, tb);
                    let name = format!(
                        "{variant:?} (tile {tile:?}) A{sa:?}{} · B{sb:?}{}{}",
                        if ta { "ᵀ" } else { "" },
                        if tb { "ᵀ" } else { "" },
                        if with_bias { " + bias" } else { "" }
                    );
                    assert_close(&name, &got, &want, 1e-6, 1e-4);
                    cases += 1;
                }
            }
        }
    }
    force_register_tile(None);
    eprintln!("{variant:?} (tile rows {tile:?}): {cases} products match the CPU path");
}

#[test]
fn register_variant_matches_cpu() {
    check(MatmulVariant::Register, None);
}

#[test]
fn register_variant_each_tile_matches_cpu() {
    for rows in [16, 8, 4] {
        check(MatmulVariant::Register, Some(rows));
    }
}

#[test]
fn tiled_variant_matches_cpu() {
    check(MatmulVariant::Tiled, None);
}

/// Operands already in the layout the register kernel reads (A stored transposed with M a
/// multiple of the tile height, B row-major with N % 4 == 0) skip the packing copies; check that
/// path with tiles overhanging N.
#[test]
fn register_variant_direct_operands() {
    let _turn = VARIANT.lock().unwrap_or_else(|e| e.into_inner());
    let g = gpu();
    g.as_gpu().unwrap().set_matmul_variant(MatmulVariant::Register);
    let c = cpu();
    for (batch, m, k, n) in [(1, 16, 5, 4), (1, 48, 19, 132), (2, 32, 33, 44), (1, 36, 8, 12)] {
        let sa = if batch > 1 { vec![batch, k, m] } else { vec![k, m] };
        let sb = vec![k, n];
        let av = random(sa.iter().product(), 7, 1.0);
        let bv = random(sb.iter().product(), 8, 1.0);
        let got = run(&g, (&sa, &av), (&sb, &bv), None, true, false);
        let want = run(&c, (&sa, &av), (&sb, &bv), None, true, false);
        assert_close(&format!("Register direct A{sa:?}ᵀ · B{sb:?}"), &got, &want, 1e-6, 1e-4);
    }
}
