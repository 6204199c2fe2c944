//! Median milliseconds per QMIX update at the task's shapes: 32 episodes × 50
//! transitions (51 observation steps) × 3 agents, obs 73 + 3 ids, state 219,
//! GRU 64, mixer 32/64, double Q, Adam, grad clip 10. Compare with
//! `bench/qmix_torch.py` (the same update in PyTorch on the same machine).
//!
//! `cargo bench -p fairgne-learner --bench qmix_update [-- ITERS]`; `DIRECT_GEMM=0` runs it
//! with `matrixmultiply` for every product (without `fairgne_core::sgemm`), for comparison;
//! `bench/qmix_vs_torch.sh` interleaves it with PyTorch. The roofline at the end (one
//! thread) counts each update's FLOPs from the shapes and those it does (the products of
//! observations and states skip their zero terms, counted as they run), measures the core's
//! FMA peak with a small kernel, and compares a full batch with one of mean length 17
//! (`ROOFLINE=only` runs just that part).

use std::time::Instant;

use fairgne_config::QmixConfig;
use fairgne_core::action::epsilon_greedy;
use fairgne_core::qnet::{StepScratch, agent_step};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, N_ACTIONS, N_AGENTS, Scenario};
use fairgne_learner::qmix::QmixLayout;
use fairgne_learner::qmix_learner::QmixLearner;
use fairgne_learner::recurrent::Batch;
use fairgne_learner::replay::{Episode, EpisodeRecorder, ReplayBuffer, Shaper, assemble};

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
fn rollout_batch(scenario: &Scenario, learner: &QmixLearner, rng: &mut Rng) -> Batch<f32> {
    let eps = rollout_episodes(scenario, rng);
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
    if std::env::var("ROOFLINE").is_ok_and(|v| v == "only") {
        roofline(&scenario, &rng, iters);
        return;
    }
    if std::env::var("REPLAYED").is_ok_and(|v| v == "only") {
        replayed(&scenario, &rng);
        return;
    }
    println!(
        "qmix update: batch 32 episodes x 50 transitions x {N_AGENTS} agents, obs {}+{N_AGENTS}, state {}, hidden 64, mixer 32/64",
        scenario.obs_dim(),
        scenario.state_dim()
    );
    let mut medians = Vec::new();
    let mut batch_rng = rng.clone();
    for threads in [1, 2] {
        let q = QmixConfig {
            threads,
            ..QmixConfig::default()
        };
        let mut learner = QmixLearner::new(&q, &scenario, &mut Rng::seed_from_u64(7));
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
        if threads == 1 {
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
            "threads {threads}: median {med:.2} ms/update, p90 {p90:.2} ms{cpu} ({iters} updates, {} params)",
            learner.layout.len()
        );
        medians.push(med);
    }
    // Later in training most episodes are short: 31 of 10 transitions and one of
    // 50 cost their real length (the batch is packed), not 32 × 50.
    for threads in [1, 2] {
        let q = QmixConfig {
            threads,
            ..QmixConfig::default()
        };
        let mut learner = QmixLearner::new(&q, &scenario, &mut Rng::seed_from_u64(7));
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
    roofline(&scenario, &batch_rng, iters);
    replayed(&scenario, &batch_rng);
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
    let learner = QmixLearner::new(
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

/// Multiply-adds of one update over a batch whose episodes have `lens` transitions, counted
/// from the shapes of every matrix product `loss_and_grad` makes (2 FLOP each; the
/// element-wise gates, ELUs and Adam are left out: they are not FMA work). Agent rows are the
/// packed (episode, observation step) pairs, n per pair; the backward and the mixer run over
/// transitions only.
fn update_flops(l: &QmixLayout, lens: &[usize]) -> f64 {
    let d = l.agent.dims;
    let md = l.mixer.dims;
    let (n, h, a, inp) = (d.n_agents, d.hidden, d.n_actions, d.input_dim());
    let (s, e, hy, win) = (md.state_dim, md.embed, md.hypernet, md.hyper_in_width());
    let transitions: usize = lens.iter().sum();
    let obs_rows = (n * (transitions + lens.len())) as f64; // T + 1 observations each
    let grad_rows = (n * transitions) as f64;
    let m = transitions as f64;
    // Forward, online and target: fc1, W_ih, W_hh, fc2; hypernetworks and the mix.
    let agent_fwd = obs_rows * (inp * h + 2 * h * 3 * h + h * a) as f64;
    let hyper_fwd = m * (s * win + hy * n * e + hy * e + e) as f64;
    let mix = m * (n * e + e) as f64;
    let forward = 2.0 * (agent_fwd + hyper_fwd + mix);
    // Backward, online only: fc2 (dW and dh), the carry through W_hh, the gates' dW (W_hh,
    // W_ih), dx through W_ih, fc1's dW; the hypernetworks' second layers (dW and dhin), the
    // fused input layer's dW and the mix.
    let agent_bwd =
        grad_rows * (2 * h * a + 3 * h * h + 2 * h * 3 * h + 3 * h * h + inp * h) as f64;
    let hyper_bwd = m * (2 * (hy * n * e + hy * e + e) + s * win) as f64;
    let mix_bwd = m * (2 * n * e + e) as f64;
    2.0 * (forward + agent_bwd + hyper_bwd + mix_bwd)
}

/// Multiply-adds of the target network's forward over episodes of `lens` transitions (its
/// agent network over T + 1 observations, its hypernetworks on the T next states), 2 FLOP
/// each, as [`update_flops`] counts them.
fn target_forward_flops(l: &QmixLayout, lens: &[usize]) -> f64 {
    let d = l.agent.dims;
    let md = l.mixer.dims;
    let (n, h, a, inp) = (d.n_agents, d.hidden, d.n_actions, d.input_dim());
    let (s, e, hy, win) = (md.state_dim, md.embed, md.hypernet, md.hyper_in_width());
    let transitions: usize = lens.iter().sum();
    let obs_rows = (n * (transitions + lens.len())) as f64;
    let m = transitions as f64;
    2.0 * (obs_rows * (inp * h + 2 * h * 3 * h + h * a) as f64
        + m * (s * win + hy * n * e + hy * e) as f64)
}

/// Updates as training does them (`fairgne_learner::algorithm`): a replay that grows by one
/// rollout episode per update from one batch's worth, 32 episodes sampled per update, the
/// target copied every 25, over the first `UPDATES` updates (977 is a 50k-step run of
/// full-length episodes). Times the run on one thread with the target memo
/// (`QmixLearner::update_replayed`) and without (`update_episodes`), alternated `ROUNDS`
/// times, and counts the share of sampled episodes whose target pass came from the memo and
/// the FLOPs from the shapes each update then does (the target's skipped, not its sparse
/// products' zero terms: those are in the roofline).
fn replayed(scenario: &Scenario, batch_rng: &Rng) {
    let updates: usize = std::env::var("UPDATES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(977);
    const ROUNDS: usize = 3;
    let q = QmixConfig {
        threads: 1,
        ..QmixConfig::default()
    };
    let fresh = || QmixLearner::new(&q, scenario, &mut Rng::seed_from_u64(7));
    // Rollouts in batches of 32 (the bench's policy: uniform over the available actions).
    let mut rng = batch_rng.clone();
    let mut episodes = Vec::new();
    while episodes.len() < updates + q.batch_size {
        let batch = rollout_episodes(scenario, &mut rng);
        episodes.extend(batch);
    }
    let shaper = Shaper::FairGne {
        lambda: 5.0,
        cost: fairgne_core::constraint::Cost::stepwise(0.85),
    };
    let run = |memo: bool| {
        let mut l = fresh();
        let mut buffer = ReplayBuffer::new(q.buffer_size);
        let mut sample_rng = Rng::seed_from_u64(11);
        let (mut flops, mut flops_plain) = (0.0, 0.0);
        let mut seen = std::collections::HashSet::new();
        let mut next = episodes.iter();
        for _ in 0..q.batch_size - 1 {
            buffer.push(next.next().unwrap().clone());
        }
        let ms = on_cpu_ms(|| {
            for _ in 0..updates {
                buffer.push(next.next().unwrap().clone());
                let slots = buffer.sample(&mut sample_rng, q.batch_size);
                let eps: Vec<&Episode> = slots.iter().map(|&i| buffer.get(i)).collect();
                let lens: Vec<usize> = eps.iter().map(|e| e.len).collect();
                let full = update_flops(&l.layout, &lens);
                let hit: Vec<usize> = slots
                    .iter()
                    .filter(|&&i| !seen.insert(buffer.key(i)))
                    .map(|&i| buffer.get(i).len)
                    .collect();
                flops_plain += full;
                flops += full - target_forward_flops(&l.layout, &hit);
                let st = if memo {
                    l.update_replayed(&buffer, &slots, shaper, false)
                } else {
                    l.update_episodes(&eps, shaper, false)
                };
                if st.target_updated {
                    seen.clear();
                }
            }
        });
        (ms, l.target_memo_counts(), flops, flops_plain, l.params)
    };
    let (mut with, mut without) = (vec![], vec![]);
    let (mut last, mut weights) = (None, vec![]);
    for r in 0..ROUNDS {
        let order = if r % 2 == 0 {
            [true, false]
        } else {
            [false, true]
        };
        for memo in order {
            let out = run(memo);
            weights.push(out.4.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
            if memo {
                with.push(out.0);
                last = Some(out);
            } else {
                without.push(out.0);
            }
        }
    }
    assert!(
        weights.windows(2).all(|w| w[0] == w[1]),
        "the memo changed the weights"
    );
    let (_, (hits, misses), flops, flops_plain, _) = last.expect("a round ran");
    let (mw, mo) = (median(&with), median(&without));
    println!(
        "replayed as in training ({updates} updates, replay growing from 32, target copied every {}), 1 thread, on-CPU, medians of {ROUNDS} alternated rounds:",
        q.target_update_interval
    );
    println!(
        "  without the target memo {:.2} ms/update, with it {:.2} ms/update: {:.3}x; {:.1} % of sampled episodes from the memo ({hits} of {})",
        mo / updates as f64,
        mw / updates as f64,
        mo / mw,
        100.0 * hits as f64 / (hits + misses) as f64,
        hits + misses,
    );
    println!(
        "  FLOPs per update from the shapes: {:.3} GFLOP without the memo, {:.3} with it ({:.2}x)",
        flops_plain / updates as f64 / 1e9,
        flops / updates as f64 / 1e9,
        flops_plain / flops
    );
}

/// 32 episodes of the real simulator under a uniformly random policy (what [`rollout_batch`]
/// packs).
fn rollout_episodes(scenario: &Scenario, rng: &mut Rng) -> Vec<Episode> {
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
    eps
}

/// Single-core f32 FMA peak in GFLOP/s: independent chains of FMAs (enough of them to cover
/// the FMA latency on both ports) at the widest vector the update's gemm dispatches to on
/// this core (`fairgne_core::sgemm`: AVX-512 where the core has it, else AVX2), and the
/// name of that width.
fn fma_peak_gflops() -> (f64, &'static str) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("avx512vl") && has!("fma") {
            // SAFETY: the features are checked just above.
            return (
                unsafe { fma_peak(fma_chains_avx512::<CHAINS>, 16) },
                "AVX-512",
            );
        }
        if has!("avx2") && has!("fma") {
            // SAFETY: the features are checked just above.
            return (unsafe { fma_peak(fma_chains_avx2::<CHAINS>, 8) }, "AVX2");
        }
    }
    (fma_peak_scalar(), "scalar")
}

/// Independent accumulators per kernel: 2 FMA ports × 4–6 cycles of latency, with headroom.
#[cfg(target_arch = "x86_64")]
const CHAINS: usize = 12;

/// The best of 3 timings of `kernel` (`CHAINS` chains of `lanes`-wide FMAs, 0.1–0.2 s in
/// all), in GFLOP/s.
///
/// # Safety
/// The core must have the features `kernel` is compiled for.
#[cfg(target_arch = "x86_64")]
unsafe fn fma_peak(kernel: unsafe fn(u64) -> f32, lanes: u64) -> f64 {
    let rounds: u64 = 8_000_000 * 16 / lanes;
    let mut best = 0.0f64;
    for _ in 0..3 {
        // SAFETY: the caller vouches for the kernel's features.
        let secs = on_cpu_ms(|| unsafe { kernel(rounds) }) / 1e3;
        best = best.max((rounds * CHAINS as u64 * lanes * 2) as f64 / secs / 1e9);
    }
    best
}

/// `rounds` dependent FMAs on each of `C` independent accumulators, all in registers (a
/// function of its own: a closure's captured array would live in memory). One per width.
macro_rules! fma_chains {
    ($name:ident, $features:literal, $vec:ty, $lanes:literal, $set1:ident, $fmadd:ident,
     $add:ident, $zero:ident, $store:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name<const C: usize>(rounds: u64) -> f32 {
            use std::arch::x86_64::*;
            let (x, y) = ($set1(0.999_999), $set1(1e-7));
            let mut acc: [$vec; C] = [$set1(1.0); C];
            for _ in 0..rounds {
                for v in &mut acc {
                    *v = $fmadd(*v, x, y);
                }
            }
            let mut sum = $zero();
            for v in acc {
                sum = $add(sum, v);
            }
            let mut out = [0.0f32; $lanes];
            // SAFETY: `out` holds the floats the store writes.
            unsafe { $store(out.as_mut_ptr(), sum) };
            out.iter().sum()
        }
    };
}
fma_chains!(
    fma_chains_avx2,
    "avx2,fma",
    __m256,
    8,
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    _mm256_setzero_ps,
    _mm256_storeu_ps
);
fma_chains!(
    fma_chains_avx512,
    "avx512f,avx512vl,avx2,fma",
    __m512,
    16,
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    _mm512_setzero_ps,
    _mm512_storeu_ps
);

fn fma_peak_scalar() -> f64 {
    const CHAINS: usize = 8;
    let rounds: u64 = 50_000_000;
    let mut acc = [1.0f32; CHAINS];
    let secs = on_cpu_ms(|| {
        for _ in 0..rounds {
            for v in &mut acc {
                *v = v.mul_add(0.999_999, 1e-7);
            }
        }
    }) / 1e3;
    std::hint::black_box(&acc);
    (rounds * CHAINS as u64 * 2) as f64 / secs / 1e9
}

/// Milliseconds this thread spent on a CPU running `f` (wall time where schedstat is not
/// readable): the roofline's figures do not count time the thread waited for the core.
fn on_cpu_ms<R>(f: impl FnOnce() -> R) -> f64 {
    let (c0, t) = (thread_cpu_ns(), Instant::now());
    std::hint::black_box(f());
    match (c0, thread_cpu_ns()) {
        (Some(a), Some(b)) => (b - a) as f64 / 1e6,
        _ => t.elapsed().as_secs_f64() * 1e3,
    }
}

/// Each episode's number of transitions (its unmasked prefix).
fn lens_of(batch: &Batch<f32>) -> Vec<usize> {
    let b = batch.episodes;
    (0..b)
        .map(|e| {
            (0..batch.steps)
                .filter(|&t| batch.mask[t * b + e] != 0.0)
                .count()
        })
        .collect()
}

/// Ends episode `e` of `batch` after `len` transitions (terminal there, padding after), if
/// it is longer.
fn truncate_episode(batch: &mut Batch<f32>, e: usize, len: usize) {
    let b = batch.episodes;
    if lens_of(batch)[e] <= len {
        return;
    }
    for t in len..batch.steps {
        batch.mask[t * b + e] = 0.0;
        batch.terminated[t * b + e] = 0.0;
    }
    batch.terminated[(len - 1) * b + e] = 1.0;
}

/// The roofline, on one thread: FLOPs per update from the shapes and done, GFLOP/s done
/// and their share of the core's measured FMA peak, for a full batch (32 × 50) and for a batch of mean
/// length 17 (one episode of 50, 31 short ones). The core's speed drifts on a shared host
/// (the peak read 47–113 GFLOP/s within one minute here), so each of `ROUNDS` rounds times
/// the peak kernel, both batches and the peak again back to back, and every figure printed
/// is a median over the rounds of that round's own ratio.
fn roofline(scenario: &Scenario, batch_rng: &Rng, iters: usize) {
    const ROUNDS: usize = 7;
    let mut learner = QmixLearner::new(
        &QmixConfig {
            threads: 1,
            ..QmixConfig::default()
        },
        scenario,
        &mut Rng::seed_from_u64(7),
    );
    let full = rollout_batch(scenario, &learner, &mut batch_rng.clone());
    let short = mean_17_batch(&full);
    let batches = [
        ("full batch (32 x 50)", &full),
        ("mean-17 batch (1 x 50 + 31 short)", &short),
    ];
    let flops = batches.map(|(_, b)| update_flops(&learner.layout, &lens_of(b)));
    for (_, batch) in batches {
        for _ in 0..3 {
            learner.update(batch);
        }
    }
    // The FLOPs an update does: the products of observations and states skip the terms
    // whose input is 0 (`fairgne_core::sgemm::sgemm_sparse_a`), counted as they run.
    let done = batches.map(|(_, batch)| {
        let before = fairgne_core::sgemm::skipped_fmas();
        learner.update(batch);
        (fairgne_core::sgemm::skipped_fmas() - before) as f64 * 2.0
    });
    let done = [flops[0] - done[0], flops[1] - done[1]];
    let per_round = iters.div_ceil(ROUNDS).max(4);
    let (mut peaks, mut ms, mut shares) = (vec![], [vec![], vec![]], [vec![], vec![]]);
    let mut width = "";
    for _ in 0..ROUNDS {
        let (before, w) = fma_peak_gflops();
        // The thread's CPU time over `per_round` updates (the clock it reads advances in
        // scheduler ticks, too coarse to time one update by).
        let t = batches.map(|(_, batch)| {
            on_cpu_ms(|| {
                for _ in 0..per_round {
                    std::hint::black_box(learner.update(batch));
                }
            }) / per_round as f64
        });
        let peak = 0.5 * (before + fma_peak_gflops().0);
        for i in 0..2 {
            ms[i].push(t[i]);
            shares[i].push(done[i] / (t[i] * 1e-3) / 1e9 / peak);
        }
        peaks.push(peak);
        width = w;
    }
    let ratio: Vec<f64> = ms[1].iter().zip(&ms[0]).map(|(s, f)| s / f).collect();
    println!(
        "roofline, 1 thread, on-CPU time, medians of {ROUNDS} rounds of {per_round} updates: measured f32 FMA peak {:.1} GFLOP/s ({width}, range {:.0}-{:.0})",
        median(&peaks),
        peaks.iter().cloned().fold(f64::INFINITY, f64::min),
        peaks.iter().cloned().fold(0.0, f64::max),
    );
    for (i, (name, _)) in batches.iter().enumerate() {
        let m = median(&ms[i]);
        println!(
            "  {name}: {:.3} GFLOP per update (from the shapes), {:.3} done (zero inputs skipped), {m:.2} ms on CPU per update, {:.1} GFLOP/s done; {:.0} % of the same round's peak (range {:.0}-{:.0} %)",
            flops[i] / 1e9,
            done[i] / 1e9,
            done[i] / (m * 1e-3) / 1e9,
            100.0 * median(&shares[i]),
            100.0 * shares[i].iter().cloned().fold(f64::INFINITY, f64::min),
            100.0 * shares[i].iter().cloned().fold(0.0, f64::max),
        );
    }
    let steps = |b: &Batch<f32>| lens_of(b).iter().sum::<usize>() as f64;
    println!(
        "  mean-17 / full: time {:.2} (goal <= 0.45), FLOPs {:.2} (done {:.2}), valid transitions {:.2}",
        median(&ratio),
        flops[1] / flops[0],
        done[1] / done[0],
        steps(&short) / steps(&full)
    );
}

/// `full` cut to episodes of 50, then 6 × (8, 12, 16, 20, 24), then 14: 544 transitions,
/// mean 17.
fn mean_17_batch(full: &Batch<f32>) -> Batch<f32> {
    let mut short = full.clone();
    let mut lens = vec![50];
    for _ in 0..6 {
        lens.extend([8, 12, 16, 20, 24]);
    }
    lens.push(14);
    assert_eq!(lens.len(), short.episodes);
    for (e, &len) in lens.iter().enumerate() {
        truncate_episode(&mut short, e, len);
    }
    short
}

/// The middle value (the mean of the two middle ones for an even count).
fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}
