//! The Traffic Junction road grid: roads, junctions, entry points, routes and the cell vocabulary
//! of IC3Net's `bool` observation, built from the level and the grid side.
//!
//! Coordinates are (row, col) as in IC3Net (`car_loc`), row 0 at the top; a cell's index is
//! `row · dim + col`. Every road is two lanes wide with right-hand traffic: on a horizontal road
//! over rows (a, a+1) row a runs west and row a+1 east; on a vertical road over columns (b, b+1)
//! column b runs south and column b+1 north. Junctions are the 2×2 crossings of a horizontal and
//! a vertical road.
//!
//! - medium: one horizontal road at rows (dim/2 − 1, dim/2), one vertical at the same columns;
//!   one junction; 4 entry points (order TOP, BOTTOM, LEFT, RIGHT, as in IC3Net).
//! - hard: horizontal roads at rows (dim/3 − 2, dim/3 − 1) and (2·dim/3, 2·dim/3 + 1), vertical
//!   roads at the same columns; four junctions; 8 entry points (TOP-left, TOP-right, LEFT-top,
//!   LEFT-bottom, BOTTOM-left, BOTTOM-right, RIGHT-top, RIGHT-bottom).
//!
//! A route starts at an entry cell, drives straight along its lane and makes one decision at
//! every junction it enters: straight (cross both junction cells), right (turn into the crossing
//! road's lane right away: one junction cell) or left (one cell straight, then turn: three
//! junction cells, ending on the far lane). The first two junctions take the route's two
//! decisions, any later one is crossed straight; the route ends at the boundary cell where its
//! lane leaves the grid (a finish point). Per entry, routes are enumerated like IC3Net's
//! `get_routes`: first decision in the order straight, right, left; for each, the second decision
//! in the same order (hard only; medium routes meet one junction), where a first decision that
//! leads out after a single junction gives one route. This gives 3 routes per entry on medium
//! and 7 on hard (IC3Net's nPr(4, 2) = 12 and nPr(8, 2) = 56 paths), with IC3Net's route ids
//! `entry · routes_per_entry + index`; the test `routes_match_ic3net` compares every cell with
//! the original's output.
//!
//! Cell vocabulary (IC3Net, `vocab_type = bool`): the roads are numbered in order (horizontal
//! ones, then vertical ones), each road's 2·dim cells row-major from `road · 2·dim`; a junction
//! cell keeps the number of the last road written over it, the vertical one (so the first road's
//! numbers of junction cells are never used). BASE = 4·dim (medium) or 8·dim (hard) road numbers;
//! `BASE` is the outside class, `BASE + 1` is unused (IC3Net's road class) and `BASE + 2` is
//! the car class, whose channel counts the cars in the cell. Vocabulary size BASE + 3.

use super::config::TjKind;

/// One of the four headings, as a (row, col) step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Heading(i32, i32);

const SOUTH: Heading = Heading(1, 0);
const NORTH: Heading = Heading(-1, 0);
const EAST: Heading = Heading(0, 1);
const WEST: Heading = Heading(0, -1);

impl Heading {
    /// Turned right (clockwise seen from above, row axis pointing down): S → W → N → E → S.
    fn right(self) -> Heading {
        Heading(self.1, -self.0)
    }
    /// Turned left: S → E → N → W → S.
    fn left(self) -> Heading {
        Heading(-self.1, self.0)
    }
}

/// A decision at a junction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Turn {
    Straight,
    Right,
    Left,
}

const TURNS: [Turn; 3] = [Turn::Straight, Turn::Right, Turn::Left];

/// An entry point: (row, col) and the heading of its lane.
type Entry = (i32, i32, Heading);

/// The static description of one grid (shared by every env of a batch and by both backends).
#[derive(Clone, Debug)]
pub struct TjLayout {
    /// Grid side (cells per row and per column).
    pub dim: u32,
    /// Entry points (4 medium, 8 hard).
    pub n_entries: u32,
    /// Routes from each entry point (3 medium, 7 hard).
    pub routes_per_entry: u32,
    /// IC3Net's BASE: the number of road-cell classes (4·dim medium, 8·dim hard).
    pub base: u32,
    /// Vocabulary class of each cell [dim·dim]: its road number, or `base` outside the roads.
    pub cell_vocab: Vec<u32>,
    /// Whether each cell [dim·dim] is a junction cell.
    pub junction: Vec<bool>,
    /// Entry cells `[n_entries]` (cell index).
    pub entry_cells: Vec<u32>,
    /// Offsets of each route's cells in `route_cells` [npath + 1].
    pub route_start: Vec<u32>,
    /// Cells of all routes, concatenated (cell index).
    pub route_cells: Vec<u32>,
    /// Route id normalised as IC3Net does, id / (npath − 1), `[npath]`.
    pub route_norm: Vec<f32>,
}

impl TjLayout {
    /// Build the grid and routes of a level at grid side `dim` (validated by the config).
    pub fn new(kind: TjKind, dim: u32) -> TjLayout {
        let d = dim as i32;
        let (h_roads, v_roads, entries): (Vec<i32>, Vec<i32>, Vec<Entry>) = match kind {
            TjKind::Medium => {
                let a = d / 2 - 1;
                let entries = vec![
                    (0, a, SOUTH),         // TOP
                    (d - 1, a + 1, NORTH), // BOTTOM
                    (a + 1, 0, EAST),      // LEFT
                    (a, d - 1, WEST),      // RIGHT
                ];
                (vec![a], vec![a], entries)
            }
            TjKind::Hard => {
                let (a1, a2) = (d / 3 - 2, 2 * d / 3);
                let entries = vec![
                    (0, a1, SOUTH),         // TOP-left
                    (0, a2, SOUTH),         // TOP-right
                    (a1 + 1, 0, EAST),      // LEFT-top
                    (a2 + 1, 0, EAST),      // LEFT-bottom
                    (d - 1, a1 + 1, NORTH), // BOTTOM-left
                    (d - 1, a2 + 1, NORTH), // BOTTOM-right
                    (a1, d - 1, WEST),      // RIGHT-top
                    (a2, d - 1, WEST),      // RIGHT-bottom
                ];
                (vec![a1, a2], vec![a1, a2], entries)
            }
        };
        let n_cells = (d * d) as usize;
        let in_h = |r: i32| h_roads.iter().position(|&a| r == a || r == a + 1);
        let in_v = |c: i32| v_roads.iter().position(|&b| c == b || c == b + 1);
        let road_len = 2 * d;
        let base = (h_roads.len() + v_roads.len()) as u32 * road_len as u32;
        let mut cell_vocab = vec![base; n_cells];
        let mut junction = vec![false; n_cells];
        for r in 0..d {
            for c in 0..d {
                let i = (r * d + c) as usize;
                // Vertical roads are written last, so they own the junction cells.
                if let Some(k) = in_v(c) {
                    let road = h_roads.len() as i32 + k as i32;
                    cell_vocab[i] = (road * road_len + r * 2 + (c - v_roads[k])) as u32;
                } else if let Some(k) = in_h(r) {
                    cell_vocab[i] = (k as i32 * road_len + (r - h_roads[k]) * d + c) as u32;
                }
                junction[i] = in_h(r).is_some() && in_v(c).is_some();
            }
        }

        let is_junction = |r: i32, c: i32| junction[(r * d + c) as usize];
        let inside = |r: i32, c: i32| (0..d).contains(&r) && (0..d).contains(&c);
        // Drive from an entry with the given decisions; returns the cells and the number of
        // junctions entered.
        let drive = |r0: i32, c0: i32, h0: Heading, turns: [Turn; 2]| {
            let (mut r, mut c, mut h) = (r0, c0, h0);
            let mut cells = vec![(r * d + c) as u32];
            let (mut met, mut left_pending) = (0usize, false);
            loop {
                let (nr, nc) = (r + h.0, c + h.1);
                if !inside(nr, nc) {
                    break;
                }
                let entering = is_junction(nr, nc) && !is_junction(r, c);
                (r, c) = (nr, nc);
                cells.push((r * d + c) as u32);
                if entering {
                    let turn = turns.get(met).copied().unwrap_or(Turn::Straight);
                    met += 1;
                    match turn {
                        Turn::Straight => {}
                        Turn::Right => h = h.right(),
                        Turn::Left => left_pending = true,
                    }
                } else if left_pending {
                    h = h.left();
                    left_pending = false;
                }
            }
            (cells, met)
        };
        let second: &[Turn] = match kind {
            TjKind::Medium => &TURNS[..1],
            TjKind::Hard => &TURNS,
        };
        let mut route_start = vec![0u32];
        let mut route_cells = Vec::new();
        let mut per_entry = Vec::new();
        for &(r0, c0, h0) in &entries {
            let mut n = 0;
            for &t1 in &TURNS {
                for &t2 in second {
                    let (cells, met) = drive(r0, c0, h0, [t1, t2]);
                    route_cells.extend_from_slice(&cells);
                    route_start.push(route_cells.len() as u32);
                    n += 1;
                    if met == 1 {
                        break;
                    }
                }
            }
            per_entry.push(n);
        }
        let routes_per_entry = per_entry[0];
        assert!(
            per_entry.iter().all(|&n| n == routes_per_entry),
            "every entry point has the same number of routes ({per_entry:?})"
        );
        let npath = route_start.len() - 1;
        let route_norm = (0..npath)
            .map(|k| (k as f64 / (npath as f64 - 1.0).max(1.0)) as f32)
            .collect();
        TjLayout {
            dim,
            n_entries: entries.len() as u32,
            routes_per_entry,
            base,
            cell_vocab,
            junction,
            entry_cells: entries
                .iter()
                .map(|&(r, c, _)| (r * d + c) as u32)
                .collect(),
            route_start,
            route_cells,
            route_norm,
        }
    }

    /// Number of routes (IC3Net's npath): n_entries · routes_per_entry.
    pub fn npath(&self) -> u32 {
        self.n_entries * self.routes_per_entry
    }

    /// Vocabulary size of the one-hot cell channel: BASE + 3 (roads, outside, road, car).
    pub fn vocab(&self) -> u32 {
        self.base + 3
    }

    /// Index of the car-count channel within the vocabulary (IC3Net's CAR_CLASS = BASE + 2).
    pub fn car_class(&self) -> u32 {
        self.base + 2
    }

    /// Observation size O = 2 + vocab (last action, route id, the cell's vocabulary vector).
    pub fn obs_dim(&self) -> u32 {
        2 + self.vocab()
    }

    /// The cells of route `k`.
    pub fn route(&self, k: u32) -> &[u32] {
        let k = k as usize;
        &self.route_cells[self.route_start[k] as usize..self.route_start[k + 1] as usize]
    }

    /// Whether a cell is on a road.
    pub fn is_road(&self, cell: u32) -> bool {
        self.cell_vocab[cell as usize] < self.base
    }

    /// (row, col) of a cell index.
    pub fn row_col(&self, cell: u32) -> (u32, u32) {
        (cell / self.dim, cell % self.dim)
    }
}
