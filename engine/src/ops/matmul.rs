//! Matrix products: C[b] = A[b]·B[b] (+ bias) with optional transposes and batching.
//! The CPU side runs the gemm crate on all cores.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, MatmulVariant, WG};
use crate::{Device, Tensor};

const MATMUL_SIMPLE: KernelDef = KernelDef {
    name: "matmul_simple",
    files: &["matmul.wgsl"],
    entry: "matmul_simple",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};
pub(crate) const KERNELS: &[&KernelDef] = &[&MATMUL_SIMPLE];

/// Options of [`Device::matmul`].
#[derive(Clone, Copy, Default)]
pub struct Matmul<'a> {
    /// A is stored as [.., K, M] and used transposed.
    pub ta: bool,
    /// B is stored as [.., N, K] and used transposed.
    pub tb: bool,
    /// Added to every row of C: [N].
    pub bias: Option<&'a Tensor>,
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

    pub fn flops(&self) -> f64 {
        2.0 * (self.batch * self.m * self.n * self.k) as f64
    }
}

impl Device {
    /// C = A·B (+ bias); the output is [M, N] or [batch, M, N] as A's rank says.
    pub fn matmul(&self, a: &Tensor, b: &Tensor, opt: Matmul) -> Tensor {
        let g = Geometry::new(a.shape(), b.shape(), opt.ta, opt.tb);
        if let Some(bias) = opt.bias {
            assert_eq!(bias.numel(), g.n, "matmul bias {:?} for {} columns", bias.shape(), g.n);
        }
        let shape: Vec<usize> = if a.rank() == 3 { vec![g.batch, g.m, g.n] } else { vec![g.m, g.n] };
        let c = self.empty(&shape);
        match self {
            Device::Cpu(cpu) => matmul_cpu(cpu, &g, &a.cpu(), &b.cpu(), opt.bias.map(|t| t.cpu()).as_deref().map(|v| &v[..]), &mut c.cpu_mut()),
            Device::Gpu(gpu) => {
                let bias = opt.bias.map(|t| t.buf()).unwrap_or(&gpu.dummy);
                match gpu.matmul_variant() {
                    MatmulVariant::Register | MatmulVariant::Tiled => {
                        let tiles_n = g.n.div_ceil(4);
                        let w = [
                            u(g.m), u(g.n), u(g.k), u(g.batch),
                            u(g.a_rs), u(g.a_cs), u(g.a_bs), opt.bias.is_some() as u32,
                            u(g.b_rs), u(g.b_cs), u(g.b_bs), u(tiles_n),
                        ];
                        let tiles = g.batch * g.m.div_ceil(4) * tiles_n;
                        gpu.dispatch(&MATMUL_SIMPLE, &w, &[a.buf(), b.buf(), bias, c.buf()], groups_for(tiles, WG));
                    }
                }
            }
        }
        c
    }
}

pub(crate) fn matmul_cpu(cpu: &crate::Cpu, g: &Geometry, a: &[f32], b: &[f32], bias: Option<&[f32]>, c: &mut [f32]) {
    let par = if g.m * g.n * g.k >= 1 << 15 { cpu.parallelism() } else { gemm::Parallelism::None };
    for bi in 0..g.batch {
        let cb = &mut c[bi * g.m * g.n..(bi + 1) * g.m * g.n];
        let read_dst = if let Some(bias) = bias {
            for row in cb.chunks_mut(g.n) {
                row.copy_from_slice(bias);
            }
            true
        } else {
            false
        };
        // Safety: the geometry was checked against the tensors' shapes, so every strided access
        // of gemm stays inside a, b and c.
        unsafe {
            gemm::gemm(
                g.m, g.n, g.k,
                cb.as_mut_ptr(), 1, g.n as isize, read_dst,
                a.as_ptr().add(bi * g.a_bs), g.a_cs as isize, g.a_rs as isize,
                b.as_ptr().add(bi * g.b_bs), g.b_cs as isize, g.b_rs as isize,
                1.0, 1.0, false, false, false, par,
            );
        }
    }
}
