//! f32 tensors (row-major, any rank) and u32 index vectors, living on one backend.

use crate::gpu::{Gpu, GpuBuf};
use crate::Device;
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};

/// A row-major f32 tensor. Cloning is cheap and shares the data.
#[derive(Clone)]
pub struct Tensor {
    shape: Vec<usize>,
    pub(crate) data: Arc<Data>,
}

pub(crate) enum Data {
    Cpu(RwLock<Vec<f32>>, KeptPanels),
    Gpu(GpuBuf, Arc<Gpu>),
}

impl Data {
    pub(crate) fn cpu(values: Vec<f32>) -> Data {
        Data::Cpu(values.into(), KeptPanels::default())
    }
}

/// The tensor's values as the CPU product kernel reads B (`cpu::product::Packed`), made by the
/// first product that takes the tensor as B and dropped when its values are next written: a
/// sample's weights are copied into panels once for all of its steps, where each core of every
/// product copied them (sampling one interaction, that copy took 6% of the perf samples).
#[derive(Default)]
pub(crate) struct KeptPanels(#[cfg(target_arch = "x86_64")] std::sync::Mutex<Option<Arc<crate::cpu::product::Packed>>>);

impl Drop for Data {
    fn drop(&mut self) {
        if let Data::Cpu(v, _) = self {
            crate::cpu::pool::give(std::mem::take(v.get_mut().unwrap_or_else(|e| e.into_inner())));
        }
    }
}

impl Tensor {
    pub(crate) fn from_data(shape: &[usize], data: Data) -> Tensor {
        Tensor { shape: shape.to_vec(), data: Arc::new(data) }
    }

    /// A handle with `shape` over `like`'s data, used only for its shape (by `expand`).
    pub(crate) fn shape_only(shape: &[usize], like: &Tensor) -> Tensor {
        Tensor { shape: shape.to_vec(), data: like.data.clone() }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Size of axis `i`; negative counts from the end.
    pub fn dim(&self, i: isize) -> usize {
        self.shape[axis(i, self.rank())]
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn device(&self) -> Device {
        match &*self.data {
            Data::Cpu(..) => Device::cpu(),
            Data::Gpu(_, g) => Device::Gpu(g.clone()),
        }
    }

    /// The same data under another shape with as many elements.
    pub fn reshape(&self, shape: &[usize]) -> Tensor {
        assert_eq!(
            shape.iter().product::<usize>(),
            self.numel(),
            "reshape {:?} -> {shape:?}: element counts differ",
            self.shape
        );
        Tensor { shape: shape.to_vec(), data: self.data.clone() }
    }

    /// Copies the values to the host (on the GPU this submits the recorded work and waits).
    pub fn to_vec(&self) -> Vec<f32> {
        match &*self.data {
            Data::Cpu(v, _) => v.read().unwrap().clone(),
            Data::Gpu(_, _) if self.numel() == 0 => Vec::new(),
            Data::Gpu(b, g) => bytemuck::pod_collect_to_vec(&g.read(b, 4 * self.numel() as u64)),
        }
    }

    /// [`Tensor::to_vec`] without blocking, for a browser (natively it also works, and waits).
    pub async fn to_vec_async(&self) -> Vec<f32> {
        match &*self.data {
            Data::Gpu(b, g) if self.numel() > 0 => bytemuck::pod_collect_to_vec(&g.read_async(b, 4 * self.numel() as u64).await),
            _ => self.to_vec(),
        }
    }

    pub fn to_scalar(&self) -> f32 {
        assert_eq!(self.numel(), 1, "to_scalar on a tensor of shape {:?}", self.shape);
        self.to_vec()[0]
    }

    pub(crate) fn cpu(&self) -> RwLockReadGuard<'_, Vec<f32>> {
        match &*self.data {
            Data::Cpu(v, _) => v.read().unwrap(),
            Data::Gpu(..) => panic!("a GPU tensor {:?} was passed to a CPU op", self.shape),
        }
    }

    pub(crate) fn cpu_mut(&self) -> RwLockWriteGuard<'_, Vec<f32>> {
        match &*self.data {
            Data::Cpu(v, _kept) => {
                let values = v.write().unwrap();
                // (The values' lock first, as `kept_panels` takes them: no one packs them meanwhile.)
                #[cfg(target_arch = "x86_64")]
                _kept.0.lock().unwrap().take();
                values
            }
            Data::Gpu(..) => panic!("a GPU tensor {:?} was passed to a CPU op", self.shape),
        }
    }

    pub(crate) fn buf(&self) -> &GpuBuf {
        match &*self.data {
            Data::Gpu(b, _) => b,
            Data::Cpu(..) => panic!("a CPU tensor {:?} was passed to a GPU op", self.shape),
        }
    }

    /// This tensor as B [k, n] of the product kernel `lanes` wide ([`KeptPanels`]), packed now
    /// where it is not yet; `values` are its values (the caller's read guard, which keeps any
    /// write out meanwhile).
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn kept_panels(&self, values: &[f32], lanes: usize, k: usize, n: usize) -> Arc<crate::cpu::product::Packed> {
        let Data::Cpu(_, kept) = &*self.data else { panic!("a GPU tensor {:?} was passed to a CPU op", self.shape) };
        assert!(values.len() == self.numel() && self.numel() == k * n, "kept_panels: B [{k}, {n}] from {} values of {:?}", values.len(), self.shape);
        let mut slot = kept.0.lock().unwrap();
        match slot.as_ref().filter(|p| p.holds(lanes, k, n)) {
            Some(p) => p.clone(),
            None => {
                // Safety: values hold [k, n] (the caller's guard on this tensor of that shape),
                // and the caller's lanes come from product::lanes_for.
                let p = Arc::new(unsafe { crate::cpu::product::Packed::new(lanes, values.as_ptr(), n, k, n) });
                *slot = Some(p.clone());
                p
            }
        }
    }

    /// True when both handles share the same storage.
    pub fn same_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.data, &other.data)
    }
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = match &*self.data {
            Data::Cpu(..) => "cpu",
            Data::Gpu(..) => "gpu",
        };
        write!(f, "Tensor({kind}, {:?})", self.shape)
    }
}

/// A vector of u32 (token ids, valid lengths, timesteps) on one backend.
#[derive(Clone)]
pub struct Ids {
    len: usize,
    pub(crate) data: Arc<IdData>,
}

pub(crate) enum IdData {
    Cpu(Vec<u32>),
    Gpu(GpuBuf, Arc<Gpu>),
}

impl Ids {
    pub(crate) fn from_data(len: usize, data: IdData) -> Ids {
        Ids { len, data: Arc::new(data) }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn to_vec(&self) -> Vec<u32> {
        match &*self.data {
            IdData::Cpu(v) => v.clone(),
            IdData::Gpu(_, _) if self.len == 0 => Vec::new(),
            IdData::Gpu(b, g) => bytemuck::pod_collect_to_vec(&g.read(b, 4 * self.len as u64)),
        }
    }

    pub(crate) fn cpu(&self) -> &[u32] {
        match &*self.data {
            IdData::Cpu(v) => v,
            IdData::Gpu(..) => panic!("GPU ids were passed to a CPU op"),
        }
    }

    pub(crate) fn buf(&self) -> &GpuBuf {
        match &*self.data {
            IdData::Gpu(b, _) => b,
            IdData::Cpu(_) => panic!("CPU ids were passed to a GPU op"),
        }
    }
}

/// Resolves a possibly negative axis.
pub fn axis(i: isize, rank: usize) -> usize {
    let a = if i < 0 { rank as isize + i } else { i };
    assert!(a >= 0 && (a as usize) < rank, "axis {i} out of range for rank {rank}");
    a as usize
}
