//! The products of row-major A [m, k] and B [k, n] for the sampler's shapes (k up to 1024,
//! n a multiple of the vector width), on AVX2 + FMA or AVX-512, in place of gemm's. Tiles of 6
//! rows × up to 4 vectors of columns (24 accumulators of AVX-512's 32 registers; AVX2 takes 2
//! vectors, 12 of 16), over k with one vector load of each of B's columns and one broadcast of
//! each row's A value per step, over blocks of rows that stay in L2, and in each block a panel
//! of B's columns at a time for all its row tiles. Each panel (k × up to 4 vectors) is read
//! from a copy of B with its rows side by side: for a product split over the cores, the copy
//! kept on B's tensor ([`Packed`], `Tensor::kept_panels`), else one made just before the panel's
//! tiles. Read where it lies, its rows n values apart fell into few of L1's sets (2 KiB apart: 2 of the 64)
//! and came from L2 again for every tile. That copy is one pass over B, where gemm's copy of all
//! of B into its own layout cost each call as much again at these sizes; on the AVX2 AMD EPYC
//! it took the reference product [1952, 128]×[128, 512] from 87 to 165 GFLOP/s on two cores
//! (README "Sampling"). One body serves both widths through [`Simd`].

use super::simd::{Avx2, Avx512, Simd};

/// Rows of a full tile.
const ROWS: usize = 6;
/// Longest inner dimension this kernel takes (a panel of B stays in L2).
const MAX_K: usize = 1024;

/// C[m, n] (+)= A[m, k]·B[k, n]; rows `*_rs` values apart, columns adjacent.
pub(crate) struct Product {
    pub a: *const f32,
    pub a_rs: usize,
    pub b: *const f32,
    pub b_rs: usize,
    pub c: *mut f32,
    pub c_rs: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub start: Start,
}

/// What the product is added to.
#[derive(Clone, Copy)]
pub(crate) enum Start {
    Zero,
    /// C as it is.
    C,
    /// A bias row of n values (or null) plus rows of a residual laid out as C (or null), not
    /// both null: read by each tile before its product, in place of a pass that wrote them into
    /// C first (that pass took a twelfth of the step's products' time sampling 16
    /// interactions).
    BiasResidual(*const f32, *const f32),
}

// How each tile starts (a const parameter, so that each variant is compiled without branches).
const ZERO: u8 = 0;
const FROM_C: u8 = 1;
const BIAS: u8 = 2;
const RESIDUAL: u8 = 3;
const BIAS_RESIDUAL: u8 = 4;

/// The widest kernel this CPU runs for products of `n` columns over `k`: 16 lanes where
/// AVX-512 is present and n is a multiple of 16, else 8 where AVX2 and FMA are and n is a
/// multiple of 8; none past [`MAX_K`] or for an empty product.
pub(crate) fn lanes_for(n: usize, k: usize) -> Option<usize> {
    if n == 0 || k == 0 || k > MAX_K {
        return None;
    }
    match super::simd_level() {
        2 if n.is_multiple_of(16) => Some(16),
        1.. if n.is_multiple_of(8) => Some(8),
        _ => None,
    }
}

/// Runs the product with the kernel `lanes` wide.
///
/// Safety: `lanes` must come from [`lanes_for`] for this n and k, and the views must lie inside
/// their buffers.
pub(crate) unsafe fn product(lanes: usize, p: &Product) {
    // Safety: the caller's contract.
    unsafe { product_panels(lanes, p, 0..panel_count(lanes, p.n)) }
}

/// Panels of columns of a product of `n` columns by the kernel `lanes` wide (each panel is the
/// columns one pass over the rows computes).
pub(crate) fn panel_count(lanes: usize, n: usize) -> usize {
    (n / lanes).div_ceil(if lanes == 16 { AVX512_PANEL } else { AVX2_PANEL })
}

/// Vectors of columns per panel: 6 rows of tiles take 24 of AVX-512's 32 registers, 12 of
/// AVX2's 16.
const AVX512_PANEL: usize = 4;
const AVX2_PANEL: usize = 2;

/// [`product`] of the panels `panels` of C's columns only (panel i starts at column
/// i · [`panel_count`]'s width), so that threads can share one product's panels.
///
/// Safety: as [`product`].
pub(crate) unsafe fn product_panels(lanes: usize, p: &Product, panels: std::ops::Range<usize>) {
    debug_assert!(lanes == 8 || lanes == 16);
    // Safety: the features each copy was compiled for are present (the caller's contract).
    unsafe {
        if lanes == 16 {
            product_avx512(p, panels, None)
        } else {
            product_avx2(p, panels, None)
        }
    }
}

/// B's columns copied for the kernel `lanes` wide, panel after panel (each its k rows side by
/// side, 64-byte aligned), once for all the products that read them: kept on B's tensor until
/// its values are next written (`Tensor::kept_panels`).
pub(crate) struct Packed {
    values: Vec<f32>,
    start: usize,
    lanes: usize,
    k: usize,
    n: usize,
}

impl Packed {
    /// Packs B [k, n] (rows `b_rs` values apart).
    ///
    /// Safety: `lanes` must come from [`lanes_for`] for this n and k, and B must lie inside
    /// its buffer.
    pub(crate) unsafe fn new(lanes: usize, b: *const f32, b_rs: usize, k: usize, n: usize) -> Packed {
        let mut values = super::pool::take(k * n + 16);
        let start = values.as_ptr().align_offset(64);
        let dst = values[start..].as_mut_ptr();
        // Safety: the caller's contract; the scratch holds k·n values from its aligned start.
        unsafe {
            if lanes == 16 {
                pack_avx512(b, b_rs, k, 0, n, dst)
            } else {
                pack_avx2(b, b_rs, k, 0, n, dst)
            }
        }
        Packed { values, start, lanes, k, n }
    }

    /// Whether this is B [k, n] for the kernel `lanes` wide.
    pub(crate) fn holds(&self, lanes: usize, k: usize, n: usize) -> bool {
        (self.lanes, self.k, self.n) == (lanes, k, n)
    }
}

impl Drop for Packed {
    fn drop(&mut self) {
        super::pool::give(std::mem::take(&mut self.values));
    }
}

/// [`product`] with B as `packed` holds it (p.b is not read).
///
/// Safety: as [`product`]; `packed` must hold B for this product's k and n.
pub(crate) unsafe fn product_packed(p: &Product, packed: &Packed) {
    // Safety: the caller's contract.
    unsafe { product_panels_packed(p, 0..panel_count(packed.lanes, p.n), packed) }
}

/// [`product_panels`] with B as `packed` holds it (p.b is not read).
///
/// Safety: as [`product`]; `packed` must hold B for this product's k and n.
pub(crate) unsafe fn product_panels_packed(p: &Product, panels: std::ops::Range<usize>, packed: &Packed) {
    assert!(packed.k == p.k && packed.n == p.n, "product_packed: B packed as [{}, {}] for [{}, {}]", packed.k, packed.n, p.k, p.n);
    let width = if packed.lanes == 16 { AVX512_PANEL * 16 } else { AVX2_PANEL * 8 };
    // The panels from column j0 lie from j0·k on (`pack`'s layout).
    let b = Some(packed.values[packed.start + (panels.start * width).min(p.n) * p.k..].as_ptr());
    // Safety: the caller's contract.
    unsafe {
        if packed.lanes == 16 {
            product_avx512(p, panels, b)
        } else {
            product_avx2(p, panels, b)
        }
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn product_avx512(p: &Product, panels: std::ops::Range<usize>, packed: Option<*const f32>) {
    unsafe { product_with::<Avx512, AVX512_PANEL>(p, panels, packed) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn product_avx2(p: &Product, panels: std::ops::Range<usize>, packed: Option<*const f32>) {
    unsafe { product_with::<Avx2, AVX2_PANEL>(p, panels, packed) }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn pack_avx512(b: *const f32, b_rs: usize, k: usize, j0: usize, j1: usize, dst: *mut f32) {
    unsafe { pack::<Avx512, AVX512_PANEL>(b, b_rs, k, j0, j1, dst) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn pack_avx2(b: *const f32, b_rs: usize, k: usize, j0: usize, j1: usize, dst: *mut f32) {
    unsafe { pack::<Avx2, AVX2_PANEL>(b, b_rs, k, j0, j1, dst) }
}

/// B's columns j0..j1 into `dst`, panel after panel of up to W vectors: the panel of column j
/// at dst + (j - j0)·k, its k rows side by side.
#[inline(always)]
unsafe fn pack<S: Simd, const W: usize>(b: *const f32, b_rs: usize, k: usize, j0: usize, j1: usize, dst: *mut f32) {
    let l = S::LANES;
    let mut j = j0;
    while j < j1 {
        let vecs = ((j1 - j) / l).min(W);
        let dst = dst.wrapping_add((j - j0) * k);
        // (By vectors: a call of memcpy per row of 64 bytes took 10-15% of the step's perf samples.)
        for p in 0..k {
            for v in 0..vecs {
                // Safety: B's rows hold columns j..j + vecs·l, and dst k·(j1 - j0) values.
                unsafe { S::store(dst.add((p * vecs + v) * l), S::load(b.add(p * b_rs + j + v * l))) };
            }
        }
        j += vecs * l;
    }
}

/// The product with its tiles' start chosen once.
#[inline(always)]
unsafe fn product_with<S: Simd, const W: usize>(p: &Product, which: std::ops::Range<usize>, packed: Option<*const f32>) {
    let (j0, j1) = (which.start * W * S::LANES, (which.end * W * S::LANES).min(p.n));
    let (bias, residual) = match p.start {
        Start::BiasResidual(b, r) => (b, r),
        _ => (std::ptr::null(), std::ptr::null()),
    };
    unsafe {
        match p.start {
            Start::Zero => panels::<S, W, ZERO>(p, j0, j1, bias, residual, packed),
            Start::C => panels::<S, W, FROM_C>(p, j0, j1, bias, residual, packed),
            Start::BiasResidual(_, r) if r.is_null() => panels::<S, W, BIAS>(p, j0, j1, bias, residual, packed),
            Start::BiasResidual(b, _) if b.is_null() => panels::<S, W, RESIDUAL>(p, j0, j1, bias, residual, packed),
            Start::BiasResidual(..) => panels::<S, W, BIAS_RESIDUAL>(p, j0, j1, bias, residual, packed),
        }
    }
}

/// Values of A in one block of rows: each block stays in L2 while every panel of B passes over
/// it. Row after row for each panel, all of A came from L3 again per panel where it outgrew
/// the AVX2 AMD EPYC's 512 KiB of L2 (976 rows of 128 or 256: 89-95 GFLOP/s on one core
/// against 93-98 by blocks of 48-252 rows).
const BLOCK_VALUES: usize = 16384;

/// Rows of A per block for an inner dimension k: whole tiles of about [`BLOCK_VALUES`] values.
pub(crate) fn block_rows(k: usize) -> usize {
    (BLOCK_VALUES / k.max(1)).max(ROWS) / ROWS * ROWS
}

/// The columns j0..j1 by blocks of rows, and in each block panel after panel of up to W
/// vectors, tiles of [`ROWS`] rows and one of the rows left. B is read from `packed` where
/// given (the panels of columns j0..j1 as [`pack`] lays them out), else copied there first
/// into this thread's scratch where more than one tile reads it.
#[inline(always)]
unsafe fn panels<S: Simd, const W: usize, const START: u8>(p: &Product, j0: usize, j1: usize, bias: *const f32, residual: *const f32, packed: Option<*const f32>) {
    // The fields as locals: read through the reference, they kept the kernel from its registers.
    let Product { a, a_rs, b, b_rs, c, c_rs, m, k, .. } = *p;
    let l = S::LANES;
    // Where more than one tile reads a panel of B and it is not packed yet, it is copied side
    // by side first, 64-byte aligned, into this thread's scratch (see the module comment): all
    // of B's columns at once where more than one block of rows reads them, else each panel just
    // before its tiles, while it is in L1 (sampling one interaction, all of B at once: `--ab`
    // 1.053).
    let rows_per_block = block_rows(k);
    let pack_here = packed.is_none() && m > ROWS;
    let whole = m > rows_per_block;
    let mut scratch = if pack_here { PANEL.with_borrow_mut(std::mem::take) } else { Vec::new() };
    let dst = if pack_here {
        scratch.resize(k * if whole { j1 - j0 } else { W * l } + 16, 0.0);
        let dst = scratch.as_mut_ptr();
        dst.wrapping_add(dst.align_offset(64))
    } else {
        std::ptr::null_mut()
    };
    if pack_here && whole {
        // Safety: B's rows hold columns j0..j1, and the scratch k·(j1 - j0) values from its
        // aligned start.
        unsafe { pack::<S, W>(b, b_rs, k, j0, j1, dst) };
    }
    let mut i0 = 0;
    while i0 < m {
        let i1 = (i0 + rows_per_block).min(m);
        let mut j = j0;
        while j < j1 {
            let vecs = ((j1 - j) / l).min(W);
            let (b, b_rs) = match packed {
                Some(panels) => (panels.wrapping_add((j - j0) * k), vecs * l),
                None if pack_here && whole => (dst.wrapping_add((j - j0) * k) as *const f32, vecs * l),
                None if pack_here => {
                    // Safety: B's rows hold columns j..j + vecs·l, and the scratch k·W·lanes
                    // values from its aligned start.
                    unsafe { pack::<S, W>(b, b_rs, k, j, j + vecs * l, dst) };
                    (dst as *const f32, vecs * l)
                }
                None => (b.wrapping_add(j), b_rs),
            };
            let (c, bias, residual) = (c.wrapping_add(j), bias.wrapping_add(j), residual.wrapping_add(j));
            let mut i = i0;
            while i < i1 {
                // The last rows short of a full tile in one tile of theirs: as single rows, each
                // FMA chain waited on the one before (a product of 64 rows, 4 of them left over,
                // took 7-10% longer).
                let rows = (i1 - i).min(ROWS);
                let t = Tile { a: a.wrapping_add(i * a_rs), a_rs, b, b_rs, k, c: c.wrapping_add(i * c_rs), c_rs, bias, residual: residual.wrapping_add(i * c_rs) };
                // (Called through a match, not a function pointer: that would not be compiled
                // for the caller's features.)
                macro_rules! by_shape {
                    ($(($r:literal, $v:literal)),*) => {
                        match (rows, vecs.min(W)) {
                            $(($r, $v) => tile::<S, $r, $v, START>(&t),)*
                            _ => unreachable!("a tile of {rows} rows and {vecs} vectors"),
                        }
                    };
                }
                unsafe {
                    by_shape!((6, 1), (6, 2), (6, 3), (6, 4), (5, 1), (5, 2), (5, 3), (5, 4), (4, 1), (4, 2), (4, 3), (4, 4), (3, 1), (3, 2), (3, 3), (3, 4), (2, 1), (2, 2), (2, 3), (2, 4), (1, 1), (1, 2), (1, 3), (1, 4))
                }
                i += rows;
            }
            j += vecs * l;
        }
        i0 = i1;
    }
    if pack_here {
        PANEL.set(scratch);
    }
}

thread_local! {
    /// The copy of the panels of B this thread's tiles read.
    static PANEL: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One tile's pointers (the bias and residual null where its start does not read them).
#[derive(Clone, Copy)]
struct Tile {
    a: *const f32,
    a_rs: usize,
    b: *const f32,
    b_rs: usize,
    k: usize,
    c: *mut f32,
    c_rs: usize,
    bias: *const f32,
    residual: *const f32,
}

/// R rows × V vectors of C from R rows of A and V vectors of B's columns over k, added to
/// what START says.
#[inline(always)]
unsafe fn tile<S: Simd, const R: usize, const V: usize, const START: u8>(t: &Tile) {
    let Tile { a, a_rs, b, b_rs, k, c, c_rs, bias, residual } = *t;
    unsafe {
        let mut acc = [[S::zero(); V]; R];
        if START != ZERO {
            let mut row = [S::zero(); V];
            if START == BIAS || START == BIAS_RESIDUAL {
                for (v, row) in row.iter_mut().enumerate() {
                    *row = S::load(bias.add(v * S::LANES));
                }
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                for (v, acc) in acc.iter_mut().enumerate() {
                    *acc = match START {
                        FROM_C => S::load(c.add(r * c_rs + v * S::LANES)),
                        BIAS => row[v],
                        RESIDUAL => S::load(residual.add(r * c_rs + v * S::LANES)),
                        _ => S::add(row[v], S::load(residual.add(r * c_rs + v * S::LANES))),
                    };
                }
            }
        }
        for p in 0..k {
            let mut bv = [S::zero(); V];
            for (v, bv) in bv.iter_mut().enumerate() {
                *bv = S::load(b.add(p * b_rs + v * S::LANES));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = S::set1(*a.add(r * a_rs + p));
                for v in 0..V {
                    acc[v] = S::fma(x, bv[v], acc[v]);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, &acc) in acc.iter().enumerate() {
                S::store(c.add(r * c_rs + v * S::LANES), acc);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each width this CPU has against f64 sums, over row counts around the tile's 6 and past a
    /// block of rows, panels of 1 to 4 vectors and a ragged last panel, strided rows, and each
    /// start: zero, C, a bias, a residual, both; and with B packed beforehand.
    #[test]
    fn each_width_matches_f64() {
        let widths = crate::cpu::simd::testing::widths();
        let mut rand = crate::cpu::simd::testing::rand(7);
        for &lanes in &widths {
            for &(m, k, n) in &[(1, 1, lanes), (5, 3, 2 * lanes), (6, 128, 4 * lanes), (7, 37, 5 * lanes), (13, 128, 9 * lanes), (61, 256, 8 * lanes), (8, 20, 3 * lanes), (9, 64, 4 * lanes), (10, 37, lanes), (11, 16, 2 * lanes), (64, 128, 2 * lanes), (200, 128, 3 * lanes), (131, 256, 2 * lanes)] {
                for case in 0..5 {
                    // Rows of A and C (and the residual, laid out as C) a few values longer
                    // than they are used.
                    let (a_rs, c_rs) = (k + 3, n + 5);
                    let a: Vec<f32> = (0..m * a_rs).map(|_| rand()).collect();
                    let b: Vec<f32> = (0..k * n).map(|_| rand()).collect();
                    let c0: Vec<f32> = (0..m * c_rs).map(|_| rand()).collect();
                    let bias: Vec<f32> = (0..n).map(|_| rand()).collect();
                    let residual: Vec<f32> = (0..m * c_rs).map(|_| rand()).collect();
                    let null = std::ptr::null();
                    let (start, added): (Start, &dyn Fn(usize, usize) -> f64) = match case {
                        0 => (Start::Zero, &|_, _| 0.0),
                        1 => (Start::C, &|i, j| c0[i * c_rs + j] as f64),
                        2 => (Start::BiasResidual(bias.as_ptr(), null), &|_, j| bias[j] as f64),
                        3 => (Start::BiasResidual(null, residual.as_ptr()), &|i, j| residual[i * c_rs + j] as f64),
                        _ => (Start::BiasResidual(bias.as_ptr(), residual.as_ptr()), &|i, j| (bias[j] + residual[i * c_rs + j]) as f64),
                    };
                    let mut c = c0.clone();
                    let p = Product { a: a.as_ptr(), a_rs, b: b.as_ptr(), b_rs: n, c: c.as_mut_ptr(), c_rs, m, n, k, start };
                    assert_eq!(lanes_for(n, k).map(|l| l >= lanes), Some(true));
                    // Safety: this CPU has the width, and the views lie inside the vectors.
                    unsafe { product(lanes, &p) };
                    // B packed once beforehand gives the same values.
                    let mut again = c0.clone();
                    // Safety: as above.
                    unsafe {
                        let packed = Packed::new(lanes, b.as_ptr(), n, k, n);
                        product_packed(&Product { c: again.as_mut_ptr(), ..p }, &packed);
                    }
                    assert!(again == c, "{lanes} lanes, [{m}, {k}]·[{k}, {n}], start {case}: B packed beforehand differs");
                    for i in 0..m {
                        for j in 0..c_rs {
                            let want = if j >= n { c0[i * c_rs + j] as f64 } else { (0..k).map(|p| a[i * a_rs + p] as f64 * b[p * n + j] as f64).sum::<f64>() + added(i, j) };
                            let got = c[i * c_rs + j] as f64;
                            assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "{lanes} lanes, [{m}, {k}]·[{k}, {n}], start {case}: C[{i}, {j}] = {got}, want {want}");
                        }
                    }
                }
            }
        }
    }
}

