//! The CPU's multiply-add peak: every core runs independent chains of vector FMAs and nothing
//! else, so the figure is the arithmetic limit that no product or sampler can pass. Beside the
//! reference product it says how far that product is from the hardware, on any CPU kind.

use std::time::{Duration, Instant};

/// Independent chains per thread: enough to cover the FMA latency of both pipes (4 cycles × 2
/// on the AMD EPYC and the Xeons), few enough to stay in registers with AVX2's 16.
const CHAINS: usize = 12;
/// Multiply-adds of each chain between two looks at the clock.
const BATCH: usize = 1 << 16;

/// GFLOP/s of `threads` threads each running FMA chains for about `secs` seconds, with the
/// widest vectors this CPU has (AVX-512, else AVX2 + FMA); None on other CPUs.
pub fn fma_peak(threads: usize, secs: f64) -> Option<f64> {
    let per_batch = per_batch_fn()?;
    let until = Duration::from_secs_f64(secs);
    let start = Instant::now();
    let flop: f64 = std::thread::scope(|s| {
        let others: Vec<_> = (1..threads).map(|_| s.spawn(move || run(per_batch, until))).collect();
        run(per_batch, until) + others.into_iter().map(|h| h.join().unwrap()).sum::<f64>()
    });
    Some(flop / start.elapsed().as_secs_f64() / 1e9)
}

/// FLOPs done in batches until `until` has passed.
fn run(per_batch: fn() -> f64, until: Duration) -> f64 {
    let start = Instant::now();
    let mut flop = 0.0;
    while start.elapsed() < until {
        flop += per_batch();
    }
    flop
}

#[cfg(target_arch = "x86_64")]
fn per_batch_fn() -> Option<fn() -> f64> {
    if is_x86_feature_detected!("avx512f") {
        Some(|| unsafe { batch_avx512() })
    } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        Some(|| unsafe { batch_avx2() })
    } else {
        None
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn per_batch_fn() -> Option<fn() -> f64> {
    None
}

/// One batch of 8-lane chains; returns its FLOPs. Each chain converges to 1 (a·0.999 + 0.001),
/// so no value overflows or turns subnormal.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn batch_avx2() -> f64 {
    use std::arch::x86_64::*;
    let (a, c) = (_mm256_set1_ps(0.999), _mm256_set1_ps(0.001));
    let mut acc = [_mm256_set1_ps(0.5); CHAINS];
    for _ in 0..BATCH {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, a, c);
        }
    }
    std::hint::black_box(acc);
    (2 * 8 * CHAINS * BATCH) as f64
}

/// [`batch_avx2`] in 16 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn batch_avx512() -> f64 {
    use std::arch::x86_64::*;
    let (a, c) = (_mm512_set1_ps(0.999), _mm512_set1_ps(0.001));
    let mut acc = [_mm512_set1_ps(0.5); CHAINS];
    for _ in 0..BATCH {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, c);
        }
    }
    std::hint::black_box(acc);
    (2 * 16 * CHAINS * BATCH) as f64
}
