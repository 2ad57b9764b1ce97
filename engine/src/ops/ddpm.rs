//! DDPM on the device: the noise schedule table, the reverse update (noise drawn in the kernel)
//! and the forward noising with one t per sequence.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::ops::rng::normal_at;
use crate::{Device, Ids, Tensor};

/// ddpm.wgsl's `Step`: the update at timestep t, its noise from `stream` under per-row seeds.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct StepParams {
    n: u32,
    t: u32,
    stream: u32,
    per_row: u32,
}

/// ddpm.wgsl's `QSample`: one timestep per `per_seq` elements.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct QSampleParams {
    n: u32,
    per_seq: u32,
}

const DDPM_STEP: KernelDef = KernelDef {
    name: "ddpm_step",
    files: &["rng.wgsl", "ddpm.wgsl"],
    entry: "ddpm_step",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<StepParams>(),
};
const Q_SAMPLE: KernelDef = KernelDef {
    name: "q_sample",
    files: &["rng.wgsl", "ddpm.wgsl"],
    entry: "q_sample",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<QSampleParams>(),
};
pub(crate) const KERNELS: &[&KernelDef] = &[&DDPM_STEP, &Q_SAMPLE];

/// Columns of the schedule table, per timestep.
pub const COLUMNS: usize = 8;

/// The DDPM noise schedule, in f64 (0-indexed t; abar_{-1} = 1).
#[derive(Clone, Debug)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
}

impl Schedule {
    /// Betas linear from `start` to `end` over `steps` (the method: 1000, 1e-4, 0.02).
    pub fn linear(steps: usize, start: f64, end: f64) -> Schedule {
        let betas: Vec<f64> = (0..steps)
            .map(|i| if steps == 1 { start } else { start + (end - start) * i as f64 / (steps - 1) as f64 })
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Schedule { betas, alphas_cumprod }
    }

    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// [T, 8]: sqrt(abar), sqrt(1 - abar), b / sqrt(1 - abar), 1 / sqrt(a), sigma (fixed small), 0, 0, 0.
    pub fn table(&self) -> Vec<f32> {
        let mut t = Vec::with_capacity(self.steps() * COLUMNS);
        for (i, (&b, &ab)) in self.betas.iter().zip(&self.alphas_cumprod).enumerate() {
            let ab_prev = if i == 0 { 1.0 } else { self.alphas_cumprod[i - 1] };
            let sigma = (b * (1.0 - ab_prev) / (1.0 - ab)).sqrt();
            t.extend([ab.sqrt(), (1.0 - ab).sqrt(), b / (1.0 - ab).sqrt(), 1.0 / (1.0 - b).sqrt(), sigma, 0.0, 0.0, 0.0].map(|v| v as f32));
        }
        t
    }
}

/// Sinusoidal timestep features for t = 0..steps as a [steps, dim] table: cos(t f_i) in the
/// first half and sin(t f_i) in the second, f_i = 10000^(-i / (dim/2)) (MotionDiffuse's order).
/// Built on the host once; [`Device::timestep_embedding`] gathers the rows of each step.
pub fn timestep_table(steps: usize, dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let mut out = vec![0f32; steps * dim];
    for t in 0..steps {
        for i in 0..half {
            let a = t as f64 * (-(10000f64.ln()) * i as f64 / half as f64).exp();
            out[t * dim + i] = a.cos() as f32;
            out[t * dim + half + i] = a.sin() as f32;
        }
    }
    out
}

impl Device {
    /// Rows of a [`timestep_table`] (on this device) for each sequence's timestep: [ts.len(), dim].
    pub fn timestep_embedding(&self, table: &Tensor, ts: &Ids) -> Tensor {
        let _t = crate::trace::op("timestep_embedding");
        self.gather_rows(table, ts)
    }

    /// The schedule as a device tensor [T, 8] for [`Device::ddpm_step`] and [`Device::q_sample`].
    pub fn schedule_table(&self, s: &Schedule) -> Tensor {
        self.tensor(&[s.steps(), COLUMNS], &s.table())
    }

    /// One reverse step at timestep t: x_{t-1} = (x_t - b_t/sqrt(1-abar_t) eps_hat)/sqrt(a_t) + sigma_t z,
    /// z = 0 at t = 0, z drawn as [`Device::randn_rows`] draws it with the same `seeds` (one per
    /// row of x's leading axis, or one for all) and `stream`.
    pub fn ddpm_step(&self, x: &Tensor, eps: &Tensor, table: &Tensor, t: usize, seeds: &Ids, stream: u32) -> Tensor {
        let _t = crate::trace::op("ddpm_step");
        assert_eq!(x.shape(), eps.shape(), "ddpm_step: x {:?} and eps {:?} differ", x.shape(), eps.shape());
        assert!(t < table.shape()[0], "ddpm_step: t = {t} outside the schedule's {} steps", table.shape()[0]);
        let n = x.numel();
        let rows = seeds.len() / 2;
        assert!(rows >= 1 && n.is_multiple_of(rows), "ddpm_step: {rows} seeds for x of shape {:?}", x.shape());
        let per_row = n / rows;
        let out = self.empty(x.shape());
        match self {
            Device::Cpu(_) => {
                let tab = table.cpu();
                let row = &tab[t * COLUMNS..(t + 1) * COLUMNS];
                let (xs, es, sd) = (x.cpu(), eps.cpu(), seeds.cpu());
                let mut o = out.cpu_mut();
                for i in 0..n {
                    let mut v = (xs[i] as f64 - row[2] as f64 * es[i] as f64) * row[3] as f64;
                    if t > 0 {
                        let r = i / per_row;
                        let seed = sd[2 * r] as u64 | (sd[2 * r + 1] as u64) << 32;
                        v += row[4] as f64 * normal_at((i - r * per_row) as u32, stream, seed) as f64;
                    }
                    o[i] = v as f32;
                }
            }
            Device::Gpu(g) => {
                if n > 0 {
                    let w = StepParams { n: u(n), t: u(t), stream, per_row: u(per_row) };
                    g.dispatch(&DDPM_STEP, &w, &[x.buf(), eps.buf(), table.buf(), seeds.buf(), out.buf()], groups_for(n, WG));
                }
            }
        }
        out
    }

    /// Forward noising x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps with t = ts[s] for sequence s
    /// (the leading axis of x0).
    pub fn q_sample(&self, x0: &Tensor, eps: &Tensor, ts: &Ids, table: &Tensor) -> Tensor {
        let _t = crate::trace::op("q_sample");
        assert_eq!(x0.shape(), eps.shape(), "q_sample: x0 {:?} and eps {:?} differ", x0.shape(), eps.shape());
        let seqs = x0.shape()[0];
        assert_eq!(ts.len(), seqs, "q_sample: {} timesteps for {seqs} sequences", ts.len());
        let per_seq = x0.numel() / seqs.max(1);
        let out = self.empty(x0.shape());
        match self {
            Device::Cpu(_) => {
                let tab = table.cpu();
                let (xs, es) = (x0.cpu(), eps.cpu());
                let mut o = out.cpu_mut();
                for (s, &t) in ts.cpu().iter().enumerate() {
                    let t = t as usize;
                    assert!(t < tab.len() / COLUMNS, "q_sample: t = {t} outside the schedule");
                    let (a, b) = (tab[t * COLUMNS] as f64, tab[t * COLUMNS + 1] as f64);
                    for i in s * per_seq..(s + 1) * per_seq {
                        o[i] = (a * xs[i] as f64 + b * es[i] as f64) as f32;
                    }
                }
            }
            Device::Gpu(g) => {
                let n = x0.numel();
                g.dispatch(&Q_SAMPLE, &QSampleParams { n: u(n), per_seq: u(per_seq) }, &[x0.buf(), eps.buf(), ts.buf(), table.buf(), out.buf()], groups_for(n, WG));
            }
        }
        out
    }
}
