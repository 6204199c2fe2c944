//! Median milliseconds per MAPPO/IPPO update at EPyMARL's shapes: 10 episodes × 50
//! transitions (51 observation steps) × 3 agents, obs 73 + 3 ids, state 219, policy GRU 64,
//! critic MLP 64, 4 epochs (each one critic and one policy step over the whole batch), 5-step
//! returns, standardised rewards, Adam, grad clip 10. The batch is 10 episodes of the real
//! simulator under the initial (near-uniform) policy, all truncated at 50 rounds, as the first
//! batches of training are. Compare with `bench/ppo_torch.py` (the same update in PyTorch);
//! `bench/ppo_vs_torch.sh` interleaves the two.
//!
//! `cargo bench -p fairgne-learner --bench ppo_update [-- ITERS]`

use std::time::Instant;

use fairgne_config::{AlgorithmKind, PpoConfig};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, Scenario};
use fairgne_learner::ppo_learner::PpoLearner;
use fairgne_learner::recurrent::Batch;
use fairgne_learner::replay::{Episode, EpisodeRecorder, Shaper, assemble, behaviour_logp};
use fairgne_learner::trainer::{ActionRule, Actor};

/// 10 episodes played by `learner`'s policy, assembled with stepwise Fair-GNE shaping.
fn rollout_batch(
    scenario: &Scenario,
    learner: &PpoLearner,
    rng: &mut Rng,
) -> (Batch<f32>, Vec<f32>) {
    let mut env = Hospital::new(*scenario).unwrap();
    let mut actor = Actor::default();
    let mut eps = Vec::new();
    for _ in 0..10 {
        let mut rec = EpisodeRecorder::new(scenario);
        actor.play(
            &mut env,
            &learner.layout.agent,
            learner.agent_params(),
            ActionRule::Sample,
            rng,
            Some(&mut rec),
            |_| {},
        );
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
        true,
        &mut batch,
    );
    let mut logp = Vec::new();
    behaviour_logp(&refs, &mut logp);
    (batch, logp)
}

fn main() {
    let iters: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(40);
    let scenario = Scenario::default();
    println!(
        "ppo update: batch 10 episodes x 50 transitions x 3 agents, obs {}+3, state {}, policy GRU 64, critic 64, 4 epochs",
        scenario.obs_dim(),
        scenario.state_dim()
    );
    for kind in [AlgorithmKind::Mappo, AlgorithmKind::Ippo] {
        let p = PpoConfig::default();
        let mut learner = PpoLearner::new(kind, &p, &scenario, &mut Rng::seed_from_u64(7));
        let (batch, logp) = rollout_batch(&scenario, &learner, &mut Rng::seed_from_u64(1));
        assert_eq!((batch.episodes, batch.steps), (10, 50));
        let mut times = Vec::with_capacity(iters);
        for i in 0..iters + 3 {
            // Each update standardises its own copy: every iteration sees the same batch.
            let mut b = batch.clone();
            let t0 = Instant::now();
            let stats = learner.update(&mut b, &logp, None);
            let dt = t0.elapsed().as_secs_f64() * 1e3;
            assert!(stats.critic_loss.is_finite() && stats.policy.loss.is_finite());
            if i >= 3 {
                times.push(dt);
            }
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        println!(
            "{}: median {median:.2} ms per update (min {:.2}, max {:.2}, {iters} updates)",
            kind.name(),
            times[0],
            times[times.len() - 1]
        );
    }
}
