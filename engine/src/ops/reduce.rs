//! Sum and mean over an axis, and softmax over the last axis. The CPU side accumulates in f64.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{axis, Device, Tensor};

const REDUCE_AXIS: KernelDef = KernelDef {
    name: "reduce_axis",
    files: &["reduce.wgsl"],
    entry: "reduce_axis",
    buffers: &[Access::Read, Access::ReadWrite],
};
const SOFTMAX_ROWS: KernelDef = KernelDef {
    name: "softmax_rows",
    files: &["reduce.wgsl"],
    entry: "softmax_rows",
    buffers: &[Access::Read, Access::ReadWrite],
};
pub(crate) const KERNELS: &[&KernelDef] = &[&REDUCE_AXIS, &SOFTMAX_ROWS];

impl Device {
    /// Sum over axis `ax`, which is kept with size 1.
    pub fn sum(&self, x: &Tensor, ax: isize) -> Tensor {
        self.reduce(x, ax, false)
    }

    /// Mean over axis `ax`, which is kept with size 1.
    pub fn mean(&self, x: &Tensor, ax: isize) -> Tensor {
        self.reduce(x, ax, true)
    }

    fn reduce(&self, x: &Tensor, ax: isize, mean: bool) -> Tensor {
        let _t = crate::trace::op(if mean { "mean" } else { "sum" });
        let ax = axis(ax, x.rank());
        let shape = x.shape();
        let (outer, n, inner) = (shape[..ax].iter().product::<usize>(), shape[ax], shape[ax + 1..].iter().product::<usize>());
        let mut out_shape = shape.to_vec();
        out_shape[ax] = 1;
        let out = self.empty(&out_shape);
        match self {
            Device::Cpu(_) => {
                let xs = x.cpu();
                let mut o = out.cpu_mut();
                // Rows of `inner` values are added whole, so memory is read in order.
                let mut acc = vec![0f64; inner];
                for a in 0..outer {
                    acc.fill(0.0);
                    for row in xs[a * n * inner..(a + 1) * n * inner].chunks(inner.max(1)) {
                        acc.iter_mut().zip(row).for_each(|(s, &x)| *s += x as f64);
                    }
                    for (i, s) in acc.iter().enumerate() {
                        o[a * inner + i] = if mean { s / n as f64 } else { *s } as f32;
                    }
                }
            }
            Device::Gpu(g) => {
                let total = outer * inner;
                g.dispatch(&REDUCE_AXIS, &[u(total), u(n), u(inner), mean as u32], &[x.buf(), out.buf()], groups_for(total, WG));
            }
        }
        out
    }

    /// Softmax over the last axis.
    pub fn softmax(&self, x: &Tensor) -> Tensor {
        let _t = crate::trace::op("softmax");
        let width = x.dim(-1);
        let rows = x.numel() / width.max(1);
        let out = self.empty(x.shape());
        match self {
            Device::Cpu(_) => {
                let xs = x.cpu();
                let mut o = out.cpu_mut();
                for r in 0..rows {
                    let row = &xs[r * width..(r + 1) * width];
                    let m = row.iter().fold(f32::MIN, |a, &b| a.max(b)) as f64;
                    let s: f64 = row.iter().map(|&v| (v as f64 - m).exp()).sum();
                    for j in 0..width {
                        o[r * width + j] = ((row[j] as f64 - m).exp() / s) as f32;
                    }
                }
            }
            Device::Gpu(g) => g.dispatch(&SOFTMAX_ROWS, &[u(rows), u(width)], &[x.buf(), out.buf()], groups_for(rows, WG)),
        }
        out
    }
}
