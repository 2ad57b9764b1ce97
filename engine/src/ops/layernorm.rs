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
pub(crate) const KERNELS: &[&KernelDef] = &[&LAYERNORM];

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
