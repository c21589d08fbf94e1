//! CPU twin of `shaders/loss.wgsl`.
