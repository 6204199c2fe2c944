//! Determinism, checkpoints and resume of the in-process trainer, on a tiny config.

use fairgne_core::rng::Rng;
use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::Scenario;

use crate::TrainError;
use crate::checkpoint::{decode, encode};
use crate::qmix_learner::QmixLearner;
use crate::recurrent::Batch;
use crate::replay::{Episode, EpisodeRecorder, Shaper, assemble};
use crate::run::{RunOptions, run_in_process};
use crate::trainer::{ActionRule, Actor, Algorithm, EvalMetrics, Trainer};
use fairgne_config::{AlgorithmKind, ConstraintShaping, QmixConfig, Shaping, TrainConfig};

fn tiny(t_max: u64) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.qmix.hidden_dim = 8;
    cfg.qmix.mixing_embed_dim = 4;
    cfg.qmix.hypernet_embed = 8;
    cfg.qmix.batch_size = 4;
    cfg.qmix.buffer_size = 12;
    cfg.qmix.threads = 1;
    cfg.qmix.epsilon_anneal_time = 500;
    cfg.dual.update_every = 2;
    cfg.dual.eta = 0.05;
    cfg.run.t_max = t_max;
    cfg.run.seed = 5;
    cfg.run.eval_every = 400;
    cfg.run.eval_episodes = 2;
    cfg.run.checkpoint_every = 400;
    cfg
}

fn run_all(t: &mut Trainer) -> Vec<EvalMetrics> {
    let mut out = Vec::new();
    while let Some(m) = t.next_eval() {
        t.checkpoint_due();
        out.push(m.without_timing());
    }
    out
}

/// A run folder's evaluations without their timing fields (equal across machines).
fn read_metrics(dir: &std::path::Path) -> Vec<EvalMetrics> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| {
            serde_json::from_str::<EvalMetrics>(l)
                .unwrap()
                .without_timing()
        })
        .collect()
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("fairgne-learner-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_seeded_run_repeated_gives_identical_metrics() {
    let a = run_all(&mut Trainer::new(tiny(1200)).unwrap());
    let b = run_all(&mut Trainer::new(tiny(1200)).unwrap());
    assert_eq!(a.len(), 4, "evaluations at 0, 400, 800 and the end");
    assert_eq!(a, b);
    assert!(a.last().unwrap().updates > 0, "the run trained");
    // λ moved (fair_gne with a quick dual step) and another seed gives another run.
    assert!(a.iter().any(|m| m.lambda_version > 0));
    let mut other = tiny(1200);
    other.run.seed = 6;
    assert_ne!(run_all(&mut Trainer::new(other).unwrap()), a);
}

#[test]
fn a_qmix_lr_schedule_reaches_adam_and_changes_the_run() {
    let constant = run_all(&mut Trainer::new(tiny(1200)).unwrap());
    let mut cfg = tiny(1200);
    cfg.qmix.lr_finish = Some(1e-4);
    cfg.qmix.lr_anneal_time = 1000;
    let mut t = Trainer::new(cfg).unwrap();
    let annealed = run_all(&mut t);
    let Algorithm::Qmix { learner, .. } = &t.algorithm else {
        panic!("a QMIX run")
    };
    // The last update ran at the end of the run, past the anneal time: the finish rate.
    assert!(t.progress.t_env >= 1000 && learner.updates > 0);
    assert_eq!(learner.adam.lr, 1e-4);
    assert_ne!(annealed, constant, "a smaller step size is another run");
    // The first evaluation comes before any update: the same in both.
    assert_eq!(annealed[0], constant[0]);
}

#[test]
fn checkpoint_round_trip_is_bit_identical_and_resumes_the_same_run() {
    let mut t = Trainer::new(tiny(1600)).unwrap();
    t.next_eval();
    t.next_eval();
    t.next_eval(); // at ≥ 800 env steps
    let bytes = encode(&t);
    let mut r = decode(&bytes, t.cfg.clone()).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let ((rl, rb), (tl, tb)) = (r.qmix().unwrap(), t.qmix().unwrap());
    assert_eq!(bits(&rl.params), bits(&tl.params));
    assert_eq!(bits(&rl.target), bits(&tl.target));
    assert_eq!(bits(&rl.adam.m), bits(&tl.adam.m));
    assert_eq!(bits(&rl.adam.v), bits(&tl.adam.v));
    assert_eq!(rl.adam.step, tl.adam.step);
    assert_eq!(rl.updates, tl.updates);
    assert_eq!(r.progress, t.progress);
    assert_eq!(r.dual.state(), t.dual.state());
    assert_eq!(rb.len(), tb.len());
    for i in 0..tb.len() {
        assert_eq!(
            rb.get(i),
            tb.get(i),
            "replay slot {i} rebuilt from its actions"
        );
    }
    // Same outputs: the loss on a batch and the greedy episode both match.
    let eps: Vec<&Episode> = (0..4).map(|i| tb.get(i)).collect();
    let mut batch = Batch::default();
    let dims = tl.layout.agent.dims;
    assemble(
        &dims,
        t.cfg.scenario.state_dim(),
        &eps,
        Shaper::None,
        false,
        &mut batch,
    );
    assert_eq!(
        r.qmix_mut().unwrap().loss(&batch).loss.to_bits(),
        t.qmix_mut().unwrap().loss(&batch).loss.to_bits()
    );
    // Continuing both gives the same remaining evaluations.
    assert_eq!(run_all(&mut r), run_all(&mut t));
    // A changed config is refused; a corrupted file is refused.
    let mut changed = t.cfg.clone();
    changed.qmix.lr = 0.01;
    let e = decode(&bytes, changed).unwrap_err();
    assert!(
        matches!(&e, TrainError::Checkpoint(m) if m.contains("the config differs")),
        "{e}"
    );
    let mut corrupt = bytes.clone();
    let mid = corrupt.len() / 2;
    corrupt[mid] ^= 1;
    assert!(
        decode(&corrupt, t.cfg.clone())
            .unwrap_err()
            .to_string()
            .contains("checksum")
    );
}

#[test]
fn an_interrupted_run_resumed_from_its_folder_matches_an_uninterrupted_one() {
    let full_dir = temp_dir("full");
    let opts = |dir: &std::path::Path, resume, stop| RunOptions {
        dir: dir.to_path_buf(),
        resume,
        progress: false,
        stop_after_evals: stop,
        stop: Shutdown::new(),
    };
    let mut full_cfg = tiny(1600);
    full_cfg.run.checkpoint_every = 800;
    let full = run_in_process(full_cfg, &opts(&full_dir, false, None)).unwrap();
    let part_dir = temp_dir("part");
    // Interrupted after the evaluation at 1200 env steps; the last checkpoint is
    // from the one at 800, so a resume must drop the 1200 line and redo it.
    let mut cfg = tiny(1600);
    cfg.run.checkpoint_every = 800;
    let first = run_in_process(cfg.clone(), &opts(&part_dir, false, Some(4))).unwrap();
    assert_eq!(first.len(), 4);
    // Starting again in a used folder without --resume is refused.
    let e = run_in_process(cfg.clone(), &opts(&part_dir, false, None)).unwrap_err();
    assert!(
        matches!(&e, TrainError::RunDirInUse(d) if *d == part_dir),
        "{e}"
    );
    run_in_process(cfg.clone(), &opts(&part_dir, true, None)).unwrap();
    let resumed = read_metrics(&part_dir);
    assert_eq!(resumed, read_metrics(&full_dir));
    assert_eq!(resumed.len(), full.len());
    let _ = std::fs::remove_dir_all(&full_dir);
    let _ = std::fs::remove_dir_all(&part_dir);
}

/// A stop request (Ctrl-C) between two evaluations: the run writes a checkpoint where it
/// is, and the resumed run ends exactly as an uninterrupted one (training statistics of the
/// interrupted interval included).
#[test]
fn a_run_stopped_between_evaluations_checkpoints_and_resumes_exactly() {
    let opts = |dir: &std::path::Path, resume, stop: &Shutdown| RunOptions {
        dir: dir.to_path_buf(),
        resume,
        progress: false,
        stop_after_evals: None,
        stop: stop.clone(),
    };
    let mut cfg = tiny(2000);
    // No checkpoint at any evaluation before the end: only the stop's can resume it.
    cfg.run.checkpoint_every = 1_000_000;
    let full_dir = temp_dir("stop-full");
    run_in_process(cfg.clone(), &opts(&full_dir, false, &Shutdown::new())).unwrap();
    let part_dir = temp_dir("stop-part");
    let stop = Shutdown::new();
    let watcher = {
        let (stop, metrics) = (stop.clone(), part_dir.join("metrics.jsonl"));
        std::thread::spawn(move || {
            // Once the second evaluation is written: the stop lands in the third interval.
            while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < 2 {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            stop.request();
        })
    };
    run_in_process(cfg.clone(), &opts(&part_dir, false, &stop)).unwrap();
    watcher.join().unwrap();
    let (first, full) = (read_metrics(&part_dir), read_metrics(&full_dir));
    assert!(
        first.len() < full.len(),
        "stopped before the end: {} of {}",
        first.len(),
        full.len()
    );
    assert!(
        part_dir.join("checkpoint.bin").is_file(),
        "the stop wrote a checkpoint"
    );
    run_in_process(cfg, &opts(&part_dir, true, &Shutdown::new())).unwrap();
    assert_eq!(read_metrics(&part_dir), full);
    let _ = std::fs::remove_dir_all(&full_dir);
    let _ = std::fs::remove_dir_all(&part_dir);
}

#[test]
fn target_network_is_copied_every_interval_updates_only() {
    let scenario = Scenario::default();
    let q = QmixConfig {
        hidden_dim: 8,
        mixing_embed_dim: 4,
        hypernet_embed: 8,
        target_update_interval: 3,
        threads: 1,
        ..QmixConfig::default()
    };
    let mut learner = QmixLearner::new(&q, &scenario, &mut Rng::seed_from_u64(2));
    let initial = learner.target.clone();
    assert_eq!(learner.params, initial, "target starts as a copy");
    let mut env = fairgne_hospital::Hospital::new(scenario).unwrap();
    let mut actor = Actor::default();
    let mut rng = Rng::seed_from_u64(3);
    let mut eps = Vec::new();
    for _ in 0..2 {
        let mut rec = EpisodeRecorder::new(&scenario);
        let agent_len = learner.layout.agent.len();
        actor.play(
            &mut env,
            &learner.layout.agent,
            &learner.params[..agent_len],
            ActionRule::EpsilonGreedy(1.0),
            &mut rng,
            Some(&mut rec),
            |_| {},
        );
        eps.push(rec.finish());
    }
    let refs: Vec<&Episode> = eps.iter().collect();
    let mut batch = Batch::default();
    assemble(
        &learner.layout.agent.dims,
        scenario.state_dim(),
        &refs,
        Shaper::None,
        false,
        &mut batch,
    );
    for u in 1..=7u64 {
        let stats = learner.update(&batch);
        assert_eq!(stats.target_updated, u % 3 == 0, "update {u}");
        if u % 3 == 0 {
            assert_eq!(learner.target, learner.params, "update {u}");
        } else {
            assert_ne!(learner.target, learner.params, "update {u}");
        }
        if u < 3 {
            assert_eq!(learner.target, initial);
        }
    }
}

#[test]
fn shaping_modes_change_only_the_reward_the_learner_sees() {
    // The gini and qmix configs train without touching λ.
    // Without a multiplier no [dual] key may be set (nothing would read it).
    let mut cfg = tiny(500);
    cfg.shaping = Shaping::Gini { lambda: 10.0 };
    cfg.dual = Default::default();
    let m = run_all(&mut Trainer::new(cfg).unwrap());
    assert!(m.iter().all(|e| e.lambda == 10.0 && e.lambda_version == 0));
    let mut cfg = tiny(500);
    cfg.shaping = Shaping::None;
    cfg.dual = Default::default();
    let m = run_all(&mut Trainer::new(cfg).unwrap());
    assert!(m.iter().all(|e| e.lambda == 0.0 && e.kkt_sat == 1.0));
}

/// A small MAPPO/IPPO run: 4 episodes per update, so evaluations fall between updates
/// and checkpoints hold pending episodes.
fn tiny_ppo(kind: AlgorithmKind, t_max: u64) -> TrainConfig {
    let mut cfg = tiny(t_max);
    cfg.qmix = QmixConfig::default();
    cfg.algorithm.kind = kind;
    cfg.ppo.hidden_dim = 8;
    cfg.ppo.critic_hidden_dim = 8;
    cfg.ppo.batch_size = 4;
    cfg.ppo.epochs = 2;
    cfg
}

#[test]
fn ppo_runs_are_reproducible_train_and_shape_both_ways() {
    for kind in [AlgorithmKind::Mappo, AlgorithmKind::Ippo] {
        let a = run_all(&mut Trainer::new(tiny_ppo(kind, 1200)).unwrap());
        let b = run_all(&mut Trainer::new(tiny_ppo(kind, 1200)).unwrap());
        assert_eq!(a, b, "{kind:?}");
        let last = a.last().unwrap();
        assert!(last.updates > 0, "{kind:?} trained");
        assert!(a.iter().any(|m| m.lambda_version > 0), "λ moved");
        let ppo = last.ppo.expect("PPO metrics");
        assert!(ppo.entropy > 0.0 && ppo.critic_loss > 0.0, "{ppo:?}");
        assert_eq!(last.epsilon, 0.0);
    }
    // MAPPO and IPPO differ (their critics do), and so do stepwise and episodic shaping.
    let mappo = run_all(&mut Trainer::new(tiny_ppo(AlgorithmKind::Mappo, 800)).unwrap());
    let ippo = run_all(&mut Trainer::new(tiny_ppo(AlgorithmKind::Ippo, 800)).unwrap());
    assert_ne!(mappo, ippo);
    let mut episodic = tiny_ppo(AlgorithmKind::Mappo, 800);
    episodic.ppo.constraint_shaping = ConstraintShaping::Episodic;
    assert_ne!(run_all(&mut Trainer::new(episodic).unwrap()), mappo);
    // Greedy evaluation: the same training, other evaluation episodes.
    let mut greedy = tiny_ppo(AlgorithmKind::Mappo, 800);
    greedy.ppo.eval_policy = fairgne_config::EvalPolicy::Greedy;
    let g = run_all(&mut Trainer::new(greedy).unwrap());
    assert_eq!(
        g.last().unwrap().train_return,
        mappo.last().unwrap().train_return
    );
    assert_ne!(
        g.iter().map(|m| &m.eval).collect::<Vec<_>>(),
        mappo.iter().map(|m| &m.eval).collect::<Vec<_>>()
    );
}

#[test]
fn a_ppo_checkpoint_between_updates_resumes_the_same_run() {
    let mut cfg = tiny_ppo(AlgorithmKind::Mappo, 1600);
    cfg.ppo.batch_size = 7;
    let mut t = Trainer::new(cfg).unwrap();
    t.next_eval();
    t.next_eval();
    t.next_eval();
    let Algorithm::Ppo { pending, .. } = &t.algorithm else {
        panic!("a MAPPO run has a PPO algorithm")
    };
    assert!(
        !pending.is_empty(),
        "the checkpoint holds episodes towards the next update"
    );
    let bytes = encode(&t);
    let mut r = decode(&bytes, t.cfg.clone()).unwrap();
    let (
        Algorithm::Ppo {
            learner: rl,
            pending: rp,
        },
        Algorithm::Ppo {
            learner: tl,
            pending: tp,
        },
    ) = (&r.algorithm, &t.algorithm)
    else {
        panic!("PPO backbones")
    };
    assert_eq!(
        (rl.policy.clone(), rl.critic.clone()),
        (tl.policy.clone(), tl.critic.clone())
    );
    assert_eq!(rl.critic_target, tl.critic_target);
    assert_eq!(
        (&rl.adam_policy, &rl.adam_critic),
        (&tl.adam_policy, &tl.adam_critic)
    );
    assert_eq!(rl.reward_stats, tl.reward_stats);
    assert_eq!(
        rp, tp,
        "pending episodes rebuilt with their log-probabilities"
    );
    assert_eq!(run_all(&mut r), run_all(&mut t));
    // A QMIX config cannot resume it.
    let e = decode(&bytes, tiny(1600)).unwrap_err();
    assert!(e.to_string().contains("the config differs"), "{e}");
    let mut other = t.cfg.clone();
    other.ppo.batch_size = 8;
    let e = decode(&bytes, other).unwrap_err();
    assert!(e.to_string().contains("the config differs"), "{e}");
}

/// `constraint_shaping = "advantage"` with the chance cost: the cost critic trains (its loss
/// is in the metrics), the run is reproducible, it differs from λ in the reward, and a
/// checkpoint between updates carries the cost critic and resumes the same run.
#[test]
fn a_ppo_cost_critic_trains_and_resumes_from_its_checkpoint() {
    use fairgne_core::constraint::{CostKind, IdleRule};
    let mut cfg = tiny_ppo(AlgorithmKind::Ippo, 1600);
    cfg.ppo.batch_size = 7;
    cfg.dual.cost = CostKind::Chance;
    cfg.dual.idle = IdleRule::Violation;
    let mut reward = cfg.clone();
    cfg.ppo.constraint_shaping = ConstraintShaping::Advantage;
    let mut t = Trainer::new(cfg.clone()).unwrap();
    for _ in 0..3 {
        t.next_eval();
    }
    let bytes = encode(&t);
    let mut r = decode(&bytes, t.cfg.clone()).unwrap();
    let (Algorithm::Ppo { learner: rl, .. }, Algorithm::Ppo { learner: tl, .. }) =
        (&r.algorithm, &t.algorithm)
    else {
        panic!("PPO backbones")
    };
    let (rc, tc) = (rl.cost.as_ref().unwrap(), tl.cost.as_ref().unwrap());
    assert_eq!(
        (&rc.params, &rc.target, &rc.adam),
        (&tc.params, &tc.target, &tc.adam)
    );
    assert_ne!(tc.params, tl.critic, "the cost critic is its own network");
    let rest = run_all(&mut t);
    assert_eq!(run_all(&mut r), rest);
    let full = run_all(&mut Trainer::new(cfg.clone()).unwrap());
    assert_eq!(full.last(), rest.last(), "reproducible");
    let ppo = full.last().unwrap().ppo.unwrap();
    assert!(ppo.cost_critic_loss > 0.0, "{ppo:?}");
    // λ·c in the reward instead: another run, and no cost critic in its checkpoint.
    reward.ppo.constraint_shaping = ConstraintShaping::Stepwise;
    let other = run_all(&mut Trainer::new(reward.clone()).unwrap());
    assert_ne!(other.last(), full.last());
    assert_eq!(other.last().unwrap().ppo.unwrap().cost_critic_loss, 0.0);
    let e = decode(&bytes, reward).unwrap_err();
    assert!(e.to_string().contains("the config differs"), "{e}");
}

#[test]
fn one_rule_opens_a_run_folder_for_both_modes() {
    use crate::run::{MissingCheckpoint, open_trainer};
    let dir = temp_dir("open-rule");
    // --resume on a folder with no checkpoint: the in-process rule refuses it; the
    // service's starts over, dropping the metrics of the session that died before it.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.jsonl"), "{}\n").unwrap();
    let refused = open_trainer(&dir, true, Some(tiny(800)), MissingCheckpoint::Refuse);
    assert!(
        matches!(refused, Err(TrainError::NoCheckpoint(_))),
        "{refused:?}"
    );
    let (t, resumed) =
        open_trainer(&dir, true, Some(tiny(800)), MissingCheckpoint::StartOver).unwrap();
    assert!(!resumed && t.progress.t_env == 0);
    assert!(!dir.join("metrics.jsonl").exists());
    // A fresh run needs a config and a folder without a run in it.
    assert!(matches!(
        open_trainer(&dir, false, None, MissingCheckpoint::Refuse),
        Err(TrainError::NoConfig(_))
    ));
    let opts = RunOptions {
        dir: dir.clone(),
        resume: false,
        progress: false,
        // The first evaluation is at t_env 0, the second at 400 with the first checkpoint.
        stop_after_evals: Some(2),
        stop: Shutdown::new(),
    };
    run_in_process(tiny(800), &opts).unwrap();
    assert!(matches!(
        open_trainer(&dir, false, Some(tiny(800)), MissingCheckpoint::StartOver),
        Err(TrainError::RunDirInUse(_))
    ));
    // With a checkpoint both modes resume it, from the folder's own config if none is given.
    for missing in [MissingCheckpoint::Refuse, MissingCheckpoint::StartOver] {
        let (t, resumed) = open_trainer(&dir, true, None, missing).unwrap();
        assert!(resumed && t.progress.t_env > 0 && t.progress.evals == 2);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `Actor::play_batch` against `Actor::play`: episodes of different lengths (so the batch
/// shrinks round by round), each from its own stream, give exactly what each gives alone,
/// for the ε-greedy and the sampling rule.
#[test]
fn batched_episodes_equal_each_episode_played_alone() {
    // A short task, so that episodes of an untrained team end at many different rounds.
    let scenario = Scenario {
        task: fairgne_hospital::Task::Cpr,
        n_compressions: 1,
        ..Scenario::default()
    };
    let q = QmixConfig {
        hidden_dim: 16,
        threads: 1,
        ..QmixConfig::default()
    };
    let learner = QmixLearner::new(&q, &scenario, &mut Rng::seed_from_u64(7));
    let layout = &learner.layout.agent;
    // Random weights of a scale at which each team's outputs (and the actions drawn from
    // them) follow its own inputs and GRU state, and some episodes end early.
    let mut w = Rng::seed_from_u64(4);
    let params: Vec<f32> = (0..layout.len()).map(|_| w.normal() as f32 * 0.3).collect();
    let params = &params[..];
    let env = fairgne_hospital::Hospital::new(scenario).unwrap();
    let n = 64;
    for rule in [ActionRule::EpsilonGreedy(0.5), ActionRule::Sample] {
        let mut actor = Actor::default();
        let mut alone_rngs: Vec<Rng> = (0..n).map(|i| Rng::derive(11, i)).collect();
        let alone: Vec<_> = alone_rngs
            .iter_mut()
            .map(|r| actor.play(&mut env.clone(), layout, params, rule, r, None, |_| {}))
            .collect();
        let mut envs = vec![env.clone(); n as usize];
        let mut rngs: Vec<Rng> = (0..n).map(|i| Rng::derive(11, i)).collect();
        let batched = actor.play_batch(&mut envs, layout, params, rule, &mut rngs);
        assert_eq!(batched, alone, "{rule:?}");
        assert_eq!(
            rngs, alone_rngs,
            "each stream is left where playing alone leaves it"
        );
        let lengths: std::collections::BTreeSet<u32> = alone.iter().map(|p| p.len).collect();
        assert!(
            lengths.len() >= 3,
            "{rule:?}: the batch must shrink: {lengths:?}"
        );
        // The actor's buffers, sized for the batch, serve a single episode after it.
        let again = actor.play(
            &mut env.clone(),
            layout,
            params,
            rule,
            &mut Rng::derive(11, 0),
            None,
            |_| {},
        );
        assert_eq!(again, alone[0]);
    }
}

/// `run.eval_streams = "per_episode"`: an evaluation of more episodes than one batch holds
/// is episode `i` played alone from `Rng::derive(base, i)`, `base` the evaluation stream's
/// next draw, in episode order; and a run in that mode is reproducible.
#[test]
fn a_per_episode_evaluation_is_each_episode_from_its_own_stream() {
    let mut cfg = tiny(400);
    cfg.run.eval_streams = fairgne_config::EvalStreams::PerEpisode;
    cfg.run.eval_episodes = crate::trainer::EVAL_BATCH as u32 + 6;
    cfg.run.eval_epsilon = 0.5;
    let mut t = Trainer::new(cfg.clone()).unwrap();
    let m = t.evaluate_now();
    let base = Rng::derive(cfg.run.seed, 3).next_u64();
    let mut env = fairgne_hospital::Hospital::new(cfg.scenario).unwrap();
    let mut actor = Actor::default();
    let rule = ActionRule::EpsilonGreedy(0.5);
    for i in 0..cfg.run.eval_episodes as usize {
        let mut rng = Rng::derive(base, i as u64);
        let p = actor.play(
            &mut env,
            t.agent_layout(),
            t.agent_params(),
            rule,
            &mut rng,
            None,
            |_| {},
        );
        assert_eq!(m.eval.length[i], p.len, "episode {i}");
        assert_eq!(m.eval.final_jfi[i], p.final_jfi, "episode {i}");
        assert_eq!(m.eval.ret[i], p.ret, "episode {i}");
        assert_eq!(m.eval.success[i], p.success, "episode {i}");
        assert_eq!(m.eval.workloads[i], p.workloads, "episode {i}");
    }
    let runs: Vec<_> = (0..2)
        .map(|_| run_all(&mut Trainer::new(cfg.clone()).unwrap()))
        .collect();
    assert_eq!(runs[0], runs[1]);
}
