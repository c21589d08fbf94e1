//! Launchers for `shaders/gru.wgsl`.
