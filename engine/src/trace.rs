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

/// Wall time per op on this thread while a profile is running: on the CPU backend this is
/// where a step's time goes; on the GPU it is only the cost of recording.
#[derive(Clone, Debug, Default)]
pub struct OpTime {
    pub name: &'static str,
    pub calls: usize,
    pub seconds: f64,
}

thread_local! {
    static OPS: RefCell<Option<Vec<OpTime>>> = const { RefCell::new(None) };
}

/// Starts timing this thread's ops (dropping any earlier profile).
pub fn start_ops() {
    OPS.with(|m| *m.borrow_mut() = Some(Vec::new()));
}

/// Stops timing and returns the ops by total time, largest first.
pub fn take_ops() -> Vec<OpTime> {
    let mut v = OPS.with(|m| m.borrow_mut().take()).unwrap_or_default();
    v.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    v
}

/// Times the enclosing op until the guard drops (nothing when no profile runs).
pub(crate) struct OpScope(Option<(&'static str, std::time::Instant)>);

pub(crate) fn op(name: &'static str) -> OpScope {
    let on = OPS.with(|m| m.borrow().is_some());
    OpScope(on.then(|| (name, std::time::Instant::now())))
}

impl Drop for OpScope {
    fn drop(&mut self) {
        let Some((name, t0)) = self.0 else { return };
        let dt = t0.elapsed().as_secs_f64();
        OPS.with(|m| {
            if let Some(v) = m.borrow_mut().as_mut() {
                match v.iter_mut().find(|o| o.name == name) {
                    Some(o) => {
                        o.calls += 1;
                        o.seconds += dt;
                    }
                    None => v.push(OpTime { name, calls: 1, seconds: dt }),
                }
            }
        });
    }
}
