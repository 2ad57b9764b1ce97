//! Element-wise ops: fill, affine, GELU (exact erf), SiLU, sine, cosine, and add/sub/mul/min with
//! broadcasting.

use super::u;
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::cpu::{par_units, vectorised};
use crate::{Device, Tensor};

/// elementwise.wgsl's `Unary`: op (a `UnaryOp`) on n elements with the affine's (or fill's) a, b.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct UnaryParams {
    op: u32,
    n: u32,
    a: f32,
    b: f32,
}

/// elementwise.wgsl's `Binary`: a broadcast plan of at most 8 collapsed axes.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BinaryParams {
    op: u32,
    n: u32,
    rank: u32,
    _pad: u32,
    dims: [u32; 8],
    sa: [u32; 8],
    sb: [u32; 8],
}

const UNARY: KernelDef = KernelDef {
    name: "unary",
    files: &["elementwise.wgsl"],
    entry: "unary",
    buffers: &[Access::Read, Access::ReadWrite],
    params: size_of::<UnaryParams>(),
};
const BINARY: KernelDef = KernelDef {
    name: "binary",
    files: &["elementwise.wgsl"],
    entry: "binary",
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<BinaryParams>(),
};
const UNARY_BACKWARD: KernelDef = KernelDef {
    name: "unary_backward",
    files: &["elementwise.wgsl"],
    entry: "unary_backward",
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
    params: size_of::<UnaryParams>(),
};
pub(crate) const KERNELS: &[&KernelDef] = &[&UNARY, &BINARY, &UNARY_BACKWARD];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum UnaryOp {
    Fill = 0,
    Affine = 1,
    Gelu = 2,
    Silu = 3,
    Sin = 4,
    Cos = 5,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    Add = 0,
    Sub = 1,
    Mul = 2,
    /// b broadcast to the output shape (a only gives the shape).
    Expand = 3,
    Min = 4,
    /// 1 where a <= b, else 0: which input a min took.
    LessEq = 5,
}

/// Sets every element of `t` to `value` (on the GPU, ordered with the recorded work).
pub(crate) fn fill(dev: &Device, t: &Tensor, value: f32) {
    match dev {
        Device::Cpu(_) => t.cpu_mut().iter_mut().for_each(|x| *x = value),
        Device::Gpu(g) => {
            let b = t.buf();
            g.dispatch(&UNARY, &UnaryParams { op: UnaryOp::Fill as u32, n: u(t.numel()), a: value, b: 0.0 }, &[&g.dummy, b], groups_for(t.numel(), WG));
        }
    }
}

/// Exact-erf GELU in f64: the yardstick for both backends' f32 forms.
pub fn gelu_ref(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))) as f32
}

impl Device {
    fn unary(&self, x: &Tensor, op: UnaryOp, a: f32, b: f32) -> Tensor {
        let _t = crate::trace::op(["fill", "affine", "gelu", "silu", "sin", "cos"][op as usize]);
        let y = self.empty(x.shape());
        match self {
            Device::Cpu(_) => {
                let xs = x.cpu();
                par_units(&mut y.cpu_mut(), 1, crate::cpu::MIN_CHUNK, |at, ys| unary_rows(op, a, b, &xs[at..at + ys.len()], ys));
            }
            Device::Gpu(g) => g.dispatch(&UNARY, &UnaryParams { op: op as u32, n: u(x.numel()), a, b }, &[x.buf(), y.buf()], groups_for(x.numel(), WG)),
        }
        y
    }

    /// a * x + b element-wise.
    pub fn affine(&self, x: &Tensor, a: f32, b: f32) -> Tensor {
        self.unary(x, UnaryOp::Affine, a, b)
    }

    pub fn scale(&self, x: &Tensor, a: f32) -> Tensor {
        self.unary(x, UnaryOp::Affine, a, 0.0)
    }

    /// GELU in the exact-erf form, 0.5 x (1 + erf(x / sqrt 2)).
    pub fn gelu(&self, x: &Tensor) -> Tensor {
        self.unary(x, UnaryOp::Gelu, 0.0, 0.0)
    }

    /// x * sigmoid(x).
    pub fn silu(&self, x: &Tensor) -> Tensor {
        self.unary(x, UnaryOp::Silu, 0.0, 0.0)
    }

    /// sin(x) element-wise (radians).
    pub fn sin(&self, x: &Tensor) -> Tensor {
        self.unary(x, UnaryOp::Sin, 0.0, 0.0)
    }

    /// cos(x) element-wise (radians).
    pub fn cos(&self, x: &Tensor) -> Tensor {
        self.unary(x, UnaryOp::Cos, 0.0, 0.0)
    }

    /// dy * gelu'(x).
    pub fn gelu_backward(&self, x: &Tensor, dy: &Tensor) -> Tensor {
        self.unary_backward(x, dy, UnaryOp::Gelu)
    }

    /// dy * silu'(x).
    pub fn silu_backward(&self, x: &Tensor, dy: &Tensor) -> Tensor {
        self.unary_backward(x, dy, UnaryOp::Silu)
    }

    fn unary_backward(&self, x: &Tensor, dy: &Tensor, op: UnaryOp) -> Tensor {
        let _t = crate::trace::op(if op == UnaryOp::Gelu { "gelu_backward" } else { "silu_backward" });
        assert_eq!(x.shape(), dy.shape(), "{op:?} backward: x {:?} vs dy {:?}", x.shape(), dy.shape());
        let dx = self.empty(x.shape());
        match self {
            Device::Cpu(_) => {
                let (xs, ds) = (x.cpu(), dy.cpu());
                par_units(&mut dx.cpu_mut(), 1, crate::cpu::MIN_CHUNK, |at, o| unary_backward_rows(op, &xs[at..at + o.len()], &ds[at..at + o.len()], o));
            }
            Device::Gpu(g) => g.dispatch(&UNARY_BACKWARD, &UnaryParams { op: op as u32, n: u(x.numel()), a: 0.0, b: 0.0 }, &[x.buf(), dy.buf(), dx.buf()], groups_for(x.numel(), WG)),
        }
        dx
    }

    /// `x` broadcast to `shape` (numpy rules).
    pub fn expand(&self, x: &Tensor, shape: &[usize]) -> Tensor {
        if x.shape() == shape {
            return x.clone();
        }
        let target = Tensor::shape_only(shape, x);
        let out = self.binary(&target, x, BinaryOp::Expand);
        assert_eq!(out.shape(), shape, "cannot expand {:?} to {shape:?}", x.shape());
        out
    }

    /// Sums `x` down to `shape`, the reverse of broadcasting `shape` up to `x`'s shape: the
    /// gradient of a broadcast input.
    pub fn sum_to(&self, x: &Tensor, shape: &[usize]) -> Tensor {
        if x.shape() == shape {
            return x.clone();
        }
        let lead = x.rank().checked_sub(shape.len()).unwrap_or_else(|| panic!("sum_to {:?} -> {shape:?}: target has higher rank", x.shape()));
        let mut y = x.clone();
        for ax in 0..x.rank() {
            let want = if ax < lead { 1 } else { shape[ax - lead] };
            if want == 1 && x.shape()[ax] != 1 {
                y = self.sum(&y, ax as isize);
            } else {
                assert_eq!(want, x.shape()[ax], "sum_to {:?} -> {shape:?}: axis {ax} is not broadcast", x.shape());
            }
        }
        y.reshape(shape)
    }

    pub fn add(&self, a: &Tensor, b: &Tensor) -> Tensor {
        self.binary(a, b, BinaryOp::Add)
    }

    pub fn sub(&self, a: &Tensor, b: &Tensor) -> Tensor {
        self.binary(a, b, BinaryOp::Sub)
    }

    pub fn mul(&self, a: &Tensor, b: &Tensor) -> Tensor {
        self.binary(a, b, BinaryOp::Mul)
    }

    /// min(a, b) element-wise.
    pub fn min(&self, a: &Tensor, b: &Tensor) -> Tensor {
        self.binary(a, b, BinaryOp::Min)
    }

    /// 1 where a <= b, else 0: the elements where min(a, b) took a.
    pub fn less_eq(&self, a: &Tensor, b: &Tensor) -> Tensor {
        self.binary(a, b, BinaryOp::LessEq)
    }

    /// `a op b` with numpy broadcasting: shapes align on the right and any size-1 axis
    /// stretches (e.g. a per-sequence [2B, 1, D] scale over [2B, F+1, D]).
    pub fn binary(&self, a: &Tensor, b: &Tensor, op: BinaryOp) -> Tensor {
        let _t = crate::trace::op(["add", "sub", "mul", "expand", "min", "less_eq"][op as usize]);
        let mut plan = Broadcast::new(a.shape(), b.shape());
        if op == BinaryOp::Expand {
            // `a` only gives the shape (its data may be smaller): never index it.
            plan.sa.fill(0);
        }
        let out = self.empty(&plan.out_shape);
        match self {
            Device::Cpu(_) => {
                let (xa, xb) = (a.cpu(), b.cpu());
                let run = plan.dims[plan.dims.len() - 1].max(1);
                par_units(&mut out.cpu_mut(), run, crate::cpu::MIN_CHUNK, |r0, rows| binary_rows(op, &plan, &xa, &xb, r0, rows));
            }
            Device::Gpu(g) => {
                let n = out.numel();
                let axes = |v: &[usize]| {
                    let mut block = [0u32; 8];
                    block.iter_mut().zip(v).for_each(|(b, &x)| *b = u(x));
                    block
                };
                let w = BinaryParams { op: op as u32, n: u(n), rank: u(plan.dims.len()), _pad: 0, dims: axes(&plan.dims), sa: axes(&plan.sa), sb: axes(&plan.sb) };
                g.dispatch(&BINARY, &w, &[a.buf(), b.buf(), out.buf()], groups_for(n, WG));
            }
        }
        out
    }
}

vectorised! {
    /// y = op(x) for x and y of one length.
    fn unary_rows(op: UnaryOp, a: f32, b: f32, xs: &[f32], ys: &mut [f32]) {
        match op {
            UnaryOp::Fill => ys.fill(a),
            UnaryOp::Affine => ys.iter_mut().zip(xs).for_each(|(o, &v)| *o = a * v + b),
            UnaryOp::Gelu => ys.iter_mut().zip(xs).for_each(|(o, &v)| *o = math::gelu(v)),
            UnaryOp::Silu => ys.iter_mut().zip(xs).for_each(|(o, &v)| *o = math::silu(v)),
            UnaryOp::Sin => ys.iter_mut().zip(xs).for_each(|(o, &v)| *o = v.sin()),
            UnaryOp::Cos => ys.iter_mut().zip(xs).for_each(|(o, &v)| *o = v.cos()),
        }
    }
}

vectorised! {
    /// dx = dy · op'(x).
    fn unary_backward_rows(op: UnaryOp, xs: &[f32], ds: &[f32], o: &mut [f32]) {
        if op == UnaryOp::Gelu {
            o.iter_mut().zip(xs).zip(ds).for_each(|((v, &x), &d)| *v = d * math::gelu_grad(x));
        } else {
            o.iter_mut().zip(xs).zip(ds).for_each(|((v, &x), &d)| *v = d * math::silu_grad(x));
        }
    }
}

/// out = op(a, b) for one contiguous run, where each input is contiguous (stride 1) or one value
/// (stride 0) along it; other strides take the general path.
#[inline(always)]
fn binary_run(row: &mut [f32], a: &[f32], sa: usize, b: &[f32], sb: usize, f: impl Fn(f32, f32) -> f32) {
    match (sa, sb) {
        (1, 1) => row.iter_mut().zip(a).zip(b).for_each(|((v, &p), &q)| *v = f(p, q)),
        (1, 0) => row.iter_mut().zip(a).for_each(|(v, &p)| *v = f(p, b[0])),
        (0, 1) => row.iter_mut().zip(b).for_each(|(v, &q)| *v = f(a[0], q)),
        _ => row.iter_mut().enumerate().for_each(|(j, v)| *v = f(a[j * sa], b[j * sb])),
    }
}

vectorised! {
    /// Rows `r0..` of the output of a broadcast plan. Along the last collapsed axis each input is
    /// contiguous or constant, so index arithmetic runs once per row and the row loops vectorise.
    fn binary_rows(op: BinaryOp, plan: &Broadcast, xa: &[f32], xb: &[f32], r0: usize, rows: &mut [f32]) {
        let last = plan.dims.len() - 1;
        let (run, sa, sb) = (plan.dims[last].max(1), plan.sa[last], plan.sb[last]);
        for (r, row) in rows.chunks_mut(run).enumerate() {
            let (ia, ib) = plan.offsets((r0 + r) * run);
            let (a, b) = (&xa[ia..], &xb[ib..]);
            match op {
                BinaryOp::Add => binary_run(row, a, sa, b, sb, |p, q| p + q),
                BinaryOp::Sub => binary_run(row, a, sa, b, sb, |p, q| p - q),
                BinaryOp::Mul => binary_run(row, a, sa, b, sb, |p, q| p * q),
                BinaryOp::Expand => binary_run(row, a, sa, b, sb, |_, q| q),
                BinaryOp::Min => binary_run(row, a, sa, b, sb, |p, q| p.min(q)),
                BinaryOp::LessEq => binary_run(row, a, sa, b, sb, |p, q| (p <= q) as u8 as f32),
            }
        }
    }
}

/// Broadcast of two shapes, collapsed to the fewest axes: neighbouring axes merge when both
/// inputs are either contiguous or broadcast across them alike.
struct Broadcast {
    out_shape: Vec<usize>,
    dims: Vec<usize>,
    sa: Vec<usize>,
    sb: Vec<usize>,
}

impl Broadcast {
    fn new(a: &[usize], b: &[usize]) -> Broadcast {
        let rank = a.len().max(b.len());
        let pad = |s: &[usize]| -> Vec<usize> { std::iter::repeat_n(1, rank - s.len()).chain(s.iter().copied()).collect() };
        let (pa, pb) = (pad(a), pad(b));
        let mut out_shape = Vec::with_capacity(rank);
        for k in 0..rank {
            let (x, y) = (pa[k], pb[k]);
            assert!(x == y || x == 1 || y == 1, "cannot broadcast shapes {a:?} and {b:?} (axis {k}: {x} vs {y})");
            out_shape.push(x.max(y));
        }
        // Per axis: is each input present (true) or broadcast (false)? Merge runs with the same pattern.
        let mut dims: Vec<usize> = Vec::new();
        let mut pats: Vec<(bool, bool)> = Vec::new();
        for k in 0..rank {
            let n = out_shape[k];
            if n == 1 {
                continue;
            }
            let pat = (pa[k] != 1, pb[k] != 1);
            match (pats.last(), dims.last_mut()) {
                (Some(&p), Some(d)) if p == pat => *d *= n,
                _ => {
                    dims.push(n);
                    pats.push(pat);
                }
            }
        }
        if dims.is_empty() {
            dims.push(1);
            pats.push((true, true));
        }
        assert!(dims.len() <= 8, "broadcast of {a:?} and {b:?} needs more than 8 axes");
        let strides = |present: &dyn Fn(usize) -> bool| -> Vec<usize> {
            let mut s = vec![0; dims.len()];
            let mut acc = 1;
            for k in (0..dims.len()).rev() {
                if present(k) {
                    s[k] = acc;
                    acc *= dims[k];
                }
            }
            s
        };
        let sa = strides(&|k| pats[k].0);
        let sb = strides(&|k| pats[k].1);
        Broadcast { out_shape, dims, sa, sb }
    }

    fn offsets(&self, i: usize) -> (usize, usize) {
        let (mut rest, mut ia, mut ib) = (i, 0, 0);
        for k in (0..self.dims.len()).rev() {
            let c = rest % self.dims[k];
            rest /= self.dims[k];
            ia += c * self.sa[k];
            ib += c * self.sb[k];
        }
        (ia, ib)
    }
}
