//! Kernel definitions: which WGSL files make a module, its entry point and its storage bindings.
//! Binding 0 of every kernel is its parameter block (a uniform with a dynamic offset).

/// Every `.wgsl` file under shaders/, embedded in the binary.
pub const SHADER_FILES: &[(&str, &str)] = &[
    ("matmul.wgsl", include_str!("../../../shaders/matmul.wgsl")),
    ("attention.wgsl", include_str!("../../../shaders/attention.wgsl")),
    ("layernorm.wgsl", include_str!("../../../shaders/layernorm.wgsl")),
    ("elementwise.wgsl", include_str!("../../../shaders/elementwise.wgsl")),
    ("reduce.wgsl", include_str!("../../../shaders/reduce.wgsl")),
    ("copy.wgsl", include_str!("../../../shaders/copy.wgsl")),
    ("rng.wgsl", include_str!("../../../shaders/rng.wgsl")),
    ("ddpm.wgsl", include_str!("../../../shaders/ddpm.wgsl")),
    ("adam.wgsl", include_str!("../../../shaders/adam.wgsl")),
    ("modulate.wgsl", include_str!("../../../shaders/modulate.wgsl")),
    ("softmax.wgsl", include_str!("../../../shaders/softmax.wgsl")),
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    ReadWrite,
}

pub struct KernelDef {
    /// Unique name; the pipeline cache key.
    pub name: &'static str,
    /// Files concatenated in order to make the module (a kernel may use helpers of another file,
    /// e.g. the DDPM update draws its noise with rng.wgsl's functions).
    pub files: &'static [&'static str],
    pub entry: &'static str,
    /// Storage buffers at bindings 1.. in order.
    pub buffers: &'static [Access],
    /// Size in bytes of its parameter struct (the uniform at binding 0), a `#[repr(C)]` Pod
    /// struct beside the definition: checked at each dispatch and against the WGSL in the tests.
    pub params: usize,
}

impl KernelDef {
    pub fn source(&self) -> String {
        self.files
            .iter()
            .map(|f| {
                SHADER_FILES
                    .iter()
                    .find(|(n, _)| n == f)
                    .unwrap_or_else(|| panic!("kernel {}: no shader file {f}", self.name))
                    .1
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

/// All kernels of the engine, for validation and warm-up.
pub fn all_kernels() -> Vec<&'static KernelDef> {
    use crate::ops::*;
    [matmul::KERNELS, attention::KERNELS, layernorm::KERNELS, elementwise::KERNELS, reduce::KERNELS, copy::KERNELS, rng::KERNELS, ddpm::KERNELS, adam::KERNELS, modulate::KERNELS, softmax::KERNELS]
        .concat()
}

