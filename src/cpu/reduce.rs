//! CPU twin of `shaders/reduce.wgsl`.
