//! Issue #18, items 4–6: what a hostile client can do to the coordinator's connections,
//! streams and memory. Loopback only. Needs `cargo build -p fairgne-dual-coordinator --bins`.

use std::time::Duration;

use fairgne_proto::v1 as pb;
use fairgne_tests::{
    CoordinatorProcess, Spawned, closed_by_peer, cpu_seconds, idle_connections, rss_kib,
};
use pb::dual_coordinator_client::DualCoordinatorClient;
use tonic::Code;

/// Item 4: idle TCP connections were never closed (0 of 1000 after 12 s).
#[test]
fn idle_connections_are_closed_and_the_count_is_bounded() {
    let coord = CoordinatorProcess::start(&[
        "--idle-timeout-s",
        "2",
        "--keepalive-s",
        "1",
        "--max-connections",
        "150",
    ])
    .unwrap();
    let mut idle = idle_connections(coord.addr, 200);
    assert_eq!(idle.len(), 200);
    // Past the limit of 150, new connections are closed at once; the rest after 2 s idle.
    std::thread::sleep(Duration::from_millis(500));
    let early = closed_by_peer(&mut idle, Duration::from_millis(200));
    assert!(early >= 50, "{early} of 200 closed before the idle timeout");
    assert_eq!(closed_by_peer(&mut idle, Duration::from_secs(6)), 200);
    // A real client is served afterwards, and a quiet subscriber outlives the idle timeout
    // (it answers the keepalive pings).
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut c = DualCoordinatorClient::connect(coord.url()).await.unwrap();
        let mut s = c
            .watch_lambda(pb::WatchLambdaRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.message().await.unwrap().unwrap().version, 0);
        let quiet = tokio::time::timeout(Duration::from_secs(4), s.message()).await;
        assert!(quiet.is_err(), "the stream ended: {quiet:?}");
        c.get_constraint(pb::GetConstraintRequest {}).await.unwrap();
    });
}

/// Issue #25: 1000 TCP connections that never send a byte, held open by one peer, made the
/// health check fail for a new client (488 of 1000 closed after 12 s). Now a new client
/// takes the place of one still in its handshake, and the silent ones are closed at the
/// handshake timeout.
#[test]
fn silent_connections_held_open_do_not_lock_a_new_client_out() {
    let coord = CoordinatorProcess::start(&[
        "--handshake-timeout-s",
        "3",
        "--metrics-addr",
        "127.0.0.1:0",
    ])
    .unwrap();
    let mut idle = idle_connections(coord.addr, 1000);
    assert_eq!(idle.len(), 1000);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let served = tokio::time::timeout(Duration::from_secs(5), async {
            let mut c = DualCoordinatorClient::connect(coord.url()).await?;
            c.get_constraint(pb::GetConstraintRequest {}).await?;
            anyhow::Ok(())
        })
        .await;
        assert!(matches!(served, Ok(Ok(()))), "{served:?}");
    });
    assert_eq!(closed_by_peer(&mut idle, Duration::from_secs(8)), 1000);
    let m = fairgne_tests::scrape(coord.metrics_addr.unwrap()).unwrap();
    let n = |k: &str| m.get(k).copied().unwrap_or(0.0);
    let evicted = n("fairgne_dual_connections_total{outcome=\"evicted\"}");
    assert!(evicted >= 800.0, "{m:?}");
    let timed_out = n("fairgne_dual_connections_total{outcome=\"handshake_timeout\"}");
    assert!(timed_out >= 1.0, "{m:?}");
}

/// Item 5: with the descriptor limit reached the accept loop spun (2.93 CPU-s in 3 s).
#[test]
fn out_of_descriptors_backs_off_instead_of_spinning() {
    let p = Spawned::spawn_with_nofile(
        fairgne_tests::COORDINATOR_BIN,
        &[
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--idle-timeout-s".into(),
            "4".into(),
            "--keepalive-s".into(),
            "1".into(),
        ],
        64,
    )
    .unwrap();
    let addr = p
        .wait_for_line("listening on ", Duration::from_secs(30))
        .unwrap();
    let addr: std::net::SocketAddr = addr.parse().unwrap();
    let mut idle = idle_connections(addr, 80);
    std::thread::sleep(Duration::from_millis(300));
    let before = cpu_seconds(p.pid()).unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let used = cpu_seconds(p.pid()).unwrap() - before;
    assert!(
        used < 0.5,
        "{used} CPU-s in 2 s with the descriptors exhausted"
    );
    // Once the idle ones are closed, new clients are served again.
    drop(idle.drain(..));
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut c = DualCoordinatorClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        c.get_constraint(pb::GetConstraintRequest {}).await.unwrap();
    });
    assert!(
        p.stderr().contains("out of resources; backing off"),
        "{}",
        p.stderr()
    );
}

/// Opens up to `streams` half-open `ReportEpisodes` streams (headers and the start of a
/// message, never finished) on each of `conns` connections; returns the most concurrent
/// streams the server allowed (its SETTINGS) and the tasks holding the streams open.
async fn flood(
    addr: std::net::SocketAddr,
    conns: usize,
    streams: usize,
) -> (usize, Vec<tokio::task::JoinHandle<()>>) {
    let mut max_streams = 0;
    let mut keep = Vec::new();
    for _ in 0..conns {
        let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
        let (client, conn) = h2::client::handshake(tcp).await.unwrap();
        keep.push(tokio::spawn(async move {
            let _ = conn.await;
        }));
        // Let the server's SETTINGS (its stream limit) arrive first.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut client = client;
        max_streams = max_streams.max(client.current_max_send_streams());
        let mut held = Vec::new();
        for _ in 0..streams {
            // A compliant client waits at the server's limit: stop there.
            match tokio::time::timeout(Duration::from_millis(300), client.ready()).await {
                Ok(Ok(c)) => client = c,
                _ => break,
            }
            let req = http::Request::post(format!(
                "http://{addr}/fairgne.v1.DualCoordinator/ReportEpisodes"
            ))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
            let Ok((resp, mut body)) = client.send_request(req, false) else {
                break;
            };
            // A gRPC frame header announcing 64 KiB, then 16 KiB of it.
            let mut data = vec![0u8, 0, 1, 0, 0];
            data.resize(5 + (16 << 10), 0);
            if body.send_data(bytes::Bytes::from(data), false).is_err() {
                break;
            }
            held.push((resp, body));
        }
        keep.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs(3600)).await;
            drop(held);
        }));
    }
    (max_streams, keep)
}

/// Item 6: 4 connections × 5000 half-open streams grew memory by 158 MiB, uncapped, and it
/// stayed; `WatchLambda` subscribers were unbounded too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_requests_and_subscribers_are_capped_and_memory_returns() {
    let coord = CoordinatorProcess::start(&[
        "--max-streams",
        "32",
        "--max-subscribers",
        "8",
        "--max-request-bytes",
        "65536",
    ])
    .unwrap();
    let pid = coord.process.pid();
    let base = rss_kib(pid).unwrap();
    let (max_streams, held) = flood(coord.addr, 4, 500).await;
    // Streams past the limit are refused by the server's HTTP/2 layer.
    assert_eq!(max_streams, 32, "streams per connection are capped at 32");
    let peak = rss_kib(pid).unwrap();
    for h in held {
        h.abort();
    }
    // A request over the size limit is refused by name.
    let mut c = DualCoordinatorClient::connect(coord.url()).await.unwrap();
    let big = pb::ReportEpisodesRequest {
        episodes: (0..1000)
            .map(|i| pb::EpisodeSummary {
                actor_id: "a".repeat(200),
                episode_id: i,
                length: 1,
                ..Default::default()
            })
            .collect(),
    };
    let err = c.report_episodes(big).await.unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    assert!(
        err.message().contains("message length too large"),
        "{}",
        err.message()
    );
    // Subscribers beyond the limit are refused.
    let mut subs = Vec::new();
    for _ in 0..8 {
        subs.push(
            c.watch_lambda(pb::WatchLambdaRequest {})
                .await
                .unwrap()
                .into_inner(),
        );
    }
    let err = c.watch_lambda(pb::WatchLambdaRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    drop(subs);
    tokio::time::sleep(Duration::from_millis(500)).await;
    c.watch_lambda(pb::WatchLambdaRequest {}).await.unwrap();
    // Memory: bounded during the flood, and back near the start once it ends.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let after = rss_kib(pid).unwrap();
    assert!(
        peak < base + 64 * 1024,
        "flood grew RSS from {base} to {peak} KiB"
    );
    assert!(
        after < base + 32 * 1024,
        "RSS {after} KiB after the flood (start {base})"
    );
}
