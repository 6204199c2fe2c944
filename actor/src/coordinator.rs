//! The actor's side of the dual coordinator (tokio tasks on `fairgne_proto::client`): the
//! newest λ from `WatchLambda` into a watch channel, and episode summaries queued (bounded)
//! while the coordinator is away, then delivered in batches with retries. Retries are safe:
//! the coordinator counts each (actor id, incarnation, episode id) once.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fairgne_core::dual::EpisodeSummary;
use fairgne_core::shutdown::Shutdown;
pub use fairgne_proto::client::{Endpoint, Lambda as LambdaState};
use fairgne_proto::client::{ReportClient, Sent, Unauthorized, Watched};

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

/// Keeps `tx` at the coordinator's newest λ until `stop` (`None` while it is away is not
/// sent: the rollout keeps acting with the last value it had).
pub async fn watch_lambda(
    endpoint: Endpoint,
    tx: tokio::sync::watch::Sender<Option<LambdaState>>,
    stop: Shutdown,
    seed: u64,
) {
    let mut connected_once = false;
    fairgne_proto::client::watch_lambda(endpoint, stop, seed, |w| match w {
        Watched::Value(l) => {
            if !connected_once {
                tracing::info!(lambda = l.lambda, version = l.version, "λ stream connected");
                connected_once = true;
            }
            tracing::debug!(lambda = l.lambda, version = l.version, "λ");
            tx.send_replace(Some(l));
        }
        Watched::Lost => {}
    })
    .await;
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
    stop: Shutdown,
    seed: u64,
) -> anyhow::Result<()> {
    let mut backoff = fairgne_proto::client::backoff(seed);
    let mut client = ReportClient::new(endpoint, opts.token.as_deref(), opts.incarnation)
        .map_err(anyhow::Error::msg)?;
    let mut deadline: Option<Instant> = None;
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
                () = stop.requested(), if deadline.is_none() => {}
            }
            continue;
        };
        let sent =
            client
                .send(&batch, Duration::from_secs(10))
                .await
                .map_err(|Unauthorized(why)| {
                    anyhow::anyhow!("the coordinator refused this actor's reports: {why}")
                })?;
        match sent {
            Sent::Delivered(r) => {
                queue.ack(last, true);
                backoff.reset();
                tracing::debug!(
                    episodes = batch.len(),
                    accepted = r.accepted,
                    duplicates = r.duplicates,
                    lambda = r.lambda,
                    version = r.version,
                    "reported"
                );
            }
            Sent::Dropped(why) => {
                tracing::error!(episodes = batch.len(), reason = %why, "coordinator refused a batch; dropped");
                queue.ack(last, false);
            }
            Sent::Resend => queue.lock().renewed += 1,
            Sent::Retry(why) => {
                let mut wait = backoff.next_delay();
                if let Some(end) = deadline {
                    wait = wait.min(end.saturating_duration_since(Instant::now()));
                }
                tracing::warn!(reason = %why, queued = queue.len(), retry_in_ms = wait.as_millis() as u64, "report failed; retrying");
                tokio::select! {
                    () = tokio::time::sleep(wait) => {}
                    () = stop.requested(), if deadline.is_none() => {}
                }
            }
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
}
