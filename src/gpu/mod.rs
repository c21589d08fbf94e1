//! The wgpu backend. This is the only module that touches `wgpu` (pinned to 30.x): the API moves
//! between versions, so every call into it lives here.
//!
//! One long-lived [`Gpu`] holds the device, the queue, the pipeline cache and the command encoder
//! that dispatches are recorded into. Kernels are launched with [`Gpu::dispatch`]: binding 0 is a
//! small uniform block of parameters (a `#[repr(C)]` Pod struct mirrored by the shader's `Params`),
//! bindings 1.. are storage buffers in the order the shader declares them (inputs read-only first,
//! then outputs read-write). Nothing is submitted until [`Gpu::submit`] or a read-back, so a whole
//! training step is one submission.
//!
//! Launchers live in one sub-module per kernel family (`gpu::linear::forward`, ...), each a few
//! lines that fill the params struct and choose the grid; the shader sources are registered in
//! [`shaders`].

pub mod shaders;

pub mod activation;
pub mod attention;
pub mod env_tj;
pub mod gru;
pub mod linear;
pub mod loss;
pub mod optim;
pub mod reduce;
pub mod rl;
pub mod rng;
pub mod softmax;

pub mod env_graph;
pub mod env_mpe;

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::rc::Rc;
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, bail, Context, Result};
use wgpu::util::DeviceExt;

use crate::engine::DeviceMemory;

/// Env var that lets `--device auto` pick a software adapter (llvmpipe, WARP, SwiftShader).
pub const ALLOW_SOFTWARE_ENV: &str = "AC2C_ALLOW_SOFTWARE_GPU";
/// Env var that turns "no adapter: GPU test skipped" into a test failure (CI sets it).
pub const REQUIRE_GPU_ENV: &str = "AC2C_REQUIRE_GPU";

/// Bytes per uniform params slot; every kernel's `Params` fits (at most 64 words).
const PARAM_SLOT: u64 = 256;
/// Slots in the uniform ring; recording more dispatches than this before a submit flushes.
const PARAM_SLOTS: u64 = 4096;

/// What the program needs to know about one adapter (for `ac2c-gpu info` and the choice).
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub is_software: bool,
    pub limits: Vec<(String, u64)>,
    pub features: Vec<String>,
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if std::env::var_os("WGPU_BACKEND").is_none() {
        // Compute only: Vulkan, Metal, DX12 (GL lacks the storage-buffer limits we need).
        desc.backends = wgpu::Backends::PRIMARY;
    }
    wgpu::Instance::new(desc)
}

fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
        || info.name.to_lowercase().contains("llvmpipe")
        || info.name.to_lowercase().contains("swiftshader")
        || info.name.to_lowercase().contains("warp")
}

fn report(adapter: &wgpu::Adapter) -> AdapterReport {
    let info = adapter.get_info();
    let l = adapter.limits();
    let limits = vec![
        (
            "max_storage_buffer_binding_size".into(),
            l.max_storage_buffer_binding_size,
        ),
        ("max_buffer_size".into(), l.max_buffer_size),
        (
            "max_storage_buffers_per_shader_stage".into(),
            l.max_storage_buffers_per_shader_stage as u64,
        ),
        (
            "max_compute_workgroup_storage_size".into(),
            l.max_compute_workgroup_storage_size as u64,
        ),
        (
            "max_compute_invocations_per_workgroup".into(),
            l.max_compute_invocations_per_workgroup as u64,
        ),
        (
            "max_compute_workgroup_size_x".into(),
            l.max_compute_workgroup_size_x as u64,
        ),
        (
            "max_compute_workgroups_per_dimension".into(),
            l.max_compute_workgroups_per_dimension as u64,
        ),
        (
            "min_storage_buffer_offset_alignment".into(),
            l.min_storage_buffer_offset_alignment as u64,
        ),
        (
            "min_uniform_buffer_offset_alignment".into(),
            l.min_uniform_buffer_offset_alignment as u64,
        ),
    ];
    let features = adapter
        .features()
        .iter_names()
        .map(|(n, _)| n.to_string())
        .collect();
    AdapterReport {
        is_software: is_software(&info),
        name: info.name,
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: info.driver,
        driver_info: info.driver_info,
        limits,
        features,
    }
}

/// Every adapter wgpu can see, in enumeration order.
pub fn list_adapters() -> Vec<AdapterReport> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(inst_backends()))
        .iter()
        .map(report)
        .collect()
}

fn inst_backends() -> wgpu::Backends {
    wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY)
}

/// Which adapters an open may take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterPolicy {
    /// Only real (hardware) adapters; a software one when `AC2C_ALLOW_SOFTWARE_GPU=1`.
    HardwareOnly,
    /// Any adapter, hardware first (what `--device gpu` and the tests use).
    Any,
}

fn software_allowed() -> bool {
    matches!(
        std::env::var(ALLOW_SOFTWARE_ENV).as_deref(),
        Ok("1") | Ok("true") | Ok("yes")
    )
}

/// A storage buffer view: a shared wgpu buffer, a byte offset and a length in 32-bit words.
/// Views into one buffer (the parameter block) must start on the adapter's storage offset
/// alignment; [`crate::engine::ParamLayout`] aligns every tensor to 64 words (256 bytes).
#[derive(Clone, Debug)]
pub struct GpuBuf {
    buffer: Arc<Metered>,
    offset: u64,
    len: usize,
}

/// A context's storage-buffer bytes (see [`DeviceMemory`]), shared with its buffers' drops.
type Meter = Mutex<DeviceMemory>;

/// A storage buffer, counted in its context's meter until the last view of it drops.
#[derive(Debug)]
struct Metered {
    buffer: wgpu::Buffer,
    meter: Arc<Meter>,
}

impl Metered {
    fn new(buffer: wgpu::Buffer, meter: &Arc<Meter>) -> Arc<Metered> {
        lock(meter).grow(buffer.size());
        Arc::new(Metered {
            buffer,
            meter: meter.clone(),
        })
    }
}

/// The meter, whether or not a thread panicked holding it (its sums stay consistent).
fn lock(meter: &Meter) -> std::sync::MutexGuard<'_, DeviceMemory> {
    meter.lock().unwrap_or_else(|e| e.into_inner())
}

impl std::ops::Deref for Metered {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}

impl Drop for Metered {
    fn drop(&mut self) {
        lock(&self.meter).shrink(self.buffer.size());
    }
}

impl GpuBuf {
    /// Length in 32-bit words.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// A sub-view of `len` words starting `off` words in.
    pub fn slice(&self, off: usize, len: usize) -> GpuBuf {
        assert!(
            off + len <= self.len,
            "GpuBuf::slice {off}+{len} past the end ({})",
            self.len
        );
        GpuBuf {
            buffer: self.buffer.clone(),
            offset: self.offset + 4 * off as u64,
            len,
        }
    }
    /// Byte offset of the view in its buffer.
    pub fn byte_offset(&self) -> u64 {
        self.offset
    }
    fn bytes(&self) -> u64 {
        4 * self.len as u64
    }
    fn same_buffer(&self, other: &GpuBuf) -> bool {
        Arc::ptr_eq(&self.buffer, &other.buffer)
    }
}

/// How a storage binding is used by a kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
}

/// Shorthand for a read-only binding.
pub fn r(b: &GpuBuf) -> (&GpuBuf, Access) {
    (b, Access::Read)
}
/// Shorthand for a read-write binding.
pub fn rw(b: &GpuBuf) -> (&GpuBuf, Access) {
    (b, Access::ReadWrite)
}

/// Workgroup grid for `groups` workgroups, folded into 2-D when past the per-dimension limit.
/// Shaders recover the flat workgroup index as `wid.x + wid.y * nwg.x`.
pub fn grid(groups: u32) -> [u32; 3] {
    const MAX: u32 = 65535;
    if groups <= MAX {
        [groups.max(1), 1, 1]
    } else {
        let y = groups.div_ceil(MAX);
        [groups.div_ceil(y), y, 1]
    }
}

/// Grid for `n` invocations at `wg` invocations per workgroup.
pub fn grid_for(n: usize, wg: u32) -> [u32; 3] {
    grid((n as u64).div_ceil(wg as u64) as u32)
}

#[derive(Clone, PartialEq, Eq, Hash, Debug)]
struct PipelineKey {
    shader: &'static str,
    entry: &'static str,
    constants: Vec<(&'static str, u64)>,
    access: Vec<Access>,
}

struct Pipeline {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

/// Counters for the "dispatches and bytes read back per step" report.
#[derive(Clone, Copy, Debug, Default)]
pub struct GpuCounters {
    pub dispatches: u64,
    pub submits: u64,
    pub bytes_read_back: u64,
    pub bytes_uploaded: u64,
}

/// The long-lived GPU context.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pub report: AdapterReport,
    limits: wgpu::Limits,
    modules: RefCell<HashMap<&'static str, Rc<wgpu::ShaderModule>>>,
    pipelines: RefCell<HashMap<PipelineKey, Rc<Pipeline>>>,
    encoder: RefCell<Option<wgpu::CommandEncoder>>,
    params: wgpu::Buffer,
    param_slot: Cell<u64>,
    counters: Cell<GpuCounters>,
    meter: Arc<Meter>,
}

impl Gpu {
    /// Open the first adapter the policy allows (hardware before software).
    pub fn open(policy: AdapterPolicy) -> Result<Gpu> {
        let inst = instance();
        let mut adapters = pollster::block_on(inst.enumerate_adapters(inst_backends()));
        // Hardware first: discrete, integrated, virtual, then software.
        adapters.sort_by_key(|a| {
            let info = a.get_info();
            match (is_software(&info), info.device_type) {
                (false, wgpu::DeviceType::DiscreteGpu) => 0,
                (false, wgpu::DeviceType::IntegratedGpu) => 1,
                (false, _) => 2,
                (true, _) => 3,
            }
        });
        let allow_sw = policy == AdapterPolicy::Any || software_allowed();
        let adapter = adapters
            .into_iter()
            .find(|a| allow_sw || !is_software(&a.get_info()))
            .ok_or_else(|| {
                if policy == AdapterPolicy::Any {
                    anyhow!(
                        "no GPU adapter found (wgpu saw no Vulkan/Metal/DX12 device). Install a driver \
                         (on Linux without a GPU: Mesa's lavapipe, package mesa-vulkan-drivers) or use \
                         --device cpu"
                    )
                } else {
                    anyhow!(
                        "no hardware GPU adapter found; set {ALLOW_SOFTWARE_ENV}=1 to accept a software \
                         adapter such as llvmpipe, or use --device cpu"
                    )
                }
            })?;
        Self::from_adapter(adapter)
    }

    fn from_adapter(adapter: wgpu::Adapter) -> Result<Gpu> {
        let report = report(&adapter);
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ac2c-gpu"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .with_context(|| format!("requesting a device from adapter {}", report.name))?;
        if limits.min_uniform_buffer_offset_alignment as u64 > PARAM_SLOT {
            bail!(
                "adapter {} needs uniform offsets aligned to more than {PARAM_SLOT} bytes",
                report.name
            );
        }
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params ring"),
            size: PARAM_SLOT * PARAM_SLOTS,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Gpu {
            device,
            queue,
            report,
            limits,
            modules: RefCell::new(HashMap::new()),
            pipelines: RefCell::new(HashMap::new()),
            encoder: RefCell::new(None),
            params,
            param_slot: Cell::new(0),
            counters: Cell::new(GpuCounters::default()),
            meter: Arc::default(),
        })
    }

    /// For tests: any adapter (lavapipe included). `None` with a message when there is none,
    /// unless `AC2C_REQUIRE_GPU=1`, in which case it panics so that CI cannot skip silently.
    pub fn for_tests() -> Option<Gpu> {
        match Gpu::open(AdapterPolicy::Any) {
            Ok(g) => Some(g),
            Err(e) => {
                if matches!(
                    std::env::var(REQUIRE_GPU_ENV).as_deref(),
                    Ok("1") | Ok("true")
                ) {
                    panic!("{REQUIRE_GPU_ENV} is set but no GPU adapter could be opened: {e:#}");
                }
                eprintln!(
                    "GPU test skipped: {e:#} (set {REQUIRE_GPU_ENV}=1 to make this a failure)"
                );
                None
            }
        }
    }

    /// One line naming the adapter, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) [Vulkan, Cpu, Mesa 25.0.7]`.
    pub fn describe(&self) -> String {
        format!(
            "{} [{}, {}, {}]",
            self.report.name, self.report.backend, self.report.device_type, self.report.driver_info
        )
    }

    /// Whether shared-memory tiling is expected to win (discrete/integrated GPUs) over register
    /// tiling (software rasterizers such as llvmpipe, where barriers are expensive).
    pub fn prefers_shared_memory(&self) -> bool {
        !self.report.is_software
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    pub fn counters(&self) -> GpuCounters {
        self.counters.get()
    }

    /// The storage buffers' bytes (see [`DeviceMemory`]).
    pub fn device_memory(&self) -> DeviceMemory {
        *lock(&self.meter)
    }

    /// Start the peak over from what is alive now.
    pub fn reset_device_peak(&self) {
        lock(&self.meter).reset_peak()
    }

    fn bump(&self, f: impl FnOnce(&mut GpuCounters)) {
        let mut c = self.counters.get();
        f(&mut c);
        self.counters.set(c);
    }

    // ---------------------------------------------------------------- buffers

    fn storage_usage() -> wgpu::BufferUsages {
        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
    }

    /// A zero-filled buffer of `len` 32-bit words.
    pub fn zeros(&self, len: usize, label: &str) -> GpuBuf {
        let size = (4 * len.max(1) as u64).next_multiple_of(16);
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: Self::storage_usage(),
            mapped_at_creation: false,
        });
        GpuBuf {
            buffer: Metered::new(buffer, &self.meter),
            offset: 0,
            len,
        }
    }

    /// A new buffer holding `data` (f32 or u32 words; anything Pod of 4 bytes).
    pub fn upload<T: bytemuck::Pod>(&self, data: &[T], label: &str) -> GpuBuf {
        assert_eq!(std::mem::size_of::<T>(), 4, "GPU buffers hold 32-bit words");
        let mut bytes = bytemuck::cast_slice::<T, u8>(data).to_vec();
        bytes.resize((bytes.len().max(4) as u64).next_multiple_of(16) as usize, 0);
        let buffer = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &bytes,
                usage: Self::storage_usage(),
            });
        self.bump(|c| c.bytes_uploaded += bytes.len() as u64);
        GpuBuf {
            buffer: Metered::new(buffer, &self.meter),
            offset: 0,
            len: data.len(),
        }
    }

    /// Overwrite a view with host data. Flushes recorded work first so the write lands after it.
    pub fn write<T: bytemuck::Pod>(&self, dst: &GpuBuf, data: &[T]) {
        assert_eq!(std::mem::size_of::<T>(), 4);
        assert_eq!(
            data.len(),
            dst.len,
            "write: {} words into a view of {}",
            data.len(),
            dst.len
        );
        self.submit();
        self.queue
            .write_buffer(&dst.buffer, dst.offset, bytemuck::cast_slice(data));
        self.bump(|c| c.bytes_uploaded += dst.bytes());
    }

    /// Record a zero fill of a view (one `clear_buffer`, in recording order).
    pub fn clear(&self, dst: &GpuBuf) {
        if dst.len == 0 {
            return;
        }
        let mut enc = self.encoder.borrow_mut();
        let enc = enc.get_or_insert_with(|| self.new_encoder());
        assert!(dst.offset.is_multiple_of(4) && dst.bytes().is_multiple_of(4));
        enc.clear_buffer(&dst.buffer, dst.offset, Some(dst.bytes()));
    }

    /// Record a copy between two views of equal length.
    pub fn copy(&self, src: &GpuBuf, dst: &GpuBuf) {
        assert_eq!(src.len, dst.len, "copy: views of different lengths");
        assert!(
            !src.same_buffer(dst),
            "copy within one buffer is not allowed by wgpu"
        );
        let mut enc = self.encoder.borrow_mut();
        let enc = enc.get_or_insert_with(|| self.new_encoder());
        enc.copy_buffer_to_buffer(
            &src.buffer,
            src.offset,
            &dst.buffer,
            dst.offset,
            Some(src.bytes()),
        );
    }

    /// Submit everything recorded, wait for it, and read a view back as f32.
    pub fn read(&self, src: &GpuBuf) -> Vec<f32> {
        bytemuck::cast_slice(&self.read_words(src)).to_vec()
    }

    /// As [`Gpu::read`], as u32 words.
    pub fn read_u32(&self, src: &GpuBuf) -> Vec<u32> {
        self.read_words(src)
    }

    fn read_words(&self, src: &GpuBuf) -> Vec<u32> {
        if src.len == 0 {
            return Vec::new();
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read-back staging"),
            size: src.bytes(),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        {
            let mut enc = self.encoder.borrow_mut();
            let enc = enc.get_or_insert_with(|| self.new_encoder());
            enc.copy_buffer_to_buffer(&src.buffer, src.offset, &staging, 0, Some(src.bytes()));
        }
        self.submit();
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |res| {
            let _ = tx.send(res);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .expect("GPU device lost while waiting for a read-back");
        rx.recv()
            .expect("map callback dropped")
            .expect("mapping the read-back buffer failed");
        let out = {
            let view = slice
                .get_mapped_range()
                .expect("read-back buffer is mapped");
            bytemuck::cast_slice::<u8, u32>(&view).to_vec()
        };
        staging.unmap();
        self.bump(|c| c.bytes_read_back += src.bytes());
        out
    }

    /// Block until all submitted work has finished (for benchmarks).
    pub fn wait(&self) {
        self.submit();
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .expect("GPU device lost");
    }

    // ---------------------------------------------------------------- dispatch

    fn new_encoder(&self) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("step"),
            })
    }

    /// Submit everything recorded since the last submit (no wait).
    pub fn submit(&self) {
        if let Some(enc) = self.encoder.borrow_mut().take() {
            self.queue.submit([enc.finish()]);
            self.bump(|c| c.submits += 1);
        }
        self.param_slot.set(0);
    }

    fn module(&self, shader: &'static str) -> Rc<wgpu::ShaderModule> {
        if let Some(m) = self.modules.borrow().get(shader) {
            return m.clone();
        }
        let src = shaders::source(shader);
        let m = Rc::new(
            self.device
                .create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(shader),
                    source: wgpu::ShaderSource::Wgsl(src.into()),
                }),
        );
        self.modules.borrow_mut().insert(shader, m.clone());
        m
    }

    fn pipeline(&self, key: &PipelineKey, has_params: bool) -> Rc<Pipeline> {
        if let Some(p) = self.pipelines.borrow().get(key) {
            return p.clone();
        }
        let label = format!("{}::{}{:?}", key.shader, key.entry, key.constants);
        let mut entries = Vec::new();
        if has_params {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        for (i, a) in key.access.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: 1 + i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *a == Access::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(&label),
                entries: &entries,
            });
        let pl = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(&label),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let module = self.module(key.shader);
        let constants: Vec<(&str, f64)> =
            key.constants.iter().map(|(k, v)| (*k, *v as f64)).collect();
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&label),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(key.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        let p = Rc::new(Pipeline { pipeline, layout });
        self.pipelines.borrow_mut().insert(key.clone(), p.clone());
        p
    }

    /// Record one dispatch of `shader::entry` (pipeline-overridable `constants` included in the
    /// cache key). `params` is the shader's uniform `Params` struct (binding 0; pass `&()` for none);
    /// `bufs` are bindings 1.. in declaration order. Read-write views must not overlap any other
    /// view of the same dispatch (wgpu forbids it; the check turns it into a clear panic).
    pub fn dispatch<P: bytemuck::Pod>(
        &self,
        shader: &'static str,
        entry: &'static str,
        constants: &[(&'static str, u64)],
        params: &P,
        bufs: &[(&GpuBuf, Access)],
        workgroups: [u32; 3],
    ) {
        let align = self.limits.min_storage_buffer_offset_alignment as u64;
        for (i, (b, a)) in bufs.iter().enumerate() {
            assert!(
                b.offset % align == 0,
                "{shader}::{entry}: binding {} starts at byte {} which is not a multiple of the \
                 adapter's storage offset alignment {align}",
                i + 1,
                b.offset
            );
            if *a == Access::ReadWrite {
                for (j, (o, _)) in bufs.iter().enumerate() {
                    if i != j && b.same_buffer(o) {
                        let (s0, e0) = (b.offset, b.offset + b.bytes().max(4));
                        let (s1, e1) = (o.offset, o.offset + o.bytes().max(4));
                        assert!(
                            e0 <= s1 || e1 <= s0,
                            "{shader}::{entry}: writable binding {} overlaps binding {}",
                            i + 1,
                            j + 1
                        );
                    }
                }
            }
        }
        let param_bytes = bytemuck::bytes_of(params);
        let has_params = !param_bytes.is_empty();
        assert!(
            param_bytes.len() as u64 <= PARAM_SLOT,
            "{shader}::{entry}: params over {PARAM_SLOT} bytes"
        );
        let key = PipelineKey {
            shader,
            entry,
            constants: constants.to_vec(),
            access: bufs.iter().map(|(_, a)| *a).collect(),
        };
        let p = self.pipeline(&key, has_params);

        if has_params && self.param_slot.get() == PARAM_SLOTS {
            self.submit();
        }
        let slot = self.param_slot.get();
        let mut entries = Vec::with_capacity(bufs.len() + 1);
        if has_params {
            let mut padded = [0u8; PARAM_SLOT as usize];
            padded[..param_bytes.len()].copy_from_slice(param_bytes);
            let size = (param_bytes.len() as u64).next_multiple_of(16);
            self.queue
                .write_buffer(&self.params, slot * PARAM_SLOT, &padded[..size as usize]);
            self.param_slot.set(slot + 1);
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &self.params,
                    offset: slot * PARAM_SLOT,
                    size: std::num::NonZeroU64::new(size),
                }),
            });
        }
        for (i, (b, _)) in bufs.iter().enumerate() {
            // Round the bound range up to 16 bytes (whole vec4s) where the buffer allows; kernels
            // bound-check against their params, never against arrayLength.
            let size = b
                .bytes()
                .max(4)
                .next_multiple_of(16)
                .min(b.buffer.size() - b.offset);
            entries.push(wgpu::BindGroupEntry {
                binding: 1 + i as u32,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &b.buffer,
                    offset: b.offset,
                    size: std::num::NonZeroU64::new(size),
                }),
            });
        }
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &p.layout,
            entries: &entries,
        });
        let mut enc = self.encoder.borrow_mut();
        let enc = enc.get_or_insert_with(|| self.new_encoder());
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(entry),
                timestamp_writes: None,
            });
            pass.set_pipeline(&p.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]);
        }
        self.bump(|c| c.dispatches += 1);
    }
}
