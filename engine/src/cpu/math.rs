//! f32 transcendental functions for the CPU backend, branch-free so that loops over them
//! vectorise. Each is within a few f32 ulps of the exact value; erf uses the same
//! Abramowitz & Stegun form as the shaders.
//!
//! Two copies: [`fused`] multiplies and adds in one rounding (FMA), for code compiled with
//! FMA (the AVX2 and AVX-512 bodies of `vectorised!`, which pick it): exp's polynomial is a
//! chain of multiply-adds, and fused it ran 1.7x as fast on the AMD EPYC. [`plain`] rounds
//! twice, for the baseline body, where `mul_add` would be a call into libm.

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in two (Cody–Waite) so that n·ln2 is subtracted without rounding error.
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// Adding and subtracting 1.5·2²³ rounds an f32 of magnitude below 2²² to an integer.
const ROUND: f32 = 12_582_912.0;

/// The functions over a multiply-add `madd(a, b, c) = a·b + c`.
macro_rules! functions {
    () => {
        use super::*;

        /// e^x (relative error below 2e-7; inputs below -87 give about 1e-38 instead of less).
        #[inline(always)]
        pub fn exp(x: f32) -> f32 {
            let x = x.clamp(-87.0, 88.0);
            // t = 1.5·2²³ + n with n = round(x / ln 2): n sits in t's low mantissa bits, which gives
            // 2^n without a float-to-int conversion (that would keep the loop from vectorising).
            let t = madd(x, LOG2E, ROUND);
            let n = t - ROUND;
            let r = madd(n, -LN2_LO, madd(n, -LN2_HI, x));
            // Taylor to degree 7 on |r| <= ln2/2, by Horner.
            let p = [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0].iter().fold(1.0 / 5040.0, |p, &c| madd(p, r, c));
            p * f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23)
        }

        /// The A&S 7.1.26 polynomial of erf: erf(x) = sign(x) (1 - poly(|x|) e^{-x²}).
        #[inline(always)]
        fn erf_poly(a: f32) -> f32 {
            let t = 1.0 / (1.0 + 0.327_591_1 * a);
            t * [1.421_413_7, -0.284_496_74, 0.254_829_6].iter().fold(madd(t, 1.061_405_4, -1.453_152_1), |p, &c| madd(p, t, c))
        }

        /// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7), as in elementwise.wgsl.
        #[inline(always)]
        pub fn erf(x: f32) -> f32 {
            let a = x.abs();
            (1.0 - erf_poly(a) * exp(-a * a)).copysign(x)
        }

        #[inline(always)]
        pub fn sigmoid(x: f32) -> f32 {
            1.0 / (1.0 + exp(-x))
        }

        #[inline(always)]
        pub fn gelu(x: f32) -> f32 {
            0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
        }

        /// d gelu / dx = Φ(x) + x φ(x); erf(x/√2) and φ(x) share the one e^{-x²/2}.
        #[inline(always)]
        pub fn gelu_grad(x: f32) -> f32 {
            let u = x * std::f32::consts::FRAC_1_SQRT_2;
            let e = exp(-u * u);
            let erf = (1.0 - erf_poly(u.abs()) * e).copysign(u);
            0.5 * (1.0 + erf) + x * 0.398_942_3 * e
        }

        #[inline(always)]
        pub fn silu(x: f32) -> f32 {
            x * sigmoid(x)
        }

        /// d silu / dx.
        #[inline(always)]
        pub fn silu_grad(x: f32) -> f32 {
            let s = sigmoid(x);
            s * (1.0 + x * (1.0 - s))
        }
    };
}

/// Multiply-adds in two roundings (no FMA instruction needed).
pub mod plain {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
    functions!();
}

/// Multiply-adds in one rounding: only for code compiled with FMA (so unused off x86-64, e.g. in
/// the web page's wasm build).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub mod fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
    functions!();
}

#[cfg(test)]
mod tests {
    /// A copy's name, exp and erf.
    type Copy = (&'static str, fn(f32) -> f32, fn(f32) -> f32);

    /// Both copies (the fused one's mul_add is exact in software where the test machine has no
    /// FMA, so it is checked everywhere).
    #[test]
    fn exp_and_erf_match_f64() {
        let copies: [Copy; 2] = [("plain", super::plain::exp, super::plain::erf), ("fused", super::fused::exp, super::fused::erf)];
        for (name, exp, erf) in copies {
            let mut worst = (0f64, 0f64);
            for i in -200_000..=200_000 {
                // exp over [-80, 80], erf over [-8, 8].
                let x = i as f32 * 4e-4;
                let e = (x as f64).exp();
                worst.0 = worst.0.max((exp(x) as f64 - e).abs() / e);
                let y = x / 10.0;
                worst.1 = worst.1.max((erf(y) as f64 - libm::erf(y as f64)).abs());
            }
            assert!(worst.0 < 3e-7, "{name} exp relative error {}", worst.0);
            // 1.5e-7 for the formula itself, the rest f32 rounding.
            assert!(worst.1 < 1e-6, "{name} erf absolute error {}", worst.1);
        }
    }
}
