//! The distance-limited communication graph (DESIGN §5) and its cost accounting (paper eq. 18–19),
//! CPU side; the WGSL twin is `shaders/env_graph.wgsl` (launchers in `gpu::env_graph`).
//!
//! # Lists
//! For env e with agent positions `pos [E, N, 2]`, presence `active [E, N]` (u32, 1 = present) and
//! range L:
//! - one-hop  N1(i) = { j ≠ i : i and j active, ‖p_i − p_j‖ ≤ L }
//! - two-hop  N2(i) = ( ∪_{j ∈ N1(i)} N1(j) ) \ N1(i) \ {i}   (agents within L of a one-hop
//!   neighbour; inactive agents never appear, an inactive agent has empty lists)
//!
//! stored as padded index lists `n1_idx [E·N, K]` u32 (agent indices within the env, ascending,
//! unused slots = [`PAD`] = 0xFFFFFFFF), `n1_count [E·N]` u32, and the same for n2; K = N − 1.
//! N ≤ [`MAX_AGENTS`] = 32 (one u32 adjacency bitmask per agent).
//!
//! # Range semantics (identical on both backends)
//! - `L = 0` (or any L < 1e-6): nobody — not even two agents at the same point.
//! - `L = +∞`: every active pair (no distance is computed).
//! - otherwise: j is within range iff `dist2(p_i − p_j) <= r2` with `r2 = L·L` rounded to f32
//!   once on the host. `dist2` ([`dist2`]) is a squared distance written so that every product
//!   in it is exact in f32: each difference d is split into `hi` (its top 12 significant bits, by
//!   masking the low 12 mantissa bits) and `lo = d − hi` (exact, ≤ 12 significant bits), and
//!   `d² = hi·hi + ((hi + hi)·lo + lo·lo)`. Every product of two ≤ 12-bit significands fits in
//!   f32's 24 bits, so a compiler or GPU driver that contracts `a·b + c` into an FMA rounds exactly
//!   as the unfused expression does (the product was exact anyway); the sums are evaluated in the
//!   written order on both sides (no reassociation in Rust or SPIR-V). The result differs from the
//!   true squared distance of the f32 differences by at most a few ulps. Subnormal products
//!   (|d| < 1e-19) may be flushed to zero on a GPU; that cannot change a comparison with
//!   `r2 ≥ 1e-12`, which is why L in (0, 1e-6) is treated as 0.
//!
//! # Cost
//! Per step, with message size w = 32·D bits ([`msg_bits`]) and the controller's gate z [E·N]
//! (f32, z_i = 1 iff z > 0.5): Cost1 = Σ_i |N1(i)|·w; AC2C Cost2 = Σ_{i: z_i=1} |N2(i)|·2w
//! (a relayed message costs two transmissions); GNN Cost2 = Σ_i |N1(i)|·w (a second one-hop
//! round). Both backends accumulate only integer counts ([`CommCounts`]: Σ|N1|, Σ_{z=1}|N2|,
//! Σ|N2|, #opened, #active agent-steps, #steps), summed over all envs and over every step
//! accumulated since the last clear, so CPU and GPU totals are equal exactly. [`CommCounts::report`]
//! turns them into the paper's unit: 10^5 bits per timestep per env, i.e.
//! `count · bits_per_item / (steps · E · 1e5)`, and the opening rate #opened / #active agent-steps.

use rayon::prelude::*;

/// Padding value of unused list slots.
pub const PAD: u32 = u32::MAX;
/// Largest N the graph supports (one u32 bitmask per agent on both backends).
pub const MAX_AGENTS: usize = 32;
/// Ranges below this (and 0) mean "nobody" (see the module docs).
pub const MIN_RANGE: f32 = 1e-6;
/// Envs per rayon task.
const ENV_CHUNK: usize = 64;

/// How a range is applied; `mode` is what the WGSL kernel receives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RangeMode {
    /// L = 0 (or below [`MIN_RANGE`]): no links.
    Nobody,
    /// Compare `dist2 <= r2`.
    Within(f32),
    /// L = +∞: every active pair.
    Everybody,
}

impl RangeMode {
    /// The mode of range `l` (f32; `f32::INFINITY` for everybody). Panics on NaN or l < 0.
    pub fn of(l: f32) -> RangeMode {
        assert!(l >= 0.0, "communication range must be ≥ 0 (got {l})");
        if l == f32::INFINITY {
            RangeMode::Everybody
        } else if l < MIN_RANGE {
            RangeMode::Nobody
        } else {
            RangeMode::Within(l * l)
        }
    }

    /// (mode code, r2) for the shader: 0 nobody, 1 within r2, 2 everybody.
    pub fn code(self) -> (u32, f32) {
        match self {
            RangeMode::Nobody => (0, 0.0),
            RangeMode::Within(r2) => (1, r2),
            RangeMode::Everybody => (2, 0.0),
        }
    }
}

#[inline(always)]
fn sq_split(d: f32) -> f32 {
    let hi = f32::from_bits(d.to_bits() & 0xFFFF_F000);
    let lo = d - hi;
    hi * hi + ((hi + hi) * lo + lo * lo)
}

/// Squared length of (dx, dy) with every product exact in f32 (see the module docs), so that it
/// rounds identically with or without FMA contraction. Mirrored by `dist2` in env_graph.wgsl.
#[inline(always)]
pub fn dist2(dx: f32, dy: f32) -> f32 {
    sq_split(dx) + sq_split(dy)
}

/// One-hop adjacency bitmasks of one env: bit j of `adj[i]` set iff j ∈ N1(i).
/// `pos [N, 2]`, `active [N]`.
#[inline]
pub fn adjacency(pos: &[f32], active: &[u32], n: usize, mode: RangeMode) -> [u32; MAX_AGENTS] {
    let mut adj = [0u32; MAX_AGENTS];
    if mode == RangeMode::Nobody {
        return adj;
    }
    for i in 0..n {
        if active[i] == 0 {
            continue;
        }
        for j in i + 1..n {
            if active[j] == 0 {
                continue;
            }
            let link = match mode {
                RangeMode::Within(r2) => {
                    dist2(pos[2 * i] - pos[2 * j], pos[2 * i + 1] - pos[2 * j + 1]) <= r2
                }
                _ => true,
            };
            let l = link as u32;
            adj[i] |= l << j;
            adj[j] |= l << i;
        }
    }
    adj
}

/// Two-hop bitmask of agent i from the one-hop masks: (∪_{j ∈ N1(i)} N1(j)) \ N1(i) \ {i}.
#[inline]
pub fn two_hop_mask(adj: &[u32; MAX_AGENTS], i: usize) -> u32 {
    let mut m = adj[i];
    let mut reach = 0u32;
    while m != 0 {
        let j = m.trailing_zeros() as usize;
        reach |= adj[j];
        m &= m - 1;
    }
    reach & !adj[i] & !(1u32 << i)
}

/// Write a bitmask as an ascending index list padded with [`PAD`]; returns the count.
#[inline]
fn write_list(mut m: u32, out: &mut [u32]) -> u32 {
    let mut c = 0;
    while m != 0 {
        out[c] = m.trailing_zeros();
        c += 1;
        m &= m - 1;
    }
    out[c..].fill(PAD);
    c as u32
}

/// Lists of one env: `pos [N, 2]`, `active [N]` → `n1_idx [N, K]`, `n1_count [N]`, `n2_idx [N, K]`,
/// `n2_count [N]` (written), K = N − 1.
#[allow(clippy::too_many_arguments)]
pub fn build_env(
    pos: &[f32],
    active: &[u32],
    n: usize,
    mode: RangeMode,
    n1_idx: &mut [u32],
    n1_count: &mut [u32],
    n2_idx: &mut [u32],
    n2_count: &mut [u32],
) {
    let k = n.saturating_sub(1);
    let adj = adjacency(pos, active, n, mode);
    for i in 0..n {
        n1_count[i] = write_list(adj[i], &mut n1_idx[i * k..(i + 1) * k]);
        n2_count[i] = write_list(two_hop_mask(&adj, i), &mut n2_idx[i * k..(i + 1) * k]);
    }
}

/// Lists of all E envs (both cores): `pos [E, N, 2]`, `active [E, N]` → `n1_idx [E·N, K]`,
/// `n1_count [E·N]`, `n2_idx [E·N, K]`, `n2_count [E·N]` (written). `range` = L (f32; 0 nobody,
/// `f32::INFINITY` everybody).
#[allow(clippy::too_many_arguments)]
pub fn build(
    pos: &[f32],
    active: &[u32],
    e: usize,
    n: usize,
    range: f32,
    n1_idx: &mut [u32],
    n1_count: &mut [u32],
    n2_idx: &mut [u32],
    n2_count: &mut [u32],
) {
    assert!(
        n <= MAX_AGENTS,
        "graph: N = {n} agents, at most {MAX_AGENTS} supported"
    );
    let k = n.saturating_sub(1);
    assert_eq!(pos.len(), e * n * 2, "graph: pos must be [E, N, 2]");
    assert_eq!(active.len(), e * n, "graph: active must be [E, N]");
    assert_eq!(n1_idx.len(), e * n * k, "graph: n1_idx must be [E·N, K]");
    assert_eq!(n2_idx.len(), e * n * k, "graph: n2_idx must be [E·N, K]");
    assert_eq!(n1_count.len(), e * n, "graph: n1_count must be [E·N]");
    assert_eq!(n2_count.len(), e * n, "graph: n2_count must be [E·N]");
    let mode = RangeMode::of(range);
    let c = ENV_CHUNK;
    if k == 0 {
        n1_count.fill(0);
        n2_count.fill(0);
        return;
    }
    pos.par_chunks(c * n * 2)
        .zip(active.par_chunks(c * n))
        .zip(n1_idx.par_chunks_mut(c * n * k))
        .zip(n1_count.par_chunks_mut(c * n))
        .zip(n2_idx.par_chunks_mut(c * n * k))
        .zip(n2_count.par_chunks_mut(c * n))
        .for_each(|(((((p, a), i1), c1), i2), c2)| {
            for j in 0..a.len() / n {
                build_env(
                    &p[j * n * 2..(j + 1) * n * 2],
                    &a[j * n..(j + 1) * n],
                    n,
                    mode,
                    &mut i1[j * n * k..(j + 1) * n * k],
                    &mut c1[j * n..(j + 1) * n],
                    &mut i2[j * n * k..(j + 1) * n * k],
                    &mut c2[j * n..(j + 1) * n],
                );
            }
        });
}

/// Owned lists for E envs of N agents (what an env loop keeps between steps).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NeighbourLists {
    pub num_envs: usize,
    pub n: usize,
    /// K = N − 1 slots per row.
    pub k: usize,
    /// [E·N, K] ascending agent indices, [`PAD`] past the count.
    pub n1_idx: Vec<u32>,
    /// [E·N]
    pub n1_count: Vec<u32>,
    /// [E·N, K]
    pub n2_idx: Vec<u32>,
    /// [E·N]
    pub n2_count: Vec<u32>,
}

impl NeighbourLists {
    /// Empty lists (all counts 0, all slots [`PAD`]).
    pub fn new(num_envs: usize, n: usize) -> Self {
        let k = n.saturating_sub(1);
        NeighbourLists {
            num_envs,
            n,
            k,
            n1_idx: vec![PAD; num_envs * n * k],
            n1_count: vec![0; num_envs * n],
            n2_idx: vec![PAD; num_envs * n * k],
            n2_count: vec![0; num_envs * n],
        }
    }

    /// Rebuild from `pos [E, N, 2]`, `active [E, N]` and range L (see [`build`]).
    pub fn build(&mut self, pos: &[f32], active: &[u32], range: f32) {
        build(
            pos,
            active,
            self.num_envs,
            self.n,
            range,
            &mut self.n1_idx,
            &mut self.n1_count,
            &mut self.n2_idx,
            &mut self.n2_count,
        );
    }

    /// N1 of row r = e·N + i as a slice of agent indices.
    pub fn n1(&self, row: usize) -> &[u32] {
        &self.n1_idx[row * self.k..row * self.k + self.n1_count[row] as usize]
    }

    /// N2 of row r = e·N + i as a slice of agent indices.
    pub fn n2(&self, row: usize) -> &[u32] {
        &self.n2_idx[row * self.k..row * self.k + self.n2_count[row] as usize]
    }
}

/// u64 counters as W = 2·len u32 words, (lo, hi) pairs (the device counters' layout).
pub fn u64_words<const W: usize>(x: &[u64]) -> [u32; W] {
    assert_eq!(
        2 * x.len(),
        W,
        "u64_words: {} counters into {W} words",
        x.len()
    );
    let mut w = [0u32; W];
    for (i, &v) in x.iter().enumerate() {
        w[2 * i] = v as u32;
        w[2 * i + 1] = (v >> 32) as u32;
    }
    w
}

/// Counter `i` of words laid out by [`u64_words`].
pub fn u64_at(w: &[u32], i: usize) -> u64 {
    w[2 * i] as u64 | (w[2 * i + 1] as u64) << 32
}

/// Message size in bits for hidden size D: w = 32·D.
pub fn msg_bits(d: usize) -> f64 {
    32.0 * d as f64
}

/// Integer cost counters, summed over envs and accumulated steps (equal on both backends).
/// The GPU keeps them as [`CommCounts::WORDS`] u32 words: (lo, hi) pairs in field order.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CommCounts {
    /// Σ_i |N1(i)| (one-hop messages).
    pub n1: u64,
    /// Σ_{i: z_i = 1} |N2(i)| (two-hop messages the controller opened).
    pub n2_open: u64,
    /// Σ_i |N2(i)| (two-hop messages if every gate were open).
    pub n2_all: u64,
    /// #active agent-steps with z_i = 1.
    pub opened: u64,
    /// #active agent-steps.
    pub agents: u64,
    /// #steps accumulated.
    pub steps: u64,
}

/// Per-step, per-env costs in 10^5 bits (the paper's unit) and the opening rate.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CommCost {
    /// Cost1 = Σ_i |N1(i)|·w.
    pub cost1: f64,
    /// AC2C second round: Σ_{z_i=1} |N2(i)|·2w.
    pub cost2_ac2c: f64,
    /// AC2C with every gate open (the "no controller" ablation): Σ_i |N2(i)|·2w.
    pub cost2_ac2c_open: f64,
    /// GNN-style second round of one-hop: Σ_i |N1(i)|·w.
    pub cost2_gnn: f64,
    /// cost1 + cost2_ac2c.
    pub total_ac2c: f64,
    /// cost1 + cost2_gnn.
    pub total_gnn: f64,
    /// Fraction of active agent-steps with z = 1 (0 when none).
    pub opening_rate: f64,
}

impl CommCounts {
    /// u32 words of the device accumulator.
    pub const WORDS: usize = 12;

    /// Add one step: `n1_count [E·N]`, `n2_count [E·N]`, `z [E·N]` (f32 gate, open iff > 0.5),
    /// `active [E·N]`. Mirrors `cost_accumulate` in env_graph.wgsl.
    pub fn accumulate(&mut self, n1_count: &[u32], n2_count: &[u32], z: &[f32], active: &[u32]) {
        assert!(
            n1_count.len() == n2_count.len()
                && z.len() == n1_count.len()
                && active.len() == z.len(),
            "CommCounts::accumulate: n1_count, n2_count, z, active must all be [E·N]"
        );
        for r in 0..z.len() {
            let act = (active[r] != 0) as u64;
            let open = act * (z[r] > 0.5) as u64;
            self.n1 += n1_count[r] as u64;
            self.n2_all += n2_count[r] as u64;
            self.n2_open += open * n2_count[r] as u64;
            self.opened += open;
            self.agents += act;
        }
        self.steps += 1;
    }

    /// The device accumulator's words ((lo, hi) pairs in field order).
    pub fn to_words(&self) -> [u32; Self::WORDS] {
        u64_words(&[
            self.n1,
            self.n2_open,
            self.n2_all,
            self.opened,
            self.agents,
            self.steps,
        ])
    }

    /// From the device accumulator's words.
    pub fn from_words(w: &[u32]) -> Self {
        assert_eq!(w.len(), Self::WORDS, "CommCounts::from_words: 12 words");
        CommCounts {
            n1: u64_at(w, 0),
            n2_open: u64_at(w, 1),
            n2_all: u64_at(w, 2),
            opened: u64_at(w, 3),
            agents: u64_at(w, 4),
            steps: u64_at(w, 5),
        }
    }

    /// Costs in 10^5 bits per timestep per env: `count · bits / (steps · num_envs · 1e5)`, with
    /// `w_bits` the message size ([`msg_bits`]`(D)`, 4096 for D = 128). A window of no steps
    /// has no cost to report (NaN: a DDPG metrics row logged in the same env step as the one
    /// before it, with `log_every` below the updates per step), and one with no active agent no
    /// opening rate (NaN), rather than zeros that read as measured.
    pub fn report(&self, w_bits: f64, num_envs: usize) -> CommCost {
        let denom = if self.steps == 0 || num_envs == 0 {
            f64::NAN
        } else {
            self.steps as f64 * num_envs as f64 * 1e5
        };
        let cost1 = self.n1 as f64 * w_bits / denom;
        let cost2_ac2c = self.n2_open as f64 * 2.0 * w_bits / denom;
        let cost2_ac2c_open = self.n2_all as f64 * 2.0 * w_bits / denom;
        CommCost {
            cost1,
            cost2_ac2c,
            cost2_ac2c_open,
            cost2_gnn: cost1,
            total_ac2c: cost1 + cost2_ac2c,
            total_gnn: 2.0 * cost1,
            opening_rate: if self.agents == 0 {
                f64::NAN
            } else {
                self.opened as f64 / self.agents as f64
            },
        }
    }
}
