//! Layer norm over the last axis, with optional gain and bias.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::cpu::{dot, for_chunks, par_units2, sum, sum_sq_dev, vectorised, MIN_CHUNK};
use crate::{Device, Tensor};

/// layernorm.wgsl's `Params` (eps unused backward; `affine`: gain and bias given).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayerNormParams {
    rows: u32,
    width: u32,
    eps: f32,
    affine: u32,
}
const PARAMS: usize = size_of::<LayerNormParams>();

const LAYERNORM: KernelDef = KernelDef {
    name: "layernorm",
    files: &["layernorm.wgsl"],
    entry: "layernorm",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
};
const LAYERNORM_BACKWARD_DX: KernelDef = KernelDef {
    name: "layernorm_backward_dx",
    files: &["layernorm.wgsl"],
    entry: "layernorm_backward_dx",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
const LAYERNORM_BACKWARD_PARAMS: KernelDef = KernelDef {
    name: "layernorm_backward_params",
    files: &["layernorm.wgsl"],
    entry: "layernorm_backward_params",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
};
pub(crate) const KERNELS: &[&KernelDef] = &[&LAYERNORM, &LAYERNORM_BACKWARD_DX, &LAYERNORM_BACKWARD_PARAMS];

impl Device {
    /// Layer norm of `x` over its last axis; `affine` is (gain, bias), each [D].
    pub fn layer_norm(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>, eps: f32) -> Tensor {
        self.layer_norm_with_stats(x, affine, eps).0
    }

    /// Layer norm plus the per-row (mean, 1/std) as [rows, 2], which the backward pass reuses.
    pub fn layer_norm_with_stats(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>, eps: f32) -> (Tensor, Tensor) {
        let _t = crate::trace::op("layer_norm_with_stats");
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
                let (mut ys, mut st) = (y.cpu_mut(), stats.cpu_mut());
                let gb = gb.as_ref().map(|(g, b)| (&g[..], &b[..]));
                par_units2(&mut ys, width, &mut st, 2, crate::cpu::MIN_CHUNK_SLOW, |r0, out, pairs| layer_norm_rows(&xs[r0 * width..], gb, eps, out, pairs));
            }
            Device::Gpu(gpu) => {
                let (g, b) = match affine {
                    Some((g, b)) => (g.buf(), b.buf()),
                    None => (&gpu.dummy, &gpu.dummy),
                };
                gpu.dispatch(
                    &LAYERNORM,
                    &LayerNormParams { rows: u(rows), width: u(width), eps, affine: affine.is_some() as u32 },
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
        let _t = crate::trace::op("layer_norm_backward");
        let width = x.dim(-1);
        let rows = x.numel() / width.max(1);
        assert_eq!(dy.shape(), x.shape(), "layer_norm_backward: dy {:?} vs x {:?}", dy.shape(), x.shape());
        let dx = self.empty(x.shape());
        let params = gain.map(|_| (self.empty(&[width]), self.empty(&[width])));
        match self {
            Device::Cpu(_) => {
                let (xs, st, ds) = (x.cpu(), stats.cpu(), dy.cpu());
                let g = gain.map(|g| g.cpu());
                // (dgain, dbias) summed per chunk of rows, then over chunks in order (so that
                // results do not depend on timing).
                let chunk_rows = MIN_CHUNK.div_ceil(width.max(1)).max(1);
                let partial: Vec<std::sync::Mutex<Vec<f32>>> = (0..rows.div_ceil(chunk_rows)).map(|_| Default::default()).collect();
                let want_params = params.is_some();
                let g = g.as_ref().map(|g| &g[..]);
                for_chunks(&mut dx.cpu_mut(), chunk_rows * width, |c, o| {
                    let r0 = c * chunk_rows;
                    let n = o.len() / width.max(1);
                    *partial[c].lock().unwrap() = layer_norm_backward_rows(&xs[r0 * width..], g, &st[2 * r0..2 * (r0 + n)], &ds[r0 * width..], want_params, o);
                });
                let mut sums = vec![0f64; 2 * width];
                if want_params {
                    for p in partial {
                        sums.iter_mut().zip(p.into_inner().unwrap()).for_each(|(s, x)| *s += x as f64);
                    }
                }
                if let Some((pg, pb)) = &params {
                    pg.cpu_mut().iter_mut().zip(&sums[..width]).for_each(|(o, v)| *o = *v as f32);
                    pb.cpu_mut().iter_mut().zip(&sums[width..]).for_each(|(o, v)| *o = *v as f32);
                }
            }
            Device::Gpu(gpu) => {
                let w = LayerNormParams { rows: u(rows), width: u(width), eps: 0.0, affine: gain.is_some() as u32 };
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

/// A row's mean and 1/std (the fused layer norm + stylization computes them the same way).
#[inline(always)]
pub(crate) fn mean_rstd(row: &[f32], eps: f32) -> (f32, f32) {
    let width = row.len() as f32;
    let mean = sum(row) / width;
    (mean, 1.0 / (sum_sq_dev(row, mean) / width + eps).sqrt())
}

/// Rows whose statistics [`group_stats`] computes side by side.
pub(crate) const STAT_ROWS: usize = 4;

/// (mean, 1/std) of the next rows of `xs` (rows `width` wide): of four where there are, else of
/// one; returns them and the count. The same operations as [`mean_rstd`] per row, so the same
/// values, but four rows side by side: a row's two sums are chains of dependent adds (8 vector
/// adds, then 15 scalar ones across the lanes), and one row after another left the adders idle
/// (a plain layer norm of a row of 128 took 35 ns, one with stylization 86 ns, on the AMD EPYC
/// with AVX-512). A plain function rather than one taking a closure: the closure was compiled
/// apart, without the caller's vector features.
#[inline(always)]
pub(crate) fn group_stats(xs: &[f32], width: usize, eps: f32) -> ([(f32, f32); STAT_ROWS], usize) {
    if xs.len() < STAT_ROWS * width {
        return ([mean_rstd(&xs[..width], eps); STAT_ROWS], 1);
    }
    let (whole, n) = (width / 16 * 16, width as f32);
    let (r0, r1, r2, r3) = (&xs[..width], &xs[width..2 * width], &xs[2 * width..3 * width], &xs[3 * width..4 * width]);
    // Σ x over 16 running sums per row, as `sum` adds them (four named arrays: an array of
    // them kept the loop in 4-lane vectors).
    let (mut a0, mut a1, mut a2, mut a3) = ([0f32; 16], [0f32; 16], [0f32; 16], [0f32; 16]);
    for c in (0..whole).step_by(16) {
        let (x0, x1, x2, x3) = (&r0[c..c + 16], &r1[c..c + 16], &r2[c..c + 16], &r3[c..c + 16]);
        for i in 0..16 {
            a0[i] += x0[i];
            a1[i] += x1[i];
            a2[i] += x2[i];
            a3[i] += x3[i];
        }
    }
    let mean = |a: &[f32; 16], r: &[f32]| (a.iter().sum::<f32>() + r[whole..].iter().sum::<f32>()) / n;
    let (m0, m1, m2, m3) = (mean(&a0, r0), mean(&a1, r1), mean(&a2, r2), mean(&a3, r3));
    // Σ (x - mean)² likewise, as `sum_sq_dev` adds them.
    let (mut a0, mut a1, mut a2, mut a3) = ([0f32; 16], [0f32; 16], [0f32; 16], [0f32; 16]);
    for c in (0..whole).step_by(16) {
        let (x0, x1, x2, x3) = (&r0[c..c + 16], &r1[c..c + 16], &r2[c..c + 16], &r3[c..c + 16]);
        for i in 0..16 {
            a0[i] += (x0[i] - m0) * (x0[i] - m0);
            a1[i] += (x1[i] - m1) * (x1[i] - m1);
            a2[i] += (x2[i] - m2) * (x2[i] - m2);
            a3[i] += (x3[i] - m3) * (x3[i] - m3);
        }
    }
    let rstd = |a: &[f32; 16], r: &[f32], m: f32| {
        let tail: f32 = r[whole..].iter().map(|&x| (x - m) * (x - m)).sum();
        1.0 / ((a.iter().sum::<f32>() + tail) / n + eps).sqrt()
    };
    let stats = [(m0, rstd(&a0, r0, m0)), (m1, rstd(&a1, r1, m1)), (m2, rstd(&a2, r2, m2)), (m3, rstd(&a3, r3, m3))];
    (stats, STAT_ROWS)
}

vectorised! {
    /// Normalised rows of `xs` into `out` and their (mean, 1/std) into `stats`.
    pub(crate) fn layer_norm_rows(xs: &[f32], affine: Option<(&[f32], &[f32])>, eps: f32, out: &mut [f32], stats: &mut [f32]) {
        let width = out.len() / (stats.len() / 2).max(1);
        let mut r = 0;
        while r < stats.len() / 2 {
            let (group, n) = group_stats(&xs[r * width..out.len()], width, eps);
            for (r, &(mean, rstd)) in (r..r + n).zip(&group) {
                (stats[2 * r], stats[2 * r + 1]) = (mean, rstd);
                let (o, row) = (&mut out[r * width..(r + 1) * width], &xs[r * width..(r + 1) * width]);
                match affine {
                    Some((g, b)) => o.iter_mut().zip(row).zip(g.iter().zip(b)).for_each(|((o, &v), (&g, &b))| *o = (v - mean) * rstd * g + b),
                    None => o.iter_mut().zip(row).for_each(|(o, &v)| *o = (v - mean) * rstd),
                }
            }
            r += n;
        }
    }
}

vectorised! {
    /// dx for the rows of `o`; with `want_params` also returns these rows' (dgain, dbias) sums,
    /// [2 · width].
    fn layer_norm_backward_rows(xs: &[f32], gain: Option<&[f32]>, stats: &[f32], ds: &[f32], want_params: bool, o: &mut [f32]) -> Vec<f32> {
        let width = o.len() / (stats.len() / 2).max(1);
        let (mut xh, mut gy) = (vec![0f32; width], vec![0f32; width]);
        let mut part = vec![0f32; if want_params { 2 * width } else { 0 }];
        for (r, out) in o.chunks_mut(width.max(1)).enumerate() {
            let (mean, rstd) = (stats[2 * r], stats[2 * r + 1]);
            let (xr, dr) = (&xs[r * width..(r + 1) * width], &ds[r * width..(r + 1) * width]);
            xh.iter_mut().zip(xr).for_each(|(h, &v)| *h = (v - mean) * rstd);
            match gain {
                Some(g) => gy.iter_mut().zip(dr).zip(g).for_each(|((o, &d), &g)| *o = d * g),
                None => gy.copy_from_slice(dr),
            }
            let m1 = sum(&gy) / width as f32;
            let m2 = dot(&gy, &xh) / width as f32;
            out.iter_mut().zip(gy.iter().zip(&xh)).for_each(|(o, (&gy, &xh))| *o = rstd * (gy - m1 - xh * m2));
            if want_params {
                let (pg, pb) = part.split_at_mut(width);
                pg.iter_mut().zip(dr.iter().zip(&xh)).for_each(|(a, (&d, &h))| *a += d * h);
                pb.iter_mut().zip(dr).for_each(|(a, &d)| *a += d);
            }
        }
        part
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Four rows side by side give each row's statistics bit for bit as one row alone does (the
    /// fused products' layer norm and the layer norm op must agree), at widths with and without
    /// a tail past whole 16s, and for the single rows after the last four.
    #[test]
    fn group_stats_equal_each_rows_own() {
        let mut rand = crate::cpu::simd::testing::rand(3);
        for width in [128usize, 263, 20, 16, 7] {
            for rows in [4usize, 6, 1] {
                let xs: Vec<f32> = (0..rows * width).map(|_| 3.0 * rand() + 0.5).collect();
                let mut r = 0;
                while r < rows {
                    let (group, n) = group_stats(&xs[r * width..], width, 1e-5);
                    assert_eq!(n, if rows - r >= STAT_ROWS { STAT_ROWS } else { 1 });
                    for (i, &(mean, rstd)) in group[..n].iter().enumerate() {
                        let want = mean_rstd(&xs[(r + i) * width..(r + i + 1) * width], 1e-5);
                        assert!(mean.to_bits() == want.0.to_bits() && rstd.to_bits() == want.1.to_bits(), "width {width}, row {}: {:?} against {want:?}", r + i, (mean, rstd));
                    }
                    r += n;
                }
            }
        }
    }
}
