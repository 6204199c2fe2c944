//! Loopback benchmark of the real `fairgne-dual-coordinator` binary.
//!
//! `cargo bench -p fairgne-dual-coordinator` (env `BENCH_SECS` = seconds per run, default 2;
//! `BENCH_REPS` = repetitions, default 3; `BENCH_BASELINE_BIN` = another build of the
//! binary, e.g. an older revision's, measured the same way in the same command, each figure
//! then followed by the ratio baseline / this build). Prints, for 64 concurrent clients each on its
//! own connection: accepted episode reports per second and per-call p50/p99 latency with
//! batches of 1 and of 32, durable (state dir, fsync per group commit), with a state that
//! already holds 10 or 400 actors × 2000 out-of-order ids; then
//! WatchLambda fan-out latency from the start of the report that makes a new version to
//! its arrival at each of 64 subscribers.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fairgne_proto::v1 as pb;
use pb::dual_coordinator_client::DualCoordinatorClient;
use std::io::BufRead as _;

const CLIENTS: usize = 64;
/// Out-of-order ids each prefilled actor leaves in the state.
const PREFILL_IDS: u64 = 2000;

/// `actors` actor ids, each reporting ids 1, 3, 5, …: none fills the prefix at 0, so every
/// id stays in the actor's out-of-order set.
async fn prefill(url: &str, actors: usize) {
    let mut c = DualCoordinatorClient::connect(url.to_string())
        .await
        .expect("connect");
    for a in 0..actors {
        let actor = format!("prefill-{a}");
        let ids: Vec<u64> = (0..PREFILL_IDS).map(|k| 2 * k + 1).collect();
        for chunk in ids.chunks(1000) {
            let episodes = chunk.iter().map(|&id| ep(&actor, id)).collect();
            c.report_episodes(pb::ReportEpisodesRequest { episodes })
                .await
                .expect("prefill");
        }
    }
}

struct Server {
    child: Child,
    url: String,
    _dir: Option<std::path::PathBuf>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some(d) = &self._dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

fn start(bin: &str, durable: bool, extra: &[&str]) -> Server {
    let mut cmd = Command::new(bin);
    cmd.args(["--listen", "127.0.0.1:0", "--max-actors", "100000"])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    let dir = durable.then(|| {
        let d = std::env::temp_dir().join(format!("fairgne-bench-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    });
    if let Some(d) = &dir {
        cmd.arg("--state-dir").arg(d);
    }
    let mut child = cmd.spawn().expect("spawning the coordinator");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .expect("reading the address line");
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    Server {
        child,
        url: format!("http://{addr}"),
        _dir: dir,
    }
}

fn ep(actor: &str, id: u64) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        actor_id: actor.to_string(),
        episode_id: id,
        disc_f_active: 0.6 * 30.0,
        disc_active: 30.0,
        final_jfi: 0.7,
        success: false,
        ret: -1.0,
        length: 50,
        lambda_version: 0,
        incarnation: 1,
    }
}

fn pct(sorted: &[Duration], p: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

struct Run {
    per_sec: f64,
    p50: Duration,
    p99: Duration,
}

async fn throughput(url: &str, batch: usize, secs: f64, rep: usize) -> Run {
    let mut clients = Vec::new();
    for _ in 0..CLIENTS {
        clients.push(
            DualCoordinatorClient::connect(url.to_string())
                .await
                .expect("connect"),
        );
    }
    let start = Instant::now();
    let deadline = start + Duration::from_secs_f64(secs);
    let tasks: Vec<_> = clients
        .into_iter()
        .enumerate()
        .map(|(i, mut c)| {
            tokio::spawn(async move {
                let actor = format!("r{rep}-b{batch}-c{i}");
                let (mut next, mut accepted, mut lat) = (0u64, 0u64, Vec::new());
                while Instant::now() < deadline {
                    let eps: Vec<_> = (0..batch as u64).map(|k| ep(&actor, next + k)).collect();
                    next += batch as u64;
                    let t = Instant::now();
                    let r = c
                        .report_episodes(pb::ReportEpisodesRequest { episodes: eps })
                        .await
                        .expect("report");
                    lat.push(t.elapsed());
                    accepted += u64::from(r.into_inner().accepted);
                }
                (accepted, lat)
            })
        })
        .collect();
    let (mut accepted, mut lat) = (0, Vec::new());
    for t in tasks {
        let (a, l) = t.await.expect("client task");
        accepted += a;
        lat.extend(l);
    }
    let elapsed = start.elapsed().as_secs_f64();
    lat.sort();
    Run {
        per_sec: accepted as f64 / elapsed,
        p50: pct(&lat, 0.5),
        p99: pct(&lat, 0.99),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

async fn fanout(url: &str, versions: u64) -> (Duration, Duration, Duration) {
    let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(CLIENTS);
    let mut subs = Vec::new();
    for _ in 0..CLIENTS {
        let mut c = DualCoordinatorClient::connect(url.to_string())
            .await
            .expect("connect");
        let ready = ready_tx.clone();
        subs.push(tokio::spawn(async move {
            let mut s = c
                .watch_lambda(pb::WatchLambdaRequest {})
                .await
                .expect("watch")
                .into_inner();
            let mut got = Vec::new();
            while let Some(m) = s.message().await.expect("stream") {
                got.push((m.version, Instant::now()));
                let _ = ready.send(m.version).await;
                if m.version >= versions {
                    break;
                }
            }
            got
        }));
    }
    // Each subscriber reports every version it sees; wait for all 64 initial values.
    let mut initial = 0;
    while initial < CLIENTS {
        if ready_rx.recv().await.expect("ready") == 0 {
            initial += 1;
        }
    }
    let mut c = DualCoordinatorClient::connect(url.to_string())
        .await
        .expect("connect");
    let mut sent_at = Vec::new();
    for v in 1..=versions {
        sent_at.push(Instant::now());
        c.report_episodes(pb::ReportEpisodesRequest {
            episodes: vec![ep("fanout", v)],
        })
        .await
        .expect("report");
        // Pace: the next version only after all 64 have this one, so none is skipped.
        let mut n = 0;
        while n < CLIENTS {
            if ready_rx.recv().await.expect("ready") == v {
                n += 1;
            }
        }
    }
    let mut all = Vec::new();
    let mut last_per_version = vec![Duration::ZERO; versions as usize];
    for s in subs {
        for (v, t) in s.await.expect("subscriber") {
            if v == 0 {
                continue;
            }
            let d = t - sent_at[(v - 1) as usize];
            let slot = &mut last_per_version[(v - 1) as usize];
            *slot = (*slot).max(d);
            all.push(d);
        }
    }
    all.sort();
    last_per_version.sort();
    (pct(&all, 0.5), pct(&all, 0.99), pct(&last_per_version, 0.5))
}

fn main() {
    let secs: f64 = std::env::var("BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let reps: usize = std::env::var("BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    println!(
        "fairgne-dual-coordinator loopback bench: {CLIENTS} clients, {secs} s per run, median of {reps}"
    );
    let this = env!("CARGO_BIN_EXE_fairgne-dual-coordinator").to_string();
    let baseline = std::env::var("BENCH_BASELINE_BIN").ok();
    if let Some(b) = &baseline {
        println!("baseline: {b} (each figure: this build, then baseline / this build)");
    }
    // The state's size is what made per-report cost grow (issue #18, item 7): before the
    // measured runs, `actors` actor ids each report PREFILL_IDS odd ids (out of order, so
    // each keeps them individually in its dedup set).
    for actors in [10usize, 400] {
        for batch in [1usize, 32] {
            let measure = |bin: &str| -> (f64, f64, f64) {
                let server = start(bin, true, &["--update-every", "8", "--eta", "0.0001"]);
                rt.block_on(prefill(&server.url, actors));
                let runs: Vec<Run> = (0..reps)
                    .map(|r| rt.block_on(throughput(&server.url, batch, secs, r)))
                    .collect();
                (
                    median(runs.iter().map(|r| r.per_sec).collect()),
                    median(runs.iter().map(|r| ms(r.p50)).collect()),
                    median(runs.iter().map(|r| ms(r.p99)).collect()),
                )
            };
            let (rate, p50, p99) = measure(&this);
            let vs = baseline.as_deref().map(measure).map_or(String::new(), |(r, a, b)| {
                format!(
                    "  | baseline {r:>8.0} episodes/s p50 {a:>7.3} ms p99 {b:>7.3} ms: p50 x{:.1} p99 x{:.1}",
                    a / p50,
                    b / p99
                )
            });
            println!(
                "report  durable {actors:>3} actors x {PREFILL_IDS} out-of-order ids, batch {batch:>2}: {rate:>10.0} episodes/s  ({:>8.0} calls/s)  p50 {p50:>7.3} ms  p99 {p99:>7.3} ms{vs}",
                rate / batch as f64
            );
        }
    }
    let server = start(&this, true, &["--update-every", "1", "--eta", "0.001"]);
    let versions = 200;
    let (p50, p99, last50) = rt.block_on(fanout(&server.url, versions));
    println!(
        "watch   fan-out to {CLIENTS} subscribers ({versions} versions, durable): p50 {:.3} ms  p99 {:.3} ms  median time to reach all {CLIENTS}: {:.3} ms",
        ms(p50),
        ms(p99),
        ms(last50)
    );
}
