//! An optional record of the matmuls issued on this thread, so a benchmark can replay exactly
//! the products of a training step and tell how much of the step they take.

use std::cell::RefCell;

/// One matmul call: the stored shapes of A and B, the transposes and whether a bias was added.
#[derive(Clone, Debug, PartialEq)]
pub struct MatmulCall {
    pub a: Vec<usize>,
    pub b: Vec<usize>,
    pub ta: bool,
    pub tb: bool,
    pub bias: bool,
}

thread_local! {
    static MATMULS: RefCell<Option<Vec<MatmulCall>>> = const { RefCell::new(None) };
}

/// Starts recording this thread's matmuls (dropping any earlier record).
pub fn start() {
    MATMULS.with(|m| *m.borrow_mut() = Some(Vec::new()));
}

/// Stops recording and returns what was recorded.
pub fn take() -> Vec<MatmulCall> {
    MATMULS.with(|m| m.borrow_mut().take()).unwrap_or_default()
}

pub(crate) fn record_matmul(a: &[usize], b: &[usize], ta: bool, tb: bool, bias: bool) {
    MATMULS.with(|m| {
        if let Some(v) = m.borrow_mut().as_mut() {
            v.push(MatmulCall { a: a.to_vec(), b: b.to_vec(), ta, tb, bias });
        }
    });
}
