//! The actor's side of the dual coordinator (tokio tasks): the newest λ from `WatchLambda`,
//! and episode summaries delivered with `ReportEpisodes` — batched, retried with jittered
//! exponential backoff, buffered (bounded) while the coordinator is away. Retries are safe:
//! the coordinator counts each (actor id, episode id) once.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_core::dual::EpisodeSummary;
use fairgne_core::shm::StopFlag;
use fairgne_proto::v1 as pb;
use pb::dual_coordinator_client::DualCoordinatorClient;
use tonic::transport::Channel;

/// What the actor keeps of the coordinator's stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LambdaState {
    pub lambda: f64,
    pub version: u64,
    pub tau: f64,
    /// The γ episode summaries must be discounted with.
    pub gamma: f64,
}

impl LambdaState {
    /// A stream value the actor can use (finite λ ≥ 0, γ in (0, 1]).
    fn from_update(u: &pb::LambdaUpdate) -> Option<Self> {
        (u.lambda.is_finite() && u.lambda >= 0.0 && u.gamma > 0.0 && u.gamma <= 1.0).then_some(
            Self {
                lambda: u.lambda,
                version: u.version,
                tau: u.tau,
                gamma: u.gamma,
            },
        )
    }
}

pub use fairgne_core::backoff::Backoff;
pub use fairgne_proto::client::Endpoint;

/// Summaries waiting for the coordinator, oldest first, each with a sequence number so an
/// acknowledgement removes exactly what was sent even if the oldest were dropped meanwhile.
#[derive(Debug)]
pub struct ReportQueue {
    inner: Mutex<QueueInner>,
    notify: tokio::sync::Notify,
    capacity: usize,
}

#[derive(Debug, Default)]
struct QueueInner {
    items: VecDeque<(u64, EpisodeSummary)>,
    next_seq: u64,
    /// Dropped because the buffer was full (the coordinator away too long).
    dropped: u64,
    /// Refused by the coordinator as invalid, or by local validation.
    refused: u64,
    /// Batches the coordinator refused as out of the incarnation's window (or for a retired
    /// incarnation): each made the reporter start a new incarnation.
    renewed: u64,
    delivered: u64,
}

impl ReportQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            inner: Mutex::new(QueueInner::default()),
            notify: tokio::sync::Notify::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, QueueInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues a summary; when full the oldest is dropped (and counted): the newest say
    /// most about the current policy.
    pub fn push(&self, summary: EpisodeSummary) {
        if let Err(e) = summary.validate() {
            tracing::error!(episode = summary.episode_id, error = %e, "episode summary refused locally");
            self.lock().refused += 1;
            return;
        }
        let mut q = self.lock();
        if q.items.len() >= self.capacity {
            q.items.pop_front();
            q.dropped += 1;
            if q.dropped.is_power_of_two() {
                tracing::warn!(
                    dropped = q.dropped,
                    capacity = self.capacity,
                    "report buffer full; dropping the oldest summaries"
                );
            }
        }
        let seq = q.next_seq;
        q.next_seq += 1;
        q.items.push_back((seq, summary));
        drop(q);
        self.notify.notify_one();
    }

    /// Up to `max` of the oldest summaries, and the sequence number of the last.
    fn batch(&self, max: usize) -> Option<(u64, Vec<EpisodeSummary>)> {
        let q = self.lock();
        let items: Vec<_> = q.items.iter().take(max).collect();
        let last = items.last()?.0;
        Some((last, items.into_iter().map(|(_, s)| s.clone()).collect()))
    }

    /// Removes everything up to sequence number `last`; `delivered` says how to count it.
    fn ack(&self, last: u64, delivered: bool) {
        let mut q = self.lock();
        let mut n = 0;
        while q.items.front().is_some_and(|(seq, _)| *seq <= last) {
            q.items.pop_front();
            n += 1;
        }
        if delivered {
            q.delivered += n;
        } else {
            q.refused += n;
        }
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// Times the reporter had to start a new incarnation (see [`report`]).
    pub fn renewed(&self) -> u64 {
        self.lock().renewed
    }

    /// (delivered, dropped when full, refused).
    pub fn counts(&self) -> (u64, u64, u64) {
        let q = self.lock();
        (q.delivered, q.dropped, q.refused)
    }
}

fn to_pb(s: &EpisodeSummary, incarnation: u64) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        incarnation,
        actor_id: s.actor_id.clone(),
        episode_id: s.episode_id,
        disc_f_active: s.disc_f_active,
        disc_active: s.disc_active,
        final_jfi: s.final_jfi,
        success: s.success,
        ret: s.ret,
        length: s.length,
        lambda_version: s.lambda_version,
    }
}

async fn sleep_unless_stopped(d: Duration, stop: &StopFlag) {
    let end = Instant::now() + d;
    while !stop.is_requested() {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        tokio::time::sleep(left.min(Duration::from_millis(20))).await;
    }
}

/// Keeps `tx` at the coordinator's newest λ until `stop`, reconnecting with backoff.
pub async fn watch_lambda(
    endpoint: Endpoint,
    tx: tokio::sync::watch::Sender<Option<LambdaState>>,
    stop: StopFlag,
    seed: u64,
) {
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5), seed);
    let mut connected_once = false;
    while !stop.is_requested() {
        let stream = match endpoint.connect(Some(Duration::from_secs(10))).await {
            Ok(mut c) => c
                .watch_lambda(pb::WatchLambdaRequest {})
                .await
                .map_err(anyhow::Error::from),
            Err(e) => Err(anyhow::Error::from(e)),
        };
        match stream {
            Ok(resp) => {
                let mut s = resp.into_inner();
                if connected_once {
                    tracing::info!("λ stream reconnected");
                }
                connected_once = true;
                loop {
                    let msg = tokio::select! {
                        m = s.message() => m,
                        () = async { while !stop.is_requested() { tokio::time::sleep(Duration::from_millis(20)).await } } => return,
                    };
                    match msg {
                        Ok(Some(u)) => match LambdaState::from_update(&u) {
                            Some(l) => {
                                backoff.reset();
                                tracing::debug!(lambda = l.lambda, version = l.version, "λ");
                                tx.send_replace(Some(l));
                            }
                            None => tracing::warn!(
                                lambda = u.lambda,
                                gamma = u.gamma,
                                "λ update ignored (out of range)"
                            ),
                        },
                        Ok(None) => {
                            tracing::warn!("λ stream ended");
                            break;
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "λ stream failed");
                            break;
                        }
                    }
                }
            }
            Err(e) => {
                tracing::warn!(error = %format!("{e:#}"), "λ stream: coordinator unreachable")
            }
        }
        sleep_unless_stopped(backoff.next_delay(), &stop).await;
    }
}

/// Reporter settings.
#[derive(Debug, Clone)]
pub struct ReportOptions {
    pub batch: usize,
    /// After `stop`, how long to keep trying to deliver what is queued.
    pub flush_timeout: Duration,
    pub token: Option<String>,
    /// This process's run id (see `fairgne_proto::client::new_incarnation`).
    pub incarnation: u64,
}

/// Delivers queued summaries until `stop` (then flushes for up to `flush_timeout`). Fails
/// only when the coordinator refuses this actor's credentials.
pub async fn report(
    endpoint: Endpoint,
    queue: std::sync::Arc<ReportQueue>,
    opts: ReportOptions,
    stop: StopFlag,
    seed: u64,
) -> anyhow::Result<()> {
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5), seed);
    let mut client: Option<DualCoordinatorClient<Channel>> = None;
    let mut deadline: Option<Instant> = None;
    let mut incarnation = opts.incarnation;
    // Set when a new incarnation has not yet had a batch through.
    let mut fresh = false;
    let auth = match &opts.token {
        Some(t) => Some(
            tonic::metadata::MetadataValue::try_from(format!("Bearer {t}"))
                .context("the auth token is not a valid header value")?,
        ),
        None => None,
    };
    loop {
        if stop.is_requested() && deadline.is_none() {
            deadline = Some(Instant::now() + opts.flush_timeout);
        }
        if let Some(d) = deadline
            && (queue.len() == 0 || Instant::now() >= d)
        {
            break;
        }
        let Some((last, batch)) = queue.batch(opts.batch) else {
            tokio::select! {
                () = queue.notify.notified() => {}
                () = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
            continue;
        };
        let pause = |backoff: &mut Backoff| {
            let d = backoff.next_delay();
            match deadline {
                Some(end) => d.min(end.saturating_duration_since(Instant::now())),
                None => d,
            }
        };
        let c = match &mut client {
            Some(c) => c,
            None => match endpoint.connect(Some(Duration::from_secs(10))).await {
                Ok(c) => client.insert(c),
                Err(e) => {
                    tracing::warn!(error = %format!("{e:#}"), queued = queue.len(), "reports: coordinator unreachable");
                    tokio::time::sleep(pause(&mut backoff)).await;
                    continue;
                }
            },
        };
        let n = batch.len();
        let mut req = tonic::Request::new(pb::ReportEpisodesRequest {
            episodes: batch.iter().map(|s| to_pb(s, incarnation)).collect(),
        });
        if let Some(v) = &auth {
            req.metadata_mut().insert("authorization", v.clone());
        }
        match c.report_episodes(req).await {
            Ok(resp) => {
                let r = resp.into_inner();
                queue.ack(last, true);
                backoff.reset();
                fresh = false;
                tracing::debug!(
                    episodes = n,
                    accepted = r.accepted,
                    duplicates = r.duplicates,
                    lambda = r.lambda,
                    version = r.version,
                    "reported"
                );
            }
            Err(s) => match s.code() {
                tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => {
                    bail!(
                        "the coordinator refused this actor's reports: {}",
                        s.message()
                    );
                }
                tonic::Code::OutOfRange | tonic::Code::FailedPrecondition => {
                    // Ids out of this incarnation's window (a gap left by dropped reports)
                    // or a retired incarnation: nothing of the batch was counted, so it is
                    // safe to resend it under a new incarnation — once.
                    queue.lock().renewed += 1;
                    if fresh {
                        tracing::error!(
                            episodes = n,
                            reason = s.message(),
                            "coordinator refused a batch under a new incarnation too; dropped"
                        );
                        queue.ack(last, false);
                    } else {
                        let old = incarnation;
                        incarnation = fairgne_proto::client::new_incarnation();
                        fresh = true;
                        tracing::warn!(
                            old,
                            incarnation,
                            reason = s.message(),
                            "coordinator refused the incarnation's ids; resending under a new incarnation"
                        );
                    }
                }
                tonic::Code::InvalidArgument => {
                    // Retrying an invalid batch would block every later one.
                    tracing::error!(
                        episodes = n,
                        reason = s.message(),
                        "coordinator refused a batch; dropped"
                    );
                    queue.ack(last, false);
                }
                code => {
                    tracing::warn!(
                        ?code,
                        reason = s.message(),
                        queued = queue.len(),
                        "report failed; retrying"
                    );
                    client = None;
                    tokio::time::sleep(pause(&mut backoff)).await;
                }
            },
        }
    }
    let left = queue.len();
    if left > 0 {
        tracing::warn!(left, "episode summaries not delivered before shutdown");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(id: u64) -> EpisodeSummary {
        EpisodeSummary {
            actor_id: "actor-1".into(),
            episode_id: id,
            disc_f_active: 0.5,
            disc_active: 1.0,
            final_jfi: 0.5,
            success: false,
            ret: -1.0,
            length: 3,
            lambda_version: 0,
        }
    }

    #[test]
    fn queue_drops_the_oldest_when_full_and_acks_by_sequence() {
        let q = ReportQueue::new(3);
        for id in 0..5 {
            q.push(summary(id));
        }
        // 0 and 1 were dropped.
        let (last, batch) = q.batch(2).unwrap();
        assert_eq!(
            batch.iter().map(|s| s.episode_id).collect::<Vec<_>>(),
            [2, 3]
        );
        assert_eq!(last, 3);
        // Two more arrive while the batch is in flight: 2 and 3 fall out as the oldest.
        q.push(summary(5));
        q.push(summary(6));
        q.ack(last, true);
        let (_, rest) = q.batch(10).unwrap();
        assert_eq!(
            rest.iter().map(|s| s.episode_id).collect::<Vec<_>>(),
            [4, 5, 6]
        );
        assert_eq!(q.counts(), (0, 4, 0));
        let (last, _) = q.batch(10).unwrap();
        q.ack(last, false);
        assert_eq!(q.len(), 0);
        assert_eq!(q.counts(), (0, 4, 3));
        assert!(q.batch(1).is_none());
    }

    #[test]
    fn invalid_summaries_are_refused_before_queueing() {
        let q = ReportQueue::new(8);
        let mut bad = summary(1);
        bad.final_jfi = f64::NAN;
        q.push(bad);
        assert_eq!(q.len(), 0);
        assert_eq!(q.counts(), (0, 0, 1));
    }

    #[test]
    fn backoff_doubles_within_jitter_and_caps() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_secs(1), 3);
        let ms: Vec<u128> = (0..6).map(|_| b.next_delay().as_millis()).collect();
        // Attempt n waits in [d/2, d], d = min(1 s, 100 ms · 2^n).
        for (n, &m) in ms.iter().enumerate() {
            let d = (100u128 << n).min(1000);
            assert!(
                m >= d / 2 && m <= d,
                "attempt {n}: {m} ms not in [{}, {d}]",
                d / 2
            );
        }
        b.reset();
        assert!(b.next_delay() <= Duration::from_millis(100));
    }

    #[test]
    fn lambda_updates_out_of_range_are_ignored() {
        let ok = pb::LambdaUpdate {
            lambda: 0.5,
            version: 3,
            tau: 0.85,
            gamma: 0.99,
            updates: 3,
        };
        assert_eq!(
            LambdaState::from_update(&ok),
            Some(LambdaState {
                lambda: 0.5,
                version: 3,
                tau: 0.85,
                gamma: 0.99
            })
        );
        for bad in [
            pb::LambdaUpdate {
                lambda: f64::NAN,
                ..ok
            },
            pb::LambdaUpdate { lambda: -1.0, ..ok },
            pb::LambdaUpdate { gamma: 0.0, ..ok },
            pb::LambdaUpdate { gamma: 1.5, ..ok },
        ] {
            assert_eq!(LambdaState::from_update(&bad), None);
        }
    }

    #[test]
    fn endpoints_read_urls_and_address_files() {
        assert_eq!(
            Endpoint::Url("127.0.0.1:5".into()).url().unwrap(),
            "http://127.0.0.1:5"
        );
        assert_eq!(
            Endpoint::Url("http://h:1".into()).url().unwrap(),
            "http://h:1"
        );
        let p = std::env::temp_dir().join(format!("fairgne-actor-addr-{}", std::process::id()));
        std::fs::write(&p, "127.0.0.1:7000\n").unwrap();
        assert_eq!(
            Endpoint::AddrFile(p.clone()).url().unwrap(),
            "http://127.0.0.1:7000"
        );
        std::fs::write(&p, "").unwrap();
        assert!(Endpoint::AddrFile(p).url().is_err());
    }
}
