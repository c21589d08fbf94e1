//! ac2c-gpu: AC2C (adaptively controlled two-hop communication, AAMAS 2023) for multi-agent RL,
//! on a tensor engine of hand-written WGSL kernels with a native CPU twin of every kernel.
//!
//! - [`gpu`]: the wgpu backend (the only module that touches wgpu) and the kernel launchers.
//! - [`cpu`]: the CPU reference kernels and fast paths (the fallback backend).
//! - [`engine`]: what both backends share: the parameter layout and the device choice.
//! - [`train`]: DDPG / REINFORCE training and evaluation; [`reproduce`]: the paper's tables.

pub mod bench;
pub mod bench_envs;
pub mod cpu;
pub mod engine;
pub mod env;
pub mod gpu;
pub mod model;
pub mod plot;
pub mod render;
pub mod reproduce;
pub mod rollout;
pub mod train;
