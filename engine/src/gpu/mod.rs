//! The wgpu side of the engine: adapter and queue, a buffer pool, compiled kernels and a
//! recorder that puts many dispatches into one command encoder and submits them together.

mod kernels;
mod pool;
mod signal;

pub use kernels::{all_kernels, Access, KernelDef, SHADER_FILES};
pub(crate) use pool::GpuBuf;

use crate::Error;
use pool::Pool;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

/// Bytes of parameters each dispatch gets: a 256-byte slot in one uniform buffer, selected by a
/// dynamic offset, so a bind group can be reused while the parameters change.
pub const PARAM_SLOT: usize = 256;
/// Slots in the parameter buffer; a recorder holding this many dispatches submits by itself.
const PARAM_SLOTS: usize = 4096;
/// Invocations per workgroup for the simple one-element-per-invocation kernels.
pub const WG: u32 = 64;
/// WebGPU's default `maxStorageBuffersPerShaderStage`, the most any kernel may bind.
pub const WEBGPU_STORAGE_BUFFERS_PER_STAGE: u32 = 8;
/// WebGPU's default `maxStorageBufferBindingSize`: the largest tensor a browser can bind.
pub const WEBGPU_MAX_BINDING_BYTES: u64 = 128 << 20;

/// What the matmul dispatcher picks: lavapipe wants register blocking, real GPUs shared memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatmulVariant {
    /// Large output tile per invocation, small workgroups, no workgroup memory (CPU adapters).
    Register,
    /// Workgroup-memory tiling with barriers (discrete and integrated GPUs).
    Tiled,
}

pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    pub(crate) limits: wgpu::Limits,
    pool: Arc<Mutex<Pool>>,
    kernels: Mutex<HashMap<&'static str, Arc<Kernel>>>,
    bind_groups: Mutex<HashMap<BindKey, wgpu::BindGroup>>,
    /// Locked before `pool` where both are held (`submit`, `stats`), never after it.
    rec: Mutex<Recorder>,
    params: wgpu::Buffer,
    /// A 16-byte buffer bound where a kernel's optional input is absent.
    pub(crate) dummy: GpuBuf,
    matmul_variant: Mutex<MatmulVariant>,
    /// Seconds and count per kernel when profiling (each dispatch then runs alone, awaited).
    profile: Mutex<Option<HashMap<&'static str, (u64, f64)>>>,
}

struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

#[derive(Hash, PartialEq, Eq)]
struct BindKey {
    kernel: &'static str,
    buffers: Vec<u64>,
}

enum Cmd {
    Dispatch { kernel: Arc<Kernel>, bind_group: wgpu::BindGroup, slot: u32, groups: [u32; 3] },
    Copy { src: wgpu::Buffer, src_offset: u64, dst: wgpu::Buffer, dst_offset: u64, size: u64 },
}

#[derive(Default)]
struct Recorder {
    params: Vec<u8>,
    cmds: Vec<Cmd>,
    dispatches: usize,
}

/// Counters for tests and benchmarks.
#[derive(Clone, Copy, Debug, Default)]
pub struct GpuStats {
    pub buffers_created: u64,
    pub bytes_created: u64,
    pub dispatches: u64,
    pub submits: u64,
}

pub const NO_ADAPTER_HINT: &str = "no GPU adapter found. Install a Vulkan driver: on Debian/Ubuntu \
`scripts/setup.sh` installs lavapipe (software Vulkan: mesa-vulkan-drivers, libvulkan1); check it \
with `vulkaninfo --summary`. Without a GPU, run with `--backend cpu`.";

impl Gpu {
    /// Opens the best adapter (a real GPU when there is one, else lavapipe) with WebGPU's default
    /// limits, so everything that runs here also fits a browser.
    pub fn open() -> Result<Gpu, Error> {
        pollster::block_on(Gpu::open_async())
    }

    /// [`Gpu::open`] without blocking: the form a browser needs, whose adapter and device
    /// arrive on its event loop.
    pub async fn open_async() -> Result<Gpu, Error> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        })
        .await
        .map_err(|e| Error::NoAdapter(format!("{NO_ADAPTER_HINT} (wgpu: {e})")))?;
        let info = adapter.get_info();
        let limits = wgpu::Limits::default();
        let supported = adapter.limits();
        if supported.max_storage_buffers_per_shader_stage < limits.max_storage_buffers_per_shader_stage
            || supported.max_storage_buffer_binding_size < limits.max_storage_buffer_binding_size
        {
            return Err(Error::NoAdapter(format!(
                "adapter '{}' does not offer WebGPU's default limits; {NO_ADAPTER_HINT}",
                info.name
            )));
        }
        // No optional features: none of the kernels needs f16, subgroups or timestamps.
        let (device, queue) = adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("duet"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        })
        .await
        .map_err(|e| Error::NoAdapter(format!("adapter '{}' refused a device: {e}. {NO_ADAPTER_HINT}", info.name)))?;
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: (PARAM_SLOT * PARAM_SLOTS) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let pool = Arc::new(Mutex::new(Pool::default()));
        let dummy = Pool::take(&pool, &device, 16);
        let variant = match info.device_type {
            wgpu::DeviceType::Cpu => MatmulVariant::Register,
            _ => MatmulVariant::Tiled,
        };
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
            pool,
            kernels: Mutex::new(HashMap::new()),
            bind_groups: Mutex::new(HashMap::new()),
            rec: Mutex::new(Recorder::default()),
            params,
            dummy,
            matmul_variant: Mutex::new(variant),
            profile: Mutex::new(None),
        })
    }

    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// "NAME (DRIVER, DRIVER_INFO, TYPE, BACKEND)", the parts the adapter tells.
    pub fn describe(&self) -> String {
        let i = &self.info;
        // Browsers tell neither the adapter's name nor its driver.
        let name = if i.name.is_empty() { "unnamed adapter" } else { &i.name };
        let mut parts: Vec<String> = [&i.driver, &i.driver_info].into_iter().filter(|s| !s.is_empty()).cloned().collect();
        parts.push(format!("{:?}", i.device_type));
        parts.push(format!("{:?}", i.backend));
        format!("{name} ({})", parts.join(", "))
    }

    pub fn matmul_variant(&self) -> MatmulVariant {
        *self.matmul_variant.lock().unwrap()
    }

    /// Overrides the adapter-based choice (tests and benchmarks run both on one adapter).
    pub fn set_matmul_variant(&self, v: MatmulVariant) {
        *self.matmul_variant.lock().unwrap() = v;
    }

    pub fn stats(&self) -> GpuStats {
        // The recorder before the pool, as in `submit`: one lock order everywhere.
        let r = self.rec.lock().unwrap();
        let mut s = self.pool.lock().unwrap().stats;
        s.dispatches += r.dispatches as u64;
        s
    }

    /// A pooled buffer of at least `bytes` bytes. Refuses sizes above the storage binding limit
    /// (128 MiB under WebGPU's defaults) with a message naming what was asked for.
    pub(crate) fn alloc(&self, bytes: u64, what: &dyn Fn() -> String) -> GpuBuf {
        let max = self.limits.max_storage_buffer_binding_size;
        if bytes > max {
            panic!(
                "{} needs {:.1} MiB, above the device's storage binding limit of {} MiB; split the work into smaller batches",
                what(),
                bytes as f64 / (1 << 20) as f64,
                max >> 20
            );
        }
        Pool::take(&self.pool, &self.device, bytes.max(4))
    }

    /// A buffer holding `data`, ordered after everything recorded so far.
    pub(crate) fn upload(&self, data: &[u8], what: &dyn Fn() -> String) -> GpuBuf {
        let buf = self.alloc(data.len() as u64, what);
        self.write(&buf, 0, data);
        buf
    }

    /// Writes `data` at `offset` of `buf`, ordered after the work recorded so far (the pool may
    /// hand out a buffer that a recorded dispatch still reads).
    pub(crate) fn write(&self, buf: &GpuBuf, offset: u64, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        let mut rec = self.rec.lock().unwrap();
        if rec.cmds.is_empty() {
            self.queue.write_buffer(&buf.buffer, offset, data);
        } else {
            let padded;
            let bytes = if data.len().is_multiple_of(4) {
                data
            } else {
                padded = [data, &[0u8; 4][..4 - data.len() % 4]].concat();
                &padded[..]
            };
            let staging = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("upload"),
                contents: bytes,
                usage: wgpu::BufferUsages::COPY_SRC,
            });
            rec.cmds.push(Cmd::Copy {
                src: staging,
                src_offset: 0,
                dst: buf.buffer.clone(),
                dst_offset: offset,
                size: bytes.len() as u64,
            });
        }
    }

    fn kernel(&self, def: &'static KernelDef) -> Arc<Kernel> {
        let mut cache = self.kernels.lock().unwrap();
        if let Some(k) = cache.get(def.name) {
            return k.clone();
        }
        let source = def.source();
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(def.name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, a) in def.buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: *a == Access::Read },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(def.name),
            entries: &entries,
        });
        let pipeline_layout = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(def.name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(def.name),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(def.entry),
            compilation_options: Default::default(),
            cache: None,
        });
        let k = Arc::new(Kernel { pipeline, layout });
        cache.insert(def.name, k.clone());
        k
    }

    /// Records one dispatch of `def` with its parameter struct `params` (at most 256 bytes) and
    /// `buffers` bound in order at bindings 1.. . Nothing runs until [`Gpu::flush`] or a read.
    pub(crate) fn dispatch<P: bytemuck::Pod>(&self, def: &'static KernelDef, params: &P, buffers: &[&GpuBuf], groups: [u32; 3]) {
        assert_eq!(buffers.len(), def.buffers.len(), "kernel {} takes {} buffers", def.name, def.buffers.len());
        let params = bytemuck::bytes_of(params);
        assert_eq!(params.len(), def.params, "kernel {}: parameters of {} bytes for a struct of {}", def.name, params.len(), def.params);
        assert!(params.len() <= PARAM_SLOT, "kernel {}: too many parameters", def.name);
        if groups.contains(&0) {
            return;
        }
        let max = self.limits.max_compute_workgroups_per_dimension;
        assert!(groups.iter().all(|&g| g <= max), "kernel {}: {groups:?} workgroups exceed {max}", def.name);
        let kernel = self.kernel(def);
        let bind_group = self.bind_group(def, &kernel, buffers);
        let full = {
            let mut rec = self.rec.lock().unwrap();
            let slot = rec.dispatches as u32;
            let mut words = [0u8; PARAM_SLOT];
            words[..params.len()].copy_from_slice(params);
            rec.params.extend_from_slice(&words);
            rec.cmds.push(Cmd::Dispatch { kernel, bind_group, slot, groups });
            rec.dispatches += 1;
            rec.dispatches == PARAM_SLOTS
        };
        if full {
            self.flush();
        }
        if self.profile.lock().unwrap().is_some() {
            let t0 = std::time::Instant::now();
            self.sync();
            let dt = t0.elapsed().as_secs_f64();
            if let Some(p) = self.profile.lock().unwrap().as_mut() {
                let e = p.entry(def.name).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += dt;
            }
        }
    }

    /// Starts timing every kernel: each dispatch is submitted and awaited on its own, so the
    /// figures include one submit each and the step runs slower; use for where-does-time-go only.
    pub fn start_profile(&self) {
        self.sync();
        *self.profile.lock().unwrap() = Some(HashMap::new());
    }

    /// Stops timing and returns (kernel, dispatches, seconds), most time first.
    pub fn take_profile(&self) -> Vec<(&'static str, u64, f64)> {
        let mut v: Vec<_> = self.profile.lock().unwrap().take().unwrap_or_default().into_iter().map(|(k, (n, t))| (k, n, t)).collect();
        v.sort_by(|a, b| b.2.partial_cmp(&a.2).unwrap());
        v
    }

    fn bind_group(&self, def: &'static KernelDef, kernel: &Kernel, buffers: &[&GpuBuf]) -> wgpu::BindGroup {
        let key = BindKey { kernel: def.name, buffers: buffers.iter().map(|b| b.id).collect() };
        let mut cache = self.bind_groups.lock().unwrap();
        if let Some(bg) = cache.get(&key) {
            return bg.clone();
        }
        // Buffers are pooled and reused, so the cache stays small in steady state; bound it anyway.
        if cache.len() > 8192 {
            cache.clear();
        }
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.params,
                offset: 0,
                size: wgpu::BufferSize::new(PARAM_SLOT as u64),
            }),
        }];
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry { binding: i as u32 + 1, resource: b.buffer.as_entire_binding() });
        }
        let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(def.name),
            layout: &kernel.layout,
            entries: &entries,
        });
        cache.insert(key, bg.clone());
        bg
    }

    /// Submits everything recorded so far as one command buffer (dispatches between copies share
    /// one compute pass).
    pub fn flush(&self) {
        self.submit(None);
    }

    fn submit(&self, readback: Option<(&GpuBuf, u64, &wgpu::Buffer)>) {
        let mut rec = self.rec.lock().unwrap();
        if rec.cmds.is_empty() && readback.is_none() {
            return;
        }
        if !rec.params.is_empty() {
            self.queue.write_buffer(&self.params, 0, &rec.params);
        }
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("duet") });
        let cmds = std::mem::take(&mut rec.cmds);
        let mut i = 0;
        while i < cmds.len() {
            match &cmds[i] {
                Cmd::Copy { src, src_offset, dst, dst_offset, size } => {
                    enc.copy_buffer_to_buffer(src, *src_offset, dst, *dst_offset, *size);
                    i += 1;
                }
                Cmd::Dispatch { .. } => {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
                    while let Some(Cmd::Dispatch { kernel, bind_group, slot, groups }) = cmds.get(i) {
                        pass.set_pipeline(&kernel.pipeline);
                        pass.set_bind_group(0, bind_group, &[slot * PARAM_SLOT as u32]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                    }
                }
            }
        }
        if let Some((src, size, dst)) = readback {
            enc.copy_buffer_to_buffer(&src.buffer, 0, dst, 0, size);
        }
        self.queue.submit([enc.finish()]);
        let mut pool = self.pool.lock().unwrap();
        pool.stats.dispatches += rec.dispatches as u64;
        pool.stats.submits += 1;
        rec.params.clear();
        rec.dispatches = 0;
    }

    /// Copies the first `bytes` of `buf` back to the host, after all recorded work.
    pub(crate) fn read(&self, buf: &GpuBuf, bytes: u64) -> Vec<u8> {
        // A browser delivers the mapping on its event loop, which blocking here would stall.
        if cfg!(target_arch = "wasm32") {
            panic!("a blocking read of a GPU tensor in the browser: use Tensor::to_vec_async");
        }
        pollster::block_on(self.read_async(buf, bytes))
    }

    /// [`Gpu::read`] as a future: the engine's one await point.
    pub(crate) async fn read_async(&self, buf: &GpuBuf, bytes: u64) -> Vec<u8> {
        let size = bytes.div_ceil(4) * 4;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: size.max(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.submit(Some((buf, size, &staging)));
        let (done, mapped) = signal::pair();
        staging.map_async(wgpu::MapMode::Read, .., done);
        // Natively the mapping completes inside poll; a browser's device polls itself.
        self.device.poll(wgpu::PollType::wait_indefinitely()).expect("GPU device lost while waiting for a result");
        mapped.await.expect("mapping the readback buffer failed");
        let view = staging.get_mapped_range(..).expect("readback mapping");
        view[..bytes as usize].to_vec()
    }

    /// Submits what is recorded and calls `f` once the GPU has finished it (progress without a
    /// read-back). Natively `f` runs during a later poll or read.
    pub fn when_done(&self, f: impl FnOnce() + Send + 'static) {
        self.flush();
        self.queue.on_submitted_work_done(f);
    }

    /// Waits until all submitted work has finished (for timing).
    pub fn sync(&self) {
        self.flush();
        self.device.poll(wgpu::PollType::wait_indefinitely()).expect("GPU device lost");
    }
}

/// Workgroups [x, y, z], each at most 65535 (WebGPU's default per axis), covering a flat list of
/// `n` workgroups; kernels decode x + X (y + Y z) and skip the spare ones at the end.
pub fn fold_groups(n: usize) -> [u32; 3] {
    const MAX: usize = 65535;
    let x = n.min(MAX);
    let y = n.div_ceil(x.max(1)).min(MAX);
    let z = n.div_ceil((x * y).max(1));
    assert!(z <= MAX, "{n} workgroups are more than one dispatch can hold");
    [x as u32, y as u32, z as u32]
}

/// Workgroup counts covering `n` items with `per_group` items each; past 65535 groups the count
/// folds into y (kernels compute `gid.x + gid.y * num_workgroups.x * WG`).
pub fn groups_for(n: usize, per_group: u32) -> [u32; 3] {
    let g = n.div_ceil(per_group as usize) as u64;
    if g <= 65535 {
        [g as u32, 1, 1]
    } else {
        let y = g.div_ceil(65535);
        [g.div_ceil(y) as u32, y as u32, 1]
    }
}
