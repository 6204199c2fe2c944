//! Properties the spec states as invariants (jobs.md §2, §4, §5, §6, §7, §8, §9, §10),
//! over random seeds and random (often masked) actions.

use fairgne_jobs::signals::{cv, jain_index};
use fairgne_jobs::{
    Cell, GRID, Jobs, JobsError, N_ACTIONS, N_AGENTS, Scenario, StepOutcome, action,
};
use proptest::prelude::*;

fn actions(len: usize) -> impl Strategy<Value = Vec<[usize; N_AGENTS]>> {
    prop::collection::vec(prop::array::uniform4(0..N_ACTIONS), len)
}

fn in_grid(p: Cell) -> bool {
    usize::from(p.x) < GRID && usize::from(p.y) < GRID
}

fn distinct(p: &[Cell; N_AGENTS]) -> bool {
    (0..N_AGENTS).all(|i| !p[..i].contains(&p[i]))
}

/// Every reported float is finite, not −0.0, and (for obs and state) in [0, 1].
fn clean(v: f64) -> bool {
    v.is_finite() && !(v == 0.0 && v.is_sign_negative())
}

/// The observation of §7 rebuilt from the state of §8 alone ("the state determines every
/// observation"), written independently of the library's code.
fn obs_from_state(state: &[f64], agent: usize, extras: bool) -> Vec<f64> {
    let pos = |i: usize| ((state[2 * i] * 4.0) as i32, (state[2 * i + 1] * 4.0) as i32);
    let (x, y) = pos(agent);
    let (rx, ry) = ((state[8] * 4.0) as i32, (state[9] * 4.0) as i32);
    let mut o = vec![
        f64::from(x) / 4.0,
        f64::from(y) / 4.0,
        f64::from(rx - x + 4) / 8.0,
        f64::from(ry - y + 4) / 8.0,
    ];
    for a in -1..=1 {
        for b in -1..=1 {
            let (cx, cy) = (x + a, y + b);
            let off = !(0..5).contains(&cx) || !(0..5).contains(&cy);
            let held = (0..N_AGENTS).any(|j| pos(j) == (cx, cy));
            o.push(if off || held { 1.0 } else { 0.0 });
        }
    }
    if extras {
        o.extend_from_slice(&state[10..15]);
    }
    o
}

fn check_outcome(o: &StepOutcome, sc: &Scenario) -> Result<(), TestCaseError> {
    prop_assert!(o.positions.iter().all(|&p| in_grid(p)));
    prop_assert!(
        distinct(&o.positions),
        "agents share a cell: {:?}",
        o.positions
    );
    prop_assert_eq!(
        o.occupant,
        o.positions.iter().position(|&p| p == o.resource)
    );
    prop_assert!(o.workloads.iter().sum::<u32>() <= o.t);
    prop_assert!((1..=3).contains(&o.resource.x) && (1..=3).contains(&o.resource.y));
    for i in 0..N_AGENTS {
        let (obs, av) = (o.obs(i), o.avail[i]);
        prop_assert_eq!(obs.len(), sc.obs_len());
        prop_assert!(obs.iter().all(|&v| clean(v) && (0.0..=1.0).contains(&v)));
        prop_assert_eq!(obs, &obs_from_state(o.state(), i, sc.extras)[..]);
        // §7: the centre is the agent; the orthogonal cells mirror the mask.
        prop_assert_eq!(obs[8], 1.0);
        prop_assert!(av[action::STAY]);
        for (idx, a) in [
            (5, action::X_MINUS),
            (11, action::X_PLUS),
            (7, action::Y_MINUS),
            (9, action::Y_PLUS),
        ] {
            prop_assert_eq!(obs[idx], if av[a] { 0.0 } else { 1.0 });
        }
    }
    prop_assert!(
        o.state()
            .iter()
            .all(|&v| clean(v) && (0.0..=1.0).contains(&v))
    );
    for v in [o.utilization, o.jfi, o.cv, o.team_reward] {
        prop_assert!(clean(v));
    }
    prop_assert!((0.25..=1.0).contains(&o.jfi) && (0.0..=2.0).contains(&o.cv));
    prop_assert_eq!(o.terminated, false);
    prop_assert_eq!(o.truncated, o.t == sc.episode_limit);
    prop_assert_eq!(o.episode.is_some(), o.truncated);
    Ok(())
}

/// §4's consequences, checked on one step from positions `p` with actions `a`.
fn check_movement(
    p: &[Cell; N_AGENTS],
    a: &[usize; N_AGENTS],
    o: &StepOutcome,
) -> Result<(), TestCaseError> {
    for i in 0..N_AGENTS {
        prop_assert_eq!(o.moved[i], o.positions[i] != p[i]);
        if o.moved[i] {
            let (dx, dy) = action::DELTAS[a[i]];
            prop_assert_eq!(p[i].offset(dx, dy), Some(o.positions[i]));
            // A cell held at the start of the step is never entered in it.
            prop_assert!(
                !p.contains(&o.positions[i]),
                "agent {} entered a vacated cell",
                i
            );
        }
        if a[i] == action::STAY {
            prop_assert!(!o.moved[i]);
        }
    }
    let before = p.iter().position(|&c| c == o.resource);
    if let Some(k) = before {
        // The occupant keeps R while it stays; if it leaves, R is idle for this step.
        if a[k] == action::STAY {
            prop_assert_eq!(o.occupant, Some(k));
        } else if o.moved[k] {
            prop_assert_eq!(o.occupant, None);
        }
    }
    let r: f64 = o.rewards.iter().sum();
    prop_assert_eq!(r, o.team_reward);
    prop_assert_eq!(o.team_reward, if o.occupant.is_some() { 1.0 } else { 0.0 });
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn episodes_keep_every_invariant(
        seed in any::<u64>(),
        limit in 1u32..40,
        extras in any::<bool>(),
        plan in actions(45),
    ) {
        let sc = Scenario { episode_limit: limit, extras };
        let mut env = Jobs::new(sc).unwrap();
        let mut o = env.reset(seed);
        check_outcome(&o, &sc)?;
        let mut team_return = 0.0;
        for a in &plan {
            if o.truncated {
                let before = env.clone();
                prop_assert_eq!(env.step(a), Err(JobsError::EpisodeOver));
                prop_assert_eq!(&env, &before);
                break;
            }
            let p = o.positions;
            // A masked action is legal and acts exactly as stay (§6).
            let masked: [usize; N_AGENTS] =
                std::array::from_fn(|i| if o.avail[i][a[i]] { a[i] } else { action::STAY });
            let mut twin = env.clone();
            let next = env.step(a).unwrap();
            prop_assert_eq!(&twin.step(&masked).unwrap(), &next);
            check_movement(&p, a, &next)?;
            check_outcome(&next, &sc)?;
            prop_assert_eq!(next.t, o.t + 1);
            team_return += next.team_reward;
            prop_assert_eq!(f64::from(next.workloads.iter().sum::<u32>()), team_return);
            o = next;
        }
    }

    #[test]
    fn same_seed_and_actions_same_episode(seed in any::<u64>(), plan in actions(30)) {
        let run = || {
            let mut env = Jobs::new(Scenario::default()).unwrap();
            let mut outs = vec![env.reset(seed)];
            outs.extend(plan.iter().map(|a| env.step(a).unwrap()));
            outs
        };
        prop_assert_eq!(run(), run());
    }

    #[test]
    fn reset_layouts_are_legal(seed in any::<u64>()) {
        let o = Jobs::new(Scenario::default()).unwrap().reset(seed);
        prop_assert!(distinct(&o.positions) && o.positions.iter().all(|&p| in_grid(p)));
        prop_assert!((1..=3).contains(&o.resource.x) && (1..=3).contains(&o.resource.y));
        prop_assert_eq!((o.t, o.workloads, o.moved), (0, [0; N_AGENTS], [false; N_AGENTS]));
    }

    /// §9: the ranges, the identity JFI = n / (n + (n − 1)·CV²), and scale-freeness, which
    /// is bit-exact here because each is one correctly rounded division of exact integers.
    #[test]
    fn signals_are_bounded_consistent_and_scale_free(
        w in prop::array::uniform4(0u32..250_000),
        k in 1u32..4,
    ) {
        let (j, v) = (jain_index(&w), cv(&w));
        prop_assert!((0.25..=1.0).contains(&j) && (0.0..=2.0).contains(&v));
        prop_assert!((j - 4.0 / (4.0 + 3.0 * v * v)).abs() < 1e-12);
        let scaled = w.map(|x| x * k);
        prop_assert_eq!(jain_index(&scaled).to_bits(), j.to_bits());
        prop_assert_eq!(cv(&scaled).to_bits(), v.to_bits());
    }
}
