//! CPU twin of `shaders/rng.wgsl`.
