//! Action rules: how an agent's action is chosen from its network's outputs (greedy,
//! EPyMARL's ε-greedy, a draw from the masked softmax), and [`act_team`], the one step of a
//! whole team that the in-process trainer and the actors share (the lockstep bit-equality
//! depends on the two acting identically).

use fairgne_hospital::{N_ACTIONS, N_AGENTS};

use crate::qnet::{AgentLayout, StepScratch, agent_step};
use crate::real::Real;
use crate::rng::Rng;

/// Greedy action among the available ones (first maximum on ties, like
/// `torch.argmax`); action 0 (noop) if none is marked available.
pub fn greedy<T: Real>(q: &[T], avail: &[bool]) -> usize {
    let mut best: Option<(usize, T)> = None;
    for (a, (&v, &ok)) in q.iter().zip(avail).enumerate() {
        if ok && best.is_none_or(|(_, b)| v > b) {
            best = Some((a, v));
        }
    }
    best.map_or(0, |(a, _)| a)
}

/// EPyMARL's ε-greedy selector for one agent: one uniform draw; below ε a
/// uniformly random *available* action, otherwise the masked argmax.
pub fn epsilon_greedy<T: Real>(q: &[T], avail: &[bool], epsilon: f64, rng: &mut Rng) -> usize {
    if rng.next_f64() < epsilon {
        rng.choose_set(avail).unwrap_or(0)
    } else {
        greedy(q, avail)
    }
}

/// The `1e-10` inside EPyMARL's `log(p + ·)` (log-probabilities and entropy).
pub const LOG_EPS: f64 = 1e-10;

/// A softmax over the available actions (the policy head of MAPPO/IPPO): unavailable
/// actions get probability exactly 0, as with EPyMARL's logits of −1e10. With none
/// available the distribution is uniform over all (EPyMARL's softmax of all −1e10).
pub fn masked_softmax<T: Real>(logits: &[T], avail: &[bool], p: &mut [f64]) {
    let max = logits
        .iter()
        .zip(avail)
        .filter(|&(_, &ok)| ok)
        .map(|(&z, _)| z.to_f64())
        .fold(f64::NEG_INFINITY, f64::max);
    if max == f64::NEG_INFINITY {
        p.fill(1.0 / p.len() as f64);
        return;
    }
    let mut sum = 0.0;
    for ((pi, &z), &ok) in p.iter_mut().zip(logits).zip(avail) {
        *pi = if ok { (z.to_f64() - max).exp() } else { 0.0 };
        sum += *pi;
    }
    for pi in p.iter_mut() {
        *pi /= sum;
    }
}

/// One draw from the masked softmax of `logits` (one uniform, inverse CDF) and the drawn
/// action's `ln(p + 1e-10)`: how MAPPO/IPPO actors act (EPyMARL's `soft_policies`, no ε).
pub fn sample_policy<T: Real>(logits: &[T], avail: &[bool], rng: &mut Rng) -> (usize, f64) {
    let mut p = [0.0f64; 32];
    assert!(logits.len() <= p.len(), "sample_policy: at most 32 actions");
    let p = &mut p[..logits.len()];
    masked_softmax(logits, avail, p);
    let u = rng.next_f64();
    let mut acc = 0.0;
    let mut pick = None;
    for (a, &pa) in p.iter().enumerate() {
        if pa > 0.0 {
            acc += pa;
            pick = Some(a);
            if u < acc {
                break;
            }
        }
    }
    let a = pick.unwrap_or(0);
    (a, (p[a] + LOG_EPS).ln())
}

/// How an episode's actions are chosen from the agent network's outputs: one rule for the
/// in-process trainer and the actors, so the two draw the same actions from the same stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionRule {
    /// QMIX: ε-greedy over the available actions' Q-values.
    EpsilonGreedy(f64),
    /// MAPPO/IPPO: one draw from the masked softmax of the logits; the drawn action's
    /// log-probability is recorded with the episode (the behaviour policy's).
    Sample,
    /// The highest available output (the most probable action of a policy).
    Greedy,
}

impl ActionRule {
    /// One agent's action from its outputs `q` and availability `avail`, and the action's
    /// behaviour log-probability (0 unless [`ActionRule::Sample`]). ε-greedy and sampling
    /// draw exactly one uniform from `rng` (ε-greedy a second one when it explores);
    /// greedy draws none.
    pub fn choose<T: Real>(self, q: &[T], avail: &[bool], rng: &mut Rng) -> (usize, f32) {
        match self {
            ActionRule::EpsilonGreedy(epsilon) => (epsilon_greedy(q, avail, epsilon, rng), 0.0),
            ActionRule::Sample => {
                let (a, logp) = sample_policy(q, avail, rng);
                (a, logp as f32)
            }
            ActionRule::Greedy => (greedy(q, avail), 0.0),
        }
    }
}

/// One step of a whole team: the agent network's forward for all agents at once (the
/// GRU state `h` advanced in place, `q` receiving the outputs), then each agent's action by
/// `rule` among `avail(agent)`, agents in order, from the one stream `rng`. Returns the
/// actions and their behaviour log-probabilities (0 unless sampling). The in-process
/// trainer and the actors both act through this function, so the same weights, inputs and
/// stream give the same actions in both (the lockstep test's bit-equality).
#[allow(clippy::too_many_arguments)]
pub fn act_team(
    layout: &AgentLayout,
    params: &[f32],
    x: &[f32],
    h: &mut [f32],
    q: &mut [f32],
    scratch: &mut StepScratch<f32>,
    avail: impl Fn(usize) -> [bool; N_ACTIONS],
    rule: ActionRule,
    rng: &mut Rng,
) -> ([usize; N_AGENTS], [f32; N_AGENTS]) {
    debug_assert_eq!(layout.dims.n_actions, N_ACTIONS);
    agent_step(layout, params, x, h, q, scratch);
    choose_team(q, avail, rule, rng)
}

/// The team's actions from its outputs `q` (`N_AGENTS × N_ACTIONS`): each agent's by
/// `rule` among `avail(agent)`, agents in order, from the one stream `rng` (what
/// [`act_team`] draws after its forward step; batched evaluation calls it per episode).
pub fn choose_team(
    q: &[f32],
    avail: impl Fn(usize) -> [bool; N_ACTIONS],
    rule: ActionRule,
    rng: &mut Rng,
) -> ([usize; N_AGENTS], [f32; N_AGENTS]) {
    let mut actions = [0usize; N_AGENTS];
    let mut logp = [0.0f32; N_AGENTS];
    for a in 0..N_AGENTS {
        let q = &q[a * N_ACTIONS..(a + 1) * N_ACTIONS];
        (actions[a], logp[a]) = rule.choose(q, &avail(a), rng);
    }
    (actions, logp)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_softmax_on_hand_made_logits() {
        let mut p = [0.0; 4];
        // ln 1, ln 3 available; the large logit is masked out.
        masked_softmax(
            &[0.0f64, 3f64.ln(), 50.0, 1.0],
            &[true, true, false, false],
            &mut p,
        );
        assert!(
            (p[0] - 0.25).abs() < 1e-15 && (p[1] - 0.75).abs() < 1e-15,
            "{p:?}"
        );
        assert_eq!((p[2], p[3]), (0.0, 0.0));
        masked_softmax(&[1.0f64, 2.0, 3.0, 4.0], &[false; 4], &mut p);
        assert_eq!(p, [0.25; 4]);
    }

    #[test]
    fn sampling_draws_only_available_actions_at_their_probabilities() {
        let logits = [0.0f32, 3f32.ln(), 9.0, 0.0];
        let avail = [true, true, false, false];
        let mut rng = Rng::derive(7, 0);
        let mut counts = [0u32; 4];
        for _ in 0..40_000 {
            let (a, logp) = sample_policy(&logits, &avail, &mut rng);
            counts[a] += 1;
            let want = if a == 0 { 0.25f64 } else { 0.75 };
            assert!((logp - (want + LOG_EPS).ln()).abs() < 1e-6, "{a} {logp}");
        }
        assert_eq!((counts[2], counts[3]), (0, 0));
        let share = counts[1] as f64 / 40_000.0;
        assert!((share - 0.75).abs() < 0.01, "{counts:?}");
    }

    #[test]
    fn greedy_respects_the_mask_and_epsilon_explores_only_available() {
        let q = [5.0f32, 9.0, 1.0, 7.0];
        assert_eq!(greedy(&q, &[true, false, true, true]), 3);
        assert_eq!(greedy(&q, &[false, false, false, false]), 0);
        let mut rng = Rng::seed_from_u64(4);
        let avail = [true, false, true, false];
        let mut seen = [0; 4];
        for _ in 0..400 {
            seen[epsilon_greedy(&q, &avail, 1.0, &mut rng)] += 1;
        }
        assert_eq!((seen[1], seen[3]), (0, 0));
        assert!(seen[0] > 150 && seen[2] > 150, "{seen:?}");
        assert_eq!(
            epsilon_greedy(&q, &[false, true, true, false], 0.0, &mut rng),
            1
        );
    }
}
