//! What loaded state must satisfy (issue #25), so that a checksum-valid but impossible state
//! is refused at start instead of quietly losing or double-counting what was acknowledged:
//! checked on the snapshot, on every log record against the state before it, and on the
//! state the log replays to. A violation is an error saying what and where.

use crate::dedup::ActorSeen;
use crate::state::{Delta, LambdaPoint, Persisted, RecentEpisode};

/// Incarnation 0 is the one state from before incarnations was migrated into
/// (`PersistedV1`): its `low` is whatever the old record held, not a count of this state's.
const LEGACY_INCARNATION: u64 = 0;

/// The invariants of one state.
pub fn check_state(p: &Persisted) -> Result<(), String> {
    let mut counted = 0u64;
    for (actor, seen) in &p.dedup {
        counted = counted.saturating_add(check_actor(actor, seen)?);
    }
    if counted > p.counters.accepted {
        return Err(format!(
            "the dedup records hold {counted} counted episode ids, more than the {} accepted",
            p.counters.accepted
        ));
    }
    let (lambda, lambda_max) = (p.dual.lambda, p.config.lambda_max);
    if !(lambda.is_finite() && (0.0..=lambda_max).contains(&lambda)) {
        return Err(format!("λ = {lambda} is outside [0, λ_max = {lambda_max}]"));
    }
    for (i, e) in p.window.iter().enumerate() {
        check_window_entry(e)
            .map_err(|why| format!("the recent-episode window's entry {i}: {why}"))?;
    }
    let recent = &p.history.recent;
    for (a, b) in recent.iter().zip(recent.iter().skip(1)) {
        check_points(a, b)?;
    }
    if let Some(last) = recent.back()
        && (last.version > p.dual.version
            || (last.version == p.dual.version && last.lambda.to_bits() != lambda.to_bits()))
    {
        return Err(format!(
            "version {} is λ = {} in the history but the state is version {} with λ = {lambda}",
            last.version, last.lambda, p.dual.version
        ));
    }
    Ok(())
}

/// One entry of the recent-episode window: what an accepted episode can have (its summary
/// was validated on the way in, `EpisodeSummary::validate`).
fn check_window_entry(e: &RecentEpisode) -> Result<(), String> {
    if !(e.final_jfi.is_finite() && (0.0..=1.0).contains(&e.final_jfi)) {
        return Err(format!("final_jfi = {} is outside [0, 1]", e.final_jfi));
    }
    if !e.ret.is_finite() {
        return Err(format!("return = {} is not finite", e.ret));
    }
    if e.length == 0 {
        return Err("length 0: an episode has at least one round".into());
    }
    Ok(())
}

/// Two successive points of the λ history: versions never go back (an update that leaves
/// λ where it was, at 0 or λ_max, keeps the version), and one version is one λ.
fn check_points(a: &LambdaPoint, b: &LambdaPoint) -> Result<(), String> {
    if b.version < a.version {
        return Err(format!(
            "the λ history goes back from version {} to {}",
            a.version, b.version
        ));
    }
    if b.version == a.version && a.lambda.to_bits() != b.lambda.to_bits() {
        return Err(format!(
            "version {} names two values of λ in the history: {} and {}",
            a.version, a.lambda, b.lambda
        ));
    }
    Ok(())
}

/// One actor's dedup record; returns the episode ids it counts (the legacy incarnation's
/// aside).
fn check_actor(actor: &str, seen: &ActorSeen) -> Result<u64, String> {
    let mut counted = 0u64;
    for (&inc, s) in &seen.incarnations {
        if seen.retired.contains(&inc) {
            return Err(format!(
                "actor {actor:?} incarnation {inc} is both live and retired"
            ));
        }
        if s.first > s.low {
            return Err(format!(
                "actor {actor:?} incarnation {inc}: first {} is above low {}",
                s.first, s.low
            ));
        }
        if s.bits.first().is_some_and(|w| w & 1 == 1) {
            return Err(format!(
                "actor {actor:?} incarnation {inc}: id low = {} is marked counted, but low is the first uncounted id",
                s.low
            ));
        }
        if inc != LEGACY_INCARNATION {
            let bits: u64 = s.bits.iter().map(|w| u64::from(w.count_ones())).sum();
            counted = counted.saturating_add(s.low - s.first).saturating_add(bits);
        }
    }
    Ok(counted)
}

/// What one log record may change of the state before it: counters and updates only grow,
/// a version never goes back and never names a second λ, history versions increase, and an
/// incarnation's counted prefix never shrinks.
pub fn check_step(before: &Persisted, d: &Delta) -> Result<(), String> {
    let (b, a) = (&before.counters, &d.counters);
    for (name, old, new) in [
        ("accepted", b.accepted, a.accepted),
        ("duplicates", b.duplicates, a.duplicates),
        ("refused_episodes", b.refused_episodes, a.refused_episodes),
        ("refused_batches", b.refused_batches, a.refused_batches),
        ("updates", before.dual.updates, d.dual.updates),
    ] {
        if new < old {
            return Err(format!("counter {name} goes back from {old} to {new}"));
        }
    }
    let (lambda, lambda_max) = (d.dual.lambda, before.config.lambda_max);
    if !(lambda.is_finite() && (0.0..=lambda_max).contains(&lambda)) {
        return Err(format!("λ = {lambda} is outside [0, λ_max = {lambda_max}]"));
    }
    let (v0, v1) = (before.dual.version, d.dual.version);
    if v1 < v0 {
        return Err(format!("the version goes back from {v0} to {v1}"));
    }
    if v1 == v0 && before.dual.lambda.to_bits() != d.dual.lambda.to_bits() {
        return Err(format!(
            "version {v0} names two values of λ: {} and {}",
            before.dual.lambda, d.dual.lambda
        ));
    }
    let mut prev = before.history.recent.back();
    for p in &d.points {
        if let Some(a) = prev {
            check_points(a, p)?;
        }
        prev = Some(p);
    }
    for (actor, new) in &d.actors {
        let Some(old) = before.dedup.get(actor) else {
            continue;
        };
        for (inc, s) in &new.incarnations {
            if let Some(o) = old.incarnations.get(inc)
                && (s.low < o.low || s.first != o.first)
            {
                return Err(format!(
                    "actor {actor:?} incarnation {inc} goes from [first {}, low {}) to [first {}, low {})",
                    o.first, o.low, s.first, s.low
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dedup::IncarnationSeen;
    use crate::state::{Counters, History};
    use fairgne_core::dual::{DualConfig, DualController};

    fn state() -> Persisted {
        let mut seen = ActorSeen::default();
        let mut inc = IncarnationSeen::new(100, 1);
        for id in [100, 101, 103] {
            inc.insert(id);
        }
        seen.incarnations.insert(7, inc);
        let cfg = DualConfig::default();
        let mut dual = DualController::new(cfg.clone()).unwrap().state().clone();
        dual.lambda = 0.5;
        dual.version = 2;
        Persisted {
            config: cfg,
            dual,
            counters: Counters {
                accepted: 3,
                ..Counters::default()
            },
            dedup: [("a".to_string(), seen)].into(),
            history: History {
                min: 0.0,
                max: 0.5,
                sum: 0.75,
                recent: [(1, 0.25), (2, 0.5)]
                    .map(|(version, lambda)| LambdaPoint {
                        version,
                        lambda,
                        tau: 0.85,
                        g_bar: 0.0,
                        update: version,
                    })
                    .into(),
            },
            window: Default::default(),
            seq: 5,
        }
    }

    fn delta(p: &Persisted) -> Delta {
        Delta {
            seq: p.seq + 1,
            dual: p.dual.clone(),
            counters: p.counters.clone(),
            actors: Vec::new(),
            history_min: p.history.min,
            history_max: p.history.max,
            history_sum: p.history.sum,
            points: Vec::new(),
            window: Vec::new(),
        }
    }

    /// A broken invariant: the words its error must contain, and how to break it.
    type Case<T> = (&'static str, fn(&mut T));

    #[test]
    fn a_consistent_state_passes() {
        let p = state();
        check_state(&p).unwrap();
        check_step(&p, &delta(&p)).unwrap();
    }

    #[test]
    fn each_broken_invariant_of_a_state_is_named() {
        let entry = RecentEpisode {
            final_jfi: 0.5,
            success: true,
            constraint_ok: false,
            kkt_ok: true,
            ret: 1.0,
            length: 10,
            lambda_lag: 0,
        };
        // A good entry, then the one under test.
        let window = |p: &mut Persisted, e: RecentEpisode| {
            p.window.push_back(RecentEpisode {
                final_jfi: 0.9,
                ..entry
            });
            p.window.push_back(e);
        };
        let mut ok = state();
        window(&mut ok, entry);
        check_state(&ok).unwrap();
        for (want, e) in [
            (
                "window's entry 1: final_jfi = 5 is outside [0, 1]",
                RecentEpisode {
                    final_jfi: 5.0,
                    ..entry
                },
            ),
            (
                "window's entry 1: final_jfi = NaN",
                RecentEpisode {
                    final_jfi: f64::NAN,
                    ..entry
                },
            ),
            (
                "window's entry 1: return = inf is not finite",
                RecentEpisode {
                    ret: f64::INFINITY,
                    ..entry
                },
            ),
            (
                "window's entry 1: length 0",
                RecentEpisode { length: 0, ..entry },
            ),
        ] {
            let mut p = state();
            window(&mut p, e);
            let err = check_state(&p).unwrap_err();
            assert!(err.contains(want), "{err} (wanted {want:?})");
        }
        let cases: [Case<Persisted>; 6] = [
            ("more than the 3 accepted", |p| {
                p.dedup
                    .get_mut("a")
                    .unwrap()
                    .incarnations
                    .get_mut(&7)
                    .unwrap()
                    .bits = vec![0b110];
            }),
            ("first 100 is above low 99", |p| {
                p.dedup
                    .get_mut("a")
                    .unwrap()
                    .incarnations
                    .get_mut(&7)
                    .unwrap()
                    .low = 99;
            }),
            ("both live and retired", |p| {
                p.dedup.get_mut("a").unwrap().retired.push_back(7);
            }),
            ("more than the 3 accepted", |p| {
                p.dedup
                    .get_mut("a")
                    .unwrap()
                    .incarnations
                    .get_mut(&7)
                    .unwrap()
                    .low = 5000;
            }),
            ("goes back from version 1 to 0", |p| {
                p.history.recent[1].version = 0;
            }),
            ("version 2 is λ = 0.5 in the history", |p| {
                p.dual.lambda = 0.75;
            }),
        ];
        for (want, break_it) in cases {
            let mut p = state();
            break_it(&mut p);
            let e = check_state(&p).unwrap_err();
            assert!(e.contains(want), "{e} (wanted {want:?})");
        }
    }

    #[test]
    fn each_broken_invariant_of_a_step_is_named() {
        let p = state();
        let cases: [Case<Delta>; 6] = [
            ("λ = NaN is outside [0, λ_max = 20]", |d| {
                d.dual.lambda = f64::NAN
            }),
            ("counter accepted goes back from 3 to 2", |d| {
                d.counters.accepted = 2
            }),
            ("the version goes back from 2 to 1", |d| d.dual.version = 1),
            ("version 2 names two values of λ", |d| {
                d.dual.lambda = 0.125
            }),
            ("version 2 names two values of λ in the history", |d| {
                d.points.push(LambdaPoint {
                    version: 2,
                    lambda: 0.625,
                    tau: 0.85,
                    g_bar: 0.0,
                    update: 3,
                });
            }),
            (
                "goes from [first 100, low 102) to [first 100, low 100)",
                |d| {
                    d.actors.push((
                        "a".to_string(),
                        ActorSeen {
                            incarnations: [(7, IncarnationSeen::new(100, 9))].into(),
                            retired: Default::default(),
                        },
                    ));
                },
            ),
        ];
        for (want, break_it) in cases {
            let mut d = delta(&p);
            break_it(&mut d);
            let e = check_step(&p, &d).unwrap_err();
            assert!(e.contains(want), "{e} (wanted {want:?})");
        }
    }
}
