//! `ac2c-gpu render`: one episode of one env of a rollout file ([`crate::rollout`]) as an SVG: a
//! grid of frames, evenly spaced over the episode (first and last step included). Each frame
//! shows the step counter and the reward so far, and
//! - CN / PP: the agents (blue, numbered) with faint trails since the episode start, landmarks
//!   (grey) or prey (red), one-hop links (thin blue lines);
//! - TJ: the road grid (junction cells darker, entry cells marked), the cars (coloured by route,
//!   numbered by slot; cars sharing a cell are drawn side by side with a red ring = collision),
//!   one-hop links.
//!
//! Two-hop links that the controller opened (agent i with z = 1 to every member of N2(i)) are
//! drawn dashed orange when the file has a `z` tensor [T, E, N] (a trained policy records it;
//! the random and zero policies do not).

use std::fmt::Write;
use std::path::Path;

use anyhow::{ensure, Context, Result};

use crate::env::batch::EnvConfig;
use crate::env::traffic_junction::TjLayout;
use crate::rollout::RolloutFile;

/// What to draw.
#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// Which env of the file.
    pub env: usize,
    /// Which episode of that env (0 = the first one that starts in the file).
    pub episode: usize,
    /// Most frames in the grid.
    pub frames: usize,
    /// Frames per row.
    pub cols: usize,
    /// One animated frame instead of the grid: every step of the episode, shown in turn
    /// (SMIL, 4 steps per second, looping; browsers and GitHub play it).
    pub animate: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            env: 0,
            episode: 0,
            frames: 12,
            cols: 4,
            animate: false,
        }
    }
}

/// Frame side in pixels.
const S: f64 = 220.0;
const GAP: f64 = 12.0;
const HEAD: f64 = 44.0;
const FOOT: f64 = 30.0;

/// Per-env views of the rollout tensors.
struct Ep {
    e: usize,
    n: usize,
    k: usize,
    env: usize,
    pos: Vec<f32>,
    active: Vec<u32>,
    reward: Vec<f32>,
    n1_idx: Vec<u32>,
    n1_count: Vec<u32>,
    n2_idx: Vec<u32>,
    n2_count: Vec<u32>,
    z: Option<Vec<f32>>,
    /// TJ: route id of each row [T, E, N], recovered from obs[1] = route / (npath − 1).
    route: Vec<u32>,
}

impl Ep {
    fn row(&self, t: usize, i: usize) -> usize {
        (t * self.e + self.env) * self.n + i
    }
    fn p(&self, t: usize, i: usize) -> (f64, f64) {
        let r = self.row(t, i);
        (self.pos[2 * r] as f64, self.pos[2 * r + 1] as f64)
    }
    fn active(&self, t: usize, i: usize) -> bool {
        self.active[self.row(t, i)] != 0
    }
    fn n1(&self, t: usize, i: usize) -> &[u32] {
        let r = self.row(t, i);
        &self.n1_idx[r * self.k..r * self.k + self.n1_count[r] as usize]
    }
    fn n2(&self, t: usize, i: usize) -> &[u32] {
        let r = self.row(t, i);
        &self.n2_idx[r * self.k..r * self.k + self.n2_count[r] as usize]
    }
    fn opened(&self, t: usize, i: usize) -> bool {
        self.z.as_ref().is_some_and(|z| z[self.row(t, i)] > 0.5)
    }
    /// Σ reward over the agents and the steps t0..=t.
    fn reward_sum(&self, t0: usize, t: usize) -> f64 {
        (t0..=t)
            .map(|s| {
                (0..self.n)
                    .map(|i| self.reward[self.row(s, i)] as f64)
                    .sum::<f64>()
            })
            .sum()
    }
}

/// Render `input` to an SVG string.
pub fn render_file(input: &Path, opts: &RenderOptions) -> Result<String> {
    ensure!(
        opts.frames >= 1,
        "--frames {}: give at least 1 frame for the grid (default 12)",
        opts.frames
    );
    ensure!(
        opts.cols >= 1,
        "--cols {}: give at least 1 frame per row (default 4)",
        opts.cols
    );
    let f = RolloutFile::open(input)?;
    let cfg = f.config().with_context(|| {
        format!(
            "{}: not a rollout file; render draws a file written by `ac2c-gpu rollout --out \
             F.safetensors`",
            input.display()
        )
    })?;
    let (shape, pos) = f.f32("pos")?;
    ensure!(shape.len() == 4, "pos must be [T, E, N, 2], got {shape:?}");
    let (t, e, n) = (shape[0], shape[1], shape[2]);
    ensure!(
        opts.env < e,
        "--env {} but the file has {e} envs (0..{})",
        opts.env,
        e - 1
    );
    let (ks, n1_idx) = f.u32("n1_idx")?;
    let ep = Ep {
        e,
        n,
        k: ks[3],
        env: opts.env,
        pos,
        active: f.u32("active")?.1,
        reward: f.f32("reward")?.1,
        n1_idx,
        n1_count: f.u32("n1_count")?.1,
        n2_idx: f.u32("n2_idx")?.1,
        n2_count: f.u32("n2_count")?.1,
        z: if f.has("z") {
            Some(f.f32("z")?.1)
        } else {
            None
        },
        route: Vec::new(),
    };
    let mut ep = ep;
    if let EnvConfig::TrafficJunction(c) = &cfg {
        let npath = TjLayout::new(c.kind, c.dim).npath();
        let (os, obs) = f.f32("obs")?;
        let o = os[3];
        ep.route = obs
            .chunks_exact(o)
            .map(|r| (r[1] * (npath - 1) as f32).round() as u32)
            .collect();
    }
    let step = f.u32("step")?.1;
    let done = f.u32("done")?.1;

    // The episode: the opts.episode-th run from a step-0 row to a done row (or the file's end).
    let starts: Vec<usize> = (0..t).filter(|&s| step[s * e + opts.env] == 0).collect();
    ensure!(
        opts.episode < starts.len().max(1),
        "--episode {}: env {} has {} episode starts in the file",
        opts.episode,
        opts.env,
        starts.len()
    );
    let t0 = starts.get(opts.episode).copied().unwrap_or(0);
    let t1 = (t0..t)
        .find(|&s| done[s * e + opts.env] == 1)
        .unwrap_or(t - 1);
    let len = t1 - t0 + 1;
    let nf = if opts.animate {
        len
    } else {
        opts.frames.min(len)
    };
    let frames: Vec<usize> = (0..nf)
        .map(|i| {
            if nf == 1 {
                t0
            } else {
                t0 + (i * (len - 1) + (nf - 1) / 2) / (nf - 1)
            }
        })
        .collect();

    let (cols, rows) = if opts.animate {
        (1, 1)
    } else {
        let cols = opts.cols.min(nf);
        (cols, nf.div_ceil(cols))
    };
    // The animation shows its one frame at twice the size.
    let zoom = if opts.animate { 2.0 } else { 1.0 };
    let w = GAP + cols as f64 * (zoom * S + GAP);
    let w = if opts.animate { w.max(620.0) } else { w };
    let h = HEAD + rows as f64 * (zoom * (S + 16.0) + GAP) + FOOT;
    let mut svg = String::new();
    let _ = write!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif">"#
    );
    let _ = write!(
        svg,
        r##"<rect width="100%" height="100%" fill="#ffffff"/>"##
    );
    let policy = f.metadata().get("policy").cloned().unwrap_or_default();
    let _ = write!(
        svg,
        r##"<text x="{GAP}" y="20" font-size="15" font-weight="bold">{} — env {}, steps {}–{} of the episode ({} policy)</text>"##,
        cfg.kind(),
        opts.env,
        step[t0 * e + opts.env],
        step[t1 * e + opts.env],
        policy
    );
    let _ = write!(
        svg,
        r##"<text x="{GAP}" y="36" font-size="11" fill="#555">one-hop links within L = {}: blue lines{}</text>"##,
        cfg.spec().comm_range,
        if ep.z.is_some() {
            "; opened two-hop links (z = 1): dashed orange"
        } else {
            " (no z in the file: two-hop openings not drawn)"
        }
    );
    let tj = match &cfg {
        EnvConfig::TrafficJunction(c) => Some(TjLayout::new(c.kind, c.dim)),
        _ => None,
    };
    let targets = match &cfg {
        EnvConfig::CoopNav(_) => Targets::Fixed(f.f32("landmarks")?.1),
        EnvConfig::PredatorPrey(_) => {
            let (s, v) = f.f32("prey")?;
            Targets::PerStep(s[2], v)
        }
        EnvConfig::TrafficJunction(_) => Targets::None,
    };
    let view = match &tj {
        Some(l) => View::grid(l.dim),
        None => View::world(&ep, &targets, t0, t1),
    };
    for (fi, &ft) in frames.iter().enumerate() {
        let slot = if opts.animate { 0 } else { fi };
        let (cx, cy) = (
            GAP + (slot % cols) as f64 * (S + GAP),
            HEAD + (slot / cols) as f64 * (S + GAP + 16.0),
        );
        if opts.animate {
            // Shown only during its own quarter second of the loop.
            let values: Vec<&str> = (0..nf).map(|k| if k == fi { "1" } else { "0" }).collect();
            let _ = write!(
                svg,
                r#"<g transform="translate({cx:.1},{cy:.1}) scale(2)" opacity="{}"><animate attributeName="opacity" values="{}" dur="{:.2}s" calcMode="discrete" repeatCount="indefinite"/>"#,
                if fi == nf - 1 { 1 } else { 0 },
                values.join(";"),
                0.25 * nf as f64
            );
        } else {
            let _ = write!(svg, r#"<g transform="translate({cx:.1},{cy:.1})">"#);
        }
        match &tj {
            Some(l) => draw_tj(&mut svg, &ep, l, &view, ft),
            None => draw_mpe(&mut svg, &ep, &cfg, &targets, &view, t0, ft),
        }
        let _ = write!(
            svg,
            r##"<rect width="{S}" height="{S}" fill="none" stroke="#999"/><text x="4" y="{:.0}" font-size="11">step {}   reward so far {:.2}</text></g>"##,
            S + 13.0,
            step[ft * e + opts.env],
            ep.reward_sum(t0, ft)
        );
    }
    let _ = write!(
        svg,
        r##"<text x="{GAP}" y="{:.0}" font-size="10" fill="#777">ac2c-gpu render {}</text></svg>"##,
        h - 10.0,
        input.file_name().and_then(|s| s.to_str()).unwrap_or("")
    );
    Ok(svg)
}

/// Render `input` and write the SVG to `out`.
pub fn render(input: &Path, out: &Path, opts: &RenderOptions) -> Result<()> {
    let svg = render_file(input, opts)?;
    std::fs::write(out, svg).map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))
}

enum Targets {
    None,
    /// CN landmarks [M, 2].
    Fixed(Vec<f32>),
    /// PP prey [T, E, M, 2] with M.
    PerStep(usize, Vec<f32>),
}

impl Targets {
    fn at(&self, ep: &Ep, t: usize) -> Vec<(f64, f64)> {
        let pairs = |s: &[f32]| -> Vec<(f64, f64)> {
            s.chunks_exact(2)
                .map(|c| (c[0] as f64, c[1] as f64))
                .collect()
        };
        match self {
            Targets::None => Vec::new(),
            Targets::Fixed(v) => pairs(v),
            Targets::PerStep(m, v) => {
                let o = (t * ep.e + ep.env) * m * 2;
                pairs(&v[o..o + 2 * m])
            }
        }
    }
}

/// World → frame pixels.
struct View {
    x0: f64,
    y0: f64,
    scale: f64,
    /// TJ: (row, col) → (x = col, y = row), no flip; MPE: y up.
    grid: bool,
}

impl View {
    fn grid(dim: u32) -> View {
        View {
            x0: -0.5,
            y0: -0.5,
            scale: S / dim as f64,
            grid: true,
        }
    }

    fn world(ep: &Ep, targets: &Targets, t0: usize, t1: usize) -> View {
        let (mut lo, mut hi) = (-1.0f64, 1.0f64);
        for t in t0..=t1 {
            for i in 0..ep.n {
                let (x, y) = ep.p(t, i);
                lo = lo.min(x).min(y);
                hi = hi.max(x).max(y);
            }
            for (x, y) in targets.at(ep, t) {
                lo = lo.min(x).min(y);
                hi = hi.max(x).max(y);
            }
        }
        let pad = 0.08 * (hi - lo);
        let (lo, hi) = (lo - pad, hi + pad);
        View {
            x0: lo,
            y0: lo,
            scale: S / (hi - lo),
            grid: false,
        }
    }

    /// MPE (x, y) or TJ (row, col) → pixels.
    fn px(&self, p: (f64, f64)) -> (f64, f64) {
        if self.grid {
            ((p.1 - self.x0) * self.scale, (p.0 - self.y0) * self.scale)
        } else {
            (
                (p.0 - self.x0) * self.scale,
                S - (p.1 - self.y0) * self.scale,
            )
        }
    }
}

fn links(svg: &mut String, ep: &Ep, view: &View, t: usize, at: &dyn Fn(usize) -> (f64, f64)) {
    for i in 0..ep.n {
        if !ep.active(t, i) {
            continue;
        }
        let a = view.px(at(i));
        for &j in ep.n1(t, i) {
            if (j as usize) > i {
                let b = view.px(at(j as usize));
                let _ = write!(
                    svg,
                    r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#4a7bd0" stroke-opacity="0.35" stroke-width="1"/>"##,
                    a.0, a.1, b.0, b.1
                );
            }
        }
        if ep.opened(t, i) {
            for &j in ep.n2(t, i) {
                let b = view.px(at(j as usize));
                let _ = write!(
                    svg,
                    r##"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#e8891c" stroke-opacity="0.7" stroke-width="1.2" stroke-dasharray="4 3"/>"##,
                    a.0, a.1, b.0, b.1
                );
            }
        }
    }
}

fn draw_mpe(
    svg: &mut String,
    ep: &Ep,
    cfg: &EnvConfig,
    targets: &Targets,
    view: &View,
    t0: usize,
    t: usize,
) {
    let (agent_r, target_r, target_fill) = match cfg {
        EnvConfig::CoopNav(c) => (c.agent_size, c.landmark_size, "#9a9a9a"),
        EnvConfig::PredatorPrey(c) => (c.predator_size, c.prey_size, "#d9433a"),
        EnvConfig::TrafficJunction(_) => (0.05, 0.05, "#999"),
    };
    let px_r = |r: f32| (r as f64 * view.scale).max(5.0);
    // The spawn square [−1, 1]².
    let (a, b) = (view.px((-1.0, 1.0)), view.px((1.0, -1.0)));
    let _ = write!(
        svg,
        r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#ccc" stroke-dasharray="2 3"/>"##,
        a.0,
        a.1,
        b.0 - a.0,
        b.1 - a.1
    );
    for (x, y) in targets.at(ep, t) {
        let p = view.px((x, y));
        let _ = write!(
            svg,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="{target_fill}" fill-opacity="0.8"/>"##,
            p.0,
            p.1,
            px_r(target_r)
        );
    }
    // Trails since the episode start.
    for i in 0..ep.n {
        if t > t0 {
            let pts: Vec<String> = (t0..=t)
                .map(|s| {
                    let p = view.px(ep.p(s, i));
                    format!("{:.1},{:.1}", p.0, p.1)
                })
                .collect();
            let _ = write!(
                svg,
                r##"<polyline points="{}" fill="none" stroke="#2456a6" stroke-opacity="0.25" stroke-width="1"/>"##,
                pts.join(" ")
            );
        }
    }
    links(svg, ep, view, t, &|i| ep.p(t, i));
    for i in 0..ep.n {
        let p = view.px(ep.p(t, i));
        let _ = write!(
            svg,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="#2456a6"/><text x="{:.1}" y="{:.1}" font-size="7" fill="#fff" text-anchor="middle">{i}</text>"##,
            p.0,
            p.1,
            px_r(agent_r),
            p.0,
            p.1 + 2.4
        );
    }
}

/// Colour of TJ route r (by entry point).
fn route_colour(l: &TjLayout, route: u32) -> String {
    let entry = route / l.routes_per_entry.max(1);
    let hue = (entry as f64 * 360.0 / l.n_entries.max(1) as f64) as u32;
    format!("hsl({hue},70%,45%)")
}

fn draw_tj(svg: &mut String, ep: &Ep, l: &TjLayout, view: &View, t: usize) {
    let c = view.scale;
    for cell in 0..l.dim * l.dim {
        let (r, col) = l.row_col(cell);
        let fill = if l.junction[cell as usize] {
            "#8c8c8c"
        } else if l.is_road(cell) {
            "#c4c4c4"
        } else {
            "#e9f1e4"
        };
        let _ = write!(
            svg,
            r##"<rect x="{:.1}" y="{:.1}" width="{c:.1}" height="{c:.1}" fill="{fill}" stroke="#ffffff" stroke-width="0.5"/>"##,
            col as f64 * c,
            r as f64 * c
        );
    }
    for &cell in &l.entry_cells {
        let (r, col) = l.row_col(cell);
        let _ = write!(
            svg,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#3b8d3b" stroke-width="1.5"/>"##,
            col as f64 * c + 1.0,
            r as f64 * c + 1.0,
            c - 2.0,
            c - 2.0
        );
    }
    // Cars sharing a cell are spread side by side.
    let mut at = vec![(0.0, 0.0); ep.n];
    let mut crowd = vec![1usize; ep.n];
    for i in 0..ep.n {
        if !ep.active(t, i) {
            continue;
        }
        let p = ep.p(t, i);
        let same: Vec<usize> = (0..ep.n)
            .filter(|&j| ep.active(t, j) && ep.p(t, j) == p)
            .collect();
        let rank = same.iter().position(|&j| j == i).unwrap_or(0);
        let m = same.len();
        crowd[i] = m;
        let off = if m > 1 {
            (rank as f64 - (m - 1) as f64 / 2.0) * 0.6 / m as f64
        } else {
            0.0
        };
        at[i] = (p.0, p.1 + off);
    }
    links(svg, ep, view, t, &|i| at[i]);
    for i in 0..ep.n {
        if !ep.active(t, i) {
            continue;
        }
        let p = view.px(at[i]);
        let rad = c * if crowd[i] > 1 { 0.22 } else { 0.3 };
        let colour = route_colour(l, ep.route[ep.row(t, i)]);
        let ring = if crowd[i] > 1 {
            r##" stroke="#e01010" stroke-width="2""##
        } else {
            ""
        };
        let _ = write!(
            svg,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{rad:.1}" fill="{colour}"{ring}/><text x="{:.1}" y="{:.1}" font-size="{:.0}" fill="#fff" text-anchor="middle">{i}</text>"##,
            p.0,
            p.1,
            p.0,
            p.1 + rad * 0.4,
            (rad * 1.1).max(6.0)
        );
    }
}
