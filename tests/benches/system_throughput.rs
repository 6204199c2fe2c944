//! Env steps per second of the whole distributed system (coordinator, learner, N actors,
//! the real binaries) with 1, 2 and 4 actors while the learner trains the default network
//! (hidden 64, batch 32, one update per episode), and where the learner's time goes.
//! `FAIRGNE_BENCH_ALGO=mappo` (or `ippo`) trains that backbone instead (EPyMARL's defaults:
//! one update per 10 episodes, `ppo.max_policy_lag` 1) and also prints the stale episodes
//! dropped and the lag, in updates, of those trained on. `FAIRGNE_BENCH_GRPC_ACTORS=K` makes
//! K of the actors remote (`--transport grpc` to the learner's `--grpc-addr`, over
//! loopback) and runs 4 actors only: K over gRPC against 4 over shared memory.
//!
//! Build the binaries in release first and point the bench at them:
//! `cargo build --release --workspace --bins && cargo bench -p fairgne-tests --bench system_throughput`
//! (the bench binary lives in target/release/deps, so `bin_dir` finds target/release).

use std::collections::HashMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use fairgne_tests::{
    ACTOR_BIN, CoordinatorProcess, LEARNER_BIN, Spawned, TempDir, actor_args, learner_args, scrape,
    unique_prefix,
};

const CONFIG: &str = "[scenario]\nteam = \"specialists\"\ntask = \"rescue_breath\"\n\
    [qmix]\nbatch_size = 32\nbuffer_size = 5000\nthreads = 1\n\
    [run]\nt_max = 100000000\neval_every = 100000000\neval_episodes = 5\ncheckpoint_every = 0\n\
    [shaping]\nmode = \"fair_gne\"\n[dual]\ntau = 0.85\n";

const PPO_CONFIG: &str = "[scenario]\nteam = \"specialists\"\ntask = \"rescue_breath\"\n\
    [algorithm]\nkind = \"ALGO\"\n[ppo]\nbatch_size = 10\n\
    [run]\nt_max = 100000000\neval_every = 100000000\neval_episodes = 5\ncheckpoint_every = 0\n\
    [shaping]\nmode = \"fair_gne\"\n[dual]\ntau = 0.85\n";

/// "qmix" unless `FAIRGNE_BENCH_ALGO` names another backbone.
fn algorithm() -> String {
    std::env::var("FAIRGNE_BENCH_ALGO").unwrap_or_else(|_| "qmix".into())
}

fn config_text() -> String {
    let algo = algorithm();
    match (algo.as_str(), no_updates()) {
        ("qmix", false) => CONFIG.to_string(),
        // The batch is the whole (never filled) buffer: no update runs, which shows what
        // the actors and the transport alone sustain.
        ("qmix", true) => CONFIG.replace(
            "batch_size = 32\nbuffer_size = 5000",
            "batch_size = 1000000\nbuffer_size = 1000000",
        ),
        (_, false) => PPO_CONFIG.replace("ALGO", &algo),
        (_, true) => PPO_CONFIG
            .replace("ALGO", &algo)
            .replace("batch_size = 10", "batch_size = 10000"),
    }
}

/// How many of the actors stream over gRPC (`FAIRGNE_BENCH_GRPC_ACTORS`, default 0).
fn grpc_actors() -> u32 {
    std::env::var("FAIRGNE_BENCH_GRPC_ACTORS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

fn no_updates() -> bool {
    std::env::var_os("FAIRGNE_BENCH_NO_UPDATES").is_some_and(|v| v == "1")
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs[xs.len() / 2]
}

fn get(m: &HashMap<String, f64>, k: &str) -> f64 {
    m.get(k).copied().unwrap_or(0.0)
}

const ACTIVITIES: [&str; 7] = [
    "update",
    "poll",
    "publish",
    "eval",
    "report",
    "checkpoint",
    "idle",
];

struct Window {
    steps_per_s: f64,
    updates_per_s: f64,
    busy: Vec<f64>,
    lag: f64,
    /// Publish → first use, p50 and p99 over recent versions (ms).
    first_use: (f64, f64),
    /// MAPPO/IPPO: share of assembled episodes dropped as stale, and the mean lag in
    /// updates of those trained on.
    stale_share: f64,
    update_lag: f64,
}

/// A scrape, retried: the endpoint serves one connection at a time.
fn scrape_ok(addr: SocketAddr) -> HashMap<String, f64> {
    for _ in 0..50 {
        if let Ok(m) = scrape(addr)
            && !m.is_empty()
        {
            return m;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("cannot scrape {addr}")
}

fn window(addr: SocketAddr, secs: f64) -> Window {
    let a = scrape_ok(addr);
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(secs));
    let b = scrape_ok(addr);
    let dt = t0.elapsed().as_secs_f64();
    let d = |k: &str| get(&b, k) - get(&a, k);
    let busy = ACTIVITIES
        .iter()
        .map(|x| d(&format!("busy_seconds_total{{activity=\"{x}\"}}")) / dt)
        .collect();
    let eps = d("episodes_total").max(1.0);
    let by_lag: Vec<f64> = ["0", "1", "2", "3+"]
        .iter()
        .map(|l| d(&format!("episodes_by_update_lag_total{{lag=\"{l}\"}}")))
        .collect();
    let trained: f64 = by_lag.iter().sum();
    let stale = d("episodes_stale_total");
    Window {
        stale_share: stale / (stale + trained).max(1.0),
        update_lag: by_lag
            .iter()
            .enumerate()
            .map(|(l, n)| l as f64 * n)
            .sum::<f64>()
            / trained.max(1.0),
        steps_per_s: d("t_env") / dt,
        updates_per_s: d("updates_total") / dt,
        busy,
        lag: d("policy_lag_sum") / eps,
        first_use: (
            get(&b, "policy_first_use_seconds{quantile=\"0.5\"}") * 1e3,
            get(&b, "policy_first_use_seconds{quantile=\"0.99\"}") * 1e3,
        ),
    }
}

/// Medians over the windows.
struct Figures {
    steps_per_s: f64,
    busy: Vec<f64>,
    lag: f64,
    first_use: (f64, f64),
    stale_share: f64,
    update_lag: f64,
    updates_per_s: f64,
}

fn run(n_actors: u32, remote: u32, windows: usize, secs: f64) -> Figures {
    let dir = TempDir::new("bench-system").unwrap();
    let config = dir.path().join("train.toml");
    // With FAIRGNE_BENCH_NO_UPDATES=1 no update runs (see `config_text`).
    std::fs::write(&config, config_text()).unwrap();
    let prefix = unique_prefix("bench");
    let coord = CoordinatorProcess::start(&[]).unwrap();
    let run_dir = dir.path().join("run");
    let mut args = learner_args(
        &config,
        &run_dir,
        &coord.url(),
        &prefix,
        &["--grpc-addr", "127.0.0.1:0"],
    );
    // No per-episode audit log in a benchmark.
    let at = args.iter().position(|a| a == "--episode-log").unwrap();
    args.drain(at..at + 2);
    let learner = Spawned::spawn(LEARNER_BIN, &args).unwrap();
    let addr: SocketAddr = learner
        .wait_for_line("metrics on ", Duration::from_secs(30))
        .unwrap()
        .parse()
        .unwrap();
    let grpc = learner
        .wait_for_line("grpc on ", Duration::from_secs(30))
        .unwrap();
    let over_grpc = ["--transport", "grpc", "--learner", grpc.as_str()];
    let actors: Vec<Spawned> = (0..n_actors)
        .map(|i| {
            let extra: &[&str] = if i < remote { &over_grpc } else { &[] };
            Spawned::spawn(
                ACTOR_BIN,
                &actor_args(&config, i, &coord.url(), &prefix, extra),
            )
            .unwrap()
        })
        .collect();
    // Warm-up: the replay buffer holds a batch and updates run.
    let deadline = Instant::now() + Duration::from_secs(120);
    let warm = |m: &HashMap<String, f64>| {
        if no_updates() {
            get(m, "t_env") >= 5000.0
        } else {
            get(m, "updates_total") >= if algorithm() == "qmix" { 20.0 } else { 5.0 }
        }
    };
    while !warm(&scrape(addr).unwrap_or_default()) {
        assert!(
            Instant::now() < deadline,
            "no updates: {}",
            learner.stderr()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let ws: Vec<Window> = (0..windows).map(|_| window(addr, secs)).collect();
    drop(actors);
    drop(learner);
    let med = |f: &dyn Fn(&Window) -> f64| median(&mut ws.iter().map(f).collect::<Vec<_>>());
    Figures {
        steps_per_s: med(&|w| w.steps_per_s),
        busy: (0..ACTIVITIES.len()).map(|i| med(&|w| w.busy[i])).collect(),
        lag: med(&|w| w.lag),
        first_use: ws.last().map(|w| w.first_use).unwrap_or_default(),
        stale_share: med(&|w| w.stale_share),
        update_lag: med(&|w| w.update_lag),
        updates_per_s: med(&|w| w.updates_per_s),
    }
}

fn main() {
    let secs: f64 = std::env::var("FAIRGNE_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let mut base = None;
    let algo = algorithm();
    let remote = grpc_actors();
    // With remote actors: 4 over shared memory (the baseline), then 4 with `remote` over gRPC.
    let runs: Vec<(u32, u32)> = if remote > 0 {
        vec![(4, 0), (4, remote.min(4))]
    } else {
        vec![(1, 0), (2, 0), (4, 0)]
    };
    println!("{algo}:");
    for (n, remote) in runs {
        let f = run(n, remote, 3, secs);
        let b = *base.get_or_insert(f.steps_per_s);
        let share: Vec<String> = ACTIVITIES
            .iter()
            .zip(&f.busy)
            .map(|(a, s)| format!("{a} {:.0}%", s * 100.0))
            .collect();
        let on_policy = if algo == "qmix" {
            String::new()
        } else {
            format!(
                ", stale {:.1}% of episodes, trained lag {:.2} updates",
                f.stale_share * 100.0,
                f.update_lag
            )
        };
        println!(
            "{n} actor(s), {remote} over gRPC: median {:.0} env steps/s ({:.2}× the first line), {:.1} updates/s, \
             policy lag {:.1} publications{on_policy}, publish → first use p50 {:.1} ms \
             p99 {:.1} ms; learner thread: {}",
            f.steps_per_s,
            f.steps_per_s / b,
            f.updates_per_s,
            f.lag,
            f.first_use.0,
            f.first_use.1,
            share.join(", ")
        );
    }
}
