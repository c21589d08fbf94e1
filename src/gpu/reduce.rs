//! Launchers for `shaders/reduce.wgsl`.
