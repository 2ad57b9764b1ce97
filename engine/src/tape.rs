//! A small reverse-mode autodiff. Ops on a [`Tape`] run forward at once (through the
//! [`Device`] op API, so on either backend) and record a closure that maps the output's gradient
//! to the inputs' gradients; [`Tape::backward`] walks the records in reverse, summing gradients.
//! A no-grad tape records nothing (sampling).

use crate::ops::attention::AttentionInputs;
use crate::ops::attention_block::KeysFrom;
use crate::ops::matmul::{Matmul, Norm};
use crate::{Device, Ids, Tensor};
use std::cell::RefCell;

/// A value on the tape.
#[derive(Clone)]
pub struct Var {
    id: usize,
    value: Tensor,
}

impl Var {
    pub fn value(&self) -> &Tensor {
        &self.value
    }

    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }
}

/// Maps the output gradient to one optional gradient per input; `needs[i]` says whether input i
/// wants one (a closure may skip the others).
type Backward = Box<dyn Fn(&Device, &Tensor, &[bool]) -> Vec<Option<Tensor>>>;

struct Node {
    inputs: Vec<usize>,
    needs_grad: bool,
    backward: Option<Backward>,
}

/// Where [`Tape::norm_linear_attention`]'s keys and values come from (as [`KeysFrom`]).
#[derive(Clone, Copy)]
pub enum Keys<'a> {
    /// q, k and v side by side in the product's output (w [D, 3D]).
    Fused,
    /// LN(x)·w + b of the other person's rows (this affine, w [D, 2D]).
    OtherPerson { affine: Option<(&'a Var, &'a Var)>, w: &'a Var, b: Option<&'a Var> },
    /// Given k and v [B, Lk, D], and the queries folded into k where the no-grad op takes
    /// them ([`Device::fold_queries`]; a recording tape runs the separate ops).
    Given { k: &'a Var, v: &'a Var, folded: Option<&'a Tensor> },
}

pub struct Tape {
    dev: Device,
    nodes: RefCell<Vec<Node>>,
    record: bool,
}

/// Gradients by variable, from [`Tape::backward`].
pub struct Grads(Vec<Option<Tensor>>);

impl Grads {
    /// The gradient of the loss with respect to `v` (None if the loss does not depend on it).
    pub fn get(&self, v: &Var) -> Option<&Tensor> {
        self.0.get(v.id).and_then(|g| g.as_ref())
    }
}

const NOT_RECORDED: usize = usize::MAX;

impl Tape {
    pub fn new(dev: &Device) -> Tape {
        Tape { dev: dev.clone(), nodes: RefCell::new(Vec::new()), record: true }
    }

    /// A tape that records nothing: the forward pass only.
    pub fn no_grad(dev: &Device) -> Tape {
        Tape { record: false, ..Tape::new(dev) }
    }

    /// Whether ops record their backward (false on a [`Tape::no_grad`] tape).
    pub fn records(&self) -> bool {
        self.record
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Number of recorded ops (0 on a no-grad tape).
    pub fn len(&self) -> usize {
        self.nodes.borrow().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn leaf(&self, value: Tensor, needs_grad: bool) -> Var {
        if !self.record {
            return Var { id: NOT_RECORDED, value };
        }
        let mut nodes = self.nodes.borrow_mut();
        nodes.push(Node { inputs: Vec::new(), needs_grad, backward: None });
        Var { id: nodes.len() - 1, value }
    }

    /// An input that needs no gradient (data, frozen features).
    pub fn constant(&self, value: &Tensor) -> Var {
        self.leaf(value.clone(), false)
    }

    /// A trainable tensor: its gradient is kept.
    pub fn param(&self, value: &Tensor) -> Var {
        self.leaf(value.clone(), true)
    }

    fn push(&self, value: Tensor, inputs: &[&Var], backward: impl Fn(&Device, &Tensor, &[bool]) -> Vec<Option<Tensor>> + 'static) -> Var {
        if !self.record {
            return Var { id: NOT_RECORDED, value };
        }
        let mut nodes = self.nodes.borrow_mut();
        let ids: Vec<usize> = inputs.iter().map(|v| v.id).collect();
        assert!(ids.iter().all(|&i| i < nodes.len()), "a variable from another tape was used");
        let needs_grad = ids.iter().any(|&i| nodes[i].needs_grad);
        let backward: Option<Backward> = if needs_grad { Some(Box::new(backward)) } else { None };
        nodes.push(Node { inputs: ids, needs_grad, backward });
        Var { id: nodes.len() - 1, value }
    }

    /// Gradients of the scalar `loss` with respect to every recorded variable that needs one.
    pub fn backward(&self, loss: &Var) -> Grads {
        assert!(self.record, "backward on a no-grad tape");
        assert_eq!(loss.value.numel(), 1, "backward from a non-scalar {:?}", loss.shape());
        let nodes = self.nodes.borrow();
        let mut grads: Vec<Option<Tensor>> = vec![None; nodes.len()];
        grads[loss.id] = Some(self.dev.full(loss.shape(), 1.0));
        for id in (0..=loss.id).rev() {
            let node = &nodes[id];
            let (Some(backward), Some(g)) = (&node.backward, grads[id].clone()) else { continue };
            let needs: Vec<bool> = node.inputs.iter().map(|&i| nodes[i].needs_grad).collect();
            for (k, dg) in backward(&self.dev, &g, &needs).into_iter().enumerate() {
                let (Some(dg), true) = (dg, needs[k]) else { continue };
                let i = node.inputs[k];
                grads[i] = Some(match grads[i].take() {
                    Some(acc) => self.dev.add(&acc, &dg),
                    None => dg,
                });
            }
            // Interior gradients are no longer needed once passed on; parameters' stay.
            if !node.inputs.is_empty() {
                grads[id] = None;
            }
        }
        Grads(grads)
    }

    // ---- ops ---------------------------------------------------------------------------------

    /// op(a)·op(b) (+ bias), see [`Device::matmul`].
    pub fn matmul(&self, a: &Var, b: &Var, ta: bool, tb: bool, bias: Option<&Var>) -> Var {
        self.matmul_add(a, b, ta, tb, bias, None)
    }

    /// op(a)·op(b) (+ bias) (+ residual, of the output's shape), in one product.
    pub fn matmul_add(&self, a: &Var, b: &Var, ta: bool, tb: bool, bias: Option<&Var>, residual: Option<&Var>) -> Var {
        let out = self.dev.matmul(&a.value, &b.value, Matmul { ta, tb, bias: bias.map(|v| &v.value), residual: residual.map(|v| &v.value) });
        let (av, bv) = (a.value.clone(), b.value.clone());
        let (has_bias, residual_shape) = (bias.is_some(), residual.map(|r| r.shape().to_vec()));
        let mut inputs = vec![a, b];
        inputs.extend(bias);
        inputs.extend(residual);
        self.push(out, &inputs, move |d, dc, needs| {
            let shared_b = av.rank() == 3 && bv.rank() == 2;
            let da = needs[0].then(|| {
                if ta {
                    assert!(!shared_b, "matmul backward: transposed batched A with a shared B is not supported");
                    // dA (stored [K, M]) = op(B) · dCᵀ
                    d.matmul(&bv, dc, Matmul { ta: tb, tb: true, bias: None, residual: None })
                } else {
                    d.matmul(dc, &bv, Matmul { ta: false, tb: !tb, bias: None, residual: None })
                }
            });
            let db = needs[1].then(|| {
                if shared_b && !ta {
                    // Sum over the batch by folding it into the rows.
                    let (k, n) = (av.dim(-1), dc.dim(-1));
                    let a2 = av.reshape(&[av.numel() / k, k]);
                    let c2 = dc.reshape(&[dc.numel() / n, n]);
                    if tb {
                        d.matmul(&c2, &a2, Matmul { ta: true, tb: false, bias: None, residual: None })
                    } else {
                        d.matmul(&a2, &c2, Matmul { ta: true, tb: false, bias: None, residual: None })
                    }
                } else {
                    let g = if tb {
                        d.matmul(dc, &av, Matmul { ta: true, tb: ta, bias: None, residual: None })
                    } else {
                        d.matmul(&av, dc, Matmul { ta: !ta, tb: false, bias: None, residual: None })
                    };
                    if shared_b {
                        let s = g.shape().to_vec();
                        d.sum(&g, 0).reshape(&s[1..])
                    } else {
                        g
                    }
                }
            });
            let mut out = vec![da, db];
            if has_bias {
                let n = dc.dim(-1);
                out.push(needs[2].then(|| d.sum(&dc.reshape(&[dc.numel() / n, n]), 0).reshape(&[n])));
            }
            if let Some(shape) = &residual_shape {
                out.push(needs[out.len()].then(|| dc.reshape(shape)));
            }
            out
        })
    }

    /// x·W + b for x [.., in] and W [in, out]: the leading axes fold into rows.
    pub fn linear(&self, x: &Var, w: &Var, b: Option<&Var>) -> Var {
        let inp = x.value.dim(-1);
        let rows = x.value.numel() / inp;
        let y = self.matmul(&self.reshape(x, &[rows, inp]), w, false, false, b);
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = w.value.dim(-1);
        self.reshape(&y, &shape)
    }

    /// GELU(x·W + b), [`Tape::linear`] then [`Tape::gelu`]: on a no-grad tape, which keeps
    /// no pre-activation, the activation inside the product ([`Device::matmul_gelu`]).
    pub fn linear_gelu(&self, x: &Var, w: &Var, b: Option<&Var>) -> Var {
        if self.record {
            return self.gelu(&self.linear(x, w, b));
        }
        let inp = x.value.dim(-1);
        let rows = x.value.numel() / inp;
        let y = self.dev.matmul_gelu(&x.value.reshape(&[rows, inp]), &w.value, Matmul { ta: false, tb: false, bias: b.map(|v| &v.value), residual: None });
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = w.value.dim(-1);
        Var { id: NOT_RECORDED, value: y.reshape(&shape) }
    }

    /// LN(x)·W + b (+ residual r), where LN is layer norm over the last axis with its optional
    /// (gain, bias), followed with `style` = (scale, shift) ([S, 1, D] for x [S, L, D]) by the
    /// stylization SiLU(LN(x)·scale + shift). On a no-grad tape one product whose parts
    /// normalise their own rows ([`Device::norm_matmul`]); recording, the separate ops.
    #[allow(clippy::too_many_arguments)]
    pub fn norm_linear(&self, x: &Var, affine: Option<(&Var, &Var)>, eps: f32, style: Option<(&Var, &Var)>, w: &Var, b: Option<&Var>, residual: Option<&Var>) -> Var {
        if self.record {
            let normed = match style {
                Some((scale, shift)) => self.layer_norm_scale_shift_silu(x, affine, eps, scale, shift),
                None => self.layer_norm(x, affine, eps),
            };
            return match residual {
                Some(r) => self.linear_add(r, &normed, w, b),
                None => self.linear(&normed, w, b),
            };
        }
        let norm = Norm { affine: affine.map(|(g, b)| (&g.value, &b.value)), eps, style: style.map(|(a, b)| (&a.value, &b.value)) };
        let opt = Matmul { ta: false, tb: false, bias: b.map(|v| &v.value), residual: residual.map(|r| &r.value) };
        Var { id: NOT_RECORDED, value: self.dev.norm_matmul(&x.value, norm, &w.value, opt) }
    }

    /// An attention sub-layer: q (and k, v with [`Keys::Fused`]) = LN(x)·w + b, then attention
    /// over the keys and values `keys` names, the first `valid[b]` of entry b. On a no-grad tape
    /// one op ([`Device::norm_matmul_attention`]); recording, the separate ops.
    #[allow(clippy::too_many_arguments)]
    pub fn norm_linear_attention(&self, x: &Var, affine: Option<(&Var, &Var)>, eps: f32, w: &Var, b: Option<&Var>, keys: Keys, valid: &Ids, heads: usize) -> Var {
        if self.record {
            return match keys {
                Keys::Fused => self.attention_fused_qkv(&self.norm_linear(x, affine, eps, None, w, b, None), valid, heads),
                Keys::OtherPerson { affine: kv_affine, w: kv_w, b: kv_b } => {
                    let kv = self.norm_linear(x, kv_affine, eps, None, kv_w, kv_b, None);
                    let q = self.norm_linear(x, affine, eps, None, w, b, None);
                    self.attention_fused_kv(&q, &kv, true, valid, heads)
                }
                Keys::Given { k, v, .. } => self.attention(&self.norm_linear(x, affine, eps, None, w, b, None), k, v, valid, heads),
            };
        }
        fn norm<'v>(affine: Option<(&'v Var, &'v Var)>, eps: f32) -> Norm<'v> {
            Norm { affine: affine.map(|(g, b)| (&g.value, &b.value)), eps, style: None }
        }
        let keys = match keys {
            Keys::Fused => KeysFrom::Fused,
            Keys::OtherPerson { affine, w, b } => KeysFrom::OtherPerson { norm: norm(affine, eps), w: &w.value, b: b.map(|v| &v.value) },
            Keys::Given { k, v, folded } => KeysFrom::Given { k: &k.value, v: &v.value, folded },
        };
        Var { id: NOT_RECORDED, value: self.dev.norm_matmul_attention(&x.value, norm(affine, eps), &w.value, b.map(|v| &v.value), keys, valid, heads) }
    }

    /// r + x·W + b (r of the output's shape): a residual connection folded into the product.
    pub fn linear_add(&self, r: &Var, x: &Var, w: &Var, b: Option<&Var>) -> Var {
        let inp = x.value.dim(-1);
        let rows = x.value.numel() / inp;
        let out = w.value.dim(-1);
        assert_eq!(r.value.numel(), rows * out, "linear_add: residual {:?} for {rows} rows of {out}", r.shape());
        let y = self.matmul_add(&self.reshape(x, &[rows, inp]), w, false, false, b, Some(&self.reshape(r, &[rows, out])));
        self.reshape(&y, r.shape())
    }

    pub fn reshape(&self, x: &Var, shape: &[usize]) -> Var {
        let from = x.shape().to_vec();
        self.push(x.value.reshape(shape), &[x], move |_, g, _| vec![Some(g.reshape(&from))])
    }

    pub fn add(&self, a: &Var, b: &Var) -> Var {
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        self.push(self.dev.add(&a.value, &b.value), &[a, b], move |d, g, needs| {
            vec![needs[0].then(|| d.sum_to(g, &sa)), needs[1].then(|| d.sum_to(g, &sb))]
        })
    }

    pub fn sub(&self, a: &Var, b: &Var) -> Var {
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        self.push(self.dev.sub(&a.value, &b.value), &[a, b], move |d, g, needs| {
            vec![needs[0].then(|| d.sum_to(g, &sa)), needs[1].then(|| d.scale(&d.sum_to(g, &sb), -1.0))]
        })
    }

    pub fn mul(&self, a: &Var, b: &Var) -> Var {
        let (av, bv) = (a.value.clone(), b.value.clone());
        self.push(self.dev.mul(&a.value, &b.value), &[a, b], move |d, g, needs| {
            vec![
                needs[0].then(|| d.sum_to(&d.mul(g, &bv), av.shape())),
                needs[1].then(|| d.sum_to(&d.mul(g, &av), bv.shape())),
            ]
        })
    }

    /// min(a, b) element-wise for a and b of one shape; the gradient goes to the input the
    /// minimum took (to `a` on ties), so a loss min(L1, L2) trains only the better branch.
    pub fn min(&self, a: &Var, b: &Var) -> Var {
        assert_eq!(a.shape(), b.shape(), "min: {:?} vs {:?}", a.shape(), b.shape());
        let took_a = self.dev.less_eq(&a.value, &b.value);
        self.push(self.dev.min(&a.value, &b.value), &[a, b], move |d, g, _| {
            let ga = d.mul(g, &took_a);
            let gb = d.sub(g, &ga);
            vec![Some(ga), Some(gb)]
        })
    }

    /// a * x + b.
    pub fn affine(&self, x: &Var, a: f32, b: f32) -> Var {
        self.push(self.dev.affine(&x.value, a, b), &[x], move |d, g, _| vec![Some(d.scale(g, a))])
    }

    pub fn gelu(&self, x: &Var) -> Var {
        let xv = x.value.clone();
        self.push(self.dev.gelu(&x.value), &[x], move |d, g, _| vec![Some(d.gelu_backward(&xv, g))])
    }

    pub fn silu(&self, x: &Var) -> Var {
        let xv = x.value.clone();
        self.push(self.dev.silu(&x.value), &[x], move |d, g, _| vec![Some(d.silu_backward(&xv, g))])
    }

    /// sin(x), whose gradient is cos(x).
    pub fn sin(&self, x: &Var) -> Var {
        let xv = x.value.clone();
        self.push(self.dev.sin(&x.value), &[x], move |d, g, _| vec![Some(d.mul(g, &d.cos(&xv)))])
    }

    /// cos(x), whose gradient is -sin(x).
    pub fn cos(&self, x: &Var) -> Var {
        let xv = x.value.clone();
        self.push(self.dev.cos(&x.value), &[x], move |d, g, _| vec![Some(d.scale(&d.mul(g, &d.sin(&xv)), -1.0))])
    }

    /// SiLU(y · scale + shift) for y [S, L, D] with a scale and shift [S, 1, D] per sequence: the
    /// stylization of a sub-layer as one op.
    pub fn scale_shift_silu(&self, y: &Var, scale: &Var, shift: &Var) -> Var {
        let (yv, sv, hv) = (y.value.clone(), scale.value.clone(), shift.value.clone());
        self.push(self.dev.scale_shift_silu(&y.value, &scale.value, &shift.value), &[y, scale, shift], move |d, g, _| {
            let (dy, ds, dh) = d.scale_shift_silu_backward(&yv, &sv, &hv, g);
            vec![Some(dy), Some(ds), Some(dh)]
        })
    }

    /// SiLU(LN(x) · scale + shift), [`Tape::layer_norm`] then [`Tape::scale_shift_silu`]: on a
    /// no-grad tape, which keeps no intermediates, as one op
    /// ([`Device::layer_norm_scale_shift_silu`], the same values).
    pub fn layer_norm_scale_shift_silu(&self, x: &Var, affine: Option<(&Var, &Var)>, eps: f32, scale: &Var, shift: &Var) -> Var {
        if self.record {
            return self.scale_shift_silu(&self.layer_norm(x, affine, eps), scale, shift);
        }
        let value = self.dev.layer_norm_scale_shift_silu(&x.value, affine.map(|(g, b)| (&g.value, &b.value)), eps, &scale.value, &shift.value);
        Var { id: NOT_RECORDED, value }
    }

    /// Layer norm over the last axis with optional (gain, bias).
    pub fn layer_norm(&self, x: &Var, affine: Option<(&Var, &Var)>, eps: f32) -> Var {
        let (y, stats) = self.dev.layer_norm_with_stats(&x.value, affine.map(|(g, b)| (&g.value, &b.value)), eps);
        let xv = x.value.clone();
        let gain = affine.map(|(g, _)| g.value.clone());
        let mut inputs = vec![x];
        if let Some((g, b)) = affine {
            inputs.extend([g, b]);
        }
        self.push(y, &inputs, move |d, dy, _| {
            let (dx, params) = d.layer_norm_backward(&xv, gain.as_ref(), &stats, dy);
            match params {
                Some((dg, db)) => vec![Some(dx), Some(dg), Some(db)],
                None => vec![Some(dx)],
            }
        })
    }

    /// Multi-head attention over the first `valid[b]` keys, see [`Device::attention`].
    pub fn attention(&self, q: &Var, k: &Var, v: &Var, valid: &Ids, heads: usize) -> Var {
        let (o, lse) = self.dev.attention_with_lse(&AttentionInputs::plain(&q.value, &k.value, &v.value), valid, heads);
        let (qv, kv, vv, ov, valid) = (q.value.clone(), k.value.clone(), v.value.clone(), o.clone(), valid.clone());
        self.push(o, &[q, k, v], move |d, g, _| {
            let (dq, dk, dv) = d.attention_backward(&AttentionInputs::plain(&qv, &kv, &vv), &ov, &lse, g, &valid, heads);
            vec![Some(dq), Some(dk), Some(dv)]
        })
    }

    /// Self-attention whose q, k and v lie side by side in `qkv` [B, L, 3W] (one fused
    /// product's output), read in place rather than sliced out.
    pub fn attention_fused_qkv(&self, qkv: &Var, valid: &Ids, heads: usize) -> Var {
        let (o, lse) = self.dev.attention_with_lse(&AttentionInputs::fused_qkv(&qkv.value), valid, heads);
        let (xv, ov, valid) = (qkv.value.clone(), o.clone(), valid.clone());
        self.push(o, &[qkv], move |d, g, _| {
            let (dq, dk, dv) = d.attention_backward(&AttentionInputs::fused_qkv(&xv), &ov, &lse, g, &valid, heads);
            vec![Some(d.concat(&[&dq, &dk, &dv], -1))]
        })
    }

    /// q [B, Lq, W] attending to the keys and values side by side in `kv` [B, Lk, 2W], read in
    /// place; with `swap_halves` entry b attends to entry (b + B/2) mod B's keys (the other
    /// person's), see [`AttentionInputs`].
    pub fn attention_fused_kv(&self, q: &Var, kv: &Var, swap_halves: bool, valid: &Ids, heads: usize) -> Var {
        let (o, lse) = self.dev.attention_with_lse(&AttentionInputs::fused_kv(&q.value, &kv.value, swap_halves), valid, heads);
        let (qv, kvv, ov, valid) = (q.value.clone(), kv.value.clone(), o.clone(), valid.clone());
        self.push(o, &[q, kv], move |d, g, _| {
            let (dq, dk, dv) = d.attention_backward(&AttentionInputs::fused_kv(&qv, &kvv, swap_halves), &ov, &lse, g, &valid, heads);
            vec![Some(dq), Some(d.concat(&[&dk, &dv], -1))]
        })
    }

    /// Softmax cross-entropy of logits [N, C] against N class ids: the per-row losses [N], see
    /// [`Device::cross_entropy`]. The backward reuses the forward's probabilities. A mean or a
    /// masked weighted sum is formed from it with `mul` by constant weights and `sum_all`.
    pub fn cross_entropy(&self, logits: &Var, labels: &Ids) -> Var {
        let (loss, probs) = self.dev.cross_entropy(&logits.value, labels);
        let labels = labels.clone();
        self.push(loss, &[logits], move |d, g, _| vec![Some(d.cross_entropy_backward(&probs, &labels, g))])
    }

    /// Sum over `ax` (kept with size 1).
    pub fn sum(&self, x: &Var, ax: isize) -> Var {
        let shape = x.shape().to_vec();
        self.push(self.dev.sum(&x.value, ax), &[x], move |d, g, _| vec![Some(d.expand(g, &shape))])
    }

    /// Mean over `ax` (kept with size 1).
    pub fn mean(&self, x: &Var, ax: isize) -> Var {
        let shape = x.shape().to_vec();
        let n = shape[crate::axis(ax, shape.len())] as f32;
        self.push(self.dev.mean(&x.value, ax), &[x], move |d, g, _| vec![Some(d.scale(&d.expand(g, &shape), 1.0 / n))])
    }

    /// Sum of every element, as a [1] tensor.
    pub fn sum_all(&self, x: &Var) -> Var {
        let flat = self.reshape(x, &[1, x.value.numel()]);
        self.reshape(&self.sum(&flat, 1), &[1])
    }

    /// Rows of `table` by id.
    pub fn gather_rows(&self, table: &Var, ids: &Ids) -> Var {
        let rows = table.value.shape()[0];
        let ids2 = ids.clone();
        self.push(self.dev.gather_rows(&table.value, ids), &[table], move |d, g, _| vec![Some(d.scatter_rows_add(g, &ids2, rows))])
    }

    pub fn slice(&self, x: &Var, ax: isize, start: usize, len: usize) -> Var {
        let shape = x.shape().to_vec();
        self.push(self.dev.slice(&x.value, ax, start, len), &[x], move |d, g, _| vec![Some(d.unslice(g, &shape, ax, start))])
    }

    pub fn concat(&self, xs: &[&Var], ax: isize) -> Var {
        let values: Vec<&Tensor> = xs.iter().map(|v| &v.value).collect();
        let out = self.dev.concat(&values, ax);
        let sizes: Vec<usize> = xs.iter().map(|v| v.value.shape()[crate::axis(ax, v.value.rank())]).collect();
        self.push(out, xs, move |d, g, needs| {
            let mut at = 0;
            sizes
                .iter()
                .zip(needs)
                .map(|(&n, &need)| {
                    let s = need.then(|| d.slice(g, ax, at, n));
                    at += n;
                    s
                })
                .collect()
        })
    }

    /// Σ weights · (pred - target)² over [S, L, D] with per-(sequence, position) weights [S, L]
    /// (e.g. 1 / (valid frames · D) on valid frames and 0 on padding: a masked mean).
    pub fn weighted_mse(&self, pred: &Var, target: &Var, weights: &Var) -> Var {
        let s = pred.shape();
        assert!(s.len() == 3 && weights.shape() == [s[0], s[1]], "weighted_mse: pred {s:?}, weights {:?}", weights.shape());
        let diff = self.sub(pred, target);
        let sq = self.mul(&diff, &diff);
        let w = self.reshape(weights, &[s[0], s[1], 1]);
        self.sum_all(&self.mul(&sq, &w))
    }
}
