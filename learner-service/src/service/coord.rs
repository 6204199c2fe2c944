//! The learner's side of the dual coordinator, on `fairgne_proto::client`: a `WatchLambda`
//! subscription on a thread of its own, and, in lockstep mode, a synchronous
//! `ReportEpisodes` of each completed episode.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context as _, bail};
use fairgne_core::backoff::Backoff;
use fairgne_core::dual::EpisodeSummary;
use fairgne_core::shutdown::Shutdown;
pub use fairgne_proto::client::Endpoint;
use fairgne_proto::client::{ReportClient, Sent, Unauthorized, Watched};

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

impl WatchShared {
    fn on(&self, w: Watched) {
        let Watched::Value(l) = w else {
            self.connected.store(false, Ordering::Relaxed);
            self.reconnects.fetch_add(1, Ordering::Relaxed);
            return;
        };
        if !self.connected.swap(true, Ordering::Relaxed) {
            tracing::info!(
                lambda = l.lambda,
                version = l.version,
                "lambda watch connected"
            );
        }
        let view = LambdaView {
            lambda: l.lambda,
            version: l.version,
            tau: l.tau,
            updates: l.updates,
        };
        *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = Some(view);
        let mut h = self.history.lock().unwrap_or_else(|e| e.into_inner());
        if h.len() >= HISTORY_MAX {
            h.remove(0);
        }
        h.push(view);
    }
}

/// Follows `WatchLambda` until `stop`, keeping the newest value in `shared`.
pub fn spawn_watcher(
    endpoint: Endpoint,
    stop: Shutdown,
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
            rt.block_on(fairgne_proto::client::watch_lambda(
                endpoint,
                stop,
                seed,
                |w| shared.on(w),
            ));
            shared.connected.store(false, Ordering::Relaxed);
        })
        .context("spawning the lambda watcher")
}

/// Synchronous episode reports for lockstep mode (called from the training thread).
pub struct Reporter {
    rt: tokio::runtime::Runtime,
    client: ReportClient,
    backoff: Backoff,
    pub reconnects: u64,
}

impl Reporter {
    pub fn new(endpoint: Endpoint, seed: u64) -> anyhow::Result<Self> {
        let incarnation = fairgne_proto::client::new_incarnation();
        Ok(Self {
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("starting the report runtime")?,
            client: ReportClient::new(endpoint, None, incarnation).map_err(anyhow::Error::msg)?,
            backoff: fairgne_proto::client::backoff(seed),
            reconnects: 0,
        })
    }

    /// Reports `ep` (idempotent: the actor reports the same (actor id, episode id), and
    /// whichever arrives second is a duplicate) and returns (λ, version) after it, retrying
    /// until it is delivered; `None` when `stop` was requested first. A refusal for good is
    /// an error: the summary is built from validated transitions, so it is a bug.
    pub fn report(
        &mut self,
        ep: &EpisodeSummary,
        stop: &Shutdown,
    ) -> anyhow::Result<Option<(f64, u64)>> {
        let batch = std::slice::from_ref(ep);
        while !stop.is_requested() {
            let sent = self
                .rt
                .block_on(self.client.send(batch, Duration::from_secs(10)))
                .map_err(|Unauthorized(why)| {
                    anyhow::anyhow!("the coordinator refused the learner's reports: {why}")
                })?;
            match sent {
                Sent::Delivered(r) => {
                    self.backoff.reset();
                    return Ok(Some((r.lambda, r.version)));
                }
                Sent::Dropped(why) => {
                    bail!("the coordinator refused episode {}: {why}", ep.episode_id)
                }
                Sent::Resend => {}
                Sent::Retry(why) => {
                    self.reconnects += 1;
                    let wait = self.backoff.next_delay();
                    tracing::warn!(reason = %why, retry_in_ms = wait.as_millis() as u64, "episode report failed");
                    stop.sleep(wait);
                }
            }
        }
        Ok(None)
    }
}

/// Sets the trainer's multiplier to the coordinator's (the shaping and the metrics read it).
pub(super) fn apply_lambda(t: &mut fairgne_learner::trainer::Trainer, v: LambdaView) {
    let cur = t.dual.state();
    if cur.version == v.version && cur.lambda == v.lambda && cur.tau == v.tau {
        return;
    }
    let state = fairgne_core::dual::DualState {
        lambda: v.lambda,
        version: v.version,
        tau: v.tau,
        pending_tau: None,
        pending: Vec::new(),
        // The controller's integrator lives in the coordinator; keep the field in range.
        integral: v.lambda.min(t.cfg.dual.lambda_max),
        ema_error: None,
        updates: v.updates,
        // The warm-up is counted by the coordinator too; the learner only shapes.
        warmup_seen: cur.warmup_seen,
    };
    match fairgne_core::dual::DualController::from_state(t.cfg.dual.clone(), state) {
        Ok(d) => t.dual = d,
        Err(e) => {
            tracing::warn!(error = %e, lambda = v.lambda, "coordinator lambda does not fit this run's dual config; kept the old one")
        }
    }
}

/// The coordinator side: a λ watcher (asynchronous) or, in lockstep, a reporter that
/// returns λ after each episode; neither without λ shaping.
pub(super) fn coordinator_client(
    opts: &super::Options,
    fair: bool,
    stop: &Shutdown,
    seed: u64,
) -> anyhow::Result<(Option<Arc<WatchShared>>, Option<Reporter>)> {
    Ok(match (&opts.coordinator, fair, opts.lockstep) {
        (Some(ep), true, false) => {
            let shared = Arc::new(WatchShared::default());
            spawn_watcher(ep.clone(), stop.clone(), shared.clone(), seed)?;
            (Some(shared), None)
        }
        (Some(ep), true, true) => (None, Some(Reporter::new(ep.clone(), seed)?)),
        _ => (None, None),
    })
}
