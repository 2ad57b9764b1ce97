//! The vector operations the hand-written CPU kernels (attention, the products) are written
//! over, in an AVX2 + FMA copy (8 lanes) and an AVX-512 copy (16 lanes), so that one kernel
//! body serves both widths.

use std::arch::x86_64::*;

/// Added to x·log2(e), rounds it to a whole number held in the low mantissa bits (exp's 2^n).
pub(crate) const ROUND: f32 = 12_582_912.0;

/// The vector operations of the kernels. Each is inlined into the copy compiled for its
/// features (e.g. `head_avx2`, `head_avx512`); called elsewhere they would not be.
pub(crate) trait Simd {
    type V: Copy;
    const LANES: usize;
    unsafe fn zero() -> Self::V;
    unsafe fn set1(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, x: Self::V);
    /// a·b + c.
    unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
    /// The LANES × LANES block of rows from `p` (`rs` values apart; rows `valid` and on repeat
    /// the last valid one) transposed: the vector stored at `out + c·out_rs` holds column c of
    /// the rows. By shuffles in registers: a gather per column took a sixth of a head's time.
    unsafe fn transpose(p: *const f32, rs: usize, valid: usize, out: *mut f32, out_rs: usize);
    /// The first n lanes of x, the rest `fill`.
    unsafe fn first(x: Self::V, n: usize, fill: f32) -> Self::V;
    unsafe fn max_lanes(x: Self::V) -> f32;
    unsafe fn sum_lanes(x: Self::V) -> f32;
    /// 2^n for t = n + [`ROUND`] (n whole, -127 < n < 128): n's bits moved into the exponent.
    unsafe fn pow2_rounded(t: Self::V) -> Self::V;
    /// x = 2^e · m with m in [√½, √2), for positive normal x: (e as a float, m).
    unsafe fn exponent_mantissa(x: Self::V) -> (Self::V, Self::V);
}

pub(crate) struct Avx2;

impl Simd for Avx2 {
    type V = __m256;
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn transpose(p: *const f32, rs: usize, valid: usize, out: *mut f32, out_rs: usize) {
        unsafe {
            let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(p.add(i.min(valid - 1) * rs)));
            // Pairs of rows interleaved, then pairs of pairs: lane half L of u[4k + m] holds
            // column 4L + m of rows 4k..4k + 3.
            let mut t = [_mm256_setzero_ps(); 8];
            for k in 0..4 {
                t[2 * k] = _mm256_unpacklo_ps(r[2 * k], r[2 * k + 1]);
                t[2 * k + 1] = _mm256_unpackhi_ps(r[2 * k], r[2 * k + 1]);
            }
            let mut u = [_mm256_setzero_ps(); 8];
            for k in 0..2 {
                let (a, b, c, d) = (_mm256_castps_pd(t[4 * k]), _mm256_castps_pd(t[4 * k + 1]), _mm256_castps_pd(t[4 * k + 2]), _mm256_castps_pd(t[4 * k + 3]));
                u[4 * k] = _mm256_castpd_ps(_mm256_unpacklo_pd(a, c));
                u[4 * k + 1] = _mm256_castpd_ps(_mm256_unpackhi_pd(a, c));
                u[4 * k + 2] = _mm256_castpd_ps(_mm256_unpacklo_pd(b, d));
                u[4 * k + 3] = _mm256_castpd_ps(_mm256_unpackhi_pd(b, d));
            }
            for m in 0..4 {
                _mm256_storeu_ps(out.add(m * out_rs), _mm256_permute2f128_ps::<0x20>(u[m], u[4 + m]));
                _mm256_storeu_ps(out.add((4 + m) * out_rs), _mm256_permute2f128_ps::<0x31>(u[m], u[4 + m]));
            }
        }
    }
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn set1(x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, x: __m256) {
        unsafe { _mm256_storeu_ps(p, x) }
    }
    #[inline(always)]
    unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    unsafe fn mul(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn sub(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn min(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn first(x: __m256, n: usize, fill: f32) -> __m256 {
        unsafe {
            let keep = _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
            _mm256_blendv_ps(_mm256_set1_ps(fill), x, _mm256_castsi256_ps(keep))
        }
    }
    #[inline(always)]
    unsafe fn max_lanes(x: __m256) -> f32 {
        unsafe {
            let x = _mm256_max_ps(x, _mm256_permute2f128_ps::<1>(x, x));
            let x = _mm256_max_ps(x, _mm256_permute_ps::<0b01_00_11_10>(x));
            _mm256_cvtss_f32(_mm256_max_ps(x, _mm256_permute_ps::<0b10_11_00_01>(x)))
        }
    }
    #[inline(always)]
    unsafe fn sum_lanes(x: __m256) -> f32 {
        unsafe {
            let x = _mm256_add_ps(x, _mm256_permute2f128_ps::<1>(x, x));
            let x = _mm256_add_ps(x, _mm256_permute_ps::<0b01_00_11_10>(x));
            _mm256_cvtss_f32(_mm256_add_ps(x, _mm256_permute_ps::<0b10_11_00_01>(x)))
        }
    }
    #[inline(always)]
    unsafe fn pow2_rounded(t: __m256) -> __m256 {
        unsafe {
            let n = _mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(ROUND.to_bits() as i32));
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n, _mm256_set1_epi32(127))))
        }
    }
    #[inline(always)]
    unsafe fn exponent_mantissa(x: __m256) -> (__m256, __m256) {
        unsafe {
            let bits = _mm256_castps_si256(x);
            let e = _mm256_sub_epi32(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(127));
            let m = _mm256_castsi256_ps(_mm256_or_si256(_mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)), _mm256_set1_epi32(0x3f80_0000)));
            // m in [1, 2): halve those above √2 (one more in the exponent; the mask is -1).
            let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, _mm256_set1_ps(std::f32::consts::SQRT_2));
            let m = _mm256_blendv_ps(m, _mm256_mul_ps(m, _mm256_set1_ps(0.5)), big);
            (_mm256_cvtepi32_ps(_mm256_sub_epi32(e, _mm256_castps_si256(big))), m)
        }
    }
}

pub(crate) struct Avx512;

impl Simd for Avx512 {
    type V = __m512;
    const LANES: usize = 16;
    #[inline(always)]
    unsafe fn transpose(p: *const f32, rs: usize, valid: usize, out: *mut f32, out_rs: usize) {
        unsafe {
            let r: [__m512; 16] = std::array::from_fn(|i| _mm512_loadu_ps(p.add(i.min(valid - 1) * rs)));
            // Pairs of rows interleaved, then pairs of pairs: 128-bit lane L of u[4k + m] holds
            // column 4L + m of rows 4k..4k + 3; then the 4 × 4 blocks of lanes transposed.
            let mut t = [_mm512_setzero_ps(); 16];
            for k in 0..8 {
                t[2 * k] = _mm512_unpacklo_ps(r[2 * k], r[2 * k + 1]);
                t[2 * k + 1] = _mm512_unpackhi_ps(r[2 * k], r[2 * k + 1]);
            }
            let mut u = [_mm512_setzero_ps(); 16];
            for k in 0..4 {
                let (a, b, c, d) = (_mm512_castps_pd(t[4 * k]), _mm512_castps_pd(t[4 * k + 1]), _mm512_castps_pd(t[4 * k + 2]), _mm512_castps_pd(t[4 * k + 3]));
                u[4 * k] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
                u[4 * k + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
                u[4 * k + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
                u[4 * k + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
            }
            for m in 0..4 {
                let x0 = _mm512_shuffle_f32x4::<0x44>(u[m], u[4 + m]);
                let x1 = _mm512_shuffle_f32x4::<0xEE>(u[m], u[4 + m]);
                let y0 = _mm512_shuffle_f32x4::<0x44>(u[8 + m], u[12 + m]);
                let y1 = _mm512_shuffle_f32x4::<0xEE>(u[8 + m], u[12 + m]);
                _mm512_storeu_ps(out.add(m * out_rs), _mm512_shuffle_f32x4::<0x88>(x0, y0));
                _mm512_storeu_ps(out.add((4 + m) * out_rs), _mm512_shuffle_f32x4::<0xDD>(x0, y0));
                _mm512_storeu_ps(out.add((8 + m) * out_rs), _mm512_shuffle_f32x4::<0x88>(x1, y1));
                _mm512_storeu_ps(out.add((12 + m) * out_rs), _mm512_shuffle_f32x4::<0xDD>(x1, y1));
            }
        }
    }
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        unsafe { _mm512_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn set1(x: f32) -> __m512 {
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, x: __m512) {
        unsafe { _mm512_storeu_ps(p, x) }
    }
    #[inline(always)]
    unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    unsafe fn mul(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn sub(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn min(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn first(x: __m512, n: usize, fill: f32) -> __m512 {
        unsafe { _mm512_mask_blend_ps(((1u32 << n.min(16)) - 1) as u16, _mm512_set1_ps(fill), x) }
    }
    #[inline(always)]
    unsafe fn max_lanes(x: __m512) -> f32 {
        unsafe { _mm512_reduce_max_ps(x) }
    }
    #[inline(always)]
    unsafe fn sum_lanes(x: __m512) -> f32 {
        unsafe { _mm512_reduce_add_ps(x) }
    }
    #[inline(always)]
    unsafe fn pow2_rounded(t: __m512) -> __m512 {
        unsafe {
            let n = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(ROUND.to_bits() as i32));
            _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n, _mm512_set1_epi32(127))))
        }
    }
    #[inline(always)]
    unsafe fn exponent_mantissa(x: __m512) -> (__m512, __m512) {
        unsafe {
            let bits = _mm512_castps_si512(x);
            let e = _mm512_sub_epi32(_mm512_srli_epi32::<23>(bits), _mm512_set1_epi32(127));
            let m = _mm512_castsi512_ps(_mm512_or_si512(_mm512_and_si512(bits, _mm512_set1_epi32(0x007f_ffff)), _mm512_set1_epi32(0x3f80_0000)));
            // m in [1, 2): halve those above √2 (one more in the exponent).
            let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, _mm512_set1_ps(std::f32::consts::SQRT_2));
            let m = _mm512_mask_mul_ps(m, big, m, _mm512_set1_ps(0.5));
            (_mm512_cvtepi32_ps(_mm512_mask_add_epi32(e, big, e, _mm512_set1_epi32(1))), m)
        }
    }
}

/// What the kernels' tests share: the widths to check and their random inputs.
#[cfg(test)]
pub(crate) mod testing {
    /// The kernel widths (8, 16) this CPU runs; fails where it has neither.
    pub(crate) fn widths() -> Vec<usize> {
        let widths: Vec<usize> = [8, 16].into_iter().filter(|&l| super::super::simd_level() >= if l == 16 { 2 } else { 1 }).collect();
        assert!(!widths.is_empty(), "this CPU has neither AVX2 with FMA nor AVX-512: the kernel cannot be tested here");
        widths
    }

    /// Values in [-2, 2) from a linear congruential generator seeded with `seed`.
    pub(crate) fn rand(mut seed: u64) -> impl FnMut() -> f32 {
        move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 4.0
        }
    }
}
