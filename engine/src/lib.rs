//! duet's compute engine: one op API over two backends — WGSL kernels on a wgpu device and a
//! plain CPU reference — so one test body runs on both and the model never asks where it runs.
//!
//! Ops append work: on the GPU each op records a dispatch and nothing is submitted until a
//! result is read or [`Device::flush`] is called; on the CPU each op runs at once.

// In a browser (one thread) wgpu's handles are not Send; the Arcs serve native threads.
#![cfg_attr(target_arch = "wasm32", allow(clippy::arc_with_non_send_sync))]

pub mod checkpoint;
mod cpu;
pub use cpu::cpu_model_name;
pub mod gpu;
pub mod ops;
pub mod optim;
pub mod tape;
pub mod trace;
mod tensor;

pub use cpu::Cpu;
pub use gpu::{Gpu, GpuStats, MatmulVariant, NO_ADAPTER_HINT};
pub use tape::{Grads, Keys, Tape, Var};
pub use tensor::{axis, Ids, Tensor};

use std::sync::Arc;
use tensor::{Data, IdData};

#[derive(Debug)]
pub enum Error {
    /// No usable GPU adapter; the message says what to install.
    NoAdapter(String),
    /// A bad command-line or API argument.
    Invalid(String),
    /// A file that could not be read or written, or has the wrong contents.
    File { path: std::path::PathBuf, msg: String },
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Error::NoAdapter(m) | Error::Invalid(m) => f.write_str(m),
            Error::File { path, msg } => write!(f, "{}: {msg}", path.display()),
        }
    }
}

impl std::error::Error for Error {}

/// Which backend to run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Gpu,
    Cpu,
}

impl Backend {
    /// The names `--backend` accepts.
    pub const NAMES: [&'static str; 2] = ["gpu", "cpu"];
}

impl std::str::FromStr for Backend {
    type Err = Error;
    fn from_str(s: &str) -> Result<Backend, Error> {
        match s {
            "gpu" => Ok(Backend::Gpu),
            "cpu" => Ok(Backend::Cpu),
            _ => Err(Error::Invalid(format!("unknown backend '{s}': use gpu or cpu"))),
        }
    }
}

/// A backend: the GPU through wgpu, or the CPU reference.
#[derive(Clone)]
pub enum Device {
    Cpu(Arc<Cpu>),
    Gpu(Arc<Gpu>),
}

impl Device {
    pub fn open(backend: Backend) -> Result<Device, Error> {
        match backend {
            Backend::Cpu => Ok(Device::cpu()),
            Backend::Gpu => Device::gpu(),
        }
    }

    /// The CPU backend (matmuls on all cores through the gemm crate).
    pub fn cpu() -> Device {
        static CPU: std::sync::OnceLock<Arc<Cpu>> = std::sync::OnceLock::new();
        Device::Cpu(CPU.get_or_init(|| Arc::new(Cpu::new())).clone())
    }

    /// A CPU backend of its own that splits each large matmul into `parts` parts (the default
    /// backend makes one per core): lets a small machine run, and tests check, the splits of a
    /// large one. Tensors it makes work on every CPU backend.
    pub fn cpu_with_matmul_parts(parts: usize) -> Device {
        Device::Cpu(Arc::new(Cpu::with_matmul_parts(parts)))
    }

    /// Opens a GPU adapter; fails with installation advice when there is none.
    pub fn gpu() -> Result<Device, Error> {
        Ok(Device::Gpu(Arc::new(Gpu::open()?)))
    }

    /// [`Device::gpu`] without blocking, for a browser.
    pub async fn gpu_async() -> Result<Device, Error> {
        Ok(Device::Gpu(Arc::new(Gpu::open_async().await?)))
    }

    /// Calls `f` once all work issued so far has finished (at once on the CPU): progress on
    /// a device that runs ahead of the host.
    pub fn when_done(&self, f: impl FnOnce() + Send + 'static) {
        match self {
            Device::Gpu(g) => g.when_done(f),
            Device::Cpu(_) => f(),
        }
    }

    pub fn is_gpu(&self) -> bool {
        matches!(self, Device::Gpu(_))
    }

    /// Adapter name and driver, or the CPU model.
    pub fn describe(&self) -> String {
        match self {
            Device::Gpu(g) => g.describe(),
            Device::Cpu(c) => c.describe(),
        }
    }

    pub fn tensor(&self, shape: &[usize], values: &[f32]) -> Tensor {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "tensor of shape {shape:?} from {} values", values.len());
        match self {
            Device::Cpu(_) => Tensor::from_data(shape, Data::cpu(values.to_vec())),
            Device::Gpu(g) => {
                let buf = g.upload(bytemuck::cast_slice(values), &|| format!("tensor {shape:?}"));
                Tensor::from_data(shape, Data::Gpu(buf, g.clone()))
            }
        }
    }

    /// Overwrites `t` with `values` (ordered after the work recorded so far).
    pub fn write(&self, t: &Tensor, values: &[f32]) {
        assert_eq!(t.numel(), values.len(), "write of {} values into {:?}", values.len(), t.shape());
        match self {
            Device::Cpu(_) => t.cpu_mut().copy_from_slice(values),
            Device::Gpu(g) => g.write(t.buf(), 0, bytemuck::cast_slice(values)),
        }
    }

    /// The most f32 values one tensor may hold here: on the GPU the storage binding limit
    /// (128 MiB under WebGPU's defaults), on the CPU what one allocation can address.
    pub fn max_tensor_elements(&self) -> usize {
        match self {
            Device::Cpu(_) => isize::MAX as usize / 4,
            Device::Gpu(g) => (g.limits.max_storage_buffer_binding_size / 4) as usize,
        }
    }

    /// Whether a tensor of `shape` can be made here. Sizes a user picks are checked with this
    /// where the work is planned, before any op runs: an op asked for a larger tensor panics.
    pub fn check_tensor_size(&self, shape: &[usize]) -> Result<(), Error> {
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        match n {
            Some(n) if n <= self.max_tensor_elements() => Ok(()),
            _ => Err(Error::Invalid(format!(
                "a tensor of shape {shape:?} needs {:.1} MiB, above the device's storage binding limit of {} MiB",
                shape.iter().map(|&d| d as f64).product::<f64>() * 4.0 / (1 << 20) as f64,
                self.max_tensor_elements() >> 18
            ))),
        }
    }

    pub fn zeros(&self, shape: &[usize]) -> Tensor {
        self.full(shape, 0.0)
    }

    pub fn full(&self, shape: &[usize], value: f32) -> Tensor {
        match self {
            Device::Cpu(_) => {
                let mut v = cpu::pool::take(shape.iter().product());
                v.fill(value);
                Tensor::from_data(shape, Data::cpu(v))
            }
            Device::Gpu(_) => {
                let t = self.empty(shape);
                ops::elementwise::fill(self, &t, value);
                t
            }
        }
    }

    /// A tensor whose contents are unspecified until an op writes them.
    pub(crate) fn empty(&self, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        match self {
            Device::Cpu(_) => Tensor::from_data(shape, Data::cpu(cpu::pool::take(n))),
            Device::Gpu(g) => {
                let buf = g.alloc(4 * n as u64, &|| format!("tensor {shape:?}"));
                Tensor::from_data(shape, Data::Gpu(buf, g.clone()))
            }
        }
    }

    pub fn ids(&self, values: &[u32]) -> Ids {
        match self {
            Device::Cpu(_) => Ids::from_data(values.len(), IdData::Cpu(values.to_vec())),
            Device::Gpu(g) => {
                let buf = g.upload(bytemuck::cast_slice(values), &|| format!("{} ids", values.len()));
                Ids::from_data(values.len(), IdData::Gpu(buf, g.clone()))
            }
        }
    }

    /// Moves a tensor to this device (a copy through the host when the backends differ).
    pub fn to_device(&self, t: &Tensor) -> Tensor {
        match (self, &*t.data) {
            (Device::Cpu(_), Data::Cpu(..)) => t.clone(),
            (Device::Gpu(g), Data::Gpu(_, h)) if Arc::ptr_eq(g, h) => t.clone(),
            _ => self.tensor(t.shape(), &t.to_vec()),
        }
    }

    /// Submits the recorded GPU work without waiting (nothing to do on the CPU).
    pub fn flush(&self) {
        if let Device::Gpu(g) = self {
            g.flush();
        }
    }

    /// Waits until all work has finished (for timing).
    pub fn sync(&self) {
        if let Device::Gpu(g) = self {
            g.sync();
        }
    }

    pub fn as_gpu(&self) -> Option<&Arc<Gpu>> {
        match self {
            Device::Gpu(g) => Some(g),
            Device::Cpu(_) => None,
        }
    }
}
