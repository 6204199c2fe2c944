//! The gRPC service and the persister task.
//!
//! Write path: a handler applies its batch to the in-memory state under a mutex (short,
//! no I/O), frames what it changed as a log record, bumps a generation number and wakes the
//! persister, then waits until that generation is on disk before replying. The persister
//! appends every record waiting when it wakes with one write and one fsync (group commit),
//! so an acknowledged report always survives a kill -9; now and then it writes a snapshot
//! instead (see [`crate::store`]). New λ values are published to `WatchLambda` only after
//! they are on disk, so no subscriber ever sees a version that a crash could undo.

use fairgne_core::shutdown::Shutdown;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};

use fairgne_core::constraint::CostKind;
use fairgne_core::dual::{DualRule, EpisodeSummary};
use fairgne_proto::auth::{Presented, check_bearer};
use fairgne_proto::v1 as pb;
use pb::dual_coordinator_server::DualCoordinator;
use tokio::sync::{Notify, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::WatchStream;
use tonic::{Request, Response, Status};

use crate::state::{Coordinator, Refusal, Report, encode};
use crate::store::{Store, frame};

/// Where the persister is: everything up to `done` is on disk; `failed` is the newest
/// generation whose write failed, with the error.
#[derive(Debug, Clone, Default)]
pub struct PersistStatus {
    pub done: u64,
    pub failed: u64,
    pub error: Option<Arc<str>>,
}

#[derive(Debug)]
pub struct Inner {
    pub coord: Coordinator,
    /// Incremented by every change that must reach the disk.
    pub generation: u64,
    /// Framed log records not yet written (all generations up to `generation`).
    pending: Vec<u8>,
    /// The next write must be a snapshot (start, stop, or after a failed write).
    snapshot_wanted: bool,
}

#[derive(Debug)]
pub struct Shared {
    inner: Mutex<Inner>,
    dirty: Notify,
    persisted: watch::Sender<PersistStatus>,
    lambda_tx: watch::Sender<pb::LambdaUpdate>,
    pub subscribers: AtomicU64,
    max_subscribers: u64,
    pub connections: Arc<fairgne_proto::listener::ConnStats>,
    pub unauthenticated: AtomicU64,
    store: Option<Arc<Mutex<Store>>>,
    token: Option<String>,
    shutdown: Shutdown,
}

pub fn lambda_message(c: &Coordinator) -> pb::LambdaUpdate {
    pb::LambdaUpdate {
        lambda: c.controller.lambda(),
        version: c.controller.version(),
        tau: c.controller.tau(),
        gamma: c.controller.config().gamma,
        updates: c.controller.state().updates,
    }
}

impl Shared {
    pub fn new(
        coord: Coordinator,
        store: Option<Store>,
        token: Option<String>,
        shutdown: Shutdown,
        max_subscribers: u64,
    ) -> Arc<Self> {
        let first = lambda_message(&coord);
        Arc::new(Self {
            inner: Mutex::new(Inner {
                coord,
                generation: 0,
                pending: Vec::new(),
                snapshot_wanted: false,
            }),
            dirty: Notify::new(),
            persisted: watch::Sender::new(PersistStatus::default()),
            lambda_tx: watch::Sender::new(first),
            subscribers: AtomicU64::new(0),
            max_subscribers,
            connections: Arc::default(),
            unauthenticated: AtomicU64::new(0),
            store: store.map(|s| Arc::new(Mutex::new(s))),
            token,
            shutdown,
        })
    }

    /// The lock is never held across an await or I/O, and nothing under it panics on
    /// client input; a poisoned lock can only come from a bug, and the data is still
    /// consistent between batches, so keep serving.
    pub fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Frames what changed as a log record and returns the generation to wait for.
    fn commit(&self, inner: &mut Inner) -> u64 {
        let delta = inner.coord.take_delta();
        if self.store.is_some()
            && let Err(e) = frame(&delta, &mut inner.pending)
        {
            // Cannot happen for a state that serialised before; a snapshot covers it.
            tracing::error!(
                error = format!("{e:#}"),
                "state change not framed; snapshot next"
            );
            inner.snapshot_wanted = true;
        }
        inner.generation += 1;
        inner.generation
    }

    async fn wait_persisted(&self, generation: u64) -> Result<(), Status> {
        self.dirty.notify_one();
        let mut rx = self.persisted.subscribe();
        let status = rx
            .wait_for(|s| s.done >= generation || s.failed >= generation)
            .await
            .map_err(|_| Status::unavailable("the coordinator is shutting down"))?
            .clone();
        if status.done >= generation {
            Ok(())
        } else {
            let e = status.error.as_deref().unwrap_or("unknown error");
            Err(Status::unavailable(format!(
                "state could not be persisted: {e}"
            )))
        }
    }

    /// Writes a snapshot of the current state and waits for it; used at start and stop.
    pub async fn flush(&self) -> Result<(), Status> {
        let generation = {
            let mut g = self.lock();
            g.snapshot_wanted = true;
            g.generation += 1;
            g.generation
        };
        self.wait_persisted(generation).await
    }

    fn check_auth<T>(&self, req: &Request<T>) -> Result<(), Status> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        match check_bearer(req.metadata(), token) {
            Presented::Valid => Ok(()),
            presented => {
                self.unauthenticated.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    has_header = presented == Presented::Wrong,
                    "write refused: missing or wrong bearer token"
                );
                Err(Status::unauthenticated("missing or wrong bearer token"))
            }
        }
    }
}

/// One round of the persister: the records to append, or the state to snapshot.
enum Write {
    Append(Vec<u8>),
    Snapshot(Box<crate::state::Persisted>),
}

/// Takes what is waiting (under the lock, no I/O): the log records, or — at start and stop,
/// after a failed write, or once the log has outgrown the snapshot — a copy of the state.
fn take_write(shared: &Shared, store: Option<&Mutex<Store>>) -> (u64, Write, pb::LambdaUpdate) {
    let wants = store.is_some_and(|s| s.lock().unwrap_or_else(|e| e.into_inner()).wants_snapshot());
    let mut g = shared.lock();
    let pending = std::mem::take(&mut g.pending);
    let write = if (g.snapshot_wanted || wants) && store.is_some() {
        g.snapshot_wanted = false;
        // The snapshot includes every pending record.
        Write::Snapshot(Box::new(g.coord.to_persisted()))
    } else {
        Write::Append(pending)
    };
    (g.generation, write, lambda_message(&g.coord))
}

/// Writes what handlers committed each time it is woken, then publishes what it wrote.
pub async fn persist_loop(shared: Arc<Shared>) {
    loop {
        shared.dirty.notified().await;
        let (generation, write, message) = take_write(&shared, shared.store.as_deref());
        if shared.persisted.borrow().done >= generation {
            continue;
        }
        let result = match shared.store.clone() {
            None => Ok(()),
            Some(store) => tokio::task::spawn_blocking(move || {
                let mut st = store.lock().unwrap_or_else(|e| e.into_inner());
                match write {
                    Write::Append(records) if records.is_empty() => Ok(()),
                    Write::Append(records) => st.append(&records),
                    Write::Snapshot(p) => encode(&p).and_then(|bytes| st.snapshot(&bytes)),
                }
            })
            .await
            .unwrap_or_else(|e| Err(anyhow::anyhow!("state writer task failed: {e}"))),
        };
        match result {
            Ok(()) => {
                shared.persisted.send_modify(|s| s.done = generation);
                shared.lambda_tx.send_if_modified(|cur| {
                    if cur.version != message.version {
                        *cur = message;
                        true
                    } else {
                        false
                    }
                });
            }
            Err(e) => {
                tracing::error!(error = format!("{e:#}"), generation, "state write failed");
                // The records taken are gone from memory: only a snapshot can cover them.
                shared.lock().snapshot_wanted = true;
                shared.persisted.send_modify(|s| {
                    s.failed = generation;
                    s.error = Some(format!("{e:#}").into());
                });
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Service {
    shared: Arc<Shared>,
}

impl Service {
    pub fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }
}

fn from_wire(e: pb::EpisodeSummary) -> Report {
    let incarnation = e.incarnation;
    let summary = EpisodeSummary {
        actor_id: e.actor_id,
        episode_id: e.episode_id,
        disc_f_active: e.disc_f_active,
        disc_active: e.disc_active,
        final_jfi: e.final_jfi,
        success: e.success,
        ret: e.ret,
        length: e.length,
        lambda_version: e.lambda_version,
    };
    Report {
        incarnation,
        summary,
    }
}

fn rate(n: usize, total: usize) -> f64 {
    if total == 0 {
        0.0
    } else {
        n as f64 / total as f64
    }
}

/// A `WatchLambda` stream: newest value first, then every change; counted in the
/// `subscribers` gauge while alive; ends when the server shuts down.
pub struct Subscription {
    inner: WatchStream<pb::LambdaUpdate>,
    shutdown: Pin<Box<dyn Future<Output = ()> + Send>>,
    shared: Arc<Shared>,
}

impl Stream for Subscription {
    type Item = Result<pb::LambdaUpdate, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if self.shutdown.as_mut().poll(cx).is_ready() {
            return Poll::Ready(None);
        }
        Pin::new(&mut self.inner)
            .poll_next(cx)
            .map(|item| item.map(Ok))
    }
}

impl Drop for Subscription {
    fn drop(&mut self) {
        self.shared.subscribers.fetch_sub(1, Ordering::Relaxed);
    }
}

#[tonic::async_trait]
impl DualCoordinator for Service {
    async fn get_constraint(
        &self,
        _req: Request<pb::GetConstraintRequest>,
    ) -> Result<Response<pb::Constraint>, Status> {
        let g = self.shared.lock();
        let c = &g.coord.controller;
        let cfg = c.config();
        let (rule, pid) = match cfg.rule {
            DualRule::Projected => (pb::UpdateRule::Projected, None),
            DualRule::Pid { kp, ki, kd, ema } => {
                (pb::UpdateRule::Pid, Some(pb::PidGains { kp, ki, kd, ema }))
            }
        };
        Ok(Response::new(pb::Constraint {
            tau: c.tau(),
            gamma: cfg.gamma,
            eta: cfg.eta,
            lambda_max: cfg.lambda_max,
            lambda_0: cfg.lambda_0,
            update_every: cfg.update_every,
            normalize: cfg.normalize,
            rule: rule as i32,
            pid,
            lambda: c.lambda(),
            version: c.version(),
            pending_tau: c.state().pending_tau,
            pending_episodes: c.state().pending.len() as u32,
            cost: cfg.cost.name().into(),
            idle: cfg.idle.name().into(),
            delta: cfg.cost_at(c.tau()).delta * (cfg.cost == CostKind::Chance) as u8 as f64,
            warmup_steps: cfg.warmup_steps,
            warmup_seen: c.state().warmup_seen,
            margin: cfg.margin,
        }))
    }

    async fn report_episodes(
        &self,
        req: Request<pb::ReportEpisodesRequest>,
    ) -> Result<Response<pb::ReportEpisodesResponse>, Status> {
        self.shared.check_auth(&req)?;
        let episodes: Vec<Report> = req
            .into_inner()
            .episodes
            .into_iter()
            .map(from_wire)
            .collect();
        let (outcome, generation) = {
            let mut g = self.shared.lock();
            let outcome = g.coord.apply(&episodes);
            // Refusals change counters too, and counters must survive a restart.
            (outcome, self.shared.commit(&mut g))
        };
        self.shared.wait_persisted(generation).await?;
        match outcome {
            Ok(o) => {
                tracing::debug!(
                    accepted = o.accepted,
                    duplicates = o.duplicates,
                    version = o.version,
                    "batch applied"
                );
                Ok(Response::new(pb::ReportEpisodesResponse {
                    accepted: o.accepted,
                    duplicates: o.duplicates,
                    lambda: o.lambda,
                    version: o.version,
                }))
            }
            Err(Refusal::Invalid(m)) => {
                tracing::warn!(
                    reason = m.as_str(),
                    episodes = episodes.len(),
                    "batch refused"
                );
                Err(Status::invalid_argument(m))
            }
            Err(Refusal::TooManyActors(m)) => {
                tracing::warn!(
                    reason = m.as_str(),
                    episodes = episodes.len(),
                    "batch refused"
                );
                Err(Status::resource_exhausted(m))
            }
            Err(Refusal::OutOfWindow(m)) => {
                tracing::warn!(
                    reason = m.as_str(),
                    episodes = episodes.len(),
                    "batch refused"
                );
                Err(Status::out_of_range(m))
            }
            Err(Refusal::Retired(m)) => {
                tracing::warn!(
                    reason = m.as_str(),
                    episodes = episodes.len(),
                    "batch refused"
                );
                Err(Status::failed_precondition(m))
            }
        }
    }

    type WatchLambdaStream = Subscription;

    async fn watch_lambda(
        &self,
        _req: Request<pb::WatchLambdaRequest>,
    ) -> Result<Response<Self::WatchLambdaStream>, Status> {
        let max = self.shared.max_subscribers;
        if self
            .shared
            .subscribers
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| {
                (n < max).then_some(n + 1)
            })
            .is_err()
        {
            tracing::warn!(max, "WatchLambda refused: subscriber limit reached");
            return Err(Status::resource_exhausted(format!(
                "the coordinator serves at most {max} WatchLambda subscribers"
            )));
        }
        let rx = self.shared.lambda_tx.subscribe();
        Ok(Response::new(Subscription {
            inner: WatchStream::new(rx),
            shutdown: Box::pin(self.shared.shutdown.requested()),
            shared: self.shared.clone(),
        }))
    }

    async fn get_stats(
        &self,
        _req: Request<pb::GetStatsRequest>,
    ) -> Result<Response<pb::Stats>, Status> {
        let g = self.shared.lock();
        let c = &g.coord;
        let k = &c.counters;
        let w = &c.window;
        let n = w.len();
        let mean = |f: &dyn Fn(&crate::state::RecentEpisode) -> f64| {
            if n == 0 {
                0.0
            } else {
                w.iter().map(f).sum::<f64>() / n as f64
            }
        };
        Ok(Response::new(pb::Stats {
            episodes_received: k.accepted + k.duplicates + k.refused_episodes,
            episodes_accepted: k.accepted,
            episodes_duplicate: k.duplicates,
            episodes_refused: k.refused_episodes,
            batches_refused: k.refused_batches,
            updates: c.controller.state().updates,
            lambda: c.controller.lambda(),
            version: c.controller.version(),
            tau: c.controller.tau(),
            lambda_history: Some(pb::LambdaHistory {
                min: c.history.min,
                max: c.history.max,
                mean: c.lambda_mean(),
                recent: c
                    .history
                    .recent
                    .iter()
                    .map(|p| pb::LambdaPoint {
                        version: p.version,
                        lambda: p.lambda,
                        tau: p.tau,
                        g_bar: p.g_bar,
                        update: p.update,
                    })
                    .collect(),
            }),
            window: c.limits.stats_window as u32,
            window_episodes: n as u32,
            mean_final_jfi: mean(&|e| e.final_jfi),
            success_rate: rate(w.iter().filter(|e| e.success).count(), n),
            constraint_satisfaction_rate: rate(w.iter().filter(|e| e.constraint_ok).count(), n),
            kkt_satisfaction_rate: rate(w.iter().filter(|e| e.kkt_ok).count(), n),
            kkt_epsilon: c.limits.kkt_epsilon,
            mean_return: mean(&|e| e.ret),
            mean_length: mean(&|e| f64::from(e.length)),
            mean_lambda_lag: mean(&|e| e.lambda_lag as f64),
            subscribers: self.shared.subscribers.load(Ordering::Relaxed),
            pending_episodes: c.controller.state().pending.len() as u32,
        }))
    }

    async fn set_tau(
        &self,
        req: Request<pb::SetTauRequest>,
    ) -> Result<Response<pb::SetTauResponse>, Status> {
        self.shared.check_auth(&req)?;
        let tau = req.into_inner().tau;
        let (resp, generation) = {
            let mut g = self.shared.lock();
            g.coord
                .controller
                .set_tau(tau)
                .map_err(|e| Status::invalid_argument(e.to_string()))?;
            let c = &g.coord.controller;
            let resp = pb::SetTauResponse {
                tau: c.tau(),
                pending_tau: tau,
                lambda: c.lambda(),
                version: c.version(),
            };
            (resp, self.shared.commit(&mut g))
        };
        self.shared.wait_persisted(generation).await?;
        tracing::info!(
            tau = resp.tau,
            pending_tau = tau,
            "tau change requested, effective at the next update"
        );
        Ok(Response::new(resp))
    }
}
