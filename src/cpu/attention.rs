//! CPU twin of `shaders/attention.wgsl`.
