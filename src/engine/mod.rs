//! What the two backends share: the parameter layout (llm.c style: parameters, gradients and Adam
//! moments are one flat buffer each with the same named offsets, so the optimizer is one flat
//! kernel and zeroing the gradients is one fill) and the device choice.

use anyhow::{bail, Result};

mod backend;
mod cpu_buf;
pub use backend::{Act, AdamConfig, AttnOpts, AttnRound, Backend, CpuBackend, GpuBackend};
pub use cpu_buf::CpuBuf;

/// Bytes of a backend's device buffers: alive now, and the most alive at once since the meter
/// began (the GPU context was made; on the CPU backend, the thread's first buffer) or was last
/// reset ([`Backend::reset_device_peak`], at the start of every training run). Rounded up as the
/// backend stores them (16-byte GPU buffers, 64-byte CPU lines). The GPU's transient read-back
/// staging buffers and the kernels' uniform ring are not counted, nor the CPU backend's scratch
/// `Vec`s.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DeviceMemory {
    pub live: u64,
    pub peak: u64,
}

impl DeviceMemory {
    /// Account `bytes` more alive.
    pub(crate) fn grow(&mut self, bytes: u64) {
        self.live += bytes;
        self.peak = self.peak.max(self.live);
    }

    /// Account `bytes` freed.
    pub(crate) fn shrink(&mut self, bytes: u64) {
        self.live -= bytes;
    }

    /// Start the peak over from what is alive now.
    pub(crate) fn reset_peak(&mut self) {
        self.peak = self.live;
    }
}

/// Every tensor in a [`ParamLayout`] starts on a multiple of this many f32 words (256 bytes), the
/// largest storage-buffer offset alignment wgpu adapters ask for, so a GPU view can bind it.
pub const PARAM_ALIGN: usize = 64;

/// One named tensor in a layout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub len: usize,
}

/// Named offsets into one flat f32 buffer.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ParamLayout {
    entries: Vec<ParamEntry>,
    total: usize,
}

impl ParamLayout {
    pub fn new() -> Self {
        Self::default()
    }

    /// Append a tensor; returns its offset. Names must be unique.
    pub fn add(&mut self, name: &str, shape: &[usize]) -> usize {
        assert!(self.get(name).is_none(), "parameter `{name}` added twice");
        let offset = self.total.next_multiple_of(PARAM_ALIGN);
        let len = shape.iter().product();
        self.entries.push(ParamEntry {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset,
            len,
        });
        self.total = offset + len;
        self.entries.last().map(|e| e.offset).expect("just pushed")
    }

    pub fn get(&self, name: &str) -> Option<&ParamEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// The entry for `name`, or a panic naming it (layouts are built by code, not users).
    pub fn entry(&self, name: &str) -> &ParamEntry {
        self.get(name)
            .unwrap_or_else(|| panic!("no parameter named `{name}` in the layout"))
    }

    pub fn entries(&self) -> &[ParamEntry] {
        &self.entries
    }

    /// Words in the flat buffer (padding included).
    pub fn total(&self) -> usize {
        self.total.next_multiple_of(PARAM_ALIGN)
    }

    /// Number of real parameters (padding excluded).
    pub fn num_params(&self) -> usize {
        self.entries.iter().map(|e| e.len).sum()
    }
}

/// `--device auto|gpu|cpu`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// A real GPU adapter if wgpu finds one, else the CPU backend (a software adapter such as
    /// llvmpipe only when `AC2C_ALLOW_SOFTWARE_GPU=1`).
    #[default]
    Auto,
    /// Any GPU adapter, software ones included; an error if there is none.
    Gpu,
    /// The native CPU backend.
    Cpu,
    /// The native CPU backend with its matrix products in bf16 on Intel AMX (f32 sums).
    CpuBf16,
}

impl std::str::FromStr for DeviceChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            "cpu-bf16" => Ok(Self::CpuBf16),
            other => bail!("unknown device `{other}`: expected auto, gpu, cpu or cpu-bf16"),
        }
    }
}

/// The backend a choice resolved to.
pub enum Resolved {
    Cpu(crate::cpu::gemm::Precision),
    Gpu(Box<crate::gpu::Gpu>),
}

impl Resolved {
    pub fn name(&self) -> String {
        match self {
            Resolved::Cpu(p) => backend::describe_cpu(*p),
            Resolved::Gpu(g) => format!("gpu: {}", g.describe()),
        }
    }
}

/// The CPU backend at a matmul precision (bf16: an error without AMX).
pub fn cpu_backend(p: crate::cpu::gemm::Precision) -> Result<CpuBackend> {
    match p {
        crate::cpu::gemm::Precision::F32 => Ok(CpuBackend::new()),
        crate::cpu::gemm::Precision::Bf16 => CpuBackend::bf16(),
    }
}

/// Resolve `--device`. `auto` never fails: it falls back to the CPU backend.
pub fn resolve(choice: DeviceChoice) -> Result<Resolved> {
    use crate::gpu::{AdapterPolicy, Gpu};
    Ok(match choice {
        DeviceChoice::Cpu => Resolved::Cpu(crate::cpu::gemm::Precision::F32),
        DeviceChoice::CpuBf16 => {
            CpuBackend::bf16()?;
            Resolved::Cpu(crate::cpu::gemm::Precision::Bf16)
        }
        DeviceChoice::Gpu => Resolved::Gpu(Box::new(Gpu::open(AdapterPolicy::Any)?)),
        DeviceChoice::Auto => match Gpu::open(AdapterPolicy::HardwareOnly) {
            Ok(g) => Resolved::Gpu(Box::new(g)),
            Err(_) => Resolved::Cpu(crate::cpu::gemm::Precision::F32),
        },
    })
}
