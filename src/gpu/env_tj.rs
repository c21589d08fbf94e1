//! Traffic Junction on the device: the state of E envs lives in GPU buffers and
//! `shaders/env_tj.wgsl` steps it, so a training loop never copies state to the host between
//! steps. Same rules, layout and RNG streams as the CPU envs of
//! [`crate::env::traffic_junction`] (documented there), with bit-identical episodes.
//!
//! Shapes: E envs, N car slots, O observation size. `cars` u32 [6, E, N] (planes
//! `plane_stride(E, N)` apart, plane 0 = active), `envs` u32 [E, S], `pos` f32 [E, N, 2].

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::env::traffic_junction::{
    car, env_field, plane_stride, time_penalty_table, TjConfig, TjLayout, TjState, TjStats,
};
use crate::env::{stream, CTR_PER_STEP};

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    num_envs: u32,
    n: u32,
    plane: u32,
    obs_dim: u32,
    episode_len: u32,
    n_entries: u32,
    routes_per_entry: u32,
    dim: u32,
    car_ch: u32,
    first_env: u32,
    seed: u32,
    stream_step: u32,
    ctr_per_step: u32,
    p_arrive: f32,
    crash_penalty: f32,
    off_route_start: u32,
    off_route_cells: u32,
    off_route_norm: u32,
    off_time_pen: u32,
    _pad: u32,
}

const WG: u32 = 64;

/// E Traffic Junction envs on the device.
pub struct TjGpu {
    cfg: TjConfig,
    layout: TjLayout,
    num_envs: usize,
    params: Params,
    /// Static tables (see the shader header).
    tables: GpuBuf,
    cars: GpuBuf,
    envs: GpuBuf,
    pos: GpuBuf,
    /// Stand-ins for the bindings an entry point does not use (read_write views may not alias).
    spare: [GpuBuf; 3],
}

impl TjGpu {
    /// E = `num_envs` envs with global indices 0..E, at the start of episode 0.
    pub fn new(g: &Gpu, cfg: &TjConfig, num_envs: usize, seed: u32) -> TjGpu {
        Self::with_first_env(g, cfg, 0, num_envs, seed)
    }

    /// E envs with global indices `first_env..first_env + E` (as the CPU twin).
    pub fn with_first_env(
        g: &Gpu,
        cfg: &TjConfig,
        first_env: u32,
        num_envs: usize,
        seed: u32,
    ) -> TjGpu {
        cfg.validate().expect("TjGpu::new: invalid config");
        let layout = TjLayout::new(cfg.kind, cfg.dim);
        let n = cfg.max_cars as usize;
        let o = layout.obs_dim() as usize;
        let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
        assert!(
            num_envs * n * o <= limit && car::FIELDS * plane_stride(num_envs, n) <= limit,
            "TjGpu: obs [E = {num_envs}, N = {n}, O = {o}] exceeds one storage binding \
             ({limit} words); use fewer envs per TjGpu (see with_first_env)"
        );

        let mut words = layout.cell_vocab.clone();
        let off_route_start = words.len() as u32;
        words.extend_from_slice(&layout.route_start);
        let off_route_cells = words.len() as u32;
        words.extend_from_slice(&layout.route_cells);
        let off_route_norm = words.len() as u32;
        words.extend(layout.route_norm.iter().map(|v| v.to_bits()));
        let off_time_pen = words.len() as u32;
        words.extend(time_penalty_table(cfg).iter().map(|v| v.to_bits()));

        let params = Params {
            num_envs: num_envs as u32,
            n: n as u32,
            plane: plane_stride(num_envs, n) as u32,
            obs_dim: o as u32,
            episode_len: cfg.episode_len,
            n_entries: layout.n_entries,
            routes_per_entry: layout.routes_per_entry,
            dim: layout.dim,
            car_ch: 2 + layout.car_class(),
            first_env,
            seed,
            stream_step: stream::STEP,
            ctr_per_step: CTR_PER_STEP,
            p_arrive: cfg.p_arrive,
            crash_penalty: cfg.crash_penalty,
            off_route_start,
            off_route_cells,
            off_route_norm,
            off_time_pen,
            _pad: 0,
        };
        TjGpu {
            tables: g.upload(&words, "tj tables"),
            cars: g.zeros(car::FIELDS * plane_stride(num_envs, n), "tj cars"),
            envs: g.zeros(num_envs * env_field::FIELDS, "tj envs"),
            pos: g.zeros(num_envs * n * 2, "tj pos"),
            spare: [
                g.zeros(4, "tj spare 0"),
                g.zeros(4, "tj spare 1"),
                g.zeros(4, "tj spare 2"),
            ],
            cfg: cfg.clone(),
            layout,
            num_envs,
            params,
        }
    }

    pub fn config(&self) -> &TjConfig {
        &self.cfg
    }
    pub fn layout(&self) -> &TjLayout {
        &self.layout
    }
    /// E.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }
    /// N.
    pub fn num_agents(&self) -> usize {
        self.cfg.max_cars as usize
    }
    /// O.
    pub fn obs_dim(&self) -> usize {
        self.layout.obs_dim() as usize
    }
    /// Change the arrival probability; takes effect from the next recorded step.
    pub fn set_p_arrive(&mut self, p: f32) -> anyhow::Result<()> {
        anyhow::ensure!(
            (0.0..=1.0).contains(&p),
            "set_p_arrive: p = {p} not in [0, 1]"
        );
        self.cfg.p_arrive = p;
        self.params.p_arrive = p;
        Ok(())
    }

    /// active [E, N] u32 (a view of plane 0 of the car state; bindable, read it only).
    pub fn active(&self) -> GpuBuf {
        self.cars.slice(0, self.num_envs * self.num_agents())
    }
    /// pos [E, N, 2] f32: (row, col) of each car, (0, 0) for empty slots.
    pub fn pos(&self) -> &GpuBuf {
        &self.pos
    }
    /// The car state cars [6, E, N] (see `traffic_junction::car`).
    pub fn cars(&self) -> &GpuBuf {
        &self.cars
    }
    /// The per-env state envs [E, S] (see `traffic_junction::env_field`).
    pub fn envs(&self) -> &GpuBuf {
        &self.envs
    }

    /// Record one step of every env: `actions` [E, N] u32 read (0 gas, else brake), `reward`
    /// [E, N] f32 and `done` `[E]` u32 written, state updated, ended episodes reset.
    pub fn step(&self, g: &Gpu, actions: &GpuBuf, reward: &GpuBuf, done: &GpuBuf) {
        let rows = self.num_envs * self.num_agents();
        assert!(actions.len() >= rows, "TjGpu::step: actions [E, N]");
        assert!(reward.len() >= rows, "TjGpu::step: reward [E, N]");
        assert!(done.len() >= self.num_envs, "TjGpu::step: done [E]");
        if self.num_envs == 0 {
            return;
        }
        g.dispatch(
            "env_tj",
            "step",
            &[],
            &self.params,
            &[
                r(&self.tables),
                r(actions),
                rw(&self.cars),
                rw(&self.envs),
                rw(reward),
                rw(done),
                rw(&self.pos),
                rw(&self.spare[0]),
            ],
            grid_for(self.num_envs, WG),
        );
    }

    /// Record the observation obs [E, N, O] f32 (written) of the current state.
    pub fn observe(&self, g: &Gpu, obs: &GpuBuf) {
        let rows = self.num_envs * self.num_agents();
        assert!(
            obs.len() >= rows * self.obs_dim(),
            "TjGpu::observe: obs [E, N, O]"
        );
        if rows == 0 {
            return;
        }
        g.dispatch(
            "env_tj",
            "observe",
            &[],
            &self.params,
            &[
                r(&self.tables),
                r(&self.tables),
                rw(&self.cars),
                rw(&self.envs),
                rw(&self.spare[0]),
                rw(&self.spare[1]),
                rw(&self.pos),
                rw(obs),
            ],
            grid_for(rows, WG),
        );
    }

    /// Record `keep`: keep [E, N] f32 (written) = 1 where a car occupies the slot and was there
    /// at the previous observe (active and τ ≠ 0), else 0 (the CPU twin is
    /// [`crate::env::traffic_junction::TrafficJunction::keep`]).
    pub fn keep(&self, g: &Gpu, keep: &GpuBuf) {
        let rows = self.num_envs * self.num_agents();
        assert_eq!(keep.len(), rows, "TjGpu::keep: keep [E, N]");
        if rows == 0 {
            return;
        }
        g.dispatch(
            "env_tj",
            "keep",
            &[],
            &self.params,
            &[
                r(&self.tables),
                r(&self.tables),
                rw(&self.cars),
                rw(&self.envs),
                rw(&self.spare[0]),
                rw(&self.spare[1]),
                rw(&self.pos),
                rw(&self.spare[2]),
                rw(keep),
            ],
            grid_for(rows, WG),
        );
    }

    /// Read the whole state back (tests, dumps, checkpoints).
    pub fn read_state(&self, g: &Gpu) -> TjState {
        TjState {
            cars: g.read_u32(&self.cars),
            envs: g.read_u32(&self.envs),
            pos: g.read(&self.pos),
        }
    }

    /// Overwrite the state (e.g. a hand-built case or a CPU state to continue on the device).
    pub fn write_state(&self, g: &Gpu, s: &TjState) {
        g.write(&self.cars, &s.cars);
        g.write(&self.envs, &s.envs);
        g.write(&self.pos, &s.pos);
    }

    /// Episode statistics summed over envs (reads envs [E, S] back).
    pub fn read_stats(&self, g: &Gpu) -> TjStats {
        TjStats::from_envs(&g.read_u32(&self.envs), self.cfg.episode_len)
    }
}
