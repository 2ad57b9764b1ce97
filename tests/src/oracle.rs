//! The independent oracle: every engine op and its backward as plain loops over host values,
//! accumulating in f64, written from the ops' definitions (not from either backend), so that
//! the GPU kernels and the fast CPU backend are each checked against it on their own.
//!
//! Conventions: tensors are row-major; inputs are the f32 values both backends see, outputs are
//! f64. The random streams (`pcg4d`, `normal`) are integer arithmetic defined bit for bit, so the
//! oracle restates them; Box-Muller is then evaluated in f64.

/// Row-major strides of `shape`.
fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for k in (0..shape.len().saturating_sub(1)).rev() {
        s[k] = s[k + 1] * shape[k + 1];
    }
    s
}

/// The multi-index of flat position `i` in `shape`.
fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for k in (0..shape.len()).rev() {
        idx[k] = i % shape[k];
        i /= shape[k];
    }
    idx
}

fn to_f64(x: &[f32]) -> Vec<f64> {
    x.iter().map(|&v| v as f64).collect()
}

// ---- matmul ----------------------------------------------------------------------------------

/// One product's sizes and how to index A and B as stored (see `engine::ops::matmul::Matmul`).
struct Product {
    batch: usize,
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    shared_b: bool,
}

impl Product {
    fn new(sa: &[usize], sb: &[usize], ta: bool, tb: bool) -> Product {
        let batch = if sa.len() == 3 { sa[0] } else { 1 };
        let (ar, ac) = (sa[sa.len() - 2], sa[sa.len() - 1]);
        let (br, bc) = (sb[sb.len() - 2], sb[sb.len() - 1]);
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let n = if tb { br } else { bc };
        assert_eq!(k, if tb { bc } else { br }, "oracle matmul {sa:?} · {sb:?}");
        Product { batch, m, k, n, ta, tb, shared_b: sb.len() == 2 }
    }

    /// Position in A's storage of op(A)[bi][i][p].
    fn a(&self, bi: usize, i: usize, p: usize) -> usize {
        bi * self.m * self.k + if self.ta { p * self.m + i } else { i * self.k + p }
    }

    /// Position in B's storage of op(B)[bi][p][j].
    fn b(&self, bi: usize, p: usize, j: usize) -> usize {
        let base = if self.shared_b { 0 } else { bi * self.k * self.n };
        base + if self.tb { j * self.k + p } else { p * self.n + j }
    }
}

/// C[b] = op(A[b]) · op(B[b]) (+ bias) for A of shape `sa` ([M, K] or [batch, M, K], stored
/// [.., K, M] with `ta`) and B of shape `sb` ([K, N] shared, or [batch, K, N]; [.., N, K] with `tb`).
pub fn matmul(a: &[f32], sa: &[usize], b: &[f32], sb: &[usize], ta: bool, tb: bool, bias: Option<&[f32]>) -> Vec<f64> {
    let g = Product::new(sa, sb, ta, tb);
    let mut c = vec![0f64; g.batch * g.m * g.n];
    for bi in 0..g.batch {
        for i in 0..g.m {
            for j in 0..g.n {
                let mut acc = bias.map_or(0.0, |v| v[j] as f64);
                for p in 0..g.k {
                    acc += a[g.a(bi, i, p)] as f64 * b[g.b(bi, p, j)] as f64;
                }
                c[(bi * g.m + i) * g.n + j] = acc;
            }
        }
    }
    c
}

/// Gradients (dA, dB, dbias) of [`matmul`] from dC, each in its input's storage layout
/// (dB summed over the batch when B is shared).
pub fn matmul_backward(a: &[f32], sa: &[usize], b: &[f32], sb: &[usize], ta: bool, tb: bool, dc: &[f32]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let g = Product::new(sa, sb, ta, tb);
    let (mut da, mut db, mut dbias) = (vec![0f64; a.len()], vec![0f64; b.len()], vec![0f64; g.n]);
    for bi in 0..g.batch {
        for i in 0..g.m {
            for j in 0..g.n {
                let d = dc[(bi * g.m + i) * g.n + j] as f64;
                dbias[j] += d;
                for p in 0..g.k {
                    da[g.a(bi, i, p)] += d * b[g.b(bi, p, j)] as f64;
                    db[g.b(bi, p, j)] += d * a[g.a(bi, i, p)] as f64;
                }
            }
        }
    }
    (da, db, dbias)
}

// ---- element-wise ------------------------------------------------------------------------------

pub fn gelu(x: f32) -> f64 {
    let x = x as f64;
    0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))
}

/// d gelu / dx = Φ(x) + x φ(x).
pub fn gelu_grad(x: f32) -> f64 {
    let x = x as f64;
    0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2)) + x * (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

pub fn silu(x: f32) -> f64 {
    x as f64 * sigmoid(x as f64)
}

/// d silu / dx = σ(x) (1 + x (1 - σ(x))).
pub fn silu_grad(x: f32) -> f64 {
    let (x, s) = (x as f64, sigmoid(x as f64));
    s * (1.0 + x * (1.0 - s))
}

pub fn map(x: &[f32], f: impl Fn(f32) -> f64) -> Vec<f64> {
    x.iter().map(|&v| f(v)).collect()
}

/// dy · f'(x) element-wise.
pub fn map_backward(x: &[f32], dy: &[f32], f: impl Fn(f32) -> f64) -> Vec<f64> {
    x.iter().zip(dy).map(|(&v, &d)| d as f64 * f(v)).collect()
}

/// The numpy broadcast of two shapes.
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Vec<usize> {
    let rank = a.len().max(b.len());
    let at = |s: &[usize], k: usize| if k + s.len() >= rank { s[k + s.len() - rank] } else { 1 };
    (0..rank)
        .map(|k| {
            let (x, y) = (at(a, k), at(b, k));
            assert!(x == y || x == 1 || y == 1, "oracle: {a:?} and {b:?} do not broadcast");
            x.max(y)
        })
        .collect()
}

/// Flat position in a tensor of `shape` (right-aligned, size-1 axes broadcast) of the output
/// multi-index `idx`.
fn broadcast_at(idx: &[usize], shape: &[usize]) -> usize {
    let lead = idx.len() - shape.len();
    let st = strides(shape);
    (0..shape.len()).map(|k| if shape[k] == 1 { 0 } else { idx[lead + k] * st[k] }).sum()
}

/// `f(a, b)` with numpy broadcasting; returns the output shape and values.
pub fn binary(a: &[f32], sa: &[usize], b: &[f32], sb: &[usize], f: impl Fn(f64, f64) -> f64) -> (Vec<usize>, Vec<f64>) {
    let shape = broadcast_shape(sa, sb);
    let n: usize = shape.iter().product();
    let out = (0..n)
        .map(|i| {
            let idx = unravel(i, &shape);
            f(a[broadcast_at(&idx, sa)] as f64, b[broadcast_at(&idx, sb)] as f64)
        })
        .collect();
    (shape, out)
}

/// `x` of shape `sx` summed down to `shape` (the reverse of broadcasting `shape` up to `sx`).
pub fn sum_to(x: &[f32], sx: &[usize], shape: &[usize]) -> Vec<f64> {
    let mut out = vec![0f64; shape.iter().product()];
    for (i, &v) in x.iter().enumerate() {
        out[broadcast_at(&unravel(i, sx), shape)] += v as f64;
    }
    out
}

// ---- the fused stylization -------------------------------------------------------------------

/// SiLU(y · scale + shift) for y [S, L, D] and scale, shift of S·D values.
pub fn scale_shift_silu(y: &[f32], (s, l, d): (usize, usize, usize), scale: &[f32], shift: &[f32]) -> Vec<f64> {
    let mut out = vec![0f64; s * l * d];
    for (i, o) in out.iter_mut().enumerate() {
        let p = (i / (l * d)) * d + i % d;
        let u = y[i] as f64 * scale[p] as f64 + shift[p] as f64;
        *o = u * sigmoid(u);
    }
    out
}

/// (dy, dscale, dshift) of [`scale_shift_silu`] from dout.
pub fn scale_shift_silu_backward(y: &[f32], (s, l, d): (usize, usize, usize), scale: &[f32], shift: &[f32], dout: &[f32]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut dy, mut ds, mut dh) = (vec![0f64; s * l * d], vec![0f64; s * d], vec![0f64; s * d]);
    for i in 0..s * l * d {
        let p = (i / (l * d)) * d + i % d;
        let (yv, a) = (y[i] as f64, scale[p] as f64);
        let u = yv * a + shift[p] as f64;
        let sg = sigmoid(u);
        let g = dout[i] as f64 * sg * (1.0 + u * (1.0 - sg));
        dy[i] = g * a;
        ds[p] += g * yv;
        dh[p] += g;
    }
    (dy, ds, dh)
}

// ---- layer norm ----------------------------------------------------------------------------------

/// Layer norm over rows of `width`, and each row's (mean, 1/std).
pub fn layer_norm(x: &[f32], width: usize, affine: Option<(&[f32], &[f32])>, eps: f32) -> (Vec<f64>, Vec<f64>) {
    let rows = x.len() / width.max(1);
    let (mut y, mut stats) = (vec![0f64; x.len()], vec![0f64; 2 * rows]);
    for r in 0..rows {
        let row = to_f64(&x[r * width..(r + 1) * width]);
        let mean = row.iter().sum::<f64>() / width as f64;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / width as f64;
        let rstd = 1.0 / (var + eps as f64).sqrt();
        stats[2 * r] = mean;
        stats[2 * r + 1] = rstd;
        for j in 0..width {
            let h = (row[j] - mean) * rstd;
            y[r * width + j] = match affine {
                Some((g, b)) => h * g[j] as f64 + b[j] as f64,
                None => h,
            };
        }
    }
    (y, stats)
}

/// (dx, dgain, dbias) of [`layer_norm`] from dy, the statistics recomputed in f64.
pub fn layer_norm_backward(x: &[f32], width: usize, gain: Option<&[f32]>, dy: &[f32], eps: f32) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (_, stats) = layer_norm(x, width, None, eps);
    let rows = x.len() / width.max(1);
    let (mut dx, mut dg, mut db) = (vec![0f64; x.len()], vec![0f64; width], vec![0f64; width]);
    for r in 0..rows {
        let (mean, rstd) = (stats[2 * r], stats[2 * r + 1]);
        let xh: Vec<f64> = (0..width).map(|j| (x[r * width + j] as f64 - mean) * rstd).collect();
        let gy: Vec<f64> = (0..width).map(|j| dy[r * width + j] as f64 * gain.map_or(1.0, |g| g[j] as f64)).collect();
        let m1 = gy.iter().sum::<f64>() / width as f64;
        let m2 = gy.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / width as f64;
        for j in 0..width {
            dx[r * width + j] = rstd * (gy[j] - m1 - xh[j] * m2);
            dg[j] += dy[r * width + j] as f64 * xh[j];
            db[j] += dy[r * width + j] as f64;
        }
    }
    (dx, dg, db)
}

// ---- reductions ----------------------------------------------------------------------------------

/// Sum (or mean) over axis `ax` of `x` of shape `shape` (the axis kept with size 1).
pub fn reduce(x: &[f32], shape: &[usize], ax: usize, mean: bool) -> Vec<f64> {
    let mut out_shape = shape.to_vec();
    out_shape[ax] = 1;
    let mut out = vec![0f64; out_shape.iter().product()];
    for (i, &v) in x.iter().enumerate() {
        out[broadcast_at(&unravel(i, shape), &out_shape)] += v as f64;
    }
    if mean {
        out.iter_mut().for_each(|o| *o /= shape[ax] as f64);
    }
    out
}

/// Softmax over rows of `width`.
pub fn softmax(x: &[f32], width: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks(width.max(1)) {
        let m = row.iter().fold(f64::MIN, |a, &b| a.max(b as f64));
        let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
        let s: f64 = e.iter().sum();
        out.extend(e.iter().map(|v| v / s));
    }
    out
}

/// Softmax cross-entropy of logits [rows, width] against one label per row: (loss per row,
/// probabilities), loss = ln Σ_j e^{x_j} - x_label summed from the row max in f64.
pub fn cross_entropy(x: &[f32], width: usize, labels: &[u32]) -> (Vec<f64>, Vec<f64>) {
    let probs = softmax(x, width);
    let loss = x
        .chunks(width.max(1))
        .zip(labels)
        .map(|(row, &l)| {
            let m = row.iter().fold(f64::MIN, |a, &b| a.max(b as f64));
            let lse = m + row.iter().map(|&v| (v as f64 - m).exp()).sum::<f64>().ln();
            lse - row[l as usize] as f64
        })
        .collect();
    (loss, probs)
}

/// The gradient of [`cross_entropy`]'s loss for the loss gradient `g` [rows]:
/// g_r · (softmax(x_r)_c - [c == label_r]).
pub fn cross_entropy_backward(x: &[f32], width: usize, labels: &[u32], g: &[f32]) -> Vec<f64> {
    let probs = softmax(x, width);
    (0..probs.len()).map(|i| g[i / width] as f64 * (probs[i] - if i % width == labels[i / width] as usize { 1.0 } else { 0.0 })).collect()
}

// ---- attention -----------------------------------------------------------------------------------

/// Sizes of an attention call: q [b, lq, heads·dh], k and v [b, lk, heads·dh].
#[derive(Clone, Copy)]
pub struct Attn {
    pub b: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub dh: usize,
}

impl Attn {
    fn width(&self) -> usize {
        self.heads * self.dh
    }

    /// Scaled scores of query i of (bi, h) against its first `nk` keys.
    fn scores(&self, q: &[f32], k: &[f32], bi: usize, h: usize, i: usize, nk: usize) -> Vec<f64> {
        let (w, scale) = (self.width(), 1.0 / (self.dh as f64).sqrt());
        (0..nk)
            .map(|j| (0..self.dh).map(|c| q[(bi * self.lq + i) * w + h * self.dh + c] as f64 * k[(bi * self.lk + j) * w + h * self.dh + c] as f64).sum::<f64>() * scale)
            .collect()
    }
}

/// softmax(q kᵀ / sqrt(dh)) v per head over the first valid[b] keys, and each row's
/// log-sum-exp [b, heads, lq]; rows with no valid key give zeros (and lse 0).
pub fn attention(q: &[f32], k: &[f32], v: &[f32], a: Attn, valid: &[u32]) -> (Vec<f64>, Vec<f64>) {
    let w = a.width();
    let (mut o, mut lse) = (vec![0f64; a.b * a.lq * w], vec![0f64; a.b * a.heads * a.lq]);
    for bi in 0..a.b {
        let nk = (valid[bi] as usize).min(a.lk);
        if nk == 0 {
            continue;
        }
        for h in 0..a.heads {
            for i in 0..a.lq {
                let s = a.scores(q, k, bi, h, i, nk);
                let m = s.iter().fold(f64::MIN, |x, &y| x.max(y));
                let total: f64 = s.iter().map(|x| (x - m).exp()).sum();
                lse[(bi * a.heads + h) * a.lq + i] = m + total.ln();
                for c in 0..a.dh {
                    o[(bi * a.lq + i) * w + h * a.dh + c] = (0..nk).map(|j| (s[j] - m).exp() / total * v[(bi * a.lk + j) * w + h * a.dh + c] as f64).sum();
                }
            }
        }
    }
    (o, lse)
}

/// (dq, dk, dv) of [`attention`] from d_o, recomputed from q, k and v; padded keys get zero.
pub fn attention_backward(q: &[f32], k: &[f32], v: &[f32], d_o: &[f32], a: Attn, valid: &[u32]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (w, scale) = (a.width(), 1.0 / (a.dh as f64).sqrt());
    let (mut dq, mut dk, mut dv) = (vec![0f64; q.len()], vec![0f64; k.len()], vec![0f64; v.len()]);
    for (bi, &n) in valid.iter().enumerate().take(a.b) {
        let nk = (n as usize).min(a.lk);
        if nk == 0 {
            continue;
        }
        for h in 0..a.heads {
            for i in 0..a.lq {
                let s = a.scores(q, k, bi, h, i, nk);
                let m = s.iter().fold(f64::MIN, |x, &y| x.max(y));
                let total: f64 = s.iter().map(|x| (x - m).exp()).sum();
                let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / total).collect();
                let qi = (bi * a.lq + i) * w + h * a.dh;
                let kj = |j: usize| (bi * a.lk + j) * w + h * a.dh;
                // dP_ij = dO_i · v_j; dS_ij = P_ij (dP_ij - Σ_l P_il dP_il).
                let dp: Vec<f64> = (0..nk).map(|j| (0..a.dh).map(|c| d_o[qi + c] as f64 * v[kj(j) + c] as f64).sum()).collect();
                let mean: f64 = p.iter().zip(&dp).map(|(x, y)| x * y).sum();
                for j in 0..nk {
                    let ds = p[j] * (dp[j] - mean) * scale;
                    for c in 0..a.dh {
                        dq[qi + c] += ds * k[kj(j) + c] as f64;
                        dk[kj(j) + c] += ds * q[qi + c] as f64;
                        dv[kj(j) + c] += p[j] * d_o[qi + c] as f64;
                    }
                }
            }
        }
    }
    (dq, dk, dv)
}

// ---- data movement ----------------------------------------------------------------------------------

/// Positions start..start + len of axis `ax`.
pub fn slice(x: &[f32], shape: &[usize], ax: usize, start: usize, len: usize) -> Vec<f64> {
    let mut out_shape = shape.to_vec();
    out_shape[ax] = len;
    let st = strides(shape);
    (0..out_shape.iter().product())
        .map(|i| {
            let mut idx = unravel(i, &out_shape);
            idx[ax] += start;
            x[idx.iter().zip(&st).map(|(a, b)| a * b).sum::<usize>()] as f64
        })
        .collect()
}

/// The gradient of [`slice`]: dy placed at `start` along `ax` in zeros of `shape`.
pub fn unslice(dy: &[f32], shape: &[usize], ax: usize, start: usize) -> Vec<f64> {
    let mut dy_shape = shape.to_vec();
    dy_shape[ax] = dy.len() / shape.iter().enumerate().filter(|&(k, _)| k != ax).map(|(_, &n)| n).product::<usize>().max(1);
    let st = strides(shape);
    let mut out = vec![0f64; shape.iter().product()];
    for (i, &v) in dy.iter().enumerate() {
        let mut idx = unravel(i, &dy_shape);
        idx[ax] += start;
        out[idx.iter().zip(&st).map(|(a, b)| a * b).sum::<usize>()] = v as f64;
    }
    out
}

/// Tensors of the given shapes joined along `ax`.
pub fn concat(xs: &[(&[f32], &[usize])], ax: usize) -> Vec<f64> {
    let mut shape = xs[0].1.to_vec();
    shape[ax] = xs.iter().map(|x| x.1[ax]).sum();
    (0..shape.iter().product())
        .map(|i| {
            let mut idx = unravel(i, &shape);
            let mut part = 0;
            while idx[ax] >= xs[part].1[ax] {
                idx[ax] -= xs[part].1[ax];
                part += 1;
            }
            let (x, s) = xs[part];
            x[idx.iter().zip(strides(s)).map(|(a, b)| a * b).sum::<usize>()] as f64
        })
        .collect()
}

/// Rows of a [V, width] table by id.
pub fn gather_rows(table: &[f32], width: usize, ids: &[u32]) -> Vec<f64> {
    ids.iter().flat_map(|&id| to_f64(&table[id as usize * width..(id as usize + 1) * width])).collect()
}

/// The gradient of [`gather_rows`]: rows of d_out summed into a [rows, width] table.
pub fn scatter_rows_add(d_out: &[f32], width: usize, ids: &[u32], rows: usize) -> Vec<f64> {
    let mut out = vec![0f64; rows * width];
    for (r, &id) in ids.iter().enumerate() {
        for c in 0..width {
            out[id as usize * width + c] += d_out[r * width + c] as f64;
        }
    }
    out
}

// ---- optimizer -----------------------------------------------------------------------------------

pub fn sumsq(x: &[f32]) -> f64 {
    x.iter().map(|&v| v as f64 * v as f64).sum()
}

/// The global-norm clip factor min(1, max_norm / (norm + 1e-6)) (1 without clipping) of gradients
/// whose sums of squares are `sumsqs`, and the norm.
pub fn clip_factor(sumsqs: &[f64], max_norm: f32) -> (f64, f64) {
    let norm = sumsqs.iter().sum::<f64>().sqrt();
    let factor = if max_norm > 0.0 { (max_norm as f64 / (norm + 1e-6)).min(1.0) } else { 1.0 };
    (factor, norm)
}

/// AdamW hyper-parameters of step `t` (1-based).
#[derive(Clone, Copy)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub t: i32,
}

/// One AdamW step on the gradient times `factor`: the new (p, m, v).
pub fn adamw(p: &[f32], m: &[f32], v: &[f32], g: &[f32], factor: f64, h: Adam) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (bc1, bc2) = (1.0 - h.beta1.powi(h.t), 1.0 - h.beta2.powi(h.t));
    let (mut po, mut mo, mut vo) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..p.len() {
        let g = g[i] as f64 * factor;
        let m = h.beta1 * m[i] as f64 + (1.0 - h.beta1) * g;
        let v = h.beta2 * v[i] as f64 + (1.0 - h.beta2) * g * g;
        let p = p[i] as f64;
        po.push(p - h.lr * ((m / bc1) / ((v / bc2).sqrt() + h.eps) + h.weight_decay * p));
        mo.push(m);
        vo.push(v);
    }
    (po, mo, vo)
}

// ---- random numbers and diffusion ------------------------------------------------------------------

/// pcg4d (Jarzynski & Olano 2020).
pub fn pcg4d(v: [u32; 4]) -> [u32; 4] {
    let mut v = v.map(|x| x.wrapping_mul(1664525).wrapping_add(1013904223));
    for round in 0..2 {
        v[0] = v[0].wrapping_add(v[1].wrapping_mul(v[3]));
        v[1] = v[1].wrapping_add(v[2].wrapping_mul(v[0]));
        v[2] = v[2].wrapping_add(v[0].wrapping_mul(v[1]));
        v[3] = v[3].wrapping_add(v[1].wrapping_mul(v[2]));
        if round == 0 {
            v = v.map(|x| x ^ (x >> 16));
        }
    }
    v
}

/// The standard normal of counter `i` of `stream` under `seed`: Box-Muller on the top 24 bits
/// of pcg4d's first two words, u1 in (0, 1], u2 in [0, 1).
pub fn normal(i: u32, stream: u32, seed: u64) -> f64 {
    let r = pcg4d([i, stream, seed as u32, (seed >> 32) as u32]);
    let u1 = ((r[0] >> 8) as f64 + 1.0) / 16777216.0;
    let u2 = (r[1] >> 8) as f64 / 16777216.0;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The DDPM schedule with betas linear from 1e-4 to 0.02 over 1000 steps: (beta_t, abar_t).
pub fn schedule(t: usize) -> (f64, f64) {
    let beta = |s: usize| 1e-4 + (0.02 - 1e-4) * s as f64 / 999.0;
    (beta(t), (0..=t).map(|s| 1.0 - beta(s)).product())
}

/// x_{t-1} = (x_t - b_t / sqrt(1 - abar_t) eps) / sqrt(a_t) + sigma_t z with the fixed small
/// variance sigma_t² = b_t (1 - abar_{t-1}) / (1 - abar_t), z = 0 at t = 0; x is cut into as many
/// equal rows as there are `seeds`, and element c of row r draws z = normal(c, stream, seeds[r]).
pub fn ddpm_step(x: &[f32], eps: &[f32], t: usize, seeds: &[u64], stream: u32) -> Vec<f64> {
    let (b, ab) = schedule(t);
    let ab_prev = if t == 0 { 1.0 } else { schedule(t - 1).1 };
    let sigma = (b * (1.0 - ab_prev) / (1.0 - ab)).sqrt();
    let per_row = x.len() / seeds.len();
    (0..x.len())
        .map(|i| {
            let z = if t == 0 { 0.0 } else { normal((i % per_row) as u32, stream, seeds[i / per_row]) };
            (x[i] as f64 - b / (1.0 - ab).sqrt() * eps[i] as f64) / (1.0 - b).sqrt() + sigma * z
        })
        .collect()
}

/// eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t): the noise an x_0 prediction implies.
pub fn eps_from_x0(x: &[f32], x0: &[f32], t: usize) -> Vec<f32> {
    let ab = schedule(t).1;
    x.iter().zip(x0).map(|(&x, &p)| ((x as f64 - ab.sqrt() * p as f64) / (1.0 - ab).sqrt()) as f32).collect()
}

/// x' = a x + w_0 p_0 + w_1 p_1 + sigma z with the predictions laid out [groups, branches,
/// rows/groups, ..] (x: [rows, ..]) and z as in [`ddpm_step`] (none when sigma = 0).
#[allow(clippy::too_many_arguments)]
pub fn sampler_update(x: &[f32], pred: &[f32], branches: usize, groups: usize, a: f64, w: [f64; 2], sigma: f64, seeds: &[u64], stream: u32) -> Vec<f64> {
    let (per_row, per_group) = (x.len() / seeds.len(), x.len() / groups);
    (0..x.len())
        .map(|i| {
            let (g, j) = (i / per_group, i % per_group);
            let p = |k: usize| pred[(g * branches + k) * per_group + j] as f64;
            let mut v = a * x[i] as f64 + w[0] * p(0);
            if branches == 2 {
                v += w[1] * p(1);
            }
            if sigma != 0.0 {
                v += sigma * normal((i % per_row) as u32, stream, seeds[i / per_row]);
            }
            v
        })
        .collect()
}

/// x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps with t = ts[s] for sequence s (leading axis).
pub fn q_sample(x0: &[f32], eps: &[f32], ts: &[u32]) -> Vec<f64> {
    let per = x0.len() / ts.len().max(1);
    (0..x0.len())
        .map(|i| {
            let ab = schedule(ts[i / per] as usize).1;
            ab.sqrt() * x0[i] as f64 + (1.0 - ab).sqrt() * eps[i] as f64
        })
        .collect()
}
