//! CPU twin of `shaders/activation.wgsl`.
