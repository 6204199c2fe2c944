//! Properties over random masked play (hospital.md §3, §4, §6, §7).

use fairgne_hospital::{
    Hospital, HospitalError, N_ACTIONS, N_AGENTS, OBS_BASE, Scenario, Task, Team, WorkloadMode,
    action,
};
use proptest::prelude::*;

fn scenario() -> impl Strategy<Value = Scenario> {
    (
        prop::sample::select(Team::ALL.to_vec()),
        prop::sample::select(Task::ALL.to_vec()),
        prop::sample::select(WorkloadMode::ALL.to_vec()),
        any::<bool>(),
        1u32..=4,
        1u32..=3,
        0u32..=2,
    )
        .prop_map(
            |(team, task, workload, extras, n_c, n_b, recharge)| Scenario {
                team,
                task,
                workload,
                extras,
                n_compressions: n_c,
                n_breaths: n_b,
                energy_recharge: recharge,
                ..Scenario::default()
            },
        )
}

/// The winning plan of tests/spec.rs (default team); a random-length prefix of it starts
/// some runs deep in the task, where random play rarely gets (compressions, breaths).
const PLAN: [[usize; 3]; 13] = [
    [3, 0, 7],
    [0, 0, 8],
    [0, 0, 4],
    [0, 0, 9],
    [0, 4, 1],
    [0, 1, 0],
    [0, 0, 0],
    [0, 0, 0],
    [0, 0, 1],
    [8, 5, 0],
    [4, 0, 0],
    [8, 0, 0],
    [0, 0, 1],
];

fn pick(mask: &[bool; N_ACTIONS], r: u16) -> usize {
    let choices: Vec<usize> = (0..N_ACTIONS).filter(|&k| mask[k]).collect();
    choices[r as usize % choices.len()]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn random_masked_play_keeps_the_contract(
        sc in scenario(),
        // Each round: one draw per agent; the last draw says whether to prefer "useful"
        // actions (item/treatment) to push play deeper into the task.
        draws in prop::collection::vec((any::<[u16; N_AGENTS]>(), any::<bool>()), 1..200),
        prefix in 0usize..=PLAN.len(),
    ) {
        let mut env = Hospital::new(sc).unwrap();
        let h_start = env.potential();
        let mut ret = 0.0;
        let mut prev_w = [0u32; N_AGENTS];
        let mut trajectory = Vec::new();
        let d = sc.obs_dim();
        let mut obs = vec![0.0f32; d];
        for (round, (r, useful)) in draws.into_iter().enumerate() {
            let scripted = round < prefix;
            if env.is_done() {
                prop_assert_eq!(env.step([0; N_AGENTS]), Err(HospitalError::EpisodeOver));
                break;
            }
            let mut a = [0usize; N_AGENTS];
            for i in 0..N_AGENTS {
                let m = env.avail_actions(i);
                prop_assert!(m[action::NOOP]);
                let mut mm = m;
                if useful && (m[action::TREATMENT] || m[action::MOVE_ITEM] || m[action::STACK_UNDER]) {
                    for k in 2..=7 { mm[k] = false; }
                    mm[0] = false;
                }
                a[i] = if scripted { PLAN[round][i] } else { pick(&mm, r[i]) };
                // The mask is exact for whoever acts first: agent i's action, with every
                // earlier agent idle, never turns out invalid.
                let mut solo = env.clone();
                let mut only = [action::NOOP; N_AGENTS];
                only[i] = a[i];
                let out = solo.step(only).unwrap();
                prop_assert_eq!(!out.invalid[i], m[a[i]], "agent {} action {}: mask vs execution", i, a[i]);
                // Observation bits are 0/1, extras in [0, 1], avail bits mirror the mask.
                env.write_obs(i, &mut obs);
                prop_assert!(obs[..OBS_BASE].iter().all(|&x| x == 0.0 || x == 1.0));
                prop_assert!(obs[OBS_BASE..].iter().all(|&x| (0.0..=1.0).contains(&x)));
                for k in 1..N_ACTIONS {
                    prop_assert_eq!(obs[48 + k] == 1.0, m[k]);
                }
            }
            let env_before = env.clone();
            let out = env.step(a).unwrap();
            // Agent 0 acts first: its action is invalid exactly when its mask says so.
            prop_assert_eq!(out.invalid[0], !env_before.avail_actions(0)[a[0]]);
            env.check_invariants().map_err(TestCaseError::fail)?;
            ret += out.reward;
            let n = N_AGENTS as f64;
            prop_assert!(out.jfi >= 1.0 / n - 1e-12 && out.jfi <= 1.0 + 1e-12, "jfi {}", out.jfi);
            prop_assert!(out.gini >= 0.0 && out.gini <= (n - 1.0) / n + 1e-12, "gini {}", out.gini);
            for i in 0..N_AGENTS {
                prop_assert!(out.workloads[i] >= prev_w[i]);
                // A noop (chosen or forced) never counts.
                if a[i] == action::NOOP || out.invalid[i] {
                    prop_assert_eq!(out.workloads[i], prev_w[i]);
                }
            }
            prev_w = out.workloads;
            prop_assert!(!(out.terminated && out.truncated));
            prop_assert_eq!(out.success, out.terminated);
            prop_assert_eq!(out.done(), env.is_done());
            let top = sc.task.goal_potential();
            prop_assert!((0.0..=top).contains(&env.potential()));
            trajectory.push((a, out));
        }
        // Rewards telescope to H(end) − H(start).
        prop_assert!((ret - (env.potential() - h_start)).abs() < 1e-9);
        // Deterministic: the same actions give the same outcomes.
        let mut again = Hospital::new(sc).unwrap();
        for (a, out) in &trajectory {
            prop_assert_eq!(&again.step(*a).unwrap(), out);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// `write_state` writes the common part once and copies it: it must equal the three
    /// observations concatenated, in every state random play (deepened by the plan) reaches.
    #[test]
    fn state_is_the_observations_concatenated(
        sc in scenario(),
        draws in prop::collection::vec(any::<[u16; N_AGENTS]>(), 1..120),
        prefix in 0usize..=PLAN.len(),
    ) {
        let mut env = Hospital::new(sc).unwrap();
        let d = sc.obs_dim();
        let (mut obs, mut state) = (vec![0.0f32; sc.state_dim()], vec![1.0f32; sc.state_dim()]);
        for (round, r) in draws.into_iter().enumerate() {
            for i in 0..N_AGENTS {
                env.write_obs(i, &mut obs[i * d..(i + 1) * d]);
            }
            env.write_state(&mut state);
            prop_assert_eq!(&obs, &state);
            if env.is_done() {
                break;
            }
            let a: [usize; N_AGENTS] = if round < prefix {
                PLAN[round]
            } else {
                std::array::from_fn(|i| pick(&env.avail_actions(i), r[i]))
            };
            env.step(a).unwrap();
        }
    }
}
