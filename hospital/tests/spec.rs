//! Every value in this file is worked out by hand from `shared/design/hospital.md`; the
//! comments show the arithmetic. Action shorthands: N noop, T treatment, MI move_item,
//! SU stack_under, and `move_to` by station.

use fairgne_hospital::{
    Hospital, HospitalError, Item, N_AGENTS, OBS_BASE, Scenario, Station, StepOutcome, Task, Team,
    Tile, WorkloadMode, action,
};

const N: usize = action::NOOP;
const T: usize = action::TREATMENT;
const MI: usize = action::MOVE_ITEM;
const SU: usize = action::STACK_UNDER;
const CR: usize = action::move_to(Station::CartRight);
const BED: usize = action::move_to(Station::Bed);
const LEGS: usize = action::move_to(Station::PatientLegs);
const SMALL: usize = action::move_to(Station::CartSmall);

const EPS: f64 = 1e-9;

fn env_with(f: impl FnOnce(&mut Scenario)) -> Hospital {
    let mut sc = Scenario::default();
    f(&mut sc);
    Hospital::new(sc).unwrap()
}

fn step(env: &mut Hospital, a: [usize; N_AGENTS]) -> StepOutcome {
    let out = env.step(a).unwrap();
    env.check_invariants().unwrap();
    out
}

fn tile(x: u8, y: u8) -> Tile {
    Tile::new(x, y)
}

/// The scripted winning plan of the default (specialists, rescue_breath) scenario.
/// Skills: agent 0 3/1, agent 1 1/2, agent 2 1/1.
const WIN_PLAN: [[usize; 3]; 14] = [
    [CR, N, SMALL], // 1: a0 -> (2,4) facing cart_right; a2 -> (4,2) facing cart_small
    [N, N, MI],     // 2: a2 picks up the board: H 4
    [N, N, BED],    // 3: a2 -> (3,2) facing bed
    [N, N, SU],     // 4: board under the patient at the bed: H 8 + 8 = 16
    [N, BED, T],    // 5: a1 -> (1,2) (the only free bed tile); a2 compresses: 16 + 20/3
    [N, T, N],      // 6: a1 compresses: 16 + 40/3
    [N, N, N],      // 7: a1 and a2 tired
    [N, N, N],      // 8: a2 still tired (its energy is back to 3 only after this round)
    [N, N, T],      // 9: a2 compresses, 3 >= 3: 16 + 20 + 12 = 48
    [MI, LEGS, N],  // 10: a0 picks up the BVM: 53; a1 -> (1,1) facing patient_legs
    [BED, N, N],    // 11: a0 -> (1,2) facing bed
    [MI, N, N],     // 12: BVM on the patient: 8 + 16 + 8 + 32 + 10 = 74
    [N, N, T],      // 13: a2 breath (skill 1): 1/2 of 20 -> 84
    [T, N, N],      // 14: a0 breath: 2 >= 2, goal: 150
];

#[test]
fn check_sequence_of_section_6_by_a_scripted_plan() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    assert_eq!(env.potential(), 0.0);
    // (reward, H after, workloads, JFI, Gini) per round.
    // JFI = (Σw)²/(3Σw²); Gini = Σ_i Σ_j |w_i − w_j| / (2·9·mean).
    let expected: [(f64, f64, [u32; 3], f64, f64); 14] = [
        (0.0, 0.0, [0, 0, 0], 1.0, 0.0),
        (4.0, 4.0, [0, 0, 1], 1.0 / 3.0, 2.0 / 3.0), // G = 4 / 6
        (0.0, 4.0, [0, 0, 1], 1.0 / 3.0, 2.0 / 3.0),
        (12.0, 16.0, [0, 0, 2], 1.0 / 3.0, 2.0 / 3.0),
        (
            20.0 / 3.0,
            16.0 + 20.0 / 3.0,
            [0, 0, 3],
            1.0 / 3.0,
            2.0 / 3.0,
        ),
        (20.0 / 3.0, 16.0 + 40.0 / 3.0, [0, 1, 3], 8.0 / 15.0, 0.5), // 16/30; 12/24
        (0.0, 16.0 + 40.0 / 3.0, [0, 1, 3], 8.0 / 15.0, 0.5),
        (0.0, 16.0 + 40.0 / 3.0, [0, 1, 3], 8.0 / 15.0, 0.5),
        (
            48.0 - 16.0 - 40.0 / 3.0,
            48.0,
            [0, 1, 4],
            25.0 / 51.0,
            8.0 / 15.0,
        ), // 16/30
        (5.0, 53.0, [1, 1, 4], 2.0 / 3.0, 1.0 / 3.0), // 36/54; 12/36
        (0.0, 53.0, [1, 1, 4], 2.0 / 3.0, 1.0 / 3.0),
        (21.0, 74.0, [2, 1, 4], 7.0 / 9.0, 2.0 / 7.0), // 49/63; 12/42
        (10.0, 84.0, [2, 1, 5], 32.0 / 45.0, 1.0 / 3.0), // 64/90; 16/48
        (66.0, 150.0, [3, 1, 5], 27.0 / 35.0, 8.0 / 27.0), // 81/105; 16/54
    ];
    let mut total = 0.0;
    for (r, (a, &(reward, h, w, jfi, gini))) in WIN_PLAN.iter().zip(&expected).enumerate() {
        let out = step(&mut env, *a);
        let round = r + 1;
        assert!(
            (out.reward - reward).abs() < EPS,
            "round {round}: reward {}",
            out.reward
        );
        assert!(
            (env.potential() - h).abs() < EPS,
            "round {round}: H {}",
            env.potential()
        );
        assert_eq!(out.workloads, w, "round {round}");
        assert!(
            (out.jfi - jfi).abs() < EPS,
            "round {round}: jfi {}",
            out.jfi
        );
        assert!(
            (out.gini - gini).abs() < EPS,
            "round {round}: gini {}",
            out.gini
        );
        assert_eq!(out.invalid, [false; 3], "round {round}");
        assert_eq!(out.terminated, round == 14, "round {round}");
        assert_eq!(out.success, round == 14);
        assert!(!out.truncated);
        assert_eq!(out.active(), round >= 2);
        total += out.reward;
    }
    assert!((total - 150.0).abs() < EPS);
    assert_eq!(env.t(), 14);
    assert!(env.is_done() && env.rescue_breathed() && env.chest_compressed());
    assert_eq!(
        env.stack(Station::Bed),
        &[Item::Board, Item::Patient, Item::Bvm]
    );
    assert_eq!((env.compressions(), env.breaths()), (3, 2));
    // Stepping after the end is refused and changes nothing.
    assert_eq!(env.step([N, N, N]), Err(HospitalError::EpisodeOver));
    assert_eq!(env.t(), 14);
    // Reset restores the initial state.
    env.reset();
    assert_eq!((env.t(), env.is_done(), env.potential()), (0, false, 0.0));
    assert_eq!(env.workloads(), [0, 0, 0]);
    assert_eq!(env.stack(Station::Bed), &[Item::Patient]);
}

#[test]
fn tiles_agents_end_on_in_the_plan() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    step(&mut env, WIN_PLAN[0]);
    // a0 from (0,3): BFS (0,3) (0,2) (0,4) (0,1) (1,2) (0,5) (1,4) (0,0) (1,1) (1,5) (2,4):
    // (2,4) is the first tile next to cart_right (2,3).
    assert_eq!(env.agent_tile(0), tile(2, 4));
    assert_eq!(env.agent_station(0), Station::CartRight);
    // a2 from (4,3): its first neighbour (y−1) (4,2) is next to cart_small (5,2).
    assert_eq!(env.agent_tile(2), tile(4, 2));
    step(&mut env, WIN_PLAN[1]);
    step(&mut env, WIN_PLAN[2]);
    // a2 from (4,2): queue (4,1) (4,3) (3,2): (3,2) is next to the bed.
    assert_eq!(env.agent_tile(2), tile(3, 2));
    step(&mut env, WIN_PLAN[3]);
    step(&mut env, WIN_PLAN[4]);
    // a1 from (3,3): (3,2) is taken by a2, so the only free tile next to the bed is (1,2).
    assert_eq!(env.agent_tile(1), tile(1, 2));
    assert_eq!(env.agent_station(1), Station::Bed);
    for a in &WIN_PLAN[5..10] {
        step(&mut env, *a);
    }
    // a1 from (1,2) to patient_legs (2,1): first neighbour (1,1) is next to it.
    assert_eq!(env.agent_tile(1), tile(1, 1));
    step(&mut env, WIN_PLAN[10]);
    assert_eq!(env.agent_tile(0), tile(1, 2));
}

#[test]
fn actions_workload_counts_every_executed_item_or_treatment_action() {
    // The winning plan executes move_item/stack_under/treatment: a2 in rounds 2, 4, 5, 9,
    // 13; a1 in 6; a0 in 10, 12, 14: the same (3, 1, 5) as progress here.
    let mut env = env_with(|s| s.workload = WorkloadMode::Actions);
    let mut w = [0; 3];
    for a in WIN_PLAN {
        w = step(&mut env, a).workloads;
    }
    assert_eq!(w, [3, 1, 5]);

    // Busywork: a1 picks up the BVM, puts it back, picks it up again.
    for (mode, expect) in [(WorkloadMode::Progress, 1), (WorkloadMode::Actions, 3)] {
        let mut env = env_with(|s| s.workload = mode);
        let r1 = step(&mut env, [N, MI, N]); // H 0 -> 5: raises the maximum
        let r2 = step(&mut env, [N, MI, N]); // place on the empty cart: 5 -> 0
        let r3 = step(&mut env, [N, MI, N]); // 0 -> 5: not above the maximum 5
        assert_eq!((r1.reward, r2.reward, r3.reward), (5.0, -5.0, 5.0));
        assert_eq!(r3.workloads, [0, expect, 0], "{mode:?}");
    }
}

#[test]
fn energy_timeline_tired_for_exactly_the_next_three_rounds() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    for a in &WIN_PLAN[..4] {
        step(&mut env, *a);
    }
    assert_eq!(env.energy(2), 3);
    assert!(env.avail_actions(2)[T]);
    step(&mut env, [N, N, T]); // round 5: 3 − (3 + 1) = −1, then +1 -> 0
    assert_eq!((env.energy(2), env.tired(2)), (0, true));
    assert_eq!(env.compressions(), 1);
    // Rounds 6, 7, 8: tired; trying anyway runs as noop and changes nothing.
    for (round, energy_after) in [(6, 1), (7, 2), (8, 3)] {
        assert!(!env.avail_actions(2)[T], "round {round}");
        let out = step(&mut env, [N, N, T]);
        assert_eq!(out.invalid, [false, false, true], "round {round}");
        assert_eq!(out.reward, 0.0);
        assert_eq!(env.energy(2), energy_after);
        assert_eq!(env.tired(2), energy_after < 3);
        assert_eq!(env.compressions(), 1);
    }
    // Round 9: rested, compresses again.
    assert!(env.avail_actions(2)[T]);
    let out = step(&mut env, [N, N, T]);
    assert_eq!(out.invalid, [false; 3]);
    assert_eq!(env.compressions(), 2);
    assert!((out.reward - 20.0 / 3.0).abs() < EPS);
    assert_eq!(env.energy(2), 0);
}

#[test]
fn skill_zero_spends_energy_and_makes_no_progress() {
    for (mode, w1) in [(WorkloadMode::Progress, 0), (WorkloadMode::Actions, 1)] {
        // forced_coop: agent 1 is compress 0 / breaths 2.
        let mut env = env_with(|s| {
            s.team = Team::ForcedCoop;
            s.workload = mode;
        });
        for a in &WIN_PLAN[..4] {
            step(&mut env, *a);
        }
        step(&mut env, [N, BED, N]); // a1 -> (1,2) the long way round the bottom
        assert_eq!(env.agent_tile(1), tile(1, 2));
        assert!(env.avail_actions(1)[T]);
        let out = step(&mut env, [N, T, N]);
        assert_eq!(out.invalid, [false; 3]);
        assert_eq!(out.reward, 0.0);
        assert_eq!(env.compressions(), 0);
        assert!((env.potential() - 16.0).abs() < EPS);
        assert_eq!((env.energy(1), env.tired(1)), (0, true));
        assert_eq!(out.workloads[1], w1, "{mode:?}");
        for _ in 0..3 {
            assert!(!env.avail_actions(1)[T]);
            step(&mut env, [N, N, N]);
        }
        assert!(env.avail_actions(1)[T]);
    }
}

#[test]
fn quirk_patient_carried_off_and_board_slid_under_away_from_the_bed() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    step(&mut env, [N, BED, SMALL]); // a1 -> (3,2), a2 -> (4,2)
    let out = step(&mut env, [N, MI, MI]); // a1 carries the patient off the bed; a2 the board
    assert_eq!(env.held(1), Some(Item::Patient));
    assert_eq!(env.stack(Station::Bed), &[]);
    assert_eq!(out.reward, 4.0); // only "board held"
    assert_eq!(out.workloads, [0, 0, 1]); // a1's sub-step left H at 0
    step(&mut env, [N, LEGS, LEGS]);
    assert_eq!(env.agent_tile(1), tile(3, 1)); // first neighbour of (3,2) is next to legs
    // a2 from (4,2): (3,1) is now taken by a1; the queue reaches (2,0) before (1,1).
    assert_eq!(env.agent_tile(2), tile(2, 0));
    let out = step(&mut env, [N, MI, N]); // a1 puts the patient on patient_legs
    assert_eq!(env.stack(Station::PatientLegs), &[Item::Patient]);
    assert_eq!(out.reward, 0.0);
    let out = step(&mut env, [N, N, SU]); // stack_under at patient_legs
    assert_eq!(
        env.stack(Station::PatientLegs),
        &[Item::Board, Item::Patient]
    );
    assert_eq!(env.board_placed(), Some(Station::PatientLegs));
    // H: patient on the board 8; board neither at the bed's bottom nor held.
    assert_eq!(out.reward, 4.0);
    assert!((env.potential() - 8.0).abs() < EPS);
    assert_eq!(out.workloads, [0, 0, 2]);
    // The patient lies on a placed board: no unstacking it, and the board is stuck under it.
    assert!(!env.avail_actions(1)[MI] && !env.avail_actions(2)[MI]);
    let out = step(&mut env, [N, MI, MI]);
    assert_eq!(out.invalid, [false, true, true]);

    // Unsolvable: whatever anyone does, nothing compresses. Explore with a long limit.
    let mut long = env_with(|s| s.episode_limit = 100_000);
    for a in [
        [N, BED, SMALL],
        [N, MI, MI],
        [N, LEGS, LEGS],
        [N, MI, N],
        [N, N, SU],
    ] {
        step(&mut long, a);
    }
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..20_000 {
        let mut a = [N; 3];
        for (i, slot) in a.iter_mut().enumerate() {
            let m = long.avail_actions(i);
            let choices: Vec<usize> = (0..m.len()).filter(|&k| m[k]).collect();
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            *slot = choices[(seed % choices.len() as u64) as usize];
        }
        step(&mut long, a);
        assert_eq!(long.compressions(), 0);
        assert_eq!(
            &long.stack(Station::PatientLegs)[..2],
            &[Item::Board, Item::Patient]
        );
        // Most H can reach now: 8 + 16 (BVM on that patient) + 10 (BVM on the patient).
        assert!(long.potential() <= 34.0 + EPS);
    }
}

#[test]
fn quirk_board_stacked_on_the_patient_and_unstacked() {
    for (mode, w2) in [
        (WorkloadMode::Progress, [1, 1, 1, 2]),
        (WorkloadMode::Actions, [1, 2, 3, 4]),
    ] {
        let mut env = env_with(|s| s.workload = mode);
        step(&mut env, [N, N, SMALL]);
        let r = step(&mut env, [N, N, MI]); // board held: 4
        assert_eq!((r.reward, r.workloads[2]), (4.0, w2[0]));
        step(&mut env, [N, N, BED]);
        let r = step(&mut env, [N, N, MI]); // holding, bed not empty: stack on the patient
        assert_eq!(env.stack(Station::Bed), &[Item::Patient, Item::Board]);
        assert_eq!((r.reward, r.workloads[2]), (-4.0, w2[1])); // H 0
        assert!(!env.avail_actions(2)[SU]);
        let r = step(&mut env, [N, N, MI]); // unstack the board again: 4, not above max 4
        assert_eq!(env.held(2), Some(Item::Board));
        assert_eq!((r.reward, r.workloads[2]), (4.0, w2[2]));
        let r = step(&mut env, [N, N, SU]); // slid under: 16
        assert_eq!((r.reward, r.workloads[2]), (12.0, w2[3]));
        assert_eq!(env.board_placed(), Some(Station::Bed));
    }
}

#[test]
fn quirk_patient_on_a_placed_board_is_not_unstackable_but_on_a_put_down_board_is() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    for a in &WIN_PLAN[..4] {
        step(&mut env, *a);
    }
    assert!(!env.avail_actions(2)[MI]);
    let out = step(&mut env, [N, N, MI]);
    assert_eq!(out.invalid, [false, false, true]);
    assert_eq!(env.stack(Station::Bed), &[Item::Board, Item::Patient]);
    assert_eq!(out.reward, 0.0);

    // Board put down with `place` on the empty bed, patient stacked on it: H counts it
    // (the H terms do not ask for a placed board) but treatment does not, and the patient
    // can be unstacked again.
    let mut env = Hospital::new(Scenario::default()).unwrap();
    step(&mut env, [N, BED, SMALL]); // a1 -> (3,2); a2 -> (4,2)
    step(&mut env, [N, MI, MI]); // a1 holds the patient, a2 the board: H 4
    step(&mut env, [N, N, BED]); // a2 -> (1,2) round the bottom ((3,2) is a1's)
    assert_eq!(env.agent_tile(2), tile(1, 2));
    let r = step(&mut env, [N, N, MI]); // place the board on the empty bed: 8
    assert_eq!(env.stack(Station::Bed), &[Item::Board]);
    assert_eq!(r.reward, 4.0);
    let r = step(&mut env, [N, MI, N]); // stack the patient on it: 8 + 8
    assert_eq!(env.stack(Station::Bed), &[Item::Board, Item::Patient]);
    assert_eq!(r.reward, 8.0);
    assert_eq!(r.workloads, [0, 1, 2]);
    assert_eq!(env.board_placed(), None);
    assert!(!env.avail_actions(1)[T] && !env.avail_actions(2)[T]);
    assert!(env.avail_actions(1)[MI]);
    let r = step(&mut env, [N, MI, N]);
    assert_eq!(r.reward, -8.0);
    assert_eq!(env.held(1), Some(Item::Patient));
}

#[test]
fn action_made_invalid_by_an_earlier_agent_runs_as_noop() {
    // All three head for the bed, which has two free tiles next to it.
    let mut env = Hospital::new(Scenario::default()).unwrap();
    for i in 0..3 {
        assert!(env.avail_actions(i)[BED]);
    }
    let out = step(&mut env, [BED, BED, BED]);
    assert_eq!(out.invalid, [false, false, true]);
    assert_eq!(env.agent_tile(0), tile(1, 2));
    assert_eq!(env.agent_tile(1), tile(3, 2));
    // a2 stays where it was, facing the table; now the move is masked out for it.
    assert_eq!(env.agent_tile(2), tile(4, 3));
    assert_eq!(env.agent_station(2), Station::Table);
    assert!(!env.avail_actions(2)[BED]);

    // Two agents reach for the single BVM: the first takes it, the second finds it gone.
    let mut env = Hospital::new(Scenario::default()).unwrap();
    step(&mut env, [CR, N, N]);
    assert!(env.avail_actions(0)[MI] && env.avail_actions(1)[MI]);
    let out = step(&mut env, [MI, MI, N]);
    assert_eq!(out.invalid, [false, true, false]);
    assert_eq!((env.held(0), env.held(1)), (Some(Item::Bvm), None));
    assert_eq!((out.reward, out.workloads), (5.0, [1, 0, 0]));
    // In `actions` mode an invalid (noop) action counts nothing either.
    let mut env = env_with(|s| s.workload = WorkloadMode::Actions);
    step(&mut env, [CR, N, N]);
    assert_eq!(step(&mut env, [MI, MI, N]).workloads, [1, 0, 0]);
}

#[test]
fn cpr_task_goal_is_100() {
    let mut env = env_with(|s| s.task = Task::Cpr);
    let mut total = 0.0;
    for a in &WIN_PLAN[..4] {
        total += step(&mut env, *a).reward;
    }
    step(&mut env, [BED, N, N]); // a0: (0,3) -> (0,2) -> (1,2)
    assert_eq!(env.agent_tile(0), tile(1, 2));
    let out = step(&mut env, [T, N, N]); // skill 3: chest compressed at once, goal
    total += out.reward;
    assert!((out.reward - 84.0).abs() < EPS);
    assert!(out.terminated && out.success && !out.truncated);
    assert!((total - 100.0).abs() < EPS);
    assert_eq!(out.workloads, [1, 0, 2]);
    assert!(!env.rescue_breathed());
}

#[test]
fn truncation_after_episode_limit() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    for round in 1..=50 {
        let out = step(&mut env, [N, N, N]);
        assert_eq!(out.truncated, round == 50);
        assert!(!out.terminated && !out.success);
    }
    assert!(env.is_done());
    assert_eq!(env.step([N, N, N]), Err(HospitalError::EpisodeOver));

    // A goal reached in the last allowed round is a termination, not a truncation.
    let mut env = env_with(|s| {
        s.task = Task::Cpr;
        s.episode_limit = 6;
    });
    for a in &WIN_PLAN[..4] {
        step(&mut env, *a);
    }
    step(&mut env, [BED, N, N]);
    let out = step(&mut env, [T, N, N]);
    assert!(out.terminated && !out.truncated);
}

#[test]
fn observation_bits_of_known_states() {
    let env = env_with(|s| s.extras = false);
    assert_eq!(
        (env.scenario().obs_dim(), env.scenario().state_dim()),
        (58, 174)
    );
    let extras = Hospital::new(Scenario::default()).unwrap();
    assert_eq!(
        (extras.scenario().obs_dim(), extras.scenario().state_dim()),
        (73, 219)
    );

    let ones = |v: &[f32]| -> Vec<usize> { (0..v.len()).filter(|&i| v[i] == 1.0).collect() };
    let mut o = vec![0.0f32; 58];
    // Initial state. loc at 4 + 6a + s: a0 cart_left 4, a1 cart_right 11, a2 table 20.
    // at at 22 + 6·item + s: patient@bed 24, board@cart_small 33, bvm@cart_right 35.
    // avail of action k at 48 + k.
    env.write_obs(0, &mut o);
    // a0: move_to cart_right, bed, legs, table, cart_small (3..=7); not its own cart_left,
    // nothing to pick up on cart_left.
    assert_eq!(ones(&o), vec![4, 11, 20, 24, 33, 35, 51, 52, 53, 54, 55]);
    env.write_obs(1, &mut o);
    // a1: move_to cart_left, bed, legs, table, cart_small (2, 4..=7) and pick up the BVM (8).
    assert_eq!(
        ones(&o),
        vec![4, 11, 20, 24, 33, 35, 50, 52, 53, 54, 55, 56]
    );
    env.write_obs(2, &mut o);
    // a2: move_to everything but its table (2..=5, 7); table is empty.
    assert_eq!(ones(&o), vec![4, 11, 20, 24, 33, 35, 50, 51, 52, 53, 55]);
    let mut s = vec![0.0f32; 174];
    env.write_state(&mut s);
    for i in 0..3 {
        let mut oi = vec![0.0f32; 58];
        env.write_obs(i, &mut oi);
        assert_eq!(&s[58 * i..58 * (i + 1)], &oi[..]);
    }

    // After round 2 of the plan: a0 faces cart_right (5), a2 faces cart_small (4+12+5 = 21)
    // and holds the board (has at 40 + 3·2 + 1 = 47); the board is on no station.
    let mut env = env_with(|s| s.extras = false);
    step(&mut env, WIN_PLAN[0]);
    step(&mut env, WIN_PLAN[1]);
    env.write_obs(2, &mut o);
    // a2 holding: move_item (place) 56; moves to cart_left, bed, legs, table (50, 52..=54):
    // not cart_small (its own) and not cart_right, whose two tiles (2,4) and (3,3) are
    // a0's and a1's.
    assert_eq!(ones(&o), vec![5, 11, 21, 24, 35, 47, 50, 52, 53, 54, 56]);

    // Extras after round 6 of the plan: w (0, 1, 3); a1 and a2 tired; skills 3/1, 1/2,
    // 1/1 over 3; compressions 2/3, breaths 0/2, round 6/50.
    let mut env = Hospital::new(Scenario::default()).unwrap();
    for a in &WIN_PLAN[..6] {
        step(&mut env, *a);
    }
    let mut o = vec![0.0f32; 73];
    env.write_obs(0, &mut o);
    let expect: [f32; 15] = [
        0.0,
        0.0,
        1.0,
        1.0 / 3.0, //
        0.1,
        1.0,
        1.0 / 3.0,
        2.0 / 3.0, //
        0.3,
        1.0,
        1.0 / 3.0,
        1.0 / 3.0, //
        2.0 / 3.0,
        0.0,
        0.12,
    ];
    for (k, (&got, &want)) in o[OBS_BASE..].iter().zip(&expect).enumerate() {
        assert!((got - want).abs() < 1e-6, "extra {k}: {got} vs {want}");
    }
    // status bits after chest_compressed (round 9) and the goal (round 14).
    for a in &WIN_PLAN[6..9] {
        step(&mut env, *a);
    }
    env.write_obs(0, &mut o);
    assert_eq!(&o[..4], &[1.0, 0.0, 0.0, 0.0]);
    for a in &WIN_PLAN[9..] {
        step(&mut env, *a);
    }
    env.write_obs(0, &mut o);
    assert_eq!(&o[..4], &[1.0, 1.0, 0.0, 0.0]);
    assert_eq!(o[OBS_BASE + 14], 14.0 / 50.0);
}

type Edit = fn(&mut Scenario);

#[test]
fn scenario_errors_name_the_field() {
    let cases: [(&str, Edit); 5] = [
        ("n_breaths", |s| s.n_breaths = 0),
        ("n_compressions", |s| s.n_compressions = 0),
        ("episode_limit", |s| s.episode_limit = 0),
        ("energy_cost", |s| s.energy_cost = 4), // above energy_max 3
        ("energy_cost", |s| {
            s.energy_max = 0;
            s.energy_cost = 1;
        }),
    ];
    for (field, f) in cases {
        let mut sc = Scenario::default();
        f(&mut sc);
        match Hospital::new(sc) {
            Err(HospitalError::InvalidScenario { field: got, .. }) => assert_eq!(got, field),
            other => panic!("{field}: {other:?}"),
        }
        let msg = sc.validate().unwrap_err().to_string();
        assert!(msg.contains(field), "{msg}");
    }
    let msg = env_with(|_| {})
        .scenario()
        .validate()
        .map(|()| "ok".to_owned())
        .unwrap();
    assert_eq!(msg, "ok");
    let e = Scenario {
        energy_cost: 5,
        ..Scenario::default()
    }
    .validate()
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "scenario field `energy_cost` must be in 0..=energy_max (3), got 5"
    );

    // serde: unknown team / task / key, and the defaults for missing keys.
    let err = serde_json::from_str::<Scenario>(r#"{"team": "heroes"}"#).unwrap_err();
    assert!(
        err.to_string().contains("unknown variant `heroes`"),
        "{err}"
    );
    let err = serde_json::from_str::<Scenario>(r#"{"task": "surgery"}"#).unwrap_err();
    assert!(
        err.to_string().contains("unknown variant `surgery`"),
        "{err}"
    );
    let err = serde_json::from_str::<Scenario>(r#"{"teem": "equal"}"#).unwrap_err();
    assert!(err.to_string().contains("unknown field `teem`"), "{err}");
    let sc: Scenario = serde_json::from_str(r#"{"team": "forced_coop", "task": "cpr"}"#).unwrap();
    assert_eq!(
        sc,
        Scenario {
            team: Team::ForcedCoop,
            task: Task::Cpr,
            ..Scenario::default()
        }
    );
    assert_eq!("equal".parse::<Team>(), Ok(Team::Equal));
    assert!(
        "nope"
            .parse::<Task>()
            .unwrap_err()
            .to_string()
            .contains("rescue_breath, cpr")
    );
}

#[test]
fn action_out_of_range_is_refused_and_changes_nothing() {
    let mut env = Hospital::new(Scenario::default()).unwrap();
    assert_eq!(
        env.step([MI, 10, N]),
        Err(HospitalError::ActionOutOfRange {
            agent: 1,
            action: 10
        })
    );
    assert_eq!(env.t(), 0);
    assert_eq!(env.held(0), None);
    assert_eq!(
        env.step([0, 0, usize::MAX]),
        Err(HospitalError::ActionOutOfRange {
            agent: 2,
            action: usize::MAX
        })
    );
}

#[test]
fn render_draws_the_initial_state() {
    let env = Hospital::new(Scenario::default()).unwrap();
    let text = env.render();
    let grid_row_3 = text.lines().find(|l| l.starts_with("  3")).unwrap();
    assert_eq!(grid_row_3, "  3  0>  CL  CR  1<  2>  TB");
    assert!(text.contains("bed          (BD) patient"), "{text}");
    assert!(text.contains("cart_small   (SM) board"), "{text}");
    assert!(
        text.contains("0 at (0, 3) facing cart_left, holds -, energy 3, skills 3/1, workload 0")
    );
}
