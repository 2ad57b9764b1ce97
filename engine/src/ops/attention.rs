//! Multi-head softmax attention with key-padding masks given as valid-key counts.

use super::{f, u};
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{Device, Ids, Tensor};

const ATTENTION: KernelDef = KernelDef {
    name: "attention",
    files: &["attention.wgsl"],
    entry: "attention",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
};
const ATTENTION_DELTA: KernelDef = KernelDef {
    name: "attention_delta",
    files: &["attention.wgsl"],
    entry: "attention_delta",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};
const ATTENTION_BACKWARD_DQ: KernelDef = KernelDef {
    name: "attention_backward_dq",
    files: &["attention.wgsl"],
    entry: "attention_backward_dq",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};
const ATTENTION_BACKWARD_DKV: KernelDef = KernelDef {
    name: "attention_backward_dkv",
    files: &["attention.wgsl"],
    entry: "attention_backward_dkv",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
};
pub(crate) const KERNELS: &[&KernelDef] = &[&ATTENTION, &ATTENTION_DELTA, &ATTENTION_BACKWARD_DQ, &ATTENTION_BACKWARD_DKV];

/// Shapes of one attention call, checked once for forward and backward.
struct Dims {
    b: usize,
    lq: usize,
    lk: usize,
    width: usize,
    heads: usize,
    dh: usize,
    scale: f32,
}

impl Dims {
    fn new(q: &Tensor, k: &Tensor, v: &Tensor, valid: &Ids, heads: usize) -> Dims {
        assert!(q.rank() == 3 && k.rank() == 3 && v.rank() == 3, "attention takes [B, L, H*dh] tensors, got {:?} {:?} {:?}", q.shape(), k.shape(), v.shape());
        let (b, lq, width) = (q.shape()[0], q.shape()[1], q.shape()[2]);
        let lk = k.shape()[1];
        assert!(k.shape() == [b, lk, width] && v.shape() == [b, lk, width], "attention: q {:?}, k {:?}, v {:?} disagree", q.shape(), k.shape(), v.shape());
        assert!(heads > 0 && width % heads == 0, "attention: width {width} is not a multiple of {heads} heads");
        assert_eq!(valid.len(), b, "attention: {} valid counts for batch {b}", valid.len());
        let dh = width / heads;
        assert!(dh <= MAX_HEAD_DIM, "attention: head size {dh} above {MAX_HEAD_DIM}");
        Dims { b, lq, lk, width, heads, dh, scale: 1.0 / (dh as f32).sqrt() }
    }

    fn params(&self) -> [u32; 13] {
        let w = u(self.width);
        [u(self.b), u(self.heads), u(self.lq), u(self.lk), u(self.dh), w, 0, w, 0, w, 0, w, f(self.scale)]
    }
}

/// Largest head size the kernel keeps in registers.
pub const MAX_HEAD_DIM: usize = 64;

impl Device {
    /// softmax(q k^T / sqrt(dh)) v per head, over the first `valid[b]` keys of each batch entry.
    /// q: [B, Lq, H*dh]; k, v: [B, Lk, H*dh]; valid: B counts; out: [B, Lq, H*dh].
    /// A query whose batch entry has no valid key gets zeros.
    pub fn attention(&self, q: &Tensor, k: &Tensor, v: &Tensor, valid: &Ids, heads: usize) -> Tensor {
        self.attention_with_lse(q, k, v, valid, heads).0
    }

    /// Attention plus each row's log-sum-exp of the scaled scores, [B, H, Lq].
    pub fn attention_with_lse(&self, q: &Tensor, k: &Tensor, v: &Tensor, valid: &Ids, heads: usize) -> (Tensor, Tensor) {
        let d = Dims::new(q, k, v, valid, heads);
        let out = self.empty(&[d.b, d.lq, d.width]);
        let lse = self.empty(&[d.b, heads, d.lq]);
        match self {
            Device::Cpu(c) => attention_cpu(c, q, k, v, valid.cpu(), heads, d.scale, &out, &lse),
            Device::Gpu(g) => g.dispatch(
                &ATTENTION,
                &d.params(),
                &[q.buf(), k.buf(), v.buf(), valid.buf(), out.buf(), lse.buf()],
                groups_for(d.b * heads * d.lq, WG),
            ),
        }
        (out, lse)
    }

    /// Gradients (dq, dk, dv) of attention from the forward's output `o`, its `lse` and the
    /// output gradient `d_o`. Padded keys get zero gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward(&self, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor, lse: &Tensor, d_o: &Tensor, valid: &Ids, heads: usize) -> (Tensor, Tensor, Tensor) {
        let d = Dims::new(q, k, v, valid, heads);
        assert!(o.shape() == q.shape() && d_o.shape() == q.shape(), "attention_backward: o {:?} / d_o {:?} vs q {:?}", o.shape(), d_o.shape(), q.shape());
        let (dq, dk, dv) = (self.empty(q.shape()), self.empty(k.shape()), self.empty(v.shape()));
        match self {
            Device::Cpu(_) => attention_backward_cpu(&d, q, k, v, o, lse, d_o, valid.cpu(), &dq, &dk, &dv),
            Device::Gpu(g) => {
                let p = d.params();
                let stats = self.empty(&[d.b, heads, d.lq, 2]);
                let rows = d.b * heads * d.lq;
                g.dispatch(&ATTENTION_DELTA, &p, &[o.buf(), d_o.buf(), lse.buf(), stats.buf()], groups_for(rows, WG));
                let ins = [q.buf(), k.buf(), v.buf(), d_o.buf(), stats.buf(), valid.buf()];
                g.dispatch(&ATTENTION_BACKWARD_DQ, &p, &[&ins[..], &[dq.buf()]].concat(), groups_for(rows, WG));
                g.dispatch(&ATTENTION_BACKWARD_DKV, &p, &[&ins[..], &[dk.buf(), dv.buf()]].concat(), groups_for(d.b * heads * d.lk, WG));
            }
        }
        (dq, dk, dv)
    }
}

/// Scores and weighted sums through gemm (strided views of each head); softmax in f64.
#[allow(clippy::too_many_arguments)]
fn attention_cpu(cpu: &crate::Cpu, q: &Tensor, k: &Tensor, v: &Tensor, valid: &[u32], heads: usize, scale: f32, out: &Tensor, lse: &Tensor) {
    let (b, lq, width) = (q.shape()[0], q.shape()[1], q.shape()[2]);
    let lk = k.shape()[1];
    let dh = width / heads;
    let (qs, ks, vs) = (q.cpu(), k.cpu(), v.cpu());
    let (mut os, mut ls) = (out.cpu_mut(), lse.cpu_mut());
    let mut scores = vec![0f32; lq * lk];
    let par = if lq * lk * dh > 1 << 18 { cpu.parallelism() } else { gemm::Parallelism::None };
    for bi in 0..b {
        let nk = (valid[bi] as usize).min(lk);
        for h in 0..heads {
            let o_base = bi * lq * width + h * dh;
            if nk == 0 {
                for i in 0..lq {
                    os[o_base + i * width..o_base + i * width + dh].fill(0.0);
                    ls[(bi * heads + h) * lq + i] = 0.0;
                }
                continue;
            }
            let q_base = bi * lq * width + h * dh;
            let k_base = bi * lk * width + h * dh;
            // scores[i, j] = scale * sum_d q[i, d] k[j, d]
            unsafe {
                gemm::gemm(
                    lq, nk, dh,
                    scores.as_mut_ptr(), 1, nk as isize, false,
                    qs.as_ptr().add(q_base), 1, width as isize,
                    ks.as_ptr().add(k_base), width as isize, 1,
                    0.0, scale, false, false, false, par,
                );
            }
            for i in 0..lq {
                let row = &mut scores[i * nk..(i + 1) * nk];
                let m = row.iter().fold(f32::MIN, |a, &x| a.max(x)) as f64;
                let s: f64 = row.iter().map(|&x| (x as f64 - m).exp()).sum();
                for x in row.iter_mut() {
                    *x = ((*x as f64 - m).exp() / s) as f32;
                }
                ls[(bi * heads + h) * lq + i] = (m + s.ln()) as f32;
            }
            // out[i, d] = sum_j p[i, j] v[j, d]
            unsafe {
                gemm::gemm(
                    lq, dh, nk,
                    os.as_mut_ptr().add(o_base), 1, width as isize, false,
                    scores.as_ptr(), 1, nk as isize,
                    vs.as_ptr().add(k_base), 1, width as isize,
                    0.0, 1.0, false, false, false, par,
                );
            }
        }
    }
}

/// Per head through gemm: P from the scores and the saved lse, dP = dO·Vᵀ, dS = P ⊙ (dP - D),
/// then dQ = dS·K, dK = dSᵀ·Q, dV = Pᵀ·dO (scaled as the forward was).
#[allow(clippy::too_many_arguments)]
fn attention_backward_cpu(d: &Dims, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor, lse: &Tensor, d_o: &Tensor, valid: &[u32], dq: &Tensor, dk: &Tensor, dv: &Tensor) {
    let (qs, ks, vs, os, ls, dos) = (q.cpu(), k.cpu(), v.cpu(), o.cpu(), lse.cpu(), d_o.cpu());
    let (mut dqs, mut dks, mut dvs) = (dq.cpu_mut(), dk.cpu_mut(), dv.cpu_mut());
    dks.fill(0.0);
    dvs.fill(0.0);
    let (w, dh, lq) = (d.width as isize, d.dh, d.lq);
    let mut p = vec![0f32; lq * d.lk];
    let mut ds = vec![0f32; lq * d.lk];
    let none = gemm::Parallelism::None;
    for b in 0..d.b {
        let nk = (valid[b] as usize).min(d.lk);
        for h in 0..d.heads {
            let qb = b * lq * d.width + h * dh;
            let kb = b * d.lk * d.width + h * dh;
            if nk == 0 {
                for i in 0..lq {
                    dqs[qb + i * d.width..qb + i * d.width + dh].fill(0.0);
                }
                continue;
            }
            let n = nk as isize;
            // Safety: every view below is a [rows, dh] or [lq, nk] block inside its buffer.
            unsafe {
                // p = scale q kᵀ, ds = dO vᵀ
                gemm::gemm(lq, nk, dh, p.as_mut_ptr(), 1, n, false, qs.as_ptr().add(qb), 1, w, ks.as_ptr().add(kb), w, 1, 0.0, d.scale, false, false, false, none);
                gemm::gemm(lq, nk, dh, ds.as_mut_ptr(), 1, n, false, dos.as_ptr().add(qb), 1, w, vs.as_ptr().add(kb), w, 1, 0.0, 1.0, false, false, false, none);
            }
            for i in 0..lq {
                let lse_i = ls[(b * d.heads + h) * lq + i] as f64;
                let (oi, doi) = (&os[qb + i * d.width..][..dh], &dos[qb + i * d.width..][..dh]);
                let delta: f64 = oi.iter().zip(doi).map(|(&x, &y)| x as f64 * y as f64).sum();
                for j in 0..nk {
                    let pij = (p[i * nk + j] as f64 - lse_i).exp();
                    p[i * nk + j] = pij as f32;
                    ds[i * nk + j] = (pij * (ds[i * nk + j] as f64 - delta) * d.scale as f64) as f32;
                }
            }
            unsafe {
                // dq = ds k, dk = dsᵀ q, dv = pᵀ dO
                gemm::gemm(lq, dh, nk, dqs.as_mut_ptr().add(qb), 1, w, false, ds.as_ptr(), 1, n, ks.as_ptr().add(kb), 1, w, 0.0, 1.0, false, false, false, none);
                gemm::gemm(nk, dh, lq, dks.as_mut_ptr().add(kb), 1, w, false, ds.as_ptr(), n, 1, qs.as_ptr().add(qb), 1, w, 0.0, 1.0, false, false, false, none);
                gemm::gemm(nk, dh, lq, dvs.as_mut_ptr().add(kb), 1, w, false, p.as_ptr(), n, 1, dos.as_ptr().add(qb), 1, w, 0.0, 1.0, false, false, false, none);
            }
        }
    }
}
