//! Traffic Junction configuration: the `[env]` table of `configs/tj_medium.toml` and
//! `configs/tj_hard.toml`. `kind` picks the level and its preset (DESIGN §6); every other key
//! overrides the preset. Unknown keys and out-of-range values are errors naming the key.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// The level: IC3Net's `difficulty`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum TjKind {
    /// One junction of two two-lane roads, 4 entry points × 3 routes.
    #[serde(rename = "tj_medium")]
    Medium,
    /// Four junctions of four two-lane roads, 8 entry points × 7 routes.
    #[serde(rename = "tj_hard")]
    Hard,
}

/// Largest `max_cars`: the slot draw uses 24-bit uniforms times the number of free slots.
pub const MAX_CARS_LIMIT: u32 = 255;
/// Largest `episode_len` (the per-step RNG counters, `step · CTR_PER_STEP`, stay below 2^32).
pub const EPISODE_LEN_LIMIT: u32 = 100_000;
/// Largest grid side.
pub const DIM_LIMIT: u32 = 255;

/// Traffic Junction settings (vision is fixed at 0: a car sees only its own cell).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TjConfig {
    /// Level: `"tj_medium"` or `"tj_hard"`; selects the road layout and the preset below.
    pub kind: TjKind,
    /// Grid side in cells (IC3Net `dim`): medium even and ≥ 4 (default 6), hard a multiple of 3
    /// and ≥ 9 (default 9). IC3Net's own experiments use 14 (medium) and 18 (hard).
    pub dim: u32,
    /// Car slots N, the most cars in the system at once (IC3Net `nagents`): 10 medium, 20 hard.
    pub max_cars: u32,
    /// Steps per episode (IC3Net `max_steps`): 60 medium, 80 hard. The env resets itself after.
    pub episode_len: u32,
    /// Probability that an entry point adds a car in a step while fewer than `max_cars` are in
    /// the system (IC3Net `add_rate`), in [0, 1]. Default 0.2.
    pub p_arrive: f32,
    /// Reward per active car per step, multiplied by τ, the steps since the car entered
    /// (IC3Net TIMESTEP_PENALTY). Default −0.01.
    pub time_penalty: f32,
    /// Reward added for every car that shares its cell with another car at the end of a step
    /// (IC3Net CRASH_PENALTY uses −10). Default −20.
    pub crash_penalty: f32,
    /// Communication range L in cells (Euclidean, on (row, col) cell coordinates), ≥ 0; `inf`
    /// connects every pair of active cars. Default 2.0.
    pub comm_range: f32,
}

impl TjConfig {
    /// DESIGN §6 medium: 6×6, 10 cars, 60 steps.
    pub fn medium() -> TjConfig {
        TjConfig {
            kind: TjKind::Medium,
            dim: 6,
            max_cars: 10,
            episode_len: 60,
            p_arrive: 0.2,
            time_penalty: -0.01,
            crash_penalty: -20.0,
            comm_range: 2.0,
        }
    }

    /// DESIGN §6 hard: 9×9, 20 cars, 80 steps.
    pub fn hard() -> TjConfig {
        TjConfig {
            kind: TjKind::Hard,
            dim: 9,
            max_cars: 20,
            episode_len: 80,
            ..TjConfig::medium()
        }
    }

    /// The preset of a level.
    pub fn preset(kind: TjKind) -> TjConfig {
        match kind {
            TjKind::Medium => TjConfig::medium(),
            TjKind::Hard => TjConfig::hard(),
        }
    }

    /// Read the `[env]` table: `kind` (required) chooses the preset, the other keys override it.
    pub fn from_toml_table(table: &toml::Table) -> Result<TjConfig> {
        let kind = match table.get("kind") {
            None => bail!("env.kind is missing: set kind = \"tj_medium\" or \"tj_hard\""),
            Some(toml::Value::String(s)) if s == "tj_medium" => TjKind::Medium,
            Some(toml::Value::String(s)) if s == "tj_hard" => TjKind::Hard,
            Some(v) => bail!("env.kind = {v}: expected \"tj_medium\" or \"tj_hard\""),
        };
        let mut merged = toml::Table::try_from(TjConfig::preset(kind))
            .context("serialising the Traffic Junction preset")?;
        for (k, v) in table {
            merged.insert(k.clone(), v.clone());
        }
        let cfg: TjConfig = toml::Value::Table(merged)
            .try_into()
            .map_err(|e| anyhow::anyhow!("[env] ({kind:?} Traffic Junction): {e}"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check every value's range; the error names the key and the allowed range.
    pub fn validate(&self) -> Result<()> {
        match self.kind {
            TjKind::Medium => {
                if self.dim < 4 || !self.dim.is_multiple_of(2) || self.dim > DIM_LIMIT {
                    bail!(
                        "env.dim = {}: tj_medium needs an even grid side in [4, {DIM_LIMIT}]",
                        self.dim
                    );
                }
            }
            TjKind::Hard => {
                if self.dim < 9 || !self.dim.is_multiple_of(3) || self.dim > DIM_LIMIT {
                    bail!(
                        "env.dim = {}: tj_hard needs a grid side that is a multiple of 3 in \
                         [9, {DIM_LIMIT}]",
                        self.dim
                    );
                }
            }
        }
        if !(1..=MAX_CARS_LIMIT).contains(&self.max_cars) {
            bail!(
                "env.max_cars = {}: must be in [1, {MAX_CARS_LIMIT}]",
                self.max_cars
            );
        }
        if !(1..=EPISODE_LEN_LIMIT).contains(&self.episode_len) {
            bail!(
                "env.episode_len = {}: must be in [1, {EPISODE_LEN_LIMIT}]",
                self.episode_len
            );
        }
        if !(0.0..=1.0).contains(&self.p_arrive) {
            bail!("env.p_arrive = {}: must be in [0, 1]", self.p_arrive);
        }
        if !self.time_penalty.is_finite() {
            bail!("env.time_penalty = {}: must be finite", self.time_penalty);
        }
        if !self.crash_penalty.is_finite() {
            bail!("env.crash_penalty = {}: must be finite", self.crash_penalty);
        }
        if self.comm_range.is_nan() || self.comm_range < 0.0 {
            bail!(
                "env.comm_range = {}: must be ≥ 0 (inf for everybody)",
                self.comm_range
            );
        }
        Ok(())
    }
}
