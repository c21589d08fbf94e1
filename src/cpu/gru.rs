//! CPU twin of `shaders/gru.wgsl`.
