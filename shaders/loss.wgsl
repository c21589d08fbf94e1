// Per-row losses and their gradients. B rows (B = E·N agent rows, or any batch of rows), U actions.
// Every loss is l_b = scale · mask_b · (row term); the caller picks `scale` (1/count for a mean)
// and reduces l [B] to a scalar with the `reduce` family. mask [B] is 0/1 (optional, `has_mask`):
// a row whose mask is 0 gets l_b = 0 and a zero gradient whatever its inputs hold (NaN padding
// included); any other mask value multiplies the row. Losses are terminal, so their gradients are
// activation gradients and are written (`=`), never accumulated.
//
// Bindings (shared by all entry points; a launcher passes bindings 1..=the highest its entry uses,
// unused inputs aliased to any buffer):
//   1 a      f32 [B] or [B, U]  pred (mse) | logit (bce) | logp (pg)
//   2 b      f32 [B]            target (mse) | label y (bce) | return G (pg)
//   3 c      f32 [B]            weight (bce, when has_weight) | value baseline (pg)
//   4 mask   f32 [B]            when has_mask
//   5 act    u32 [B]            taken action (pg)
//   6 out    f32 [B] or [B, U]  loss l | dpred | dlogit | dlogp
//   7 out2   f32 [B]            dvalue (pg_backward, pg_clip_backward) | clipped (pg_clip_forward)
//   8 old    f32 [B, U]         log-probs of the policy that sampled the actions (pg_clip)

struct Params {
    rows: u32,        // B
    cols: u32,        // U (pg); 1 otherwise
    has_mask: u32,
    has_weight: u32,
    scale: f32,
    c_v: f32,         // value-loss coefficient (pg)
    clip: f32,        // ratio clip ε (pg_clip)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> c: array<f32>;
@group(0) @binding(4) var<storage, read> mask: array<f32>;
@group(0) @binding(5) var<storage, read> act: array<u32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;
@group(0) @binding(7) var<storage, read_write> out2: array<f32>;
@group(0) @binding(8) var<storage, read> old: array<f32>;

const WG: u32 = 64u;

fn row_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// scale · mask_r, or 0 for a masked-out row (callers then write 0 without touching the inputs).
fn row_scale(r: u32) -> f32 {
    if (p.has_mask != 0u) { return p.scale * mask[r]; }
    return p.scale;
}
fn row_live(r: u32) -> bool {
    return p.has_mask == 0u || mask[r] != 0.0;
}

// ---------------------------------------------------------------- MSE (TD loss)

// l [B] = scale·mask·(pred − target)²            a = pred [B], b = target [B], out = l [B]
@compute @workgroup_size(64)
fn mse_forward(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; return; }
    let d = a[r] - b[r];
    out[r] = row_scale(r) * d * d;
}

// Inverts  l = scale·mask·(pred − target)²:
// dpred [B] = 2·scale·mask·(pred − target)  (written)          a = pred, b = target, out = dpred
@compute @workgroup_size(64)
fn mse_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; return; }
    out[r] = 2.0 * row_scale(r) * (a[r] - b[r]);
}

// ---------------------------------------------------------------- BCE with logits

fn sigmoid(x: f32) -> f32 {
    if (x >= 0.0) { return 1.0 / (1.0 + exp(-x)); }
    let e = exp(x);
    return e / (1.0 + e);
}

fn bce_scale(r: u32) -> f32 {
    var s = row_scale(r);
    if (p.has_weight != 0u) { s *= c[r]; }
    return s;
}

// l [B] = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|)))   (stable for any x)
//   a = logit x [B], b = label y [B], c = weight w [B] (has_weight), out = l [B]
@compute @workgroup_size(64)
fn bce_forward(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; return; }
    let x = a[r];
    let y = b[r];
    out[r] = bce_scale(r) * (max(x, 0.0) - x * y + log(1.0 + exp(-abs(x))));
}

// Inverts  l = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|))):
// dlogit [B] = scale·mask·w·(σ(x) − y)  (written)          a = x, b = y, c = w, out = dlogit
@compute @workgroup_size(64)
fn bce_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; return; }
    out[r] = bce_scale(r) * (sigmoid(a[r]) - b[r]);
}

// ---------------------------------------------------------------- REINFORCE with baseline

// l [B] = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²), the advantage G − b detached in the
// policy term.   a = logp [B, U], b = G [B], c = value b [B], act = a [B], out = l [B]
@compute @workgroup_size(64)
fn pg_forward(@builtin(global_invocation_id) gid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; return; }
    let adv = b[r] - c[r];
    let lp = a[r * p.cols + min(act[r], p.cols - 1u)];
    out[r] = row_scale(r) * (-adv * lp + p.c_v * adv * adv);
}

// Inverts  l = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²)  (advantage detached in the first term):
//   dlogp [B, U] = −scale·mask·(G − b) in column a, 0 elsewhere  (written, every column)
//   dvalue [B]   = −2·scale·mask·c_v·(G − b)                     (written)
//   b = G, c = value, act = a, out = dlogp [B, U], out2 = dvalue [B]
@compute @workgroup_size(64)
fn pg_backward(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    let live = row_live(r);
    var s = 0.0;
    var adv = 0.0;
    if (live) {
        s = row_scale(r);
        adv = b[r] - c[r];
    }
    let at = min(act[r], p.cols - 1u);
    for (var u = 0u; u < p.cols; u += 1u) {
        var d = 0.0;
        if (live && u == at) { d = -s * adv; }
        out[r * p.cols + u] = d;
    }
    if (live) {
        out2[r] = -2.0 * s * p.c_v * adv;
    } else {
        out2[r] = 0.0;
    }
}

// ---------------------------------------------------------------- clipped surrogate (PPO)

// ρ = exp(logp[a] − old[a]) of live row r (its action column clamped as in pg).
fn clip_rho(r: u32) -> f32 {
    let i = r * p.cols + min(act[r], p.cols - 1u);
    return exp(a[i] - old[i]);
}
// The clip binds (no policy gradient): A > 0 and ρ > 1 + ε, or A < 0 and ρ < 1 − ε.
fn clip_binds(rho: f32, adv: f32) -> bool {
    return (adv > 0.0 && rho > 1.0 + p.clip) || (adv < 0.0 && rho < 1.0 - p.clip);
}

// l [B] = scale·mask·(−min(ρ·A, clamp(ρ, 1 − ε, 1 + ε)·A) + c_v·A²), A = G − b detached,
// ρ = exp(logp[a] − old[a]); out2 = clipped [B]: 1 on a live row where the clip binds, else 0.
//   a = logp [B, U], b = G, c = value, act = a, old = old logp [B, U], out = l, out2 = clipped
@compute @workgroup_size(64)
fn pg_clip_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    if (!row_live(r)) { out[r] = 0.0; out2[r] = 0.0; return; }
    let adv = b[r] - c[r];
    let rho = clip_rho(r);
    let bound = min(max(rho, 1.0 - p.clip), 1.0 + p.clip);
    let surrogate = min(rho * adv, bound * adv);
    out[r] = row_scale(r) * (-surrogate + p.c_v * adv * adv);
    out2[r] = select(0.0, 1.0, clip_binds(rho, adv));
}

// Inverts pg_clip_forward (advantage detached in the surrogate):
//   dlogp [B, U] = −scale·mask·ρ·A in column a where the clip does not bind, 0 elsewhere
//   dvalue [B]   = −2·scale·mask·c_v·A
//   a = logp, b = G, c = value, act = a, old = old logp, out = dlogp [B, U], out2 = dvalue [B]
@compute @workgroup_size(64)
fn pg_clip_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = row_id(gid, nwg);
    if (r >= p.rows) { return; }
    let live = row_live(r);
    var d_a = 0.0;
    var dv = 0.0;
    if (live) {
        let s = row_scale(r);
        let adv = b[r] - c[r];
        let rho = clip_rho(r);
        if (!clip_binds(rho, adv)) { d_a = -s * rho * adv; }
        dv = -2.0 * s * p.c_v * adv;
    }
    let at = min(act[r], p.cols - 1u);
    for (var u = 0u; u < p.cols; u += 1u) {
        out[r * p.cols + u] = select(0.0, d_a, u == at);
    }
    out2[r] = dv;
}
