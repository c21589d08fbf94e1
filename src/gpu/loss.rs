//! Launchers for `shaders/loss.wgsl`.
