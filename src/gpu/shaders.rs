//! Every WGSL source, registered in one place. A kernel family is one file `shaders/<stem>.wgsl`;
//! shared helper functions live in `shaders/lib/` and are prepended to the families that use them
//! (WGSL has no includes). The stem is the shader's name everywhere (launcher module, CPU module,
//! tests, benches).

/// Helper snippets (functions only, no bindings).
pub const LIB_RNG: &str = include_str!("../../shaders/lib/rng.wgsl");

/// (stem, parts concatenated in order).
pub const SHADERS: &[(&str, &[&str])] = &[
    ("linear", &[include_str!("../../shaders/linear.wgsl")]),
    (
        "activation",
        &[include_str!("../../shaders/activation.wgsl")],
    ),
    ("gru", &[include_str!("../../shaders/gru.wgsl")]),
    ("attention", &[include_str!("../../shaders/attention.wgsl")]),
    (
        "softmax",
        &[LIB_RNG, include_str!("../../shaders/softmax.wgsl")],
    ),
    ("rng", &[LIB_RNG, include_str!("../../shaders/rng.wgsl")]),
    ("loss", &[include_str!("../../shaders/loss.wgsl")]),
    ("reduce", &[include_str!("../../shaders/reduce.wgsl")]),
    ("optim", &[include_str!("../../shaders/optim.wgsl")]),
    ("env_tj", &[LIB_RNG, include_str!("../../shaders/env_tj.wgsl")]),
    ("env_graph", &[include_str!("../../shaders/env_graph.wgsl")]),
    ("env_mpe", &[LIB_RNG, include_str!("../../shaders/env_mpe.wgsl")]),
];

/// The full source of a registered shader.
pub fn source(stem: &str) -> String {
    let (_, parts) = SHADERS
        .iter()
        .find(|(s, _)| *s == stem)
        .unwrap_or_else(|| panic!("shader `{stem}` is not registered in gpu::shaders::SHADERS"));
    parts.concat()
}
