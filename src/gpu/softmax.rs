//! Launchers for `shaders/softmax.wgsl`.
