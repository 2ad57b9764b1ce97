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
pub(crate) const KERNELS: &[&KernelDef] = &[&ATTENTION];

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
        assert!(q.rank() == 3 && k.rank() == 3 && v.rank() == 3, "attention takes [B, L, H*dh] tensors, got {:?} {:?} {:?}", q.shape(), k.shape(), v.shape());
        let (b, lq, width) = (q.shape()[0], q.shape()[1], q.shape()[2]);
        let lk = k.shape()[1];
        assert!(k.shape() == [b, lk, width] && v.shape() == [b, lk, width], "attention: q {:?}, k {:?}, v {:?} disagree", q.shape(), k.shape(), v.shape());
        assert!(heads > 0 && width % heads == 0, "attention: width {width} is not a multiple of {heads} heads");
        assert_eq!(valid.len(), b, "attention: {} valid counts for batch {b}", valid.len());
        let dh = width / heads;
        assert!(dh <= MAX_HEAD_DIM, "attention: head size {dh} above {MAX_HEAD_DIM}");
        let scale = 1.0 / (dh as f32).sqrt();
        let out = self.empty(&[b, lq, width]);
        let lse = self.empty(&[b, heads, lq]);
        match self {
            Device::Cpu(c) => attention_cpu(c, q, k, v, valid.cpu(), heads, scale, &out, &lse),
            Device::Gpu(g) => {
                let w = [
                    u(b), u(heads), u(lq), u(lk),
                    u(dh), u(width), 0, u(width),
                    0, u(width), 0, u(width),
                    f(scale),
                ];
                g.dispatch(&ATTENTION, &w, &[q.buf(), k.buf(), v.buf(), valid.buf(), out.buf(), lse.buf()], groups_for(b * heads * lq, WG));
            }
        }
        (out, lse)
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
