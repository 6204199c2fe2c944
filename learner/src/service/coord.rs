//! The learner's side of the dual coordinator: a `WatchLambda` subscription on a thread of
//! its own (reconnecting with jittered exponential backoff), and, in lockstep mode, a
//! synchronous `ReportEpisodes` of each completed episode.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context as _, bail};
use fairgne_core::dual::EpisodeSummary;
use fairgne_core::shm::StopFlag;
use fairgne_proto::v1 as pb;
use pb::dual_coordinator_client::DualCoordinatorClient;
use tonic::transport::Channel;

pub use fairgne_core::backoff::Backoff;
pub use fairgne_proto::client::Endpoint;

/// The newest value of the multiplier the learner knows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LambdaView {
    pub lambda: f64,
    pub version: u64,
    pub tau: f64,
    pub updates: u64,
}

/// Bound on `WatchShared::history` if the training loop stops taking it (it takes it
/// every turn; an evaluation lasts seconds, the coordinator updates a few times a second).
pub const HISTORY_MAX: usize = 65_536;

/// What the watcher thread shares with the training loop.
#[derive(Debug, Default)]
pub struct WatchShared {
    pub latest: Mutex<Option<LambdaView>>,
    /// Every value received since the training loop last took them (for TensorBoard's
    /// per-update λ); at most `HISTORY_MAX`, oldest dropped first.
    pub history: Mutex<Vec<LambdaView>>,
    pub connected: AtomicBool,
    /// Connection attempts that failed or streams that broke.
    pub reconnects: AtomicU64,
}

async fn sleep_unless_stopped(d: Duration, stop: &StopFlag) {
    let deadline = tokio::time::Instant::now() + d;
    while !stop.is_requested() && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20).min(d)).await;
    }
}

/// Follows `WatchLambda` until `stop`, keeping the newest value in `shared`.
pub fn spawn_watcher(
    endpoint: Endpoint,
    stop: StopFlag,
    shared: Arc<WatchShared>,
    seed: u64,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the coordinator client runtime")?;
    std::thread::Builder::new()
        .name("lambda-watch".to_string())
        .spawn(move || {
            rt.block_on(async move {
                let mut backoff =
                    Backoff::new(Duration::from_millis(100), Duration::from_secs(5), seed);
                while !stop.is_requested() {
                    match watch_once(&endpoint, &stop, &shared, &mut backoff).await {
                        Ok(()) => {}
                        Err(e) => {
                            shared.connected.store(false, Ordering::Relaxed);
                            shared.reconnects.fetch_add(1, Ordering::Relaxed);
                            let wait = backoff.next_delay();
                            tracing::warn!(error = %format!("{e:#}"), retry_in_ms = wait.as_millis() as u64, "lambda watch lost");
                            sleep_unless_stopped(wait, &stop).await;
                        }
                    }
                }
                shared.connected.store(false, Ordering::Relaxed);
            });
        })
        .context("spawning the lambda watcher")
}

async fn watch_once(
    endpoint: &Endpoint,
    stop: &StopFlag,
    shared: &WatchShared,
    backoff: &mut Backoff,
) -> anyhow::Result<()> {
    let mut client = endpoint.connect(None).await?;
    let mut stream = client
        .watch_lambda(pb::WatchLambdaRequest {})
        .await
        .context("WatchLambda")?
        .into_inner();
    loop {
        if stop.is_requested() {
            return Ok(());
        }
        let msg = tokio::select! {
            m = stream.message() => m.context("WatchLambda stream")?,
            _ = tokio::time::sleep(Duration::from_millis(100)) => continue,
        };
        let Some(u) = msg else {
            bail!("the coordinator ended the stream");
        };
        if !(u.lambda.is_finite() && u.lambda >= 0.0 && u.tau > 0.0 && u.tau <= 1.0) {
            tracing::warn!(
                lambda = u.lambda,
                tau = u.tau,
                "ignoring an out-of-range lambda update"
            );
            continue;
        }
        if !shared.connected.swap(true, Ordering::Relaxed) {
            tracing::info!(
                lambda = u.lambda,
                version = u.version,
                "lambda watch connected"
            );
            backoff.reset();
        }
        let view = LambdaView {
            lambda: u.lambda,
            version: u.version,
            tau: u.tau,
            updates: u.updates,
        };
        *shared.latest.lock().unwrap_or_else(|e| e.into_inner()) = Some(view);
        let mut h = shared.history.lock().unwrap_or_else(|e| e.into_inner());
        if h.len() >= HISTORY_MAX {
            h.remove(0);
        }
        h.push(view);
    }
}

/// Synchronous episode reports for lockstep mode (called from the training thread).
pub struct Reporter {
    rt: tokio::runtime::Runtime,
    endpoint: Endpoint,
    client: Option<DualCoordinatorClient<Channel>>,
    backoff: Backoff,
    pub reconnects: u64,
    /// This reporter's run id: the coordinator deduplicates per (actor id, incarnation).
    incarnation: u64,
}

impl Reporter {
    pub fn new(endpoint: Endpoint, seed: u64) -> anyhow::Result<Self> {
        Ok(Self {
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("starting the report runtime")?,
            endpoint,
            client: None,
            backoff: Backoff::new(Duration::from_millis(100), Duration::from_secs(5), seed),
            reconnects: 0,
            incarnation: fairgne_proto::client::new_incarnation(),
        })
    }

    /// Reports `ep` (idempotent: the actor reports the same (actor id, episode id), and
    /// whichever arrives second is a duplicate) and returns (λ, version) after it, retrying
    /// until it succeeds. `None` when `stop` was requested first.
    pub fn report(&mut self, ep: &EpisodeSummary, stop: &StopFlag) -> Option<(f64, u64)> {
        let mut req = pb::ReportEpisodesRequest {
            episodes: vec![pb::EpisodeSummary {
                incarnation: self.incarnation,
                actor_id: ep.actor_id.clone(),
                episode_id: ep.episode_id,
                disc_f_active: ep.disc_f_active,
                disc_active: ep.disc_active,
                final_jfi: ep.final_jfi,
                success: ep.success,
                ret: ep.ret,
                length: ep.length,
                lambda_version: ep.lambda_version,
            }],
        };
        while !stop.is_requested() {
            let result: anyhow::Result<pb::ReportEpisodesResponse> = self.rt.block_on(async {
                if self.client.is_none() {
                    self.client = Some(self.endpoint.connect(None).await?);
                }
                let client = self.client.as_mut().expect("connected above");
                let reply = tokio::time::timeout(
                    Duration::from_secs(10),
                    client.report_episodes(req.clone()),
                )
                .await
                .context("ReportEpisodes timed out")?
                .context("ReportEpisodes")?;
                Ok(reply.into_inner())
            });
            match result {
                Ok(r) => {
                    self.backoff.reset();
                    return Some((r.lambda, r.version));
                }
                Err(e) => {
                    // Out of the incarnation's window or a retired incarnation: nothing was
                    // counted, so a new incarnation may resend it.
                    if e.downcast_ref::<tonic::Status>().is_some_and(|s| {
                        matches!(
                            s.code(),
                            tonic::Code::OutOfRange | tonic::Code::FailedPrecondition
                        )
                    }) {
                        self.incarnation = fairgne_proto::client::new_incarnation();
                        for ep in &mut req.episodes {
                            ep.incarnation = self.incarnation;
                        }
                    }
                    // An INVALID_ARGUMENT would repeat forever; the summary is built from
                    // validated transitions, so that is a bug worth a loud log, not a hang.
                    self.client = None;
                    self.reconnects += 1;
                    let wait = self.backoff.next_delay();
                    tracing::warn!(error = %format!("{e:#}"), retry_in_ms = wait.as_millis() as u64, "episode report failed");
                    let deadline = std::time::Instant::now() + wait;
                    while !stop.is_requested() && std::time::Instant::now() < deadline {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_within_jitter_caps_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(1000), 7);
        let bounds = [100, 200, 400, 800, 1000, 1000];
        for hi in bounds {
            let d = b.next_delay().as_secs_f64() * 1000.0;
            assert!(
                d >= hi as f64 / 2.0 - 1e-9 && d <= hi as f64 + 1e-9,
                "{d} not in [{}, {hi}]",
                hi / 2
            );
        }
        b.reset();
        let d = b.next_delay().as_millis();
        assert!((50..=100).contains(&d), "{d}");
    }

    #[test]
    fn endpoint_reads_the_address_file_each_time() {
        let dir = std::env::temp_dir().join(format!("fairgne-learner-ep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("addr");
        std::fs::write(&f, "127.0.0.1:5000\n").unwrap();
        let e = Endpoint::AddrFile(f.clone());
        assert_eq!(e.url().unwrap(), "http://127.0.0.1:5000");
        std::fs::write(&f, "127.0.0.1:6000").unwrap();
        assert_eq!(e.url().unwrap(), "http://127.0.0.1:6000");
        std::fs::write(&f, "").unwrap();
        assert!(e.url().is_err());
        assert_eq!(
            Endpoint::Url("http://h:1".into()).url().unwrap(),
            "http://h:1"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
