//! CPU twin of `shaders/optim.wgsl`.
