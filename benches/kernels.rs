//! Criterion benches of every engine kernel at B = 640, 5120, 40960 rows on both backends
//! (the GPU when an adapter exists; lavapipe counts). The cases are the ones `ac2c-gpu bench
//! kernels` runs (`ac2c_gpu::bench::kernel_cases`), so the two never disagree on what is measured.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use ac2c_gpu::bench::{kernel_cases, Targets, BENCH_ROWS};
use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
use ac2c_gpu::gpu::{AdapterPolicy, Gpu};

fn kernels(c: &mut Criterion) {
    let gpu = Gpu::open(AdapterPolicy::Any).ok().map(GpuBackend::new);
    match &gpu {
        Some(g) => eprintln!("GPU benches on {}", g.describe()),
        None => eprintln!("no GPU adapter: CPU benches only"),
    }
    let cpu = CpuBackend::new();
    let targets = Targets {
        cpu: Some(&cpu),
        gpu: gpu.as_ref(),
    };
    let mut group = c.benchmark_group("kernels");
    group.sample_size(10);
    for mut case in kernel_cases(&targets, &BENCH_ROWS) {
        let shape: Vec<String> = case.shape.iter().map(|(k, v)| format!("{k}{v}")).collect();
        let id = format!("{}/{}/{}", case.name, case.backend, shape.join("_"));
        if case.flops > 0.0 {
            group.throughput(Throughput::Elements(case.flops as u64));
        } else {
            group.throughput(Throughput::Bytes(case.bytes as u64));
        }
        group.bench_function(id, |b| {
            b.iter(|| {
                (case.run)();
                (case.sync)();
            })
        });
    }
    group.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
