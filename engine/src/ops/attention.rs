//! Multi-head softmax attention with key-padding masks given as valid-key counts.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::cpu::{dot, for_chunks2, for_chunks3, math, max, sum, vectorised};
use crate::{Device, Ids, Tensor};

/// attention.wgsl's `Params`: rows of q, k, v and out are `*_stride` apart, heads start at `*_off`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionParams {
    batch: u32,
    heads: u32,
    lq: u32,
    lk: u32,
    dh: u32,
    q_stride: u32,
    q_off: u32,
    k_stride: u32,
    k_off: u32,
    v_stride: u32,
    v_off: u32,
    o_stride: u32,
    scale: f32,
}
const PARAMS: usize = size_of::<AttentionParams>();

const ATTENTION: KernelDef = KernelDef {
    name: "attention",
    files: &["attention.wgsl"],
    entry: "attention",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
};
const ATTENTION_DELTA: KernelDef = KernelDef {
    name: "attention_delta",
    files: &["attention.wgsl"],
    entry: "attention_delta",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
const ATTENTION_BACKWARD_DQ: KernelDef = KernelDef {
    name: "attention_backward_dq",
    files: &["attention.wgsl"],
    entry: "attention_backward_dq",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
const ATTENTION_BACKWARD_DKV: KernelDef = KernelDef {
    name: "attention_backward_dkv",
    files: &["attention.wgsl"],
    entry: "attention_backward_dkv",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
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

    fn params(&self) -> AttentionParams {
        let w = u(self.width);
        AttentionParams {
            batch: u(self.b),
            heads: u(self.heads),
            lq: u(self.lq),
            lk: u(self.lk),
            dh: u(self.dh),
            q_stride: w,
            q_off: 0,
            k_stride: w,
            k_off: 0,
            v_stride: w,
            v_off: 0,
            o_stride: w,
            scale: self.scale,
        }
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
        let _t = crate::trace::op("attention_with_lse");
        let d = Dims::new(q, k, v, valid, heads);
        let out = self.empty(&[d.b, d.lq, d.width]);
        let lse = self.empty(&[d.b, heads, d.lq]);
        match self {
            Device::Cpu(_) => attention_cpu(q, k, v, valid.cpu(), heads, d.scale, &out, &lse),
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
        let _t = crate::trace::op("attention_backward");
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

/// One gemm over strided views: c[m, n] = alpha · a[m, k] · b[k, n] (c overwritten), each given
/// as (pointer, column stride, row stride). Heads are single-threaded: the batch is the parallel axis.
///
/// Safety: every view must lie inside its buffer.
#[allow(clippy::too_many_arguments)]
unsafe fn small_gemm(m: usize, n: usize, k: usize, c: (*mut f32, isize, isize), a: (*const f32, isize, isize), b: (*const f32, isize, isize), alpha: f32) {
    unsafe { gemm::gemm(m, n, k, c.0, c.1, c.2, false, a.0, a.1, a.2, b.0, b.1, b.2, 0.0, alpha, false, false, false, gemm::Parallelism::None) }
}

/// Scores and weighted sums through gemm (strided views of each head), the batch in parallel.
#[allow(clippy::too_many_arguments)]
fn attention_cpu(q: &Tensor, k: &Tensor, v: &Tensor, valid: &[u32], heads: usize, scale: f32, out: &Tensor, lse: &Tensor) {
    let (lq, width) = (q.shape()[1], q.shape()[2]);
    let lk = k.shape()[1];
    let (dh, w) = (width / heads, width as isize);
    let (qs, ks, vs) = (q.cpu(), k.cpu(), v.cpu());
    let (mut os, mut ls) = (out.cpu_mut(), lse.cpu_mut());
    for_chunks2(&mut os, lq * width, &mut ls, heads * lq, |bi, o, l| {
        let nk = (valid[bi] as usize).min(lk);
        if nk == 0 {
            o.fill(0.0);
            l.fill(0.0);
            return;
        }
        let mut scores = vec![0f32; lq * nk];
        for h in 0..heads {
            let (qp, kp, vp) = (qs[bi * lq * width + h * dh..].as_ptr(), ks[bi * lk * width + h * dh..].as_ptr(), vs[bi * lk * width + h * dh..].as_ptr());
            // Safety: each view is a [rows, dh] block of this sequence's head, or the scores.
            unsafe { small_gemm(lq, nk, dh, (scores.as_mut_ptr(), 1, nk as isize), (qp, 1, w), (kp, w, 1), scale) };
            softmax_rows(&mut scores, nk, &mut l[h * lq..(h + 1) * lq]);
            unsafe { small_gemm(lq, dh, nk, (o[h * dh..].as_mut_ptr(), 1, w), (scores.as_ptr(), 1, nk as isize), (vp, 1, w), 1.0) };
        }
    });
}

/// Per head through gemm: P from the scores and the saved lse, dP = dO·Vᵀ, dS = P ⊙ (dP - D),
/// then dQ = dS·K, dK = dSᵀ·Q, dV = Pᵀ·dO (scaled as the forward was); the batch in parallel.
#[allow(clippy::too_many_arguments)]
fn attention_backward_cpu(d: &Dims, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor, lse: &Tensor, d_o: &Tensor, valid: &[u32], dq: &Tensor, dk: &Tensor, dv: &Tensor) {
    let (qs, ks, vs, os, ls, dos) = (q.cpu(), k.cpu(), v.cpu(), o.cpu(), lse.cpu(), d_o.cpu());
    let (mut dqs, mut dks, mut dvs) = (dq.cpu_mut(), dk.cpu_mut(), dv.cpu_mut());
    let (width, dh, lq, lk) = (d.width, d.dh, d.lq, d.lk);
    let w = width as isize;
    let per_q = lq * width;
    let per_k = lk * width;
    for_chunks3(&mut dqs, per_q, &mut dks, per_k, &mut dvs, per_k, |b, dq, dk, dv| {
        let nk = (valid[b] as usize).min(lk);
        // Padded keys get no gradient; with no key at all the output was constant zero, and
        // with no query no output depends on the keys.
        dk.fill(0.0);
        dv.fill(0.0);
        if nk == 0 || lq == 0 {
            dq.fill(0.0);
            return;
        }
        let n = nk as isize;
        let (mut p, mut ds) = (vec![0f32; lq * nk], vec![0f32; lq * nk]);
        for h in 0..d.heads {
            let (qb, kb) = (b * per_q + h * dh, b * per_k + h * dh);
            let (qp, kp, vp, dop) = (qs[qb..].as_ptr(), ks[kb..].as_ptr(), vs[kb..].as_ptr(), dos[qb..].as_ptr());
            // Safety: every view below is a [rows, dh] block of this sequence's head, or [lq, nk].
            unsafe {
                // p = scale q kᵀ, ds = dO vᵀ
                small_gemm(lq, nk, dh, (p.as_mut_ptr(), 1, n), (qp, 1, w), (kp, w, 1), d.scale);
                small_gemm(lq, nk, dh, (ds.as_mut_ptr(), 1, n), (dop, 1, w), (vp, w, 1), 1.0);
            }
            let lse_h = &ls[(b * d.heads + h) * lq..][..lq];
            score_grads(&mut p, &mut ds, nk, lse_h, &os[qb..], &dos[qb..], width, dh, d.scale);
            unsafe {
                // dq = ds k, dk = dsᵀ q, dv = pᵀ dO
                small_gemm(lq, dh, nk, (dq[h * dh..].as_mut_ptr(), 1, w), (ds.as_ptr(), 1, n), (kp, 1, w), 1.0);
                small_gemm(nk, dh, lq, (dk[h * dh..].as_mut_ptr(), 1, w), (ds.as_ptr(), n, 1), (qp, 1, w), 1.0);
                small_gemm(nk, dh, lq, (dv[h * dh..].as_mut_ptr(), 1, w), (p.as_ptr(), n, 1), (dop, 1, w), 1.0);
            }
        }
    });
}

vectorised! {
    /// Softmax of each row of nk scores in place, and each row's log-sum-exp.
    fn softmax_rows(scores: &mut [f32], nk: usize, lse: &mut [f32]) {
        for (row, l) in scores.chunks_mut(nk).zip(lse.iter_mut()) {
            let m = max(row);
            row.iter_mut().for_each(|x| *x = math::exp(*x - m));
            let s = sum(row);
            let inv = 1.0 / s;
            row.iter_mut().for_each(|x| *x *= inv);
            *l = m + s.ln();
        }
    }
}

vectorised! {
    /// Row i of `p` (scaled scores) becomes the probabilities exp(p - lse_i) and row i of `ds`
    /// (dO·Vᵀ) the score gradient p ⊙ (ds - o_i·dO_i) · scale; o and dO rows are `width` apart.
    #[allow(clippy::too_many_arguments)]
    fn score_grads(p: &mut [f32], ds: &mut [f32], nk: usize, lse: &[f32], o: &[f32], d_o: &[f32], width: usize, dh: usize, scale: f32) {
        for (i, (pr, dr)) in p.chunks_mut(nk).zip(ds.chunks_mut(nk)).enumerate() {
            let delta = dot(&o[i * width..][..dh], &d_o[i * width..][..dh]);
            for (pij, dij) in pr.iter_mut().zip(dr.iter_mut()) {
                *pij = math::exp(*pij - lse[i]);
                *dij = *pij * (*dij - delta) * scale;
            }
        }
    }
}
