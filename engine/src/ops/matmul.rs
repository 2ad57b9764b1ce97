//! Matrix products: C[b] = A[b]·B[b] (+ bias) (+ residual) with optional transposes and batching.
//! The CPU side runs on all cores, through the hand-written kernel of cpu/product.rs for the
//! row-major products it takes (the forward passes) and the gemm crate for the rest. The GPU
//! side has two variants (see shaders/matmul.wgsl), picked by adapter type: register-blocked
//! for CPU adapters (lavapipe), which reads A^T and B as dense vec4 rows and so first copies
//! operands stored otherwise (a transpose of a row-major A is one cheap pass), and
//! shared-memory tiled for real GPUs, which reads any strides directly.

use super::u;
use crate::gpu::{fold_groups, groups_for, Access, GpuBuf, KernelDef, MatmulVariant, WG};
use crate::{Device, Gpu, Tensor};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// matmul.wgsl's `PackParams`: a strided [batch, rows, cols] matrix copied to dense rows of vec4s.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PackParams {
    rows: u32,
    cols: u32,
    batch: u32,
    cols4: u32,
    rs: u32,
    cs: u32,
    bs: u32,
    _pad: u32,
}

const PACK: KernelDef = KernelDef {
    name: "matmul_pack",
    files: &["matmul.wgsl"],
    entry: "matmul_pack",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<PackParams>(),
};
const TRANSPOSE: KernelDef = KernelDef {
    name: "matmul_transpose",
    files: &["matmul.wgsl"],
    entry: "matmul_transpose",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<PackParams>(),
};

/// matmul.wgsl's `Params`, shared by both variants (each reads its own strides).
#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    has_bias: u32,
    /// `matmul_tiled`: element strides of A and B.
    a_rs: u32,
    a_cs: u32,
    a_bs: u32,
    has_residual: u32,
    b_rs: u32,
    b_cs: u32,
    b_bs: u32,
    _p1: u32,
    /// `matmul_reg`: vec4 strides of A^T and B.
    lda4: u32,
    a_bs4: u32,
    ldb4: u32,
    b_bs4: u32,
    /// The tile grid, dispatched folded (see `tile_of` in the shader).
    tiles_n: u32,
    tiles_m: u32,
    batch: u32,
    _p2: u32,
}

/// `matmul_reg` with tiles of 16, 8 and 4 rows (x 8 columns) per invocation.
const REGISTER: [KernelDef; 3] = [
    KernelDef { name: "matmul_reg16", files: &["matmul.wgsl"], entry: "matmul_reg16", buffers: MATMUL_BUFFERS, params: size_of::<MatmulParams>() },
    KernelDef { name: "matmul_reg8", files: &["matmul.wgsl"], entry: "matmul_reg8", buffers: MATMUL_BUFFERS, params: size_of::<MatmulParams>() },
    KernelDef { name: "matmul_reg4", files: &["matmul.wgsl"], entry: "matmul_reg4", buffers: MATMUL_BUFFERS, params: size_of::<MatmulParams>() },
];
/// A, B, bias, residual, C.
const MATMUL_BUFFERS: &[Access] = &[Access::Read, Access::Read, Access::Read, Access::Read, Access::ReadWrite];
const TILED: KernelDef = KernelDef {
    name: "matmul_tiled",
    files: &["matmul.wgsl"],
    entry: "matmul_tiled",
    buffers: MATMUL_BUFFERS,
    params: size_of::<MatmulParams>(),
};
pub(crate) const KERNELS: &[&KernelDef] = &[&PACK, &TRANSPOSE, &REGISTER[0], &REGISTER[1], &REGISTER[2], &TILED];

/// Rows of the register kernel's tiles (matching `REGISTER`) and their speed relative to the
/// 16-row tile, as measured on lavapipe (Mesa 25, Xeon): fewer rows re-read B more often.
const REG_TILES: [(usize, f64); 3] = [(16, 1.0), (8, 0.8), (4, 0.65)];
/// Output columns of one `matmul_reg` invocation, and its workgroup width (along N).
const REG_TN: usize = 8;
const REG_WG: usize = 16;
/// Output tile of one `matmul_tiled` workgroup.
const TILE: usize = 64;

/// Options of [`Device::matmul`].
#[derive(Clone, Copy, Default)]
pub struct Matmul<'a> {
    /// A is stored as [.., K, M] and used transposed.
    pub ta: bool,
    /// B is stored as [.., N, K] and used transposed.
    pub tb: bool,
    /// Added to every row of C: [N].
    pub bias: Option<&'a Tensor>,
    /// Added to C, of C's shape: a residual connection in the product's own pass.
    pub residual: Option<&'a Tensor>,
}

/// The row work of [`Device::norm_matmul`] on A before its product: layer norm over K with its
/// optional affine, then optionally the stylization SiLU(· scale + shift).
#[derive(Clone, Copy)]
pub struct Norm<'a> {
    /// (gain, bias), each [K].
    pub affine: Option<(&'a Tensor, &'a Tensor)>,
    pub eps: f32,
    /// (scale, shift), each [S, 1, K] for A [S, L, K]: one pair per sequence.
    pub style: Option<(&'a Tensor, &'a Tensor)>,
}

/// [`Norm`] on the CPU: slices, and the rows per sequence that pick each row's style.
pub(super) struct RowNorm<'a> {
    affine: Option<(&'a [f32], &'a [f32])>,
    eps: f32,
    style: Option<(&'a [f32], &'a [f32])>,
    seq_rows: usize,
}

type Read<'t> = std::sync::RwLockReadGuard<'t, Vec<f32>>;

/// [`Norm`]'s tensors on the CPU (held while a [`RowNorm`] borrows them).
pub(super) struct NormData<'t> {
    affine: Option<(Read<'t>, Read<'t>)>,
    style: Option<(Read<'t>, Read<'t>)>,
    eps: f32,
}

impl<'t> NormData<'t> {
    pub(super) fn of(n: &Norm<'t>) -> NormData<'t> {
        NormData { affine: n.affine.map(|(g, b)| (g.cpu(), b.cpu())), style: n.style.map(|(a, b)| (a.cpu(), b.cpu())), eps: n.eps }
    }

    /// The norm over rows of sequences `seq_rows` long (each sequence its own style).
    pub(super) fn rows(&self, seq_rows: usize) -> RowNorm<'_> {
        RowNorm { affine: self.affine.as_ref().map(|(g, b)| (&g[..], &b[..])), eps: self.eps, style: self.style.as_ref().map(|(a, b)| (&a[..], &b[..])), seq_rows }
    }
}

/// Shapes and element strides of one product.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geometry {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub a_rs: usize,
    pub a_cs: usize,
    pub a_bs: usize,
    pub b_rs: usize,
    pub b_cs: usize,
    pub b_bs: usize,
}

impl Geometry {
    /// A: [M, K] or [batch, M, K] (transposed storage with `ta`); B: [K, N] shared by every batch
    /// entry, or [batch, K, N] (transposed storage with `tb`).
    fn new(a: &[usize], b: &[usize], ta: bool, tb: bool) -> Geometry {
        assert!(matches!(a.len(), 2 | 3) && matches!(b.len(), 2 | 3), "matmul takes rank 2 or 3 tensors, got {a:?} · {b:?}");
        let batch = if a.len() == 3 { a[0] } else { 1 };
        let (ar, ac) = (a[a.len() - 2], a[a.len() - 1]);
        let (br, bc) = (b[b.len() - 2], b[b.len() - 1]);
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let (kb, n) = if tb { (bc, br) } else { (br, bc) };
        assert_eq!(k, kb, "matmul {a:?}{} · {b:?}{}: inner sizes {k} and {kb} differ", if ta { "ᵀ" } else { "" }, if tb { "ᵀ" } else { "" });
        if b.len() == 3 {
            assert!(a.len() == 3 && b[0] == batch, "matmul {a:?} · {b:?}: batch sizes differ");
        }
        let (a_rs, a_cs) = if ta { (1, ac) } else { (ac, 1) };
        let (b_rs, b_cs) = if tb { (1, bc) } else { (bc, 1) };
        let b_bs = if b.len() == 3 { br * bc } else { 0 };
        Geometry { batch, m, n, k, a_rs, a_cs, a_bs: ar * ac, b_rs, b_cs, b_bs }
    }
}

impl Device {
    /// C = A·B (+ bias); the output is [M, N] or [batch, M, N] as A's rank says.
    pub fn matmul(&self, a: &Tensor, b: &Tensor, opt: Matmul) -> Tensor {
        self.matmul_then(a, b, opt, false)
    }

    /// GELU of [`Device::matmul`]'s C, for a forward pass that keeps no pre-activation
    /// (sampling): on the CPU each part applies it to its rows of C while they are in its
    /// cache, the same values as [`Device::gelu`] after; on a GPU the two ops.
    pub fn matmul_gelu(&self, a: &Tensor, b: &Tensor, opt: Matmul) -> Tensor {
        match self {
            Device::Cpu(_) => self.matmul_then(a, b, opt, true),
            Device::Gpu(_) => self.gelu(&self.matmul(a, b, opt)),
        }
    }

    /// LN(x)·B (+ bias) (+ residual), or SiLU(LN(x)·scale + shift)·B with `norm.style`, for a
    /// forward pass that keeps neither the normalised rows nor their statistics (sampling): on
    /// the CPU the product is split by rows and each part normalises its own rows of x just
    /// before it multiplies them, one job instead of two with the rows in its cache, with the
    /// values of [`Device::layer_norm`] or [`Device::layer_norm_scale_shift_silu`] then
    /// [`Device::matmul`]; on a GPU those ops. x is [S, L, K] (or [rows, K] without a style),
    /// B is [K, N] and C has x's shape with N last.
    pub fn norm_matmul(&self, x: &Tensor, norm: Norm, b: &Tensor, opt: Matmul) -> Tensor {
        assert!(!opt.ta && !opt.tb && b.rank() == 2, "norm_matmul: A·B with B [K, N], got B {:?} (transposes {} {})", b.shape(), opt.ta, opt.tb);
        let k = x.dim(-1);
        assert!(k > 0, "norm_matmul: layer norm over rows of x {:?} with no values", x.shape());
        let rows = x.numel() / k;
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = b.dim(-1);
        let Device::Cpu(cpu) = self else {
            let normed = match norm.style {
                Some((scale, shift)) => self.layer_norm_scale_shift_silu(x, norm.affine, norm.eps, scale, shift),
                None => self.layer_norm(x, norm.affine, norm.eps),
            };
            return self.matmul(&normed.reshape(&[rows, k]), b, opt).reshape(&shape);
        };
        let _t = crate::trace::op("norm_matmul");
        let g = Geometry::new(&[rows, k], b.shape(), false, false);
        crate::trace::record_matmul(&[rows, k], b.shape(), false, false, opt.bias.is_some());
        if let Some((gain, bias)) = norm.affine {
            assert!(gain.numel() == k && bias.numel() == k, "norm_matmul: layer norm over {k}: gain {:?}, bias {:?}", gain.shape(), bias.shape());
        }
        let seq_rows = match norm.style {
            Some((scale, shift)) => {
                assert!(x.rank() == 3 && scale.numel() == x.shape()[0] * k && shift.numel() == scale.numel(), "norm_matmul: x {:?} needs a scale and shift of [{}, 1, {k}], got {:?} and {:?}", x.shape(), x.shape()[0], scale.shape(), shift.shape());
                x.shape()[1]
            }
            None => rows,
        };
        if let Some(bias) = opt.bias {
            assert_eq!(bias.numel(), g.n, "norm_matmul bias {:?} for {} columns", bias.shape(), g.n);
        }
        if let Some(r) = opt.residual {
            assert_eq!(r.numel(), rows * g.n, "norm_matmul residual {:?} for an output {shape:?}", r.shape());
        }
        let c = self.empty(&shape);
        let (bias, residual) = (opt.bias.map(|t| t.cpu()), opt.residual.map(|t| t.cpu()));
        let norm_data = NormData::of(&norm);
        let row_norm = norm_data.rows(seq_rows.max(1));
        matmul_cpu(cpu, &g, &x.cpu(), b, &b.cpu(), bias.as_deref().map(|v| &v[..]), residual.as_deref().map(|v| &v[..]), false, Some(&row_norm), &mut c.cpu_mut());
        c
    }

    fn matmul_then(&self, a: &Tensor, b: &Tensor, opt: Matmul, gelu: bool) -> Tensor {
        let _t = crate::trace::op("matmul");
        let g = Geometry::new(a.shape(), b.shape(), opt.ta, opt.tb);
        if let Some(bias) = opt.bias {
            assert_eq!(bias.numel(), g.n, "matmul bias {:?} for {} columns", bias.shape(), g.n);
        }
        crate::trace::record_matmul(a.shape(), b.shape(), opt.ta, opt.tb, opt.bias.is_some());
        let shape: Vec<usize> = if a.rank() == 3 { vec![g.batch, g.m, g.n] } else { vec![g.m, g.n] };
        if let Some(r) = opt.residual {
            assert_eq!(r.numel(), g.batch * g.m * g.n, "matmul residual {:?} for an output {shape:?}", r.shape());
        }
        let c = self.empty(&shape);
        match self {
            Device::Cpu(cpu) => {
                let (bias, residual) = (opt.bias.map(|t| t.cpu()), opt.residual.map(|t| t.cpu()));
                matmul_cpu(cpu, &g, &a.cpu(), b, &b.cpu(), bias.as_deref().map(|v| &v[..]), residual.as_deref().map(|v| &v[..]), gelu, None, &mut c.cpu_mut())
            }
            Device::Gpu(gpu) => matmul_gpu(gpu, &g, a.buf(), b.buf(), opt.bias.map(|t| t.buf()), opt.residual.map(|t| t.buf()), c.buf()),
        }
        c
    }
}

fn matmul_gpu(gpu: &Gpu, g: &Geometry, a: &GpuBuf, b: &GpuBuf, bias: Option<&GpuBuf>, residual: Option<&GpuBuf>, c: &GpuBuf) {
    let base = MatmulParams { m: u(g.m), n: u(g.n), k: u(g.k), has_bias: bias.is_some() as u32, has_residual: residual.is_some() as u32, batch: u(g.batch), ..Default::default() };
    let (bias, residual) = (bias.unwrap_or(&gpu.dummy), residual.unwrap_or(&gpu.dummy));
    // One workgroup per output tile, the grid folded into at most 65535 per axis.
    let grid = |tiles_n: usize, tiles_m: usize| (u(tiles_n), u(tiles_m), fold_groups(tiles_n * tiles_m * g.batch));
    match gpu.matmul_variant() {
        MatmulVariant::Register => {
            let tm = register_tile_rows(g.batch, g.m, g.n);
            // A^T as k-major rows of vec4s, padded to whole tiles: A stored transposed is that
            // already when M is a multiple of the tile height.
            let packed_a;
            let (at, lda4, a_bs4) = if g.a_rs == 1 && g.a_cs == g.m && g.m.is_multiple_of(tm) {
                (a, g.m / 4, g.a_bs / 4)
            } else {
                let mp = g.m.next_multiple_of(tm);
                packed_a = pack(gpu, a, g.batch, g.k, g.m, mp, g.a_cs, g.a_rs, g.a_bs);
                (&packed_a, mp / 4, g.k * mp / 4)
            };
            // B as rows of vec4s along N: row-major B with N % 4 == 0 is that already.
            let packed_b;
            let (bq, ldb4, b_bs4) = if g.b_cs == 1 && g.b_rs == g.n && g.n.is_multiple_of(4) {
                (b, g.n / 4, g.b_bs / 4)
            } else {
                let shared = g.b_bs == 0;
                packed_b = pack(gpu, b, if shared { 1 } else { g.batch }, g.k, g.n, g.n.next_multiple_of(4), g.b_rs, g.b_cs, g.b_bs);
                (&packed_b, g.n.div_ceil(4), if shared { 0 } else { g.k * g.n.div_ceil(4) })
            };
            let kernel = &REGISTER[REG_TILES.iter().position(|&(rows, _)| rows == tm).unwrap()];
            let (tiles_n, tiles_m, groups) = grid(g.n.div_ceil(REG_TN * REG_WG), g.m.div_ceil(tm));
            let p = MatmulParams { lda4: u(lda4), a_bs4: u(a_bs4), ldb4: u(ldb4), b_bs4: u(b_bs4), tiles_n, tiles_m, ..base };
            gpu.dispatch(kernel, &p, &[at, bq, bias, residual, c], groups);
        }
        MatmulVariant::Tiled => {
            let (tiles_n, tiles_m, groups) = grid(g.n.div_ceil(TILE), g.m.div_ceil(TILE));
            let p = MatmulParams { a_rs: u(g.a_rs), a_cs: u(g.a_cs), a_bs: u(g.a_bs), b_rs: u(g.b_rs), b_cs: u(g.b_cs), b_bs: u(g.b_bs), tiles_n, tiles_m, ..base };
            gpu.dispatch(&TILED, &p, &[a, b, bias, residual, c], groups);
        }
    }
}

static FORCED_TILE: AtomicUsize = AtomicUsize::new(0);
static GEMM_ONLY: AtomicBool = AtomicBool::new(false);

/// Makes the CPU backend's products run through the gemm crate even where its own kernel
/// applies (`on`), or not: lets a benchmark time the gemm crate's rate beside the kernel's.
pub fn force_gemm(on: bool) {
    GEMM_ONLY.store(on, Ordering::Relaxed);
}

/// Makes the register-blocked variant use tiles of `rows` (16, 8 or 4) rows for every product,
/// or (None) pick per product again: lets tests and benchmarks cover each tile on one adapter.
pub fn force_register_tile(rows: Option<usize>) {
    let rows = rows.unwrap_or(0);
    assert!(rows == 0 || REG_TILES.iter().any(|t| t.0 == rows), "register tiles have {:?} rows, not {rows}", REG_TILES.map(|t| t.0));
    FORCED_TILE.store(rows, Ordering::Relaxed);
}

/// Rows of the register kernel's tile for a product of `batch` [M, K]x[K, N]. Lavapipe runs each workgroup on one of
/// its threads (one per core), so a product of few workgroups leaves cores idle: a shorter tile
/// is slower per flop but may give more workgroups. Pick the shortest estimated time, modelled as
/// (workgroups per thread, rounded up) x rows per tile / relative speed of that tile.
pub fn register_tile_rows(batch: usize, m: usize, n: usize) -> usize {
    let forced = FORCED_TILE.load(Ordering::Relaxed);
    if forced != 0 {
        return forced;
    }
    let threads = std::thread::available_parallelism().map(|t| t.get()).unwrap_or(1);
    let cols = n.div_ceil(REG_TN * REG_WG);
    let cost = |&(rows, speed): &(usize, f64)| (batch * m.div_ceil(rows) * cols).div_ceil(threads) as f64 * rows as f64 / speed;
    let best = REG_TILES.iter().fold(REG_TILES[0], |best, t| if cost(t) < cost(&best) { *t } else { best });
    best.0
}

/// A dense copy [batch, rows, padded] (padded >= cols, a multiple of 4) of the strided matrix whose
/// element (r, c) of batch entry i is `src[i * bs + r * rs + c * cs]`; padding columns are zero.
#[allow(clippy::too_many_arguments)]
fn pack(gpu: &Gpu, src: &GpuBuf, batch: usize, rows: usize, cols: usize, padded: usize, rs: usize, cs: usize, bs: usize) -> GpuBuf {
    let cols4 = padded / 4;
    let out = gpu.alloc(16 * (batch * rows * cols4) as u64, &|| format!("matmul operand packed to [{batch}, {rows}, {}]", 4 * cols4));
    let w = PackParams { rows: u(rows), cols: u(cols), batch: u(batch), cols4: u(cols4), rs: u(rs), cs: u(cs), bs: u(bs), _pad: 0 };
    if rs == 1 && cs == rows && rows.is_multiple_of(4) {
        gpu.dispatch(&TRANSPOSE, &w, &[src, &out], groups_for(batch * rows / 4 * cols4, WG));
        return out;
    }
    gpu.dispatch(&PACK, &w, &[src, &out], groups_for(batch * rows.div_ceil(4) * cols4, WG));
    out
}

/// How the CPU backend splits one product over its worker team.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CpuSplit {
    /// Stretches of K, whose partial products are then added (in a fixed order).
    K,
    /// One batch entry per part.
    Batch,
    /// Blocks of rows of C (per batch entry).
    Rows,
    /// Blocks of columns of C (per batch entry).
    Columns,
}

/// The split of a CPU product and the number of parts it runs in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuPlan {
    pub split: CpuSplit,
    pub parts: usize,
    /// K positions (split K) or rows or columns (per batch entry) of each part but the last.
    pub per: usize,
}

/// The plan [`Device::matmul`] follows on a CPU backend that splits products into `parts`
/// parts, for A and B of these shapes (see [`Matmul`] for `ta` and `tb`).
pub fn cpu_plan(a: &[usize], b: &[usize], ta: bool, tb: bool, parts: usize) -> CpuPlan {
    plan_cpu(&Geometry::new(a, b, ta, tb), parts)
}

fn plan_cpu(g: &Geometry, parts: usize) -> CpuPlan {
    let parts = if g.m * g.n * g.k >= 1 << 18 { parts } else { 1 };
    // A small output with a long inner dimension (weight gradients: K = all rows of a batch)
    // leaves little to split in C; split K instead and add the partial products.
    if parts > 1 && g.batch == 1 && g.m * g.n <= 1 << 16 && g.k >= 4 * g.m.max(g.n) {
        // Stretches of whole `per` positions: fewer parts than asked when that does not divide K.
        let per = g.k.div_ceil(parts);
        return CpuPlan { split: CpuSplit::K, parts: g.k.div_ceil(per), per };
    }
    if g.batch >= parts {
        return CpuPlan { split: CpuSplit::Batch, parts: g.batch, per: 1 };
    }
    // Rows of C in one run per part, as the row-wise ops around the product split them, so that
    // each core multiplies the rows it wrote (sampling one interaction, 61 rows per core ran 6%
    // faster than half the columns each, --ab 0.938); columns when there are few rows, or many
    // more columns than rows: then each core reads only its share of B (the stylization product
    // [128, 512]×[512, 4096], sampling 16 interactions: --ab columns / rows 0.959, 12 rounds).
    if g.m >= g.n || (g.m >= 32 * parts && g.n <= 4 * g.m) {
        return rows_plan(g.m, parts);
    }
    let per = g.n.div_ceil(parts).next_multiple_of(16).min(g.n).max(1);
    CpuPlan { split: CpuSplit::Columns, parts: g.n.div_ceil(per), per }
}

/// `m` rows in one run per part.
fn rows_plan(m: usize, parts: usize) -> CpuPlan {
    let per = m.div_ceil(parts).max(1);
    CpuPlan { split: CpuSplit::Rows, parts: m.div_ceil(per), per }
}

/// The plan of a product whose parts normalise their rows of A: one run of rows per part
/// whatever the shape (split otherwise, a part would normalise rows another part has too).
fn plan_normalised(g: &Geometry, parts: usize) -> CpuPlan {
    assert_eq!(g.batch, 1, "a row-normalised product takes a 2-d A");
    rows_plan(g.m, if g.m * g.n * g.k >= 1 << 18 { parts } else { 1 })
}

/// C = A·B (+ bias) (+ residual), then GELU of C with `gelu`; A's rows first normalised with
/// `norm` (by the part that multiplies them). `b` holds the values of `b_tensor` (whose
/// panels for the kernel are kept on it: [`Tensor::kept_panels`]).
#[allow(clippy::too_many_arguments)]
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
fn matmul_cpu(cpu: &crate::Cpu, g: &Geometry, a: &[f32], b_tensor: &Tensor, b: &[f32], bias: Option<&[f32]>, residual: Option<&[f32]>, gelu: bool, norm: Option<&RowNorm>, c: &mut [f32]) {
    let plan = match norm {
        Some(_) => plan_normalised(g, cpu.matmul_parts()),
        None => plan_cpu(g, cpu.matmul_parts()),
    };
    #[cfg(target_arch = "x86_64")]
    if g.batch == 1 && plan.parts > 1 && (plan.split == CpuSplit::Rows || (plan.split == CpuSplit::Columns && !gelu)) {
        if let Some(lanes) = own_kernel_lanes(g) {
            by_panels(g, lanes, plan, a, &b_tensor.kept_panels(b, lanes, g.k, g.n), bias, residual, gelu, norm, c);
            return;
        }
    }
    let per = plan.per;
    // Parts that own whole rows of C start their product from the bias and the residual of
    // those rows (the kernel reads them into its tiles; gemm adds to them in its own pass over
    // C, written just before); other splits write them into C first and add to it (split K adds
    // its partial products to C in the same way).
    let accumulate = bias.is_some() || residual.is_some();
    let fills_own_rows = matches!(plan.split, CpuSplit::Rows | CpuSplit::Batch);
    if accumulate && !fills_own_rows {
        crate::cpu::par_units(c, g.n, crate::cpu::MIN_CHUNK, |r0, rows| fill_rows(rows, bias, residual.map(|r| &r[r0 * g.n..r0 * g.n + rows.len()]), g.n));
    }
    // Pointers cross threads as addresses; the parts below touch disjoint pieces of C.
    let (pa, pb, pc, len_c) = (a.as_ptr() as usize, b.as_ptr() as usize, c.as_mut_ptr() as usize, c.len());
    // Rows r0..r1 of C (all batch entries' rows counted in order), passed through GELU after a
    // part's product.
    // Safety: the caller's part alone writes these rows of C, which lie inside it.
    let own_rows = |r0: usize, r1: usize| {
        debug_assert!(r1 * g.n <= len_c);
        unsafe { std::slice::from_raw_parts_mut((pc as *mut f32).add(r0 * g.n), (r1 - r0) * g.n) }
    };
    // What the product of rows r0.. of C is added to.
    let onto_rows = |r0: usize| Onto::Rows(bias, residual.map(|r| &r[r0 * g.n..]));
    let onto = if accumulate { Onto::C } else { Onto::Zero };
    let gelu_own = |r0: usize, r1: usize| {
        if gelu {
            gelu_rows(own_rows(r0, r1));
        }
    };
    let none = gemm::Parallelism::None;
    match plan.split {
        CpuSplit::K => {
            let parts: Vec<std::sync::Mutex<Vec<f32>>> = (0..plan.parts).map(|_| Default::default()).collect();
            crate::cpu::parallel(plan.parts, |t| {
                let (k0, k1) = (t * per, ((t + 1) * per).min(g.k));
                let mut part = vec![0f32; g.m * g.n];
                // Safety: the geometry was checked against the tensors' shapes and k0 < k1 <= K,
                // so every strided access of gemm stays inside a, b and this part's own buffer.
                unsafe { gemm_view(g, g.m, g.n, k1 - k0, (pa as *const f32).add(k0 * g.a_cs), (pb as *const f32).add(k0 * g.b_rs), part.as_mut_ptr(), Onto::Zero, none) };
                *parts[t].lock().unwrap() = part;
            });
            let parts: Vec<Vec<f32>> = parts.into_iter().map(|p| p.into_inner().unwrap()).collect();
            if !accumulate {
                c.fill(0.0);
            }
            for p in &parts {
                c.iter_mut().zip(p).for_each(|(c, &x)| *c += x);
            }
        }
        CpuSplit::Batch => crate::cpu::parallel(g.batch, |bi| {
            // Safety: as above, for batch entry bi, which this part alone writes.
            unsafe { gemm_view(g, g.m, g.n, g.k, (pa as *const f32).add(bi * g.a_bs), (pb as *const f32).add(bi * g.b_bs), (pc as *mut f32).add(bi * g.m * g.n), onto_rows(bi * g.m), none) };
            gelu_own(bi * g.m, (bi + 1) * g.m);
        }),
        CpuSplit::Rows | CpuSplit::Columns => {
            let len = if plan.split == CpuSplit::Rows { g.m } else { g.n };
            for bi in 0..g.batch {
                crate::cpu::parallel(plan.parts, |t| {
                    let (r0, r1) = (t * per, ((t + 1) * per).min(len));
                    let (a0, b0, c0) = (bi * g.a_bs, bi * g.b_bs, bi * g.m * g.n);
                    if let Some(norm) = norm {
                        // Rows r0..r1 of A normalised into this part's scratch, which the product reads.
                        norm_product_rows(&a[r0 * g.k..r1 * g.k], r0, g.k, norm, b, g.n, bias, residual.map(|r| &r[r0 * g.n..]), own_rows(r0, r1));
                        gelu_own(r0, r1);
                        return;
                    }
                    // Safety: as above, for the rows (or columns) r0..r1 of C, which this part alone writes.
                    unsafe {
                        if plan.split == CpuSplit::Rows {
                            gemm_view(g, r1 - r0, g.n, g.k, (pa as *const f32).add(a0 + r0 * g.a_rs), (pb as *const f32).add(b0), (pc as *mut f32).add(c0 + r0 * g.n), onto_rows(bi * g.m + r0), none);
                        } else {
                            gemm_view(g, g.m, r1 - r0, g.k, (pa as *const f32).add(a0), (pb as *const f32).add(b0 + r0 * g.b_cs), (pc as *mut f32).add(c0 + r0), onto, none);
                        }
                    }
                    if plan.split == CpuSplit::Rows {
                        gelu_own(bi * g.m + r0, bi * g.m + r1);
                    }
                });
            }
        }
    }
    // Parts that own no whole rows leave the activation to a pass of its own.
    if gelu && !fills_own_rows {
        crate::cpu::par_units(c, g.n, crate::cpu::MIN_CHUNK_SLOW, |_, rows| gelu_rows(rows));
    }
}

/// The width of the hand-written kernel (`cpu::product`) where it takes the product of `g`.
#[cfg(target_arch = "x86_64")]
fn own_kernel_lanes(g: &Geometry) -> Option<usize> {
    (g.a_cs == 1 && g.b_cs == 1 && !GEMM_ONLY.load(Ordering::Relaxed)).then(|| crate::cpu::product::lanes_for(g.n, g.k)).flatten()
}

/// A split by rows or by columns on the hand-written kernel, over B's kept panels, in units
/// that threads share (`cpu::parallel_units`): each part's thread normalises its rows of A
/// (where `norm` says; split by rows), and its units are blocks of its rows, each over all of
/// B, where it has more rows than a block, else panels of columns over all its rows (split
/// by columns over more rows than a block, groups of panels whose B stays in L2). A
/// thread done with its own part takes the last units of the other's; GELU follows each block
/// of rows, or a part's last panel (split by rows). By columns, each core reads only its share
/// of B: the stylization product [128, 512]×[512, 4096] ran 20-35% faster alone as 128 rows by
/// half the columns than as 64 rows by all of them.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn by_panels(g: &Geometry, lanes: usize, plan: CpuPlan, a: &[f32], b: &crate::cpu::product::Packed, bias: Option<&[f32]>, residual: Option<&[f32]>, gelu: bool, norm: Option<&RowNorm>, c: &mut [f32]) {
    use crate::cpu::product::{block_rows, panel_count, product_panels_packed, Product, Start};
    let panels = panel_count(lanes, g.n);
    // Each part's rows and units: split by rows into parts of more rows than a block, blocks of
    // rows (each over all of B); else panels.
    let block = block_rows(g.k);
    let by_blocks = plan.split == CpuSplit::Rows && plan.per > block;
    let parts: Vec<((usize, usize), (usize, usize))> = match plan.split {
        CpuSplit::Rows => (0..plan.parts)
            .map(|t| {
                let (r0, r1) = (t * plan.per, ((t + 1) * plan.per).min(g.m));
                ((r0, r1), (0, if by_blocks { (r1 - r0).div_ceil(block) } else { panels }))
            })
            .collect(),
        _ => {
            assert!(norm.is_none() && !gelu, "a product split by columns normalises no rows and applies no GELU");
            let per = panels.div_ceil(plan.parts);
            (0..panels.div_ceil(per)).map(|t| ((0, g.m), (t * per, ((t + 1) * per).min(panels)))).collect()
        }
    };
    // Split by columns over more rows than a block, a unit is a group of panels whose columns
    // of B (about GROUP_VALUES of them) stay in L2 while each block of A's rows passes over all
    // of them: a panel a unit read all of A again for each panel. The stylization product
    // [512, 512]×[512, 4096] (16 interactions) replayed alone at 179-185 GFLOP/s against
    // 166-172, and took 2.4% of the step against 2.6%.
    let group = if plan.split == CpuSplit::Columns && g.m > block { (GROUP_VALUES / (g.n.div_ceil(panels) * g.k)).max(1) } else { 1 };
    // Each part's normalised rows, written by its thread before its units can be taken.
    let mut normed: Vec<Vec<f32>> = match norm {
        Some(_) => parts.iter().map(|((r0, r1), _)| crate::cpu::pool::take((r1 - r0) * g.k)).collect(),
        None => Vec::new(),
    };
    // Pointers cross threads as addresses: part t's thread alone writes normed[t] (before it
    // opens its units), and each unit's piece of C is written by one thread.
    let normed_at: Vec<usize> = normed.iter_mut().map(|v| v.as_mut_ptr() as usize).collect();
    let (pa, pc) = (a.as_ptr() as usize, c.as_mut_ptr() as usize);
    let (bias_at, residual_at) = (bias.map_or(0, |v| v.as_ptr() as usize), residual.map_or(0, |v| v.as_ptr() as usize));
    crate::cpu::parallel_units(
        parts.len(),
        |t| (parts[t].1 .1 - parts[t].1 .0).div_ceil(group),
        |t| {
            if let Some(norm) = norm {
                let (r0, r1) = parts[t].0;
                // Safety: normed[t] holds (r1 - r0)·k values and only this part writes it.
                let out = unsafe { std::slice::from_raw_parts_mut(normed_at[t] as *mut f32, (r1 - r0) * g.k) };
                normalise_rows(&a[r0 * g.k..r1 * g.k], g.k, r0, norm, out);
            }
        },
        |t, u| {
            let ((r0, r1), (p0, p1)) = parts[t];
            // By blocks, unit u is a block of the part's rows.
            let (r0, r1, first) = if by_blocks { (r0 + u * block, (r0 + (u + 1) * block).min(r1), u * block) } else { (r0, r1, 0) };
            let (a, a_rs) = if norm.is_some() { ((normed_at[t] as *const f32).wrapping_add(first * g.k), g.k) } else { ((pa as *const f32).wrapping_add(r0 * g.a_rs), g.a_rs) };
            let start = if bias.is_none() && residual.is_none() {
                Start::Zero
            } else {
                let r = if residual_at == 0 { std::ptr::null() } else { (residual_at as *const f32).wrapping_add(r0 * g.n) };
                Start::BiasResidual(bias_at as *const f32, r)
            };
            let p = Product { a, a_rs, b: std::ptr::null(), b_rs: g.n, c: (pc as *mut f32).wrapping_add(r0 * g.n), c_rs: g.n, m: r1 - r0, n: g.n, k: g.k, start };
            let units = if by_blocks { 0..panels } else { p0 + u * group..(p0 + (u + 1) * group).min(p1) };
            // Safety: the geometry was checked against the tensors, rows r0..r1 of A (or of
            // the normalised copy) and C lie inside them, and B was packed as [k, n].
            unsafe { product_panels_packed(&p, units, b) };
            if gelu && by_blocks {
                // GELU of a block's rows while they are in L2 (after all of a part's rows, 1 MB
                // of them sampling 16 interactions, it read them back from L3: 11.1-11.5% of
                // the step against 10.7-10.9%).
                // Safety: this unit's rows of C are done, and no other thread touches them.
                gelu_rows(unsafe { std::slice::from_raw_parts_mut((pc as *mut f32).add(r0 * g.n), (r1 - r0) * g.n) });
            }
        },
        |t| {
            if gelu && !by_blocks {
                let (r0, r1) = parts[t].0;
                // Safety: every panel of these rows is done, and no other thread touches them.
                gelu_rows(unsafe { std::slice::from_raw_parts_mut((pc as *mut f32).add(r0 * g.n), (r1 - r0) * g.n) });
            }
        },
    );
    normed.into_iter().for_each(crate::cpu::pool::give);
}

/// Values of B a unit of a product split by columns covers (256 KiB, half of the AVX2 AMD
/// EPYC's L2).
#[cfg(target_arch = "x86_64")]
const GROUP_VALUES: usize = 65536;

/// What a piece's product is added to.
#[derive(Clone, Copy)]
enum Onto<'a> {
    Zero,
    /// C as it is.
    C,
    /// The bias (a row of n) and residual rows (from the piece's first row, n wide) where
    /// given: the piece is whole rows of C.
    Rows(Option<&'a [f32]>, Option<&'a [f32]>),
}

/// C = A·B + what `onto` says over an [m, k] piece of A, a [k, n] piece of B and the [m, n]
/// piece of C they make, with the strides of `g` (C's rows are g.n apart): by the hand-written
/// kernel (`cpu::product`) where it applies (A and B stored by rows, n a multiple of the vector
/// width, k up to 1024; the sampler's forward products), else by gemm's.
///
/// Safety: the pointers must start pieces that lie inside their buffers.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_view(g: &Geometry, m: usize, n: usize, k: usize, a: *const f32, b: *const f32, c: *mut f32, onto: Onto, par: gemm::Parallelism) {
    #[cfg(target_arch = "x86_64")]
    if g.a_cs == 1 && g.b_cs == 1 && !GEMM_ONLY.load(Ordering::Relaxed) {
        if let Some(lanes) = crate::cpu::product::lanes_for(n, k) {
            use crate::cpu::product::{Product, Start};
            let start = match onto {
                Onto::Zero | Onto::Rows(None, None) => Start::Zero,
                Onto::C => Start::C,
                Onto::Rows(bias, residual) => {
                    debug_assert!(n == g.n && bias.is_none_or(|b| b.len() == n) && residual.is_none_or(|r| r.len() >= m * n));
                    Start::BiasResidual(bias.map_or(std::ptr::null(), |b| b.as_ptr()), residual.map_or(std::ptr::null(), |r| r.as_ptr()))
                }
            };
            let p = Product { a, a_rs: g.a_rs, b, b_rs: g.b_rs, c, c_rs: g.n, m, n, k, start };
            // Safety: the caller's pieces lie inside their buffers; lanes_for chose the width.
            unsafe { crate::cpu::product::product(lanes, &p) };
            return;
        }
    }
    let accumulate = match onto {
        Onto::Zero | Onto::Rows(None, None) => false,
        Onto::C => true,
        Onto::Rows(bias, residual) => {
            // Safety: the piece is m whole rows of C (the caller's contract).
            fill_rows(unsafe { std::slice::from_raw_parts_mut(c, m * g.n) }, bias, residual.map(|r| &r[..m * g.n]), g.n);
            true
        }
    };
    unsafe {
        gemm::gemm(
            m, n, k,
            c, 1, g.n as isize, accumulate,
            a, g.a_cs as isize, g.a_rs as isize,
            b, g.b_cs as isize, g.b_rs as isize,
            1.0, 1.0, false, false, false, par,
        );
    }
}

/// One part's share of [`Device::norm_matmul`] on the calling thread: the rows `x` of k values
/// (the first of them row `r0` of the whole A) normalised by `norm`, times w [k, n], plus the
/// bias and the residual rows (of n), into `out` (rows of n).
#[allow(clippy::too_many_arguments)]
pub(super) fn norm_product_rows(x: &[f32], r0: usize, k: usize, norm: &RowNorm, w: &[f32], n: usize, bias: Option<&[f32]>, residual: Option<&[f32]>, out: &mut [f32]) {
    let rows = x.len() / k;
    assert!(w.len() == k * n && out.len() == rows * n && bias.is_none_or(|b| b.len() == n) && residual.is_none_or(|r| r.len() >= out.len()), "norm_product_rows: {rows} rows of {k} times [{k}, {n}] into {} values", out.len());
    let mut normed = crate::cpu::pool::take(rows * k);
    normalise_rows(x, k, r0, norm, &mut normed);
    let g = Geometry::new(&[rows, k], &[k, n], false, false);
    // Safety: the normalised rows, w and out hold [rows, k], [k, n] and [rows, n] (checked above).
    unsafe { gemm_view(&g, rows, n, k, normed.as_ptr(), w.as_ptr(), out.as_mut_ptr(), Onto::Rows(bias, residual), gemm::Parallelism::None) };
    crate::cpu::pool::give(normed);
}

/// [`norm_product_rows`] with w packed beforehand for the kernel (`cpu::product`), as the
/// products of the attention sub-layers take it (kept on the weight: `Tensor::kept_panels`).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) fn norm_product_rows_packed(x: &[f32], r0: usize, k: usize, norm: &RowNorm, w: &crate::cpu::product::Packed, n: usize, bias: Option<&[f32]>, residual: Option<&[f32]>, out: &mut [f32]) {
    use crate::cpu::product::{product_packed, Product, Start};
    let rows = x.len() / k;
    assert!(out.len() == rows * n && bias.is_none_or(|b| b.len() == n) && residual.is_none_or(|r| r.len() >= out.len()), "norm_product_rows_packed: {rows} rows of {k} times [{k}, {n}] into {} values", out.len());
    let mut normed = crate::cpu::pool::take(rows * k);
    normalise_rows(x, k, r0, norm, &mut normed);
    let start = match (bias, residual) {
        (None, None) => Start::Zero,
        _ => Start::BiasResidual(bias.map_or(std::ptr::null(), |b| b.as_ptr()), residual.map_or(std::ptr::null(), |r| r.as_ptr())),
    };
    let p = Product { a: normed.as_ptr(), a_rs: k, b: std::ptr::null(), b_rs: n, c: out.as_mut_ptr(), c_rs: n, m: rows, n, k, start };
    // Safety: the normalised rows and out hold [rows, k] and [rows, n] (checked above), and
    // product_packed checks that w was packed as [k, n].
    unsafe { product_packed(&p, w) };
    crate::cpu::pool::give(normed);
}

/// Rows of `width` values of A (the first of them row `r0` of the whole A) normalised by `norm`
/// into `out`, with the ops' own row functions: the separate layer norm's (and stylization's)
/// values.
fn normalise_rows(a: &[f32], width: usize, r0: usize, norm: &RowNorm, out: &mut [f32]) {
    match norm.style {
        None => {
            let mut stats = vec![0f32; 2 * (a.len() / width)];
            super::layernorm::layer_norm_rows(a, norm.affine, norm.eps, out, &mut stats);
        }
        Some((scale, shift)) => {
            // Runs of rows within one sequence share its scale and shift.
            let (rows, mut r) = (a.len() / width, 0);
            while r < rows {
                let seq = (r0 + r) / norm.seq_rows;
                let end = ((seq + 1) * norm.seq_rows - r0).min(rows);
                let pair = seq * width..(seq + 1) * width;
                super::modulate::normalised_forward_seq(&a[r * width..end * width], norm.affine, norm.eps, &scale[pair.clone()], &shift[pair], &mut out[r * width..end * width]);
                r = end;
            }
        }
    }
}

crate::cpu::vectorised! {
    /// GELU in place, as [`Device::gelu`] computes it.
    fn gelu_rows(c: &mut [f32]) {
        c.iter_mut().for_each(|v| *v = math::gelu(*v));
    }
}
crate::cpu::vectorised! {
    /// Rows of C set to bias + residual (either may be absent, not both).
    fn fill_rows(rows: &mut [f32], bias: Option<&[f32]>, residual: Option<&[f32]>, n: usize) {
        match (bias, residual) {
            (Some(b), Some(r)) => rows.chunks_mut(n).zip(r.chunks(n)).for_each(|(c, r)| c.iter_mut().zip(b).zip(r).for_each(|((c, &b), &r)| *c = b + r)),
            (Some(b), None) => rows.chunks_mut(n).for_each(|c| c.copy_from_slice(b)),
            (None, Some(r)) => rows.copy_from_slice(r),
            (None, None) => {}
        }
    }
}
