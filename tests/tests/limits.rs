//! Sizes at the device's limits: a tensor above the storage binding limit is an error found
//! before any op runs, matmuls of more than 65535 tiles along a dispatch axis work, and the
//! GPU's counters can be read while other threads submit.

use duet_tests::*;
use engine::ops::matmul::Matmul;
use engine::MatmulVariant;

#[test]
fn oversized_tensor_is_an_error_gpu() {
    let g = gpu();
    let msg = g.check_tensor_size(&[40, 1024, 1024]).expect_err("a 160 MiB tensor must be refused").to_string();
    assert!(msg.contains("storage binding limit") && msg.contains("[40, 1024, 1024]"), "unclear message: {msg}");
    // 128 MiB is the limit itself, and fits.
    g.check_tensor_size(&[32, 1024, 1024]).unwrap();
    cpu().check_tensor_size(&[40, 1024, 1024]).unwrap();
    for d in [g, cpu()] {
        assert!(d.check_tensor_size(&[usize::MAX, 2]).is_err(), "{}: an element count that overflows must be refused", d.describe());
    }
}

/// Batch 70000 of tiny products is 70000 output tiles along the batch, and 1.1 M rows are
/// 68750 tiles of 16 rows: both more than one dispatch axis holds.
#[test]
fn matmuls_above_65535_tiles_match_the_cpu_on_gpu() {
    let (g, c) = (gpu(), cpu());
    let gp = g.as_gpu().unwrap();
    let default = gp.matmul_variant();
    let (batch, m, k, n) = (70_000, 3, 5, 2);
    let cases: [(&str, Vec<usize>, Vec<usize>, bool); 3] = [
        ("batched A · batched B", vec![batch, m, k], vec![batch, k, n], false),
        ("batched A · shared B + bias", vec![batch, m, k], vec![k, n], true),
        ("[1100000, 2] · [2, 3]", vec![1_100_000, 2], vec![2, 3], false),
    ];
    for variant in [MatmulVariant::Register, MatmulVariant::Tiled] {
        gp.set_matmul_variant(variant);
        for (i, (name, sa, sb, with_bias)) in cases.iter().enumerate() {
            let av = random(sa.iter().product(), 40 + i as u64, 1.0);
            let bv = random(sb.iter().product(), 50 + i as u64, 1.0);
            let bias = with_bias.then(|| random(sb[sb.len() - 1], 60, 1.0));
            let run = |d: &engine::Device| {
                let bias = bias.as_ref().map(|v| d.tensor(&[v.len()], v));
                d.matmul(&d.tensor(sa, &av), &d.tensor(sb, &bv), Matmul { bias: bias.as_ref(), ..Default::default() }).to_vec()
            };
            assert_close(&format!("{variant:?} {name}"), &run(&g), &run(&c), 1e-6, 1e-4);
        }
    }
    gp.set_matmul_variant(default);
}

/// `stats()` and `submit()` both hold the recorder and the pool: with the two taken in opposite
/// orders, threads reading the counters while others submit could deadlock.
#[test]
fn stats_while_other_threads_submit_finishes_gpu() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    let g = gpu();
    // Pipelines compile before the race starts, so that readers and submitters overlap.
    drop(g.affine(&g.gelu(&g.zeros(&[1])), 2.0, 1.0).to_vec());
    let submitting = Arc::new(AtomicUsize::new(2));
    let (tx, rx) = std::sync::mpsc::channel();
    for t in 0..4 {
        let (g, tx, submitting) = (g.clone(), tx.clone(), submitting.clone());
        std::thread::spawn(move || {
            let gp = g.as_gpu().unwrap();
            if t < 2 {
                let x = g.tensor(&[256], &random(256, t, 1.0));
                for _ in 0..300 {
                    // Each op takes pooled buffers; each flush submits.
                    drop(g.affine(&g.gelu(&x), 2.0, 1.0));
                    g.flush();
                }
                submitting.fetch_sub(1, Ordering::Relaxed);
            } else {
                while submitting.load(Ordering::Relaxed) > 0 {
                    std::hint::black_box(gp.stats());
                }
            }
            tx.send(()).unwrap();
        });
    }
    for _ in 0..4 {
        rx.recv_timeout(std::time::Duration::from_secs(60)).expect("threads reading stats while others submit did not finish: a lock-order deadlock");
    }
}
