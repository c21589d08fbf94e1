//! A centralized greedy planner for Traffic Junction: a scripted reference policy that sees every
//! car of an env (cell, route, progress, time in the system) and chooses gas or brake for all of
//! them at once so that no two cars end the move in one cell. It is not an upper bound on what a
//! learned policy can reach (it does not foresee arrivals, and its greedy reservation can lock a
//! junction), but it calibrates a setting: what full information and a simple rule get there
//! (`ac2c-gpu eval --config C --planner`, README "How hard each TJ setting is").
//!
//! The rule, per env: every active car starts on gas; cars are ranked oldest first (larger τ,
//! then the lower slot); a car on gas brakes when the cell it would move into is where another
//! car ends the move, a car that brakes there or one ranked above it moving there. Braking only
//! ever turns gas into brake, so the passes repeat until nothing changes (at most N + 1 passes). A
//! car that leaves the grid ends nowhere, and two cars already sharing a cell stay together only
//! where both must brake. So the cars' moves never bring two of them into one cell: every
//! collision under the planner is an arrival landing on an occupied entry cell (or two cars that
//! shared a cell before the step and could not part), which `planner_moves_never_collide` in
//! kernels-tests/env_tj.rs checks.

use super::{car, plane_stride, TjLayout};

/// Gas (0) or brake (1) for every slot of `num_envs` envs of `n` slots: `actions` [E, N] from
/// `cars` (the [`super::TjState::cars`] planes, `plane_stride(E, N)` words apart). Empty slots get
/// 0 (the env ignores them).
pub fn planner_actions(
    lay: &TjLayout,
    cars: &[u32],
    num_envs: usize,
    n: usize,
    actions: &mut [u32],
) {
    let stride = plane_stride(num_envs, n);
    assert_eq!(
        cars.len(),
        car::FIELDS * stride,
        "planner_actions: cars must be [{}, {stride}] for E = {num_envs}, N = {n}",
        car::FIELDS
    );
    assert_eq!(
        actions.len(),
        num_envs * n,
        "planner_actions: actions [E, N]"
    );
    let mut order = Vec::with_capacity(n);
    let mut gas = vec![true; n];
    // Each slot's cell now and the cell it reaches on gas (None: it leaves the grid).
    let mut cells = vec![(0u32, None::<u32>); n];
    for e in 0..num_envs {
        let field = |f: usize, i: usize| cars[f * stride + e * n + i];
        order.clear();
        order.extend((0..n).filter(|&i| field(car::ACTIVE, i) != 0));
        order.sort_by_key(|&i| (std::cmp::Reverse(field(car::TAU, i)), i));
        for &i in &order {
            let route = lay.route(field(car::ROUTE, i));
            let ahead = route.get(field(car::PROGRESS, i) as usize + 1).copied();
            cells[i] = (field(car::CELL, i), ahead);
        }
        gas.fill(true);
        let ends = |i: usize, gas: &[bool]| if gas[i] { cells[i].1 } else { Some(cells[i].0) };
        loop {
            let mut changed = false;
            for (rank, &i) in order.iter().enumerate() {
                let Some(target) = cells[i].1.filter(|_| gas[i]) else {
                    continue;
                };
                let blocked = order.iter().enumerate().any(|(r, &j)| {
                    j != i && ends(j, &gas) == Some(target) && (!gas[j] || r < rank)
                });
                if blocked {
                    gas[i] = false;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        for i in 0..n {
            actions[e * n + i] = u32::from(!gas[i] && field(car::ACTIVE, i) != 0);
        }
    }
}
