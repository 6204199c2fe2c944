//! Median milliseconds per QMIX update at the task's shapes: 32 episodes × 50
//! transitions (51 observation steps) × 3 agents, obs 73 + 3 ids, state 219,
//! GRU 64, mixer 32/64, double Q, Adam, grad clip 10. Compare with
//! `bench/qmix_torch.py` (the same update in PyTorch on the same machine).
//!
//! `cargo bench -p fairgne-learner --bench qmix_update [-- ITERS]`; `DIRECT_GEMM=0` runs it
//! with `matrixmultiply` for every product (without `fairgne_core::sgemm`), for comparison;
//! `bench/qmix_vs_torch.sh` interleaves it with PyTorch.

use std::time::Instant;

use fairgne_config::QmixConfig;
use fairgne_core::qnet::{StepScratch, agent_step, epsilon_greedy};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, N_ACTIONS, N_AGENTS, Scenario};
use fairgne_learner::learner::Learner;
use fairgne_learner::qmix::Batch;
use fairgne_learner::replay::{Episode, EpisodeRecorder, Shaper, assemble};

fn random_batch(
    obs: usize,
    state: usize,
    input: usize,
    b: usize,
    tt: usize,
    rng: &mut Rng,
) -> Batch<f32> {
    let n = N_AGENTS;
    let mut batch = Batch {
        episodes: b,
        steps: tt,
        inputs: vec![0.0; (tt + 1) * b * n * input],
        states: vec![0.0; (tt + 1) * b * state],
        avail: vec![false; (tt + 1) * b * n * N_ACTIONS],
        actions: vec![0; tt * b * n],
        rewards: vec![0.0; tt * b],
        terminated: vec![0.0; tt * b],
        mask: vec![1.0; tt * b],
    };
    for row in 0..(tt + 1) * b * n {
        for k in 0..obs {
            batch.inputs[row * input + k] = if rng.next_f64() < 0.2 { 1.0 } else { 0.0 };
        }
        batch.inputs[row * input + obs + row % n] = 1.0;
        batch.avail[row * N_ACTIONS] = true;
        for u in 1..N_ACTIONS {
            batch.avail[row * N_ACTIONS + u] = rng.next_f64() < 0.5;
        }
    }
    for v in &mut batch.states {
        *v = if rng.next_f64() < 0.2 { 1.0 } else { 0.0 };
    }
    for r in 0..tt * b * n {
        let avail = &batch.avail[r * N_ACTIONS..(r + 1) * N_ACTIONS];
        batch.actions[r] = rng.choose_set(avail).unwrap() as u32;
    }
    for v in &mut batch.rewards {
        *v = rng.next_f32() * 4.0;
    }
    for e in 0..b {
        batch.terminated[(tt - 1) * b + e] = if e % 2 == 0 { 1.0 } else { 0.0 };
    }
    batch
}

/// 32 episodes of the real simulator under a uniformly random policy (the
/// first batches of training look like this: all truncated at 50 rounds).
fn rollout_batch(scenario: &Scenario, learner: &Learner, rng: &mut Rng) -> Batch<f32> {
    let mut env = Hospital::new(*scenario).unwrap();
    let mut eps = Vec::new();
    for _ in 0..32 {
        env.reset();
        let mut rec = EpisodeRecorder::new(scenario);
        rec.observe(&env);
        while !env.is_done() {
            let mut acts = [0usize; N_AGENTS];
            for (a, act) in acts.iter_mut().enumerate() {
                *act = rng.choose_set(&env.avail_actions(a)).unwrap();
            }
            let out = env.step(acts).unwrap();
            rec.step(acts, &out);
            rec.observe(&env);
        }
        eps.push(rec.finish());
    }
    let refs: Vec<&Episode> = eps.iter().collect();
    let mut batch = Batch::default();
    let shaper = Shaper::FairGne {
        lambda: 5.0,
        cost: fairgne_core::constraint::Cost::stepwise(0.85),
    };
    assemble(
        &learner.layout.agent.dims,
        scenario.state_dim(),
        &refs,
        shaper,
        false,
        &mut batch,
    );
    batch
}

/// This thread's time on a CPU (Linux schedstat), robust to other load on the machine.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let iters: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(40);
    let scenario = Scenario::default();
    let mut rng = Rng::seed_from_u64(1);
    if std::env::var("DIRECT_GEMM").is_ok_and(|v| v == "0") {
        fairgne_core::sgemm::set_enabled(false);
    }
    println!(
        "qmix update: batch 32 episodes x 50 transitions x {N_AGENTS} agents, obs {}+{N_AGENTS}, state {}, hidden 64, mixer 32/64",
        scenario.obs_dim(),
        scenario.state_dim()
    );
    let mut medians = Vec::new();
    let mut batch_rng = rng.clone();
    for threads in [1, 2] {
        for sparse in [true, false] {
            let q = QmixConfig {
                threads,
                ..QmixConfig::default()
            };
            let mut learner = Learner::new(&q, &scenario, &mut Rng::seed_from_u64(7));
            learner.set_sparse_inputs(sparse);
            let input = learner.layout.agent.dims.input_dim();
            // Same batch for every variant.
            let mut brng = batch_rng.clone();
            let batch = if std::env::var("SYNTHETIC").is_ok() {
                random_batch(
                    scenario.obs_dim(),
                    scenario.state_dim(),
                    input,
                    32,
                    50,
                    &mut brng,
                )
            } else {
                rollout_batch(&scenario, &learner, &mut brng)
            };
            if threads == 1 && sparse {
                let nz = batch.states.iter().filter(|&&v| v != 0.0).count();
                println!(
                    "batch: {} episodes x {} transitions; state density {:.3}",
                    batch.episodes,
                    batch.steps,
                    nz as f64 / batch.states.len() as f64
                );
            }
            for _ in 0..3 {
                learner.update(&batch);
            }
            let cpu0 = thread_cpu_ns();
            let mut ms: Vec<f64> = (0..iters)
                .map(|_| {
                    let t = Instant::now();
                    std::hint::black_box(learner.update(&batch));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            let cpu = match (cpu0, thread_cpu_ns()) {
                (Some(a), Some(b)) if threads == 1 => format!(
                    ", on-CPU {:.2} ms/update",
                    (b - a) as f64 / 1e6 / iters as f64
                ),
                _ => String::new(),
            };
            ms.sort_by(|a, b| a.total_cmp(b));
            let (med, p90) = (percentile(&ms, 0.5), percentile(&ms, 0.9));
            println!(
                "threads {threads} {}: median {med:.2} ms/update, p90 {p90:.2} ms{cpu} ({iters} updates, {} params)",
                if sparse {
                    "sparse inputs"
                } else {
                    "dense inputs "
                },
                learner.layout.len()
            );
            medians.push(med);
        }
    }
    // Later in training most episodes are short: 31 of 10 transitions and one of
    // 50 cost their real length (the batch is packed), not 32 × 50.
    for threads in [1, 2] {
        let q = QmixConfig {
            threads,
            ..QmixConfig::default()
        };
        let mut learner = Learner::new(&q, &scenario, &mut Rng::seed_from_u64(7));
        let mut brng = batch_rng.clone();
        let mut batch = rollout_batch(&scenario, &learner, &mut brng);
        for e in 1..batch.episodes {
            for t in 10..batch.steps {
                batch.mask[t * batch.episodes + e] = 0.0;
            }
            batch.terminated[9 * batch.episodes + e] = 1.0;
        }
        for _ in 0..3 {
            learner.update(&batch);
        }
        let mut ms: Vec<f64> = (0..iters)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(learner.update(&batch));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(|a, b| a.total_cmp(b));
        println!(
            "threads {threads} short episodes (31 x 10 + 1 x 50 transitions): median {:.2} ms/update, p90 {:.2} ms",
            percentile(&ms, 0.5),
            percentile(&ms, 0.9)
        );
    }
    batch_rng = Rng::seed_from_u64(0);
    let _ = batch_rng.next_u64();
    // PyTorch 2.x CPU on this machine (stack.md, bench/qmix_torch.py): 43 ms (1 thread), 47 ms (2).
    let torch_env = std::env::var("TORCH_MS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok());
    let torch = torch_env.unwrap_or(43.0);
    let best = medians.iter().cloned().fold(f64::INFINITY, f64::min);
    println!(
        "vs PyTorch {torch:.1} ms/update ({}): {:.2}x faster (best of 1 and 2 threads)",
        if torch_env.is_some() {
            "TORCH_MS"
        } else {
            "stack.md figure"
        },
        torch / best
    );

    // Acting: one env step's forward for 3 agents + ε-greedy.
    let learner = Learner::new(
        &QmixConfig::default(),
        &scenario,
        &mut Rng::seed_from_u64(7),
    );
    let l = &learner.layout.agent;
    let input = l.dims.input_dim();
    let x: Vec<f32> = (0..N_AGENTS * input)
        .map(|i| (i % 5 == 0) as u8 as f32)
        .collect();
    let mut h = vec![0.0f32; N_AGENTS * 64];
    let mut qv = vec![0.0f32; N_AGENTS * N_ACTIONS];
    let mut scratch = StepScratch::default();
    let avail = [true; N_ACTIONS];
    let steps = 20_000;
    let t = Instant::now();
    let mut acc = 0usize;
    for _ in 0..steps {
        agent_step(l, learner.agent_params(), &x, &mut h, &mut qv, &mut scratch);
        for a in 0..N_AGENTS {
            acc += epsilon_greedy(
                &qv[a * N_ACTIONS..(a + 1) * N_ACTIONS],
                &avail,
                0.05,
                &mut rng,
            );
        }
    }
    std::hint::black_box(acc);
    println!(
        "acting: {:.2} us per env step (3 agents)",
        t.elapsed().as_secs_f64() * 1e6 / steps as f64
    );
}
