//! Env steps per second of the uniform random masked policy, single thread, reset
//! included (issue 2 goal: >= 1,000,000/s). Prints the median of several repetitions.
//!
//! `cargo bench -p fairgne-hospital`; `FAIRGNE_BENCH_STEPS` overrides the steps per
//! repetition (default 2,000,000).

use std::hint::black_box;
use std::time::Instant;

use fairgne_hospital::{Hospital, N_ACTIONS, N_AGENTS, Scenario};

/// xorshift64*: the hospital crate has no randomness of its own (and cannot depend on
/// fairgne-core), and the bench only needs cheap, well-spread draws.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform among the set flags (noop is always set, so there is at least one).
    fn choose(&mut self, mask: &[bool; N_ACTIONS]) -> usize {
        let count = mask.iter().filter(|&&m| m).count() as u64;
        let k = ((self.next() >> 32) * count) >> 32;
        mask.iter()
            .enumerate()
            .filter(|(_, m)| **m)
            .nth(k as usize)
            .map_or(0, |(i, _)| i)
    }
}

struct Run {
    steps_per_s: f64,
    episodes: u64,
}

fn run(scenario: Scenario, steps: u64, seed: u64, with_obs: bool) -> Run {
    let mut env = Hospital::new(scenario).unwrap();
    let mut rng = XorShift(seed | 1);
    let mut obs = vec![0.0f32; scenario.state_dim()];
    let mut episodes = 0;
    let start = Instant::now();
    for _ in 0..steps {
        if env.is_done() {
            env.reset();
            episodes += 1;
        }
        let mut a = [0usize; N_AGENTS];
        for (i, slot) in a.iter_mut().enumerate() {
            *slot = rng.choose(&env.avail_actions(i));
        }
        let out = env.step(black_box(a)).unwrap();
        black_box(out);
        if with_obs {
            // What an actor pays per step on top: the observations and the global state
            // (the state is the three observations, so this covers both).
            env.write_state(&mut obs);
            black_box(&obs);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Run {
        steps_per_s: steps as f64 / secs,
        episodes,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let steps: u64 = std::env::var("FAIRGNE_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2_000_000);
    let reps = 7;
    let sc = Scenario::default();
    for (label, with_obs) in [
        ("step + avail masks", false),
        ("step + avail masks + state (219 floats)", true),
    ] {
        // Warm up caches and clocks once before measuring.
        run(sc, steps / 10, 99, with_obs);
        let runs: Vec<Run> = (0..reps)
            .map(|r| run(sc, steps, 0x9E37_79B9 + r, with_obs))
            .collect();
        let eps: u64 = runs.iter().map(|r| r.episodes).sum();
        let rates: Vec<f64> = runs.iter().map(|r| r.steps_per_s).collect();
        let (lo, hi) = (
            rates.iter().copied().fold(f64::INFINITY, f64::min),
            rates.iter().copied().fold(0.0, f64::max),
        );
        let med = median(rates);
        println!(
            "env_steps/{label}: median {:.0} env steps/s over {reps} reps of {steps} steps \
             (min {lo:.0}, max {hi:.0}; {eps} episodes; goal 1,000,000: {:.2}x)",
            med,
            med / 1e6,
        );
    }
}
