//! A one-shot future that a wgpu callback completes: how a read-back waits without blocking,
//! natively and in a browser alike (where the callback comes from the event loop).

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};

struct Slot<T> {
    value: Option<T>,
    waker: Option<Waker>,
}

/// The callback that sets the value, and the future that yields it.
pub(crate) fn pair<T: Send + 'static>() -> (impl FnOnce(T) + Send + 'static, Signal<T>) {
    let slot = Arc::new(Mutex::new(Slot { value: None, waker: None }));
    let setter = slot.clone();
    let set = move |value: T| {
        let mut s = setter.lock().unwrap();
        s.value = Some(value);
        if let Some(w) = s.waker.take() {
            w.wake();
        }
    };
    (set, Signal { slot })
}

pub(crate) struct Signal<T> {
    slot: Arc<Mutex<Slot<T>>>,
}

impl<T> Future for Signal<T> {
    type Output = T;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<T> {
        let mut s = self.slot.lock().unwrap();
        match s.value.take() {
            Some(v) => Poll::Ready(v),
            None => {
                s.waker = Some(cx.waker().clone());
                Poll::Pending
            }
        }
    }
}
