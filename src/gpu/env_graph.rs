//! Launchers for `shaders/env_graph.wgsl`: the communication graph and its cost counters on the
//! device. Definitions (range semantics, two-hop rule, cost formulas) are in
//! [`crate::env::graph`], the CPU twin; both give equal lists and equal counts.
//!
//! ```ignore
//! let mut lists = GpuNeighbourLists::new(&g, num_envs, n);
//! lists.build(&g, &pos, &active, range);        // pos [E, N, 2], active [E, N] (GpuBufs)
//! lists.accumulate_cost(&g, &z, &active);       // z [E·N] f32 gate; counts stay on the device
//! let costs = lists.read_counts(&g).report(msg_bits(128), num_envs);   // read back when asked
//! ```

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::env::graph::{CommCounts, RangeMode, MAX_AGENTS};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    e: u32,
    n: u32,
    k: u32,
    mode: u32,
    r2: f32,
    _p: [u32; 3],
}

/// Device-resident lists for E envs of N agents plus the cost accumulator.
pub struct GpuNeighbourLists {
    pub num_envs: usize,
    pub n: usize,
    /// K = N − 1.
    pub k: usize,
    /// [E·N, K] u32, ascending, 0xFFFFFFFF past the count.
    pub n1_idx: GpuBuf,
    /// [E·N] u32.
    pub n1_count: GpuBuf,
    /// [E·N, K] u32.
    pub n2_idx: GpuBuf,
    /// [E·N] u32.
    pub n2_count: GpuBuf,
    /// [12] u32: the [`CommCounts`] as (lo, hi) pairs.
    pub acc: GpuBuf,
}

impl GpuNeighbourLists {
    /// Zeroed lists and counters.
    pub fn new(g: &Gpu, num_envs: usize, n: usize) -> Self {
        assert!(
            n <= MAX_AGENTS,
            "graph: N = {n} agents, at most {MAX_AGENTS} supported"
        );
        let k = n.saturating_sub(1);
        let b = num_envs * n;
        GpuNeighbourLists {
            num_envs,
            n,
            k,
            n1_idx: g.zeros(b * k, "graph n1_idx"),
            n1_count: g.zeros(b, "graph n1_count"),
            n2_idx: g.zeros(b * k, "graph n2_idx"),
            n2_count: g.zeros(b, "graph n2_count"),
            acc: g.zeros(CommCounts::WORDS, "graph cost counters"),
        }
    }

    fn params(&self, range: f32) -> Params {
        let (mode, r2) = RangeMode::of(range).code();
        Params {
            e: self.num_envs as u32,
            n: self.n as u32,
            k: self.k as u32,
            mode,
            r2,
            _p: [0; 3],
        }
    }

    fn launch(
        &self,
        g: &Gpu,
        entry: &'static str,
        p: &Params,
        pos: &GpuBuf,
        act: &GpuBuf,
        z: &GpuBuf,
    ) {
        g.dispatch(
            "env_graph",
            entry,
            &[],
            p,
            &[
                r(pos),
                r(act),
                r(z),
                rw(&self.n1_idx),
                rw(&self.n1_count),
                rw(&self.n2_idx),
                rw(&self.n2_count),
                rw(&self.acc),
            ],
            grid_for(self.num_envs, 64),
        );
    }

    /// Record `graph_build`: `pos [E, N, 2]` f32, `active [E, N]` u32, range L (0 nobody,
    /// `f32::INFINITY` everybody) → the four list buffers (written).
    pub fn build(&self, g: &Gpu, pos: &GpuBuf, active: &GpuBuf, range: f32) {
        let b = self.num_envs * self.n;
        assert_eq!(pos.len(), 2 * b, "graph build: pos must be [E, N, 2]");
        assert_eq!(active.len(), b, "graph build: active must be [E, N]");
        if self.k == 0 {
            g.clear(&self.n1_count);
            g.clear(&self.n2_count);
            return;
        }
        // z is not read by graph_build: pos stands in (a read-only alias).
        self.launch(g, "graph_build", &self.params(range), pos, active, pos);
    }

    /// Record `cost_accumulate` for the current lists: `z [E·N]` f32 gate (open iff > 0.5),
    /// `active [E·N]` u32; adds one step to the device counters.
    pub fn accumulate_cost(&self, g: &Gpu, z: &GpuBuf, active: &GpuBuf) {
        let b = self.num_envs * self.n;
        assert_eq!(z.len(), b, "graph cost: z must be [E·N]");
        assert_eq!(active.len(), b, "graph cost: active must be [E·N]");
        // pos is not read by cost_accumulate: z stands in.
        self.launch(g, "cost_accumulate", &self.params(0.0), z, active, z);
    }

    /// Record a zeroing of the cost counters.
    pub fn clear_counts(&self, g: &Gpu) {
        g.clear(&self.acc);
    }

    /// Overwrite the cost counters (a resumed run's counts since its last `take_cost`).
    pub fn write_counts(&self, g: &Gpu, c: &CommCounts) {
        g.write(&self.acc, &c.to_words());
    }

    /// Read the cost counters back (submits and waits).
    pub fn read_counts(&self, g: &Gpu) -> CommCounts {
        CommCounts::from_words(&g.read_u32(&self.acc))
    }
}
