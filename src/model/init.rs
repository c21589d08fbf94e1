//! Parameter initialisation, PyTorch's defaults, drawn from the program's counter-based RNG on
//! the host (so both backends start from the same bits): `nn.Linear` and `nn.GRUCell` weights
//! and biases uniform in [−1/√fan_in, 1/√fan_in] (fan_in = in features; the GRU's is D).

use crate::cpu::rng::rng_uniform;
use crate::engine::ParamLayout;

/// RNG stream of parameter initialisation (key: seed, stream, tensor index, 0).
pub const INIT_STREAM: u32 = 0x1A17;

/// Fill a flat parameter buffer: every tensor uniform in ±`bound(name, shape)`, padding 0.
pub fn init_uniform(
    layout: &ParamLayout,
    seed: u32,
    bound: impl Fn(&str, &[usize]) -> f32,
) -> Vec<f32> {
    let mut out = vec![0.0f32; layout.total()];
    for (t, e) in layout.entries().iter().enumerate() {
        let b = bound(&e.name, &e.shape);
        let key = [seed, INIT_STREAM, t as u32, 0];
        for (i, v) in out[e.offset..e.offset + e.len].iter_mut().enumerate() {
            *v = b * (2.0 * rng_uniform(key, i as u32) - 1.0);
        }
    }
    out
}
