//! The checks of `shared/design/jobs.md` §12 (each its own test, named after it), and the
//! spec's other "must"s. Every expected value is worked out by hand from the spec; the
//! comments show how. Action shorthands: S stay, XM x-, XP x+, YM y-, YP y+.

use fairgne_jobs::rng::SplitMix64;
use fairgne_jobs::signals::{cv, jain_index};
use fairgne_jobs::{
    Cell, EpisodeMetrics, Jobs, JobsError, N_ACTIONS, N_AGENTS, Scenario, StepOutcome, action,
};

const S: usize = action::STAY;
const XM: usize = action::X_MINUS;
const XP: usize = action::X_PLUS;
const YM: usize = action::Y_MINUS;
const YP: usize = action::Y_PLUS;

fn c(x: u8, y: u8) -> Cell {
    Cell::new(x, y)
}

fn layout(resource: Cell, positions: [Cell; N_AGENTS]) -> Jobs {
    Jobs::with_layout(Scenario::default(), resource, positions)
        .unwrap()
        .0
}

fn step(env: &mut Jobs, a: [usize; N_AGENTS]) -> StepOutcome {
    env.step(&a).unwrap()
}

fn cells(p: &[(u8, u8); N_AGENTS]) -> [Cell; N_AGENTS] {
    p.map(|(x, y)| c(x, y))
}

// ---- §12.1: the test vectors of §2 --------------------------------------------------

#[test]
fn check_1_splitmix64_vectors() {
    let mut g = SplitMix64::new(0);
    let first: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
    assert_eq!(
        first,
        [
            0xE220_A839_7B1D_CDAF,
            0x6E78_9E6A_A1B9_65F4,
            0x06C4_5D18_8009_454F
        ]
    );
    let mut g = SplitMix64::new(1_234_567);
    let first: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
    assert_eq!(
        first,
        [
            6457827717110365317,
            3203168211198807973,
            9817491932198370423
        ]
    );
}

/// The draws of a reset: `below(3)` twice for R, then `below(25)` `n` times.
fn draws(seed: u64, n: usize) -> (u64, u64, Vec<u64>) {
    let mut g = SplitMix64::new(seed);
    let (rx, ry) = (g.below(3), g.below(3));
    (rx, ry, (0..n).map(|_| g.below(25)).collect())
}

fn assert_layout(seed: u64, resource: (u8, u8), agents: [(u8, u8); N_AGENTS]) {
    let mut env = Jobs::new(Scenario::default()).unwrap();
    let out = env.reset(seed);
    assert_eq!(out.resource, c(resource.0, resource.1), "seed {seed}");
    assert_eq!(out.positions, cells(&agents), "seed {seed}");
    assert_eq!((out.t, out.workloads), (0, [0; N_AGENTS]));
}

#[test]
fn check_1_layout_seed_0() {
    assert_eq!(draws(0, 4), (1, 0, vec![4, 19, 22, 15]));
    // 4 → (0,4), 19 → (3,4), 22 → (4,2), 15 → (3,0).
    assert_layout(0, (2, 1), [(0, 4), (3, 4), (4, 2), (3, 0)]);
}

#[test]
fn check_1_layout_seed_5_rejects_held_cells() {
    // The second 11 (agent 3's first try) and the second 9 (its second) are held.
    assert_eq!(draws(5, 6).2, vec![13, 9, 11, 11, 9, 15]);
    assert_layout(5, (3, 2), [(2, 3), (1, 4), (2, 1), (3, 0)]);
}

#[test]
fn check_1_layout_seed_11_agent_on_the_resource() {
    assert_layout(11, (1, 2), [(2, 4), (1, 0), (2, 3), (1, 2)]);
    let out = Jobs::new(Scenario::default()).unwrap().reset(11);
    // It occupies R at reset but earns nothing there until it stays for a step (§5).
    assert_eq!(out.occupant, Some(3));
    assert_eq!((out.rewards, out.team_reward), ([0.0; N_AGENTS], 0.0));
}

#[test]
fn check_1_layout_seed_max() {
    assert_layout(u64::MAX, (3, 1), [(0, 1), (3, 2), (1, 1), (0, 0)]);
}

// ---- §12.2 – §12.6: movement ----------------------------------------------------------

#[test]
fn check_2_contest_lowest_index_wins() {
    // Agents 2 and 3 are far away and stay; R elsewhere.
    let mut env = layout(c(1, 1), cells(&[(1, 2), (3, 2), (0, 4), (4, 0)]));
    let o = step(&mut env, [XP, XM, S, S]);
    assert_eq!(o.positions[..2], [c(2, 2), c(3, 2)]);
    assert_eq!(o.moved, [true, false, false, false]);

    // The same contest, agent 0 staying: agent 1 enters.
    let mut env = layout(c(1, 1), cells(&[(1, 2), (3, 2), (0, 4), (4, 0)]));
    let o = step(&mut env, [S, XM, S, S]);
    assert_eq!(o.positions[..2], [c(1, 2), c(2, 2)]);
    assert_eq!(o.moved, [false, true, false, false]);
}

#[test]
fn check_3_following_is_blocked_in_either_order() {
    // Agent 0 ahead: it moves, agent 1 may not enter the cell it left.
    let mut env = layout(c(1, 1), cells(&[(2, 2), (1, 2), (0, 4), (4, 0)]));
    let o = step(&mut env, [XP, XP, S, S]);
    assert_eq!(o.positions[..2], [c(3, 2), c(1, 2)]);
    assert_eq!(o.moved, [true, false, false, false]);

    // Indices exchanged: agent 0 behind is blocked by agent 1's start cell; agent 1 moves.
    let mut env = layout(c(1, 1), cells(&[(1, 2), (2, 2), (0, 4), (4, 0)]));
    let o = step(&mut env, [XP, XP, S, S]);
    assert_eq!(o.positions[..2], [c(1, 2), c(3, 2)]);
    assert_eq!(o.moved, [false, true, false, false]);
}

#[test]
fn check_4_swap_is_blocked() {
    let mut env = layout(c(1, 1), cells(&[(1, 2), (2, 2), (0, 4), (4, 0)]));
    let o = step(&mut env, [XP, XM, S, S]);
    assert_eq!(o.positions[..2], [c(1, 2), c(2, 2)]);
    assert_eq!(o.moved, [false; N_AGENTS]);
}

#[test]
fn check_5_walls_in_the_four_corners() {
    let corners = cells(&[(0, 0), (4, 0), (0, 4), (4, 4)]);
    // Each corner's two outward moves: (0,0) x-/y-, (4,0) x+/y-, (0,4) x-/y+, (4,4) x+/y+.
    for a in [[XM, XP, XM, XP], [YM, YM, YP, YP]] {
        let mut env = layout(c(2, 2), corners);
        let o = step(&mut env, a);
        assert_eq!(o.positions, corners, "actions {a:?}");
        assert_eq!(o.moved, [false; N_AGENTS]);
        // The masks say so before the step, too.
        for (i, &ai) in a.iter().enumerate() {
            assert!(!o.avail[i][ai], "agent {i} action {ai}");
        }
    }
}

#[test]
fn check_6_handover_costs_an_idle_step() {
    let mut env = layout(c(2, 2), cells(&[(2, 2), (2, 3), (0, 0), (4, 4)]));
    // Agent 0 on R leaves x-; agent 1 below aims y- at R, which stays blocked this step.
    let o = step(&mut env, [XM, YM, S, S]);
    assert_eq!(o.positions[..2], [c(1, 2), c(2, 3)]);
    assert_eq!((o.occupant, o.team_reward), (None, 0.0));
    assert_eq!(o.rewards, [0.0; N_AGENTS]);
    let o = step(&mut env, [S, YM, S, S]);
    assert_eq!(o.positions[1], c(2, 2));
    assert_eq!((o.occupant, o.team_reward), (Some(1), 1.0));
    assert_eq!(o.rewards, [0.0, 1.0, 0.0, 0.0]);
    assert_eq!(o.workloads, [0, 1, 0, 0]);
}

#[test]
fn occupant_that_stays_cannot_be_pushed_off() {
    // Agents on all four sides of R push into it for ten steps; agent 3 holds it.
    let mut env = layout(c(2, 2), cells(&[(1, 2), (3, 2), (2, 1), (2, 2)]));
    for t in 1..=10 {
        let o = step(&mut env, [XP, XM, YP, S]);
        assert_eq!(o.occupant, Some(3));
        assert_eq!(o.workloads, [0, 0, 0, t]);
    }
}

// ---- §12.7: masks and the observation window --------------------------------------------

#[test]
fn check_7_masks_and_window_in_a_corner() {
    let (_, o) = Jobs::with_layout(
        Scenario::default(),
        c(2, 2),
        cells(&[(0, 0), (1, 0), (0, 1), (4, 4)]),
    )
    .unwrap();
    assert_eq!(o.avail[0], [true, false, false, false, false]);
    let obs = o.obs(0);
    assert_eq!(obs[..4], [0.0, 0.0, 0.75, 0.75]);
    let window = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
    assert_eq!(obs[4..13], window);
    // Extras at reset: utilities 0 and t/T = 0.
    assert_eq!(obs[13..], [0.0; 5]);
}

// ---- §12.8: the signals -----------------------------------------------------------------

#[test]
fn check_8_signals_by_hand() {
    assert_eq!((jain_index(&[4, 0, 0, 0]), cv(&[4, 0, 0, 0])), (0.25, 2.0));
    // S1 = 10, S2 = 30: JFI = 100/120; CV = sqrt(4·(120 − 100) / (3·100)).
    assert_eq!(jain_index(&[1, 2, 3, 4]), 100.0 / 120.0);
    assert_eq!(cv(&[1, 2, 3, 4]), (80.0f64 / 300.0).sqrt());
    assert_eq!((jain_index(&[0; 4]), cv(&[0; 4])), (1.0, 0.0));
    // Equal shares are perfectly fair; the identity JFI = n / (n + (n − 1)·CV²) holds.
    assert_eq!((jain_index(&[7; 4]), cv(&[7; 4])), (1.0, 0.0));
    let v = cv(&[1, 2, 3, 4]);
    assert!((jain_index(&[1, 2, 3, 4]) - 4.0 / (4.0 + 3.0 * v * v)).abs() < 1e-15);
}

// ---- §12.9 in the library: the worked sessions of §15 ------------------------------------
// (byte for byte through the CLI, and against an independent implementation, in
// cli/tests/jobs_cli.rs.)

#[test]
fn check_9_worked_session_in_the_library() {
    let mut env = Jobs::new(Scenario::default()).unwrap();
    let r = env.reset(0);
    assert_eq!(
        r.obs(0),
        [
            0.0, 1.0, 0.75, 0.125, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0,
            0.0
        ]
    );
    assert_eq!(
        r.state(),
        [
            0.0, 1.0, 0.75, 1.0, 1.0, 0.5, 0.75, 0.0, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0
        ]
    );
    let o = step(&mut env, [XM, XP, YM, YP]);
    // Agent 0 at (0,4) pushes into the wall; 1, 2, 3 move.
    assert_eq!(o.positions, cells(&[(0, 4), (4, 4), (4, 1), (3, 1)]));
    assert_eq!(o.moved, [false, true, true, true]);
    assert_eq!(
        o.obs(3)[..13],
        [
            0.75, 0.25, 0.375, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0
        ]
    );
    assert_eq!(o.obs(0)[17], 0.001);
    assert_eq!(
        o.avail.map(|a| a.map(u8::from)),
        [
            [1, 0, 1, 1, 0],
            [1, 1, 0, 1, 0],
            [1, 0, 0, 1, 1],
            [1, 1, 0, 1, 1]
        ]
    );
}

#[test]
fn second_worked_session_hog_truncates_at_t_4() {
    let sc = Scenario {
        episode_limit: 4,
        ..Scenario::default()
    };
    let mut env = Jobs::new(sc).unwrap();
    env.reset(11);
    for t in 1..=4 {
        let o = step(&mut env, [S; N_AGENTS]);
        assert_eq!((o.t, o.truncated, o.terminated), (t, t == 4, false));
        assert_eq!(o.rewards, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(o.episode.is_some(), t == 4);
    }
    let before = env.clone();
    let o = env.step(&[S; N_AGENTS]);
    assert_eq!(o, Err(JobsError::EpisodeOver));
    assert_eq!(env, before, "a refused step changes nothing");
    // Reset any time starts over.
    assert_eq!(env.reset(11).t, 0);
}

#[test]
fn episode_metrics_on_the_truncating_step() {
    let sc = Scenario {
        episode_limit: 4,
        ..Scenario::default()
    };
    let (mut env, _) =
        Jobs::with_layout(sc, c(2, 2), cells(&[(2, 1), (0, 0), (4, 0), (4, 4)])).unwrap();
    // Step 1: agent 0 enters R (y+); step 2 it stays; step 3 it leaves (x-); step 4 idle.
    step(&mut env, [YP, S, S, S]);
    step(&mut env, [S, S, S, S]);
    let o = step(&mut env, [XM, S, S, S]);
    assert_eq!(
        (o.occupant, o.workloads, o.utilization),
        (None, [2, 0, 0, 0], 2.0 / 3.0)
    );
    assert_eq!(o.utilities, [2.0 / 3.0, 0.0, 0.0, 0.0]);
    let o = step(&mut env, [S; N_AGENTS]);
    let m = EpisodeMetrics {
        length: 4,
        utilization: 0.5,
        utilities: [0.5, 0.0, 0.0, 0.0],
        min_utility: 0.0,
        max_utility: 0.5,
        cv: 2.0,
        jfi: 0.25,
    };
    assert_eq!(o.episode, Some(m));
}

// ---- refusals and sizes ------------------------------------------------------------------

#[test]
fn refusals_name_the_problem_and_change_nothing() {
    let mut env = Jobs::new(Scenario::default()).unwrap();
    assert_eq!(env.step(&[0; 4]), Err(JobsError::NotReset));
    env.reset(3);
    let before = env.clone();
    assert_eq!(
        env.step(&[0; 3]),
        Err(JobsError::WrongActionCount { got: 3 })
    );
    assert_eq!(
        env.step(&[0; 5]),
        Err(JobsError::WrongActionCount { got: 5 })
    );
    let e = env.step(&[0, 0, 5, 0]).unwrap_err();
    assert_eq!(
        e,
        JobsError::ActionOutOfRange {
            agent: 2,
            action: 5
        }
    );
    assert_eq!(e.to_string(), "agent 2: action 5 is out of range 0..5");
    assert_eq!(env, before);

    let e = Jobs::new(Scenario {
        episode_limit: 0,
        ..Scenario::default()
    })
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "scenario field `episode_limit` must be in 1..=1000000, got 0"
    );
    assert!(
        Jobs::new(Scenario {
            episode_limit: 1_000_001,
            ..Scenario::default()
        })
        .is_err()
    );
    let bad = Jobs::with_layout(
        Scenario::default(),
        c(0, 2),
        cells(&[(0, 0), (1, 0), (2, 0), (3, 0)]),
    );
    assert!(matches!(bad, Err(JobsError::InvalidLayout(_))));
    let bad = Jobs::with_layout(
        Scenario::default(),
        c(2, 2),
        cells(&[(0, 0), (1, 0), (0, 0), (3, 0)]),
    );
    assert!(matches!(bad, Err(JobsError::InvalidLayout(_))));
}

#[test]
fn sizes_are_runtime_values_of_the_env() {
    let env = Jobs::new(Scenario::default()).unwrap();
    assert_eq!(
        (
            env.n_agents(),
            env.n_actions(),
            env.obs_len(),
            env.state_len()
        ),
        (N_AGENTS, N_ACTIONS, 18, 15)
    );
    let mut env = Jobs::new(Scenario {
        extras: false,
        ..Scenario::default()
    })
    .unwrap();
    assert_eq!((env.obs_len(), env.state_len()), (13, 10));
    let o = env.reset(0);
    assert_eq!((o.obs(2).len(), o.state().len()), (13, 10));
    // The 13 features do not change with the extras switched off.
    let on = Jobs::new(Scenario::default()).unwrap().reset(0);
    assert_eq!(o.obs(2), &on.obs(2)[..13]);
    assert_eq!(o.state(), &on.state()[..10]);
}

#[test]
fn masked_move_acts_as_stay_and_never_ends_in_a_shared_cell() {
    // Agent 1 at (1,0) aims x- at agent 0's cell: masked, legal, it stays.
    let (mut env, o) = Jobs::with_layout(
        Scenario::default(),
        c(2, 2),
        cells(&[(0, 0), (1, 0), (0, 1), (4, 4)]),
    )
    .unwrap();
    assert!(!o.avail[1][XM]);
    let o = step(&mut env, [S, XM, S, S]);
    assert_eq!(o.positions[1], c(1, 0));
    assert_eq!(o.moved, [false; N_AGENTS]);
}
