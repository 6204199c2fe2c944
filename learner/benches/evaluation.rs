//! Median milliseconds per evaluation (`run.eval_episodes` = 50 episodes of the default
//! scenario, ε = 0.1, the QMIX agent network at Table 2's shapes, untrained: every episode
//! runs the full 50 rounds, the worst case) played both ways, alternated round by round:
//! `shared` (one episode after another, `Actor::play`) and `per_episode` (the 50 episodes
//! together, one forward pass per round over all running teams, `Actor::play_batch`). The
//! forward pass is the same row-by-row arithmetic either way (that is what makes the two
//! modes' episodes equal given their streams), so the batch saves call and buffer overhead,
//! not arithmetic.
//!
//! `cargo bench -p fairgne-learner --bench evaluation [-- ROUNDS]`

use std::time::Instant;

use fairgne_config::QmixConfig;
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, Scenario};
use fairgne_learner::qmix_learner::QmixLearner;
use fairgne_learner::trainer::{ActionRule, Actor};

const EPISODES: usize = 50;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let rounds: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(21);
    let scenario = Scenario::default();
    let learner = QmixLearner::new(
        &QmixConfig::default(),
        &scenario,
        &mut Rng::seed_from_u64(1),
    );
    let layout = &learner.layout.agent;
    let params = &learner.params[..layout.len()];
    let rule = ActionRule::EpsilonGreedy(0.1);
    let env = Hospital::new(scenario).unwrap();
    let mut actor = Actor::default();
    let mut envs = vec![env.clone(); EPISODES];
    let (mut one_by_one, mut batched, mut steps) = (Vec::new(), Vec::new(), 0u64);
    for round in 0..rounds as u64 {
        let mut rng = Rng::derive(round, 0);
        let mut e = env.clone();
        let t = Instant::now();
        for _ in 0..EPISODES {
            steps += actor
                .play(&mut e, layout, params, rule, &mut rng, None, |_| {})
                .len as u64;
        }
        one_by_one.push(t.elapsed().as_secs_f64() * 1e3);
        let mut rngs: Vec<Rng> = (0..EPISODES as u64)
            .map(|i| Rng::derive(round, i))
            .collect();
        let t = Instant::now();
        let played = actor.play_batch(&mut envs, layout, params, rule, &mut rngs);
        batched.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(played.len(), EPISODES);
    }
    let mean_len = steps as f64 / (rounds * EPISODES) as f64;
    let (a, b) = (median(one_by_one), median(batched));
    println!(
        "evaluation of {EPISODES} episodes (mean length {mean_len:.1} rounds), median of {rounds}:"
    );
    println!("  shared, one after another:       {a:8.2} ms");
    println!("  per_episode, played together:    {b:8.2} ms");
    println!("  ratio together / one after another: {:.2}", b / a);
}
