//! The learner's counters and their page for the shared `/metrics` endpoint
//! (`fairgne_service::metrics`).

use fairgne_core::shutdown::Shutdown;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use anyhow::Context as _;
use fairgne_service::metrics::{Page, Render};

use super::assemble::Discard;

/// Everything the endpoint shows; the training loop overwrites it as it goes.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub t_env: u64,
    pub t_max: u64,
    pub episodes: u64,
    /// Complete episodes assembled from the stream (trained, queued, or dropped at t_max).
    pub episodes_assembled: u64,
    pub updates: u64,
    /// Updates (QMIX) or PPO steps skipped for a non-finite loss or gradient.
    pub updates_skipped: u64,
    /// Publications refused because the weights were not finite.
    pub publications_refused: u64,
    pub evals: u64,
    pub policy_version: u64,
    pub policy_publications: u64,
    /// Subscribers the last publication reached.
    pub policy_subscribers: u64,
    pub lambda: f64,
    pub lambda_version: u64,
    pub tau: f64,
    pub transitions_received: u64,
    pub transition_samples: u64,
    pub transitions_valid: u64,
    pub transitions_invalid: u64,
    pub handshakes_accepted: u64,
    pub handshakes_refused: u64,
    pub orphan_messages: u64,
    pub discarded: [u64; Discard::ALL.len()],
    pub open_episodes: u64,
    pub queued_episodes: u64,
    pub dead_actors: u64,
    pub coordinator_connected: bool,
    pub coordinator_reconnects: u64,
    /// Seconds spent per activity of the training thread.
    pub secs_update: f64,
    pub secs_eval: f64,
    pub secs_poll: f64,
    pub secs_report: f64,
    pub secs_checkpoint: f64,
    pub secs_publish: f64,
    pub secs_idle: f64,
    /// Sum over trained episodes of (current policy seq − the seq they were played with).
    pub policy_lag_sum: u64,
    /// MAPPO/IPPO: trained episodes by how many updates old their weights were (0, 1, 2,
    /// 3 or more).
    pub update_lag: [u64; UPDATE_LAG_BUCKETS],
    /// MAPPO/IPPO: episodes dropped as older than `ppo.max_policy_lag` updates.
    pub episodes_stale: u64,
    /// Valid step messages received over shared memory; actor nodes alive at the last look.
    pub shm_env_steps: u64,
    pub shm_actors: u64,
    /// The network transport (`--grpc-addr`): streams, transitions, env steps, watchers.
    pub grpc_streams_open: u64,
    pub grpc_streams_total: u64,
    pub grpc_streams_refused: u64,
    pub grpc_unauthenticated: u64,
    pub grpc_transitions_valid: u64,
    pub grpc_transitions_invalid: u64,
    pub grpc_env_steps: u64,
    pub grpc_watchers: u64,
    pub grpc_streams_claim_refused: u64,
    pub grpc_streams_superseded: u64,
    pub grpc_transitions_lost_in_flight: u64,
    pub grpc_messages_oversized: u64,
    /// The accept loop's connections by outcome (`ConnStats::outcomes`), and open now.
    pub grpc_connections: [(&'static str, f64); 5],
    pub grpc_connections_open: u64,
    /// Shared-memory messages dropped because a network stream holds their actor id.
    pub shm_transitions_spoken_for: u64,
    /// Publish → first episode with those weights seen by the learner, seconds (recent).
    pub policy_use_p50: f64,
    pub policy_use_p99: f64,
    pub lambda_lag_sum: u64,
    /// The last evaluation: every numeric field of its `metrics.jsonl` line, by name
    /// (`fairgne_learner::tensorboard::eval_fields`, the table TensorBoard reads too).
    pub last_eval: Vec<(String, f64)>,
    pub wall_s: f64,
    pub done: bool,
}

/// Buckets of [`Stats::update_lag`]; the last holds every lag from its index up.
pub const UPDATE_LAG_BUCKETS: usize = 4;

pub type Shared = Arc<Mutex<Stats>>;

pub fn render(s: &Stats) -> String {
    let mut page = Page::new("fairgne_learner_");
    progress(&mut page, s);
    shaping(&mut page, s);
    intake(&mut page, s);
    link_and_time(&mut page, s);
    lags_and_state(&mut page, s);
    run_state(&mut page, s);
    grpc(&mut page, s);
    page.finish()
}

/// Training and publication progress: env steps, episodes, updates, evaluations, weights.
fn progress(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "t_env",
        "counter",
        "env steps of trained episodes",
        &one(s.t_env as f64),
    );
    metric(
        "t_max",
        "gauge",
        "env steps the run trains for",
        &one(s.t_max as f64),
    );
    metric(
        "episodes_total",
        "counter",
        "episodes trained on",
        &one(s.episodes as f64),
    );
    metric(
        "episodes_assembled_total",
        "counter",
        "complete episodes assembled from the stream",
        &one(s.episodes_assembled as f64),
    );
    metric(
        "policy_subscribers",
        "gauge",
        "policy subscribers the last publication reached",
        &one(s.policy_subscribers as f64),
    );
    metric(
        "policy_first_use_seconds",
        "gauge",
        "publish to the first transition played with those weights, over recent versions",
        &[
            ("{quantile=\"0.5\"}".into(), s.policy_use_p50),
            ("{quantile=\"0.99\"}".into(), s.policy_use_p99),
        ],
    );
    metric(
        "updates_total",
        "counter",
        "learner updates (QMIX: one per episode once the buffer holds a batch; PPO: one per batch)",
        &one(s.updates as f64),
    );
    metric(
        "updates_skipped_total",
        "counter",
        "updates (QMIX) or PPO steps skipped because their loss or gradient was not finite",
        &one(s.updates_skipped as f64),
    );
    metric(
        "policy_publications_refused_total",
        "counter",
        "publications refused because the weights were not finite (actors keep the last good ones)",
        &one(s.publications_refused as f64),
    );
    metric(
        "evals_total",
        "counter",
        "evaluations done",
        &one(s.evals as f64),
    );
    metric(
        "policy_version",
        "gauge",
        "version of the newest published weights",
        &one(s.policy_version as f64),
    );
    metric(
        "policy_publications_total",
        "counter",
        "weights published",
        &one(s.policy_publications as f64),
    );
}

/// λ and τ as the shaping uses them.
fn shaping(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "lambda",
        "gauge",
        "multiplier the shaping uses now",
        &one(s.lambda),
    );
    metric(
        "lambda_version",
        "gauge",
        "version of that multiplier",
        &one(s.lambda_version as f64),
    );
    metric(
        "tau",
        "gauge",
        "fairness threshold the shaping uses",
        &one(s.tau),
    );
}

/// What the shared-memory intake received, assembled and threw away.
fn intake(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "transitions_total",
        "counter",
        "transition messages received, by validation outcome",
        &[
            ("{outcome=\"valid\"}".into(), s.transitions_valid as f64),
            ("{outcome=\"invalid\"}".into(), s.transitions_invalid as f64),
        ],
    );
    metric(
        "transition_samples_total",
        "counter",
        "shared-memory samples received (an actor publishes each round of its environments as one)",
        &one(s.transition_samples as f64),
    );
    metric(
        "handshakes_total",
        "counter",
        "actor handshakes, by outcome",
        &[
            (
                "{outcome=\"accepted\"}".into(),
                s.handshakes_accepted as f64,
            ),
            ("{outcome=\"refused\"}".into(), s.handshakes_refused as f64),
        ],
    );
    metric(
        "orphan_messages_total",
        "counter",
        "valid messages of no open episode",
        &one(s.orphan_messages as f64),
    );
    let discarded: Vec<(String, f64)> = Discard::ALL
        .iter()
        .map(|d| {
            (
                format!("{{reason=\"{}\"}}", d.name()),
                s.discarded[*d as usize] as f64,
            )
        })
        .collect();
    metric(
        "episodes_discarded_total",
        "counter",
        "partial episodes thrown away, by reason",
        &discarded,
    );
    metric(
        "open_episodes",
        "gauge",
        "episodes being assembled",
        &one(s.open_episodes as f64),
    );
    metric(
        "queued_episodes",
        "gauge",
        "complete episodes waiting for an update",
        &one(s.queued_episodes as f64),
    );
    metric(
        "dead_actors_total",
        "counter",
        "actor nodes seen dead",
        &one(s.dead_actors as f64),
    );
}

/// The coordinator link and where the training thread's time goes.
fn link_and_time(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "coordinator_connected",
        "gauge",
        "1 while the lambda watch is connected",
        &one(if s.coordinator_connected { 1.0 } else { 0.0 }),
    );
    metric(
        "coordinator_reconnects_total",
        "counter",
        "lost coordinator connections",
        &one(s.coordinator_reconnects as f64),
    );
    metric(
        "busy_seconds_total",
        "counter",
        "training-thread time by activity",
        &[
            ("{activity=\"update\"}".into(), s.secs_update),
            ("{activity=\"eval\"}".into(), s.secs_eval),
            ("{activity=\"poll\"}".into(), s.secs_poll),
            ("{activity=\"report\"}".into(), s.secs_report),
            ("{activity=\"checkpoint\"}".into(), s.secs_checkpoint),
            ("{activity=\"publish\"}".into(), s.secs_publish),
            ("{activity=\"idle\"}".into(), s.secs_idle),
        ],
    );
}

/// Policy and λ lags and actors by transport.
fn lags_and_state(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "policy_lag_sum",
        "counter",
        "sum of policy lag (publications) of trained episodes",
        &one(s.policy_lag_sum as f64),
    );
    let lags: Vec<(String, f64)> = s
        .update_lag
        .iter()
        .enumerate()
        .map(|(lag, &n)| {
            let label = if lag + 1 == UPDATE_LAG_BUCKETS {
                format!("{lag}+")
            } else {
                lag.to_string()
            };
            (format!("{{lag=\"{label}\"}}"), n as f64)
        })
        .collect();
    metric(
        "episodes_by_update_lag_total",
        "counter",
        "MAPPO/IPPO: trained episodes by the age of their weights in updates",
        &lags,
    );
    metric(
        "episodes_stale_total",
        "counter",
        "MAPPO/IPPO: episodes dropped as older than ppo.max_policy_lag updates",
        &one(s.episodes_stale as f64),
    );
    metric(
        "env_steps_received_total",
        "counter",
        "valid step messages received, by transport",
        &[
            ("{transport=\"shm\"}".into(), s.shm_env_steps as f64),
            ("{transport=\"grpc\"}".into(), s.grpc_env_steps as f64),
        ],
    );
    metric(
        "actors",
        "gauge",
        "actors connected, by transport (shm: live actor nodes; grpc: open streams)",
        &[
            ("{transport=\"shm\"}".into(), s.shm_actors as f64),
            ("{transport=\"grpc\"}".into(), s.grpc_streams_open as f64),
        ],
    );
    metric(
        "lambda_lag_sum",
        "counter",
        "sum of lambda-version lag of trained episodes",
        &one(s.lambda_lag_sum as f64),
    );
}

/// The last evaluation and the run's state.
fn run_state(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "eval",
        "gauge",
        "last evaluation",
        &s.last_eval
            .iter()
            .map(|(field, x)| (format!("{{stat=\"{field}\"}}"), *x))
            .collect::<Vec<_>>(),
    );
    metric(
        "wall_seconds",
        "gauge",
        "wall time of the run",
        &one(s.wall_s),
    );
    metric(
        "done",
        "gauge",
        "1 once the run reached t_max",
        &one(if s.done { 1.0 } else { 0.0 }),
    );
}

/// `{outcome="…"}` samples from (outcome, count) pairs.
fn by_outcome(pairs: &[(&str, u64)]) -> Vec<(String, f64)> {
    pairs
        .iter()
        .map(|(o, v)| (format!("{{outcome=\"{o}\"}}"), *v as f64))
        .collect()
}

/// The network transport's part of the page (`--grpc-addr`): streams, transitions,
/// watchers, connections; and what the one-holder-per-actor-id rule refused.
fn grpc(page: &mut Page, s: &Stats) {
    let mut metric =
        |name: &str, kind, help, samples: &[(String, f64)]| page.metric(name, kind, help, samples);
    let one = |v: f64| [(String::new(), v)];
    metric(
        "grpc_streams_total",
        "counter",
        "remote actors' streams, by outcome (refused: INVALID_ARGUMENT; unauthenticated: no or a wrong bearer token; \
         claimed: ALREADY_EXISTS, another holder has the actor id; superseded: ended by a newer stream of the same incarnation)",
        &by_outcome(&[
            ("opened", s.grpc_streams_total),
            ("refused", s.grpc_streams_refused),
            ("unauthenticated", s.grpc_unauthenticated),
            ("claimed", s.grpc_streams_claim_refused),
            ("superseded", s.grpc_streams_superseded),
        ]),
    );
    metric(
        "grpc_transitions_total",
        "counter",
        "transitions received over gRPC, by outcome (valid, invalid; lost_in_flight: valid, but the connection died before they reached training)",
        &by_outcome(&[
            ("valid", s.grpc_transitions_valid),
            ("invalid", s.grpc_transitions_invalid),
            ("lost_in_flight", s.grpc_transitions_lost_in_flight),
        ]),
    );
    metric(
        "grpc_messages_oversized_total",
        "counter",
        "stream messages refused as larger than the server decodes",
        &one(s.grpc_messages_oversized as f64),
    );
    metric(
        "grpc_policy_watchers",
        "gauge",
        "remote actors watching the weights",
        &one(s.grpc_watchers as f64),
    );
    let conns: Vec<(String, f64)> = s
        .grpc_connections
        .iter()
        .map(|(l, v)| ((*l).into(), *v))
        .collect();
    metric(
        "grpc_connections_total",
        "counter",
        "TCP connections by outcome (accepted, or closed: refused at a limit, evicted in the handshake, timed out)",
        &conns,
    );
    metric(
        "grpc_connections_open",
        "gauge",
        "TCP connections open now",
        &one(s.grpc_connections_open as f64),
    );
    metric(
        "shm_transitions_spoken_for_total",
        "counter",
        "shared-memory messages dropped because a network stream holds their actor id",
        &one(s.shm_transitions_spoken_for as f64),
    );
}

/// Binds `addr` and serves `render(stats)` until `stop` (the shared endpoint, on a thread
/// of its own); returns the bound address.
pub fn serve(addr: SocketAddr, stats: Shared, stop: Shutdown) -> anyhow::Result<SocketAddr> {
    // A copy, so the training thread never waits for a scrape's formatting.
    let render: Render = Arc::new(move || {
        let copy = stats.lock().unwrap_or_else(|e| e.into_inner()).clone();
        render(&copy)
    });
    fairgne_service::metrics::serve_on_thread(addr, render, stop)
        .with_context(|| format!("serving metrics on {addr}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_names_every_discard_reason_and_the_counters() {
        let mut s = Stats {
            t_env: 1234,
            lambda: 0.25,
            ..Stats::default()
        };
        s.discarded[Discard::ActorGone as usize] = 2;
        let text = render(&s);
        assert!(text.contains("fairgne_learner_t_env 1234\n"), "{text}");
        assert!(text.contains("fairgne_learner_lambda 0.25\n"));
        assert!(
            text.contains("fairgne_learner_episodes_discarded_total{reason=\"actor_gone\"} 2\n")
        );
        assert!(text.contains("fairgne_learner_episodes_discarded_total{reason=\"timeout\"} 0\n"));
        assert!(text.contains("# TYPE fairgne_learner_updates_total counter\n"));
        assert!(text.contains("fairgne_learner_episodes_assembled_total 0\n"));
        assert!(text.contains("fairgne_learner_episodes_by_update_lag_total{lag=\"3+\"} 0\n"));
        assert!(text.contains("fairgne_learner_episodes_stale_total 0\n"));
    }
}
