//! What Cooperative Navigation ([`super::coop_nav`]) and Predator Prey ([`super::predator_prey`])
//! share: MPE physics (DESIGN §6), the per-agent reward core, nearest-k selection, reset and
//! layout draws, config checks, and the [`MpeEnv`] trait both batched envs implement. The WGSL
//! twin of everything here is `shaders/env_mpe.wgsl`, which repeats each formula in the same
//! operation order. CPU and GPU agree to the last bits only where the driver rounds `/` and
//! `sqrt` correctly and does not contract `a·b + c` into an FMA (WGSL allows both: division and
//! `sqrt` to a few ULP); the tests hold them within 1e-5 over 200 steps (on lavapipe in CI; a
//! hardware GPU has not been run here).
//!
//! # Physics (one step, all bodies of one env)
//! ```text
//! f_b   = action_b                                   (clipped to [−1,1]², × accel; prey: bot)
//! for a < b, both colliding bodies:                   (MPE's pair order)
//!     δ = p_a − p_b,  d = ‖δ‖,  d_min = size_a + size_b,  k = contact_margin
//!     z = (d_min − d)/k,  pen = k·softplus(z) = k·(max(z, 0) + ln(1 + exp(−|z|)))   (stable)
//!     s = contact_force · pen / max(d, 1e-30);  f_a += s·δ;  f_b −= s·δ
//! v ← v·(1 − damping) + f·(dt/mass);  p ← p + v·dt
//! ```
//! exp and ln(1 + ·) are evaluated by [`exp_nonpos`] and [`log1p_unit`] (basic operations only,
//! identical on both backends) rather than by the math libraries, whose last bits differ between
//! CPU and GPU: the stiff contact (force 100, margin 1e-3) would amplify such a difference by
//! orders of magnitude within a few steps of sustained contact.
//! Pairs with d² ≥ (d_min + 24k)² are skipped (z ≤ −24): their force would be below
//! contact_force·k·e^−24 ≈ 4e-12. Coincident bodies (d = 0) exert no force (δ = 0).
//!
//! # Reward of agent i (after the physics step; "targets" = CN landmarks or PP prey)
//! `dist_scale·(−Σ_t min_a ‖p_a − t‖ − collisions_i) + detection_i − near_penalty·near_i`, with
//! collisions_i = #{j ≠ i : d²(i,j) < (2·agent_size)²}, near_i = #{j ≠ i : d²(i,j) < near_range²},
//! detection_i = detect_near_bonus if min_t d²(i,t) < detect_near², else detect_far_bonus if
//! < detect_far², else 0. Every threshold is applied to squared distances `dx·dx + dy·dy` against
//! a squared radius rounded to f32 once on the host (both backends).
//!
//! # Nearest-k
//! The k nearest by squared distance `dx·dx + dy·dy`, nearest first, ties to the lower index.

use anyhow::{bail, ensure, Result};

use super::{env_key, stream};
use crate::cpu::rng::rng_uniform;

/// Most agents (N) and most landmarks/prey (M) per env.
pub const MAX_N: usize = 32;
/// See [`MAX_N`].
pub const MAX_M: usize = 32;
/// Envs per rayon task in the batched steps.
pub(crate) const ENV_CHUNK: usize = 32;
/// Pairs with z = (d_min − d)/k below −SKIP_Z are skipped (their force would be < 4e-12).
pub(crate) const SKIP_Z: f32 = 24.0;
/// Most nearest agents / prey an observation may list (config keys `obs_*`).
pub const MAX_OBS_K: usize = 8;
/// Largest f32, the "no candidate yet" distance of the nearest-k search.
pub(crate) const FAR: f32 = f32::MAX;

/// The shape every batched MPE env exposes (CN and PP), so callers and tests can be generic.
/// Rows: agent (e, i) is row e·N + i.
pub trait MpeEnv {
    /// E.
    fn num_envs(&self) -> usize;
    /// N (agents = predators in PP).
    fn num_agents(&self) -> usize;
    /// O (28 for CN, 16 for PP with the defaults).
    fn obs_dim(&self) -> usize;
    /// U = 2 (a force in [−1, 1]²).
    fn action_dim(&self) -> usize {
        2
    }
    /// The env's communication range L (config key `comm_range`).
    fn comm_range(&self) -> f32;
    /// obs [E, N, O] (written) for the current state.
    fn observe(&self, obs: &mut [f32]);
    /// One step of every env: actions [E, N, 2] (clipped to [−1, 1], × accel) → reward [E, N],
    /// done [E] u32 (written; 1 when the episode ended with this step, after which that env was
    /// reset to a new episode).
    fn step(&mut self, actions: &[f32], reward: &mut [f32], done: &mut [u32]);
    /// pos [E, N, 2].
    fn pos(&self) -> &[f32];
    /// vel [E, N, 2].
    fn vel(&self) -> &[f32];
    /// active [E, N] u32: all ones (MPE agents never leave), for the graph.
    fn active(&self) -> &[u32];
    /// Steps taken in the current episode, [E].
    fn steps(&self) -> &[u32];
    /// Episode number of each env, [E] (0 after `new`, +1 at each auto-reset).
    fn episodes(&self) -> &[u32];
    /// keep [E, N] f32 (written): 1 where the env's step counter is not 0, i.e. the row holds
    /// the same agent as at the previous observe; 0 at the start of an episode (the first
    /// observe and the one after a done). Mirrors `mpe_keep` in env_mpe.wgsl.
    fn keep(&self, keep: &mut [f32]) {
        let n = self.num_agents();
        assert_eq!(keep.len(), self.num_envs() * n, "keep: keep must be [E, N]");
        if n == 0 {
            return;
        }
        for (k, &s) in keep.chunks_exact_mut(n).zip(self.steps()) {
            k.fill(if s != 0 { 1.0 } else { 0.0 });
        }
    }
}

/// Derived constants of one env config (f32, rounded once on the host): what the CPU step uses
/// and what the WGSL `Params` mirrors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Consts {
    pub n: usize,
    pub m: usize,
    pub o: usize,
    pub episode_len: u32,
    /// 1 − damping.
    pub keep: f32,
    /// dt / mass.
    pub force_scale: f32,
    pub dt: f32,
    pub contact_force: f32,
    pub margin: f32,
    /// SKIP_Z · margin.
    pub skip: f32,
    /// Agent (CN agent, PP predator) size.
    pub size_a: f32,
    /// Other body size (PP prey; CN landmark, which does not collide).
    pub size_b: f32,
    pub accel_a: f32,
    pub accel_b: f32,
    /// Closest agents in the observation.
    pub obs_a: usize,
    /// Closest targets (PP prey) in the observation (CN: 0, all landmarks are observed).
    pub obs_b: usize,
    pub dist_scale: f32,
    pub near2: f32,
    pub near_penalty: f32,
    pub det1_2: f32,
    pub det1_bonus: f32,
    pub det2_2: f32,
    pub det2_bonus: f32,
    /// (2·size_a)²: agent–agent collision in the reward.
    pub coll2: f32,
    /// (size_a + size_b)²: a prey is caught (PP).
    pub caught2: f32,
    /// PP: prey beyond ±bound on an axis are pushed back.
    pub bound: f32,
    /// PP: prey take part in contact forces.
    pub prey_collide: bool,
}

/// Physics keys shared by both configs.
pub(crate) struct PhysicsKeys {
    pub dt: f32,
    pub damping: f32,
    pub contact_force: f32,
    pub contact_margin: f32,
    pub mass: f32,
}

/// Reward keys shared by both configs.
pub(crate) struct RewardKeys {
    pub dist_scale: f32,
    pub near_range: f32,
    pub near_penalty: f32,
    pub detect_near: f32,
    pub detect_near_bonus: f32,
    pub detect_far: f32,
    pub detect_far_bonus: f32,
}

/// The `physics()` and `reward()` accessors of a config struct that has the shared keys as
/// fields of the same names (both MPE configs do).
macro_rules! shared_keys {
    ($cfg:ty) => {
        impl $cfg {
            pub(crate) fn physics(&self) -> $crate::env::mpe::PhysicsKeys {
                $crate::env::mpe::PhysicsKeys {
                    dt: self.dt,
                    damping: self.damping,
                    contact_force: self.contact_force,
                    contact_margin: self.contact_margin,
                    mass: self.mass,
                }
            }

            pub(crate) fn reward(&self) -> $crate::env::mpe::RewardKeys {
                $crate::env::mpe::RewardKeys {
                    dist_scale: self.dist_scale,
                    near_range: self.near_range,
                    near_penalty: self.near_penalty,
                    detect_near: self.detect_near,
                    detect_near_bonus: self.detect_near_bonus,
                    detect_far: self.detect_far,
                    detect_far_bonus: self.detect_far_bonus,
                }
            }
        }
    };
}
pub(crate) use shared_keys;

impl Consts {
    pub(crate) fn fill(&mut self, ph: &PhysicsKeys, rw: &RewardKeys) {
        self.keep = 1.0 - ph.damping;
        self.force_scale = ph.dt / ph.mass;
        self.dt = ph.dt;
        self.contact_force = ph.contact_force;
        self.margin = ph.contact_margin;
        self.skip = SKIP_Z * ph.contact_margin;
        self.dist_scale = rw.dist_scale;
        self.near2 = rw.near_range * rw.near_range;
        self.near_penalty = rw.near_penalty;
        self.det1_2 = rw.detect_near * rw.detect_near;
        self.det1_bonus = rw.detect_near_bonus;
        self.det2_2 = rw.detect_far * rw.detect_far;
        self.det2_bonus = rw.detect_far_bonus;
        self.coll2 = (2.0 * self.size_a) * (2.0 * self.size_a);
        self.caught2 = (self.size_a + self.size_b) * (self.size_a + self.size_b);
    }

    pub(crate) fn empty() -> Self {
        Consts {
            n: 0,
            m: 0,
            o: 0,
            episode_len: 0,
            keep: 0.0,
            force_scale: 0.0,
            dt: 0.0,
            contact_force: 0.0,
            margin: 0.0,
            skip: 0.0,
            size_a: 0.0,
            size_b: 0.0,
            accel_a: 0.0,
            accel_b: 0.0,
            obs_a: 0,
            obs_b: 0,
            dist_scale: 0.0,
            near2: 0.0,
            near_penalty: 0.0,
            det1_2: 0.0,
            det1_bonus: 0.0,
            det2_2: 0.0,
            det2_bonus: 0.0,
            coll2: 0.0,
            caught2: 0.0,
            bound: 0.0,
            prey_collide: false,
        }
    }
}

// ------------------------------------------------------------------ config checks

/// `Err("env.<key> = <v>: must be <what>")` unless `ok`.
pub(crate) fn check<T: std::fmt::Display>(key: &str, v: T, ok: bool, what: &str) -> Result<()> {
    if !ok {
        bail!("env.{key} = {v}: must be {what}");
    }
    Ok(())
}

/// A finite, strictly positive f32.
pub(crate) fn check_pos(key: &str, v: f32) -> Result<()> {
    check(key, v, v.is_finite() && v > 0.0, "a finite number > 0")
}

/// A finite f32 ≥ 0.
pub(crate) fn check_nonneg(key: &str, v: f32) -> Result<()> {
    check(key, v, v.is_finite() && v >= 0.0, "a finite number ≥ 0")
}

pub(crate) fn check_physics(p: &PhysicsKeys) -> Result<()> {
    check_pos("dt", p.dt)?;
    check(
        "damping",
        p.damping,
        (0.0..=1.0).contains(&p.damping),
        "in [0, 1]",
    )?;
    check_nonneg("contact_force", p.contact_force)?;
    check_pos("contact_margin", p.contact_margin)?;
    check_pos("mass", p.mass)
}

pub(crate) fn check_reward(r: &RewardKeys) -> Result<()> {
    check(
        "dist_scale",
        r.dist_scale,
        r.dist_scale.is_finite(),
        "finite",
    )?;
    check_nonneg("near_range", r.near_range)?;
    check(
        "near_penalty",
        r.near_penalty,
        r.near_penalty.is_finite(),
        "finite",
    )?;
    check_nonneg("detect_near", r.detect_near)?;
    check(
        "detect_far",
        r.detect_far,
        r.detect_far.is_finite() && r.detect_far >= r.detect_near,
        "finite and ≥ detect_near",
    )?;
    check(
        "detect_near_bonus",
        r.detect_near_bonus,
        r.detect_near_bonus.is_finite(),
        "finite",
    )?;
    check(
        "detect_far_bonus",
        r.detect_far_bonus,
        r.detect_far_bonus.is_finite(),
        "finite",
    )
}

/// A communication range: ≥ 0, `inf` allowed (everybody); 0 means nobody.
pub(crate) fn check_range(key: &str, v: f32) -> Result<()> {
    check(
        key,
        v,
        v == 0.0 || v == f32::INFINITY || (v.is_finite() && v >= super::graph::MIN_RANGE),
        "0 (nobody), inf (everybody) or a finite number ≥ 1e-6",
    )
}

/// Parse `[env]` with `kind = <kind>` into a config struct (unknown keys are errors).
pub(crate) fn from_table<T: serde::de::DeserializeOwned>(
    table: &toml::Table,
    kind: &str,
) -> Result<T> {
    match table.get("kind") {
        Some(toml::Value::String(k)) if k == kind => {}
        Some(v) => bail!("env.kind = {v}: expected \"{kind}\""),
        None => bail!("env.kind is missing: expected kind = \"{kind}\""),
    }
    let mut t = table.clone();
    t.remove("kind");
    toml::Value::Table(t)
        .try_into::<T>()
        .map_err(|e| anyhow::anyhow!("[env] (kind = \"{kind}\"): {e}"))
}

// ------------------------------------------------------------------ draws

/// Uniform in [−1, 1) from draw `ctr` of the stream (exact: 2u − 1 on the 2^-24 grid).
#[inline]
pub(crate) fn uniform_pm1(key: [u32; 4], ctr: u32) -> f32 {
    2.0 * rng_uniform(key, ctr) - 1.0
}

/// Reset draws of one env's episode: body b (agents first, then PP prey) gets
/// `(uniform_pm1(key, 2b), uniform_pm1(key, 2b + 1))`, key = `env_key(seed, RESET, env, episode)`
/// (the step part of the counter is 0 at a reset).
#[inline]
pub(crate) fn reset_bodies(seed: u32, env: u32, episode: u32, out: &mut [[f32; 2]]) {
    let key = env_key(seed, stream::RESET, env, episode);
    for (b, o) in out.iter_mut().enumerate() {
        let c = 2 * b as u32;
        *o = [uniform_pm1(key, c), uniform_pm1(key, c + 1)];
    }
}

/// Landmark layout of a run: `m` points in [−1, 1)², pairwise at least `min_dist` apart, drawn by
/// rejection from `env_key(seed, LAYOUT, 0, 0)` (candidate c uses counters 2c, 2c + 1; a candidate
/// is kept iff its squared distance to every kept point is ≥ min_dist²). Returns [M, 2].
pub fn landmark_layout(seed: u32, m: usize, min_dist: f32) -> Result<Vec<f32>> {
    const MAX_DRAWS: u32 = 1_000_000;
    let key = env_key(seed, stream::LAYOUT, 0, 0);
    let md2 = min_dist * min_dist;
    let mut out: Vec<f32> = Vec::with_capacity(2 * m);
    let mut c = 0u32;
    while out.len() < 2 * m {
        ensure!(
            c < MAX_DRAWS,
            "env.landmark_min_dist = {min_dist}: no layout of {m} landmarks found in \
             {MAX_DRAWS} draws; lower landmark_min_dist or the number of landmarks"
        );
        let x = uniform_pm1(key, 2 * c);
        let y = uniform_pm1(key, 2 * c + 1);
        c += 1;
        let ok = out.chunks(2).all(|q| {
            let (dx, dy) = (x - q[0], y - q[1]);
            dx * dx + dy * dy >= md2
        });
        if ok {
            out.extend([x, y]);
        }
    }
    Ok(out)
}

// ------------------------------------------------------------------ physics

// Constants of `exp_nonpos` and `log1p_unit`, given by their bits so that Rust and WGSL use the
// same f32 values (env_mpe.wgsl repeats these bit patterns).
const LOG2E: f32 = f32::from_bits(0x3fb8_aa3b);
/// ln 2 split Cody–Waite style: LN2_HI has 15 significant bits, so n·LN2_HI is exact for |n| < 512.
const LN2_HI: f32 = f32::from_bits(0x3f31_7200);
const LN2_LO: f32 = f32::from_bits(0x35bf_be8e);
/// 1/k! for k = 3..=7 (1 and 1/2 are exact literals).
const EXP_C: [f32; 5] = [
    f32::from_bits(0x3e2a_aaab),
    f32::from_bits(0x3d2a_aaab),
    f32::from_bits(0x3c08_8889),
    f32::from_bits(0x3ab6_0b61),
    f32::from_bits(0x3950_0d01),
];
/// 1/k for k = 3, 5, ..., 17.
const LOG_C: [f32; 8] = [
    f32::from_bits(0x3eaa_aaab),
    f32::from_bits(0x3e4c_cccd),
    f32::from_bits(0x3e12_4925),
    f32::from_bits(0x3de3_8e39),
    f32::from_bits(0x3dba_2e8c),
    f32::from_bits(0x3d9d_89d9),
    f32::from_bits(0x3d88_8889),
    f32::from_bits(0x3d70_f0f1),
];

/// e^x for x ≤ 0 (x clamped to ≥ −80), from +, −, ·, floor and an exponent-bit scale only, so
/// that the CPU and WGSL give the same bits (library `exp`s differ in their last bits, and the
/// stiff contact force amplifies that over a trajectory). n = ⌊x·log2 e + ½⌋,
/// r = (x − n·LN2_HI) − n·LN2_LO ∈ [−0.35, 0.35], e^r by its degree-7 Taylor polynomial
/// (truncation < 1e-8 relative), times 2^n. Accurate to a few ulps.
#[inline]
pub fn exp_nonpos(x: f32) -> f32 {
    let x = x.max(-80.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let [c3, c4, c5, c6, c7] = EXP_C;
    let q = 1.0 + r * (1.0 + r * (0.5 + r * (c3 + r * (c4 + r * (c5 + r * (c6 + r * c7))))));
    q * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// ln(1 + t) for t ∈ [0, 1], as `exp_nonpos` from basic operations only:
/// s = t/(2 + t) ∈ [0, 1/3], ln(1 + t) = 2·atanh(s) = 2s·(1 + s²/3 + s⁴/5 + … + s¹⁶/17)
/// (truncation < 3e-10 relative). Accurate to a few ulps, also for tiny t.
#[inline]
pub fn log1p_unit(t: f32) -> f32 {
    let s = t / (2.0 + t);
    let w = s * s;
    let [l3, l5, l7, l9, l11, l13, l15, l17] = LOG_C;
    let q = 1.0
        + w * (l3 + w * (l5 + w * (l7 + w * (l9 + w * (l11 + w * (l13 + w * (l15 + w * l17)))))));
    (s + s) * q
}

/// softplus(z) = ln(1 + e^z) = max(z, 0) + ln(1 + e^−|z|) (stable for any z), from
/// [`exp_nonpos`] and [`log1p_unit`].
#[inline]
pub fn softplus(z: f32) -> f32 {
    z.max(0.0) + log1p_unit(exp_nonpos(-z.abs()))
}

/// Contact scale s of one pair (force on a is s·δ, δ = p_a − p_b), given d² and d_min.
#[inline]
pub(crate) fn contact_scale(c: &Consts, d2: f32, dmin: f32) -> f32 {
    let d = d2.sqrt();
    let z = (dmin - d) / c.margin;
    let pen = c.margin * softplus(z);
    c.contact_force * pen / d.max(1e-30)
}

/// One physics step of one env's `nb` bodies (module docs): `p`, `v` updated, `f` holds the
/// action forces on entry (contact forces are added to it), bodies `0..ncollide` collide.
#[inline]
pub(crate) fn physics_step(
    c: &Consts,
    p: &mut [[f32; 2]],
    v: &mut [[f32; 2]],
    f: &mut [[f32; 2]],
    size: &[f32],
    nb: usize,
    ncollide: usize,
) {
    for a in 0..ncollide {
        for b in a + 1..ncollide {
            let dx = p[a][0] - p[b][0];
            let dy = p[a][1] - p[b][1];
            let d2 = dx * dx + dy * dy;
            let dmin = size[a] + size[b];
            let cut = dmin + c.skip;
            if d2 < cut * cut {
                let s = contact_scale(c, d2, dmin);
                let (fx, fy) = (dx * s, dy * s);
                f[a][0] += fx;
                f[a][1] += fy;
                f[b][0] -= fx;
                f[b][1] -= fy;
            }
        }
    }
    for b in 0..nb {
        for x in 0..2 {
            v[b][x] = v[b][x] * c.keep + f[b][x] * c.force_scale;
            p[b][x] += v[b][x] * c.dt;
        }
    }
}

/// An agent action: clip to [−1, 1] and scale by accel.
#[inline]
pub(crate) fn action_force(a: f32, accel: f32) -> f32 {
    a.clamp(-1.0, 1.0) * accel
}

// ------------------------------------------------------------------ reward, nearest-k

/// Rewards of one env's N agents at positions `p [N]` with targets `t [M]` → `out [N]`.
#[inline]
pub(crate) fn rewards(c: &Consts, p: &[[f32; 2]], t: &[[f32; 2]], out: &mut [f32]) {
    let (n, m) = (c.n, c.m);
    let mut tmin = [FAR; MAX_M];
    let mut amin = [FAR; MAX_N];
    for a in 0..n {
        for l in 0..m {
            let dx = t[l][0] - p[a][0];
            let dy = t[l][1] - p[a][1];
            let d2 = dx * dx + dy * dy;
            tmin[l] = tmin[l].min(d2);
            amin[a] = amin[a].min(d2);
        }
    }
    let mut dsum = 0.0f32;
    for &d2 in &tmin[..m] {
        dsum += d2.sqrt();
    }
    let mut coll = [0u32; MAX_N];
    let mut near = [0u32; MAX_N];
    for a in 0..n {
        for b in a + 1..n {
            let dx = p[b][0] - p[a][0];
            let dy = p[b][1] - p[a][1];
            let d2 = dx * dx + dy * dy;
            let cl = (d2 < c.coll2) as u32;
            let nr = (d2 < c.near2) as u32;
            coll[a] += cl;
            coll[b] += cl;
            near[a] += nr;
            near[b] += nr;
        }
    }
    for a in 0..n {
        let det = if amin[a] < c.det1_2 {
            c.det1_bonus
        } else if amin[a] < c.det2_2 {
            c.det2_bonus
        } else {
            0.0
        };
        out[a] = c.dist_scale * (-dsum - coll[a] as f32) + det - c.near_penalty * near[a] as f32;
    }
}

/// Offer candidate (d2, j) to the sorted K nearest (bd, bi): the candidate bubbles down and
/// swaps into each slot it is strictly nearer than, so equal distances keep the earlier candidate
/// (candidates come in ascending index order). Branch-free (selects only); the WGSL insertion
/// `near_offer` yields the same K (both are the K smallest by (d2, index)).
#[inline(always)]
pub(crate) fn offer<const K: usize>(bd: &mut [f32; K], bi: &mut [u32; K], d2: f32, j: u32) {
    let (mut cd, mut cj) = (d2, j);
    for s in 0..K {
        let lt = cd < bd[s];
        let (od, oj) = (bd[s], bi[s]);
        bd[s] = if lt { cd } else { od };
        bi[s] = if lt { cj } else { oj };
        cd = if lt { od } else { cd };
        cj = if lt { oj } else { cj };
    }
}

/// out[2s..2s+2] = q_j − p for the K nearest candidates j of `cands` to `p` (skipping index
/// `skip`, e.g. the agent itself; pass usize::MAX for none), nearest first.
#[inline(always)]
fn nearest_rel_k<const K: usize>(p: [f32; 2], cands: &[[f32; 2]], skip: usize, out: &mut [f32]) {
    let mut bd = [FAR; K];
    let mut bi = [0u32; K];
    for (j, q) in cands.iter().enumerate() {
        if j == skip {
            continue;
        }
        let dx = q[0] - p[0];
        let dy = q[1] - p[1];
        offer(&mut bd, &mut bi, dx * dx + dy * dy, j as u32);
    }
    for (o, &j) in out.chunks_exact_mut(2).zip(&bi) {
        let q = cands[j as usize];
        o[0] = q[0] - p[0];
        o[1] = q[1] - p[1];
    }
}

/// [`nearest_rel_k`] for a runtime k ∈ 1..=MAX_OBS_K (monomorphised per k); out [2k]. The
/// one-agent-at-a-time reference of [`nearest_all`] (which the observations use).
#[inline]
pub fn nearest_rel(k: usize, p: [f32; 2], cands: &[[f32; 2]], skip: usize, out: &mut [f32]) {
    let out = &mut out[..2 * k];
    match k {
        1 => nearest_rel_k::<1>(p, cands, skip, out),
        2 => nearest_rel_k::<2>(p, cands, skip, out),
        3 => nearest_rel_k::<3>(p, cands, skip, out),
        4 => nearest_rel_k::<4>(p, cands, skip, out),
        5 => nearest_rel_k::<5>(p, cands, skip, out),
        6 => nearest_rel_k::<6>(p, cands, skip, out),
        7 => nearest_rel_k::<7>(p, cands, skip, out),
        _ => nearest_rel_k::<8>(p, cands, skip, out),
    }
}

/// Copy one env's `[N, 2]` slice into body array slots.
#[inline]
pub(crate) fn load(src: &[f32], dst: &mut [[f32; 2]]) {
    for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
        *d = [s[0], s[1]];
    }
}

/// Inverse of [`load`].
#[inline]
pub(crate) fn store(src: &[[f32; 2]], dst: &mut [f32]) {
    for (s, d) in src.iter().zip(dst.chunks_exact_mut(2)) {
        d[0] = s[0];
        d[1] = s[1];
    }
}

/// Nearest-k for every agent of an env at once, vectorised across the agents (16 or 32 lanes,
/// lanes past n ignored): for
/// agent i < n at (px[i], py[i]), `idx[s][i]` (s < k) = the k nearest candidates (cx, cy)[..m]
/// by `dx·dx + dy·dy`, nearest first, ties to the lower index; with `skip_self` candidate i is
/// not a candidate of agent i (its distance is +∞, which never beats the initial FAR, so k must
/// not exceed the number of other candidates — the configs ensure it). Same operations per
/// (agent, candidate) as [`nearest_rel`] (the reference), so the same result bit for bit.
/// Measured (2 shared cores, E = 4096): CN observe with it ~10% faster env-steps than with
/// [`nearest_rel`]; PP (two calls, k = 3) ~13% slower, so PP keeps [`nearest_rel`].
#[inline]
#[allow(clippy::too_many_arguments)]
pub fn nearest_all(
    k: usize,
    px: &[f32; MAX_N],
    py: &[f32; MAX_N],
    n: usize,
    cx: &[f32],
    cy: &[f32],
    skip_self: bool,
    idx: &mut [[u32; MAX_N]; MAX_OBS_K],
) {
    macro_rules! go {
        ($($k:literal)*) => {
            match (k, n <= 16) {
                $( ($k, true) => nearest_all_k::<$k, 16>(px, py, cx, cy, skip_self, idx), )*
                $( ($k, false) => nearest_all_k::<$k, 32>(px, py, cx, cy, skip_self, idx), )*
                _ => unreachable!("nearest_all: k = {k} not in 1..=8"),
            }
        };
    }
    go!(1 2 3 4 5 6 7 8)
}

#[inline(always)]
fn nearest_all_k<const K: usize, const L: usize>(
    px: &[f32; MAX_N],
    py: &[f32; MAX_N],
    cx: &[f32],
    cy: &[f32],
    skip_self: bool,
    idx: &mut [[u32; MAX_N]; MAX_OBS_K],
) {
    let mut bd = [[FAR; L]; K];
    let mut bi = [[0u32; L]; K];
    for (j, (&qx, &qy)) in cx.iter().zip(cy).enumerate() {
        let mut cd = [0.0f32; L];
        let mut cj = [j as u32; L];
        for i in 0..L {
            let dx = qx - px[i];
            let dy = qy - py[i];
            let d2 = dx * dx + dy * dy;
            cd[i] = if skip_self && i == j {
                f32::INFINITY
            } else {
                d2
            };
        }
        for s in 0..K {
            let (d, b) = (&mut bd[s], &mut bi[s]);
            for i in 0..L {
                let lt = cd[i] < d[i];
                let (od, oj) = (d[i], b[i]);
                d[i] = if lt { cd[i] } else { od };
                b[i] = if lt { cj[i] } else { oj };
                cd[i] = if lt { od } else { cd[i] };
                cj[i] = if lt { oj } else { cj[i] };
            }
        }
    }
    for s in 0..K {
        idx[s][..L].copy_from_slice(&bi[s]);
    }
}

/// Split `p [n]` into SoA lanes (px, py), zero past n.
#[inline(always)]
pub(crate) fn soa(p: &[[f32; 2]]) -> ([f32; MAX_N], [f32; MAX_N]) {
    let (mut x, mut y) = ([0.0f32; MAX_N], [0.0f32; MAX_N]);
    for (i, q) in p.iter().enumerate() {
        x[i] = q[0];
        y[i] = q[1];
    }
    (x, y)
}
