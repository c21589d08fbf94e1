//! Launchers for `shaders/attention.wgsl`.
