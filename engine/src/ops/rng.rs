//! Counter-based random numbers (pcg4d + Box-Muller), identical on the GPU and the CPU.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::tensor::IdData;
use crate::{Device, Ids, Tensor};

/// rng.wgsl's `Params`: counters 0..n of one stream under a 64-bit seed.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RngParams {
    n: u32,
    stream: u32,
    seed_lo: u32,
    seed_hi: u32,
}

/// rng.wgsl's `Rows`: counters 0..n cut into rows of `per_row`, each row with its own seed.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RowsParams {
    n: u32,
    stream: u32,
    per_row: u32,
    _pad: u32,
}

const RAND_U32: KernelDef = KernelDef { name: "rand_u32", files: &["rng.wgsl"], entry: "rand_u32", buffers: &[Access::ReadWrite], params: size_of::<RngParams>() };
const RANDN: KernelDef = KernelDef { name: "randn", files: &["rng.wgsl"], entry: "randn", buffers: &[Access::Read, Access::ReadWrite], params: size_of::<RowsParams>() };
pub(crate) const KERNELS: &[&KernelDef] = &[&RAND_U32, &RANDN];

/// pcg4d of Jarzynski & Olano (2020), the same arithmetic as rng.wgsl. Plain statements, no
/// closures or array maps: those are not compiled for a `vectorised!` caller's features, and
/// the sampler's noise loop ran scalar through them.
#[inline(always)]
pub fn pcg4d(v: [u32; 4]) -> [u32; 4] {
    let [mut a, mut b, mut c, mut d] = v;
    a = a.wrapping_mul(1664525).wrapping_add(1013904223);
    b = b.wrapping_mul(1664525).wrapping_add(1013904223);
    c = c.wrapping_mul(1664525).wrapping_add(1013904223);
    d = d.wrapping_mul(1664525).wrapping_add(1013904223);
    (a, b, c, d) = pcg4d_mix(a, b, c, d);
    (a, b, c, d) = (a ^ (a >> 16), b ^ (b >> 16), c ^ (c >> 16), d ^ (d >> 16));
    (a, b, c, d) = pcg4d_mix(a, b, c, d);
    [a, b, c, d]
}

#[inline(always)]
fn pcg4d_mix(mut a: u32, mut b: u32, mut c: u32, mut d: u32) -> (u32, u32, u32, u32) {
    a = a.wrapping_add(b.wrapping_mul(d));
    b = b.wrapping_add(c.wrapping_mul(a));
    c = c.wrapping_add(a.wrapping_mul(b));
    d = d.wrapping_add(b.wrapping_mul(c));
    (a, b, c, d)
}

/// ln(x) for normal x > 0, the same f32 polynomial as rng.wgsl's `ln_poly`.
#[inline(always)]
fn ln_poly(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 255) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x7fffff) | 0x3f800000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = s * (2.0 + s2 * (0.6666667 + s2 * (0.4 + s2 * (0.2857143 + s2 * 0.2222222))));
    p + e as f32 * std::f32::consts::LN_2
}

/// cos(2 pi u) for u in [0, 1), the same f32 polynomial as rng.wgsl's `cos_turns`.
#[inline(always)]
fn cos_turns(u: f32) -> f32 {
    let q4 = u * 4.0;
    // The quadrant, kept a float: a float-to-int `as` (saturating) kept the noise loop scalar.
    let q = floor_non_negative(q4);
    let x = (q4 - q) * 1.5707964;
    let x2 = x * x;
    let c = 1.0 - x2 * 0.5 * (1.0 - x2 * 0.083333336 * (1.0 - x2 * 0.033333335 * (1.0 - x2 * 0.017857144 * (1.0 - x2 * 0.011111111 * (1.0 - x2 * 0.0075757574)))));
    let s = x * (1.0 - x2 * 0.16666667 * (1.0 - x2 * 0.05 * (1.0 - x2 * 0.023809524 * (1.0 - x2 * 0.013888889 * (1.0 - x2 * 0.009090909)))));
    // Quadrants 0..3 give c, -s, -c, s: selects rather than branches, so loops vectorise.
    let v = if q == 0.0 || q == 2.0 { c } else { s };
    if q == 1.0 || q == 2.0 { -v } else { v }
}

/// floor(x) for 0 <= x < 2²²: adding and subtracting 2²³ rounds to the nearest whole number
/// (ties to even), one less where that rounded up. No libm call, no conversion to int.
#[inline(always)]
fn floor_non_negative(x: f32) -> f32 {
    let r = (x + 8_388_608.0) - 8_388_608.0;
    if r > x { r - 1.0 } else { r }
}

/// The standard normal for counter `i` of `stream` under `seed` (Box-Muller).
#[inline(always)]
pub fn normal_at(i: u32, stream: u32, seed: u64) -> f32 {
    let r = pcg4d([i, stream, seed as u32, (seed >> 32) as u32]);
    // Through i32 (exact below 2²⁴): AVX2 has no unsigned conversion.
    let u1 = (((r[0] >> 8) as i32) as f32 + 1.0) * (1.0 / 16777216.0);
    let u2 = ((r[1] >> 8) as i32) as f32 * (1.0 / 16777216.0);
    (-2.0 * ln_poly(u1)).sqrt() * cos_turns(u2)
}

crate::cpu::vectorised! {
    /// Counters `at..at + out.len()` of [`normal_at`].
    fn normals(at: usize, stream: u32, seed: u64, out: &mut [f32]) {
        for (i, v) in out.iter_mut().enumerate() {
            *v = normal_at((at + i) as u32, stream, seed);
        }
    }
}

fn seed_words(seed: u64) -> (u32, u32) {
    (seed as u32, (seed >> 32) as u32)
}

/// Seeds of the rows of a [`Device::randn_rows`] tensor as the device wants them (two words each).
pub fn row_seeds(dev: &Device, seeds: &[u64]) -> Ids {
    dev.ids(&seeds.iter().flat_map(|&s| [s as u32, (s >> 32) as u32]).collect::<Vec<_>>())
}

impl Device {
    /// Standard normal noise of `shape`: element i is `normal_at(i, stream, seed)`.
    pub fn randn(&self, shape: &[usize], seed: u64, stream: u32) -> Tensor {
        self.randn_rows(shape, &row_seeds(self, &[seed]), stream)
    }

    /// Standard normal noise of `shape` whose leading axis has one seed per row (from
    /// [`row_seeds`]; one seed for all rows treats the tensor as one row): element c of row r is
    /// `normal_at(c, stream, seeds[r])`, so a row does not depend on the others or on their count.
    pub fn randn_rows(&self, shape: &[usize], seeds: &Ids, stream: u32) -> Tensor {
        let _t = crate::trace::op("randn");
        let out = self.empty(shape);
        let n = out.numel();
        let rows = seeds.len() / 2;
        assert!(rows >= 1 && n.is_multiple_of(rows), "randn_rows: {rows} seeds for a tensor of shape {shape:?}");
        let per_row = n / rows;
        match self {
            Device::Cpu(_) => {
                let s = seeds.cpu();
                let mut o = out.cpu_mut();
                // Chunks of elements, each cut where a row ends.
                crate::cpu::par_units(&mut o, 1, crate::cpu::MIN_CHUNK, |at, chunk| {
                    let (mut i, mut rest) = (at, chunk);
                    while !rest.is_empty() {
                        let (r, c) = (i / per_row, i % per_row);
                        let (head, tail) = rest.split_at_mut((per_row - c).min(rest.len()));
                        normals(c, stream, s[2 * r] as u64 | (s[2 * r + 1] as u64) << 32, head);
                        i += head.len();
                        rest = tail;
                    }
                });
            }
            Device::Gpu(g) => {
                if n > 0 {
                    g.dispatch(&RANDN, &RowsParams { n: u(n), stream, per_row: u(per_row), _pad: 0 }, &[seeds.buf(), out.buf()], groups_for(n, WG));
                }
            }
        }
        out
    }

    /// The raw stream: 4 words per counter, counters 0..n.
    pub fn rand_u32(&self, n: usize, seed: u64, stream: u32) -> Ids {
        let _t = crate::trace::op("rand_u32");
        match self {
            Device::Cpu(_) => {
                let (lo, hi) = seed_words(seed);
                let v = (0..n as u32).flat_map(|i| pcg4d([i, stream, lo, hi])).collect::<Vec<_>>();
                Ids::from_data(4 * n, IdData::Cpu(v))
            }
            Device::Gpu(g) => {
                let buf = g.alloc(16 * n as u64, &|| format!("{n} random words"));
                let (seed_lo, seed_hi) = seed_words(seed);
                g.dispatch(&RAND_U32, &RngParams { n: u(n), stream, seed_lo, seed_hi }, &[&buf], groups_for(n, WG));
                Ids::from_data(4 * n, IdData::Gpu(buf, g.clone()))
            }
        }
    }
}
