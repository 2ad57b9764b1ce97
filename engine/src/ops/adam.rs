//! The optimizer's kernels: per-gradient sums of squares, the global-norm clip factor and the
//! in-place AdamW update, all on the device so a training step needs no read-back; and the
//! running average of the weights that sampling uses.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{Device, Tensor};

/// adam.wgsl's `SumSq`: x's sum of squares into acc[slot].
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SumSqParams {
    n: u32,
    slot: u32,
}

/// adam.wgsl's `Clip`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ClipParams {
    count: u32,
    max_norm: f32,
}

/// adam.wgsl's `Adam`: one step's hyper-parameters, the clip factor at acc[factor_slot].
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamParams {
    n: u32,
    factor_slot: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    bc1: f32,
    bc2: f32,
}

/// adam.wgsl's `Ema`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EmaParams {
    n: u32,
    decay: f32,
}

const SUMSQ_PARTIAL: KernelDef =
    KernelDef { name: "sumsq_partial", files: &["adam.wgsl"], entry: "sumsq_partial", buffers: &[Access::Read, Access::ReadWrite], params: size_of::<SumSqParams>() };
const CLIP_FACTOR: KernelDef = KernelDef { name: "clip_factor", files: &["adam.wgsl"], entry: "clip_factor", buffers: &[Access::ReadWrite], params: size_of::<ClipParams>() };
const ADAMW: KernelDef = KernelDef {
    name: "adamw",
    files: &["adam.wgsl"],
    entry: "adamw",
    buffers: &[Access::ReadWrite, Access::ReadWrite, Access::ReadWrite, Access::Read, Access::Read],
    params: size_of::<AdamParams>(),
};
const EMA: KernelDef = KernelDef { name: "ema", files: &["adam.wgsl"], entry: "ema", buffers: &[Access::ReadWrite, Access::Read], params: size_of::<EmaParams>() };
pub(crate) const KERNELS: &[&KernelDef] = &[&SUMSQ_PARTIAL, &CLIP_FACTOR, &ADAMW, &EMA];

/// AdamW hyper-parameters of one step (bias corrections already for this step).
#[derive(Clone, Copy, Debug)]
pub struct AdamStep {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// 1 - beta1^t and 1 - beta2^t.
    pub bc1: f32,
    pub bc2: f32,
}

impl Device {
    /// acc[slot] = sum of x².
    pub fn sumsq_into(&self, x: &Tensor, acc: &Tensor, slot: usize) {
        let _t = crate::trace::op("sumsq_into");
        match self {
            Device::Cpu(_) => {
                let s = sumsq_f64(&x.cpu());
                acc.cpu_mut()[slot] = s as f32;
            }
            Device::Gpu(g) => g.dispatch(&SUMSQ_PARTIAL, &SumSqParams { n: u(x.numel()), slot: u(slot) }, &[x.buf(), acc.buf()], [1, 1, 1]),
        }
    }

    /// acc[count] = min(1, max_norm / (norm + 1e-6)) (1 when max_norm is 0) and
    /// acc[count + 1] = norm, the global norm sqrt(sum of acc[0..count]).
    pub fn clip_factor(&self, acc: &Tensor, count: usize, max_norm: f32) {
        let _t = crate::trace::op("clip_factor");
        match self {
            Device::Cpu(_) => {
                let mut a = acc.cpu_mut();
                let norm = a[..count].iter().map(|&v| v as f64).sum::<f64>().sqrt();
                a[count] = if max_norm > 0.0 { (max_norm as f64 / (norm + 1e-6)).min(1.0) as f32 } else { 1.0 };
                a[count + 1] = norm as f32;
            }
            Device::Gpu(g) => g.dispatch(&CLIP_FACTOR, &ClipParams { count: u(count), max_norm }, &[acc.buf()], [1, 1, 1]),
        }
    }

    /// In place: g' = grad * acc[factor_slot]; m, v moments; p -= lr (m̂ / (sqrt(v̂) + eps) + wd p).
    #[allow(clippy::too_many_arguments)]
    pub fn adamw_update(&self, p: &Tensor, m: &Tensor, v: &Tensor, grad: &Tensor, acc: &Tensor, factor_slot: usize, s: &AdamStep) {
        let _t = crate::trace::op("adamw_update");
        assert!(p.numel() == grad.numel() && m.numel() == p.numel() && v.numel() == p.numel(), "adamw: sizes differ for {:?}", p.shape());
        match self {
            Device::Cpu(_) => {
                let factor = acc.cpu()[factor_slot];
                let (mut ps, mut ms, mut vs, gs) = (p.cpu_mut(), m.cpu_mut(), v.cpu_mut(), grad.cpu());
                const CHUNK: usize = 1 << 15;
                if ps.len() <= CHUNK {
                    adamw_rows(&mut ps, &mut ms, &mut vs, &gs, factor, s);
                } else {
                    crate::cpu::for_chunks3(&mut ps, CHUNK, &mut ms, CHUNK, &mut vs, CHUNK, |i, p, m, v| adamw_rows(p, m, v, &gs[i * CHUNK..i * CHUNK + p.len()], factor, s));
                }
            }
            Device::Gpu(g) => {
                let w = AdamParams {
                    n: u(p.numel()),
                    factor_slot: u(factor_slot),
                    lr: s.lr,
                    beta1: s.beta1,
                    beta2: s.beta2,
                    eps: s.eps,
                    weight_decay: s.weight_decay,
                    bc1: s.bc1,
                    bc2: s.bc2,
                };
                g.dispatch(&ADAMW, &w, &[p.buf(), m.buf(), v.buf(), grad.buf(), acc.buf()], groups_for(p.numel(), WG));
            }
        }
    }
}

impl Device {
    /// In place: avg = decay avg + (1 - decay) p.
    pub fn ema_update(&self, avg: &Tensor, p: &Tensor, decay: f32) {
        let _t = crate::trace::op("ema_update");
        assert_eq!(avg.numel(), p.numel(), "ema: sizes differ for {:?}", p.shape());
        match self {
            Device::Cpu(_) => ema_rows(&mut avg.cpu_mut(), &p.cpu(), decay),
            Device::Gpu(g) => g.dispatch(&EMA, &EmaParams { n: u(p.numel()), decay }, &[avg.buf(), p.buf()], groups_for(p.numel(), WG)),
        }
    }
}

crate::cpu::vectorised! {
    /// One stretch of the running average.
    fn ema_rows(avg: &mut [f32], p: &[f32], decay: f32) {
        for (a, &x) in avg.iter_mut().zip(p) {
            *a = decay * *a + (1.0 - decay) * x;
        }
    }
}

crate::cpu::vectorised! {
    /// Σ x² with f64 running sums, eight of them so that the loop vectorises.
    fn sumsq_f64(x: &[f32]) -> f64 {
        let mut acc = [0f64; 8];
        let c = x.chunks_exact(8);
        let tail: f64 = c.remainder().iter().map(|&v| v as f64 * v as f64).sum();
        for x in c {
            for i in 0..8 {
                acc[i] += x[i] as f64 * x[i] as f64;
            }
        }
        acc.iter().sum::<f64>() + tail
    }
}

crate::cpu::vectorised! {
    /// The AdamW update of one stretch of a parameter, its moments and its gradient.
    fn adamw_rows(ps: &mut [f32], ms: &mut [f32], vs: &mut [f32], gs: &[f32], factor: f32, s: &AdamStep) {
        for (((p, m), v), &g) in ps.iter_mut().zip(ms.iter_mut()).zip(vs.iter_mut()).zip(gs) {
            let g = g * factor;
            *m = s.beta1 * *m + (1.0 - s.beta1) * g;
            *v = s.beta2 * *v + (1.0 - s.beta2) * g * g;
            let update = (*m / s.bc1) / ((*v / s.bc2).sqrt() + s.eps);
            *p -= s.lr * (update + s.weight_decay * *p);
        }
    }
}
