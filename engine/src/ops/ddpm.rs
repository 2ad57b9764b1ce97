//! DDPM on the device: the noise schedule table, the samplers' update (noise drawn in the
//! kernel) and the forward noising with one t per sequence.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::ops::rng::normal_at;
use crate::{Device, Ids, Tensor};

/// The coefficients of one sampler update x' = a·x + w[0]·p_0 + w[1]·p_1 + sigma·z (see
/// [`Device::sampler_update`]); the host derives them per step from the schedule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Update {
    pub a: f32,
    /// Weight of each prediction branch (the second is unused with one branch).
    pub w: [f32; 2],
    /// 0: no noise is drawn.
    pub sigma: f32,
    /// The noise stream (as [`Device::randn_rows`] takes it).
    pub stream: u32,
}

/// ddpm.wgsl's `Update`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct UpdateParams {
    n: u32,
    per_row: u32,
    per_group: u32,
    branches: u32,
    stream: u32,
    a: f32,
    w0: f32,
    w1: f32,
    sigma: f32,
}

/// ddpm.wgsl's `QSample`: one timestep per `per_seq` elements.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct QSampleParams {
    n: u32,
    per_seq: u32,
}

const SAMPLER_UPDATE: KernelDef = KernelDef {
    name: "sampler_update",
    files: &["rng.wgsl", "ddpm.wgsl"],
    entry: "sampler_update",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<UpdateParams>(),
};
const Q_SAMPLE: KernelDef = KernelDef {
    name: "q_sample",
    files: &["rng.wgsl", "ddpm.wgsl"],
    entry: "q_sample",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<QSampleParams>(),
};
pub(crate) const KERNELS: &[&KernelDef] = &[&SAMPLER_UPDATE, &Q_SAMPLE];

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

    /// [T, 8]: sqrt(abar), sqrt(1 - abar), b / sqrt(1 - abar), 1 / sqrt(a), sigma (fixed small), 0, 0, 0
    /// (the device reads the first two; the rest are the reverse step's, for the host).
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

    /// The schedule as a device tensor [T, 8] for [`Device::q_sample`].
    pub fn schedule_table(&self, s: &Schedule) -> Tensor {
        self.tensor(&[s.steps(), COLUMNS], &s.table())
    }

    /// One step of a sampler, every element-wise part of it in one pass:
    /// x' = a·x + w_0·p_0 + w_1·p_1 + sigma·z. The predictions p_k (noise or x_0; with two
    /// branches the conditional and unconditional ones of classifier-free guidance) come as one
    /// tensor [groups, branches, rows/groups, ..] — the layout of a forward pass that ran both
    /// branches as one batch, persons as groups — and x is [rows, ..]. z is drawn only when
    /// sigma ≠ 0, as [`Device::randn_rows`] draws it with the same `seeds` (one per row of x's
    /// leading axis, or one for all) and `u.stream`.
    pub fn sampler_update(&self, x: &Tensor, pred: &Tensor, branches: usize, groups: usize, up: Update, seeds: &Ids) -> Tensor {
        let _t = crate::trace::op("sampler_update");
        let n = x.numel();
        assert!(matches!(branches, 1 | 2), "sampler_update: {branches} prediction branches (1 or 2)");
        assert!(groups >= 1 && x.shape()[0].is_multiple_of(groups), "sampler_update: {groups} groups for x of shape {:?}", x.shape());
        assert_eq!(pred.numel(), branches * n, "sampler_update: prediction {:?} for {branches} branch(es) of x {:?}", pred.shape(), x.shape());
        let rows = seeds.len() / 2;
        assert!(rows >= 1 && n.is_multiple_of(rows), "sampler_update: {rows} seeds for x of shape {:?}", x.shape());
        let (per_row, per_group) = (n / rows, n / groups);
        let out = self.empty(x.shape());
        match self {
            Device::Cpu(_) => {
                let (xs, ps, sd) = (x.cpu(), pred.cpu(), seeds.cpu());
                let mut o = out.cpu_mut();
                // Chunks of elements, each cut where a noise row or a group ends.
                // Pieces of `cut` values never straddle a noise row or a group: a common divisor
                // of both lengths, at most 4096 so that even one interaction splits over cores.
                let common = gcd(per_row, per_group);
                let cut = (1..=common.min(4096)).rev().find(|d| common.is_multiple_of(*d)).unwrap_or(1);
                crate::cpu::par_units(&mut o, cut, crate::cpu::MIN_CHUNK, |at, chunk| {
                    let at = at * cut;
                    for (c, piece) in chunk.chunks_mut(cut).enumerate() {
                        let i = at + c * cut;
                        let (r, g) = (i / per_row, i / per_group);
                        // Element i of branch k: i + (g·(branches - 1) + k)·per_group.
                        let p0 = i + g * (branches - 1) * per_group;
                        let p1 = if branches == 2 { p0 + per_group } else { p0 };
                        let w1 = if branches == 2 { up.w[1] } else { 0.0 };
                        let x = &xs[i..i + piece.len()];
                        combine(piece, up.a, x, up.w[0], &ps[p0..p0 + piece.len()], w1, &ps[p1..p1 + piece.len()]);
                        if up.sigma != 0.0 {
                            let seed = sd[2 * r] as u64 | (sd[2 * r + 1] as u64) << 32;
                            add_noise(piece, up.sigma, i - r * per_row, up.stream, seed);
                        }
                    }
                });
            }
            Device::Gpu(g) => {
                if n > 0 {
                    let w = UpdateParams { n: u(n), per_row: u(per_row), per_group: u(per_group), branches: u(branches), stream: up.stream, a: up.a, w0: up.w[0], w1: if branches == 2 { up.w[1] } else { 0.0 }, sigma: up.sigma };
                    g.dispatch(&SAMPLER_UPDATE, &w, &[x.buf(), pred.buf(), seeds.buf(), out.buf()], groups_for(n, WG));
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

crate::cpu::vectorised! {
    /// out = a·x + w0·p0 + w1·p1.
    fn combine(out: &mut [f32], a: f32, x: &[f32], w0: f32, p0: &[f32], w1: f32, p1: &[f32]) {
        for (((o, &x), &p), &q) in out.iter_mut().zip(x).zip(p0).zip(p1) {
            *o = a * x + w0 * p + w1 * q;
        }
    }
}

crate::cpu::vectorised! {
    /// out += sigma·z for counters `at..` of [`normal_at`].
    fn add_noise(out: &mut [f32], sigma: f32, at: usize, stream: u32, seed: u64) {
        for (i, o) in out.iter_mut().enumerate() {
            *o += sigma * normal_at((at + i) as u32, stream, seed);
        }
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}
