//! The fast QMIX path against the naive reference and finite differences.

use fairgne_core::qnet::{AgentDims, StepScratch, agent_step};
use fairgne_core::rng::Rng;

use crate::mixer::mixer_dq;
use crate::qmix::{LossConfig, QmixLayout, Workspace, loss_and_grad};
use crate::recurrent::{Batch, agent_q_all};
use crate::reference;

const N: usize = 3;
const A: usize = 4;
const OBS: usize = 5;

fn tiny_layout() -> QmixLayout {
    let dims = AgentDims {
        obs_dim: OBS,
        n_agents: N,
        n_actions: A,
        hidden: 6,
        last_action: false,
    };
    QmixLayout::new(dims, 4, 5, N * OBS)
}

/// A random batch of three episodes with lengths 4 (terminated), 2 (truncated), 3
/// (truncated), padded to 4 transitions.
fn random_batch(layout: &QmixLayout, rng: &mut Rng) -> Batch<f64> {
    random_batch_for(layout.agent.dims, layout.mixer.dims.state_dim, rng)
}

/// [`random_batch`] for any agent shapes and state width (the PPO tests use it too).
pub(crate) fn random_batch_for(d: AgentDims, s: usize, rng: &mut Rng) -> Batch<f64> {
    let (obs, na) = (d.obs_dim, d.n_actions);
    let (b, tt) = (3, 4);
    let lens = [4, 2, 3];
    let inp = d.input_dim();
    let mut batch = Batch {
        episodes: b,
        steps: tt,
        inputs: vec![0.0; (tt + 1) * b * N * inp],
        states: vec![0.0; (tt + 1) * b * s],
        avail: vec![false; (tt + 1) * b * N * na],
        actions: vec![0; tt * b * N],
        rewards: vec![0.0; tt * b],
        terminated: vec![0.0; tt * b],
        mask: vec![0.0; tt * b],
    };
    for t in 0..=tt {
        for e in 0..b {
            for a in 0..N {
                let row = (t * b + e) * N + a;
                for k in 0..obs {
                    batch.inputs[row * inp + k] = if rng.next_f64() < 0.5 {
                        1.0
                    } else {
                        rng.next_f64()
                    };
                }
                batch.inputs[row * inp + obs + a] = 1.0;
                batch.avail[row * na] = true;
                for u in 1..na {
                    batch.avail[row * na + u] = rng.next_f64() < 0.6;
                }
            }
            for k in 0..s {
                batch.states[(t * b + e) * s + k] = 2.0 * rng.next_f64() - 1.0;
            }
            if t < tt {
                let m = t * b + e;
                batch.mask[m] = if t < lens[e] { 1.0 } else { 0.0 };
                batch.rewards[m] = 3.0 * rng.next_f64();
                batch.terminated[m] = if e == 0 && t == lens[0] - 1 { 1.0 } else { 0.0 };
                for a in 0..N {
                    let row = (t * b + e) * N + a;
                    let avail: Vec<bool> = (0..na).map(|u| batch.avail[row * na + u]).collect();
                    batch.actions[row] = rng.choose_set(&avail).unwrap() as u32;
                }
            }
        }
    }
    batch
}

fn cfg() -> LossConfig {
    LossConfig {
        gamma: 0.99,
        double_q: true,
        threads: 1,
    }
}

#[test]
fn fast_loss_equals_the_naive_reference() {
    let layout = tiny_layout();
    let mut rng = Rng::seed_from_u64(11);
    for trial in 0..3 {
        let p: Vec<f64> = layout.init(&mut rng);
        let tp: Vec<f64> = layout.init(&mut rng);
        let batch = random_batch(&layout, &mut rng);
        for double_q in [true, false] {
            let c = LossConfig {
                double_q,
                threads: 1 + trial % 2,
                ..cfg()
            };
            let mut ws = Workspace::default();
            let fast = loss_and_grad(&layout, &p, &tp, &batch, &c, &mut ws, None);
            let (slow, ys) = reference::loss(&layout, &p, &tp, &batch, 0.99, double_q);
            assert!(
                (fast.loss - slow).abs() < 1e-12 * slow.max(1.0),
                "{} vs {slow}",
                fast.loss
            );
            for ((y, r), m) in ws.targets.iter().zip(&ys).zip(&batch.mask) {
                if *m != 0.0 {
                    assert!((y - r).abs() < 1e-12, "{y} vs {r}");
                }
            }
        }
    }
}

pub(crate) fn to32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

pub(crate) fn batch_f32(batch: &Batch<f64>) -> Batch<f32> {
    Batch {
        episodes: batch.episodes,
        steps: batch.steps,
        inputs: to32(&batch.inputs),
        states: to32(&batch.states),
        avail: batch.avail.clone(),
        actions: batch.actions.clone(),
        rewards: to32(&batch.rewards),
        terminated: to32(&batch.terminated),
        mask: to32(&batch.mask),
    }
}

#[test]
fn f32_fast_path_agrees_with_f64_reference() {
    let layout = tiny_layout();
    let mut rng = Rng::seed_from_u64(5);
    let p: Vec<f64> = layout.init(&mut rng);
    let tp: Vec<f64> = layout.init(&mut rng);
    let batch = random_batch(&layout, &mut rng);
    let (slow, _) = reference::loss(&layout, &p, &tp, &batch, 0.99, true);
    let b32 = batch_f32(&batch);
    let mut ws = Workspace::default();
    let fast = loss_and_grad(&layout, &to32(&p), &to32(&tp), &b32, &cfg(), &mut ws, None);
    assert!(
        (fast.loss - slow).abs() < 1e-4 * slow.max(1.0),
        "{} vs {slow}",
        fast.loss
    );
}

/// The task's layer sizes (obs 73, 10 actions, GRU 64, mixer 32/64, state 219), where the
/// f32 products take the packing-free kernel (`fairgne_core::sgemm`).
fn full_layout() -> QmixLayout {
    let dims = AgentDims {
        obs_dim: 73,
        n_agents: N,
        n_actions: 10,
        hidden: 64,
        last_action: false,
    };
    QmixLayout::new(dims, 32, 64, 219)
}

#[test]
fn f32_gradient_at_full_size_agrees_with_f64() {
    let layout = full_layout();
    let mut rng = Rng::seed_from_u64(11);
    let p: Vec<f64> = layout.init(&mut rng);
    let tp: Vec<f64> = layout.init(&mut rng);
    let batch = random_batch(&layout, &mut rng);
    let mut g64 = vec![0.0; layout.len()];
    let slow = loss_and_grad(
        &layout,
        &p,
        &tp,
        &batch,
        &cfg(),
        &mut Workspace::default(),
        Some(&mut g64),
    );
    let b32 = batch_f32(&batch);
    let scale = g64.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    assert!(scale > 0.0);
    for threads in [1, 2] {
        let c = LossConfig { threads, ..cfg() };
        let mut g32 = vec![0.0f32; layout.len()];
        let fast = loss_and_grad(
            &layout,
            &to32(&p),
            &to32(&tp),
            &b32,
            &c,
            &mut Workspace::default(),
            Some(&mut g32),
        );
        assert!((fast.loss - slow.loss).abs() < 1e-4 * slow.loss.max(1.0));
        for (i, (&a, &b)) in g32.iter().zip(&g64).enumerate() {
            assert!(
                (f64::from(a) - b).abs() <= 1e-4 * scale + 1e-3 * b.abs(),
                "threads {threads}: parameter {i}: {a} vs {b} (scale {scale})"
            );
        }
    }
}

#[test]
fn gradient_matches_central_finite_differences_for_agent_and_mixer() {
    let layout = tiny_layout();
    let mut rng = Rng::seed_from_u64(3);
    let p: Vec<f64> = layout.init(&mut rng);
    let tp: Vec<f64> = layout.init(&mut rng);
    let batch = random_batch(&layout, &mut rng);
    let mut ws = Workspace::default();
    let mut grad = vec![0.0; layout.len()];
    loss_and_grad(&layout, &p, &tp, &batch, &cfg(), &mut ws, Some(&mut grad));
    // Two threads give the same gradient.
    let mut grad_two = vec![0.0; layout.len()];
    let two = LossConfig {
        threads: 2,
        ..cfg()
    };
    loss_and_grad(&layout, &p, &tp, &batch, &two, &mut ws, Some(&mut grad_two));
    for (a, b) in grad.iter().zip(&grad_two) {
        assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{a} vs {b}");
    }
    let h = 1e-6;
    let mut worst: f64 = 0.0;
    let mut pp = p.clone();
    for tensor in layout.tensors() {
        let mut tensor_norm: f64 = 0.0;
        for i in tensor.range() {
            tensor_norm = tensor_norm.max(grad[i].abs());
        }
        assert!(tensor_norm > 0.0, "{} has no gradient at all", tensor.name);
        for i in tensor.range() {
            pp[i] = p[i] + h;
            let up = loss_and_grad(&layout, &pp, &tp, &batch, &cfg(), &mut ws, None).loss;
            pp[i] = p[i] - h;
            let down = loss_and_grad(&layout, &pp, &tp, &batch, &cfg(), &mut ws, None).loss;
            pp[i] = p[i];
            let fd = (up - down) / (2.0 * h);
            // Relative to the larger of the two and a floor for near-zero entries.
            let rel = (fd - grad[i]).abs() / fd.abs().max(grad[i].abs()).max(1e-3);
            assert!(
                rel < 1e-3,
                "{}[{}]: analytic {} vs numeric {fd}",
                tensor.name,
                i - tensor.offset,
                grad[i]
            );
            worst = worst.max(rel);
        }
    }
    assert!(worst < 1e-5, "worst relative error {worst}");
}

#[test]
fn mixer_is_monotonic_in_every_agent_q() {
    let layout = tiny_layout();
    let mut rng = Rng::seed_from_u64(21);
    let s = layout.mixer.dims.state_dim;
    for _ in 0..20 {
        let p: Vec<f64> = layout.init(&mut rng);
        let m = 16;
        let states: Vec<f64> = (0..m * s).map(|_| 4.0 * rng.next_f64() - 2.0).collect();
        let q: Vec<f64> = (0..m * N).map(|_| 20.0 * rng.next_f64() - 10.0).collect();
        let (qtot, dq) = mixer_dq(&layout, &p, &states, &q);
        assert!(dq.iter().all(|&d| d >= 0.0), "{dq:?}");
        // And numerically: raising any q_a never lowers Q_tot.
        for i in 0..m * N {
            let mut q2 = q.clone();
            q2[i] += 0.5;
            let (qtot2, _) = mixer_dq(&layout, &p, &states, &q2);
            assert!(qtot2[i / N] >= qtot[i / N] - 1e-12);
        }
    }
}

#[test]
fn batched_unroll_equals_step_by_step_acting() {
    let layout = tiny_layout();
    let mut rng = Rng::seed_from_u64(8);
    let p: Vec<f64> = layout.init(&mut rng);
    let batch = random_batch(&layout, &mut rng);
    let q_all = agent_q_all(&layout.agent, &p, &batch);
    let inp = layout.agent.dims.input_dim();
    let rb = batch.episodes * N;
    let mut h = vec![0.0; rb * 6];
    let mut q = vec![0.0; rb * A];
    let mut scratch = StepScratch::default();
    for t in 0..=batch.steps {
        let x = &batch.inputs[t * rb * inp..(t + 1) * rb * inp];
        agent_step(&layout.agent, &p, x, &mut h, &mut q, &mut scratch);
        for (a, b) in q.iter().zip(&q_all[t * rb * A..(t + 1) * rb * A]) {
            assert!((a - b).abs() < 1e-12);
        }
    }
}

/// Hand-made two-step batch: every agent's Q is its fc2 bias (all other agent
/// weights 0); the mixer is |W1| = 0.5, b1 = 0, |W2| = 1/E, V = 0.25, so
/// Q_tot = 0.5·Σ_a q_a + 0.25 whenever that is positive.
#[test]
fn td_targets_on_a_hand_made_two_step_batch() {
    let dims = AgentDims {
        obs_dim: 1,
        n_agents: 2,
        n_actions: 3,
        hidden: 2,
        last_action: false,
    };
    let layout = QmixLayout::new(dims, 2, 2, 2);
    let mut p = vec![0.0f64; layout.len()];
    let (al, ml) = (&layout.agent, &layout.mixer);
    p[al.fc2_b.range()].copy_from_slice(&[1.0, 4.0, 2.0]); // Q(noop)=1, Q(1)=4, Q(2)=2
    p[ml.w1_b.range()].fill(0.5);
    p[ml.w2_b.range()].fill(0.5); // E = 2 → Σ_k |W2_k|·hid = hid
    p[ml.v_b.range()].fill(0.25);
    let mut tp = p.clone();
    tp[al.fc2_b.range()].copy_from_slice(&[10.0, 40.0, 20.0]); // target net: 10× the values
    // Episodes: 0 terminates after 2 steps; 1 is truncated after 2 steps (bootstraps);
    // 2 has one step (truncated) and one padded step.
    let (b, tt, n, a) = (3, 2, 2, 3);
    let inp = dims.input_dim();
    let mut batch = Batch {
        episodes: b,
        steps: tt,
        inputs: vec![0.0; (tt + 1) * b * n * inp],
        states: vec![0.0; (tt + 1) * b * 2],
        avail: vec![true; (tt + 1) * b * n * a],
        actions: vec![1; tt * b * n],
        rewards: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        terminated: vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        mask: vec![1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    };
    // At s_1 of episode 1, action 1 is unavailable for both agents: the double-Q
    // argmax must pick action 2 (online Q 2 > 1), giving target Q 20 per agent.
    for ag in 0..n {
        batch.avail[((b + 1) * n + ag) * a + 1] = false;
    }
    let mut ws = Workspace::default();
    let stats = loss_and_grad(&layout, &p, &tp, &batch, &cfg(), &mut ws, None);
    let qtot_next_full = 0.5 * 80.0 + 0.25; // both agents take action 1 → 40 each
    let qtot_next_masked = 0.5 * 40.0 + 0.25; // action 2 → 20 each
    let want = [
        1.0 + 0.99 * qtot_next_full,   // t=0, ep 0
        2.0 + 0.99 * qtot_next_masked, // t=0, ep 1 (mask at s_1)
        3.0 + 0.99 * qtot_next_full,   // t=0, ep 2
        4.0,                           // t=1, ep 0: terminated, no bootstrap
        5.0 + 0.99 * qtot_next_full,   // t=1, ep 1: truncated, bootstraps
        0.0,                           // t=1, ep 2: padding, never computed
    ];
    for (got, w) in ws.targets.iter().zip(want) {
        assert!((got - w).abs() < 1e-12, "{got} vs {w}");
    }
    let qtot = 0.5 * 8.0 + 0.25; // online: action 1 → 4 each
    let loss: f64 = want[..5]
        .iter()
        .map(|y| (qtot - y) * (qtot - y))
        .sum::<f64>()
        / 5.0;
    assert!((stats.loss - loss).abs() < 1e-9, "{} vs {loss}", stats.loss);
    assert_eq!(stats.mask_sum, 5.0);
}

/// A finite poison (reward 1e300: a finite f64 on the wire, infinite once the batch holds it
/// as f32) makes the update's loss non-finite: the update is skipped, the weights and the
/// update count stay as they were, and the next clean batch trains as usual.
#[test]
fn a_non_finite_loss_skips_the_update_and_leaves_the_weights_alone() {
    use crate::qmix_learner::QmixLearner;
    let q = fairgne_config::QmixConfig {
        hidden_dim: 8,
        mixing_embed_dim: 4,
        hypernet_embed: 8,
        batch_size: 4,
        buffer_size: 12,
        threads: 1,
        ..Default::default()
    };
    let scenario = fairgne_hospital::Scenario::default();
    let mut rng = fairgne_core::rng::Rng::seed_from_u64(4);
    let mut l = QmixLearner::new(&q, &scenario, &mut rng);
    let clean = batch_f32(&random_batch_for(
        l.layout.agent.dims,
        scenario.state_dim(),
        &mut rng,
    ));
    let mut poisoned = clean.clone();
    poisoned.rewards[0] = 1e300f64 as f32;
    let (params, updates) = (l.params.clone(), l.updates);
    let s = l.update(&poisoned);
    assert!(s.skipped && !s.loss.loss.is_finite(), "{s:?}");
    assert_eq!((&l.params, l.updates), (&params, updates));
    assert_eq!(l.adam.step, 0, "Adam saw nothing");
    let s = l.update(&clean);
    assert!(!s.skipped && s.loss.loss.is_finite());
    assert_ne!(l.params, params);
    assert!(l.params.iter().all(|x| x.is_finite()));
}
