//! Launchers for `shaders/optim.wgsl`.
