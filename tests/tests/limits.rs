//! The GPU device under concurrent use: its counters can be read while other threads submit.

use duet_tests::*;

/// `stats()` and `submit()` both hold the recorder and the pool: with the two taken in opposite
/// orders, threads reading the counters while others submit could deadlock.
#[test]
fn stats_while_other_threads_submit_finishes() {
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
