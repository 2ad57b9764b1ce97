//! Buffers by size: a dropped tensor's buffer goes back to a free list and the next request of
//! the same size class takes it, so a warm training or denoising step creates no buffers.

use super::GpuStats;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

#[derive(Default)]
pub(crate) struct Pool {
    free: HashMap<u64, Vec<(u64, wgpu::Buffer)>>,
    next_id: u64,
    pub stats: GpuStats,
}

/// A pooled storage buffer; returns itself to the pool on drop.
pub(crate) struct GpuBuf {
    pub id: u64,
    pub buffer: wgpu::Buffer,
    pub size: u64,
    pool: Arc<Mutex<Pool>>,
}

/// Size classes: multiples of 256 bytes up to 64 KiB, then 8 classes per power of two, so
/// repeated shapes hit exactly and odd ones waste at most 1/8.
fn size_class(bytes: u64) -> u64 {
    if bytes <= 65536 {
        return bytes.div_ceil(256) * 256;
    }
    let step = (1u64 << (63 - bytes.leading_zeros())) / 8;
    bytes.div_ceil(step) * step
}

impl Pool {
    pub fn take(pool: &Arc<Mutex<Pool>>, device: &wgpu::Device, bytes: u64) -> GpuBuf {
        let size = size_class(bytes);
        let mut p = pool.lock().unwrap();
        if let Some((id, buffer)) = p.free.get_mut(&size).and_then(|v| v.pop()) {
            return GpuBuf { id, buffer, size, pool: pool.clone() };
        }
        p.next_id += 1;
        p.stats.buffers_created += 1;
        p.stats.bytes_created += size;
        let id = p.next_id;
        drop(p);
        let buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        GpuBuf { id, buffer, size, pool: pool.clone() }
    }
}

impl Drop for GpuBuf {
    fn drop(&mut self) {
        if let Ok(mut p) = self.pool.lock() {
            p.free.entry(self.size).or_default().push((self.id, self.buffer.clone()));
        }
    }
}
