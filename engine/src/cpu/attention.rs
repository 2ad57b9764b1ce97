//! Attention's forward for one head of one batch entry with up to 64 keys, on AVX2 + FMA (8
//! lanes) or AVX-512 (16 lanes), over a [lq, keys] block of scores that stays in L1: the scores
//! of R queries × up to 4 vectors of keys at a time in registers (the keys transposed once per
//! head, lanes × lanes at a time by shuffles), their softmax with a vector exp and ln, then the
//! weighted sums of RW queries × up to 4 vectors of value columns (the values put side by side
//! once per head: rows 3D apart fall into few L1 sets and evict each other). Where a row's keys
//! fit one tile (always on AVX-512, up to 32 keys on AVX2) the softmax runs on the tile in
//! registers; else in a pass of its own, 8 rows at a time, which leaves the exponentials
//! unnormalised for the weighted sums to divide at the end (a head of 61 keys on AVX2 took
//! 8.97 us with a normalising pass over the scores, 8.54 without). One body serves both widths through
//! [`Simd`]; the score tiles fill each one's registers with as many query rows as fit beside
//! the keys' vectors (16 on AVX2: 2 rows × 4 vectors of keys, 3 × 3, 6 × 2, 8 × 1; 32 on
//! AVX-512: 4 × 4 or 3, 8 × 2 or 1; RW = 2 and 8 rows of weighted sums; 6 rows × 4 vectors
//! spilled and ran slower on AVX-512, 4 × 3 on AVX2): each tile's softmax is a chain of
//! dependent steps, and fewer tiles of more rows overlap more of them. At the sampler's sizes
//! (61 queries, 61 or 20 keys, dh 32) the AVX-512 copy takes about 4.5-4.6 us per head of 61
//! keys on the AMD EPYC (5.1 with a gather per column of keys, 8 before the gathers and the
//! softmax in registers), and 2.3 us per head of 20 keys (2.6 with the gathers, 2.8-3.2 in
//! 4-row tiles); on the AVX2 EPYC, 3 × 3 rows in place of 2 × 3 took a head of 20 keys from
//! about 5.0 to 4.3 us, and 8 × 1 in place of 4 × 1 one of 8 keys from 2.2 to 1.8 (see README
//! "Sampling"). [`head_of_scores`] runs the same softmax and weighted sums over scores given
//! already (the text's, its queries folded into its keys).

use super::simd::{Avx2, Avx512, Simd, ROUND};

/// Most keys the register path holds: 8 vectors of AVX2, 4 of AVX-512.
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

/// The widest kernel this CPU runs for heads `dh` wide: 16 lanes where AVX-512 is present and
/// dh is a multiple of 16, else 8 where AVX2 and FMA are and dh is a multiple of 8.
pub(crate) fn lanes_for(dh: usize) -> Option<usize> {
    match crate::cpu::simd_level() {
        2 if dh.is_multiple_of(16) => Some(16),
        1.. if dh.is_multiple_of(8) => Some(8),
        _ => None,
    }
}

/// out[i·o_rs + c] = Σ_j softmax_j(scale · q_i·k_j) v_j[c] and lse[i] = the log-sum-exp of row
/// i, by the kernel `lanes` wide ([`lanes_for`]).
///
/// Safety: `lanes` must be 16 with AVX-512 present and dh a multiple of 16, or 8 with AVX2 and
/// FMA present and dh a multiple of 8 (as [`lanes_for`] chooses); 1 <= nk <= [`MAX_KEYS`], the head's
/// pointers valid for its rows, `out` for lq rows of dh values and `lse` for lq values.
pub(crate) unsafe fn head(lanes: usize, h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    debug_assert!(lanes == 8 || lanes == 16);
    // Safety: the features each copy was compiled for are present (the caller's contract).
    unsafe {
        if lanes == 16 {
            head_avx512::<false>(h, s, out, o_rs, lse)
        } else {
            head_avx2::<false>(h, s, out, o_rs, lse)
        }
    }
}

/// [`head`] over scores given already scaled, in rows `s_rs` values apart from `scores` (the
/// text's, with its queries folded into its keys: ops/attention_block.rs), in place of
/// scale · q·k: the same softmax and weighted sums of the values of `h` (whose q, k and scale
/// are not read).
///
/// Safety: as [`head`], with each score row readable up to a whole vector of lanes past nk.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn head_of_scores(lanes: usize, scores: *const f32, s_rs: usize, h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    debug_assert!(lanes == 8 || lanes == 16);
    let given = Head { q: scores, q_rs: s_rs, scale: 1.0, ..*h };
    // Safety: the features each copy was compiled for are present (the caller's contract).
    unsafe {
        if lanes == 16 {
            head_avx512::<true>(&given, s, out, o_rs, lse)
        } else {
            head_avx2::<true>(&given, s, out, o_rs, lse)
        }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn head_avx2<const GIVEN: bool>(h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    unsafe { head_with::<Avx2, GIVEN, 8, 6, 3, 2, 2>(h, s, out, o_rs, lse) }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn head_avx512<const GIVEN: bool>(h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    unsafe { head_with::<Avx512, GIVEN, 8, 8, 4, 4, 8>(h, s, out, o_rs, lse) }
}

/// The kernel over vectors of `S`, R query rows per register tile of 4 vectors of keys (and of
/// the score tiles where the keys need more), R1 to R3 where they fit 1 to 3 vectors, RW per
/// tile of weighted sums. With GIVEN, h.q's rows are the scores ([`head_of_scores`]).
#[inline(always)]
unsafe fn head_with<S: Simd, const GIVEN: bool, const R1: usize, const R2: usize, const R3: usize, const R: usize, const RW: usize>(h: &Head, s: &mut Scratch, out: *mut f32, o_rs: usize, lse: &mut [f32]) {
    let l = S::LANES;
    let blocks = h.nk.div_ceil(l);
    let stride = l * blocks;
    debug_assert!(h.dh.is_multiple_of(l) && (1..=MAX_KEYS).contains(&h.nk) && lse.len() >= h.lq);
    // (Every value is written below: no clearing.)
    s.kt.resize(if GIVEN { 0 } else { h.dh * stride }, 0.0);
    let kt = s.kt.as_mut_ptr();
    // The keys transposed a block of lanes × lanes at a time (the padding keys repeat the last
    // one; their scores are masked): scalar stores a row apart took as long as the scores
    // themselves, and a gather per column a sixth of the head.
    for b in (0..blocks).filter(|_| !GIVEN) {
        for c in (0..h.dh).step_by(l) {
            // Safety: the block's rows are keys below nk (the rest repeat key nk - 1), its
            // columns c..c + lanes <= dh, and its rows of kt end at b·l + lanes <= stride.
            unsafe { S::transpose(h.k.add(b * l * h.k_rs + c), h.k_rs, h.nk - b * l, kt.add(c * stride + b * l), stride) };
        }
    }
    s.v.resize(h.nk * h.dh, 0.0);
    let vs = s.v.as_mut_ptr();
    for j in 0..h.nk {
        for c in (0..h.dh).step_by(l) {
            // Safety: value row j lies in v; the copy's row j in s.v.
            unsafe { S::store(vs.add(j * h.dh + c), S::load(h.v.add(j * h.v_rs + c))) };
        }
    }
    // Phase 1 writes the scaled scores here, phase 2 turns them into probabilities in place.
    s.p.resize(h.lq * stride, 0.0);
    // Whole vectors of rows for the log-sum-exps.
    let lq_whole = h.lq.next_multiple_of(l);
    s.max.resize(lq_whole, 0.0);
    s.sum.clear();
    s.sum.resize(lq_whole, 1.0);
    let (kt, v, p) = (s.kt.as_ptr(), s.v.as_ptr(), s.p.as_mut_ptr());
    // Where a row's keys fit one register tile, its softmax runs on the tile in registers.
    let whole_rows = blocks <= 4;
    if whole_rows {
        let mut i0 = 0;
        while i0 < h.lq {
            // (A function pointer here would not be compiled for the caller's features.)
            i0 += match blocks {
                1 => unsafe { score_softmax_rows::<S, GIVEN, R1, 1>(h, kt, p, i0, &mut s.max, &mut s.sum) },
                2 => unsafe { score_softmax_rows::<S, GIVEN, R2, 2>(h, kt, p, i0, &mut s.max, &mut s.sum) },
                3 => unsafe { score_softmax_rows::<S, GIVEN, R3, 3>(h, kt, p, i0, &mut s.max, &mut s.sum) },
                _ => unsafe { score_softmax_rows::<S, GIVEN, R, 4>(h, kt, p, i0, &mut s.max, &mut s.sum) },
            };
        }
    } else if GIVEN {
        for i in 0..h.lq {
            for b in 0..blocks {
                // Safety: score row i is readable a vector past nk (the caller's contract), and
                // the scratch holds lq rows of `stride` values.
                unsafe { S::store(p.add(i * stride + b * l), S::load(h.q.add(i * h.q_rs + b * l))) };
            }
        }
    } else {
        for i0 in (0..h.lq).step_by(R) {
            let rows = (h.lq - i0).min(R);
            // Missing rows repeat the last one and are not stored.
            let q: [*const f32; R] = std::array::from_fn(|r| unsafe { h.q.add((i0 + r.min(rows - 1)) * h.q_rs) });
            let mut j0 = 0;
            while j0 < stride {
                let (k, o) = unsafe { (kt.add(j0), p.add(i0 * stride + j0)) };
                j0 += match (stride - j0) / l {
                    1 => unsafe { score_tile::<S, R, 1>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                    2 => unsafe { score_tile::<S, R, 2>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                    3 => unsafe { score_tile::<S, R, 3>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                    _ => unsafe { score_tile::<S, R, 4>(q, k, stride, h.dh, h.scale, o, stride, rows) },
                };
            }
        }
    }
    let mut i = if whole_rows { h.lq } else { 0 };
    while i < h.lq {
        let row = unsafe { p.add(i * stride) };
        let n = if h.lq - i >= SOFTMAX_ROWS { SOFTMAX_ROWS } else { 1 };
        let (m, sum) = if n == 1 { unsafe { softmax_rows::<S, 1>(row, stride, h.nk) } } else { unsafe { softmax_rows::<S, SOFTMAX_ROWS>(row, stride, h.nk) } };
        s.max[i..i + n].copy_from_slice(&m[..n]);
        s.sum[i..i + n].copy_from_slice(&sum[..n]);
        i += n;
    }
    for i0 in (0..h.lq).step_by(RW) {
        let rows = (h.lq - i0).min(RW);
        let pr: [*const f32; RW] = std::array::from_fn(|r| unsafe { p.add((i0 + r.min(rows - 1)) * stride) as *const f32 });
        // The pass of its own leaves the exponentials unnormalised: the sums divide at the end
        // (one multiply per output vector instead of a pass over the scores).
        let inv: Option<[f32; RW]> = (!whole_rows).then(|| std::array::from_fn(|r| 1.0 / s.sum[i0 + r.min(rows - 1)]));
        let mut c0 = 0;
        while c0 < h.dh {
            let o = unsafe { out.add(i0 * o_rs + c0) };
            c0 += match (h.dh - c0) / l {
                1 => unsafe { weighted_sums::<S, RW, 1>(pr, inv, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                2 => unsafe { weighted_sums::<S, RW, 2>(pr, inv, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                3 => unsafe { weighted_sums::<S, RW, 3>(pr, inv, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
                _ => unsafe { weighted_sums::<S, RW, 4>(pr, inv, v.add(c0), h.dh, h.nk, o, o_rs, rows) },
            };
        }
    }
    for i0 in (0..lq_whole).step_by(l) {
        let lse_v = unsafe { S::add(S::load(s.max.as_ptr().add(i0)), ln::<S>(S::load(s.sum.as_ptr().add(i0)))) };
        let mut lanes = [0f32; 16];
        unsafe { S::store(lanes.as_mut_ptr(), lse_v) };
        let n = (h.lq - i0).min(l);
        lse[i0..i0 + n].copy_from_slice(&lanes[..n]);
    }
}

/// The scores ([`dots`], or the given rows) and [`softmax_tile`] of the query rows from i0 (R
/// of them, or those left), their row maxima and sums of exponentials into `max` and `sum`;
/// returns the rows done.
#[inline(always)]
unsafe fn score_softmax_rows<S: Simd, const GIVEN: bool, const R: usize, const KB: usize>(h: &Head, kt: *const f32, p: *mut f32, i0: usize, max: &mut [f32], sum: &mut [f32]) -> usize {
    let rows = (h.lq - i0).min(R);
    // Missing rows repeat the last one and are not stored.
    let q: [*const f32; R] = std::array::from_fn(|r| unsafe { h.q.add((i0 + r.min(rows - 1)) * h.q_rs) });
    let scores = if GIVEN {
        let mut acc = [[unsafe { S::zero() }; KB]; R];
        for (acc, &q) in acc.iter_mut().zip(&q) {
            for (b, acc) in acc.iter_mut().enumerate() {
                // Safety: the given score rows are readable a vector past nk.
                *acc = unsafe { S::load(q.add(S::LANES * b)) };
            }
        }
        acc
    } else {
        // Safety: the caller's query rows hold dh values, its keys dh rows of KB vectors.
        unsafe { dots::<S, R, KB>(q, kt, S::LANES * KB, h.dh) }
    };
    // Safety: the caller's scores hold lq rows of KB vectors.
    let (m, total) = unsafe { softmax_tile::<S, R, KB>(scores, h.nk, h.scale, p.add(i0 * S::LANES * KB), rows) };
    max[i0..i0 + rows].copy_from_slice(&m[..rows]);
    sum[i0..i0 + rows].copy_from_slice(&total[..rows]);
    rows
}

/// The dot products of R query rows with KB vectors of keys (transposed, rows `kt_rs` apart),
/// in registers.
#[inline(always)]
unsafe fn dots<S: Simd, const R: usize, const KB: usize>(q: [*const f32; R], kt: *const f32, kt_rs: usize, dh: usize) -> [[S::V; KB]; R] {
    let mut acc = [[unsafe { S::zero() }; KB]; R];
    for c in 0..dh {
        let mut k = [unsafe { S::zero() }; KB];
        for (b, k) in k.iter_mut().enumerate() {
            // Safety: the caller's keys hold dh rows of KB vectors.
            *k = unsafe { S::load(kt.add(c * kt_rs + S::LANES * b)) };
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            // Safety: the caller's query rows hold dh values.
            let x = unsafe { S::set1(*q[r].add(c)) };
            for b in 0..KB {
                acc[b] = unsafe { S::fma(x, k[b], acc[b]) };
            }
        }
    }
    acc
}

/// R query rows × KB vectors of keys of scaled scores; stores the first `rows` rows. Returns the
/// keys done.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn score_tile<S: Simd, const R: usize, const KB: usize>(q: [*const f32; R], kt: *const f32, kt_rs: usize, dh: usize, scale: f32, out: *mut f32, out_rs: usize, rows: usize) -> usize {
    unsafe {
        let acc = dots::<S, R, KB>(q, kt, kt_rs, dh);
        let sv = S::set1(scale);
        for (r, acc) in acc.iter().enumerate().take(rows) {
            for (b, &a) in acc.iter().enumerate() {
                S::store(out.add(r * out_rs + S::LANES * b), S::mul(a, sv));
            }
        }
        S::LANES * KB
    }
}

/// The softmax in registers of R rows of scores over all of their keys (nk <= KB vectors of
/// them), times `scale` first, as [`softmax_rows`] computes it: stores the first `rows` rows of
/// probabilities (KB vectors apart) and returns each row's largest score and sum of
/// exponentials.
#[inline(always)]
unsafe fn softmax_tile<S: Simd, const R: usize, const KB: usize>(mut acc: [[S::V; KB]; R], nk: usize, scale: f32, out: *mut f32, rows: usize) -> ([f32; R], [f32; R]) {
    let kt_rs = S::LANES * KB;
    unsafe {
        let tail = nk - S::LANES * (KB - 1);
        let sv = S::set1(scale);
        let (mut largest, mut sums) = ([0f32; R], [0f32; R]);
        for (row, largest) in acc.iter_mut().zip(largest.iter_mut()) {
            for x in row.iter_mut() {
                *x = S::mul(*x, sv);
            }
            // The keys past nk at -inf.
            row[KB - 1] = S::first(row[KB - 1], tail, f32::NEG_INFINITY);
            let mut m = row[0];
            for &x in &row[1..] {
                m = S::max(m, x);
            }
            *largest = S::max_lanes(m);
        }
        for ((row, &largest), total) in acc.iter_mut().zip(&largest).zip(sums.iter_mut()) {
            let m = S::set1(largest);
            let mut sum = S::zero();
            for x in row.iter_mut() {
                *x = exp::<S>(S::sub(*x, m));
                sum = S::add(sum, *x);
            }
            *total = S::sum_lanes(sum);
        }
        for (r, (row, &total)) in acc.iter().zip(&sums).enumerate().take(rows) {
            let inv = S::set1(1.0 / total);
            for (b, &x) in row.iter().enumerate() {
                let p = S::mul(x, inv);
                // exp(-inf) comes out near 1e-38: the padding keys get exactly zero.
                let p = if b == KB - 1 { S::first(p, tail, 0.0) } else { p };
                S::store(out.add(r * kt_rs + S::LANES * b), p);
            }
        }
        (largest, sums)
    }
}

/// Rows whose softmax runs interleaved: one row's chain of max, exp and sum leaves the FP units
/// idle (on the AVX2 AMD EPYC a head of 61 keys took 9.35 us with 4, 9.02 with 8).
const SOFTMAX_ROWS: usize = 8;

/// The exponentials of the softmax in place over the first nk of R rows (`stride` apart, whole
/// vectors) of scores, less each row's largest, unnormalised (those past nk become zero); returns
/// each row's largest score and sum of exponentials (the first R).
#[inline(always)]
unsafe fn softmax_rows<S: Simd, const R: usize>(row: *mut f32, stride: usize, nk: usize) -> ([f32; SOFTMAX_ROWS], [f32; SOFTMAX_ROWS]) {
    let blocks = stride / S::LANES;
    let tail = nk - S::LANES * (blocks - 1);
    let at = |r: usize, b: usize| unsafe { row.add(r * stride + S::LANES * b) };
    unsafe {
        let mut m = [S::set1(f32::NEG_INFINITY); R];
        for r in 0..R {
            // The keys past nk at -inf.
            S::store(at(r, blocks - 1), S::first(S::load(at(r, blocks - 1)), tail, f32::NEG_INFINITY));
        }
        for b in 0..blocks {
            for (r, m) in m.iter_mut().enumerate() {
                *m = S::max(*m, S::load(at(r, b)));
            }
        }
        // Loops rather than array maps: a closure is not compiled for the caller's features.
        let mut largest = [0f32; R];
        for r in 0..R {
            largest[r] = S::max_lanes(m[r]);
            m[r] = S::set1(largest[r]);
        }
        let mut sum = [S::zero(); R];
        for b in 0..blocks {
            for r in 0..R {
                let e = exp::<S>(S::sub(S::load(at(r, b)), m[r]));
                // exp(-inf) comes out near 1e-38: the padding keys get exactly zero.
                let e = if b == blocks - 1 { S::first(e, tail, 0.0) } else { e };
                sum[r] = S::add(sum[r], e);
                S::store(at(r, b), e);
            }
        }
        let mut sums = [1f32; SOFTMAX_ROWS];
        for r in 0..R {
            sums[r] = S::sum_lanes(sum[r]);
        }
        let mut ms = [0f32; SOFTMAX_ROWS];
        ms[..R].copy_from_slice(&largest);
        (ms, sums)
    }
}

/// R rows × D vectors of value columns: out rows i0.. (the first `rows`) = P rows · V over nk
/// keys, each row times its `inv` where given (P's rows unnormalised). Returns the columns done.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn weighted_sums<S: Simd, const R: usize, const D: usize>(p: [*const f32; R], inv: Option<[f32; R]>, v: *const f32, v_rs: usize, nk: usize, out: *mut f32, o_rs: usize, rows: usize) -> usize {
    unsafe {
        let mut acc = [[S::zero(); D]; R];
        for j in 0..nk {
            let mut x = [S::zero(); D];
            for (b, x) in x.iter_mut().enumerate() {
                *x = S::load(v.add(j * v_rs + S::LANES * b));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let w = S::set1(*p[r].add(j));
                for b in 0..D {
                    acc[b] = S::fma(w, x[b], acc[b]);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate().take(rows) {
            let scale = inv.map(|inv| S::set1(inv[r]));
            for (b, &a) in acc.iter().enumerate() {
                S::store(out.add(r * o_rs + S::LANES * b), scale.map_or(a, |s| S::mul(a, s)));
            }
        }
        S::LANES * D
    }
}

/// e^x lane by lane: math::exp's steps (the fused copy) in vectors, the same values.
#[inline(always)]
unsafe fn exp<S: Simd>(x: S::V) -> S::V {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    unsafe {
        let x = S::min(S::max(x, S::set1(-87.0)), S::set1(88.0));
        let t = S::fma(x, S::set1(LOG2E), S::set1(ROUND));
        let n = S::sub(t, S::set1(ROUND));
        let r = S::fma(n, S::set1(-LN2_LO), S::fma(n, S::set1(-LN2_HI), x));
        let mut p = S::set1(1.0 / 5040.0);
        for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = S::fma(p, r, S::set1(c));
        }
        S::mul(p, S::pow2_rounded(t))
    }
}


/// ln x lane by lane for positive normal x (Cephes' logf: x = 2^e · m with m in [√½, √2),
/// a degree-9 polynomial in m - 1; within about 1 ulp). Called per row, the libm logf with its
/// switch out of AVX took a fifth of a head's time.
#[inline(always)]
unsafe fn ln<S: Simd>(x: S::V) -> S::V {
    unsafe {
        let (ef, m) = S::exponent_mantissa(x);
        let f = S::sub(m, S::set1(1.0));
        let z = S::mul(f, f);
        let mut poly = S::set1(7.037_683_6e-2);
        for c in [-1.151_461e-1, 1.167_699_9e-1, -1.242_014_1e-1, 1.424_932_3e-1, -1.666_805_8e-1, 2.000_071_4e-1, -2.499_999_4e-1, 3.333_333e-1] {
            poly = S::fma(poly, f, S::set1(c));
        }
        let mut y = S::mul(S::mul(f, z), poly);
        y = S::fma(ef, S::set1(-2.121_944_4e-4), y);
        y = S::fma(z, S::set1(-0.5), y);
        S::fma(ef, S::set1(0.693_359_4), S::add(f, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain f64 attention of the head `h` describes over q, k and v (rows h.q_rs apart in all three).
    fn reference(q: &[f32], k: &[f32], v: &[f32], h: &Head) -> (Vec<f64>, Vec<f64>) {
        let (w, lq, nk, dh, scale) = (h.q_rs, h.lq, h.nk, h.dh, h.scale);
        let (mut out, mut lse) = (vec![0f64; lq * dh], vec![0f64; lq]);
        for i in 0..lq {
            let s: Vec<f64> = (0..nk).map(|j| scale as f64 * (0..dh).map(|c| q[i * w + c] as f64 * k[j * w + c] as f64).sum::<f64>()).collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
            lse[i] = m + z.ln();
            for c in 0..dh {
                out[i * dh + c] = (0..nk).map(|j| (s[j] - m).exp() / z * v[j * w + c] as f64).sum();
            }
        }
        (out, lse)
    }

    /// Both widths (where this CPU has them) against the f64 reference, at the sampler's sizes
    /// and the edges of the tiles: one key, keys past whole vectors, 64 keys, odd query counts.
    #[test]
    fn each_width_matches_the_reference() {
        let widths = crate::cpu::simd::testing::widths();
        let mut rand = crate::cpu::simd::testing::rand(1);
        for &lanes in &widths {
            for (lq, nk, dh) in [(61usize, 61usize, 32usize), (61, 20, 32), (61, 12, 32), (61, 8, 32), (7, 1, 16), (5, 17, 48), (3, 64, 64), (1, 33, 32), (62, 64, 16)] {
                if !dh.is_multiple_of(lanes) {
                    continue;
                }
                // Rows wider than one head, as the fused q/k/v products lay them out.
                let w = dh + 8;
                let (q, k, v): (Vec<f32>, Vec<f32>, Vec<f32>) = ((0..lq * w).map(|_| rand()).collect(), (0..nk * w).map(|_| rand()).collect(), (0..nk * w).map(|_| rand()).collect());
                let scale = 1.0 / (dh as f32).sqrt();
                let head = Head { q: q.as_ptr(), q_rs: w, k: k.as_ptr(), k_rs: w, v: v.as_ptr(), v_rs: w, lq, nk, dh, scale };
                let (mut out, mut lse) = (vec![f32::NAN; lq * dh], vec![f32::NAN; lq]);
                // Safety: the width comes from this CPU's features, the rows lie in q, k and v.
                unsafe { super::head(lanes, &head, &mut Scratch::default(), out.as_mut_ptr(), dh, &mut lse) };
                let (want, want_lse) = reference(&q, &k, &v, &head);
                let worst = out.iter().zip(&want).chain(lse.iter().zip(&want_lse)).map(|(&g, &w)| (g as f64 - w).abs() / (1.0 + w.abs())).fold(0f64, f64::max);
                assert!(worst < 1e-5, "{lanes} lanes, lq {lq} nk {nk} dh {dh}: relative error {worst:e}");
            }
        }
    }

    /// Given scores (scaled already, in rows wider than the keys, as the folded text queries
    /// give them) against the same f64 reference: keys in registers (up to 4 vectors) and past
    /// them (AVX2 from 33 keys), one key, 64.
    #[test]
    fn given_scores_match_the_reference() {
        let widths = crate::cpu::simd::testing::widths();
        let mut rand = crate::cpu::simd::testing::rand(2);
        for &lanes in &widths {
            for (lq, nk, dh) in [(61usize, 20usize, 32usize), (61, 40, 32), (61, 8, 32), (7, 1, 16), (5, 64, 32), (3, 33, 16)] {
                if !dh.is_multiple_of(lanes) {
                    continue;
                }
                let w = dh + 8;
                let (q, k, v): (Vec<f32>, Vec<f32>, Vec<f32>) = ((0..lq * w).map(|_| rand()).collect(), (0..nk * w).map(|_| rand()).collect(), (0..nk * w).map(|_| rand()).collect());
                let scale = 1.0 / (dh as f32).sqrt();
                // Score rows 5 wider than the keys (their other columns garbage), and a vector
                // of slack after the last.
                let s_rs = nk + 5;
                let mut scores: Vec<f32> = (0..lq * s_rs + 16).map(|_| 1e4 * rand()).collect();
                for i in 0..lq {
                    for j in 0..nk {
                        scores[i * s_rs + j] = scale * (0..dh).map(|c| q[i * w + c] * k[j * w + c]).sum::<f32>();
                    }
                }
                let head = Head { q: q.as_ptr(), q_rs: w, k: k.as_ptr(), k_rs: w, v: v.as_ptr(), v_rs: w, lq, nk, dh, scale };
                let (mut out, mut lse) = (vec![f32::NAN; lq * dh], vec![f32::NAN; lq]);
                // Safety: the width comes from this CPU's features, the rows lie in the vectors
                // and the score rows are readable a vector past nk.
                unsafe { super::head_of_scores(lanes, scores.as_ptr(), s_rs, &head, &mut Scratch::default(), out.as_mut_ptr(), dh, &mut lse) };
                let (want, want_lse) = reference(&q, &k, &v, &head);
                let worst = out.iter().zip(&want).chain(lse.iter().zip(&want_lse)).map(|(&g, &w)| (g as f64 - w).abs() / (1.0 + w.abs())).fold(0f64, f64::max);
                assert!(worst < 1e-5, "{lanes} lanes, given scores, lq {lq} nk {nk} dh {dh}: relative error {worst:e}");
            }
        }
    }
}

