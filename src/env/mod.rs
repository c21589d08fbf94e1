//! Batched environments (DESIGN §5–§6): E copies of one task stepped at once, struct-of-arrays,
//! branch-free auto-reset, on the CPU (both cores) and in WGSL with identical episodes.
//!
//! Shared conventions (every env follows them):
//! - Rows: agent (e, i) is row `e·N + i`; per-agent arrays are `[E, N, ..]` flattened.
//! - Positions `pos [E, N, 2]` f32; `active [E, N]` u32 (1 = present; TJ cars come and go, MPE
//!   agents are always active).
//! - Randomness: the counter-based RNG of [`crate::cpu::rng`] with key
//!   [`env_key`]`(seed, stream, env, episode)` and counter `step · CTR_PER_STEP + draw`, so an
//!   episode is the same on both backends and for any number of threads or envs.
//! - Communication graph: [`graph`] builds the one-hop and two-hop lists from `pos` and `active`.

pub mod batch;
pub mod batch_cpu;
pub mod batch_gpu;
pub mod graph;
pub mod traffic_junction;

pub mod coop_nav;
pub mod mpe;
pub mod predator_prey;

/// Counters reserved per step within one (env, episode) stream.
pub const CTR_PER_STEP: u32 = 1024;

/// RNG streams, one per purpose, so adding draws to one never shifts another.
pub mod stream {
    /// Initial agent positions at a reset.
    pub const RESET: u32 = 1;
    /// Per-run layouts (CN landmarks), keyed with env = episode = 0.
    pub const LAYOUT: u32 = 2;
    /// Within-episode randomness (TJ arrivals and routes, PP prey noise if any).
    pub const STEP: u32 = 3;
    /// Exploration noise and action sampling of the policy.
    pub const POLICY: u32 = 4;
}

/// The RNG key of one env's episode (see the module docs).
pub fn env_key(seed: u32, stream: u32, env: u32, episode: u32) -> [u32; 4] {
    [seed, stream, env, episode]
}
