//! Softmax over the rows of [N, C] logits and the softmax cross-entropy loss against one class
//! id per row (classifier training), with its backward from the saved probabilities.
//!
//! Labels out of range (>= C) panic on the CPU backend, naming the op, the row, the label and
//! C. On the GPU the ids live only in device memory and the engine never waits on a read-back
//! inside an op (DESIGN.md), so there the kernels cannot refuse them: such a row's loss and
//! gradient come out NaN, which shows in the first loss read back. Callers build the labels
//! from host data (`Device::ids`) and can check them there.

use super::u;
use crate::cpu::{max, par_units, par_units2, sum, vectorised};
use crate::gpu::{groups_for, Access, KernelDef, WG};
use crate::{Device, Ids, Tensor};

/// softmax.wgsl's `Params` (`labelled`: labels given and the loss wanted).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SoftmaxParams {
    rows: u32,
    classes: u32,
    labelled: u32,
}
const PARAMS: usize = size_of::<SoftmaxParams>();

const CROSS_ENTROPY: KernelDef = KernelDef {
    name: "cross_entropy",
    files: &["softmax.wgsl"],
    entry: "cross_entropy",
    buffers: &[Access::Read, Access::Read, Access::ReadWrite, Access::ReadWrite],
    params: PARAMS,
};
const CROSS_ENTROPY_BACKWARD: KernelDef = KernelDef {
    name: "cross_entropy_backward",
    files: &["softmax.wgsl"],
    entry: "cross_entropy_backward",
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    params: PARAMS,
};
pub(crate) const KERNELS: &[&KernelDef] = &[&CROSS_ENTROPY, &CROSS_ENTROPY_BACKWARD];

/// (rows, classes) of [N, C] logits or probabilities.
fn dims(op: &str, x: &Tensor) -> (usize, usize) {
    assert_eq!(x.rank(), 2, "{op}: takes [N, C] logits, got {:?}", x.shape());
    (x.shape()[0], x.shape()[1])
}

/// Checks `labels` (CPU ids) against `classes`: one per row, each below `classes`.
fn check_labels<'a>(op: &str, labels: &'a Ids, rows: usize, classes: usize) -> Option<&'a [u32]> {
    assert_eq!(labels.len(), rows, "{op}: {} labels for {rows} rows", labels.len());
    assert!(classes > 0 || rows == 0, "{op}: {rows} rows of 0 classes have no valid label");
    let host = match &*labels.data {
        crate::tensor::IdData::Cpu(v) => v,
        crate::tensor::IdData::Gpu(..) => return None,
    };
    if let Some((r, &l)) = host.iter().enumerate().find(|(_, &l)| l as usize >= classes) {
        panic!("{op}: label {l} at row {r} is not below the {classes} classes");
    }
    Some(host)
}

impl Device {
    /// Softmax cross-entropy of logits [N, C] against `labels` (N class ids): returns (loss [N],
    /// probs [N, C]) with loss[n] = logsumexp(logits[n]) - logits[n, label[n]] (stable: from the
    /// row max) and probs = softmax of each row, which [`Device::cross_entropy_backward`] reuses.
    /// A label >= C panics on the CPU and gives a NaN loss on the GPU (see the module notes).
    pub fn cross_entropy(&self, logits: &Tensor, labels: &Ids) -> (Tensor, Tensor) {
        let _t = crate::trace::op("cross_entropy");
        let (rows, classes) = dims("cross_entropy", logits);
        let labels_host = check_labels("cross_entropy", labels, rows, classes);
        let (loss, probs) = (self.empty(&[rows]), self.empty(&[rows, classes]));
        match self {
            Device::Cpu(_) => {
                let xs = logits.cpu();
                let ls = labels_host.expect("GPU ids were passed to a CPU op");
                let (mut ps, mut lo) = (probs.cpu_mut(), loss.cpu_mut());
                par_units2(&mut ps, classes, &mut lo, 1, crate::cpu::MIN_CHUNK_SLOW, |r0, p, l| softmax_rows(&xs[r0 * classes..], classes, Some((&ls[r0..], l)), p));
            }
            Device::Gpu(g) => g.dispatch(
                &CROSS_ENTROPY,
                &SoftmaxParams { rows: u(rows), classes: u(classes), labelled: 1 },
                &[logits.buf(), labels.buf(), probs.buf(), loss.buf()],
                groups_for(rows, WG),
            ),
        }
        (loss, probs)
    }

    /// Softmax of each row of logits [N, C] (a classifier's probabilities at inference): the
    /// forward kernel of [`Device::cross_entropy`] without labels or loss.
    pub fn softmax_rows(&self, logits: &Tensor) -> Tensor {
        let _t = crate::trace::op("softmax_rows");
        let (rows, classes) = dims("softmax_rows", logits);
        let probs = self.empty(&[rows, classes]);
        match self {
            Device::Cpu(_) => {
                let xs = logits.cpu();
                par_units(&mut probs.cpu_mut(), classes, crate::cpu::MIN_CHUNK_SLOW, |r0, p| softmax_rows(&xs[r0 * classes..], classes, None, p));
            }
            Device::Gpu(g) => {
                // The loss binding is written only with labels; it still needs a buffer of its
                // own (the dummy is already bound, read-only, as the labels).
                let loss = self.empty(&[rows.max(1)]);
                g.dispatch(
                    &CROSS_ENTROPY,
                    &SoftmaxParams { rows: u(rows), classes: u(classes), labelled: 0 },
                    &[logits.buf(), &g.dummy, probs.buf(), loss.buf()],
                    groups_for(rows, WG),
                );
            }
        }
        probs
    }

    /// The gradient of [`Device::cross_entropy`]'s loss: dlogits[n, c] = g[n] · (probs[n, c] -
    /// [c == label[n]]) for the saved `probs` [N, C] and the loss gradient `g` [N].
    pub fn cross_entropy_backward(&self, probs: &Tensor, labels: &Ids, g: &Tensor) -> Tensor {
        let _t = crate::trace::op("cross_entropy_backward");
        let (rows, classes) = dims("cross_entropy_backward", probs);
        assert_eq!(g.numel(), rows, "cross_entropy_backward: g {:?} for {rows} rows", g.shape());
        let labels_host = check_labels("cross_entropy_backward", labels, rows, classes);
        let dx = self.empty(&[rows, classes]);
        match self {
            Device::Cpu(_) => {
                let (ps, gs) = (probs.cpu(), g.cpu());
                let ls = labels_host.expect("GPU ids were passed to a CPU op");
                par_units(&mut dx.cpu_mut(), classes, crate::cpu::MIN_CHUNK_SLOW, |r0, o| {
                    for (r, row) in o.chunks_mut(classes.max(1)).enumerate() {
                        let n = r0 + r;
                        let p = &ps[n * classes..(n + 1) * classes];
                        row.iter_mut().zip(p).for_each(|(o, &p)| *o = gs[n] * p);
                        row[ls[n] as usize] = gs[n] * (p[ls[n] as usize] - 1.0);
                    }
                });
            }
            Device::Gpu(gpu) => gpu.dispatch(
                &CROSS_ENTROPY_BACKWARD,
                &SoftmaxParams { rows: u(rows), classes: u(classes), labelled: 1 },
                &[probs.buf(), labels.buf(), g.buf(), dx.buf()],
                groups_for(rows * classes, WG),
            ),
        }
        dx
    }
}

vectorised! {
    /// Softmax of the rows of `xs` (`classes` wide) into `probs`; with labels, each row's loss
    /// (max - x[label]) + ln Σ exp(x - max) into the second slice (labels already checked).
    fn softmax_rows(xs: &[f32], classes: usize, labelled: Option<(&[u32], &mut [f32])>, probs: &mut [f32]) {
        let mut labelled = labelled;
        for (r, p) in probs.chunks_mut(classes.max(1)).enumerate() {
            let x = &xs[r * classes..(r + 1) * classes];
            let m = max(x);
            p.iter_mut().zip(x).for_each(|(p, &v)| *p = math::exp(v - m));
            let s = sum(p);
            let inv = 1.0 / s;
            p.iter_mut().for_each(|p| *p *= inv);
            if let Some((ls, loss)) = labelled.as_mut() {
                loss[r] = (m - x[ls[r] as usize]) + s.ln();
            }
        }
    }
}
