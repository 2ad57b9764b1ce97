//! The CPU backend: the correctness oracle and the fast path on machines without a GPU.

pub(crate) mod math;

pub struct Cpu {
    threads: usize,
}

impl Cpu {
    pub(crate) fn new() -> Cpu {
        let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Cpu { threads }
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub(crate) fn parallelism(&self) -> gemm::Parallelism {
        if self.threads > 1 {
            gemm::Parallelism::Rayon(self.threads)
        } else {
            gemm::Parallelism::None
        }
    }

    pub fn describe(&self) -> String {
        let model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        format!("CPU: {model} ({} threads)", self.threads)
    }
}

/// Runs `f(first_unit, chunk)` over `out` cut into chunks of whole units (rows of `unit`
/// values), in parallel when there is enough work to pay for it.
pub(crate) fn par_units(out: &mut [f32], unit: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    use rayon::prelude::*;
    const MIN_CHUNK: usize = 1 << 14;
    let unit = unit.max(1);
    let units_per_chunk = MIN_CHUNK.div_ceil(unit).max(1);
    if out.len() <= units_per_chunk * unit {
        f(0, out);
        return;
    }
    out.par_chunks_mut(units_per_chunk * unit).enumerate().for_each(|(c, chunk)| f(c * units_per_chunk, chunk));
}

/// [`par_units`] over two outputs cut at the same units: `a` in rows of `unit_a` values and `b`
/// in rows of `unit_b` (e.g. normalised rows and their statistics).
pub(crate) fn par_units2(a: &mut [f32], unit_a: usize, b: &mut [f32], unit_b: usize, f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) {
    use rayon::prelude::*;
    const MIN_CHUNK: usize = 1 << 14;
    let (unit_a, unit_b) = (unit_a.max(1), unit_b.max(1));
    let units_per_chunk = MIN_CHUNK.div_ceil(unit_a).max(1);
    if a.len() <= units_per_chunk * unit_a {
        f(0, a, b);
        return;
    }
    a.par_chunks_mut(units_per_chunk * unit_a)
        .zip(b.par_chunks_mut(units_per_chunk * unit_b))
        .enumerate()
        .for_each(|(c, (x, y))| f(c * units_per_chunk, x, y));
}

/// Recycled CPU tensor storage: a step frees and allocates the same sizes again, and taking a
/// freed vector skips the allocator's zeroing and the page faults of fresh memory.
pub(crate) mod pool {
    use std::collections::HashMap;
    use std::sync::Mutex;

    /// Vectors below this many values go back to the allocator (cheap to get anew).
    const MIN_LEN: usize = 4096;
    /// At most this many bytes are kept for reuse.
    const MAX_BYTES: usize = 2 << 30;

    struct Pool {
        free: HashMap<usize, Vec<Vec<f32>>>,
        bytes: usize,
    }

    static POOL: Mutex<Option<Pool>> = Mutex::new(None);

    /// A vector of `n` values with unspecified (stale) contents.
    pub(crate) fn take(n: usize) -> Vec<f32> {
        if n >= MIN_LEN {
            let mut guard = POOL.lock().unwrap();
            if let Some(p) = guard.as_mut() {
                if let Some(v) = p.free.get_mut(&n).and_then(|l| l.pop()) {
                    p.bytes -= 4 * n;
                    return v;
                }
            }
        }
        vec![0.0; n]
    }

    /// Returns storage for reuse.
    pub(crate) fn give(v: Vec<f32>) {
        let n = v.len();
        if n < MIN_LEN || v.capacity() != n {
            return;
        }
        let mut guard = POOL.lock().unwrap();
        let p = guard.get_or_insert_with(|| Pool { free: HashMap::new(), bytes: 0 });
        if p.bytes + 4 * n <= MAX_BYTES {
            p.bytes += 4 * n;
            p.free.entry(n).or_default().push(v);
        }
    }
}
