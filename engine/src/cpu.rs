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
