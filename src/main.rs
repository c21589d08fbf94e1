//! The `ac2c-gpu` command line.

use std::time::Duration;

use anyhow::Result;
use clap::{Parser, Subcommand, ValueEnum};

use ac2c_gpu::bench;
use ac2c_gpu::engine::{self, Backend, CpuBackend, DeviceChoice, GpuBackend, Resolved};
use ac2c_gpu::gpu;

#[derive(Parser)]
#[command(
    name = "ac2c-gpu",
    version,
    about = "AC2C multi-agent RL on a from-scratch WGSL tensor engine (with a native CPU backend)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    /// A hardware GPU if wgpu finds one, else the native CPU backend.
    Auto,
    /// Any GPU adapter (software ones such as llvmpipe included); an error if none.
    Gpu,
    /// The native CPU backend.
    Cpu,
}

impl From<DeviceArg> for DeviceChoice {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::Auto => DeviceChoice::Auto,
            DeviceArg::Gpu => DeviceChoice::Gpu,
            DeviceArg::Cpu => DeviceChoice::Cpu,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// List every GPU adapter with its limits and features, and say which backend `auto` picks.
    Info,
    /// Measure kernels on this machine.
    Bench {
        #[command(subcommand)]
        suite: BenchSuite,
    },
}

#[derive(Subcommand)]
enum BenchSuite {
    /// Every engine kernel at B = 640, 5120, 40960 rows (E = 64, 512, 4096 × N = 10).
    Kernels {
        /// Backend to measure; `auto` measures the CPU backend and, if present, the GPU it would pick.
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Minimum seconds of timing per measurement.
        #[arg(long, default_value_t = 0.5)]
        min_time: f64,
        /// Agent rows to measure (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = bench::BENCH_ROWS)]
        rows: Vec<usize>,
        /// Only the kernels whose name contains this.
        #[arg(long)]
        only: Option<String>,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Info => info(),
        Cmd::Bench {
            suite:
                BenchSuite::Kernels {
                    device,
                    json,
                    min_time,
                    rows,
                    only,
                },
        } => bench_kernels(device.into(), json, min_time, &rows, only.as_deref()),
    }
}

fn info() -> Result<()> {
    let adapters = gpu::list_adapters();
    if adapters.is_empty() {
        println!("GPU adapters: none (wgpu found no Vulkan/Metal/DX12 device)");
    }
    for (i, a) in adapters.iter().enumerate() {
        println!("adapter {i}: {}", a.name);
        println!(
            "  backend {}, type {}, driver {} {}",
            a.backend, a.device_type, a.driver, a.driver_info
        );
        println!(
            "  software: {}",
            if a.is_software {
                "yes (used by `auto` only with AC2C_ALLOW_SOFTWARE_GPU=1)"
            } else {
                "no"
            }
        );
        println!("  limits:");
        for (k, v) in &a.limits {
            println!("    {k:<40} {v}");
        }
        println!(
            "  features: {}",
            if a.features.is_empty() {
                "(none)".to_string()
            } else {
                a.features.join(", ")
            }
        );
    }
    println!("CPU backend: {} threads", rayon::current_num_threads());
    let chosen = engine::resolve(DeviceChoice::Auto)?;
    println!("--device auto picks: {}", chosen.name());
    Ok(())
}

fn bench_kernels(
    device: DeviceChoice,
    json: bool,
    min_time: f64,
    rows: &[usize],
    only: Option<&str>,
) -> Result<()> {
    // `auto` and `cpu` measure the CPU backend; `auto` and `gpu` the GPU they resolve to.
    let gpu = match device {
        DeviceChoice::Cpu => None,
        other => match engine::resolve(other)? {
            Resolved::Gpu(g) => Some(GpuBackend::new(*g)),
            Resolved::Cpu => None,
        },
    };
    let cpu = (device != DeviceChoice::Gpu).then(CpuBackend::new);
    let targets = bench::Targets {
        cpu: cpu.as_ref(),
        gpu: gpu.as_ref(),
    };
    if !json {
        let mut on = Vec::new();
        if let Some(c) = &cpu {
            on.push(c.describe());
        }
        if let Some(g) = &gpu {
            on.push(g.describe());
        }
        println!("# kernels on {}", on.join(" and "));
    }
    for case in bench::kernel_cases(&targets, rows) {
        if only.is_some_and(|o| !case.name.contains(o)) {
            continue;
        }
        let r = case.measure(Duration::from_secs_f64(min_time));
        if json {
            println!("{}", r.to_json());
        } else {
            println!("{}", r.to_row());
        }
    }
    Ok(())
}
