//! `ac2c-gpu plot`: training curves from run folders' `metrics.jsonl` as one SVG line chart
//! (x: env-steps, y: any metric, one line per run, legend by run name). No plotting stack needed.
//! [`svg_banded`] draws the across-seed variant `reproduce` writes: per method a mean line and a
//! ±std band, from the seeds' curves put on one x grid by [`band`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::train::metrics::{read_jsonl_but_a_cut_last_line, JsonRow};

/// What a chart of training curves shows beyond the curves themselves (`plot`, and the curves
/// `reproduce` writes): the part of training shown, a fixed y range and a smoothing window. The
/// default shows every raw point on a y axis that covers them.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    /// Drop points logged before this many env-steps (hides early exploration).
    pub from: Option<f64>,
    /// A fixed y axis `(lo, hi)`; lines outside it are clipped at the plot's edge.
    pub y_range: Option<(f64, f64)>,
    /// Draw the mean of the last `smooth` logged values at each point (1: the raw curve).
    pub smooth: usize,
    /// A log10 y axis (gradient norms, losses over decades): values ≤ 0 are dropped after the
    /// smoothing (`plot` only: `reproduce` refuses it, its CN and PP curves being negative).
    pub log_y: bool,
}

/// The y axis of a chart: its fixed range (`None`: one covering the points) and its scale. An
/// `Option<(lo, hi)>` converts to a linear axis.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct YAxis {
    /// In plotted units: log10 of the values on a log axis.
    pub range: Option<(f64, f64)>,
    pub log: bool,
}

impl From<Option<(f64, f64)>> for YAxis {
    fn from(range: Option<(f64, f64)>) -> Self {
        YAxis { range, log: false }
    }
}

impl Default for View {
    fn default() -> Self {
        View {
            from: None,
            y_range: None,
            smooth: 1,
            log_y: false,
        }
    }
}

impl View {
    /// The y axis label of metric `y`, naming the smoothing where there is one.
    pub fn y_label(&self, y: &str) -> String {
        if self.smooth > 1 {
            format!("{y} (mean of the last {} logged)", self.smooth)
        } else {
            y.to_string()
        }
    }

    /// Checks that the options make sense, naming the flag to fix.
    pub fn check(&self) -> Result<()> {
        if let Some(f) = self.from {
            if !f.is_finite() || f < 0.0 {
                bail!("--from {f}: give a number of env-steps ≥ 0");
            }
        }
        if let Some((lo, hi)) = self.y_range {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                bail!("--y-range {lo},{hi}: give LO,HI with LO < HI (e.g. --y-range -0.2,0.1)");
            }
        }
        if self.smooth == 0 {
            bail!("--smooth 0: give a window of at least 1 logged value (1 draws the raw curve)");
        }
        if let (true, Some((lo, hi))) = (self.log_y, self.y_range) {
            if lo <= 0.0 {
                bail!("--y-range {lo},{hi} with --log-y: a log axis needs LO > 0 (e.g. 1e-3,{hi})");
            }
        }
        Ok(())
    }

    /// The y axis the curves of [`View::apply`] are drawn on.
    pub fn y_axis(&self) -> YAxis {
        let range = match (self.log_y, self.y_range) {
            (true, Some((lo, hi))) => Some((lo.log10(), hi.log10())),
            (_, r) => r,
        };
        YAxis {
            range,
            log: self.log_y,
        }
    }

    /// `series` with the points before `from` dropped and each curve smoothed (and on a log axis,
    /// its values above 0 put as log10); an error names a run left with no points.
    pub fn apply(&self, series: Vec<Series>) -> Result<Vec<Series>> {
        self.check()?;
        series
            .into_iter()
            .map(|mut s| {
                if let Some(f) = self.from {
                    s.points.retain(|p| p.0 >= f);
                    if s.points.is_empty() {
                        bail!(
                            "{}: no points at or after --from {f} env-steps (lower --from)",
                            s.label
                        );
                    }
                }
                s.points = smooth(&s.points, self.smooth);
                if self.log_y {
                    s.points.retain(|p| p.1 > 0.0);
                    if s.points.is_empty() {
                        bail!("{}: no values above 0 to draw on --log-y", s.label);
                    }
                    for p in &mut s.points {
                        p.1 = p.1.log10();
                    }
                }
                Ok(s)
            })
            .collect()
    }
}

/// Trailing mean over the last `w` points (fewer at the start), x unchanged.
pub fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = w.max(1);
    let mut sum = 0.0;
    points
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| {
            sum += y;
            if i >= w {
                sum -= points[i - w].1;
            }
            (x, sum / (i + 1).min(w) as f64)
        })
        .collect()
}

/// One curve: a label and its (x, y) points.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// One run's `metrics.jsonl` rows, read once for all the names drawn from it.
struct RunMetrics {
    file: PathBuf,
    label: String,
    rows: Vec<JsonRow>,
}

impl RunMetrics {
    /// The rows of run folder (or metrics file) `r`; a last line cut short (a run killed
    /// mid-write) is left out with a warning.
    fn read(r: &Path) -> Result<Self> {
        let file = if r.is_dir() {
            r.join("metrics.jsonl")
        } else {
            r.to_path_buf()
        };
        let (rows, cut) = read_jsonl_but_a_cut_last_line(&file)?;
        if let Some(line) = cut {
            eprintln!(
                "warning: {}: line {line} is cut short (the run was stopped mid-write?); \
                 plotting the {} rows before it",
                file.display(),
                rows.len()
            );
        }
        let label = if r.is_dir() {
            r
        } else {
            r.parent().unwrap_or(Path::new("run"))
        }
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
        Ok(RunMetrics { file, label, rows })
    }

    /// `y` against `global_step`; an error says why there is nothing to draw.
    fn series(&self, y: &str) -> Result<Series> {
        let points: Vec<(f64, f64)> = self
            .rows
            .iter()
            .filter_map(|m| Some((m.get("global_step")?.as_f64()?, m.get(y)?.as_f64()?)))
            .filter(|(_, v)| v.is_finite())
            .collect();
        if !points.is_empty() {
            return Ok(Series {
                label: self.label.clone(),
                points,
            });
        }
        let file = self.file.display();
        if self.rows.is_empty() {
            bail!("{file}: no rows yet (the run has not logged its first metrics row); plot it once it has");
        }
        // The names with a finite number in some row, the ones that can be drawn.
        let names: std::collections::BTreeSet<&str> = self
            .rows
            .iter()
            .flat_map(|m| m.iter())
            .filter(|(_, v)| v.as_f64().is_some_and(f64::is_finite))
            .map(|(k, _)| k.as_str())
            .collect();
        let names = names.into_iter().collect::<Vec<_>>().join(", ");
        let values: Vec<&serde_json::Value> = self.rows.iter().filter_map(|m| m.get(y)).collect();
        if values.is_empty() {
            bail!("{file}: no `{y}` values; give --y one of the names it holds: {names}");
        }
        if let Some(v) = values.iter().find(|v| !v.is_number() && !v.is_null()) {
            bail!("{file}: `{y}` is not a number (it holds {v}); give --y one of the numeric names: {names}");
        }
        if values
            .iter()
            .any(|v| v.as_f64().is_some_and(f64::is_finite))
        {
            bail!("{file}: no row with both a numeric `global_step` and `{y}`");
        }
        bail!("{file}: `{y}` is never finite (null: NaN or Inf was logged); nothing to draw")
    }
}

/// "Nice" tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64, n: usize) -> (Vec<f64>, f64) {
    assert!(
        lo.is_finite() && hi.is_finite(),
        "ticks of a non-finite axis {lo}..{hi}"
    );
    let span = (hi - lo).max(1e-12);
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    // Multiples of the step, each computed afresh: a running sum drifts (0 came out as -1e-17,
    // drawn "-0.000"), while k = 0 gives exactly 0.
    let first = (lo / step - 1e-9).ceil() as i64;
    let v = (first..)
        .map(|k| k as f64 * step)
        .take_while(|t| *t <= hi + 1e-9 * span)
        .collect();
    (v, step)
}

/// Ticks of a log10 axis over [lo, hi] (log10 units) as (position, label of the value): every
/// k-th power of ten, k chosen for at most 7; where fewer than three powers fall inside (a
/// range under about three decades), also 2× and 5× of them; where even those give fewer than
/// two, the linear axis's ticks of the values (a range under half a decade).
fn log_ticks(lo: f64, hi: f64) -> Vec<(f64, String)> {
    assert!(
        lo.is_finite() && hi.is_finite(),
        "ticks of a non-finite axis {lo}..{hi}"
    );
    let eps = 1e-9 * (hi - lo).abs().max(1e-12);
    let (first, last) = ((lo - eps).ceil() as i64, (hi + eps).floor() as i64);
    // Below 0.001 and from 10⁹ on, 1e-5 and 2e9: decimals or M would run together there.
    let label = |v: f64| {
        if !(1e-3..1e9).contains(&v) {
            format!("{v:e}")
        } else {
            fmt_tick(v, v)
        }
    };
    let decades = (last - first + 1).max(0);
    if decades >= 3 {
        let k = (decades as f64 / 7.0).ceil() as i64;
        return (first..=last)
            .filter(|e| e.rem_euclid(k) == 0)
            .map(|e| (e as f64, label(10f64.powi(e as i32))))
            .collect();
    }
    let mut t = Vec::new();
    for e in (lo.floor() as i64)..=(hi.ceil() as i64) {
        for m in [1.0, 2.0, 5.0] {
            let v = m * 10f64.powi(e as i32);
            let p = v.log10();
            if p >= lo - eps && p <= hi + eps {
                t.push((p, label(v)));
            }
        }
    }
    if t.len() < 2 {
        let (vals, step) = ticks(10f64.powf(lo), 10f64.powf(hi), 6);
        t = vals
            .into_iter()
            .filter(|v| *v > 0.0)
            .map(|v| (v.log10(), fmt_tick(v, step)))
            .collect();
    }
    t
}

/// Decimals that tell ticks `step` apart (0.05 → 2, 0.1 → 1, 2 → 0).
fn tick_decimals(step: f64) -> usize {
    (-step.log10() - 1e-9).ceil().clamp(0.0, 9.0) as usize
}

/// A tick label with the decimals its tick step `step` needs, so every label of an axis tells
/// its ticks apart; from 1 000 on in k or M, whole ones without decimals (1k, 1.2k, 1.31M).
fn fmt_tick(v: f64, step: f64) -> String {
    for (unit, suffix) in [(1e6, "M"), (1e3, "k")] {
        if v.abs() >= unit {
            let u = v / unit;
            if (u - u.round()).abs() < 1e-9 {
                return format!("{u:.0}{suffix}");
            }
            return format!("{u:.*}{suffix}", tick_decimals(step / unit).max(1));
        }
    }
    format!("{v:.*}", tick_decimals(step))
}

const COLORS: [&str; 8] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
];

/// Dash patterns for series beyond the first [`COLORS`].len() (the colours repeat).
const DASHES: [&str; 4] = ["", "6 3", "2 2", "8 3 2 3"];

/// Plot area and the data → pixel map of one chart.
struct Frame {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    w: f64,
    h: f64,
    ml: f64,
    mr: f64,
    mt: f64,
    mb: f64,
    /// The y label, on one line or, where it is longer than the axis, two ([`y_label_lines`]).
    y_lines: Vec<String>,
    /// y is log10 of the values ([`log_ticks`] label the axis).
    log_y: bool,
}

/// Left margin of the plot with a one-line y label.
const MARGIN_LEFT: f64 = 70.0;
/// x of the y label's first line (rotated text: its baseline), and the step to each next line,
/// which the left margin grows by.
const Y_LABEL_X: f64 = 16.0;
const Y_LINE_STEP: f64 = 14.0;
/// Estimated width of one character of the 12 px sans-serif labels (0.55 em, a little above the
/// average of lowercase text, so an estimate that fits does fit).
const CHAR_PX: f64 = 6.6;

/// `label` as the lines of a y axis `room` pixels long: one line where it fits, else two, split
/// before a parenthesis where both halves then fit (the metric on the first line, the view's
/// note on the second), else at the space that makes the longer line shortest (a word longer
/// than the axis is left long).
fn y_label_lines(label: &str, room: f64) -> Vec<String> {
    let fits = |t: &str| t.chars().count() as f64 * CHAR_PX <= room;
    if fits(label) {
        return vec![label.to_string()];
    }
    let longer = |&i: &usize| {
        label[..i]
            .chars()
            .count()
            .max(label[i + 1..].chars().count())
    };
    let spaces: Vec<usize> = label.match_indices(' ').map(|(i, _)| i).collect();
    let split = spaces
        .iter()
        .copied()
        .filter(|&i| label[i + 1..].starts_with('(') && fits(&label[..i]) && fits(&label[i + 1..]))
        .min_by_key(longer)
        .or_else(|| spaces.iter().copied().min_by_key(longer));
    match split {
        Some(i) => vec![label[..i].to_string(), label[i + 1..].to_string()],
        None => vec![label.to_string()],
    }
}

impl Frame {
    /// A frame covering every finite (x, y) in `pts` (y padded by 5 %), or with exactly the y
    /// range of `axis` where it has one; with no such point, the unit square (an empty chart).
    /// `y_label` is drawn beside the axis, on two lines where it is longer than the axis (the
    /// plot then starts further right).
    fn covering(pts: impl Iterator<Item = (f64, f64)>, axis: YAxis, y_label: &str) -> Frame {
        // No sentinel ends: f64::MAX as an axis end once made `ticks` count to i64::MAX.
        let (x0, mut x1, y0, mut y1) = pts
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .fold(None, |b: Option<(f64, f64, f64, f64)>, (x, y)| {
                Some(match b {
                    None => (x, x, y, y),
                    Some((x0, x1, y0, y1)) => (x0.min(x), x1.max(x), y0.min(y), y1.max(y)),
                })
            })
            .unwrap_or((0.0, 1.0, 0.0, 1.0));
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        if y1 <= y0 {
            y1 = y0 + 1.0;
        }
        let (y0, y1) = match axis.range {
            Some(r) => r,
            None => {
                let pad = 0.05 * (y1 - y0);
                (y0 - pad, y1 + pad)
            }
        };
        let (h, mt, mb) = (420.0, 40.0, 50.0);
        // The label runs along the axis's height; each line past the first widens the margin.
        let y_lines = y_label_lines(y_label, h - mt - mb);
        Frame {
            x0,
            x1,
            y0,
            y1,
            w: 720.0,
            h,
            ml: MARGIN_LEFT + Y_LINE_STEP * (y_lines.len() - 1) as f64,
            mr: 20.0,
            mt,
            mb,
            y_lines,
            log_y: axis.log,
        }
    }

    fn px(&self, x: f64) -> f64 {
        self.ml + (x - self.x0) / (self.x1 - self.x0) * (self.w - self.ml - self.mr)
    }

    fn py(&self, y: f64) -> f64 {
        self.mt + (1.0 - (y - self.y0) / (self.y1 - self.y0)) * (self.h - self.mt - self.mb)
    }

    /// The SVG header, title, grid, ticks, box and axis labels.
    fn open(&self, title: &str) -> String {
        let (w, h, ml, mr, mt, mb) = (self.w, self.h, self.ml, self.mr, self.mt, self.mb);
        let mut s = String::new();
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
        );
        let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
        // Curves outside a fixed y range stop at the plot's edge.
        let _ = writeln!(
            s,
            r#"<defs><clipPath id="plot-area"><rect x="{ml}" y="{mt}" width="{}" height="{}"/></clipPath></defs>"#,
            w - ml - mr,
            h - mt - mb
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
            w / 2.0,
            xml_escape(title)
        );
        let (xt, xstep) = ticks(self.x0, self.x1, 6);
        for t in xt {
            let x = self.px(t);
            let _ = writeln!(
                s,
                r##"<line x1="{x:.1}" y1="{mt}" x2="{x:.1}" y2="{}" stroke="#eee"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
                h - mb,
                h - mb + 16.0,
                fmt_tick(t, xstep)
            );
        }
        let yt = if self.log_y {
            log_ticks(self.y0, self.y1)
        } else {
            let (yt, ystep) = ticks(self.y0, self.y1, 6);
            yt.into_iter().map(|t| (t, fmt_tick(t, ystep))).collect()
        };
        for (t, label) in yt {
            let y = self.py(t);
            let _ = writeln!(
                s,
                r##"<line x1="{ml}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#eee"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                w - mr,
                ml - 6.0,
                y + 4.0,
                label
            );
        }
        let _ = writeln!(
            s,
            r##"<rect x="{ml}" y="{mt}" width="{}" height="{}" fill="none" stroke="#444"/>"##,
            w - ml - mr,
            h - mt - mb
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">env-steps</text>"#,
            (ml + w - mr) / 2.0,
            h - 12.0
        );
        for (i, line) in self.y_lines.iter().enumerate() {
            let _ = writeln!(
                s,
                r#"<text transform="translate({} {}) rotate(-90)" text-anchor="middle">{}</text>"#,
                Y_LABEL_X + Y_LINE_STEP * i as f64,
                (mt + h - mb) / 2.0,
                xml_escape(line)
            );
        }
        s
    }

    /// The legend entry of series `i`.
    fn legend(&self, s: &mut String, i: usize, label: &str) {
        let (c, dash) = style(i);
        let ly = self.mt + 14.0 + 16.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{c}" stroke-width="3"{dash}/><text x="{}" y="{}">{}</text>"#,
            self.ml + 10.0,
            self.ml + 30.0,
            self.ml + 36.0,
            ly + 4.0,
            xml_escape(label)
        );
    }
}

/// Colour and dash attribute of series `i`.
fn style(i: usize) -> (&'static str, String) {
    let dash = DASHES[(i / COLORS.len()) % DASHES.len()];
    let dash = if dash.is_empty() {
        String::new()
    } else {
        format!(r#" stroke-dasharray="{dash}""#)
    };
    (COLORS[i % COLORS.len()], dash)
}

/// `&`, `<`, `>` escaped for SVG text.
fn xml_escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The chart as SVG text (y axis: `axis`'s range, or one covering every point).
pub fn svg(series: &[Series], title: &str, y_label: &str, axis: impl Into<YAxis>) -> String {
    let f = Frame::covering(
        series.iter().flat_map(|s| s.points.iter().copied()),
        axis.into(),
        y_label,
    );
    let mut s = f.open(title);
    for (i, ser) in series.iter().enumerate() {
        let (c, dash) = style(i);
        let path: Vec<String> = ser
            .points
            .iter()
            .map(|&(x, y)| format!("{:.1},{:.1}", f.px(x), f.py(y)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="1.6"{dash} clip-path="url(#plot-area)" points="{}"/>"#,
            path.join(" ")
        );
        f.legend(&mut s, i, &ser.label);
    }
    s.push_str("</svg>\n");
    s
}

/// One curve across seeds: a label, the x grid, the mean and the (population) std of the seeds
/// at each x, and how many seeds went into it.
#[derive(Clone, Debug, PartialEq)]
pub struct BandSeries {
    /// Legend text.
    pub label: String,
    /// (x, mean, std) in increasing x.
    pub points: Vec<(f64, f64, f64)>,
    /// Seeds (curves) the band was computed from.
    pub seeds: usize,
}

/// Most grid points of a [`band`] (more are thinned evenly).
pub const BAND_POINTS: usize = 200;

/// The mean and std across `curves` (one per seed, each (x, y) in increasing x) on one x grid:
/// the union of the curves' x values (thinned to at most [`BAND_POINTS`]); each curve is
/// linearly interpolated there and counts only inside its own x range, so seeds logged at other
/// steps or for fewer steps are still averaged where they have data. Empty curves are ignored.
pub fn band(label: &str, curves: &[Vec<(f64, f64)>]) -> BandSeries {
    let curves: Vec<&Vec<(f64, f64)>> = curves.iter().filter(|c| !c.is_empty()).collect();
    let mut xs: Vec<f64> = curves.iter().flat_map(|c| c.iter().map(|p| p.0)).collect();
    xs.sort_by(|a, b| a.total_cmp(b));
    xs.dedup();
    if xs.len() > BAND_POINTS {
        let n = xs.len();
        xs = (0..BAND_POINTS)
            .map(|i| xs[i * (n - 1) / (BAND_POINTS - 1)])
            .collect();
    }
    let at = |c: &[(f64, f64)], x: f64| -> Option<f64> {
        let (first, last) = (c[0], c[c.len() - 1]);
        if x < first.0 || x > last.0 {
            return None;
        }
        let j = c.partition_point(|p| p.0 < x);
        let b = c[j.min(c.len() - 1)];
        if j == 0 || b.0 == x {
            return Some(b.1);
        }
        let a = c[j - 1];
        Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
    };
    let points = xs
        .into_iter()
        .filter_map(|x| {
            let ys: Vec<f64> = curves.iter().filter_map(|c| at(c, x)).collect();
            if ys.is_empty() {
                return None;
            }
            let (m, sd) = crate::train::mean_std(&ys);
            Some((x, m, sd))
        })
        .collect();
    BandSeries {
        label: label.into(),
        points,
        seeds: curves.len(),
    }
}

/// The across-seed chart as SVG text: per series a translucent ±std band and the mean line;
/// the legend says how many seeds each series has (y axis: `axis`'s range, or one covering every
/// band).
pub fn svg_banded(
    series: &[BandSeries],
    title: &str,
    y_label: &str,
    axis: impl Into<YAxis>,
) -> String {
    let f = Frame::covering(
        series.iter().flat_map(|s| {
            s.points
                .iter()
                .flat_map(|&(x, m, sd)| [(x, m - sd), (x, m + sd)])
        }),
        axis.into(),
        y_label,
    );
    let mut s = f.open(title);
    for (i, ser) in series.iter().enumerate() {
        let (c, dash) = style(i);
        if ser.points.is_empty() {
            f.legend(&mut s, i, &format!("{} (no data)", ser.label));
            continue;
        }
        let upper = ser
            .points
            .iter()
            .map(|&(x, m, sd)| format!("{:.1},{:.1}", f.px(x), f.py(m + sd)));
        let lower = ser
            .points
            .iter()
            .rev()
            .map(|&(x, m, sd)| format!("{:.1},{:.1}", f.px(x), f.py(m - sd)));
        let poly: Vec<String> = upper.chain(lower).collect();
        let _ = writeln!(
            s,
            r#"<polygon fill="{c}" fill-opacity="0.18" stroke="none" clip-path="url(#plot-area)" points="{}"/>"#,
            poly.join(" ")
        );
        let line: Vec<String> = ser
            .points
            .iter()
            .map(|&(x, m, _)| format!("{:.1},{:.1}", f.px(x), f.py(m)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="1.6"{dash} clip-path="url(#plot-area)" points="{}"/>"#,
            line.join(" ")
        );
        let n = ser.seeds;
        f.legend(
            &mut s,
            i,
            &format!("{} ({n} seed{})", ser.label, if n == 1 { "" } else { "s" }),
        );
    }
    s.push_str("</svg>\n");
    s
}

/// The metric names of `--y`: one, or several separated by commas.
fn y_keys(y: &str) -> Result<Vec<&str>> {
    let keys: Vec<&str> = y.split(',').map(str::trim).collect();
    if keys.iter().any(|k| k.is_empty()) {
        bail!("--y `{y}`: an empty metric name (give NAME or NAME,NAME,...)");
    }
    Ok(keys)
}

/// What several metric names share up to a `/` or `.` (`grads/actor.gru.weight_hh` and
/// `grads/actor.value.bias`: `grads/actor.*`), or `value` when nothing.
fn shared_name(keys: &[&str]) -> String {
    let first = keys[0];
    let mut end = first.len();
    for k in &keys[1..] {
        // In whole characters, so the prefix ends on a character boundary.
        end = end.min(
            first
                .char_indices()
                .zip(k.chars())
                .find(|((_, a), b)| a != b)
                .map_or(first.len().min(k.len()), |((i, _), _)| i),
        );
    }
    match first[..end].rfind(['/', '.']) {
        Some(i) => format!("{}*", &first[..=i]),
        None => "value".into(),
    }
}

/// Load, cut and smooth as `view` says, draw and write atomically. `y` is one metric name, or
/// several separated by commas: then one line per run and name, labelled `run name` (just
/// `name` for one run).
pub fn plot(runs: &[PathBuf], y: &str, title: Option<&str>, view: &View, out: &Path) -> Result<()> {
    let keys = y_keys(y)?;
    let mut series = Vec::new();
    for r in runs {
        let run = RunMetrics::read(r)?;
        for k in &keys {
            let mut s = run.series(k)?;
            if keys.len() > 1 {
                s.label = if runs.len() == 1 {
                    k.to_string()
                } else {
                    format!("{} {k}", s.label)
                };
            }
            series.push(s);
        }
    }
    let series = view.apply(series)?;
    let name = if keys.len() == 1 {
        keys[0].to_string()
    } else {
        shared_name(&keys)
    };
    let text = svg(
        &series,
        title.unwrap_or(&name),
        &view.y_label(&name),
        view.y_axis(),
    );
    crate::train::checkpoint::write_file_atomic(out, text.as_bytes())
        .with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_every_series_and_nice_ticks() {
        let s = vec![
            Series {
                label: "a".into(),
                points: vec![(0.0, 1.0), (10.0, 2.0)],
            },
            Series {
                label: "b".into(),
                points: vec![(0.0, 0.5), (5.0, 3.0), (10.0, 1.5)],
            },
        ];
        let out = svg(&s, "t", "y", None);
        assert_eq!(out.matches("<polyline").count(), 2);
        assert!(out.contains(">a</text>") && out.contains(">b</text>"));
        assert_eq!(ticks(0.0, 10.0, 5).0, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(fmt_tick(1000.0, 200.0), "1k");
        assert_eq!(fmt_tick(1200.0, 200.0), "1.2k");
        assert_eq!(fmt_tick(2.5e6, 5e5), "2.5M");
        assert_eq!(fmt_tick(3e6, 1e6), "3M");
        // A narrow axis keeps its ticks apart (this once drew 1.3M, 1.3M, 1.3M).
        let (t, step) = ticks(1.312e6, 1.36e6, 6);
        let labels: Vec<String> = t.iter().map(|&v| fmt_tick(v, step)).collect();
        assert_eq!(labels, ["1.32M", "1.33M", "1.34M", "1.35M", "1.36M"]);
        assert_eq!(fmt_tick(1.315e6, 5e3), "1.315M");
        assert_eq!(fmt_tick(1250.0, 50.0), "1.25k");
    }

    #[test]
    fn tick_labels_share_their_decimals_and_zero_has_no_sign() {
        // A range whose running sum of steps used to land on -1e-17 at 0.
        let (t, step) = ticks(-0.15, 0.1, 6);
        assert_eq!(step, 0.05);
        let labels: Vec<String> = t.iter().map(|&v| fmt_tick(v, step)).collect();
        assert_eq!(labels, ["-0.15", "-0.10", "-0.05", "0.00", "0.05", "0.10"]);
        assert!(t.contains(&0.0));
        let (t, step) = ticks(-1.19, 0.1, 6);
        assert_eq!(step, 0.5);
        let labels: Vec<String> = t.iter().map(|&v| fmt_tick(v, step)).collect();
        assert_eq!(labels, ["-1.0", "-0.5", "0.0"]);
        assert_eq!(fmt_tick(3.0, 1.0), "3");
        assert_eq!(fmt_tick(0.5, 0.5), "0.5");
    }

    #[test]
    fn band_interpolates_seeds_onto_one_grid() {
        // Seed a at x = 0, 10, 20; seed b at x = 0, 20 (interpolated at 10) and only to 20;
        // seed c has data only from 10 on.
        let a = vec![(0.0, 0.0), (10.0, 2.0), (20.0, 4.0)];
        let b = vec![(0.0, 2.0), (20.0, 6.0)];
        let c = vec![(10.0, 8.0), (30.0, 8.0)];
        let s = band("m", &[a, b, c, Vec::new()]);
        assert_eq!(s.seeds, 3);
        let xs: Vec<f64> = s.points.iter().map(|p| p.0).collect();
        assert_eq!(xs, vec![0.0, 10.0, 20.0, 30.0]);
        // x = 0: a 0, b 2 → mean 1, std 1.
        assert_eq!(s.points[0], (0.0, 1.0, 1.0));
        // x = 10: a 2, b 4 (interpolated), c 8 → mean 14/3.
        assert!((s.points[1].1 - 14.0 / 3.0).abs() < 1e-12);
        // x = 30: only c.
        assert_eq!(s.points[3], (30.0, 8.0, 0.0));
        let one = band("one", &[vec![(0.0, 1.0), (1.0, 3.0)]]);
        assert!(one.points.iter().all(|p| p.2 == 0.0));
    }

    #[test]
    fn banded_svg_draws_a_band_and_a_line_per_series() {
        let s = [
            band(
                "x",
                &[vec![(0.0, 1.0), (1.0, 2.0)], vec![(0.0, 3.0), (1.0, 2.0)]],
            ),
            band("y", &[vec![(0.0, 0.0), (1.0, 1.0)]]),
            band("z", &[]),
        ];
        let out = svg_banded(&s, "t <1>", "y", None);
        assert_eq!(out.matches("<polygon").count(), 2);
        assert_eq!(out.matches("<polyline").count(), 2);
        assert!(out.contains("x (2 seeds)") && out.contains("y (1 seed)"));
        assert!(out.contains("z (no data)") && out.contains("t &lt;1&gt;"));
    }

    #[test]
    fn a_chart_with_no_points_is_drawn_empty() {
        // `reproduce --collect` of cells without their run folders gives every band no data;
        // this once counted ticks up to i64::MAX (memory exhausted).
        let out = svg_banded(&[band("a", &[]), band("b", &[vec![]])], "t", "y", None);
        assert!(out.contains("a (no data)") && out.contains("b (no data)"));
        assert_eq!(out.matches("<polygon").count(), 0);
        assert!(
            out.contains(">0.0</text>") && out.contains(">1.0</text>"),
            "{out}"
        );
        let out = svg(&[], "t", "y", Some((-0.2, 0.1)));
        assert!(
            out.contains(">-0.2</text>") && out.contains(">0.1</text>"),
            "{out}"
        );
        let nan = Series {
            label: "n".into(),
            points: vec![(f64::NAN, 1.0), (0.0, f64::INFINITY)],
        };
        assert!(svg(&[nan], "t", "y", None).contains(">1.0</text>"));
    }

    #[test]
    fn view_cuts_smooths_and_fixes_the_y_axis() {
        let run = |label: &str| Series {
            label: label.into(),
            points: vec![(0.0, -1.0), (10.0, 1.0), (20.0, 3.0), (30.0, 5.0)],
        };
        let v = View {
            from: Some(10.0),
            y_range: None,
            smooth: 2,
            log_y: false,
        };
        let out = v.apply(vec![run("a")]).unwrap();
        // x = 0 dropped; then the mean of the last two kept values (one at the start).
        assert_eq!(out[0].points, vec![(10.0, 1.0), (20.0, 2.0), (30.0, 4.0)]);
        assert_eq!(
            smooth(&[(0.0, 1.0), (1.0, 3.0), (2.0, 8.0)], 1)[2],
            (2.0, 8.0)
        );
        assert_eq!(
            smooth(&[(0.0, 1.0), (1.0, 3.0), (2.0, 8.0)], 9)[2],
            (2.0, 4.0)
        );

        let late = View {
            from: Some(31.0),
            smooth: 1,
            ..View::default()
        };
        let e = late.apply(vec![run("short")]).unwrap_err().to_string();
        assert!(e.contains("short") && e.contains("--from 31"), "{e}");

        for bad in [
            View {
                smooth: 0,
                ..View::default()
            },
            View {
                from: Some(-1.0),
                smooth: 1,
                ..View::default()
            },
            View {
                y_range: Some((0.1, -0.2)),
                smooth: 1,
                ..View::default()
            },
        ] {
            assert!(bad.check().is_err(), "{bad:?} passed");
        }

        // A fixed y range: its ends are the axis ends (no padding), a point above it is drawn
        // above the plot's top edge and clipped there.
        let svg_text = svg(&[run("a")], "t", "y", Some((0.0, 2.0)));
        assert!(svg_text.contains(r#"clipPath id="plot-area""#));
        assert_eq!(
            svg_text.matches(r#"clip-path="url(#plot-area)""#).count(),
            1
        );
        let f = Frame::covering(
            [(0.0, -1.0), (30.0, 5.0)].into_iter(),
            Some((0.0, 2.0)).into(),
            "y",
        );
        assert_eq!((f.y0, f.y1), (0.0, 2.0));
        assert!(f.py(5.0) < f.mt && f.py(0.0) == f.h - f.mb);
    }

    #[test]
    fn a_log_axis_draws_log10_of_the_positive_values_with_decade_ticks() {
        let run = Series {
            label: "norms".into(),
            points: vec![(0.0, -1.0), (10.0, 1.0), (20.0, 100.0), (30.0, 1000.0)],
        };
        let v = View {
            log_y: true,
            ..View::default()
        };
        let out = v.apply(vec![run.clone()]).unwrap();
        assert_eq!(out[0].points, vec![(10.0, 0.0), (20.0, 2.0), (30.0, 3.0)]);
        // Smoothed before the log: the mean of -1 and 1 is 0, left out.
        let v2 = View {
            smooth: 2,
            ..v.clone()
        };
        let out2 = v2.apply(vec![run.clone()]).unwrap();
        assert_eq!(out2[0].points[0].0, 20.0);
        assert!((out2[0].points[0].1 - 50.5f64.log10()).abs() < 1e-12);
        let none = Series {
            label: "zeros".into(),
            points: vec![(0.0, 0.0), (1.0, -2.0)],
        };
        let e = v.apply(vec![none]).unwrap_err().to_string();
        assert!(e.contains("zeros") && e.contains("--log-y"), "{e}");
        let bad = View {
            y_range: Some((0.0, 10.0)),
            ..v.clone()
        };
        let e = bad.check().unwrap_err().to_string();
        assert!(e.contains("--log-y") && e.contains("LO > 0"), "{e}");
        let fixed = View {
            y_range: Some((1e-3, 1e5)),
            ..v.clone()
        };
        assert_eq!(
            fixed.y_axis(),
            YAxis {
                range: Some((-3.0, 5.0)),
                log: true
            }
        );
        // Eight decades (nine powers): every second power of ten.
        let labels: Vec<String> = log_ticks(-3.0, 5.0).into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["0.01", "1", "100", "10k"]);
        let svg_text = svg(&out, "t", "y", fixed.y_axis());
        for l in labels {
            assert!(
                svg_text.contains(&format!(">{l}</text>")),
                "{l}: {svg_text}"
            );
        }
        // Under two decades: 1, 2 and 5 times the powers, at their log10.
        let t = log_ticks(-0.05, 1.05);
        let labels: Vec<&str> = t.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(labels, ["1", "2", "5", "10"]);
        assert!((t[1].0 - 2f64.log10()).abs() < 1e-12);
        let labels: Vec<String> = log_ticks(-2.2, -1.1).into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["0.01", "0.02", "0.05"]);
        // Under half a decade with no 1, 2 or 5 inside (2.1 to 4.9): the values' linear ticks.
        let t = log_ticks(2.1f64.log10(), 4.9f64.log10());
        let labels: Vec<&str> = t.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(labels, ["2.5", "3.0", "3.5", "4.0", "4.5"]);
        assert!((t[0].0 - 2.5f64.log10()).abs() < 1e-12);
        // Far from 1: exponents, not 0.000000000 or 1000M.
        let labels: Vec<String> = log_ticks(-12.0, -9.0).into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["1e-12", "1e-11", "1e-10", "1e-9"]);
        let labels: Vec<String> = log_ticks(8.0, 10.0).into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["100M", "1e9", "1e10"]);
    }

    #[test]
    fn several_metrics_draw_one_line_each() {
        assert_eq!(y_keys("a, b").unwrap(), ["a", "b"]);
        let e = y_keys("a,,b").unwrap_err().to_string();
        assert!(e.contains("--y") && e.contains("empty"), "{e}");
        assert_eq!(
            shared_name(&["grads/actor.gru.weight_hh", "grads/actor.value.bias"]),
            "grads/actor.*"
        );
        assert_eq!(shared_name(&["losses/actor", "losses/critic"]), "losses/*");
        assert_eq!(shared_name(&["updates", "global_step"]), "value");
        // Names that differ inside a multi-byte character end the prefix before it.
        assert_eq!(shared_name(&["grads/á", "grads/é"]), "grads/*");
        let dir = std::env::temp_dir().join(format!("ac2c-plot-keys-{}", std::process::id()));
        let run = dir.join("run_a");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(
            run.join("metrics.jsonl"),
            "{\"global_step\":1,\"grads/actor.x\":0.5,\"grads/actor.y\":2}\n\
             {\"global_step\":2,\"grads/actor.x\":0.25,\"grads/actor.y\":4}\n",
        )
        .unwrap();
        let out = dir.join("c.svg");
        let v = View {
            log_y: true,
            ..View::default()
        };
        plot(
            std::slice::from_ref(&run),
            "grads/actor.x,grads/actor.y",
            None,
            &v,
            &out,
        )
        .unwrap();
        let text = std::fs::read_to_string(&out).unwrap();
        assert_eq!(text.matches("<polyline").count(), 2);
        assert!(text.contains(">grads/actor.x</text>") && text.contains(">grads/actor.y</text>"));
        assert!(text.contains(">grads/actor.*</text>"), "{text}");
        let e = plot(&[run], "grads/actor.x,grads/actor.z", None, &v, &out).unwrap_err();
        assert!(format!("{e:#}").contains("grads/actor.z"), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn many_series_get_dashes_once_colours_repeat() {
        let s: Vec<Series> = (0..10)
            .map(|i| Series {
                label: format!("s{i}"),
                points: vec![(0.0, i as f64), (1.0, 1.0)],
            })
            .collect();
        let out = svg(&s, "t", "y", None);
        assert_eq!(out.matches("<polyline").count(), 10);
        // Series 8 and 9 reuse colours 0 and 1 with a dash pattern (lines and legend).
        assert_eq!(out.matches("stroke-dasharray").count(), 4);
    }

    #[test]
    fn a_y_label_longer_than_the_axis_is_drawn_on_two_lines() {
        let run = Series {
            label: "a".into(),
            points: vec![(0.0, 1.0), (10.0, 2.0)],
        };
        let labels = |svg: &str| -> Vec<(String, String)> {
            svg.lines()
                .filter(|l| l.contains("rotate(-90)"))
                .map(|l| {
                    let x = l
                        .split("translate(")
                        .nth(1)
                        .unwrap()
                        .split(' ')
                        .next()
                        .unwrap();
                    let text = l.split('>').nth(1).unwrap().trim_end_matches("</text");
                    (x.to_string(), text.to_string())
                })
                .collect()
        };
        let box_x = |svg: &str| -> String {
            let l = svg
                .lines()
                .find(|l| l.contains(r##"fill="none" stroke="#444""##))
                .unwrap();
            l.split("x=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap()
                .to_string()
        };
        // The label reproduce draws with --smooth 5: 73 characters, ≈ 480 px on a 330 px axis.
        let long = "reward per agent-step (training, with noise) (mean of the last 5 logged)";
        let out = svg(std::slice::from_ref(&run), "t", long, None);
        let lines = labels(&out);
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(
            (lines[0].1.as_str(), lines[1].1.as_str()),
            (
                "reward per agent-step (training, with noise)",
                "(mean of the last 5 logged)"
            )
        );
        for (_, l) in &lines {
            assert!(
                l.chars().count() as f64 * CHAR_PX <= 330.0,
                "{l} is longer than the axis"
            );
        }
        // The second line sits nearer the axis, and the plot moves right to leave it room.
        assert_eq!((lines[0].0.as_str(), lines[1].0.as_str()), ("16", "30"));
        assert_eq!(box_x(&out), "84");
        // The banded chart lays its label out the same way.
        let band = BandSeries {
            label: "a".into(),
            seeds: 2,
            points: vec![(0.0, 1.0, 0.1), (10.0, 2.0, 0.2)],
        };
        assert_eq!(labels(&svg_banded(&[band], "t", long, None)), lines);
        // A label that fits stays one line at the usual margin.
        let out = svg(&[run], "t", "reward per agent-step", None);
        assert_eq!(
            labels(&out),
            [("16".to_string(), "reward per agent-step".to_string())]
        );
        assert_eq!(box_x(&out), "70");
        // Without a parenthesis the split balances the two lines; one word longer than the axis
        // cannot be split and stays one line.
        assert_eq!(
            y_label_lines("aaaa bbbb cccc dddd eeee", 66.0),
            ["aaaa bbbb", "cccc dddd eeee"]
        );
        assert_eq!(y_label_lines(&"x".repeat(60), 330.0).len(), 1);
    }
}
