//! Traffic Junction env (`env_tj`): the road layout and routes against IC3Net's, the config
//! files, hand-worked crossings, success, leaving, arrival statistics, vectorised vs one env at a
//! time, and the WGSL step against the CPU step over 200 steps (exact state, obs and rewards).

mod common;
use ac2c_gpu::env::traffic_junction::{
    car, env_field, plane_stride, TjConfig, TjKind, TjLayout, TrafficJunction,
};
use ac2c_gpu::gpu::env_tj::TjGpu;
use common::*;
use rand::Rng;

// Output of IC3Net's `get_routes` (ic3net-envs/ic3net_envs/traffic_helper.py) and of its
// bool-vocabulary grid numbering (`_set_grid`), run on dim 6 (medium) and dim 9 (hard):
// one string of (row,col) cells per route, in IC3Net's route-id order; vocabulary per cell,
// row-major, −1 outside the roads.
const MEDIUM6_ROUTES: &[&str] = &[
    "0,2 1,2 2,2 3,2 4,2 5,2",
    "0,2 1,2 2,2 2,1 2,0",
    "0,2 1,2 2,2 3,2 3,3 3,4 3,5",
    "5,3 4,3 3,3 2,3 1,3 0,3",
    "5,3 4,3 3,3 3,4 3,5",
    "5,3 4,3 3,3 2,3 2,2 2,1 2,0",
    "3,0 3,1 3,2 3,3 3,4 3,5",
    "3,0 3,1 3,2 4,2 5,2",
    "3,0 3,1 3,2 3,3 2,3 1,3 0,3",
    "2,5 2,4 2,3 2,2 2,1 2,0",
    "2,5 2,4 2,3 1,3 0,3",
    "2,5 2,4 2,3 2,2 3,2 4,2 5,2",
];
const MEDIUM6_VOCAB: &[i32] = &[
    -1, -1, 12, 13, -1, -1, -1, -1, 14, 15, -1, -1, 0, 1, 16, 17, 4, 5, 6, 7, 18, 19, 10, 11, -1,
    -1, 20, 21, -1, -1, -1, -1, 22, 23, -1, -1,
];
const HARD9_ROUTES: &[&str] = &[
    "0,1 1,1 2,1 3,1 4,1 5,1 6,1 7,1 8,1",
    "0,1 1,1 2,1 3,1 4,1 5,1 6,1 6,0",
    "0,1 1,1 2,1 3,1 4,1 5,1 6,1 7,1 7,2 7,3 7,4 7,5 7,6 7,7 7,8",
    "0,1 1,1 1,0",
    "0,1 1,1 2,1 2,2 2,3 2,4 2,5 2,6 2,7 2,8",
    "0,1 1,1 2,1 2,2 2,3 2,4 2,5 2,6 3,6 4,6 5,6 6,6 7,6 8,6",
    "0,1 1,1 2,1 2,2 2,3 2,4 2,5 2,6 2,7 1,7 0,7",
    "0,6 1,6 2,6 3,6 4,6 5,6 6,6 7,6 8,6",
    "0,6 1,6 2,6 3,6 4,6 5,6 6,6 6,5 6,4 6,3 6,2 6,1 6,0",
    "0,6 1,6 2,6 3,6 4,6 5,6 6,6 7,6 7,7 7,8",
    "0,6 1,6 1,5 1,4 1,3 1,2 1,1 1,0",
    "0,6 1,6 1,5 1,4 1,3 1,2 0,2",
    "0,6 1,6 1,5 1,4 1,3 1,2 1,1 2,1 3,1 4,1 5,1 6,1 7,1 8,1",
    "0,6 1,6 2,6 2,7 2,8",
    "2,0 2,1 2,2 2,3 2,4 2,5 2,6 2,7 2,8",
    "2,0 2,1 2,2 2,3 2,4 2,5 2,6 3,6 4,6 5,6 6,6 7,6 8,6",
    "2,0 2,1 2,2 2,3 2,4 2,5 2,6 2,7 1,7 0,7",
    "2,0 2,1 3,1 4,1 5,1 6,1 7,1 8,1",
    "2,0 2,1 3,1 4,1 5,1 6,1 6,0",
    "2,0 2,1 3,1 4,1 5,1 6,1 7,1 7,2 7,3 7,4 7,5 7,6 7,7 7,8",
    "2,0 2,1 2,2 1,2 0,2",
    "7,0 7,1 7,2 7,3 7,4 7,5 7,6 7,7 7,8",
    "7,0 7,1 7,2 7,3 7,4 7,5 7,6 8,6",
    "7,0 7,1 7,2 7,3 7,4 7,5 7,6 7,7 6,7 5,7 4,7 3,7 2,7 1,7 0,7",
    "7,0 7,1 8,1",
    "7,0 7,1 7,2 6,2 5,2 4,2 3,2 2,2 1,2 0,2",
    "7,0 7,1 7,2 6,2 5,2 4,2 3,2 2,2 2,3 2,4 2,5 2,6 2,7 2,8",
    "7,0 7,1 7,2 6,2 5,2 4,2 3,2 2,2 1,2 1,1 1,0",
    "8,2 7,2 6,2 5,2 4,2 3,2 2,2 1,2 0,2",
    "8,2 7,2 6,2 5,2 4,2 3,2 2,2 2,3 2,4 2,5 2,6 2,7 2,8",
    "8,2 7,2 6,2 5,2 4,2 3,2 2,2 1,2 1,1 1,0",
    "8,2 7,2 7,3 7,4 7,5 7,6 7,7 7,8",
    "8,2 7,2 7,3 7,4 7,5 7,6 8,6",
    "8,2 7,2 7,3 7,4 7,5 7,6 7,7 6,7 5,7 4,7 3,7 2,7 1,7 0,7",
    "8,2 7,2 6,2 6,1 6,0",
    "8,7 7,7 6,7 5,7 4,7 3,7 2,7 1,7 0,7",
    "8,7 7,7 6,7 5,7 4,7 3,7 2,7 2,8",
    "8,7 7,7 6,7 5,7 4,7 3,7 2,7 1,7 1,6 1,5 1,4 1,3 1,2 1,1 1,0",
    "8,7 7,7 7,8",
    "8,7 7,7 6,7 6,6 6,5 6,4 6,3 6,2 6,1 6,0",
    "8,7 7,7 6,7 6,6 6,5 6,4 6,3 6,2 5,2 4,2 3,2 2,2 1,2 0,2",
    "8,7 7,7 6,7 6,6 6,5 6,4 6,3 6,2 6,1 7,1 8,1",
    "1,8 1,7 1,6 1,5 1,4 1,3 1,2 1,1 1,0",
    "1,8 1,7 1,6 1,5 1,4 1,3 1,2 0,2",
    "1,8 1,7 1,6 1,5 1,4 1,3 1,2 1,1 2,1 3,1 4,1 5,1 6,1 7,1 8,1",
    "1,8 1,7 0,7",
    "1,8 1,7 1,6 2,6 3,6 4,6 5,6 6,6 7,6 8,6",
    "1,8 1,7 1,6 2,6 3,6 4,6 5,6 6,6 6,5 6,4 6,3 6,2 6,1 6,0",
    "1,8 1,7 1,6 2,6 3,6 4,6 5,6 6,6 7,6 7,7 7,8",
    "6,8 6,7 6,6 6,5 6,4 6,3 6,2 6,1 6,0",
    "6,8 6,7 6,6 6,5 6,4 6,3 6,2 5,2 4,2 3,2 2,2 1,2 0,2",
    "6,8 6,7 6,6 6,5 6,4 6,3 6,2 6,1 7,1 8,1",
    "6,8 6,7 5,7 4,7 3,7 2,7 1,7 0,7",
    "6,8 6,7 5,7 4,7 3,7 2,7 2,8",
    "6,8 6,7 5,7 4,7 3,7 2,7 1,7 1,6 1,5 1,4 1,3 1,2 1,1 1,0",
    "6,8 6,7 6,6 7,6 8,6",
];
const HARD9_VOCAB: &[i32] = &[
    -1, 36, 37, -1, -1, -1, 54, 55, -1, 0, 38, 39, 3, 4, 5, 56, 57, 8, 9, 40, 41, 12, 13, 14, 58,
    59, 17, -1, 42, 43, -1, -1, -1, 60, 61, -1, -1, 44, 45, -1, -1, -1, 62, 63, -1, -1, 46, 47, -1,
    -1, -1, 64, 65, -1, 18, 48, 49, 21, 22, 23, 66, 67, 26, 27, 50, 51, 30, 31, 32, 68, 69, 35, -1,
    52, 53, -1, -1, -1, 70, 71, -1,
];

fn cfg_with(kind: TjKind, f: impl FnOnce(&mut TjConfig)) -> TjConfig {
    let mut c = TjConfig::preset(kind);
    f(&mut c);
    c.validate().expect("test config is valid");
    c
}

fn cell_of(lay: &TjLayout, r: u32, c: u32) -> u32 {
    r * lay.dim + c
}

/// Put a car in slot (e, i) on `route` at `progress` with `tau` steps in the system.
fn place(tj: &mut TrafficJunction, e: usize, i: usize, route: u32, progress: u32, tau: u32) {
    let n = tj.num_agents();
    let stride = plane_stride(tj.num_envs(), n);
    let cell = tj.layout().route(route)[progress as usize];
    let row = e * n + i;
    let s = tj.state_mut();
    for (field, v) in [
        (car::ACTIVE, 1),
        (car::CELL, cell),
        (car::ROUTE, route),
        (car::PROGRESS, progress),
        (car::TAU, tau),
        (car::LAST_ACT, 0),
    ] {
        s.cars[field * stride + row] = v;
    }
}

fn field(tj: &TrafficJunction, f: usize, e: usize, i: usize) -> u32 {
    let n = tj.num_agents();
    tj.state().cars[f * plane_stride(tj.num_envs(), n) + e * n + i]
}

fn env_val(tj: &TrafficJunction, e: usize, f: usize) -> u32 {
    tj.state().envs[e * env_field::FIELDS + f]
}

/// Step with the given actions; returns (reward, done).
fn step(tj: &mut TrafficJunction, actions: &[u32]) -> (Vec<f32>, Vec<u32>) {
    let mut rew = vec![f32::NAN; tj.num_envs() * tj.num_agents()];
    let mut done = vec![u32::MAX; tj.num_envs()];
    tj.step(actions, &mut rew, &mut done);
    (rew, done)
}

fn observe(tj: &TrafficJunction) -> Vec<f32> {
    let mut obs = vec![f32::NAN; tj.num_envs() * tj.num_agents() * tj.obs_dim()];
    tj.observe(&mut obs);
    obs
}

fn random_actions(rng: &mut rand::rngs::StdRng, n: usize, p_brake: f64) -> Vec<u32> {
    (0..n).map(|_| rng.random_bool(p_brake) as u32).collect()
}

fn parse_route(s: &str) -> Vec<(u32, u32)> {
    s.split(' ')
        .map(|rc| {
            let (r, c) = rc.split_once(',').expect("r,c");
            (r.parse().unwrap(), c.parse().unwrap())
        })
        .collect()
}

#[test]
fn routes_match_ic3net() {
    for (kind, dim, routes, vocab) in [
        (TjKind::Medium, 6, MEDIUM6_ROUTES, MEDIUM6_VOCAB),
        (TjKind::Hard, 9, HARD9_ROUTES, HARD9_VOCAB),
    ] {
        let lay = TjLayout::new(kind, dim);
        assert_eq!(
            lay.npath() as usize,
            routes.len(),
            "{kind:?}: number of routes"
        );
        for (k, want) in routes.iter().enumerate() {
            let got: Vec<(u32, u32)> = lay
                .route(k as u32)
                .iter()
                .map(|&c| lay.row_col(c))
                .collect();
            assert_eq!(got, parse_route(want), "{kind:?} route {k}");
        }
        let want: Vec<u32> = vocab
            .iter()
            .map(|&v| if v < 0 { lay.base } else { v as u32 })
            .collect();
        assert_eq!(lay.cell_vocab, want, "{kind:?}: cell vocabulary");
    }
}

/// FNV-1a (64-bit) of a string: the compact form of the larger IC3Net goldens below.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

#[test]
fn routes_match_ic3net_other_sizes() {
    // FNV-1a of IC3Net's routes and vocabulary (same text format as the goldens above, routes
    // joined by newlines, vocabulary by spaces) for the other grid sides, IC3Net's 14 and 18
    // included. The first two rows re-hash the full goldens, to pin the format.
    for (kind, dim, routes_hash, vocab_hash) in [
        (
            TjKind::Medium,
            6,
            0x9362a772050a5895u64,
            0xb779436d76d7d14du64,
        ),
        (TjKind::Hard, 9, 0x575e41c150c31c1d, 0x78392e303883bb8c),
        (TjKind::Medium, 4, 0x49794b956710e5f5, 0x1cdfb7d2de3fc0b9),
        (TjKind::Medium, 8, 0x16de007507c15415, 0x4c7301123b28a66b),
        (TjKind::Medium, 14, 0x3603f84344b04011, 0xd79026cbedad1309),
        (TjKind::Hard, 12, 0x84b535013e936305, 0x27876a74e742ab3f),
        (TjKind::Hard, 15, 0x2d5573d9364e621d, 0x0734e6d906496e97),
        (TjKind::Hard, 18, 0x7189cc014a872bfd, 0x8daf2655a3516e83),
    ] {
        let lay = TjLayout::new(kind, dim);
        let routes: Vec<String> = (0..lay.npath())
            .map(|k| {
                let cells: Vec<String> = lay
                    .route(k)
                    .iter()
                    .map(|&c| {
                        let (r, c) = lay.row_col(c);
                        format!("{r},{c}")
                    })
                    .collect();
                cells.join(" ")
            })
            .collect();
        let vocab: Vec<String> = lay
            .cell_vocab
            .iter()
            .map(|&v| {
                if v == lay.base {
                    "-1".into()
                } else {
                    v.to_string()
                }
            })
            .collect();
        assert_eq!(
            fnv1a(&routes.join("\n")),
            routes_hash,
            "{kind:?} dim {dim}: routes"
        );
        assert_eq!(
            fnv1a(&vocab.join(" ")),
            vocab_hash,
            "{kind:?} dim {dim}: vocabulary"
        );
    }
}

#[test]
fn layout_sizes_match_design() {
    // DESIGN §6: medium 4 entries × 3 routes, O = 29; hard 8 × 7, O = 77.
    let m = TjLayout::new(TjKind::Medium, 6);
    assert_eq!(
        (m.n_entries, m.routes_per_entry, m.base, m.obs_dim()),
        (4, 3, 24, 29)
    );
    let h = TjLayout::new(TjKind::Hard, 9);
    assert_eq!(
        (h.n_entries, h.routes_per_entry, h.base, h.obs_dim()),
        (8, 7, 72, 77)
    );
    // IC3Net's experiment sizes: medium dim 14 (O = 61), hard dim 18 (O = 149).
    assert_eq!(TjLayout::new(TjKind::Medium, 14).obs_dim(), 61);
    assert_eq!(TjLayout::new(TjKind::Hard, 18).obs_dim(), 149);
}

#[test]
fn routes_are_valid_paths() {
    for (kind, dim) in [
        (TjKind::Medium, 4),
        (TjKind::Medium, 6),
        (TjKind::Medium, 14),
        (TjKind::Hard, 9),
        (TjKind::Hard, 12),
        (TjKind::Hard, 18),
    ] {
        let lay = TjLayout::new(kind, dim);
        let d = dim as i64;
        let want = match kind {
            TjKind::Medium => (4, 3),
            TjKind::Hard => (8, 7),
        };
        assert_eq!(
            (lay.n_entries, lay.routes_per_entry),
            want,
            "{kind:?} {dim}"
        );
        let mut ends = std::collections::BTreeSet::new();
        for k in 0..lay.npath() {
            let cells = lay.route(k);
            let what = format!("{kind:?} dim {dim} route {k}");
            let entry = lay.entry_cells[(k / lay.routes_per_entry) as usize];
            assert_eq!(cells[0], entry, "{what}: starts at its entry point");
            assert!(cells.len() >= 3, "{what}: too short");
            let mut seen = std::collections::HashSet::new();
            for w in cells.windows(2) {
                let (a, b) = (lay.row_col(w[0]), lay.row_col(w[1]));
                let step = (a.0 as i64 - b.0 as i64).abs() + (a.1 as i64 - b.1 as i64).abs();
                assert_eq!(
                    step, 1,
                    "{what}: {a:?} → {b:?} is not a move to an adjacent cell"
                );
            }
            for &c in cells {
                assert!(
                    lay.is_road(c),
                    "{what}: cell {:?} is off the road",
                    lay.row_col(c)
                );
                assert!(seen.insert(c), "{what}: visits {:?} twice", lay.row_col(c));
            }
            // Ends at an exit: a boundary cell, and the last move points out of the grid.
            let (l, p) = (cells[cells.len() - 1], cells[cells.len() - 2]);
            let ((lr, lc), (pr, pc)) = (lay.row_col(l), lay.row_col(p));
            let (nr, nc) = (2 * lr as i64 - pr as i64, 2 * lc as i64 - pc as i64);
            assert!(
                !(0..d).contains(&nr) || !(0..d).contains(&nc),
                "{what}: ends at {:?}, which does not lead out of the grid",
                (lr, lc)
            );
            assert!(
                !lay.entry_cells.contains(&l),
                "{what}: ends on an entry point"
            );
            ends.insert(l);
            // Every junction cell visited is a junction; the route leaves every junction.
            assert!(!lay.junction[l as usize], "{what}: ends inside a junction");
        }
        // Every exit is reachable and the exits are as many as the entries.
        assert_eq!(ends.len() as u32, lay.n_entries, "{kind:?} {dim}: exits");
    }
}

#[test]
fn config_files_and_errors() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let load = |p: &str| {
        let text = std::fs::read_to_string(root.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
        let doc: toml::Table = toml::from_str(&text).unwrap_or_else(|e| panic!("{p}: {e}"));
        let env = doc["env"].as_table().expect("[env] table").clone();
        TjConfig::from_toml_table(&env).unwrap_or_else(|e| panic!("{p}: {e:#}"))
    };
    assert_eq!(load("configs/tj_medium.toml"), TjConfig::medium());
    assert_eq!(load("configs/tj_hard.toml"), TjConfig::hard());
    let smoke = load("configs/smoke/tj_medium.toml");
    assert_eq!(smoke.kind, TjKind::Medium);
    assert!(smoke.episode_len < TjConfig::medium().episode_len);

    let parse = |s: &str| {
        let t: toml::Table = toml::from_str(s).unwrap();
        TjConfig::from_toml_table(&t).map_err(|e| format!("{e:#}"))
    };
    let c = parse("kind = \"tj_hard\"\np_arrive = 0.05\ncrash_penalty = -10.0").unwrap();
    assert_eq!((c.p_arrive, c.crash_penalty, c.max_cars), (0.05, -10.0, 20));
    let c = parse("kind = \"tj_medium\"\ncomm_range = inf").unwrap();
    assert!(c.comm_range.is_infinite());
    for (text, key) in [
        ("kind = \"tj_medium\"\nvision = 1", "vision"),
        ("kind = \"tj_medium\"\np_arrive = 1.5", "p_arrive"),
        ("kind = \"tj_medium\"\ndim = 7", "dim"),
        ("kind = \"tj_hard\"\ndim = 10", "dim"),
        ("kind = \"tj_medium\"\nmax_cars = 0", "max_cars"),
        ("kind = \"tj_medium\"\nmax_cars = 256", "max_cars"),
        ("kind = \"tj_medium\"\nepisode_len = 0", "episode_len"),
        ("kind = \"tj_medium\"\ncomm_range = -1.0", "comm_range"),
        ("kind = \"tj_medium\"\ncrash_penalty = nan", "crash_penalty"),
        ("kind = \"tj_medium\"\ntime_penalty = inf", "time_penalty"),
        ("kind = \"tj_easy\"", "kind"),
        ("p_arrive = 0.1", "kind"),
    ] {
        let err = parse(text).expect_err(text);
        assert!(
            err.contains(key),
            "error for {text:?} does not name `{key}`: {err}"
        );
    }
}

/// Medium, no arrivals (cars placed by hand), one env.
fn medium_empty() -> TrafficJunction {
    TrafficJunction::new(&cfg_with(TjKind::Medium, |c| c.p_arrive = 0.0), 1, 5)
}

#[test]
fn crossing_that_must_collide() {
    // Route 0 (TOP, straight) passes (1,2) → (2,2); route 9 (RIGHT, straight) passes
    // (2,3) → (2,2): both enter junction cell (2,2) in the same step.
    let mut tj = medium_empty();
    let n = tj.num_agents();
    place(&mut tj, 0, 0, 0, 1, 3);
    place(&mut tj, 0, 4, 9, 2, 5);
    let (rew, done) = step(&mut tj, &vec![0; n]);
    let junction = cell_of(tj.layout(), 2, 2);
    assert_eq!(field(&tj, car::CELL, 0, 0), junction);
    assert_eq!(field(&tj, car::CELL, 0, 4), junction);
    assert_eq!(rew[0], -0.01f32 * 4.0 + -20.0, "car 0: τ = 4 and the crash");
    assert_eq!(rew[4], -0.01f32 * 6.0 + -20.0, "car 4: τ = 6 and the crash");
    assert!(rew
        .iter()
        .enumerate()
        .all(|(i, &r)| i == 0 || i == 4 || r == 0.0));
    assert_eq!(done, [0]);
    assert_eq!(env_val(&tj, 0, env_field::COLLIDED), 1);
    assert_eq!(env_val(&tj, 0, env_field::EP_COLLISIONS), 2);
    // Both see the other in their cell (car-count channel 2).
    let obs = observe(&tj);
    let o = tj.obs_dim();
    let ch = 2 + tj.layout().car_class() as usize;
    assert_eq!((obs[ch], obs[4 * o + ch]), (2.0, 2.0));
    // The pair keeps colliding while both stay; a brake by one and a gas by the other parts them.
    let mut a = vec![0; n];
    a[4] = 1;
    let (rew, _) = step(&mut tj, &a);
    assert_eq!((rew[0], rew[4]), (-0.01f32 * 5.0, -0.01f32 * 7.0));
    assert_eq!(field(&tj, car::LAST_ACT, 0, 4), 1);
    assert_eq!(env_val(&tj, 0, env_field::EP_COLLISIONS), 2);
    // Crossing paths at different times: route 6 (LEFT, straight) enters (3,2) right after
    // route 0 left it.
    let mut tj = medium_empty();
    place(&mut tj, 0, 1, 0, 2, 0); // (2,2)
    place(&mut tj, 0, 2, 6, 1, 0); // (3,1)
    let (rew, _) = step(&mut tj, &vec![0; n]);
    assert_eq!(
        (rew[1], rew[2]),
        (-0.01f32 + -20.0, -0.01f32 + -20.0),
        "both enter (3,2)"
    );
}

#[test]
fn crossing_that_must_not_collide() {
    let mut tj = medium_empty();
    let n = tj.num_agents();
    // Same approach as the colliding case, but car 4 brakes before the junction.
    place(&mut tj, 0, 0, 0, 1, 3);
    place(&mut tj, 0, 4, 9, 2, 5);
    let mut a = vec![0; n];
    a[4] = 1;
    let (rew, _) = step(&mut tj, &a);
    assert_eq!((rew[0], rew[4]), (-0.01f32 * 4.0, -0.01f32 * 6.0));
    assert_eq!(env_val(&tj, 0, env_field::COLLIDED), 0);
    // Route 6 enters (3,2) in the step route 0 moves on from it to (4,2).
    let mut tj = medium_empty();
    place(&mut tj, 0, 1, 0, 3, 0); // (3,2)
    place(&mut tj, 0, 2, 6, 1, 0); // (3,1)
    let (rew, _) = step(&mut tj, &vec![0; n]);
    let lay = tj.layout();
    assert_eq!(field(&tj, car::CELL, 0, 1), cell_of(lay, 4, 2));
    assert_eq!(field(&tj, car::CELL, 0, 2), cell_of(lay, 3, 2));
    assert_eq!((rew[1], rew[2]), (-0.01, -0.01));
    // Head to head on the two lanes of one road (routes 0 and 3 pass each other) never collide.
    let mut tj = medium_empty();
    place(&mut tj, 0, 0, 0, 0, 0);
    place(&mut tj, 0, 1, 3, 0, 0);
    for _ in 0..5 {
        let (rew, _) = step(&mut tj, &vec![0; n]);
        assert!(rew.iter().all(|&r| r > -1.0));
    }
    assert_eq!(env_val(&tj, 0, env_field::COLLIDED), 0);
}

#[test]
fn episode_without_collision_is_success() {
    let mut tj = medium_empty();
    let n = tj.num_agents();
    let len = tj.config().episode_len;
    place(&mut tj, 0, 3, 2, 0, 0);
    place(&mut tj, 0, 7, 5, 0, 0);
    for t in 0..len {
        let (_, done) = step(&mut tj, &vec![0; n]);
        assert_eq!(done[0], (t + 1 == len) as u32, "step {t}");
    }
    let s = tj.stats();
    assert_eq!(
        (s.episodes, s.successes, s.collisions, s.completions),
        (1, 1, 0, 2)
    );
    assert_eq!(s.success_rate(), 1.0);
    // After the reset: fresh episode, empty, all observations zero.
    assert_eq!(env_val(&tj, 0, env_field::STEP), 0);
    assert_eq!(env_val(&tj, 0, env_field::EPISODE), 1);
    assert!(tj.active().iter().all(|&a| a == 0));
    assert!(observe(&tj).iter().all(|&v| v == 0.0));
    // A second episode with a collision is a failure; its collisions are recorded at its end.
    place(&mut tj, 0, 0, 0, 1, 0);
    place(&mut tj, 0, 1, 9, 2, 0);
    for _ in 0..len {
        step(&mut tj, &vec![0; n]);
    }
    let s = tj.stats();
    assert_eq!((s.episodes, s.successes, s.collisions), (2, 1, 2));
    assert_eq!(s.steps, 2 * len as u64);
    // One car at a time can never collide: every episode succeeds, whatever the actions.
    let cfg = cfg_with(TjKind::Hard, |c| {
        c.max_cars = 1;
        c.p_arrive = 0.7;
    });
    let mut tj = TrafficJunction::new(&cfg, 9, 77);
    let mut rng = rng(3);
    for _ in 0..3 * cfg.episode_len {
        let a = random_actions(&mut rng, 9, 0.3);
        step(&mut tj, &a);
    }
    let s = tj.stats();
    assert_eq!((s.episodes, s.successes, s.collisions), (27, 27, 0));
    assert!(s.arrivals > 27 && s.completions > 0);
}

#[test]
fn completed_route_leaves_and_frees_its_slot() {
    // No arrivals: the car on route 1 (TOP, right: 5 cells) leaves on the 5th gas.
    let mut tj = medium_empty();
    let n = tj.num_agents();
    place(&mut tj, 0, 2, 1, 0, 0);
    for k in 1..5 {
        let (rew, _) = step(&mut tj, &vec![0; n]);
        assert_eq!(field(&tj, car::PROGRESS, 0, 2), k);
        assert_eq!(rew[2], -0.01 * k as f32);
    }
    assert_eq!(
        field(&tj, car::CELL, 0, 2),
        cell_of(tj.layout(), 2, 0),
        "at the exit"
    );
    let (rew, _) = step(&mut tj, &vec![0; n]);
    assert_eq!(rew[2], 0.0, "a car that left gets no reward");
    for f in 0..car::FIELDS {
        assert_eq!(field(&tj, f, 0, 2), 0, "field {f} of the freed slot");
    }
    assert_eq!(&tj.pos()[4..6], &[0.0, 0.0]);
    assert_eq!(env_val(&tj, 0, env_field::COMPLETIONS), 1);
    assert!(observe(&tj).iter().all(|&v| v == 0.0));

    // One slot, arrivals certain: entry 0 (TOP) fills it at step 0; the car leaves after
    // len(route) gas steps and a new car takes the slot in that same step.
    let cfg = cfg_with(TjKind::Medium, |c| {
        c.max_cars = 1;
        c.p_arrive = 1.0;
    });
    let mut tj = TrafficJunction::new(&cfg, 1, 11);
    let top = cell_of(tj.layout(), 0, 2);
    let mut left_at = Vec::new();
    for t in 0..40u32 {
        let before = tj.stats().completions;
        let (rew, _) = step(&mut tj, &[0]);
        assert_eq!(
            field(&tj, car::ACTIVE, 0, 0),
            1,
            "step {t}: the slot is never empty"
        );
        if tj.stats().completions > before {
            left_at.push(t);
            assert_eq!(field(&tj, car::PROGRESS, 0, 0), 0);
            assert_eq!(field(&tj, car::TAU, 0, 0), 0);
            assert_eq!(field(&tj, car::CELL, 0, 0), top);
            assert_eq!(rew[0], 0.0);
        }
    }
    assert_eq!(tj.stats().arrivals, 1 + left_at.len() as u64);
    assert!(left_at.len() >= 5, "cars left at {left_at:?}");
}

#[test]
fn arrival_statistics() {
    // Cap not binding (N = 20 slots, cars driving through): arrivals ~ Binomial(entry-steps, p).
    // One long episode, so that every arrival is seen in the state after its step.
    let (envs, steps) = (200usize, 300u32);
    let cfg = cfg_with(TjKind::Medium, |c| {
        c.max_cars = 20;
        c.episode_len = 1000;
    });
    let mut tj = TrafficJunction::new(&cfg, envs, 2024);
    let (n, lay) = (tj.num_agents(), tj.layout().clone());
    let mut per_route = vec![0u64; lay.npath() as usize];
    let mut per_slot = vec![0u64; n];
    let stride = plane_stride(envs, n);
    let actions = vec![0; envs * n];
    let mut max_active = 0;
    for _ in 0..steps {
        step(&mut tj, &actions);
        let cars = &tj.state().cars;
        for row in 0..envs * n {
            let active = cars[car::ACTIVE * stride + row] == 1;
            if active && cars[car::TAU * stride + row] == 0 {
                per_route[cars[car::ROUTE * stride + row] as usize] += 1;
                per_slot[row % n] += 1;
            }
        }
        for e in 0..envs {
            max_active = max_active.max(tj.active()[e * n..(e + 1) * n].iter().sum::<u32>());
        }
    }
    let trials = (envs as u64 * steps as u64 * lay.n_entries as u64) as f64;
    let p = cfg.p_arrive as f64;
    let arrivals = tj.stats().arrivals as f64;
    assert!(
        max_active < n as u32,
        "the cap was reached: not a pure rate test"
    );
    let sd = (trials * p * (1.0 - p)).sqrt();
    assert!(
        (arrivals - trials * p).abs() < 5.0 * sd,
        "arrivals {arrivals} vs expected {} ± {sd}",
        trials * p
    );
    assert_eq!(per_route.iter().sum::<u64>() as f64, arrivals);
    for (what, counts) in [("route", &per_route), ("slot", &per_slot)] {
        let q = 1.0 / counts.len() as f64;
        let sd = (arrivals * q * (1.0 - q)).sqrt();
        for (k, &c) in counts.iter().enumerate() {
            assert!(
                (c as f64 - arrivals * q).abs() < 5.0 * sd,
                "{what} {k}: {c} arrivals vs {} ± {sd}",
                arrivals * q
            );
        }
    }
    // The cap: 3 slots, arrivals certain, everybody brakes. Entries 0, 1, 2 fill the slots at
    // step 0 (and collide with nobody); nothing enters after.
    let cfg = cfg_with(TjKind::Medium, |c| {
        c.max_cars = 3;
        c.p_arrive = 1.0;
    });
    let mut tj = TrafficJunction::new(&cfg, 4, 1);
    for _ in 0..10 {
        step(&mut tj, &[1; 12]);
        assert!(tj.active().iter().all(|&a| a == 1));
    }
    assert_eq!(tj.stats().arrivals, 12);
    let mut entries: Vec<u32> = tj.route()[..3].iter().map(|r| r / 3).collect();
    entries.sort();
    assert_eq!(entries, [0, 1, 2]);
}

/// Step `a` and `b` (same config and seed) with the same random actions and compare all.
fn run_batch_vs_singles(cfg: &TjConfig, envs: usize, steps: u32) {
    let mut batch = TrafficJunction::new(cfg, envs, 99);
    let mut singles: Vec<_> = (0..envs)
        .map(|e| TrafficJunction::with_first_env(cfg, e as u32, 1, 99))
        .collect();
    let (n, o) = (batch.num_agents(), batch.obs_dim());
    let mut rng = rng(12);
    for t in 0..steps {
        let a = random_actions(&mut rng, envs * n, 0.4);
        let (rew, done) = step(&mut batch, &a);
        let obs = observe(&batch);
        for (e, s) in singles.iter_mut().enumerate() {
            let (r1, d1) = step(s, &a[e * n..(e + 1) * n]);
            assert_eq!(&rew[e * n..(e + 1) * n], &r1[..], "reward env {e} step {t}");
            assert_eq!(done[e], d1[0], "done env {e} step {t}");
            assert_eq!(
                &obs[e * n * o..(e + 1) * n * o],
                &observe(s)[..],
                "obs {e} {t}"
            );
            assert_eq!(
                &batch.state().envs[e * env_field::FIELDS..(e + 1) * env_field::FIELDS],
                &s.state().envs[..],
                "env fields {e} {t}"
            );
            assert_eq!(
                &batch.pos()[e * 2 * n..(e + 1) * 2 * n],
                s.pos(),
                "pos {e} {t}"
            );
            for f in 0..car::FIELDS {
                let sb = plane_stride(envs, n);
                assert_eq!(
                    &batch.state().cars[f * sb + e * n..f * sb + (e + 1) * n],
                    &s.state().cars[f * plane_stride(1, n)..][..n],
                    "car field {f} env {e} step {t}"
                );
            }
        }
    }
    assert!(batch.stats().episodes >= envs as u64);
}

#[test]
fn vectorised_matches_one_env_at_a_time() {
    // 70 envs: two rayon chunks of the batch, the second partial.
    run_batch_vs_singles(&cfg_with(TjKind::Medium, |c| c.p_arrive = 0.4), 70, 130);
    run_batch_vs_singles(&cfg_with(TjKind::Hard, |c| c.p_arrive = 0.3), 13, 170);
}

#[test]
fn thread_count_does_not_change_episodes() {
    let cfg = cfg_with(TjKind::Hard, |c| c.p_arrive = 0.3);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut tj = TrafficJunction::new(&cfg, 150, 4);
            let mut rng = rng(8);
            let mut log = Vec::new();
            for _ in 0..100 {
                let a = random_actions(&mut rng, 150 * 20, 0.3);
                let (rew, done) = step(&mut tj, &a);
                log.push((rew, done, observe(&tj)));
            }
            (log, tj.state().clone())
        })
    };
    assert!(run(1) == run(3), "1 thread and 3 threads differ");
}

#[test]
fn observation_hand_worked() {
    let mut tj = medium_empty();
    let (n, o) = (tj.num_agents(), tj.obs_dim());
    place(&mut tj, 0, 1, 7, 3, 2); // LEFT, right turn: (3,0) (3,1) (3,2) (4,2) (5,2): at (4,2)
    let mut a = vec![0; n];
    a[1] = 1;
    step(&mut tj, &a); // brakes: last action 1
    let obs = observe(&tj);
    let mut want = vec![0.0f32; n * o];
    want[o] = 1.0; // last action brake
    want[o + 1] = 7.0 / 11.0; // route 7 of 12
    let v = tj.layout().cell_vocab[cell_of(tj.layout(), 4, 2) as usize];
    assert_eq!(v, 20, "IC3Net numbers (4,2) as 12 + 2·4 + 0");
    want[o + 2 + v as usize] = 1.0;
    want[o + 2 + 26] = 1.0; // CAR_CLASS = BASE + 2 = 26: one car here
    assert_eq!(obs, want);
    assert_eq!(&tj.pos()[2..4], &[4.0, 2.0]);
}

/// GPU vs CPU: same seed, same random actions, `steps` steps; state (integers), pos, obs,
/// reward and done must be equal exactly at every step.
fn gpu_matches_cpu(name: &str, cfg: &TjConfig, envs: usize, steps: u32) {
    let Some(g) = gpu(name) else { return };
    let mut cpu = TrafficJunction::new(cfg, envs, 31337);
    let dev = TjGpu::new(&g, cfg, envs, 31337);
    let (n, o) = (cpu.num_agents(), cpu.obs_dim());
    let actions = g.zeros(envs * n, "actions");
    let reward = g.zeros(envs * n, "reward");
    let done = g.zeros(envs, "done");
    let obs = g.zeros(envs * n * o, "obs");
    let mut rng = rng(5);
    let dims = [("env", envs), ("car", n), ("ch", o)];
    for t in 0..steps {
        let a = random_actions(&mut rng, envs * n, 0.35);
        let (rew, dn) = step(&mut cpu, &a);
        g.write(&actions, &a);
        dev.step(&g, &actions, &reward, &done);
        dev.observe(&g, &obs);
        let st = dev.read_state(&g);
        assert_equal_u32(
            &format!("{name} cars step {t}"),
            &st.cars,
            &cpu.state().cars,
            &[],
        );
        assert_equal_u32(
            &format!("{name} envs step {t}"),
            &st.envs,
            &cpu.state().envs,
            &[],
        );
        assert_equal_u32(
            &format!("{name} done step {t}"),
            &g.read_u32(&done),
            &dn,
            &[],
        );
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        assert_equal_u32(
            &format!("{name} pos step {t}"),
            &bits(&st.pos),
            &bits(cpu.pos()),
            &[],
        );
        assert_equal_u32(
            &format!("{name} reward step {t}"),
            &bits(&g.read(&reward)),
            &bits(&rew),
            &dims[..2],
        );
        assert_equal_u32(
            &format!("{name} obs step {t}"),
            &bits(&g.read(&obs)),
            &bits(&observe(&cpu)),
            &dims,
        );
    }
    let s = cpu.stats();
    eprintln!("{name}: {s:?}");
    assert!(s.episodes >= 2 * envs as u64, "{name}: resets exercised");
    assert!(
        s.collisions > 0 && s.completions > 0,
        "{name}: collisions and exits exercised"
    );
    assert_eq!(dev.read_stats(&g), s);
}

#[test]
fn step_matches_cpu_medium() {
    gpu_matches_cpu("tj_medium", &TjConfig::medium(), 37, 200);
    // Sparse traffic: some episodes succeed (the success count on the device).
    gpu_matches_cpu(
        "tj_medium_sparse",
        &cfg_with(TjKind::Medium, |c| c.p_arrive = 0.02),
        53,
        200,
    );
}

#[test]
fn step_matches_cpu_hard() {
    gpu_matches_cpu("tj_hard", &TjConfig::hard(), 37, 200);
    // Busier: arrivals at 0.6 keep all 20 slots in use (the cap and slot reuse on the device).
    gpu_matches_cpu(
        "tj_hard_busy",
        &cfg_with(TjKind::Hard, |c| c.p_arrive = 0.6),
        67,
        200,
    );
}

/// By hand, release mode: `cargo test --release --test env_tj -- --ignored --nocapture`.
#[test]
#[ignore]
fn tj_hard_cpu_throughput() {
    let envs = 4096;
    let cfg = TjConfig::hard();
    let mut tj = TrafficJunction::new(&cfg, envs, 1);
    let (n, o) = (tj.num_agents(), tj.obs_dim());
    let mut rng = rng(1);
    let acts: Vec<Vec<u32>> = (0..16)
        .map(|_| random_actions(&mut rng, envs * n, 0.3))
        .collect();
    let mut rew = vec![0.0; envs * n];
    let mut done = vec![0; envs];
    let mut obs = vec![0.0; envs * n * o];
    for a in &acts {
        tj.step(a, &mut rew, &mut done);
    }
    for with_obs in [false, true] {
        let t0 = std::time::Instant::now();
        let mut steps = 0u64;
        while t0.elapsed().as_secs_f64() < 3.0 {
            for a in &acts {
                tj.step(a, &mut rew, &mut done);
                if with_obs {
                    tj.observe(&mut obs);
                }
            }
            steps += acts.len() as u64;
        }
        let secs = t0.elapsed().as_secs_f64();
        eprintln!(
            "tj_hard E={envs} {}: {:.0} env-steps/s ({:.0} agent-steps/s), {} threads",
            if with_obs { "step+observe" } else { "step" },
            steps as f64 * envs as f64 / secs,
            steps as f64 * (envs * n) as f64 / secs,
            rayon::current_num_threads()
        );
    }
}

/// The centralized planner's moves never bring two cars into one cell: after each step every
/// shared cell holds a car that arrived in that step, or two cars that already shared it before
/// the step and both braked (could not part). Checked on DESIGN's medium and hard at p 0.2 over
/// one episode three times the usual length (every step but the last, after which the envs
/// reset) of awkward batch sizes; arrivals onto waiting cars do happen there (the check is not
/// vacuous), and the same envs on always-gas collide by their own moves.
#[test]
fn planner_moves_never_collide() {
    use ac2c_gpu::env::traffic_junction::planner::planner_actions;
    for (kind, e) in [(TjKind::Medium, 37usize), (TjKind::Hard, 13)] {
        let cfg = cfg_with(kind, |c| c.episode_len *= 3);
        let n = cfg.max_cars as usize;
        // Cars sharing a cell after the step that arrived earlier and did not share it before.
        let own_collisions = |plan: bool| {
            let mut tj = TrafficJunction::new(&cfg, e, 5);
            let (mut own, mut arrival, mut brakes) = (0usize, 0usize, 0usize);
            let mut actions = vec![0u32; e * n];
            for _ in 0..cfg.episode_len {
                if plan {
                    planner_actions(tj.layout(), &tj.state().cars, e, n, &mut actions);
                }
                brakes += actions.iter().filter(|&&a| a != 0).count();
                let cell_before: Vec<Vec<Option<u32>>> = (0..e)
                    .map(|ei| {
                        (0..n)
                            .map(|i| {
                                (field(&tj, car::ACTIVE, ei, i) != 0)
                                    .then(|| field(&tj, car::CELL, ei, i))
                            })
                            .collect()
                    })
                    .collect();
                step(&mut tj, &actions);
                if env_val(&tj, 0, env_field::STEP) == 0 {
                    continue; // the envs reset: the end state is gone
                }
                for (ei, before) in cell_before.iter().enumerate() {
                    for i in 0..n {
                        for j in i + 1..n {
                            let both = field(&tj, car::ACTIVE, ei, i) != 0
                                && field(&tj, car::ACTIVE, ei, j) != 0;
                            if !both || field(&tj, car::CELL, ei, i) != field(&tj, car::CELL, ei, j)
                            {
                                continue;
                            }
                            let arrived = field(&tj, car::TAU, ei, i) == 0
                                || field(&tj, car::TAU, ei, j) == 0;
                            let stayed = actions[ei * n + i] != 0 && actions[ei * n + j] != 0;
                            let shared_before =
                                stayed && before[i].is_some() && before[i] == before[j];
                            if arrived {
                                arrival += 1;
                            } else if !shared_before {
                                own += 1;
                            }
                        }
                    }
                }
            }
            (own, arrival, brakes)
        };
        let (own, arrival, brakes) = own_collisions(true);
        assert_eq!(own, 0, "{kind:?}: the planner moved cars into one cell");
        assert!(
            arrival > 0 && brakes > 0,
            "{kind:?}: arrivals {arrival}, brakes {brakes}"
        );
        let (gas_own, _, _) = own_collisions(false);
        assert!(
            gas_own > 0,
            "{kind:?}: always-gas never collided by its moves"
        );
    }
}
