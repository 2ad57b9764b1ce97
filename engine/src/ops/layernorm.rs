//! Layer norm over the last axis, with optional gain and bias.

use super::{f, u};
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{Device, Tensor};

const LAYERNORM: KernelDef = KernelDef {
    name: "layernorm",
    files: &["layernorm.wgsl"],
    entry: "layernorm",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
};
const LAYERNORM_BACKWARD_DX: KernelDef = KernelDef {
    name: "layernorm_backward_dx",
    files: &["layernorm.wgsl"],
    entry: "layernorm_backward_dx",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};
const LAYERNORM_BACKWARD_PARAMS: KernelDef = KernelDef {
    name: "layernorm_backward_params",
    files: &["layernorm.wgsl"],
    entry: "layernorm_backward_params",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
};
pub(crate) const KERNELS: &[&KernelDef] = &[&LAYERNORM, &LAYERNORM_BACKWARD_DX, &LAYERNORM_BACKWARD_PARAMS];

impl Device {
    /// Layer norm of `x` over its last axis; `affine` is (gain, bias), each [D].
    pub fn layer_norm(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>, eps: f32) -> Tensor {
        self.layer_norm_with_stats(x, affine, eps).0
    }

    /// Layer norm plus the per-row (mean, 1/std) as [rows, 2], which the backward pass reuses.
    pub fn layer_norm_with_stats(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>, eps: f32) -> (Tensor, Tensor) {
        let width = x.dim(-1);
        let rows = x.numel() / width.max(1);
        if let Some((g, b)) = affine {
            assert!(g.numel() == width && b.numel() == width, "layer_norm over {width}: gain {:?}, bias {:?}", g.shape(), b.shape());
        }
        let y = self.empty(x.shape());
        let stats = self.empty(&[rows, 2]);
        match self {
            Device::Cpu(_) => {
                let xs = x.cpu();
                let (mut ys, mut st) = (y.cpu_mut(), stats.cpu_mut());
                let gb = affine.map(|(g, b)| (g.cpu(), b.cpu()));
                for r in 0..rows {
                    let row = &xs[r * width..(r + 1) * width];
                    let mean = row.iter().map(|&v| v as f64).sum::<f64>() / width as f64;
                    let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / width as f64;
                    let rstd = 1.0 / (var + eps as f64).sqrt();
                    for j in 0..width {
                        let mut h = (row[j] as f64 - mean) * rstd;
                        if let Some((g, b)) = &gb {
                            h = h * g[j] as f64 + b[j] as f64;
                        }
                        ys[r * width + j] = h as f32;
                    }
                    st[2 * r] = mean as f32;
                    st[2 * r + 1] = rstd as f32;
                }
            }
            Device::Gpu(gpu) => {
                let (g, b) = match affine {
                    Some((g, b)) => (g.buf(), b.buf()),
                    None => (&gpu.dummy, &gpu.dummy),
                };
                gpu.dispatch(
                    &LAYERNORM,
                    &[u(rows), u(width), f(eps), affine.is_some() as u32],
                    &[x.buf(), g, b, y.buf(), stats.buf()],
                    groups_for(rows, WG),
                );
            }
        }
        (y, stats)
    }
}

impl Device {
    /// Gradients of layer norm: dx, and (dgain, dbias) when `gain` is given (the affine case).
    pub fn layer_norm_backward(&self, x: &Tensor, gain: Option<&Tensor>, stats: &Tensor, dy: &Tensor) -> (Tensor, Option<(Tensor, Tensor)>) {
        let width = x.dim(-1);
        let rows = x.numel() / width.max(1);
        assert_eq!(dy.shape(), x.shape(), "layer_norm_backward: dy {:?} vs x {:?}", dy.shape(), x.shape());
        let dx = self.empty(x.shape());
        let params = gain.map(|_| (self.empty(&[width]), self.empty(&[width])));
        match self {
            Device::Cpu(_) => {
                let (xs, st, ds) = (x.cpu(), stats.cpu(), dy.cpu());
                let g = gain.map(|g| g.cpu());
                let mut o = dx.cpu_mut();
                let (mut dg, mut db) = (vec![0f64; width], vec![0f64; width]);
                for r in 0..rows {
                    let (mean, rstd) = (st[2 * r] as f64, st[2 * r + 1] as f64);
                    let xh = |j: usize| (xs[r * width + j] as f64 - mean) * rstd;
                    let gy = |j: usize| ds[r * width + j] as f64 * g.as_ref().map_or(1.0, |g| g[j] as f64);
                    let m1 = (0..width).map(gy).sum::<f64>() / width as f64;
                    let m2 = (0..width).map(|j| gy(j) * xh(j)).sum::<f64>() / width as f64;
                    for j in 0..width {
                        o[r * width + j] = (rstd * (gy(j) - m1 - xh(j) * m2)) as f32;
                        dg[j] += ds[r * width + j] as f64 * xh(j);
                        db[j] += ds[r * width + j] as f64;
                    }
                }
                if let Some((pg, pb)) = &params {
                    pg.cpu_mut().iter_mut().zip(&dg).for_each(|(o, v)| *o = *v as f32);
                    pb.cpu_mut().iter_mut().zip(&db).for_each(|(o, v)| *o = *v as f32);
                }
            }
            Device::Gpu(gpu) => {
                let w = [u(rows), u(width), 0, gain.is_some() as u32];
                let g = gain.map(|g| g.buf()).unwrap_or(&gpu.dummy);
                gpu.dispatch(&LAYERNORM_BACKWARD_DX, &w, &[x.buf(), g, stats.buf(), dy.buf(), dx.buf()], groups_for(rows, WG));
                if let Some((pg, pb)) = &params {
                    gpu.dispatch(&LAYERNORM_BACKWARD_PARAMS, &w, &[x.buf(), stats.buf(), dy.buf(), pg.buf(), pb.buf()], groups_for(width, WG));
                }
            }
        }
        (dx, params)
    }
}
