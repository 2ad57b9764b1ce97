//! Layer norm over the last axis, with optional gain and bias.

use super::{f, u};
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::cpu::par_units;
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
                let gb = affine.map(|(g, b)| (g.cpu(), b.cpu()));
                // (mean, 1/std) per row first, then the normalised rows, both in parallel.
                par_units(&mut stats.cpu_mut(), 2, |r0, st| {
                    for (r, pair) in st.chunks_mut(2).enumerate() {
                        let row = &xs[(r0 + r) * width..(r0 + r + 1) * width];
                        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / width as f64;
                        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / width as f64;
                        pair[0] = mean as f32;
                        pair[1] = (1.0 / (var + eps as f64).sqrt()) as f32;
                    }
                });
                let st = stats.cpu();
                par_units(&mut y.cpu_mut(), width, |r0, ys| {
                    for (r, out) in ys.chunks_mut(width.max(1)).enumerate() {
                        let (mean, rstd) = (st[2 * (r0 + r)] as f64, st[2 * (r0 + r) + 1] as f64);
                        let row = &xs[(r0 + r) * width..];
                        for j in 0..width {
                            let mut h = (row[j] as f64 - mean) * rstd;
                            if let Some((g, b)) = &gb {
                                h = h * g[j] as f64 + b[j] as f64;
                            }
                            out[j] = h as f32;
                        }
                    }
                });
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
                let xh = |r: usize, j: usize| (xs[r * width + j] as f64 - st[2 * r] as f64) * st[2 * r + 1] as f64;
                par_units(&mut dx.cpu_mut(), width, |r0, o| {
                    for (k, out) in o.chunks_mut(width.max(1)).enumerate() {
                        let r = r0 + k;
                        let gy = |j: usize| ds[r * width + j] as f64 * g.as_ref().map_or(1.0, |g| g[j] as f64);
                        let m1 = (0..width).map(gy).sum::<f64>() / width as f64;
                        let m2 = (0..width).map(|j| gy(j) * xh(r, j)).sum::<f64>() / width as f64;
                        let rstd = st[2 * r + 1] as f64;
                        for (j, v) in out.iter_mut().enumerate() {
                            *v = (rstd * (gy(j) - m1 - xh(r, j) * m2)) as f32;
                        }
                    }
                });
                let (mut dg, mut db) = (vec![0f64; width], vec![0f64; width]);
                if params.is_some() {
                    for r in 0..rows {
                        for j in 0..width {
                            dg[j] += ds[r * width + j] as f64 * xh(r, j);
                            db[j] += ds[r * width + j] as f64;
                        }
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
