//! The MAPPO/IPPO losses against plain f64 loops (one episode and agent at a time, the way
//! `ppo_learner.py` reads) and their gradients against central finite differences.

use fairgne_core::action::{LOG_EPS, masked_softmax};
use fairgne_core::qnet::{AgentDims, AgentLayout};
use fairgne_core::rng::Rng;

use crate::ppo::{
    CriticKind, CriticLayout, PpoLayout, PpoLossConfig, PpoWorkspace, advantages, compute_returns,
    critic_loss_and_grad, entropy, lagrangian_advantages, policy_loss_and_grad, prepare,
};
use crate::qmix_tests::{batch_f32, random_batch_for, to32};
use crate::recurrent::Batch;
use crate::reference::{agent_q, lin};

const N: usize = 3;
const A: usize = 4;
const OBS: usize = 5;
const S: usize = 7;

fn layout(kind: CriticKind) -> PpoLayout {
    let dims = AgentDims {
        obs_dim: OBS,
        n_agents: N,
        n_actions: A,
        hidden: 6,
        last_action: false,
    };
    PpoLayout {
        agent: AgentLayout::new(dims, 0),
        critic: CriticLayout::new(kind, OBS, S, N, 5),
        state_dim: S,
    }
}

fn cfg() -> PpoLossConfig {
    PpoLossConfig {
        gamma: 0.9,
        nstep: 2,
        eps_clip: 0.2,
        entropy_coef: 0.05,
    }
}

fn init(l: &PpoLayout, rng: &mut Rng) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut policy = vec![0.0; l.agent.len()];
    fairgne_core::qnet::init_uniform(&l.agent.tensors(), &mut policy, rng);
    (policy, l.critic.init(rng), l.critic.init(rng))
}

fn critic_value(cl: &CriticLayout, p: &[f64], x: &[f64]) -> f64 {
    let relu = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x.max(0.0)).collect() };
    let h1 = relu(lin(cl.fc1_w.of(p), cl.fc1_b.of(p), x));
    let h2 = relu(lin(cl.fc2_w.of(p), cl.fc2_b.of(p), &h1));
    lin(cl.fc3_w.of(p), cl.fc3_b.of(p), &h2)[0]
}

/// The critic's input for agent `a` of episode `e` at observation step `t`.
fn critic_input(l: &PpoLayout, batch: &Batch<f64>, t: usize, e: usize, a: usize) -> Vec<f64> {
    let b = batch.episodes;
    let inp = l.agent.dims.input_dim();
    let mut x = match l.critic.kind {
        CriticKind::Central => batch.states[(t * b + e) * S..(t * b + e + 1) * S].to_vec(),
        CriticKind::Local => {
            let row = (t * b + e) * N + a;
            batch.inputs[row * inp..row * inp + OBS].to_vec()
        }
    };
    let mut id = vec![0.0; N];
    id[a] = 1.0;
    x.extend(id);
    x
}

/// What the plain loops compute: targets G, critic loss, and the policy loss with
/// advantages from the `critic` passed in.
struct Naive {
    returns: Vec<f64>,
    /// A = G − V per padded row `(t·B + e)·n + a` (0 without a transition).
    adv: Vec<f64>,
    critic_loss: f64,
    policy_loss: f64,
}

fn naive(
    l: &PpoLayout,
    policy: &[f64],
    critic: &[f64],
    target: &[f64],
    batch: &Batch<f64>,
    old_logp: &[f64],
    c: &PpoLossConfig,
) -> Naive {
    let (b, tt) = (batch.episodes, batch.steps);
    let mut returns = vec![0.0; tt * b * N];
    let mut advs = vec![0.0; tt * b * N];
    let (mut closs, mut count) = (0.0, 0.0);
    for e in 0..b {
        let len = (0..tt).filter(|&t| batch.mask[t * b + e] != 0.0).count();
        let terminal = len > 0 && batch.terminated[(len - 1) * b + e] != 0.0;
        for a in 0..N {
            let vbar = |t: usize| critic_value(&l.critic, target, &critic_input(l, batch, t, e, a));
            for t in 0..len {
                let mut g = 0.0;
                let mut k = 0;
                while k < c.nstep && t + k < len {
                    g += c.gamma.powi(k as i32) * batch.rewards[(t + k) * b + e];
                    k += 1;
                }
                if t + c.nstep < len {
                    g += c.gamma.powi(c.nstep as i32) * vbar(t + c.nstep);
                } else if !terminal {
                    g += c.gamma.powi((len - t) as i32) * vbar(len);
                }
                let row = (t * b + e) * N + a;
                returns[row] = g;
                let v = critic_value(&l.critic, critic, &critic_input(l, batch, t, e, a));
                closs += (v - g) * (v - g);
                advs[row] = g - v;
                count += 1.0;
            }
        }
    }
    Naive {
        policy_loss: naive_policy(l, policy, batch, old_logp, &advs, c),
        returns,
        adv: advs,
        critic_loss: closs / count,
    }
}

/// The PPO policy loss in plain loops with the advantages `adv` (padded rows).
fn naive_policy(
    l: &PpoLayout,
    policy: &[f64],
    batch: &Batch<f64>,
    old_logp: &[f64],
    adv: &[f64],
    c: &PpoLossConfig,
) -> f64 {
    let (b, tt) = (batch.episodes, batch.steps);
    let logits = agent_q(&l.agent, policy, batch);
    let (mut ploss, mut count) = (0.0, 0.0);
    for t in 0..tt {
        for e in (0..b).filter(|&e| batch.mask[t * b + e] != 0.0) {
            for a in 0..N {
                let row = (t * b + e) * N + a;
                let avail = &batch.avail[row * A..(row + 1) * A];
                let mut p = [0.0; A];
                masked_softmax(&logits[t][e][a], avail, &mut p);
                let u = batch.actions[row] as usize;
                let ratio = ((p[u] + LOG_EPS).ln() - old_logp[row]).exp();
                let adv = adv[row];
                let surr = (ratio * adv).min(ratio.clamp(1.0 - c.eps_clip, 1.0 + c.eps_clip) * adv);
                ploss -= surr + c.entropy_coef * entropy(&p);
                count += 1.0;
            }
        }
    }
    ploss / count
}

/// Behaviour log-probabilities near the policy's own (ratios ≈ 0.6–1.6, some clipped).
fn behaviour(l: &PpoLayout, policy: &[f64], batch: &Batch<f64>, rng: &mut Rng) -> Vec<f64> {
    let (b, tt) = (batch.episodes, batch.steps);
    let logits = agent_q(&l.agent, policy, batch);
    let mut out = vec![0.0; tt * b * N];
    for t in 0..tt {
        for e in 0..b {
            for a in 0..N {
                let row = (t * b + e) * N + a;
                let mut p = [0.0; A];
                masked_softmax(
                    &logits[t][e][a],
                    &batch.avail[row * A..(row + 1) * A],
                    &mut p,
                );
                out[row] = (p[batch.actions[row] as usize] + LOG_EPS).ln() + rng.next_f64() - 0.5;
            }
        }
    }
    out
}

fn batch(l: &PpoLayout, rng: &mut Rng) -> Batch<f64> {
    random_batch_for(l.agent.dims, S, rng)
}

#[test]
fn fast_losses_equal_the_plain_loops() {
    let mut rng = Rng::seed_from_u64(5);
    for kind in [CriticKind::Central, CriticKind::Local] {
        let l = layout(kind);
        for _ in 0..3 {
            let (policy, critic, target) = init(&l, &mut rng);
            let batch = batch(&l, &mut rng);
            let old = behaviour(&l, &policy, &batch, &mut rng);
            let want = naive(&l, &policy, &critic, &target, &batch, &old, &cfg());
            let mut ws = PpoWorkspace::default();
            prepare(&l, &batch, &old, &mut ws);
            compute_returns(&l, &target, &cfg(), &mut ws);
            let closs = critic_loss_and_grad(&l, &critic, &mut ws, None);
            advantages(&mut ws);
            let ps = policy_loss_and_grad(&l, &policy, &cfg(), &mut ws, None);
            assert!(
                (closs - want.critic_loss).abs() < 1e-12,
                "{closs} vs {}",
                want.critic_loss
            );
            assert!(
                (ps.loss - want.policy_loss).abs() < 1e-12,
                "{} vs {}",
                ps.loss,
                want.policy_loss
            );
            // Every return the fast path computed is the naive one (same multiset: the
            // fast path holds them in packed order).
            let mut fast: Vec<f64> = ws.returns.clone();
            let mut slow: Vec<f64> = want.returns.iter().copied().filter(|&g| g != 0.0).collect();
            fast.retain(|&g| g != 0.0);
            fast.sort_by(f64::total_cmp);
            slow.sort_by(f64::total_cmp);
            assert_eq!(fast.len(), slow.len());
            for (f, s) in fast.iter().zip(&slow) {
                assert!((f - s).abs() < 1e-12, "{f} vs {s}");
            }
            assert!(ps.clip_fraction > 0.0 && ps.clip_fraction < 1.0, "{ps:?}");
            assert_eq!(ps.entries, (9 * N) as f64);
        }
    }
}

/// Worst relative error of `grad` against central differences of `f`.
fn fd_check(params: &mut [f64], grad: &[f64], mut f: impl FnMut(&[f64]) -> f64) -> f64 {
    let h = 1e-6;
    let mut worst: f64 = 0.0;
    for i in 0..params.len() {
        let x = params[i];
        params[i] = x + h;
        let up = f(params);
        params[i] = x - h;
        let down = f(params);
        params[i] = x;
        let fd = (up - down) / (2.0 * h);
        let err = (fd - grad[i]).abs() / (fd.abs().max(grad[i].abs()).max(1e-3));
        worst = worst.max(err);
    }
    worst
}

#[test]
fn gradients_agree_with_finite_differences() {
    let mut rng = Rng::seed_from_u64(9);
    for kind in [CriticKind::Central, CriticKind::Local] {
        let l = layout(kind);
        let (mut policy, mut critic, target) = init(&l, &mut rng);
        let batch = batch(&l, &mut rng);
        let old = behaviour(&l, &policy, &batch, &mut rng);
        let mut ws = PpoWorkspace::default();
        prepare(&l, &batch, &old, &mut ws);
        compute_returns(&l, &target, &cfg(), &mut ws);
        let mut gc = vec![0.0; critic.len()];
        critic_loss_and_grad(&l, &critic, &mut ws, Some(&mut gc));
        advantages(&mut ws);
        let mut gp = vec![0.0; policy.len()];
        policy_loss_and_grad(&l, &policy, &cfg(), &mut ws, Some(&mut gp));
        let mut ws2 = ws.clone();
        let worst = fd_check(&mut policy, &gp, |p| {
            policy_loss_and_grad(&l, p, &cfg(), &mut ws2, None).loss
        });
        assert!(
            worst < 1e-5,
            "{kind:?} policy: worst relative error {worst}"
        );
        let worst = fd_check(&mut critic, &gc, |p| {
            critic_loss_and_grad(&l, p, &mut ws2, None)
        });
        assert!(
            worst < 1e-5,
            "{kind:?} critic: worst relative error {worst}"
        );
        assert!(gp.iter().any(|&g| g != 0.0) && gc.iter().any(|&g| g != 0.0));
    }
}

#[test]
fn f32_losses_agree_with_f64() {
    let mut rng = Rng::seed_from_u64(3);
    let l = layout(CriticKind::Central);
    let (policy, critic, target) = init(&l, &mut rng);
    let batch = batch(&l, &mut rng);
    let old = behaviour(&l, &policy, &batch, &mut rng);
    let (f, batch32) = (to32, batch_f32(&batch));
    let run64 = {
        let mut ws = PpoWorkspace::default();
        prepare(&l, &batch, &old, &mut ws);
        compute_returns(&l, &target, &cfg(), &mut ws);
        let c = critic_loss_and_grad(&l, &critic, &mut ws, None);
        advantages(&mut ws);
        (
            c,
            policy_loss_and_grad(&l, &policy, &cfg(), &mut ws, None).loss,
        )
    };
    let run32 = {
        let mut ws = PpoWorkspace::<f32>::default();
        prepare(&l, &batch32, &f(&old), &mut ws);
        compute_returns(&l, &f(&target), &cfg(), &mut ws);
        let c = critic_loss_and_grad(&l, &f(&critic), &mut ws, None);
        advantages(&mut ws);
        (
            c,
            policy_loss_and_grad(&l, &f(&policy), &cfg(), &mut ws, None).loss,
        )
    };
    assert!(
        (run64.0 - run32.0).abs() < 1e-4 * run64.0.abs().max(1.0),
        "{run64:?} {run32:?}"
    );
    assert!(
        (run64.1 - run32.1).abs() < 1e-4 * run64.1.abs().max(1.0),
        "{run64:?} {run32:?}"
    );
}

#[test]
fn entropy_and_clipping_on_hand_made_inputs() {
    // Two of four actions available with equal logits: H = ln 2 (up to the 1e-10).
    let mut p = [0.0; 4];
    masked_softmax(
        &[0.3f64, 9.0, 0.3, -2.0],
        &[true, false, true, false],
        &mut p,
    );
    assert_eq!(p, [0.5, 0.0, 0.5, 0.0]);
    assert!((entropy(&p) - 2f64.ln()).abs() < 1e-9);
    // A deterministic policy has (almost) no entropy.
    masked_softmax(&[0.0f64, 1.0], &[false, true], &mut p[..2]);
    assert!(entropy(&p[..2]).abs() < 1e-9);
}

/// `ppo.constraint_shaping = "advantage"`: a cost critic (the value critic's code on the
/// costs instead of the rewards) and the policy on `(A_r − λ·A_c)/(1 + λ)`. Its targets and
/// loss against the plain loops, the Lagrangian policy loss against the plain loops on the
/// combined advantages, and both gradients against central finite differences.
#[test]
fn cost_critic_and_lagrangian_advantage_agree_with_plain_loops_and_finite_differences() {
    let lambda = 1.7;
    let mut rng = Rng::seed_from_u64(21);
    for kind in [CriticKind::Central, CriticKind::Local] {
        let l = layout(kind);
        let (mut policy, critic, target) = init(&l, &mut rng);
        let (mut cost_critic, cost_target) = (l.critic.init(&mut rng), l.critic.init(&mut rng));
        let batch = batch(&l, &mut rng);
        let mut cost_batch = batch.clone();
        for (c, &m) in cost_batch.rewards.iter_mut().zip(&batch.mask) {
            *c = m * (rng.next_f64() - 0.3);
        }
        let old = behaviour(&l, &policy, &batch, &mut rng);
        let want_r = naive(&l, &policy, &critic, &target, &batch, &old, &cfg());
        let want_c = naive(
            &l,
            &policy,
            &cost_critic,
            &cost_target,
            &cost_batch,
            &old,
            &cfg(),
        );
        let (mut ws, mut cws) = (PpoWorkspace::default(), PpoWorkspace::default());
        prepare(&l, &batch, &old, &mut ws);
        compute_returns(&l, &target, &cfg(), &mut ws);
        prepare(&l, &cost_batch, &old, &mut cws);
        compute_returns(&l, &cost_target, &cfg(), &mut cws);
        critic_loss_and_grad(&l, &critic, &mut ws, None);
        advantages(&mut ws);
        let mut gc = vec![0.0; cost_critic.len()];
        let closs = critic_loss_and_grad(&l, &cost_critic, &mut cws, Some(&mut gc));
        advantages(&mut cws);
        assert!(
            (closs - want_c.critic_loss).abs() < 1e-12,
            "{closs} vs {}",
            want_c.critic_loss
        );
        lagrangian_advantages(&mut ws, &cws, lambda);
        let mut gp = vec![0.0; policy.len()];
        let ps = policy_loss_and_grad(&l, &policy, &cfg(), &mut ws, Some(&mut gp));
        let adv: Vec<f64> = want_r
            .adv
            .iter()
            .zip(&want_c.adv)
            .map(|(r, c)| (r - lambda * c) / (1.0 + lambda))
            .collect();
        let want_p = naive_policy(&l, &policy, &batch, &old, &adv, &cfg());
        assert!(
            (ps.loss - want_p).abs() < 1e-12,
            "{kind:?}: {} vs {want_p}",
            ps.loss
        );
        // λ = 0 is the plain advantage.
        assert!(
            (want_p - want_r.policy_loss).abs() > 1e-6,
            "the cost moves the loss"
        );
        let mut ws2 = ws.clone();
        let worst = fd_check(&mut policy, &gp, |p| {
            policy_loss_and_grad(&l, p, &cfg(), &mut ws2, None).loss
        });
        assert!(
            worst < 1e-5,
            "{kind:?} Lagrangian policy: worst relative error {worst}"
        );
        let mut cws2 = cws.clone();
        let worst = fd_check(&mut cost_critic, &gc, |p| {
            critic_loss_and_grad(&l, p, &mut cws2, None)
        });
        assert!(
            worst < 1e-5,
            "{kind:?} cost critic: worst relative error {worst}"
        );
        assert!(gc.iter().any(|&g| g != 0.0));
    }
}
