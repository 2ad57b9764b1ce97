//! Multi-head softmax attention with key-padding masks given as valid-key counts.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::cpu::{dot, for_chunks2, for_chunks3, max, sum, vectorised};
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
    kv_shift: u32,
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

/// Attention's operands: q, k and v are the columns `*_off..*_off + width` of [B, L, C] tensors
/// (C at least the block's end), e.g. the blocks of one fused q/k/v product's output, read in
/// place instead of copied out. With `swap_halves` the keys and values of batch entry b are
/// those of entry (b + B/2) mod B: the other person's rows in the twin's person-major batch.
#[derive(Clone, Copy)]
pub struct AttentionInputs<'a> {
    pub q: &'a Tensor,
    pub q_off: usize,
    pub k: &'a Tensor,
    pub k_off: usize,
    pub v: &'a Tensor,
    pub v_off: usize,
    pub width: usize,
    pub swap_halves: bool,
}

impl<'a> AttentionInputs<'a> {
    /// Whole tensors q [B, Lq, W] and k, v [B, Lk, W], each entry attending to its own keys.
    pub fn plain(q: &'a Tensor, k: &'a Tensor, v: &'a Tensor) -> AttentionInputs<'a> {
        let width = q.shape().last().copied().unwrap_or(0);
        AttentionInputs { q, q_off: 0, k, k_off: 0, v, v_off: 0, width, swap_halves: false }
    }

    /// Self-attention over q, k and v side by side in `qkv` [B, L, 3W].
    pub fn fused_qkv(qkv: &'a Tensor) -> AttentionInputs<'a> {
        let width = qkv.shape().last().copied().unwrap_or(0) / 3;
        AttentionInputs { q: qkv, q_off: 0, k: qkv, k_off: width, v: qkv, v_off: 2 * width, width, swap_halves: false }
    }

    /// q [B, Lq, W] attending to the keys and values side by side in `kv` [B, Lk, 2W].
    pub fn fused_kv(q: &'a Tensor, kv: &'a Tensor, swap_halves: bool) -> AttentionInputs<'a> {
        let width = q.shape().last().copied().unwrap_or(0);
        AttentionInputs { q, q_off: 0, k: kv, k_off: 0, v: kv, v_off: width, width, swap_halves }
    }
}

/// Shapes of one attention call, checked once for forward and backward.
struct Dims {
    b: usize,
    lq: usize,
    lk: usize,
    width: usize,
    heads: usize,
    dh: usize,
    scale: f32,
    /// Row strides of q, k and v (their tensors' last dimensions).
    strides: [usize; 3],
    offsets: [usize; 3],
    /// The batch entry whose keys entry b reads is (b + kv_shift) mod B.
    kv_shift: usize,
}

impl Dims {
    fn new(x: &AttentionInputs, valid: &Ids, heads: usize) -> Dims {
        let (q, k, v) = (x.q, x.k, x.v);
        assert!(q.rank() == 3 && k.rank() == 3 && v.rank() == 3, "attention takes [B, L, C] tensors, got {:?} {:?} {:?}", q.shape(), k.shape(), v.shape());
        let (b, lq, lk, width) = (q.shape()[0], q.shape()[1], k.shape()[1], x.width);
        assert!(k.shape()[0] == b && v.shape()[0] == b && v.shape()[1] == lk, "attention: q {:?}, k {:?}, v {:?} disagree", q.shape(), k.shape(), v.shape());
        for (name, t, off) in [("q", q, x.q_off), ("k", k, x.k_off), ("v", v, x.v_off)] {
            assert!(off + width <= t.shape()[2], "attention: {name}'s columns {off}..{} outside its {:?}", off + width, t.shape());
        }
        assert!(heads > 0 && width % heads == 0, "attention: width {width} is not a multiple of {heads} heads");
        assert!(!x.swap_halves || b % 2 == 0, "attention: swapping the halves of an odd batch of {b}");
        assert_eq!(valid.len(), b, "attention: {} valid counts for batch {b}", valid.len());
        let dh = width / heads;
        assert!(dh <= MAX_HEAD_DIM, "attention: head size {dh} above {MAX_HEAD_DIM}");
        Dims {
            b,
            lq,
            lk,
            width,
            heads,
            dh,
            scale: 1.0 / (dh as f32).sqrt(),
            strides: [q.shape()[2], k.shape()[2], v.shape()[2]],
            offsets: [x.q_off, x.k_off, x.v_off],
            kv_shift: if x.swap_halves { b / 2 } else { 0 },
        }
    }

    /// The batch entry whose keys and values entry `b` reads.
    fn key_entry(&self, b: usize) -> usize {
        (b + self.kv_shift) % self.b
    }

    fn params(&self) -> AttentionParams {
        let ([qs, ks, vs], [qo, ko, vo]) = (self.strides.map(u), self.offsets.map(u));
        AttentionParams {
            batch: u(self.b),
            heads: u(self.heads),
            lq: u(self.lq),
            lk: u(self.lk),
            dh: u(self.dh),
            q_stride: qs,
            q_off: qo,
            k_stride: ks,
            k_off: ko,
            v_stride: vs,
            v_off: vo,
            o_stride: u(self.width),
            scale: self.scale,
            kv_shift: u(self.kv_shift),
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
        self.attention_with_lse(&AttentionInputs::plain(q, k, v), valid, heads).0
    }

    /// Attention over the column blocks `x` names (out: [B, Lq, width]), plus each row's
    /// log-sum-exp of the scaled scores, [B, H, Lq]. `valid[b]` counts the keys entry b reads.
    pub fn attention_with_lse(&self, x: &AttentionInputs, valid: &Ids, heads: usize) -> (Tensor, Tensor) {
        let _t = crate::trace::op("attention_with_lse");
        let d = Dims::new(x, valid, heads);
        let out = self.empty(&[d.b, d.lq, d.width]);
        let lse = self.empty(&[d.b, heads, d.lq]);
        match self {
            Device::Cpu(_) => attention_cpu(&d, x, valid.cpu(), &out, &lse),
            Device::Gpu(g) => g.dispatch(
                &ATTENTION,
                &d.params(),
                &[x.q.buf(), x.k.buf(), x.v.buf(), valid.buf(), out.buf(), lse.buf()],
                groups_for(d.b * heads * d.lq, WG),
            ),
        }
        (out, lse)
    }

    /// Gradients (dq [B, Lq, width], dk and dv [B, Lk, width], each entry's keys at their own
    /// place even with `swap_halves`) of attention from the forward's output `o`, its `lse` and
    /// the output gradient `d_o`. Padded keys get zero gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward(&self, x: &AttentionInputs, o: &Tensor, lse: &Tensor, d_o: &Tensor, valid: &Ids, heads: usize) -> (Tensor, Tensor, Tensor) {
        let _t = crate::trace::op("attention_backward");
        let d = Dims::new(x, valid, heads);
        let q_shape = [d.b, d.lq, d.width];
        assert!(o.shape() == q_shape && d_o.shape() == q_shape, "attention_backward: o {:?} / d_o {:?} vs {q_shape:?}", o.shape(), d_o.shape());
        let (dq, dk, dv) = (self.empty(&q_shape), self.empty(&[d.b, d.lk, d.width]), self.empty(&[d.b, d.lk, d.width]));
        match self {
            Device::Cpu(_) => attention_backward_cpu(&d, x, o, lse, d_o, valid.cpu(), &dq, &dk, &dv),
            Device::Gpu(g) => {
                let p = d.params();
                let stats = self.empty(&[d.b, heads, d.lq, 2]);
                let rows = d.b * heads * d.lq;
                g.dispatch(&ATTENTION_DELTA, &p, &[o.buf(), d_o.buf(), lse.buf(), stats.buf()], groups_for(rows, WG));
                let ins = [x.q.buf(), x.k.buf(), x.v.buf(), d_o.buf(), stats.buf(), valid.buf()];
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

/// The batch in parallel; per head the AVX2 or AVX-512 kernel (`cpu::attention`) where it applies, else
/// scores and weighted sums through gemm (strided views of each head).
fn attention_cpu(d: &Dims, x: &AttentionInputs, valid: &[u32], out: &Tensor, lse: &Tensor) {
    let (lq, lk, width, dh) = (d.lq, d.lk, d.width, d.dh);
    let ([q_rs, k_rs, v_rs], [q_off, k_off, v_off]) = (d.strides, d.offsets);
    let (qs, ks, vs) = (x.q.cpu(), x.k.cpu(), x.v.cpu());
    let (mut os, mut ls) = (out.cpu_mut(), lse.cpu_mut());
    // One run of batch entries per core, the rows the products before wrote on it.
    let per = crate::cpu::units_per_core(d.b);
    for_chunks2(&mut os, per * lq * width, &mut ls, per * d.heads * lq, |c, os, ls| {
        #[cfg(target_arch = "x86_64")]
        let mut scratch = crate::cpu::attention::Scratch::default();
        let mut scores = Vec::new();
        for (k, (o, l)) in os.chunks_mut((lq * width).max(1)).zip(ls.chunks_mut((d.heads * lq).max(1))).enumerate() {
            let bi = c * per + k;
            let nk = (valid[bi] as usize).min(lk);
            if nk == 0 {
                o.fill(0.0);
                l.fill(0.0);
                continue;
            }
            let kb = d.key_entry(bi);
            #[cfg(target_arch = "x86_64")]
            let lanes = (nk <= crate::cpu::attention::MAX_KEYS).then(|| crate::cpu::attention::lanes_for(dh)).flatten();
            for h in 0..d.heads {
                let qp = qs[bi * lq * q_rs + q_off + h * dh..].as_ptr();
                let (kp, vp) = (ks[kb * lk * k_rs + k_off + h * dh..].as_ptr(), vs[kb * lk * v_rs + v_off + h * dh..].as_ptr());
                let (oh, lh) = (o[h * dh..].as_mut_ptr(), &mut l[h * lq..(h + 1) * lq]);
                #[cfg(target_arch = "x86_64")]
                if let Some(lanes) = lanes {
                    let head = crate::cpu::attention::Head { q: qp, q_rs, k: kp, k_rs, v: vp, v_rs, lq, nk, dh, scale: d.scale };
                    // Safety: `lanes_for` chose the width for this CPU and dh, 1 <= nk <= 64, the
                    // head's rows lie inside q, k and v, and o holds this entry's lq rows of width values.
                    unsafe { crate::cpu::attention::head(lanes, &head, &mut scratch, oh, width, lh) };
                    continue;
                }
                scores.resize(lq * nk, 0.0);
                // Safety: each view is a [rows, dh] block of this sequence's head, or the scores.
                unsafe { small_gemm(lq, nk, dh, (scores.as_mut_ptr(), 1, nk as isize), (qp, 1, q_rs as isize), (kp, k_rs as isize, 1), d.scale) };
                softmax_rows(&mut scores, nk, lh);
                unsafe { small_gemm(lq, dh, nk, (oh, 1, width as isize), (scores.as_ptr(), 1, nk as isize), (vp, 1, v_rs as isize), 1.0) };
            }
        }
    });
}

/// Per head through gemm: P from the scores and the saved lse, dP = dO·Vᵀ, dS = P ⊙ (dP - D),
/// then dQ = dS·K, dK = dSᵀ·Q, dV = Pᵀ·dO (scaled as the forward was); the batch in parallel.
#[allow(clippy::too_many_arguments)]
fn attention_backward_cpu(d: &Dims, x: &AttentionInputs, o: &Tensor, lse: &Tensor, d_o: &Tensor, valid: &[u32], dq: &Tensor, dk: &Tensor, dv: &Tensor) {
    let (qs, ks, vs, os, ls, dos) = (x.q.cpu(), x.k.cpu(), x.v.cpu(), o.cpu(), lse.cpu(), d_o.cpu());
    let (mut dqs, mut dks, mut dvs) = (dq.cpu_mut(), dk.cpu_mut(), dv.cpu_mut());
    let (width, dh, lq, lk) = (d.width, d.dh, d.lq, d.lk);
    let ([q_rs, k_rs, v_rs], [q_off, k_off, v_off]) = (d.strides, d.offsets);
    let w = width as isize;
    let per_q = lq * width;
    let per_k = lk * width;
    // Entry b's chunk of dk and dv holds the gradient of the keys entry b read; they move to
    // their own entries after.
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
        let kb = d.key_entry(b);
        let (mut p, mut ds) = (vec![0f32; lq * nk], vec![0f32; lq * nk]);
        for h in 0..d.heads {
            let (ob, qp) = (b * per_q + h * dh, qs[b * lq * q_rs + q_off + h * dh..].as_ptr());
            let (kp, vp) = (ks[kb * lk * k_rs + k_off + h * dh..].as_ptr(), vs[kb * lk * v_rs + v_off + h * dh..].as_ptr());
            let dop = dos[ob..].as_ptr();
            let (q_rs, k_rs, v_rs) = (q_rs as isize, k_rs as isize, v_rs as isize);
            // Safety: every view below is a [rows, dh] block of this sequence's head, or [lq, nk].
            unsafe {
                // p = scale q kᵀ, ds = dO vᵀ
                small_gemm(lq, nk, dh, (p.as_mut_ptr(), 1, n), (qp, 1, q_rs), (kp, k_rs, 1), d.scale);
                small_gemm(lq, nk, dh, (ds.as_mut_ptr(), 1, n), (dop, 1, w), (vp, v_rs, 1), 1.0);
            }
            let lse_h = &ls[(b * d.heads + h) * lq..][..lq];
            score_grads(&mut p, &mut ds, nk, lse_h, &os[ob..], &dos[ob..], width, dh, d.scale);
            unsafe {
                // dq = ds k, dk = dsᵀ q, dv = pᵀ dO
                small_gemm(lq, dh, nk, (dq[h * dh..].as_mut_ptr(), 1, w), (ds.as_ptr(), 1, n), (kp, 1, k_rs), 1.0);
                small_gemm(nk, dh, lq, (dk[h * dh..].as_mut_ptr(), 1, w), (ds.as_ptr(), n, 1), (qp, 1, q_rs), 1.0);
                small_gemm(nk, dh, lq, (dv[h * dh..].as_mut_ptr(), 1, w), (p.as_ptr(), n, 1), (dop, 1, w), 1.0);
            }
        }
    });
    // Entry b read the keys of entry b + shift.
    dks.rotate_right(d.kv_shift * per_k);
    dvs.rotate_right(d.kv_shift * per_k);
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
