//! The stylization of a sub-layer fused into one op: SiLU(y · scale + shift) with a scale and
//! shift per sequence. As separate ops it is a broadcast multiply, a broadcast add and a SiLU
//! forward, and five passes backward; fused, one pass each way (plus the per-sequence sums).

use super::u;
use super::layernorm::group_stats;
use crate::cpu::vectorised;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{Device, Tensor};

/// modulate.wgsl's `Dims`: n items over sequences of `len` positions of `width` values.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DimsParams {
    n: u32,
    len: u32,
    width: u32,
}
const PARAMS: usize = size_of::<DimsParams>();

const FORWARD: KernelDef = KernelDef {
    name: "scale_shift_silu",
    files: &["modulate.wgsl"],
    entry: "scale_shift_silu",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
const BACKWARD_INPUT: KernelDef = KernelDef {
    name: "scale_shift_silu_backward_input",
    files: &["modulate.wgsl"],
    entry: "scale_shift_silu_backward_input",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
const BACKWARD_PARAMS: KernelDef = KernelDef {
    name: "scale_shift_silu_backward_params",
    files: &["modulate.wgsl"],
    entry: "scale_shift_silu_backward_params",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
};
pub(crate) const KERNELS: &[&KernelDef] = &[&FORWARD, &BACKWARD_INPUT, &BACKWARD_PARAMS];

/// (sequences, positions, width) of y [S, L, D] with scale and shift of S·D values.
fn dims(y: &Tensor, scale: &Tensor, shift: &Tensor) -> (usize, usize, usize) {
    assert_eq!(y.rank(), 3, "scale_shift_silu: y must be [S, L, D], got {:?}", y.shape());
    let (s, l, d) = (y.shape()[0], y.shape()[1], y.shape()[2]);
    assert!(scale.numel() == s * d && shift.numel() == s * d, "scale_shift_silu: y {:?} needs scale and shift of [{s}, {d}], got {:?} and {:?}", y.shape(), scale.shape(), shift.shape());
    (s, l, d)
}

impl Device {
    /// SiLU(y · scale + shift) for y [S, L, D] and scale, shift [S, D] (or [S, 1, D]).
    pub fn scale_shift_silu(&self, y: &Tensor, scale: &Tensor, shift: &Tensor) -> Tensor {
        let _t = crate::trace::op("scale_shift_silu");
        let (_, l, d) = dims(y, scale, shift);
        let out = self.empty(y.shape());
        match self {
            Device::Cpu(_) => {
                let (ys, sc, sh) = (y.cpu(), scale.cpu(), shift.cpu());
                crate::cpu::par_units(&mut out.cpu_mut(), l * d, crate::cpu::MIN_CHUNK_SLOW, |s0, o| {
                    for (k, seq) in o.chunks_mut((l * d).max(1)).enumerate() {
                        let s = s0 + k;
                        forward_seq(&ys[s * l * d..], &sc[s * d..(s + 1) * d], &sh[s * d..(s + 1) * d], seq);
                    }
                });
            }
            Device::Gpu(g) => {
                let n = y.numel();
                g.dispatch(&FORWARD, &DimsParams { n: u(n), len: u(l), width: u(d) }, &[y.buf(), scale.buf(), shift.buf(), out.buf()], groups_for(n, WG));
            }
        }
        out
    }

    /// SiLU(LN(x) · scale + shift) for x [S, L, D]: layer norm over D (with its optional
    /// affine, as [`Device::layer_norm_with_stats`]) then [`Device::scale_shift_silu`], for a
    /// forward pass that keeps neither the normalised x nor its statistics (sampling). One pass
    /// over x on the CPU, the same values as the two ops; the two ops' dispatches on a GPU.
    pub fn layer_norm_scale_shift_silu(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>, eps: f32, scale: &Tensor, shift: &Tensor) -> Tensor {
        let Device::Cpu(_) = self else {
            return self.scale_shift_silu(&self.layer_norm_with_stats(x, affine, eps).0, scale, shift);
        };
        let _t = crate::trace::op("layer_norm_scale_shift_silu");
        let (_, l, d) = dims(x, scale, shift);
        if let Some((g, b)) = affine {
            assert!(g.numel() == d && b.numel() == d, "layer_norm over {d}: gain {:?}, bias {:?}", g.shape(), b.shape());
        }
        let out = self.empty(x.shape());
        let (xs, sc, sh) = (x.cpu(), scale.cpu(), shift.cpu());
        let gb = affine.map(|(g, b)| (g.cpu(), b.cpu()));
        let gb = gb.as_ref().map(|(g, b)| (&g[..], &b[..]));
        crate::cpu::par_units(&mut out.cpu_mut(), l * d, crate::cpu::MIN_CHUNK_SLOW, |s0, o| {
            for (k, seq) in o.chunks_mut((l * d).max(1)).enumerate() {
                let s = s0 + k;
                normalised_forward_seq(&xs[s * l * d..(s + 1) * l * d], gb, eps, &sc[s * d..(s + 1) * d], &sh[s * d..(s + 1) * d], seq);
            }
        });
        out
    }

    /// Gradients (dy, dscale, dshift) of [`Device::scale_shift_silu`] from the output's `dout`;
    /// dscale and dshift take the shape of scale and shift.
    pub fn scale_shift_silu_backward(&self, y: &Tensor, scale: &Tensor, shift: &Tensor, dout: &Tensor) -> (Tensor, Tensor, Tensor) {
        let _t = crate::trace::op("scale_shift_silu_backward");
        let (s, l, d) = dims(y, scale, shift);
        assert_eq!(dout.shape(), y.shape(), "scale_shift_silu_backward: dout {:?} vs y {:?}", dout.shape(), y.shape());
        let (dy, dscale, dshift) = (self.empty(y.shape()), self.empty(scale.shape()), self.empty(shift.shape()));
        match self {
            Device::Cpu(_) => {
                let (ys, sc, sh, gs) = (y.cpu(), scale.cpu(), shift.cpu(), dout.cpu());
                let (mut dys, mut dsc, mut dsh) = (dy.cpu_mut(), dscale.cpu_mut(), dshift.cpu_mut());
                crate::cpu::for_chunks3(&mut dys, l * d, &mut dsc, d, &mut dsh, d, |i, dy, dsc, dsh| {
                    let at = i * l * d;
                    backward_seq(&ys[at..at + l * d], &sc[i * d..(i + 1) * d], &sh[i * d..(i + 1) * d], &gs[at..at + l * d], dy, dsc, dsh);
                });
            }
            Device::Gpu(g) => {
                let n = y.numel();
                let ins = [y.buf(), scale.buf(), shift.buf(), dout.buf()];
                g.dispatch(&BACKWARD_INPUT, &DimsParams { n: u(n), len: u(l), width: u(d) }, &[&ins[..], &[dy.buf()]].concat(), groups_for(n, WG));
                g.dispatch(&BACKWARD_PARAMS, &DimsParams { n: u(s * d), len: u(l), width: u(d) }, &[&ins[..], &[dscale.buf(), dshift.buf()]].concat(), groups_for(s * d, WG));
            }
        }
        (dy, dscale, dshift)
    }
}

vectorised! {
    /// One sequence: rows of D values of y into rows of `out`.
    fn forward_seq(y: &[f32], scale: &[f32], shift: &[f32], out: &mut [f32]) {
        for (o, yr) in out.chunks_mut(scale.len().max(1)).zip(y.chunks(scale.len().max(1))) {
            for (((o, &y), &a), &b) in o.iter_mut().zip(yr).zip(scale).zip(shift) {
                *o = math::silu(y * a + b);
            }
        }
    }
}

vectorised! {
    /// One sequence: rows of D values of x layer-normed (as layernorm.rs's rows, the same
    /// operations in the same order, so the same values) and stylised into rows of `out`.
    pub(crate) fn normalised_forward_seq(x: &[f32], affine: Option<(&[f32], &[f32])>, eps: f32, scale: &[f32], shift: &[f32], out: &mut [f32]) {
        let d = scale.len().max(1);
        let mut r = 0;
        while r * d < out.len() {
            let (group, n) = group_stats(&x[r * d..out.len()], d, eps);
            for (r, &(mean, rstd)) in (r..r + n).zip(&group) {
                let (o, row) = (&mut out[r * d..(r + 1) * d], &x[r * d..(r + 1) * d]);
                match affine {
                    Some((g, b)) => o.iter_mut().zip(row).zip(g.iter().zip(b)).zip(scale.iter().zip(shift)).for_each(|(((o, &v), (&g, &b)), (&a, &c))| *o = math::silu(((v - mean) * rstd * g + b) * a + c)),
                    None => o.iter_mut().zip(row).zip(scale.iter().zip(shift)).for_each(|((o, &v), (&a, &c))| *o = math::silu((v - mean) * rstd * a + c)),
                }
            }
            r += n;
        }
    }
}

vectorised! {
    /// One sequence's dy, and its dscale and dshift summed over the positions.
    fn backward_seq(y: &[f32], scale: &[f32], shift: &[f32], dout: &[f32], dy: &mut [f32], dscale: &mut [f32], dshift: &mut [f32]) {
        let d = scale.len().max(1);
        dscale.fill(0.0);
        dshift.fill(0.0);
        for ((dyr, yr), gr) in dy.chunks_mut(d).zip(y.chunks(d)).zip(dout.chunks(d)) {
            let params = scale.iter().zip(shift).zip(dscale.iter_mut().zip(dshift.iter_mut()));
            for ((dy, (&y, &g)), ((&a, &b), (ds, dh))) in dyr.iter_mut().zip(yr.iter().zip(gr)).zip(params) {
                let g = g * math::silu_grad(y * a + b);
                *dy = g * a;
                *ds += g * y;
                *dh += g;
            }
        }
    }
}
