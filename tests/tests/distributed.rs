//! The distributed system end to end: the real `fairgne-dual-coordinator`, `fairgne-learner`
//! and `fairgne-actor` binaries (and `fairgne train`), talking over iceoryx2 and gRPC on
//! loopback. Needs `cargo build --workspace --bins` first (see `fairgne_tests::bin_dir`).
//! Every test uses its own iceoryx2 service prefix and a tiny config (narrow network,
//! batch 4), so each runs in seconds on a debug build.

use std::collections::HashSet;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use fairgne_tests::{
    ACTOR_BIN, CoordinatorProcess, FAIRGNE_BIN, LEARNER_BIN, Spawned, TempDir, actor_args,
    learner_args, read_jsonl, scrape, summary_field, tiny_config, tiny_ppo_config, unique_prefix,
    wait_until,
};
use serde_json::Value;

const MIN: Duration = Duration::from_secs(60);

struct System {
    dir: TempDir,
    config: PathBuf,
    prefix: String,
    coord: CoordinatorProcess,
    learner: Spawned,
    metrics: SocketAddr,
    actors: Vec<Option<Spawned>>,
    /// Actor ids of this test are `id_base + slot`: iceoryx2 node names (`fairgne-actor-ID`)
    /// are global across prefixes, so tests running side by side use disjoint ids.
    id_base: u32,
}

fn coordinator_args(dir: &Path, tau: f64, eta: f64) -> Vec<String> {
    let a: Vec<String> = [
        "--state-dir",
        &dir.join("coordinator").display().to_string(),
        "--metrics-addr",
        "127.0.0.1:0",
        "--tau",
        &tau.to_string(),
        "--eta",
        &eta.to_string(),
        "--update-every",
        "2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a
}

fn start_coordinator(args: &[String]) -> CoordinatorProcess {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    CoordinatorProcess::start(&refs).unwrap()
}

impl System {
    fn start(
        tag: &str,
        tau: f64,
        eta: f64,
        t_max: u64,
        n_actors: u32,
        learner_extra: &[&str],
    ) -> Self {
        let config = tiny_config(tau, t_max, 3);
        Self::start_with(tag, &config, tau, eta, n_actors, learner_extra)
    }

    /// The system on the config text `config` (its τ and η must be `tau` and `eta`).
    fn start_with(
        tag: &str,
        config_text: &str,
        tau: f64,
        eta: f64,
        n_actors: u32,
        learner_extra: &[&str],
    ) -> Self {
        Self::start_coordinated(tag, config_text, n_actors, learner_extra, |dir| {
            coordinator_args(dir, tau, eta)
        })
    }

    /// The system with the coordinator's command line made by `coord_args` from the test's
    /// folder.
    fn start_coordinated(
        tag: &str,
        config_text: &str,
        n_actors: u32,
        learner_extra: &[&str],
        coord_args: impl FnOnce(&Path) -> Vec<String>,
    ) -> Self {
        let dir = TempDir::new(tag).unwrap();
        let config = dir.path().join("train.toml");
        std::fs::write(&config, config_text).unwrap();
        let prefix = unique_prefix(tag);
        let coord = start_coordinator(&coord_args(dir.path()));
        let (learner, metrics) =
            start_learner(dir.path(), &config, &coord.url(), &prefix, learner_extra);
        let mut sys = Self {
            dir,
            config,
            prefix,
            coord,
            learner,
            metrics,
            actors: Vec::new(),
            id_base: 100
                * (1 + tag
                    .bytes()
                    .fold(7u32, |h, b| h.wrapping_mul(31).wrapping_add(u32::from(b)))
                    % 1000),
        };
        for i in 0..n_actors {
            let a = sys.spawn_actor(i, &[]);
            sys.actors.push(Some(a));
        }
        sys
    }

    fn run_dir(&self) -> PathBuf {
        self.dir.path().join("run")
    }

    /// The actor id of slot `slot`.
    fn id(&self, slot: u32) -> u32 {
        self.id_base + slot
    }

    fn spawn_actor(&self, slot: u32, extra: &[&str]) -> Spawned {
        let id = self.id(slot);
        Spawned::spawn(
            ACTOR_BIN,
            &actor_args(&self.config, id, &self.coord.url(), &self.prefix, extra),
        )
        .unwrap()
    }

    fn learner_stats(&self) -> std::collections::HashMap<String, f64> {
        retry_scrape(self.metrics)
    }

    fn episodes(&self) -> Vec<Value> {
        read_jsonl(&self.run_dir().join("episodes.jsonl"))
    }

    fn trained(&self) -> Vec<Value> {
        self.episodes()
            .into_iter()
            .filter(|e| e["outcome"] == "trained")
            .collect()
    }

    /// Episodes of actor `id` trained on so far.
    fn trained_of(&self, id: u32) -> usize {
        self.trained().iter().filter(|e| e["actor"] == id).count()
    }

    fn coord_stats(&self) -> std::collections::HashMap<String, f64> {
        retry_scrape(self.coord.metrics_addr.unwrap())
    }

    /// The tails of every service's stderr, for failure messages.
    fn diag(&self) -> String {
        let tail = |s: String| {
            let lines: Vec<&str> = s.lines().collect();
            lines[lines.len().saturating_sub(15)..].join("\n")
        };
        let mut out = format!("--- learner:\n{}\n", tail(self.learner.stderr()));
        for (i, a) in self.actors.iter().enumerate() {
            if let Some(a) = a {
                out += &format!("--- actor {i}:\n{}\n", tail(a.stderr()));
            }
        }
        out
    }

    /// Stops the actors, then the learner; each must exit 0.
    fn stop_cleanly(&mut self) {
        self.stop_actors();
        self.learner.terminate().unwrap();
        let st = self.learner.wait_exit(Duration::from_secs(20)).unwrap();
        assert!(
            st.success(),
            "learner: {st}; stderr:\n{}",
            self.learner.stderr()
        );
    }

    fn stop_actors(&mut self) {
        for a in self.actors.iter_mut().flatten() {
            let _ = a.terminate();
        }
        for a in self.actors.iter_mut().flatten() {
            let st = a.wait_exit(Duration::from_secs(20)).unwrap();
            assert!(
                st.success(),
                "actor did not stop cleanly: {st}; stderr:\n{}",
                a.stderr()
            );
        }
    }
}

fn start_learner(
    dir: &Path,
    config: &Path,
    coord: &str,
    prefix: &str,
    extra: &[&str],
) -> (Spawned, SocketAddr) {
    let run = dir.join("run");
    let learner = Spawned::spawn(
        LEARNER_BIN,
        &learner_args(config, &run, coord, prefix, extra),
    )
    .unwrap();
    let metrics = learner
        .wait_for_line("metrics on ", Duration::from_secs(30))
        .unwrap()
        .parse()
        .unwrap();
    learner
        .wait_for_line("ready", Duration::from_secs(30))
        .unwrap();
    (learner, metrics)
}

/// A scrape that must succeed (a few tries: the endpoints are single-threaded).
fn retry_scrape(addr: SocketAddr) -> std::collections::HashMap<String, f64> {
    let mut last = None;
    for _ in 0..20 {
        match scrape(addr) {
            Ok(m) if !m.is_empty() => return m,
            Ok(_) => {}
            Err(e) => last = Some(e),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("scraping {addr} failed: {last:?}")
}

/// `key=value` from the last log line containing `marker` (ANSI colours stripped).
fn log_field(log: &str, marker: &str, key: &str) -> Option<u64> {
    let mut plain = String::new();
    let mut esc = false;
    for c in log.chars() {
        match (esc, c) {
            (false, '\x1b') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => plain.push(c),
        }
    }
    let line = plain.lines().rev().find(|l| l.contains(marker))?;
    let at = line.find(&format!("{key}="))? + key.len() + 1;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

fn get(m: &std::collections::HashMap<String, f64>, k: &str) -> f64 {
    m.get(k).copied().unwrap_or(0.0)
}

/// Waits for the learner to finish the run and returns its metrics.jsonl.
fn wait_finished(learner: &mut Spawned, run_dir: &Path, t_max: u64) -> Vec<Value> {
    let st = learner.wait_exit(MIN).unwrap();
    assert!(
        st.success(),
        "learner failed: {st}; stderr:\n{}",
        learner.stderr()
    );
    learner
        .wait_for_line("finished", Duration::from_secs(1))
        .unwrap();
    let m = read_jsonl(&run_dir.join("metrics.jsonl"));
    assert!(m.last().unwrap()["env_steps"].as_u64().unwrap() >= t_max);
    m
}

#[test]
fn transitions_flow_weights_reach_actors_and_lambda_rises_under_an_unreachable_tau() {
    let t_max = 6000;
    let mut sys = System::start("flow", 0.99, 0.05, t_max, 2, &[]);
    // While it runs: both directions of the shared memory carry traffic.
    wait_until(MIN, "updates and several publications", || {
        let m = sys.learner_stats();
        get(&m, "updates_total") >= 5.0 && get(&m, "policy_publications_total") >= 5.0
    })
    .unwrap();
    let m = sys.learner_stats();
    assert!(
        get(&m, "transitions_total{outcome=\"valid\"}") > 100.0,
        "{m:?}"
    );
    assert_eq!(get(&m, "transitions_total{outcome=\"invalid\"}"), 0.0);
    wait_until(MIN, "both actors' handshakes", || {
        get(
            &sys.learner_stats(),
            "handshakes_total{outcome=\"accepted\"}",
        ) >= 2.0
    })
    .unwrap();
    let run = sys.run_dir();
    let metrics = wait_finished(&mut sys.learner, &run, t_max);

    // Every trained episode is whole, both actors contributed, and later episodes were played
    // with weights the learner published after its first ones.
    let trained = sys.trained();
    assert!(
        trained.len() >= (t_max / 60) as usize,
        "{} trained",
        trained.len()
    );
    let actors: HashSet<u64> = trained
        .iter()
        .map(|e| e["actor"].as_u64().unwrap())
        .collect();
    assert_eq!(actors, HashSet::from([sys.id(0) as u64, sys.id(1) as u64]));
    let first_version = 1_000_000_001u64;
    let newest = trained
        .iter()
        .map(|e| e["policy_version"].as_u64().unwrap())
        .max()
        .unwrap();
    assert!(
        newest > first_version + 5,
        "actors kept the first weights: newest {newest}: {:?}\n{}",
        trained
            .iter()
            .map(|e| (
                e["actor"].as_u64().unwrap(),
                e["episode"].as_u64().unwrap() % 1000,
                e["policy_version"].as_u64().unwrap() - 1_000_000_000
            ))
            .collect::<Vec<_>>(),
        sys.diag()
    );
    assert!(
        sys.episodes().iter().all(|e| e["outcome"] == "trained"),
        "an episode was discarded"
    );

    // τ = 0.99 is unreachable (F < 0.99 most rounds): ḡ > 0 and λ climbs from 0.
    let c = sys.coord_stats();
    assert!(get(&c, "fairgne_dual_lambda") > 0.0, "{c:?}");
    assert!(get(&c, "fairgne_dual_version") >= 2.0);
    let last = metrics.last().unwrap();
    assert!(last["lambda_now"].as_f64().unwrap() > 0.0);
    assert!(last["lambda_version"].as_u64().unwrap() >= 1);
    assert_eq!(last["tau"].as_f64().unwrap(), 0.99);
    assert!(last["updates"].as_u64().unwrap() > 0);
    for key in [
        "env_steps",
        "success",
        "jfi",
        "lambda",
        "lambda_version",
        "constraint_sat",
        "kkt_sat",
    ] {
        assert!(last.get(key).is_some(), "metrics.jsonl lacks {key}");
    }
    sys.stop_actors();
}

/// The terminal cost as services: the coordinator reads `[dual] cost = "terminal"` and
/// `idle = "violation"` from its config file (as `fairgne train` writes it), the learner
/// charges the last transition, and λ rises under an unreachable τ from ḡ = mean(τ − F(w_T)).
#[test]
fn terminal_cost_services_raise_lambda_under_an_unreachable_tau() {
    terminal_cost_services_raise_lambda("terminal", 0.99, "", 0.99);
}

/// `dual.margin` as services: τ = 0.01 is slack (F ≥ 1/3 once any work is done; without
/// the margin λ stays 0 here), but charged at τ + 0.98 = 0.99 by the coordinator and the
/// learner alike it is not, so λ rises; every "met τ" count still reads τ = 0.01.
#[test]
fn a_margin_makes_a_slack_tau_bind_in_the_services() {
    terminal_cost_services_raise_lambda("margin", 0.01, "margin = 0.98\n", 0.99);
}

/// Trains with the terminal cost at `tau` (plus the `extra` [dual] lines in both the run's
/// and the coordinator's config) and checks that λ rose by at most η·`charged` an update.
fn terminal_cost_services_raise_lambda(name: &str, tau: f64, extra: &str, charged: f64) {
    let t_max = 4000;
    let dual = format!("cost = \"terminal\"\nidle = \"violation\"\n{extra}");
    let config = format!("{}{dual}", tiny_config(tau, t_max, 3));
    let mut sys = System::start_coordinated(name, &config, 2, &[], |dir| {
        let file = dir.join("coordinator.toml");
        std::fs::write(&file, format!("[dual]\n{dual}")).unwrap();
        let mut a = coordinator_args(dir, tau, 0.05);
        a.extend(["--config".to_string(), file.display().to_string()]);
        a
    });
    let run = sys.run_dir();
    let metrics = wait_finished(&mut sys.learner, &run, t_max);
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(resolved.contains("cost = \"terminal\""), "{resolved}");
    let c = sys.coord_stats();
    let (lambda, updates) = (
        get(&c, "fairgne_dual_lambda"),
        get(&c, "fairgne_dual_updates_total"),
    );
    assert!(lambda > 0.0, "{c:?}\n{}", sys.diag());
    // One terminal charge is at most the charged τ − 0 per episode, so each update moves λ
    // by at most η·τ; the stepwise cost sums up to 50 rounds and would move it far more.
    assert!(
        lambda <= 0.05 * charged * updates + 1e-9,
        "λ {lambda} after {updates} updates"
    );
    let last = metrics.last().unwrap();
    assert!(last["lambda_now"].as_f64().unwrap() > 0.0, "{last}");
    assert_eq!(last["tau"].as_f64().unwrap(), tau);
    assert!(
        sys.episodes().iter().all(|e| e["outcome"] == "trained"),
        "an episode was discarded"
    );
    sys.stop_actors();
}

#[test]
fn lambda_stays_zero_under_a_slack_tau() {
    let t_max = 2000;
    let mut sys = System::start("slack", 0.01, 0.05, t_max, 2, &[]);
    let run = sys.run_dir();
    let metrics = wait_finished(&mut sys.learner, &run, t_max);
    // F(w) ≥ 1/3 for three agents once any load is non-zero, so ḡ < 0 and λ stays at its
    // lower bound 0; a pinned λ does not bump the version.
    let c = sys.coord_stats();
    assert!(
        get(&c, "fairgne_dual_episodes_total{outcome=\"accepted\"}") >= 20.0,
        "{c:?}"
    );
    assert_eq!(get(&c, "fairgne_dual_lambda"), 0.0);
    assert_eq!(get(&c, "fairgne_dual_version"), 0.0);
    for m in &metrics {
        assert_eq!(m["lambda"].as_f64().unwrap(), 0.0);
        assert_eq!(m["lambda_version"].as_u64().unwrap(), 0);
        assert_eq!(m["kkt_sat"].as_f64().unwrap(), 1.0);
    }
    sys.stop_actors();
}

#[test]
fn a_killed_actor_s_partial_episode_is_discarded_never_trained_and_a_restart_rejoins() {
    let mut sys = System::start("killactor", 0.85, 0.05, 1_000_000, 3, &[]);
    wait_until(MIN, "10 trained episodes", || sys.trained().len() >= 10).unwrap();
    // Kill actor 1 until it dies mid-episode (it nearly always is: it streams or waits on
    // backpressure inside an episode; between episodes it only reports).
    let mut discarded = None;
    for _ in 0..3 {
        sys.actors[1].as_mut().unwrap().kill9().unwrap();
        let found = wait_until(Duration::from_secs(10), "a discard of actor 1", || {
            sys.episodes()
                .iter()
                .any(|e| e["outcome"] == "discarded" && e["actor"] == sys.id(1))
        });
        if found.is_ok() {
            discarded = sys
                .episodes()
                .into_iter()
                .find(|e| e["outcome"] == "discarded" && e["actor"] == sys.id(1));
            break;
        }
        let a = sys.spawn_actor(1, &[]);
        sys.actors[1] = Some(a);
        let before = sys
            .trained()
            .iter()
            .filter(|e| e["actor"] == sys.id(1))
            .count();
        wait_until(MIN, "actor 1 back", || {
            sys.trained()
                .iter()
                .filter(|e| e["actor"] == sys.id(1))
                .count()
                > before
        })
        .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    }
    let d = discarded.expect("actor 1 was never killed mid-episode in 3 tries");
    assert_eq!(d["reason"], "actor_gone", "{d}");
    // The endpoint is refreshed every 100 ms; the episode log at once.
    wait_until(Duration::from_secs(5), "the discard in the metrics", || {
        get(
            &sys.learner_stats(),
            "episodes_discarded_total{reason=\"actor_gone\"}",
        ) >= 1.0
    })
    .unwrap();
    let m = sys.learner_stats();
    assert!(get(&m, "dead_actors_total") >= 1.0);

    // The run goes on with the other two.
    let n = sys.trained().len();
    wait_until(MIN, "training to continue", || sys.trained().len() >= n + 5)
        .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    // Restarted, actor 1 rejoins with new episodes.
    let a = sys.spawn_actor(1, &[]);
    sys.actors[1] = Some(a);
    let log_len = sys.episodes().len();
    wait_until(MIN, "actor 1 trained again", || {
        sys.episodes()[log_len..]
            .iter()
            .any(|e| e["outcome"] == "trained" && e["actor"] == sys.id(1))
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    // No trained episode is the discarded one.
    let bad = (d["actor"].clone(), d["episode"].clone());
    assert!(
        !sys.trained()
            .iter()
            .any(|e| (e["actor"].clone(), e["episode"].clone()) == bad),
        "the discarded episode {bad:?} was trained on"
    );
    sys.stop_cleanly();
}

#[test]
fn a_killed_coordinator_comes_back_with_its_lambda_and_nothing_is_counted_twice() {
    let mut sys = System::start("killcoord", 0.99, 0.002, 1_000_000, 2, &[]);
    wait_until(MIN, "λ version 3 at the learner", || {
        get(&sys.learner_stats(), "lambda_version") >= 3.0
    })
    .unwrap();
    // What subscribers were told: WatchLambda streams persisted versions only (the
    // coordinator's own metrics may run ahead of its disk by one group commit).
    let seen = get(&sys.learner_stats(), "lambda_version");
    assert!(seen >= 1.0);
    let addr = sys.coord.addr;
    sys.coord.process.kill9().unwrap();
    std::thread::sleep(Duration::from_millis(700));
    let args = coordinator_args(sys.dir.path(), 0.99, 0.002);
    // Same port: the learner and actors were given this address.
    let mut args2 = vec!["--listen".to_string(), addr.to_string()];
    args2.extend(args);
    let proc = Spawned::spawn(fairgne_tests::COORDINATOR_BIN, &args2).unwrap();
    proc.wait_for_line("listening on ", Duration::from_secs(30))
        .unwrap();
    let maddr = proc
        .wait_for_line("metrics on ", Duration::from_secs(5))
        .unwrap()
        .parse()
        .unwrap();
    sys.coord = CoordinatorProcess {
        process: proc,
        addr,
        metrics_addr: Some(maddr),
    };
    let after = sys.coord_stats();
    // Restored from disk: at least every version a subscriber saw before the kill.
    assert!(
        get(&after, "fairgne_dual_version") >= seen,
        "learner saw version {seen}, the restarted coordinator has {after:?}"
    );
    assert!(get(&after, "fairgne_dual_lambda") > 0.0);
    let v0 = get(&after, "fairgne_dual_version");
    // The learner's watch reconnects and follows new versions; the actors report again.
    wait_until(MIN, "new λ versions reach the learner", || {
        let m = sys.learner_stats();
        get(&m, "coordinator_connected") == 1.0 && get(&m, "lambda_version") > v0
    })
    .unwrap();
    assert!(get(&sys.learner_stats(), "coordinator_reconnects_total") >= 1.0);
    // Every episode the actors finished is counted exactly once, across the outage: stop
    // them (they flush their report queues) and compare with their own counts.
    sys.stop_actors();
    let finished: u64 = sys
        .actors
        .iter()
        .flatten()
        .map(|a| log_field(&a.stderr(), "fairgne-actor stopped", "episodes").expect("no stop line"))
        .sum();
    let c = sys.coord_stats();
    let accepted = get(&c, "fairgne_dual_episodes_total{outcome=\"accepted\"}");
    assert_eq!(
        accepted, finished as f64,
        "coordinator accepted {accepted}, actors finished {finished}: {c:?}"
    );
    sys.learner.terminate().unwrap();
    assert!(
        sys.learner
            .wait_exit(Duration::from_secs(20))
            .unwrap()
            .success()
    );
}

fn checkpoint_t_env(stderr: &str) -> Vec<u64> {
    stderr
        .lines()
        .filter(|l| l.contains("checkpoint written"))
        .filter_map(|l| {
            l.split("t_env=")
                .nth(1)?
                .split_whitespace()
                .next()?
                .trim_matches(|c: char| !c.is_ascii_digit())
                .parse()
                .ok()
        })
        .collect()
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_without_going_backwards() {
    let t_max = 2500;
    let mut sys = System::start("killlearner", 0.85, 0.05, t_max, 2, &[]);
    wait_until(MIN, "a checkpoint past 500 steps", || {
        checkpoint_t_env(&sys.learner.stderr())
            .iter()
            .any(|&t| t >= 500)
    })
    .unwrap();
    let ckpt = *checkpoint_t_env(&sys.learner.stderr()).last().unwrap();
    let ckpt_updates = read_jsonl(&sys.run_dir().join("metrics.jsonl"))
        .iter()
        .find(|m| m["env_steps"].as_u64() == Some(ckpt))
        .map(|m| m["updates"].as_u64().unwrap())
        .unwrap();
    sys.learner.kill9().unwrap();
    let (learner, metrics) = start_learner(
        sys.dir.path(),
        &sys.config,
        &sys.coord.url(),
        &sys.prefix,
        &["--resume"],
    );
    let resumed = learner.stderr();
    let line = resumed
        .lines()
        .find(|l| l.contains("resumed"))
        .expect("no resumed line");
    assert!(line.contains(&format!("t_env={ckpt}")), "{line}");
    let m = scrape(metrics).unwrap();
    assert!(get(&m, "t_env") >= ckpt as f64);
    assert!(get(&m, "updates_total") >= ckpt_updates as f64);
    sys.learner = learner;
    sys.metrics = metrics;
    let run = sys.run_dir();
    let lines = wait_finished(&mut sys.learner, &run, t_max);
    // One line per evaluation, in order: the evaluations after the checkpoint were dropped
    // and redone, never duplicated; t_env and updates only grow.
    for w in lines.windows(2) {
        assert!(
            w[1]["env_steps"].as_u64() > w[0]["env_steps"].as_u64(),
            "{} then {}",
            w[0],
            w[1]
        );
        assert!(w[1]["updates"].as_u64() >= w[0]["updates"].as_u64());
    }
    // The episode log of both learners: t_env grows, except once, where the restarted one
    // continues from the checkpoint (redoing what the killed one did after it).
    let t_env: Vec<u64> = sys
        .trained()
        .iter()
        .map(|e| e["t_env"].as_u64().unwrap())
        .collect();
    let drops: Vec<usize> = (1..t_env.len())
        .filter(|&i| t_env[i] <= t_env[i - 1])
        .collect();
    assert!(
        drops.len() <= 1,
        "t_env went back more than once: {drops:?}"
    );
    if let Some(&i) = drops.first() {
        assert!(
            t_env[i] > ckpt && t_env[i] <= ckpt + 50,
            "restart continued at {} (checkpoint {ckpt})",
            t_env[i]
        );
    }
    sys.stop_actors();
}

/// Replaces the timing fields, which differ run to run, by 0.
/// MAPPO with three asynchronous actors and a strict staleness bound (0 updates): an episode
/// played with weights older than the newest update is dropped and counted, never trained
/// on; a killed actor's partial episode is discarded; λ rises under an unreachable τ.
#[test]
fn mappo_services_drop_stale_episodes_survive_a_killed_actor_and_raise_lambda() {
    let config = tiny_ppo_config("mappo", 0.99, 1_000_000, 3, 0);
    let mut sys = System::start_with("mappo", &config, 0.99, 0.05, 3, &[]);
    wait_until(MIN, "updates and stale episodes", || {
        let m = sys.learner_stats();
        get(&m, "updates_total") >= 3.0 && get(&m, "episodes_stale_total") >= 1.0
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    // Kill actor 1 until it dies mid-episode (as for QMIX).
    let mut discarded = false;
    for _ in 0..3 {
        sys.actors[1].as_mut().unwrap().kill9().unwrap();
        discarded = wait_until(Duration::from_secs(10), "a discard of actor 1", || {
            sys.episodes()
                .iter()
                .any(|e| e["outcome"] == "discarded" && e["actor"] == sys.id(1))
        })
        .is_ok();
        if discarded {
            break;
        }
        sys.actors[1] = Some(sys.spawn_actor(1, &[]));
        std::thread::sleep(Duration::from_secs(2));
    }
    assert!(discarded, "actor 1 was never killed mid-episode in 3 tries");
    sys.actors[1] = None; // killed: no clean exit to check
    let n = sys.trained().len();
    wait_until(MIN, "training to go on", || sys.trained().len() >= n + 8)
        .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    wait_until(MIN, "λ above 0", || {
        get(&sys.coord_stats(), "fairgne_dual_lambda") > 0.0
    })
    .unwrap();

    let episodes = sys.episodes();
    let trained: Vec<&Value> = episodes
        .iter()
        .filter(|e| e["outcome"] == "trained")
        .collect();
    let stale: Vec<&Value> = episodes
        .iter()
        .filter(|e| e["outcome"] == "stale")
        .collect();
    // Trained on current weights only; the stale ones were older (or an earlier learner's).
    assert!(trained.iter().all(|e| e["update_lag"] == 0), "{trained:?}");
    assert!(!stale.is_empty());
    assert!(
        stale
            .iter()
            .all(|e| e["update_lag"].is_null() || e["update_lag"].as_u64().unwrap() >= 1),
        "{stale:?}"
    );
    let key = |e: &Value| (e["actor"].clone(), e["episode"].clone());
    let trained_keys: HashSet<_> = trained.iter().map(|e| key(e)).collect();
    for e in episodes.iter().filter(|e| e["outcome"] != "trained") {
        assert!(!trained_keys.contains(&key(e)), "{e} was also trained on");
    }
    // The endpoint agrees with the log (it is refreshed every 100 ms).
    wait_until(Duration::from_secs(5), "the counters", || {
        let m = sys.learner_stats();
        get(&m, "episodes_stale_total") >= stale.len() as f64
            && get(&m, "episodes_by_update_lag_total{lag=\"0\"}") >= trained.len() as f64
    })
    .unwrap();
    let m = sys.learner_stats();
    assert_eq!(get(&m, "episodes_by_update_lag_total{lag=\"1\"}"), 0.0);
    assert_eq!(get(&m, "transitions_total{outcome=\"invalid\"}"), 0.0);
    sys.stop_cleanly();
}

/// The network transport: a remote actor streams over gRPC beside a shared-memory one; both
/// are trained on. Killed with -9 mid-episode, the remote actor's open episode is discarded
/// (never trained on in part); restarted, it finds the learner again; a client that sends
/// what no fairgne actor would is refused with INVALID_ARGUMENT and changes nothing; a
/// learner killed and restarted with `--resume` on its address is found again by the
/// remote actor still running.
#[test]
fn a_remote_actor_over_grpc_trains_beside_a_local_one_and_its_death_loses_nothing() {
    // A fixed port, so the restarted learner is where the remote actor looks.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let grpc_addr = format!("127.0.0.1:{port}");
    let mut sys = System::start(
        "grpc",
        0.99,
        0.05,
        1_000_000,
        1,
        &["--grpc-addr", &grpc_addr],
    );
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    let remote = ["--transport", "grpc", "--learner", addr.as_str()];
    sys.actors.push(Some(sys.spawn_actor(1, &remote)));
    let by = |sys: &System, slot: u32| sys.trained_of(sys.id(slot));
    wait_until(MIN, "episodes of both actors trained", || {
        by(&sys, 0) >= 3 && by(&sys, 1) >= 3
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let m = sys.learner_stats();
    assert!(
        get(&m, "env_steps_received_total{transport=\"grpc\"}") > 0.0,
        "{m:?}"
    );
    assert!(
        get(&m, "env_steps_received_total{transport=\"shm\"}") > 0.0,
        "{m:?}"
    );
    assert_eq!(get(&m, "actors{transport=\"grpc\"}"), 1.0, "{m:?}");
    assert_eq!(get(&m, "grpc_policy_watchers"), 1.0, "{m:?}");
    assert_eq!(get(&m, "grpc_transitions_total{outcome=\"invalid\"}"), 0.0);

    // A forged stream: bytes that are no whole transition.
    forged_stream(&addr);
    wait_until(Duration::from_secs(5), "the refusal counted", || {
        get(
            &sys.learner_stats(),
            "grpc_streams_total{outcome=\"refused\"}",
        ) >= 1.0
    })
    .unwrap();

    // kill -9 the remote actor until it dies inside an episode.
    let mut discarded = false;
    for _ in 0..3 {
        sys.actors[1].as_mut().unwrap().kill9().unwrap();
        discarded = wait_until(
            Duration::from_secs(10),
            "a discard of the remote actor",
            || {
                sys.episodes()
                    .iter()
                    .any(|e| e["outcome"] == "discarded" && e["actor"] == sys.id(1))
            },
        )
        .is_ok();
        if discarded {
            break;
        }
        sys.actors[1] = Some(sys.spawn_actor(1, &remote));
        std::thread::sleep(Duration::from_secs(2));
    }
    assert!(
        discarded,
        "the remote actor was never killed mid-episode in 3 tries\n{}",
        sys.diag()
    );
    let d = sys
        .episodes()
        .into_iter()
        .find(|e| e["outcome"] == "discarded" && e["actor"] == sys.id(1))
        .unwrap();
    assert_eq!(d["reason"], "actor_gone", "{d}");
    // Restarted, it connects again and is trained on; the local actor never stopped.
    let before = by(&sys, 1);
    sys.actors[1] = Some(sys.spawn_actor(1, &remote));
    wait_until(MIN, "the restarted remote actor trained on", || {
        by(&sys, 1) > before
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let key = |e: &Value| (e["actor"].clone(), e["episode"].clone());
    assert!(
        !sys.trained().iter().any(|e| key(e) == key(&d)),
        "the discarded episode {d} was trained on"
    );

    // kill -9 the learner and restart it with --resume on the same address: the remote
    // actor, which kept running, reconnects and is trained on by the new learner.
    sys.learner.kill9().unwrap();
    let (learner, metrics) = start_learner(
        sys.dir.path(),
        &sys.config,
        &sys.coord.url(),
        &sys.prefix,
        &["--resume", "--grpc-addr", &grpc_addr],
    );
    sys.learner = learner;
    sys.metrics = metrics;
    let log_len = sys.episodes().len();
    wait_until(
        MIN,
        "the remote actor trained on by the restarted learner",
        || {
            sys.episodes()[log_len.min(sys.episodes().len())..]
                .iter()
                .any(|e| e["outcome"] == "trained" && e["actor"] == sys.id(1))
        },
    )
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    // The page is refreshed by the training thread: on a loaded machine it may still show
    // the moment between the actor's reconnect attempts, so wait for it (briefly).
    wait_until(
        Duration::from_secs(10),
        "the remote actor's stream on the page",
        || get(&sys.learner_stats(), "actors{transport=\"grpc\"}") == 1.0,
    )
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    sys.stop_cleanly();
}

/// Opens a transition stream to the learner at `addr` and sends 10 bytes: the learner must
/// end it with INVALID_ARGUMENT.
fn forged_stream(addr: &str) {
    use fairgne_proto::v1::RawTransitions;
    use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let status = rt.block_on(async {
        let mut c = LearnerStreamClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        let msg = RawTransitions {
            actor_id: 4242,
            transitions: vec![0u8; 10],
            incarnation: 1,
        };
        c.stream_transitions(tokio_stream::iter([msg]))
            .await
            .unwrap_err()
    });
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("10 bytes"), "{status:?}");
}

fn without_timing(mut v: Value) -> Value {
    for k in ["updates_per_s", "env_steps_per_s", "wall_s"] {
        v[k] = Value::from(0.0);
    }
    v
}

fn run_fairgne(args: &[String]) -> Spawned {
    Spawned::spawn(FAIRGNE_BIN, args).unwrap()
}

fn train_args(config: &Path, run_dir: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        config.display().to_string(),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--seed".into(),
        "11".into(),
        "--quiet".into(),
    ];
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

#[test]
fn lockstep_with_one_actor_reproduces_the_in_process_metrics() {
    lockstep_reproduces_in_process("lockstep", &tiny_config(0.99, 1500, 3));
}

/// MAPPO as services: the actor samples from the published policy and ships each action's
/// log-probability, the learner assembles them into its batches — bit for bit the
/// in-process run (with the same dual steps through the coordinator).
#[test]
fn mappo_lockstep_with_one_actor_reproduces_the_in_process_metrics() {
    let dir = lockstep_reproduces_in_process(
        "lockstep-mappo",
        &tiny_ppo_config("mappo", 0.99, 1500, 3, 0),
    );
    let m = read_jsonl(&dir.path().join("lockstep").join("metrics.jsonl"));
    let last = m.last().unwrap();
    assert!(last["updates"].as_u64().unwrap() >= 5, "{last}");
    assert!(last["ppo"]["entropy"].as_f64().unwrap() > 0.0, "{last}");
}

/// `fairgne train --in-process` and `fairgne train --lockstep --actors 1` on `config`
/// write the same metrics (timings aside); returns the folder holding both runs.
fn lockstep_reproduces_in_process(tag: &str, config_text: &str) -> TempDir {
    let dir = TempDir::new(tag).unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, config_text).unwrap();
    let (a, b) = (dir.path().join("in-process"), dir.path().join("lockstep"));
    let mut p = run_fairgne(&train_args(&config, &a, &["--in-process"]));
    assert!(p.wait_exit(MIN).unwrap().success(), "{}", p.stderr());
    let mut q = run_fairgne(&train_args(&config, &b, &["--lockstep", "--actors", "1"]));
    let st = q.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", q.stderr());
    let ma: Vec<Value> = read_jsonl(&a.join("metrics.jsonl"))
        .into_iter()
        .map(without_timing)
        .collect();
    let mb: Vec<Value> = read_jsonl(&b.join("metrics.jsonl"))
        .into_iter()
        .map(without_timing)
        .collect();
    assert_eq!(ma.len(), 4, "evaluations at 0, 500, 1000, 1500");
    assert!(
        ma.last().unwrap()["lambda_version"].as_u64().unwrap() > 0,
        "λ never moved: a weak test"
    );
    assert_eq!(ma, mb);
    // The run folder has what the issue asks for.
    for f in [
        "config.toml",
        "metrics.jsonl",
        "logs/learner.log",
        "logs/dual-coordinator.log",
        "logs/actor-0.log",
    ] {
        assert!(b.join(f).is_file(), "{f} missing");
    }
    dir
}

/// `fairgne train --actors 1 --remote-actors 1`: one actor over shared memory and one over
/// the learner's gRPC stream in one run, to t_max.
#[test]
fn fairgne_train_runs_a_shared_memory_and_a_remote_actor_together() {
    let dir = TempDir::new("train-remote").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.85, 1500, 3)).unwrap();
    let run = dir.path().join("run");
    let mut p = run_fairgne(&train_args(
        &config,
        &run,
        &["--actors", "1", "--remote-actors", "1"],
    ));
    let st = p.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", p.stderr());
    let m = read_jsonl(&run.join("metrics.jsonl"));
    assert!(m.last().unwrap()["env_steps"].as_u64().unwrap() >= 1500);
    let log = |f: &str| std::fs::read_to_string(run.join("logs").join(f)).unwrap();
    assert!(log("learner.log").contains("grpc on 127.0.0.1:"));
    // Actor 0 over shared memory, actor 1 over gRPC, and both sent transitions.
    for (a, transport) in [("actor-0.log", "shm"), ("actor-1.log", "grpc")] {
        let text = log(a);
        assert!(
            text.contains(&format!("transport=\"{transport}\""))
                || text.contains(&format!("transport={transport}")),
            "{a}: {text}"
        );
        let sent = log_field(&text, "rollout stopped", "sent").unwrap_or(0);
        assert!(sent > 0, "{a}: {text}");
    }
}

/// Publishes malformed and orphan messages on the transition service until `stop`:
/// random bytes, a bad magic, a future schema, other dims, NaN, unavailable actions,
/// fragments of episodes that never started, and episodes that start and never end.
fn garbage_publisher(
    prefix: String,
    dims: fairgne_transport::wire::Dims,
    stop: fairgne_core::shutdown::Shutdown,
) -> std::thread::JoinHandle<u64> {
    use fairgne_transport::shm::{self, ShmConfig, TransitionPublisher, create_node};
    use fairgne_transport::wire::{Dims, Transition, flags};
    std::thread::spawn(move || {
        let node = create_node("fairgne-test-garbage").unwrap();
        let cfg = ShmConfig {
            prefix,
            ..ShmConfig::default()
        };
        let mut publisher =
            TransitionPublisher::open(&node, &cfg, 999, shm::MAX_BATCH, stop.clone()).unwrap();
        if publisher.handshake(dims, |_| {}).is_err() {
            return 0;
        }
        let mut rng = fairgne_core::rng::Rng::seed_from_u64(5);
        let mut sent = 0u64;
        let valid = |t: u32, ep: u64| {
            let mut m = Transition::new(999, ep, t, dims);
            for a in 0..3 {
                let mut avail = [false; 10];
                avail[0] = true;
                m.set_avail(a, &avail);
            }
            m
        };
        let mut k = 0u64;
        while !stop.is_requested() {
            k += 1;
            let mut batch = Vec::new();
            // Random bytes over the whole message.
            let mut raw = valid(0, k);
            // SAFETY: Transition is plain integers and floats (see core::wire): any bytes
            // are a valid value.
            let bytes = unsafe {
                std::slice::from_raw_parts_mut(
                    (&mut raw as *mut Transition).cast::<u8>(),
                    std::mem::size_of::<Transition>(),
                )
            };
            for b in bytes.iter_mut() {
                *b = (rng.next_f64() * 256.0) as u8;
            }
            batch.push(raw);
            let mut m = valid(1, k);
            m.magic ^= 1;
            batch.push(m);
            let mut m = valid(1, k);
            m.schema_version = 99;
            batch.push(m);
            let mut m = Transition::new(
                999,
                k,
                1,
                Dims::new(dims.obs_dim - 1, dims.state_dim).unwrap(),
            );
            m.avail = [[1; 10]; 3];
            batch.push(m);
            let mut m = valid(1, k);
            m.reward = f64::NAN;
            batch.push(m);
            let mut m = valid(1, k);
            m.actions = [3, 0, 0];
            batch.push(m);
            // Well-formed, but of no open episode: dropped as orphans.
            batch.push(valid(5, k));
            let mut last = valid(6, k);
            last.flags |= flags::LAST | flags::TRUNCATED;
            batch.push(last);
            // An episode that starts and never ends (discarded on timeout, never trained).
            batch.push(valid(0, 1_000_000 + k));
            // The garbage goes out in batches, between valid messages, as an actor's would.
            if publisher.send_batch(&batch).is_err() {
                return sent;
            }
            sent += batch.len() as u64;
            std::thread::sleep(Duration::from_millis(2));
        }
        sent
    })
}

#[test]
fn a_garbage_publisher_does_not_disturb_a_lockstep_run() {
    let dir = TempDir::new("garbage").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.99, 1000, 4)).unwrap();
    // The reference: the same seed in one process.
    let reference = dir.path().join("in-process");
    let mut p = run_fairgne(&train_args(&config, &reference, &["--in-process"]));
    assert!(p.wait_exit(MIN).unwrap().success(), "{}", p.stderr());

    let prefix = unique_prefix("garbage");
    let coord = start_coordinator(&coordinator_args(dir.path(), 0.99, 0.05));
    let (mut learner, _) = start_learner(
        dir.path(),
        &config,
        &coord.url(),
        &prefix,
        &["--lockstep", "--seed", "11", "--episode-timeout-ms", "500"],
    );
    let scenario = fairgne_hospital::Scenario::default();
    let dims =
        fairgne_transport::wire::Dims::new(scenario.obs_dim(), scenario.state_dim()).unwrap();
    let stop = fairgne_core::shutdown::Shutdown::new();
    let garbage = garbage_publisher(prefix.clone(), dims, stop.clone());
    std::thread::sleep(Duration::from_millis(300));
    let cfg_with_seed = dir.path().join("train-s11.toml");
    std::fs::write(&cfg_with_seed, tiny_config(0.99, 1000, 11)).unwrap();
    let mut actor = Spawned::spawn(
        ACTOR_BIN,
        &actor_args(&cfg_with_seed, 0, &coord.url(), &prefix, &["--lockstep"]),
    )
    .unwrap();
    let run = dir.path().join("run");
    let metrics = wait_finished(&mut learner, &run, 1000);
    stop.request();
    let sent = garbage.join().unwrap();
    assert!(sent > 100, "the garbage publisher sent only {sent}");
    let last = learner
        .wait_for_line("finished", Duration::from_secs(1))
        .unwrap();
    let invalid = summary_field(&last, "invalid");
    assert!(
        invalid >= 6 * (sent / 9).saturating_sub(100),
        "only {invalid} of {sent} refused: {last}"
    );
    // No trained episode came from the garbage, and the metrics are the in-process run's.
    assert!(
        read_jsonl(&run.join("episodes.jsonl"))
            .iter()
            .all(|e| e["outcome"] != "trained" || e["actor"] == 0)
    );
    let want: Vec<Value> = read_jsonl(&reference.join("metrics.jsonl"))
        .into_iter()
        .map(without_timing)
        .collect();
    let got: Vec<Value> = metrics.into_iter().map(without_timing).collect();
    assert_eq!(got, want);
    let _ = actor.terminate();
    let _ = actor.wait_exit(Duration::from_secs(20));
}

#[test]
fn fairgne_train_gives_up_on_a_service_that_does_not_come_back_and_names_it() {
    let dir = TempDir::new("launch-fail").unwrap();
    let bins = dir.path().join("bin");
    std::fs::create_dir_all(&bins).unwrap();
    for name in [fairgne_tests::COORDINATOR_BIN, LEARNER_BIN] {
        std::os::unix::fs::symlink(fairgne_tests::bin_path(name).unwrap(), bins.join(name))
            .unwrap();
    }
    let fake = bins.join(ACTOR_BIN);
    std::fs::write(
        &fake,
        "#!/bin/sh\necho 'actor failing on purpose' >&2\nexit 3\n",
    )
    .unwrap();
    let mut perms = std::fs::metadata(&fake).unwrap().permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
    std::fs::set_permissions(&fake, perms).unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.85, 100_000, 1)).unwrap();
    let run = dir.path().join("run");
    let bin_arg = bins.display().to_string();
    let mut p = run_fairgne(&train_args(
        &config,
        &run,
        &[
            "--actors",
            "1",
            "--max-restarts",
            "2",
            "--bin-dir",
            &bin_arg,
        ],
    ));
    let st = p.wait_exit(MIN).unwrap();
    assert!(!st.success());
    let err = p.stderr();
    assert!(
        err.contains("actor-0 exited with exit status: 3 and did not come back"),
        "{err}"
    );
    assert!(
        err.contains("actor failing on purpose"),
        "the error shows the log's tail: {err}"
    );
    // The rest was stopped cleanly.
    let learner_log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap();
    assert!(learner_log.contains("learner stopped"), "{learner_log}");
}

#[test]
fn fairgne_train_forwards_sigterm_to_every_service_and_resumes() {
    let dir = TempDir::new("launch-term").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.85, 1_000_000, 1)).unwrap();
    let run = dir.path().join("run");
    let mut p = run_fairgne(&train_args(&config, &run, &["--actors", "2"]));
    wait_until(MIN, "two evaluations", || {
        read_jsonl(&run.join("metrics.jsonl")).len() >= 2
    })
    .unwrap();
    p.terminate().unwrap();
    let st = p.wait_exit(MIN).unwrap();
    assert_eq!(st.code(), Some(128 + 15), "{}", p.stderr());
    let log = |f: &str| std::fs::read_to_string(run.join("logs").join(f)).unwrap();
    assert!(log("learner.log").contains("learner stopped"));
    assert!(log("dual-coordinator.log").contains("stopped"));
    for a in ["actor-0.log", "actor-1.log"] {
        assert!(log(a).contains("fairgne-actor stopped"), "{a}: {}", log(a));
    }
    assert!(
        !p.stderr().contains("not every service stopped cleanly"),
        "{}",
        p.stderr()
    );
    assert!(run.join("checkpoint.bin").is_file());
    let before = read_jsonl(&run.join("metrics.jsonl"));
    let t_env = before.last().unwrap()["env_steps"].as_u64().unwrap();
    // Resume it for 1000 more steps: the same folder, the coordinator's state, the checkpoint.
    let t_max = (t_env + 1000).to_string();
    let run_arg = run.display().to_string();
    let mut q = run_fairgne(&[
        "train".into(),
        "--resume".into(),
        "--run-dir".into(),
        run_arg,
        "--t-max".into(),
        t_max.clone(),
        "--quiet".into(),
        "--actors".into(),
        "2".into(),
    ]);
    let st = q.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", q.stderr());
    let after = read_jsonl(&run.join("metrics.jsonl"));
    assert!(after.len() > before.len() - 1);
    assert!(after.last().unwrap()["env_steps"].as_u64().unwrap() >= t_env + 1000);
    for w in after.windows(2) {
        assert!(w[1]["env_steps"].as_u64() > w[0]["env_steps"].as_u64());
    }
}

/// A t_max that is not a multiple of `eval_every` still ends with the final evaluation,
/// and the launcher takes the learner's exit at t_max as the end of the run (not a crash
/// to restart).
#[test]
fn fairgne_train_finishes_at_a_t_max_between_evaluations() {
    let dir = TempDir::new("finish").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.85, 1250, 3)).unwrap();
    let run = dir.path().join("run");
    let mut p = run_fairgne(&train_args(&config, &run, &["--actors", "2"]));
    let st = p.wait_exit(MIN).unwrap();
    let stderr = p.stderr();
    assert!(st.success(), "{st}: {stderr}");
    assert!(
        !stderr.contains("restarted"),
        "the learner was restarted: {stderr}"
    );
    let m = read_jsonl(&run.join("metrics.jsonl"));
    let steps: Vec<u64> = m.iter().map(|v| v["env_steps"].as_u64().unwrap()).collect();
    assert_eq!(
        steps.len(),
        4,
        "evaluations at 0, 500, 1000 and the end: {steps:?}"
    );
    assert!(steps[3] >= 1250, "{steps:?}");
    assert!(run.join("checkpoint.bin").is_file());
}

#[test]
fn actors_with_several_environments_publish_each_round_as_one_sample() {
    let dir = TempDir::new("envs").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.85, 1250, 3)).unwrap();
    let run = dir.path().join("run");
    let mut p = run_fairgne(&train_args(
        &config,
        &run,
        &["--actors", "2", "--envs-per-actor", "4"],
    ));
    let st = p.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", p.stderr());
    let log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap();
    let last = log
        .lines()
        .find(|l| l.starts_with("finished"))
        .unwrap_or_else(|| panic!("no final line: {log}"));
    let field = |name| summary_field(last, name);
    assert_eq!(field("invalid"), 0, "{last}");
    let (transitions, samples) = (field("transitions"), field("samples"));
    assert!(transitions >= 1250, "{last}");
    // A round of 4 environments is one sample of 4 or more transitions (a few rounds are
    // smaller: environments that stop at the end of the run).
    assert!(samples * 3 < transitions, "{last}");
    let m = read_jsonl(&run.join("metrics.jsonl"));
    assert!(m.last().unwrap()["env_steps"].as_u64().unwrap() >= 1250);
}

/// #18 item 9: `fairgne train --resume` (services) on a folder made `--in-process`
/// continues the checkpoint's multiplier: versions go on from the checkpoint's, and no
/// version names two different λ anywhere in the run's metrics.
#[test]
fn a_services_resume_of_an_in_process_run_continues_its_multiplier() {
    let dir = TempDir::new("resume-dual").unwrap();
    let config = dir.path().join("train.toml");
    std::fs::write(&config, tiny_config(0.99, 1000, 2)).unwrap();
    let run = dir.path().join("run");
    let mut p = run_fairgne(&train_args(&config, &run, &["--in-process"]));
    let st = p.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", p.stderr());
    let before = read_jsonl(&run.join("metrics.jsonl"));
    let last_version = before.last().unwrap()["lambda_version"].as_u64().unwrap();
    assert!(last_version > 0, "λ never moved in-process: {before:?}");

    let run_arg = run.display().to_string();
    let mut q = run_fairgne(&[
        "train".into(),
        "--resume".into(),
        "--run-dir".into(),
        run_arg,
        "--t-max".into(),
        "2000".into(),
        "--quiet".into(),
        "--actors".into(),
        "1".into(),
    ]);
    let st = q.wait_exit(MIN).unwrap();
    assert!(st.success(), "{st}: {}", q.stderr());
    let seed: Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("coordinator-resume.json")).unwrap(),
    )
    .unwrap();
    let seed_version = seed["version"].as_u64().unwrap();
    assert!(seed_version >= last_version, "{seed}");
    let log = std::fs::read_to_string(run.join("logs/dual-coordinator.log")).unwrap();
    assert!(
        log.contains("continuing the run's multiplier from its checkpoint"),
        "{log}"
    );
    let after = read_jsonl(&run.join("metrics.jsonl"));
    assert!(after.len() > before.len(), "no evaluation after the resume");
    let mut named: std::collections::BTreeMap<u64, f64> = Default::default();
    for w in after.windows(2) {
        let v = |m: &Value| m["lambda_version"].as_u64().unwrap();
        assert!(
            v(&w[1]) >= v(&w[0]),
            "the version went back: {} then {}",
            w[0],
            w[1]
        );
    }
    for m in &after {
        let (v, l) = (
            m["lambda_version"].as_u64().unwrap(),
            m["lambda"].as_f64().unwrap(),
        );
        let first = *named.entry(v).or_insert(l);
        assert_eq!(first, l, "version {v} names λ = {first} and λ = {l}");
    }
}

/// Issue #25: an actor id is held by one live process. A second process started with a live
/// remote actor's id, or with a shared-memory actor's id, is refused over gRPC
/// (ALREADY_EXISTS, counted) and keeps retrying without disturbing the holders; idle TCP
/// connections held open do not lock a new actor out either.
#[test]
fn an_actor_id_is_spoken_for_by_one_process_across_both_transports() {
    let mut sys = System::start(
        "claims",
        0.99,
        0.05,
        1_000_000,
        1,
        &["--grpc-addr", "127.0.0.1:0"],
    );
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    // A peer holding 300 connections that never send a byte, before the remote actor
    // connects: it still gets in (it evicts one of them) and is trained on.
    let mut idle = fairgne_tests::idle_connections(addr.parse().unwrap(), 300);
    let remote = ["--transport", "grpc", "--learner", addr.as_str()];
    sys.actors.push(Some(sys.spawn_actor(1, &remote)));
    let by = |sys: &System, slot: u32| sys.trained_of(sys.id(slot));
    wait_until(MIN, "episodes of both actors trained", || {
        by(&sys, 0) >= 2 && by(&sys, 1) >= 2
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let m = sys.learner_stats();
    assert!(
        get(&m, "grpc_connections_total{outcome=\"evicted\"}") >= 1.0,
        "{m:?}"
    );
    drop(idle.drain(..));

    // Impostors over gRPC: the remote actor's id, and the shared-memory actor's.
    let mut impostors = [sys.spawn_actor(1, &remote), sys.spawn_actor(0, &remote)];
    wait_until(Duration::from_secs(20), "both impostors refused", || {
        get(
            &sys.learner_stats(),
            "grpc_streams_total{outcome=\"claimed\"}",
        ) >= 2.0
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let before = (by(&sys, 0), by(&sys, 1));
    wait_until(MIN, "both holders trained on beside the impostors", || {
        by(&sys, 0) >= before.0 + 2 && by(&sys, 1) >= before.1 + 2
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let ids = [sys.id(0), sys.id(1)];
    let disturbed: Vec<Value> = sys
        .episodes()
        .into_iter()
        .filter(|e| e["outcome"] == "discarded" && ids.iter().any(|&i| e["actor"] == i))
        .collect();
    assert!(
        disturbed.is_empty(),
        "the holders' episodes were disturbed: {disturbed:?}"
    );
    for p in &mut impostors {
        assert!(
            p.stderr().contains("the learner refused this actor id"),
            "{}",
            p.stderr()
        );
        p.kill9().unwrap();
    }
    sys.stop_cleanly();
}

/// Issue #25: every valid transition of a remote actor ends trained or discarded with a
/// reason, through many kill -9s at random points: the env steps the learner received over
/// gRPC are exactly the trained episodes' rounds plus the discarded ones' messages, and
/// t_env counts only the trained.
#[test]
fn the_books_balance_through_many_kill9s_of_remote_actors() {
    let mut sys = System::start(
        "books",
        0.99,
        0.05,
        1_000_000,
        0,
        &["--grpc-addr", "127.0.0.1:0"],
    );
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    let remote = ["--transport", "grpc", "--learner", addr.as_str()];
    for slot in 0..2 {
        let a = sys.spawn_actor(slot, &remote);
        sys.actors.push(Some(a));
    }
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for k in 0..12 {
        std::thread::sleep(Duration::from_millis(300 + next() % 1200));
        let slot = k % 2;
        sys.actors[slot].as_mut().unwrap().kill9().unwrap();
        sys.actors[slot] = Some(sys.spawn_actor(slot as u32, &remote));
    }
    std::thread::sleep(Duration::from_secs(2));
    for a in sys.actors.iter_mut().flatten() {
        a.kill9().unwrap();
    }
    wait_until(
        Duration::from_secs(30),
        "every stream ended and settled",
        || {
            let m = sys.learner_stats();
            get(&m, "actors{transport=\"grpc\"}") == 0.0
                && get(&m, "open_episodes") == 0.0
                && get(&m, "queued_episodes") == 0.0
        },
    )
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let m = sys.learner_stats();
    let (mut trained, mut discarded, mut n_discarded) = (0u64, 0u64, 0);
    for e in sys.episodes() {
        match e["outcome"].as_str() {
            Some("trained") => trained += e["len"].as_u64().unwrap(),
            Some("discarded") => {
                assert_eq!(e["reason"], "actor_gone", "{e}");
                discarded += e["messages"].as_u64().unwrap();
                n_discarded += 1;
            }
            other => panic!("unexpected outcome {other:?}: {e}"),
        }
    }
    let received = get(&m, "env_steps_received_total{transport=\"grpc\"}") as u64;
    assert!(trained > 0 && n_discarded > 0, "{trained} {n_discarded}");
    assert_eq!(
        received,
        trained + discarded,
        "received {received} = trained {trained} + discarded {discarded} ({n_discarded} episodes)\n{m:?}"
    );
    assert_eq!(get(&m, "t_env") as u64, trained);
    sys.learner.terminate().unwrap();
    let st = sys.learner.wait_exit(Duration::from_secs(20)).unwrap();
    assert!(st.success(), "{}", sys.learner.stderr());
}

/// Forged transitions for the learner-stream load test: valid messages of `dims`, built
/// field by field as a client of `wire` would.
mod forge {
    use fairgne_proto::v1::RawTransitions;
    use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
    use fairgne_transport::grpc::encode_transitions;
    use fairgne_transport::wire::{Dims, N_ACTIONS, N_AGENTS, Transition, flags};
    use tonic::Status;

    fn message(actor: u32, ep: u64, t: u32, dims: Dims) -> Transition {
        let mut m = Transition::new(actor, ep, t, dims);
        for a in 0..N_AGENTS {
            let mut avail = [false; N_ACTIONS];
            avail[0] = true;
            m.set_avail(a, &avail);
        }
        m.jfi = 1.0;
        m
    }

    /// A whole episode of `rounds` no-op rounds, truncated, then its LAST message.
    pub fn episode(actor: u32, ep: u64, rounds: u32, dims: Dims) -> Vec<Transition> {
        let mut out: Vec<Transition> = (0..rounds).map(|t| message(actor, ep, t, dims)).collect();
        out.last_mut().unwrap().set_flag(flags::TRUNCATED, true);
        let mut last = message(actor, ep, rounds, dims);
        last.flags |= flags::LAST | flags::TRUNCATED;
        out.push(last);
        for m in &out {
            m.validate(dims).unwrap();
        }
        out
    }

    /// Only the first messages of `n` episodes (a flood of opened episodes).
    pub fn starts(actor: u32, n: u64, dims: Dims) -> Vec<Transition> {
        (0..n)
            .map(|ep| message(actor, 1_000 + ep, 0, dims))
            .collect()
    }

    pub fn raw(actor: u32, incarnation: u64, msgs: &[Transition]) -> RawTransitions {
        RawTransitions {
            actor_id: actor,
            transitions: encode_transitions(msgs),
            incarnation,
        }
    }

    /// Sends `batches` on one stream and returns how it ended.
    pub async fn stream(url: &str, batches: Vec<RawTransitions>) -> Result<(), Status> {
        let mut c = LearnerStreamClient::connect(url.to_string())
            .await
            .map_err(|e| Status::unavailable(e.to_string()))?;
        c.stream_transitions(tokio_stream::iter(batches))
            .await
            .map(|_| ())
    }
}

/// Issue #25's load test for the learner stream: honest actors (one over shared memory,
/// one over gRPC) train while hostile clients hijack an id, replay an episode, poison
/// rewards, flood opened episodes, hold silent connections, send an oversized message, and
/// the honest remote actor is killed -9 and restarted. The honest actors' episodes are all
/// trained exactly once (only the killed one's open episode discarded); every hostile act
/// is refused and counted by outcome; no update is skipped; and the run's loss curve stays
/// within an order of magnitude of a clean run's on the same config (a poison that got
/// through moves it by hundreds of orders: 1e300 rewards).
#[test]
fn honest_actors_train_exactly_once_beside_hostile_clients() {
    let clean = stream_run("clean", false);
    let hostile = stream_run("hostile", true);
    let losses = |m: &[Value]| -> Vec<f64> {
        m.iter()
            .filter_map(|e| e["loss"].as_f64())
            .filter(|l| *l > 0.0)
            .collect()
    };
    let (lc, lh) = (losses(&clean), losses(&hostile));
    assert!(!lc.is_empty() && !lh.is_empty(), "{clean:?}\n{hostile:?}");
    let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    assert!(lh.iter().all(|l| l.is_finite()), "{lh:?}");
    assert!(
        max(&lh) <= 10.0 * max(&lc),
        "hostile losses {lh:?} against clean {lc:?}"
    );
}

/// A run of the stream load test to its t_max, with the hostile clients or without;
/// returns its metrics.jsonl.
fn stream_run(tag: &str, hostile: bool) -> Vec<Value> {
    // Long enough for the attacks to land while it runs, short enough for a loaded CI.
    const T_MAX: u64 = 4000;
    let mut sys = System::start(tag, 0.99, 0.05, T_MAX, 1, &["--grpc-addr", "127.0.0.1:0"]);
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    let remote = ["--transport", "grpc", "--learner", addr.as_str()];
    sys.actors.push(Some(sys.spawn_actor(1, &remote)));
    let honest = [sys.id(0), sys.id(1)];
    if hostile {
        attack(&mut sys, &addr, honest);
    }
    let st = sys.learner.wait_exit(3 * MIN).unwrap();
    assert!(st.success(), "{st}: {}", sys.learner.stderr());
    let metrics = read_jsonl(&sys.run_dir().join("metrics.jsonl"));
    assert!(metrics.last().unwrap()["env_steps"].as_u64().unwrap() >= T_MAX);
    let last = metrics.last().unwrap();
    assert_eq!(last["updates_skipped"].as_u64().unwrap_or(0), 0, "{last}");
    let episodes = sys.episodes();
    let mut trained = HashSet::new();
    for e in &episodes {
        let key = (e["actor"].as_u64().unwrap(), e["episode"].as_u64().unwrap());
        if e["outcome"] == "trained" {
            assert!(trained.insert(key), "trained twice: {e}");
        }
        if e["outcome"] == "discarded" && honest.iter().any(|&h| e["actor"] == h) {
            assert_eq!(e["actor"], honest[1], "the shared-memory actor lost {e}");
            assert_eq!(e["reason"], "actor_gone", "{e}");
        }
    }
    let honest_discards = episodes
        .iter()
        .filter(|e| e["outcome"] == "discarded" && e["actor"] == honest[1])
        .count();
    assert!(
        honest_discards <= 1 + usize::from(!hostile),
        "{honest_discards}"
    );
    for a in sys.actors.iter_mut().flatten() {
        let _ = a.kill9();
    }
    metrics
}

/// The hostile clients of [`stream_run`], once both honest actors were trained on.
fn attack(sys: &mut System, addr: &str, honest: [u32; 2]) {
    use fairgne_transport::wire::Dims;
    let by = |sys: &System, id: u32| sys.trained_of(id);
    wait_until(MIN, "both honest actors trained", || {
        by(sys, honest[0]) >= 2 && by(sys, honest[1]) >= 2
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    let url = format!("http://{addr}");
    let cfg =
        fairgne_config::TrainConfig::from_toml(&std::fs::read_to_string(&sys.config).unwrap())
            .unwrap();
    let dims = Dims::new(cfg.scenario.obs_dim(), cfg.scenario.state_dim()).unwrap();
    let mut slow = fairgne_tests::idle_connections(addr.parse().unwrap(), 200);
    let (forger, flooder) = (sys.id(7), sys.id(8));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let results = rt.block_on(async {
        let ep = forge::episode(forger, 42, 5, dims);
        let mut poisoned = forge::episode(forger + 100, 43, 5, dims);
        poisoned[2].reward = 1e300;
        let hijack = forge::raw(honest[1], 12345, &forge::episode(honest[1], 1, 3, dims));
        let oversized = fairgne_proto::v1::RawTransitions {
            actor_id: forger,
            transitions: vec![0u8; 5 << 20],
            incarnation: 2,
        };
        let flood: Vec<_> = forge::starts(flooder, 300, dims)
            .chunks(30)
            .map(|c| forge::raw(flooder, 3, c))
            .collect();
        tokio::join!(
            forge::stream(&url, vec![hijack]),
            forge::stream(
                &url,
                vec![forge::raw(forger, 1, &ep), forge::raw(forger, 1, &ep)]
            ),
            forge::stream(&url, vec![forge::raw(forger + 100, 1, &poisoned)]),
            forge::stream(&url, flood),
            forge::stream(&url, vec![oversized]),
        )
    });
    let (hijack, replay, poison, flood, oversized) = results;
    assert_eq!(hijack.unwrap_err().code(), tonic::Code::AlreadyExists);
    replay.unwrap();
    poison.unwrap();
    flood.unwrap();
    assert_eq!(oversized.unwrap_err().code(), tonic::Code::OutOfRange);
    // kill -9 of the honest remote actor, and a restart with the same id.
    sys.actors[1].as_mut().unwrap().kill9().unwrap();
    let remote = ["--transport", "grpc", "--learner", addr];
    sys.actors[1] = Some(sys.spawn_actor(1, &remote));
    // Every hostile act refused and counted, while the run goes on.
    let counted = |m: &std::collections::HashMap<String, f64>| {
        let n = |k: &str| get(m, k);
        n("grpc_streams_total{outcome=\"claimed\"}") >= 1.0
            && n("episodes_discarded_total{reason=\"replayed\"}") >= 1.0
            && n("grpc_transitions_total{outcome=\"invalid\"}") >= 1.0
            && n("episodes_discarded_total{reason=\"over_limit\"}") >= 44.0
            && n("grpc_messages_oversized_total") >= 1.0
    };
    wait_until(Duration::from_secs(10), "the attacks counted", || {
        counted(&sys.learner_stats())
    })
    .unwrap_or_else(|e| panic!("{e}: {:?}", sys.learner_stats()));
    drop(slow.drain(..));
}

/// Issue #25: exactly once across a restart. An episode trained before the learner stopped
/// (its checkpoint saves the episodes handed on) is refused as a replay by the resumed one.
#[test]
fn a_replay_after_a_learner_restart_is_refused() {
    use fairgne_transport::wire::Dims;
    let mut sys = System::start(
        "replay-restart",
        0.99,
        0.05,
        1_000_000,
        0,
        &["--grpc-addr", "127.0.0.1:0"],
    );
    let cfg =
        fairgne_config::TrainConfig::from_toml(&std::fs::read_to_string(&sys.config).unwrap())
            .unwrap();
    let dims = Dims::new(cfg.scenario.obs_dim(), cfg.scenario.state_dim()).unwrap();
    let forger = sys.id(3);
    let ep = forge::episode(forger, 77, 4, dims);
    let send = |addr: &str| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let url = format!("http://{addr}");
        rt.block_on(forge::stream(&url, vec![forge::raw(forger, 5, &ep)]))
            .unwrap();
    };
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    send(&addr);
    wait_until(Duration::from_secs(20), "the episode trained", || {
        sys.trained().iter().any(|e| e["episode"] == 77)
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    sys.learner.terminate().unwrap();
    assert!(
        sys.learner
            .wait_exit(Duration::from_secs(20))
            .unwrap()
            .success()
    );
    let (learner, metrics) = start_learner(
        sys.dir.path(),
        &sys.config,
        &sys.coord.url(),
        &sys.prefix,
        &["--resume", "--grpc-addr", "127.0.0.1:0"],
    );
    sys.learner = learner;
    sys.metrics = metrics;
    let addr = sys
        .learner
        .wait_for_line("grpc on ", Duration::from_secs(10))
        .unwrap();
    send(&addr);
    wait_until(Duration::from_secs(20), "the replay refused", || {
        sys.episodes()
            .iter()
            .any(|e| e["episode"] == 77 && e["reason"] == "replayed")
    })
    .unwrap_or_else(|e| panic!("{e}\n{}", sys.diag()));
    assert_eq!(
        sys.trained().iter().filter(|e| e["episode"] == 77).count(),
        1
    );
    sys.stop_cleanly();
}
