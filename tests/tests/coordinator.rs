//! The real `fairgne-dual-coordinator` binary, driven over gRPC the way actors use it.
//! Needs `cargo build --workspace --bins` first (see `fairgne_tests::bin_dir`).

use std::time::Duration;

use fairgne_proto::v1 as pb;
use fairgne_tests::{CoordinatorProcess, Spawned, TempDir, http_get};
use pb::dual_coordinator_client::DualCoordinatorClient;
use tonic::transport::Channel;
use tonic::{Code, Request};

type Client = DualCoordinatorClient<Channel>;

async fn client(c: &CoordinatorProcess) -> Client {
    DualCoordinatorClient::connect(c.url()).await.unwrap()
}

/// A valid episode with Σγ^t·active_t = `w` and Σγ^t F·active_t = `f·w`,
/// so its ḡ = (0.85 − f)·w at the default τ.
fn ep(actor: &str, id: u64, f: f64, w: f64) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        actor_id: actor.to_string(),
        episode_id: id,
        disc_f_active: f * w,
        disc_active: w,
        final_jfi: f,
        success: id.is_multiple_of(3),
        ret: -2.0,
        length: 20,
        lambda_version: 0,
        incarnation: 1,
    }
}

fn batch(episodes: Vec<pb::EpisodeSummary>) -> pb::ReportEpisodesRequest {
    pb::ReportEpisodesRequest { episodes }
}

fn with_token<T>(msg: T, token: &str) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

async fn constraint(c: &mut Client) -> pb::Constraint {
    c.get_constraint(pb::GetConstraintRequest {})
        .await
        .unwrap()
        .into_inner()
}

async fn stats(c: &mut Client) -> pb::Stats {
    c.get_stats(pb::GetStatsRequest {})
        .await
        .unwrap()
        .into_inner()
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-9, "{a} != {b}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_clients_follow_the_hand_computed_trajectory() {
    let coord = CoordinatorProcess::start(&[
        "--update-every",
        "4",
        "--eta",
        "0.05",
        "--lambda-max",
        "1.9",
        "--metrics-addr",
        "127.0.0.1:0",
    ])
    .unwrap();
    let mut c = client(&coord).await;
    let k = constraint(&mut c).await;
    assert_eq!(
        (k.tau, k.gamma, k.eta, k.lambda_max),
        (0.85, 0.99, 0.05, 1.9)
    );
    assert_eq!(
        (k.update_every, k.rule),
        (4, pb::UpdateRule::Projected as i32)
    );
    assert_eq!((k.lambda, k.version), (0.0, 0));

    // Phase 1: every episode has ḡ = 0.85·8 − 0.35·8 = 4, so every update moves λ by
    // η·4 = 0.2 whatever the interleaving: 4 clients × 10 batches × 2 = 80 episodes =
    // 20 updates; λ = 0.2·k is clipped to λ_max = 1.9 at update 10 and stays there
    // (versions 1..10; later updates change nothing, so no new version).
    let phase = |f: f64, batches: u64, offset: u64| {
        let url = coord.url();
        (0..4).map(move |a| {
            let url = url.clone();
            tokio::spawn(async move {
                let mut c = DualCoordinatorClient::connect(url).await.unwrap();
                let mut last_version = 0;
                for b in 0..batches {
                    let id = offset + 2 * b;
                    let actor = format!("actor-{a}");
                    let r = c
                        .report_episodes(batch(vec![
                            ep(&actor, id, f, 8.0),
                            ep(&actor, id + 1, f, 8.0),
                        ]))
                        .await
                        .unwrap()
                        .into_inner();
                    assert_eq!((r.accepted, r.duplicates), (2, 0));
                    assert!(r.version >= last_version, "versions went backwards");
                    last_version = r.version;
                }
            })
        })
    };
    for h in phase(0.35, 10, 0).collect::<Vec<_>>() {
        h.await.unwrap();
    }
    let s = stats(&mut c).await;
    assert_eq!((s.updates, s.version, s.lambda), (20, 10, 1.9));
    let h = s.lambda_history.unwrap();
    assert_eq!((h.min, h.max), (0.0, 1.9));
    // λ after updates 1..20: 0.2, 0.4, …, 1.8, then 1.9 eleven times:
    // Σ = 0.2·(1+…+9) + 1.9·11 = 9 + 20.9 = 29.9 → mean 1.495.
    close(h.mean, 1.495);
    assert_eq!(h.recent.len(), 20);
    close(h.recent[9].lambda, 1.9);
    for (i, p) in h.recent.iter().enumerate().take(9) {
        close(p.lambda, 0.2 * (i + 1) as f64);
        assert_eq!(p.version, i as u64 + 1);
        close(p.g_bar, 4.0);
    }

    // Phase 2: ḡ = (0.85 − 1)·8 = −1.2 → λ moves by −0.06: 32 episodes = 8 updates →
    // 1.9 − 0.48 = 1.42, versions 11..18.
    for h in phase(1.0, 4, 100).collect::<Vec<_>>() {
        h.await.unwrap();
    }
    let k = constraint(&mut c).await;
    close(k.lambda, 1.42);
    assert_eq!((k.version, k.pending_episodes), (18, 0));
    let s = stats(&mut c).await;
    assert_eq!(
        (
            s.episodes_accepted,
            s.episodes_duplicate,
            s.episodes_refused,
            s.updates
        ),
        (112, 0, 0, 28)
    );
    // The window holds the last 100 accepted: 68 with F = 0.35 and 32 with F = 1.
    assert_eq!(s.window_episodes, 100);
    close(s.mean_final_jfi, (68.0 * 0.35 + 32.0) / 100.0);
    close(s.constraint_satisfaction_rate, 0.32);

    let m = http_get(coord.metrics_addr.unwrap(), "/metrics").unwrap();
    assert!(m.starts_with("HTTP/1.1 200 OK"), "{m}");
    assert!(m.contains("\nfairgne_dual_version 18\n"), "{m}");
    assert!(m.contains("\nfairgne_dual_updates_total 28\n"), "{m}");
    assert!(
        m.contains("fairgne_dual_episodes_total{outcome=\"accepted\"} 112\n"),
        "{m}"
    );
    let lambda: f64 = m
        .lines()
        .find_map(|l| l.strip_prefix("fairgne_dual_lambda "))
        .unwrap()
        .parse()
        .unwrap();
    close(lambda, 1.42);
    assert!(
        http_get(coord.metrics_addr.unwrap(), "/nope")
            .unwrap()
            .starts_with("HTTP/1.1 404")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sixty_four_subscribers_end_on_the_final_version() {
    let coord = CoordinatorProcess::start(&["--update-every", "1", "--eta", "0.01"]).unwrap();
    let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(64);
    let mut subs = Vec::new();
    for _ in 0..64 {
        let url = coord.url();
        let ready = ready_tx.clone();
        subs.push(tokio::spawn(async move {
            let mut c = DualCoordinatorClient::connect(url).await.unwrap();
            let mut stream = c
                .watch_lambda(pb::WatchLambdaRequest {})
                .await
                .unwrap()
                .into_inner();
            let mut seen = Vec::new();
            while let Some(m) = stream.message().await.unwrap() {
                if seen.is_empty() {
                    ready.send(()).await.unwrap();
                }
                assert_eq!((m.tau, m.gamma), (0.85, 0.99));
                seen.push((m.version, m.lambda));
                if m.version == 60 {
                    break;
                }
            }
            seen
        }));
    }
    for _ in 0..64 {
        ready_rx.recv().await.unwrap();
    }
    let mut c = client(&coord).await;
    assert_eq!(stats(&mut c).await.subscribers, 64);
    // ḡ = (0.85 − 0.6)·4 = 1 per episode → λ_k = 0.01·k, one version per episode.
    for i in 0..60 {
        c.report_episodes(batch(vec![ep("solo", i, 0.6, 4.0)]))
            .await
            .unwrap();
    }
    for s in subs {
        let seen = tokio::time::timeout(Duration::from_secs(20), s)
            .await
            .expect("a subscriber did not reach the final version")
            .unwrap();
        assert_eq!(
            seen[0].0, 0,
            "the first message is the value at subscription"
        );
        assert!(
            seen.windows(2).all(|w| w[1].0 > w[0].0),
            "versions not strictly increasing"
        );
        let (v, l) = *seen.last().unwrap();
        assert_eq!(v, 60);
        close(l, 0.6);
        for (v, l) in seen {
            close(l, 0.01 * v as f64);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicates_and_invalid_reports_change_nothing() {
    let coord = CoordinatorProcess::start(&["--update-every", "2", "--max-batch", "8"]).unwrap();
    let mut c = client(&coord).await;
    let good = vec![
        ep("a", 0, 0.5, 10.0),
        ep("a", 1, 0.5, 10.0),
        ep("b", 5, 0.5, 10.0),
    ];
    let r = c
        .report_episodes(batch(good.clone()))
        .await
        .unwrap()
        .into_inner();
    // ḡ = 0.35·10 = 3.5 → λ = 0.035 after the first two.
    assert_eq!((r.accepted, r.duplicates, r.version), (3, 0, 1));
    close(r.lambda, 0.035);
    let before = constraint(&mut c).await;
    assert_eq!(before.pending_episodes, 1);

    // A retried batch (lost reply) is acknowledged as duplicates and changes nothing.
    let r = c
        .report_episodes(batch(good.clone()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.duplicates, r.version), (0, 3, 1));
    assert_eq!(constraint(&mut c).await, before);

    let mut bad_cases: Vec<(pb::EpisodeSummary, &str)> = Vec::new();
    let mut e = ep("a", 9, 0.5, 10.0);
    e.disc_active = f64::NAN;
    bad_cases.push((e, "disc_active"));
    let mut e = ep("a", 9, 0.5, 10.0);
    e.disc_f_active = -1.0;
    bad_cases.push((e, "disc_f_active"));
    let mut e = ep("a", 9, 0.5, 10.0);
    e.final_jfi = 1.01;
    bad_cases.push((e, "final_jfi"));
    let mut e = ep("a", 9, 0.5, 10.0);
    e.length = 0;
    bad_cases.push((e, "length"));
    let mut e = ep("a", 9, 0.5, 10.0);
    e.actor_id.clear();
    bad_cases.push((e, "actor_id"));
    let mut e = ep("a", 9, 0.5, 10.0);
    e.ret = f64::INFINITY;
    bad_cases.push((e, "ret"));
    for (bad, field) in bad_cases {
        // A valid new episode first: the whole batch must still be refused.
        let err = c
            .report_episodes(batch(vec![ep("c", 0, 0.5, 10.0), bad]))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().starts_with(&format!("episodes[1].{field}")),
            "{}",
            err.message()
        );
    }
    let big: Vec<_> = (0..9).map(|i| ep("d", i, 0.5, 10.0)).collect();
    let err = c.report_episodes(batch(big)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("limit of 8"), "{}", err.message());

    assert_eq!(constraint(&mut c).await, before);
    let s = stats(&mut c).await;
    assert_eq!(
        (
            s.episodes_accepted,
            s.episodes_duplicate,
            s.episodes_refused,
            s.batches_refused
        ),
        (3, 3, 6 * 2 + 9, 7)
    );
    // Nothing of the refused batches was recorded: "c"/0 is still new.
    let r = c
        .report_episodes(batch(vec![ep("c", 0, 0.5, 10.0)]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.version), (1, 2));
    close(r.lambda, 0.07);
}

/// Issue #18, items 1 and 10: the forged episode of the issue (Σγ^t·active_t = 4e9 over
/// 2^32 − 1 rounds) moved λ to λ_max in one report; a λ version from the future was taken.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_sums_long_episodes_and_future_versions_are_refused() {
    let coord =
        CoordinatorProcess::start(&["--update-every", "1", "--episode-limit", "50"]).unwrap();
    let mut c = client(&coord).await;
    let before = constraint(&mut c).await;
    let mut cases: Vec<(pb::EpisodeSummary, &str)> = Vec::new();
    let mut e = ep("a", 0, 0.0, 4e9);
    e.length = u32::MAX;
    cases.push((e, "length: must be at most the episode limit 50"));
    let mut e = ep("a", 0, 0.0, 4e9);
    e.length = 50;
    cases.push((e, "disc_active: must be <="));
    // 20 rounds at γ = 0.99 weigh at most 18.21.
    cases.push((ep("a", 0, 0.0, 18.3), "disc_active: must be <="));
    let mut e = ep("a", 0, 0.5, 8.0);
    e.disc_f_active = 8.000001;
    cases.push((e, "disc_f_active"));
    let mut e = ep("a", 0, 0.5, 8.0);
    e.lambda_version = 1;
    cases.push((e, "lambda_version: 1 is ahead of the newest version 0"));
    for (bad, want) in cases {
        let err = c.report_episodes(batch(vec![bad])).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{want}: {err:?}");
        assert!(
            err.message().starts_with(&format!("episodes[0].{want}")),
            "{}",
            err.message()
        );
        assert_eq!(constraint(&mut c).await, before);
    }
    // The heaviest honest 20-round episode is taken.
    let r = c
        .report_episodes(batch(vec![ep("a", 0, 0.0, 18.2)]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.version), (1, 1));
}

fn from(inc: u64, mut e: pb::EpisodeSummary) -> pb::EpisodeSummary {
    e.incarnation = inc;
    e
}

/// Issue #18, item 2: out-of-order reports were answered OK as duplicates and never
/// counted (id 5000 then 0…4999; even ids then odd ids). Now every OK is counted, and an id
/// past the window is refused with OUT_OF_RANGE instead.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_order_reports_are_counted_or_refused_never_dropped() {
    let coord = CoordinatorProcess::start(&["--dedup-window", "8192"]).unwrap();
    let mut c = client(&coord).await;
    let mut counted = 0u64;
    // Incarnation 1: id 0 first, then 5000 down to 1, in batches of 50.
    let mut ids: Vec<u64> = vec![0];
    ids.extend((1..=5000).rev());
    for chunk in ids.chunks(50) {
        let eps = chunk
            .iter()
            .map(|&i| from(1, ep("a", i, 0.5, 8.0)))
            .collect();
        let r = c.report_episodes(batch(eps)).await.unwrap().into_inner();
        assert_eq!(r.duplicates, 0);
        counted += u64::from(r.accepted);
    }
    assert_eq!(counted, 5001);
    // Incarnation 2: 4200 ids, the even ones first.
    let evens_then_odds = (0..4200u64).step_by(2).chain((1..4200).step_by(2));
    let ids: Vec<u64> = evens_then_odds.collect();
    for chunk in ids.chunks(100) {
        let eps = chunk
            .iter()
            .map(|&i| from(2, ep("a", i, 0.5, 8.0)))
            .collect();
        let r = c.report_episodes(batch(eps)).await.unwrap().into_inner();
        assert_eq!((r.accepted, r.duplicates), (chunk.len() as u32, 0));
    }
    assert_eq!(stats(&mut c).await.episodes_accepted, 5001 + 4200);
    // Resent, all of them are duplicates now.
    let eps: Vec<_> = (0..1000).map(|i| from(2, ep("a", i, 0.5, 8.0))).collect();
    let r = c.report_episodes(batch(eps)).await.unwrap().into_inner();
    assert_eq!((r.accepted, r.duplicates), (0, 1000));

    // Past the window, or below the incarnation's first id: refused, nothing counted.
    let before = stats(&mut c).await;
    let far = from(2, ep("a", 4200 + 9000, 0.5, 8.0));
    let err = c
        .report_episodes(batch(vec![from(2, ep("a", 4200, 0.5, 8.0)), far]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    assert!(
        err.message().starts_with(
            "episodes[1].episode_id: 13200 is beyond the out-of-order window of 8192 ids past 4201"
        ),
        "{}",
        err.message()
    );
    let c3 = from(3, ep("a", 100, 0.5, 8.0));
    c.report_episodes(batch(vec![c3])).await.unwrap();
    let err = c
        .report_episodes(batch(vec![from(3, ep("a", 99, 0.5, 8.0))]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    assert!(
        err.message().contains("is below 100, the first id"),
        "{}",
        err.message()
    );
    let after = stats(&mut c).await;
    assert_eq!(after.episodes_accepted, before.episodes_accepted + 1);
}

/// Issue #18, item 3: one report (victim, 2^63 − 1) made every later id of that actor a
/// duplicate, for good. Now it only pins its own incarnation; incarnations are bounded,
/// and a retired one's reports are refused with FAILED_PRECONDITION, not counted twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_report_cannot_silence_an_actor_and_incarnations_are_bounded() {
    let dir = TempDir::new("silence").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    let args = ["--state-dir", &state, "--max-incarnations", "2"];
    let mut coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    let max = (1u64 << 63) - 1;
    let r = c
        .report_episodes(batch(vec![from(666, ep("victim", max, 0.5, 8.0))]))
        .await
        .unwrap();
    assert_eq!(r.into_inner().accepted, 1);
    // The victim's own run, and (after a restart of the coordinator) its next run.
    let run = |inc: u64, base: u64| -> Vec<pb::EpisodeSummary> {
        (base..base + 10)
            .map(|i| from(inc, ep("victim", i, 0.5, 8.0)))
            .collect()
    };
    let r = c
        .report_episodes(batch(run(11, 1_765_000_000_000_000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.duplicates), (10, 0));
    coord.process.kill9().unwrap();
    coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    let r = c
        .report_episodes(batch(run(12, 1_765_000_100_000_000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.duplicates), (10, 0));
    // Three incarnations seen, two kept: the least recently used (666) was retired.
    let err = c
        .report_episodes(batch(vec![from(666, ep("victim", max, 0.5, 8.0))]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert!(
        err.message()
            .starts_with("episodes[0].incarnation: 666 of actor \"victim\" was retired"),
        "{}",
        err.message()
    );
    let r = c
        .report_episodes(batch(run(11, 1_765_000_000_000_000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.duplicates), (0, 10));
    assert_eq!(stats(&mut c).await.episodes_accepted, 21);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_is_enforced_on_writes() {
    let dir = TempDir::new("token").unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "s3cret-token\n").unwrap();
    let addr_file = dir.path().join("addr");
    let coord = CoordinatorProcess::start(&[
        "--addr-file",
        addr_file.to_str().unwrap(),
        "--auth-token-file",
        token_file.to_str().unwrap(),
        "--update-every",
        "1",
        "--eta",
        "1",
    ])
    .unwrap();
    // Written before the `listening on` line.
    let written = std::fs::read_to_string(&addr_file).unwrap();
    assert_eq!(written.trim(), coord.addr.to_string());
    let mut c = client(&coord).await;
    let err = c
        .report_episodes(batch(vec![ep("a", 0, 0.5, 1.0)]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = c
        .report_episodes(with_token(batch(vec![ep("a", 0, 0.5, 1.0)]), "wrong"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = c.set_tau(pb::SetTauRequest { tau: 0.5 }).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    // Nothing was counted; reads need no token.
    let s = stats(&mut c).await;
    assert_eq!((s.episodes_received, s.version), (0, 0));

    // ḡ = 0.35 → λ = 0.35 (η = 1).
    let r = c
        .report_episodes(with_token(
            batch(vec![ep("a", 0, 0.5, 1.0)]),
            "s3cret-token",
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.version), (1, 1));
    close(r.lambda, 0.35);

    // τ changes at the next update, not before.
    let err = c
        .set_tau(with_token(pb::SetTauRequest { tau: 1.5 }, "s3cret-token"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    let r = c
        .set_tau(with_token(pb::SetTauRequest { tau: 0.6 }, "s3cret-token"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.tau, r.pending_tau, r.version), (0.85, 0.6, 1));
    let k = constraint(&mut c).await;
    assert_eq!((k.tau, k.pending_tau, k.version), (0.85, Some(0.6), 1));
    // Next update under τ = 0.6: ḡ = 0.6 − 0.5 = 0.1 → λ = 0.45.
    let r = c
        .report_episodes(with_token(
            batch(vec![ep("a", 1, 0.5, 1.0)]),
            "s3cret-token",
        ))
        .await
        .unwrap()
        .into_inner();
    close(r.lambda, 0.45);
    let k = constraint(&mut c).await;
    assert_eq!((k.tau, k.pending_tau, k.version), (0.6, None, 2));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_and_restart_resume_exactly() {
    let dir = TempDir::new("kill9").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    let args = [
        "--state-dir",
        &state,
        "--update-every",
        "4",
        "--eta",
        "0.02",
    ];
    let mut coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    // 13 episodes (ḡ = 0.25·4 = 1 each): 3 updates, λ = 0.06, one pending.
    let first: Vec<_> = (0..13).map(|i| ep("a", i, 0.6, 4.0)).collect();
    for chunk in first.chunks(5) {
        c.report_episodes(batch(chunk.to_vec())).await.unwrap();
    }
    c.report_episodes(batch(vec![ep("a", 3, 0.6, 4.0)]))
        .await
        .unwrap();
    let (k1, s1) = (constraint(&mut c).await, stats(&mut c).await);
    close(k1.lambda, 0.06);
    assert_eq!((k1.version, k1.pending_episodes), (3, 1));
    assert_eq!((s1.episodes_accepted, s1.episodes_duplicate), (13, 1));

    coord.process.kill9().unwrap();
    let mut coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    assert_eq!(constraint(&mut c).await, k1);
    assert_eq!(stats(&mut c).await, s1);

    // Mid-run: a reporter keeps sending 3-episode batches while the process is killed.
    let url = coord.url();
    let (acked_tx, mut acked_rx) = tokio::sync::watch::channel(0u64);
    let reporter = tokio::spawn(async move {
        let mut c = DualCoordinatorClient::connect(url).await.unwrap();
        let mut sent = 0u64;
        loop {
            let eps: Vec<_> = (0..3).map(|i| ep("b", sent + i, 0.6, 4.0)).collect();
            sent += 3;
            if c.report_episodes(batch(eps)).await.is_err() {
                return sent;
            }
            acked_tx.send_replace(sent);
        }
    });
    acked_rx.wait_for(|&n| n >= 30).await.unwrap();
    coord.process.kill9().unwrap();
    let sent = reporter.await.unwrap();
    let acked = *acked_rx.borrow();
    assert_eq!(sent, acked + 3);

    let coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    let s = stats(&mut c).await;
    // Every acknowledged batch survived; the one in flight may or may not have.
    let b_accepted = s.episodes_accepted - 13;
    assert!(
        b_accepted == acked || b_accepted == sent,
        "{b_accepted} of {acked}/{sent}"
    );
    // Re-sending everything: what was counted is a duplicate, the rest is new.
    let all: Vec<_> = (0..sent).map(|i| ep("b", i, 0.6, 4.0)).collect();
    let mut dups = 0;
    for chunk in all.chunks(7) {
        dups += c
            .report_episodes(batch(chunk.to_vec()))
            .await
            .unwrap()
            .into_inner()
            .duplicates;
    }
    assert_eq!(u64::from(dups), b_accepted);
    // 13 + sent episodes, ḡ = 1 each, λ = 0.02 per full group of 4.
    let total = 13 + sent;
    let k = constraint(&mut c).await;
    assert_eq!(k.version, total / 4);
    assert_eq!(u64::from(k.pending_episodes), total % 4);
    close(k.lambda, 0.02 * (total / 4) as f64);
}

/// Issue #25: killed at random points eight times while a reporter sends, the coordinator
/// comes back each time with every acknowledged episode counted exactly once, and every
/// version it ever showed names one λ.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_at_random_points_every_ack_counts_once_and_every_version_names_one_lambda() {
    let dir = TempDir::new("crash").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    // η small enough that λ never reaches λ_max here: every update is a new version.
    let args = [
        "--state-dir",
        &state,
        "--update-every",
        "2",
        "--eta",
        "0.001",
    ];
    let mut versions: std::collections::HashMap<u64, u64> = Default::default();
    let mut seen = |k: &pb::Constraint| {
        let bits = *versions.entry(k.version).or_insert(k.lambda.to_bits());
        assert_eq!(
            bits,
            k.lambda.to_bits(),
            "version {} names two λ",
            k.version
        );
    };
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let (mut acked, mut sent) = (0u64, 0u64);
    for _ in 0..8 {
        let mut coord = CoordinatorProcess::start(&args).unwrap();
        let mut c = client(&coord).await;
        seen(&constraint(&mut c).await);
        // Everything acknowledged before the last kill is counted; the batch in flight then
        // may or may not be: it is sent again (new or duplicate, never counted twice).
        assert!(stats(&mut c).await.episodes_accepted >= acked);
        let (tx, rx) = tokio::sync::watch::channel((acked, acked));
        let url = coord.url();
        let from = acked;
        let reporter = tokio::spawn(async move {
            let mut c = DualCoordinatorClient::connect(url).await.unwrap();
            let mut next = from;
            loop {
                let eps: Vec<_> = (next..next + 3).map(|i| ep("c", i, 0.5, 2.0)).collect();
                // (acknowledged, sent): the batch below is in flight.
                tx.send_replace((next, next + 3));
                if c.report_episodes(batch(eps)).await.is_err() {
                    return;
                }
                next += 3;
                tx.send_replace((next, next));
            }
        });
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        tokio::time::sleep(Duration::from_millis(50 + rng % 400)).await;
        seen(&constraint(&mut c).await);
        coord.process.kill9().unwrap();
        let _ = reporter.await;
        (acked, sent) = *rx.borrow();
    }
    // Once more, and everything sent again: each id counted exactly once.
    let coord = CoordinatorProcess::start(&args).unwrap();
    let mut c = client(&coord).await;
    seen(&constraint(&mut c).await);
    let before = stats(&mut c).await.episodes_accepted;
    assert!(
        before >= acked && before <= sent,
        "{before} of {acked}..{sent}"
    );
    let all: Vec<_> = (0..sent).map(|i| ep("c", i, 0.5, 2.0)).collect();
    let mut dups = 0u64;
    for chunk in all.chunks(9) {
        let r = c.report_episodes(batch(chunk.to_vec())).await.unwrap();
        dups += u64::from(r.into_inner().duplicates);
    }
    assert_eq!(dups, before);
    assert_eq!(stats(&mut c).await.episodes_accepted, sent);
    let k = constraint(&mut c).await;
    seen(&k);
    assert_eq!(k.version, sent / 2);
    assert!(
        acked >= 24,
        "too few acknowledged batches to mean much: {acked}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_serving_reflection_and_graceful_stop() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let dir = TempDir::new("health").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    let mut coord =
        CoordinatorProcess::start(&["--state-dir", &state, "--update-every", "1"]).unwrap();
    let channel = Channel::from_shared(coord.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut h = HealthClient::new(channel.clone());
    for service in ["", "fairgne.v1.DualCoordinator"] {
        let r = h
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service:?}");
    }

    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = refl
        .server_reflection_info(tokio_stream_once(req))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) =
        resp.message().await.unwrap().unwrap().message_response
    else {
        panic!("expected a service list");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"fairgne.v1.DualCoordinator"), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");

    // SIGTERM with an open WatchLambda stream: the stream ends, the process exits 0 and
    // the state reached the disk.
    let mut c = client(&coord).await;
    c.report_episodes(batch(vec![ep("a", 0, 0.5, 2.0)]))
        .await
        .unwrap();
    let mut stream = c
        .watch_lambda(pb::WatchLambdaRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stream.message().await.unwrap().unwrap().version, 1);
    coord.process.terminate().unwrap();
    let end = tokio::time::timeout(Duration::from_secs(10), stream.message())
        .await
        .unwrap();
    assert!(matches!(end, Ok(None) | Err(_)));
    let st = coord.process.wait_exit(Duration::from_secs(10)).unwrap();
    assert!(st.success(), "{st}: {}", coord.process.stderr());
    let coord = CoordinatorProcess::start(&["--state-dir", &state, "--update-every", "1"]).unwrap();
    let mut c = client(&coord).await;
    let k = constraint(&mut c).await;
    assert_eq!(k.version, 1);
    close(k.lambda, 0.007); // 0.01 · (0.85 − 0.5)·2
}

/// A request stream of one message (without a tokio-stream dependency).
fn tokio_stream_once<T: Send + 'static>(
    item: T,
) -> impl tonic::codegen::tokio_stream::Stream<Item = T> + Send + 'static {
    tonic::codegen::tokio_stream::iter(std::iter::once(item))
}

#[test]
fn corrupt_or_torn_state_file_is_an_error_naming_it() {
    let dir = TempDir::new("corrupt").unwrap();
    let state = dir.path().to_str().unwrap().to_string();
    let file = dir.path().join("coordinator-state.json");

    // A valid file first (written at start), then torn by truncation.
    let mut p = CoordinatorProcess::start(&["--state-dir", &state]).unwrap();
    p.process.kill9().unwrap();
    let bytes = std::fs::read(&file).unwrap();
    for broken in [bytes[..bytes.len() - 10].to_vec(), b"garbage".to_vec(), {
        let mut b = bytes.clone();
        let i = b.len() - 5;
        b[i] ^= 0x20;
        b
    }] {
        std::fs::write(&file, &broken).unwrap();
        let mut p = Spawned::spawn(
            fairgne_tests::COORDINATOR_BIN,
            &[
                "--listen".into(),
                "127.0.0.1:0".into(),
                "--state-dir".into(),
                state.clone(),
            ],
        )
        .unwrap();
        let st = p.wait_exit(Duration::from_secs(20)).unwrap();
        assert!(!st.success());
        let err = p.stderr();
        assert!(err.contains(file.to_str().unwrap()), "{err}");
        assert!(err.contains("corrupt state file"), "{err}");
    }
}
