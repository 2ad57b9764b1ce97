//! f32 transcendental functions for the CPU backend, branch-free so that loops over them
//! vectorise. Each is within a few f32 ulps of the exact value; erf uses the same
//! Abramowitz & Stegun form as the shaders.

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in two (Cody–Waite) so that n·ln2 is subtracted without rounding error.
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// Adding and subtracting 1.5·2²³ rounds an f32 of magnitude below 2²² to an integer.
const ROUND: f32 = 12_582_912.0;

/// e^x (relative error below 2e-7; inputs below -87 give about 1e-38 instead of less).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // t = 1.5·2²³ + n with n = round(x / ln 2): n sits in t's low mantissa bits, which gives
    // 2^n without a float-to-int conversion (that would keep the loop from vectorising).
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Taylor to degree 7 on |r| <= ln2/2.
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23)
}

/// The A&S 7.1.26 polynomial of erf: erf(x) = sign(x) (1 - poly(|x|) e^{-x²}).
#[inline(always)]
fn erf_poly(a: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    t * (0.254_829_6 + t * (-0.284_496_74 + t * (1.421_413_7 + t * (-1.453_152_1 + t * 1.061_405_4))))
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

#[cfg(test)]
mod tests {
    #[test]
    fn exp_and_erf_match_f64() {
        let mut worst = (0f64, 0f64);
        for i in -200_000..=200_000 {
            // exp over [-80, 80], erf over [-8, 8].
            let x = i as f32 * 4e-4;
            let e = (x as f64).exp();
            worst.0 = worst.0.max((super::exp(x) as f64 - e).abs() / e);
            let y = x / 10.0;
            worst.1 = worst.1.max((super::erf(y) as f64 - libm::erf(y as f64)).abs());
        }
        assert!(worst.0 < 3e-7, "exp relative error {}", worst.0);
        // 1.5e-7 for the formula itself, the rest f32 rounding.
        assert!(worst.1 < 1e-6, "erf absolute error {}", worst.1);
    }
}
