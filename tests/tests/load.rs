//! Issue #18's load test: 64 honest clients reporting out of order and twice, beside 1000
//! idle connections and a flood of half-open streams, while the coordinator is killed with
//! -9 three times. Every distinct episode must end up counted exactly once, no honest client
//! may see a refusal, and memory must come back under a bound. Loopback only; bounded in
//! time (well under a minute on 2 cores) and count.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use fairgne_proto::v1 as pb;
use fairgne_tests::{Spawned, TempDir, idle_connections, rss_kib};
use pb::dual_coordinator_client::DualCoordinatorClient;
use tonic::Code;

const CLIENTS: u64 = 64;
/// Episodes per client.
const EPISODES: u64 = 240;
/// Ids per batch; each batch is sent shuffled, and every third one twice.
const BATCH: u64 = 8;
const KILLS: u64 = 3;
/// Idle connections opened after each start (the limit of the test process permitting).
const IDLE: usize = 1000;
/// The coordinator's resident memory once the load is over, in MiB.
const RSS_BOUND_MIB: u64 = 64;

fn ep(actor: &str, inc: u64, id: u64) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        actor_id: actor.to_string(),
        episode_id: id,
        disc_f_active: 0.7 * 8.0,
        disc_active: 8.0,
        final_jfi: 0.7,
        success: false,
        ret: -1.0,
        length: 20,
        lambda_version: 0,
        incarnation: inc,
    }
}

fn start(state: &str, listen: &str) -> (Spawned, SocketAddr) {
    let args: Vec<String> = [
        "--listen",
        listen,
        "--state-dir",
        state,
        "--max-connections",
        "1200",
        "--idle-timeout-s",
        "3",
        "--keepalive-s",
        "1",
        "--max-streams",
        "32",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    // The port of a killed process can be taken again at once (SO_REUSEADDR); retry briefly
    // in case the kernel still holds it.
    for _ in 0..50 {
        let p = Spawned::spawn(fairgne_tests::COORDINATOR_BIN, &args).unwrap();
        if let Ok(a) = p.wait_for_line("listening on ", Duration::from_secs(30)) {
            return (p, a.parse().unwrap());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("the coordinator did not restart on {listen}");
}

/// The file-descriptor soft limit of this process.
fn nofile() -> usize {
    std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("Max open files"))
                .and_then(|l| l.split_whitespace().nth(3).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(1024)
}

/// One honest client: its batches in order, each shuffled, every third sent twice; a batch
/// that fails in transport (the coordinator killed) is resent until acknowledged.
async fn honest(
    url: String,
    i: u64,
    acked: Arc<AtomicU64>,
    refusals: Arc<AtomicU64>,
) -> (u64, u64) {
    let actor = format!("honest-{i}");
    let inc = 0x5eed_0000 + i;
    let (mut accepted, mut duplicates) = (0u64, 0u64);
    let mut client: Option<DualCoordinatorClient<tonic::transport::Channel>> = None;
    for b in 0..EPISODES / BATCH {
        let mut ids: Vec<u64> = (b * BATCH..(b + 1) * BATCH).collect();
        ids.reverse();
        ids.swap(0, (i % BATCH) as usize);
        let sends = if b % 3 == 0 { 2 } else { 1 };
        for _ in 0..sends {
            loop {
                if client.is_none() {
                    client = DualCoordinatorClient::connect(url.clone()).await.ok();
                    if client.is_none() {
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                }
                let c = client.as_mut().expect("connected above");
                let req = pb::ReportEpisodesRequest {
                    episodes: ids.iter().map(|&id| ep(&actor, inc, id)).collect(),
                };
                match tokio::time::timeout(Duration::from_secs(10), c.report_episodes(req)).await {
                    Ok(Ok(r)) => {
                        let r = r.into_inner();
                        accepted += u64::from(r.accepted);
                        duplicates += u64::from(r.duplicates);
                        acked.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                    Ok(Err(s))
                        if matches!(
                            s.code(),
                            Code::Unavailable | Code::Unknown | Code::Cancelled
                        ) =>
                    {
                        client = None;
                    }
                    Ok(Err(s)) => {
                        refusals.fetch_add(1, Ordering::Relaxed);
                        panic!("honest client {i} refused: {s:?}");
                    }
                    Err(_) => client = None,
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
    (accepted, duplicates)
}

/// Half-open streams on a few connections, held until the process dies.
async fn flood(addr: SocketAddr) {
    for _ in 0..4 {
        let Ok(tcp) = tokio::net::TcpStream::connect(addr).await else {
            return;
        };
        let Ok((client, conn)) = h2::client::handshake(tcp).await else {
            return;
        };
        tokio::spawn(async move {
            let _ = conn.await;
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
        let mut client = client;
        let mut held = Vec::new();
        for _ in 0..200 {
            match tokio::time::timeout(Duration::from_millis(200), client.ready()).await {
                Ok(Ok(c)) => client = c,
                _ => break,
            }
            let req = http::Request::post(format!(
                "http://{addr}/fairgne.v1.DualCoordinator/ReportEpisodes"
            ))
            .header("content-type", "application/grpc")
            .body(())
            .unwrap();
            let Ok((resp, mut body)) = client.send_request(req, false) else {
                break;
            };
            let _ = body.send_data(bytes::Bytes::from_static(&[0, 0, 1, 0, 0, 1, 2, 3]), false);
            held.push((resp, body));
        }
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs(120)).await;
            drop(held);
        });
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn kill_9_under_load_counts_every_episode_once() {
    let t0 = Instant::now();
    let dir = TempDir::new("load").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    let (mut coord, addr) = start(&state, "127.0.0.1:0");
    let listen = addr.to_string();
    let url = format!("http://{addr}");
    // Each idle connection costs this process one descriptor (and the coordinator one).
    let idle_n = IDLE.min(nofile().saturating_sub(300));
    let acked = Arc::new(AtomicU64::new(0));
    let refusals = Arc::new(AtomicU64::new(0));
    let clients: Vec<_> = (0..CLIENTS)
        .map(|i| tokio::spawn(honest(url.clone(), i, acked.clone(), refusals.clone())))
        .collect();
    let mut idle = idle_connections(addr, idle_n);
    flood(addr).await;

    let calls_per_client = EPISODES / BATCH + EPISODES / BATCH / 3 + 1;
    let total_calls = CLIENTS * calls_per_client;
    for k in 1..=KILLS {
        while acked.load(Ordering::Relaxed) < total_calls * k / (KILLS + 1) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        coord.kill9().unwrap();
        drop(idle);
        coord = start(&state, &listen).0;
        idle = idle_connections(addr, idle_n);
        flood(addr).await;
    }
    let (mut accepted, mut duplicates) = (0, 0);
    for c in clients {
        let (a, d) = c.await.unwrap();
        accepted += a;
        duplicates += d;
    }
    assert_eq!(refusals.load(Ordering::Relaxed), 0);

    // Every distinct episode counted exactly once, whatever the kills did to replies.
    let mut c = DualCoordinatorClient::connect(url.clone()).await.unwrap();
    let s = c
        .get_stats(pb::GetStatsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.episodes_accepted, CLIENTS * EPISODES, "{s:?}");
    // Replies lost to a kill make the clients' own sums a lower bound.
    assert!(accepted <= CLIENTS * EPISODES && accepted + duplicates >= CLIENTS * EPISODES);
    let k = c
        .get_constraint(pb::GetConstraintRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(u64::from(k.pending_episodes), CLIENTS * EPISODES % 8);
    // Resent, every one is a duplicate.
    for i in 0..CLIENTS {
        let req = pb::ReportEpisodesRequest {
            episodes: (0..EPISODES)
                .map(|id| ep(&format!("honest-{i}"), 0x5eed_0000 + i, id))
                .collect(),
        };
        let r = c.report_episodes(req).await.unwrap().into_inner();
        assert_eq!((r.accepted, r.duplicates), (0, EPISODES as u32));
    }

    // Memory once the idle connections have timed out and the flood is gone.
    drop(idle);
    tokio::time::sleep(Duration::from_secs(4)).await;
    let rss = rss_kib(coord.pid()).unwrap();
    let wall = t0.elapsed();
    eprintln!(
        "load: {CLIENTS} clients x {EPISODES} episodes, {idle_n} idle connections and 4 x <=200 half-open streams per start, {KILLS} kill -9; {} episodes counted once, {} acked calls, final RSS {} MiB, {:.1} s",
        s.episodes_accepted,
        acked.load(Ordering::Relaxed),
        rss / 1024,
        wall.as_secs_f64()
    );
    assert!(rss < RSS_BOUND_MIB * 1024, "RSS {rss} KiB after the load");
}
