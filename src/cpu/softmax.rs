//! CPU twin of `shaders/softmax.wgsl`.
