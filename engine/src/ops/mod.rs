//! The ops, one file per family (matching shaders/). Each file holds the public op on
//! [`crate::Device`], its GPU dispatch and its plain CPU reference side by side.

pub mod adam;
pub mod attention;
pub mod attention_block;
pub mod copy;
pub mod ddpm;
pub mod elementwise;
pub mod layernorm;
pub mod matmul;
pub mod modulate;
pub mod reduce;
pub mod rng;
pub mod softmax;

/// usize parameter as a uniform word (shapes are checked to fit when tensors are made).
pub(crate) fn u(x: usize) -> u32 {
    u32::try_from(x).expect("size above u32")
}
