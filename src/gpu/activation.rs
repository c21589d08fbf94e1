//! Launchers for `shaders/activation.wgsl`.
