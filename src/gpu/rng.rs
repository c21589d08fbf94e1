//! Launchers for `shaders/rng.wgsl`.
