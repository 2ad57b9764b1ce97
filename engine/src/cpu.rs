//! The CPU backend: the correctness oracle and the fast path on machines without a GPU.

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
