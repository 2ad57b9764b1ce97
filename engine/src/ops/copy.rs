//! Slice and concat along an axis, and gathering embedding rows by id.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{axis, Device, Ids, Tensor};

/// copy.wgsl's `Block`: `count` positions of an axis (of `n_src` / `n_dst`) from `s0` to `d0`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BlockParams {
    total: u32,
    inner: u32,
    count: u32,
    n_src: u32,
    s0: u32,
    n_dst: u32,
    d0: u32,
}

/// copy.wgsl's `Gather` and `Scatter`: rows of `width` by id; `rows` is the table's row count
/// (gather) or the number of ids (scatter).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RowsParams {
    total: u32,
    width: u32,
    rows: u32,
}

const COPY_BLOCK: KernelDef = KernelDef {
    name: "copy_block",
    files: &["copy.wgsl"],
    entry: "copy_block",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<BlockParams>(),
};
const GATHER_ROWS: KernelDef = KernelDef {
    name: "gather_rows",
    files: &["copy.wgsl"],
    entry: "gather_rows",
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<RowsParams>(),
};
const SCATTER_ROWS_ADD: KernelDef = KernelDef {
    name: "scatter_rows_add",
    files: &["copy.wgsl"],
    entry: "scatter_rows_add",
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<RowsParams>(),
};
pub(crate) const KERNELS: &[&KernelDef] = &[&COPY_BLOCK, &GATHER_ROWS, &SCATTER_ROWS_ADD];

/// Sizes of the axes before and after `ax`.
fn outer_inner(shape: &[usize], ax: usize) -> (usize, usize) {
    (shape[..ax].iter().product(), shape[ax + 1..].iter().product())
}

impl Device {
    /// Copies `count` positions of `src` along `ax` from `s0` into `dst` at `d0`.
    fn copy_block(&self, src: &Tensor, s0: usize, dst: &Tensor, d0: usize, ax: usize, count: usize) {
        let (outer, inner) = outer_inner(src.shape(), ax);
        let (n_src, n_dst) = (src.shape()[ax], dst.shape()[ax]);
        match self {
            Device::Cpu(_) => {
                let s = src.cpu();
                let mut d = dst.cpu_mut();
                for o in 0..outer {
                    let from = (o * n_src + s0) * inner;
                    let to = (o * n_dst + d0) * inner;
                    d[to..to + count * inner].copy_from_slice(&s[from..from + count * inner]);
                }
            }
            Device::Gpu(g) => {
                let total = outer * count * inner;
                let w = BlockParams { total: u(total), inner: u(inner), count: u(count), n_src: u(n_src), s0: u(s0), n_dst: u(n_dst), d0: u(d0) };
                g.dispatch(&COPY_BLOCK, &w, &[src.buf(), dst.buf()], groups_for(total, WG));
            }
        }
    }

    /// Positions `start..start + len` of axis `ax` (negative counts from the end).
    pub fn slice(&self, x: &Tensor, ax: isize, start: usize, len: usize) -> Tensor {
        let _t = crate::trace::op("slice");
        let ax = axis(ax, x.rank());
        assert!(start + len <= x.shape()[ax], "slice {start}..{} of axis {ax} with size {}", start + len, x.shape()[ax]);
        let mut shape = x.shape().to_vec();
        shape[ax] = len;
        let out = self.empty(&shape);
        self.copy_block(x, start, &out, 0, ax, len);
        out
    }

    /// Joins tensors along `ax`; all other axes must agree.
    pub fn concat(&self, xs: &[&Tensor], ax: isize) -> Tensor {
        let _t = crate::trace::op("concat");
        assert!(!xs.is_empty(), "concat of no tensors");
        let ax = axis(ax, xs[0].rank());
        let mut shape = xs[0].shape().to_vec();
        shape[ax] = 0;
        for x in xs {
            let mut s = x.shape().to_vec();
            assert_eq!(s.len(), shape.len(), "concat: ranks differ ({:?} vs {:?})", xs[0].shape(), x.shape());
            shape[ax] += s[ax];
            s[ax] = 0;
            let mut t = shape.clone();
            t[ax] = 0;
            assert_eq!(s, t, "concat along axis {ax}: shapes {:?} and {:?} differ elsewhere", xs[0].shape(), x.shape());
        }
        let out = self.empty(&shape);
        let mut at = 0;
        for x in xs {
            self.copy_block(x, 0, &out, at, ax, x.shape()[ax]);
            at += x.shape()[ax];
        }
        out
    }

    /// Rows of `table` [V, D] by id: out [ids.len(), D].
    pub fn gather_rows(&self, table: &Tensor, ids: &Ids) -> Tensor {
        let _t = crate::trace::op("gather_rows");
        assert_eq!(table.rank(), 2, "gather_rows: table must be [V, D], got {:?}", table.shape());
        let (rows, width) = (table.shape()[0], table.shape()[1]);
        let out = self.empty(&[ids.len(), width]);
        match self {
            Device::Cpu(_) => {
                let t = table.cpu();
                let mut o = out.cpu_mut();
                for (r, &id) in ids.cpu().iter().enumerate() {
                    let id = id as usize;
                    assert!(id < rows, "gather_rows: id {id} at position {r} is past the table's {rows} rows");
                    o[r * width..(r + 1) * width].copy_from_slice(&t[id * width..(id + 1) * width]);
                }
            }
            Device::Gpu(g) => {
                let total = ids.len() * width;
                g.dispatch(&GATHER_ROWS, &RowsParams { total: u(total), width: u(width), rows: u(rows) }, &[table.buf(), ids.buf(), out.buf()], groups_for(total, WG));
            }
        }
        out
    }

    /// The gradient of [`Device::slice`]: `dy` placed at `start` along `ax` in zeros of `shape`.
    pub fn unslice(&self, dy: &Tensor, shape: &[usize], ax: isize, start: usize) -> Tensor {
        let _t = crate::trace::op("unslice");
        let ax = axis(ax, shape.len());
        let out = self.zeros(shape);
        self.copy_block(dy, 0, &out, start, ax, dy.shape()[ax]);
        out
    }

    /// The gradient of [`Device::gather_rows`]: rows of `d_out` summed into a [rows, D] table.
    pub fn scatter_rows_add(&self, d_out: &Tensor, ids: &Ids, rows: usize) -> Tensor {
        let _t = crate::trace::op("scatter_rows_add");
        let width = d_out.dim(-1);
        assert_eq!(d_out.numel(), ids.len() * width, "scatter_rows_add: d_out {:?} for {} ids", d_out.shape(), ids.len());
        let out = self.empty(&[rows, width]);
        match self {
            Device::Cpu(_) => {
                let d = d_out.cpu();
                let mut acc = vec![0f64; rows * width];
                for (r, &id) in ids.cpu().iter().enumerate() {
                    let id = id as usize;
                    assert!(id < rows, "scatter_rows_add: id {id} past {rows} rows");
                    for c in 0..width {
                        acc[id * width + c] += d[r * width + c] as f64;
                    }
                }
                out.cpu_mut().iter_mut().zip(&acc).for_each(|(o, v)| *o = *v as f32);
            }
            Device::Gpu(g) => {
                let total = rows * width;
                g.dispatch(&SCATTER_ROWS_ADD, &RowsParams { total: u(total), width: u(width), rows: u(ids.len()) }, &[d_out.buf(), ids.buf(), out.buf()], groups_for(total, WG));
            }
        }
        out
    }
}
