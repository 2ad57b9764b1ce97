//! Attention's forward on AVX2 + FMA for one head of one batch entry with up to 64 keys, in
//! three passes over a [lq, keys] block of scores that stays in L1: the scores of 2 queries ×
//! 32 keys at a time in 8 accumulators (the keys transposed once per head), the softmax of 4
//! rows at a time with a vector exp and ln, then the weighted sums of 2 queries × 32 value
//! columns in 8 accumulators (the values put side by side once per head: rows 3D apart fall
//! into few L1 sets and evict each other). At the sampler's sizes (61 queries, 61 or 20 keys,
//! dh 32) it takes about 80% of the time of gemm's two products per head with the softmax
//! between them (see README "Sampling").

use std::arch::x86_64::*;

/// Most keys the register path holds: 8 vectors.
pub(crate) const MAX_KEYS: usize = 64;

/// One head: its rows of q, k and v start at the pointers, `*_rs` values apart.
pub(crate) struct Head {
    pub q: *const f32,
    pub q_rs: usize,
    pub k: *const f32,
    pub k_rs: usize,
    pub v: *const f32,
    pub v_rs: usize,
    pub lq: usize,
    /// Keys to attend to (the valid ones), 1 to [`MAX_KEYS`].
    pub nk: usize,
    pub dh: usize,
    pub scale: f32,
}

/// Buffers reused across heads.
#[derive(Default)]
pub(crate) struct Scratch {
    kt: Vec<f32>,
    v: Vec<f32>,
    p: Vec<f32>,
    /// Each row's score maximum and sum of exponentials, for the log-sum-exps.
    max: Vec<f32>,
    sum: Vec<f32>,
}

/// out[i·o_rs + c] = Σ_j softmax_j(scale · q_i·k_j) v_j[c] and lse[i] = the log-sum-exp of row i.
///
/// Safety: AVX2 and FMA must be present, dh a multiple of 8, 1 <= nk <= [`MAX_KEYS`], the
/// head's pointers valid for its rows, `out` for lq rows of dh values and `lse` for lq values.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn head(h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    let blocks = h.nk.div_ceil(8);
    let stride = 8 * blocks;
    debug_assert!(h.dh.is_multiple_of(8) && (1..=MAX_KEYS).contains(&h.nk) && lse.len() >= h.lq);
    s.kt.clear();
    s.kt.resize(h.dh * stride, 0.0);
    let kt = s.kt.as_mut_ptr();
    s.v.clear();
    for j in 0..h.nk {
        // Safety: key and value row j lie in k and v; c < dh and j < stride index inside kt.
        let (krow, vrow) = unsafe { (h.k.add(j * h.k_rs), std::slice::from_raw_parts(h.v.add(j * h.v_rs), h.dh)) };
        for c in 0..h.dh {
            unsafe { *kt.add(c * stride + j) = *krow.add(c) };
        }
        s.v.extend_from_slice(vrow);
    }
    // Phase 1 writes the scaled scores here, phase 2 turns them into probabilities in place.
    s.p.resize(h.lq * stride, 0.0);
    // Whole vectors of rows for the log-sum-exps.
    let lq8 = h.lq.next_multiple_of(8);
    s.max.resize(lq8, 0.0);
    s.sum.clear();
    s.sum.resize(lq8, 1.0);
    let (kt, v, p) = (s.kt.as_ptr(), s.v.as_ptr(), s.p.as_mut_ptr());
    for i0 in (0..h.lq).step_by(2) {
        let rows = (h.lq - i0).min(2);
        // A missing second row repeats the first and is not stored.
        let q = [0, 1].map(|r| unsafe { h.q.add((i0 + r.min(rows - 1)) * h.q_rs) });
        let mut j0 = 0;
        while j0 < stride {
            let (k, o) = unsafe { (kt.add(j0), p.add(i0 * stride + j0)) };
            j0 += match (stride - j0) / 8 {
                1 => unsafe { score_tile::<1>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                2 => unsafe { score_tile::<2>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                3 => unsafe { score_tile::<3>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                _ => unsafe { score_tile::<4>(q, k, stride, h.dh, h.scale, o, stride, rows) },
            };
        }
    }
    let mut i = 0;
    while i < h.lq {
        let row = unsafe { p.add(i * stride) };
        let n = if h.lq - i >= SOFTMAX_ROWS { SOFTMAX_ROWS } else { 1 };
        let (m, sum) = if n == 1 { unsafe { softmax_rows::<1>(row, stride, h.nk) } } else { unsafe { softmax_rows::<SOFTMAX_ROWS>(row, stride, h.nk) } };
        s.max[i..i + n].copy_from_slice(&m[..n]);
        s.sum[i..i + n].copy_from_slice(&sum[..n]);
        i += n;
    }
    for i0 in (0..h.lq).step_by(2) {
        let rows = (h.lq - i0).min(2);
        let pr = unsafe { p.add(i0 * stride) };
        let mut c0 = 0;
        while c0 < h.dh {
            let o = unsafe { out.add(i0 * o_rs + c0) };
            let p_rs = if rows == 2 { stride } else { 0 };
            c0 += match (h.dh - c0) / 8 {
                1 => unsafe { weighted_sums::<1>(pr, p_rs, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                2 => unsafe { weighted_sums::<2>(pr, p_rs, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                3 => unsafe { weighted_sums::<3>(pr, p_rs, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                _ => unsafe { weighted_sums::<4>(pr, p_rs, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
            };
        }
    }
    for i0 in (0..lq8).step_by(8) {
        let l = unsafe { _mm256_add_ps(_mm256_loadu_ps(s.max.as_ptr().add(i0)), ln(_mm256_loadu_ps(s.sum.as_ptr().add(i0)))) };
        let mut lanes = [0f32; 8];
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), l) };
        let n = (h.lq - i0).min(8);
        lse[i0..i0 + n].copy_from_slice(&lanes[..n]);
    }
}

/// Two query rows × 8·KB keys of scaled scores; stores the first `rows` rows. Returns the keys done.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn score_tile<const KB: usize>(q: [*const f32; 2], kt: *const f32, kt_rs: usize, dh: usize, scale: f32, out: *mut f32, out_rs: usize, rows: usize) -> usize {
    let mut acc = [[_mm256_setzero_ps(); KB]; 2];
    for c in 0..dh {
        let mut k = [_mm256_setzero_ps(); KB];
        for (b, k) in k.iter_mut().enumerate() {
            *k = unsafe { _mm256_loadu_ps(kt.add(c * kt_rs + 8 * b)) };
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            let x = unsafe { _mm256_broadcast_ss(&*q[r].add(c)) };
            for b in 0..KB {
                acc[b] = _mm256_fmadd_ps(x, k[b], acc[b]);
            }
        }
    }
    let sv = _mm256_set1_ps(scale);
    for (r, acc) in acc.iter().enumerate().take(rows) {
        for (b, &a) in acc.iter().enumerate() {
            unsafe { _mm256_storeu_ps(out.add(r * out_rs + 8 * b), _mm256_mul_ps(a, sv)) };
        }
    }
    8 * KB
}

/// Rows whose softmax runs interleaved: one row's chain of max, exp, sum and division leaves
/// the FP units idle.
const SOFTMAX_ROWS: usize = 4;

/// Softmax in place over the first nk of R rows (`stride` apart, whole vectors) of scores (those
/// past nk become zero); returns each row's largest score and sum of exponentials (the first R).
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_rows<const R: usize>(row: *mut f32, stride: usize, nk: usize) -> ([f32; SOFTMAX_ROWS], [f32; SOFTMAX_ROWS]) {
    let blocks = stride / 8;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let last = _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((nk - 8 * (blocks - 1)) as i32), lane));
    let at = |r: usize, b: usize| unsafe { row.add(r * stride + 8 * b) };
    let mut m = [_mm256_set1_ps(f32::NEG_INFINITY); R];
    for r in 0..R {
        // The keys past nk at -inf.
        unsafe { _mm256_storeu_ps(at(r, blocks - 1), _mm256_blendv_ps(_mm256_set1_ps(f32::NEG_INFINITY), _mm256_loadu_ps(at(r, blocks - 1)), last)) };
    }
    for b in 0..blocks {
        for (r, m) in m.iter_mut().enumerate() {
            *m = _mm256_max_ps(*m, unsafe { _mm256_loadu_ps(at(r, b)) });
        }
    }
    for m in m.iter_mut() {
        *m = max_lanes(*m);
    }
    let mut sum = [_mm256_setzero_ps(); R];
    for b in 0..blocks {
        for r in 0..R {
            let e = exp(_mm256_sub_ps(unsafe { _mm256_loadu_ps(at(r, b)) }, m[r]));
            sum[r] = _mm256_add_ps(sum[r], e);
            unsafe { _mm256_storeu_ps(at(r, b), e) };
        }
    }
    let mut inv = [_mm256_setzero_ps(); R];
    for (sum, inv) in sum.iter_mut().zip(inv.iter_mut()) {
        *sum = sum_lanes(*sum);
        *inv = _mm256_div_ps(_mm256_set1_ps(1.0), *sum);
    }
    for b in 0..blocks {
        for (r, &inv) in inv.iter().enumerate() {
            // exp(-inf) comes out near 1e-38: the padding keys get exactly zero.
            let p = _mm256_mul_ps(unsafe { _mm256_loadu_ps(at(r, b)) }, inv);
            let p = if b == blocks - 1 { _mm256_and_ps(p, last) } else { p };
            unsafe { _mm256_storeu_ps(at(r, b), p) };
        }
    }
    let (mut ms, mut sums) = ([0f32; SOFTMAX_ROWS], [1f32; SOFTMAX_ROWS]);
    for r in 0..R {
        ms[r] = _mm256_cvtss_f32(m[r]);
        sums[r] = _mm256_cvtss_f32(sum[r]);
    }
    (ms, sums)
}

/// The largest of the 8 lanes of x, in every lane.
#[target_feature(enable = "avx2,fma")]
fn max_lanes(x: __m256) -> __m256 {
    let x = _mm256_max_ps(x, _mm256_permute2f128_ps::<1>(x, x));
    let x = _mm256_max_ps(x, _mm256_permute_ps::<0b01_00_11_10>(x));
    _mm256_max_ps(x, _mm256_permute_ps::<0b10_11_00_01>(x))
}

/// The sum of the 8 lanes of x, in every lane.
#[target_feature(enable = "avx2,fma")]
fn sum_lanes(x: __m256) -> __m256 {
    let x = _mm256_add_ps(x, _mm256_permute2f128_ps::<1>(x, x));
    let x = _mm256_add_ps(x, _mm256_permute_ps::<0b01_00_11_10>(x));
    _mm256_add_ps(x, _mm256_permute_ps::<0b10_11_00_01>(x))
}

/// e^x lane by lane: math::exp's steps (the fused copy) in intrinsics, the same values.
#[target_feature(enable = "avx2,fma")]
fn exp(x: __m256) -> __m256 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0;
    let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.0)), _mm256_set1_ps(88.0));
    let t = _mm256_fmadd_ps(x, _mm256_set1_ps(LOG2E), _mm256_set1_ps(ROUND));
    let n = _mm256_sub_ps(t, _mm256_set1_ps(ROUND));
    let r = _mm256_fmadd_ps(n, _mm256_set1_ps(-LN2_LO), _mm256_fmadd_ps(n, _mm256_set1_ps(-LN2_HI), x));
    let mut p = _mm256_set1_ps(1.0 / 5040.0);
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(ROUND.to_bits() as i32)), _mm256_set1_epi32(127)));
    _mm256_mul_ps(p, _mm256_castsi256_ps(bits))
}

/// ln x lane by lane for positive normal x (Cephes' logf: x = 2^e · m with m in [√½, √2),
/// a degree-9 polynomial in m - 1; within about 1 ulp). Called per row, the libm logf with its
/// switch out of AVX took a fifth of a head's time.
#[target_feature(enable = "avx2,fma")]
fn ln(x: __m256) -> __m256 {
    let bits = _mm256_castps_si256(x);
    let mut e = _mm256_sub_epi32(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(127));
    let mut m = _mm256_castsi256_ps(_mm256_or_si256(_mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)), _mm256_set1_epi32(0x3f80_0000)));
    // m in [1, 2): halve those above √2 (one more in the exponent).
    let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, _mm256_set1_ps(std::f32::consts::SQRT_2));
    m = _mm256_blendv_ps(m, _mm256_mul_ps(m, _mm256_set1_ps(0.5)), big);
    e = _mm256_sub_epi32(e, _mm256_castps_si256(big));
    let ef = _mm256_cvtepi32_ps(e);
    let f = _mm256_sub_ps(m, _mm256_set1_ps(1.0));
    let z = _mm256_mul_ps(f, f);
    let mut poly = _mm256_set1_ps(7.037_683_6e-2);
    for c in [-1.151_461e-1, 1.167_699_9e-1, -1.242_014_1e-1, 1.424_932_3e-1, -1.666_805_8e-1, 2.000_071_4e-1, -2.499_999_4e-1, 3.333_333e-1] {
        poly = _mm256_fmadd_ps(poly, f, _mm256_set1_ps(c));
    }
    let mut y = _mm256_mul_ps(_mm256_mul_ps(f, z), poly);
    y = _mm256_fmadd_ps(ef, _mm256_set1_ps(-2.121_944_4e-4), y);
    y = _mm256_fmadd_ps(z, _mm256_set1_ps(-0.5), y);
    _mm256_fmadd_ps(ef, _mm256_set1_ps(0.693_359_4), _mm256_add_ps(f, y))
}

/// Two rows × 8·D value columns: out rows i0, i0 + 1 (the first `rows`) = P rows · V over nk keys.
/// Returns the columns done.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn weighted_sums<const D: usize>(p: *const f32, p_rs: usize, v: *const f32, v_rs: usize, nk: usize, out: *mut f32, o_rs: usize, rows: usize) -> usize {
    let mut acc = [[_mm256_setzero_ps(); D]; 2];
    for j in 0..nk {
        let mut x = [_mm256_setzero_ps(); D];
        for (b, x) in x.iter_mut().enumerate() {
            *x = unsafe { _mm256_loadu_ps(v.add(j * v_rs + 8 * b)) };
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            let w = unsafe { _mm256_broadcast_ss(&*p.add(r * p_rs + j)) };
            for b in 0..D {
                acc[b] = _mm256_fmadd_ps(w, x[b], acc[b]);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate().take(rows) {
        for (b, &a) in acc.iter().enumerate() {
            unsafe { _mm256_storeu_ps(out.add(r * o_rs + 8 * b), a) };
        }
    }
    8 * D
}
