//! Sum and mean over an axis, and softmax over the last axis. The CPU side accumulates in f64.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{axis, Device, Tensor};

/// reduce.wgsl's `Reduce`: [outer, n, inner] summed (or averaged) over n; total = outer · inner.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ReduceParams {
    total: u32,
    n: u32,
    inner: u32,
    mean: u32,
}

/// reduce.wgsl's `Rows`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RowsParams {
    rows: u32,
    width: u32,
}

const REDUCE_AXIS: KernelDef = KernelDef {
    name: "reduce_axis",
    files: &["reduce.wgsl"],
    entry: "reduce_axis",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<ReduceParams>(),
};
const SOFTMAX_ROWS: KernelDef = KernelDef {
    name: "softmax_rows",
    files: &["reduce.wgsl"],
    entry: "softmax_rows",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<RowsParams>(),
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
                reduce_cpu(&x.cpu(), outer, n, inner, mean, &mut out.cpu_mut());
            }
            Device::Gpu(g) => {
                let total = outer * inner;
                g.dispatch(&REDUCE_AXIS, &ReduceParams { total: u(total), n: u(n), inner: u(inner), mean: mean as u32 }, &[x.buf(), out.buf()], groups_for(total, WG));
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
            Device::Gpu(g) => g.dispatch(&SOFTMAX_ROWS, &RowsParams { rows: u(rows), width: u(width) }, &[x.buf(), out.buf()], groups_for(rows, WG)),
        }
        out
    }
}

/// out[a, i] = Σ_j x[a, j, i] (or the mean), in f64: in parallel over `a` when there are
/// enough of them, else over stretches of `j` whose partial sums are then added.
fn reduce_cpu(xs: &[f32], outer: usize, n: usize, inner: usize, mean: bool, o: &mut [f32]) {
    let inner = inner.max(1);
    let scale = if mean { 1.0 / n as f64 } else { 1.0 };
    let parts = crate::cpu::cores() * 2;
    let finish = |orow: &mut [f32], acc: &[f64]| orow.iter_mut().zip(acc).for_each(|(o, s)| *o = (s * scale) as f32);
    if outer * n * inner < 1 << 16 || outer >= parts {
        let per = outer.div_ceil(parts).max(1);
        let rows = |c: usize, oc: &mut [f32]| {
            let mut acc = vec![0f64; inner];
            for (k, orow) in oc.chunks_mut(inner).enumerate() {
                let a = c * per + k;
                acc.fill(0.0);
                sum_rows(&xs[a * n * inner..(a + 1) * n * inner], &mut acc);
                finish(orow, &acc);
            }
        };
        if outer * n * inner < 1 << 16 {
            rows(0, o);
        } else {
            crate::cpu::for_chunks(o, per * inner, rows);
        }
        return;
    }
    let per = n.div_ceil(parts).max(1);
    for (a, orow) in o.chunks_mut(inner).enumerate() {
        let block = &xs[a * n * inner..(a + 1) * n * inner];
        // Partial sums kept per part and added in order, so that results do not depend on timing.
        let chunks = n.div_ceil(per);
        let partial: Vec<std::sync::Mutex<Vec<f64>>> = (0..chunks).map(|_| Default::default()).collect();
        crate::cpu::parallel(chunks, |c| {
            let mut acc = vec![0f64; inner];
            sum_rows(&block[c * per * inner..((c + 1) * per).min(n) * inner], &mut acc);
            *partial[c].lock().unwrap() = acc;
        });
        let mut total = vec![0f64; inner];
        for p in partial {
            total.iter_mut().zip(p.into_inner().unwrap()).for_each(|(t, x)| *t += x);
        }
        finish(orow, &total);
    }
}

crate::cpu::vectorised! {
    /// acc[i] += Σ rows[r][i] over the rows of acc.len() values (whole rows added in order);
    /// a single row per output (acc of one value) is summed with eight running sums.
    fn sum_rows(rows: &[f32], acc: &mut [f64]) {
        if acc.len() == 1 {
            let mut lanes = [0f64; 8];
            let c = rows.chunks_exact(8);
            let tail: f64 = c.remainder().iter().map(|&v| v as f64).sum();
            for x in c {
                for i in 0..8 {
                    lanes[i] += x[i] as f64;
                }
            }
            acc[0] += lanes.iter().sum::<f64>() + tail;
            return;
        }
        for row in rows.chunks(acc.len()) {
            acc.iter_mut().zip(row).for_each(|(s, &x)| *s += x as f64);
        }
    }
}
