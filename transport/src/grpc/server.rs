//! The learner's side of the stream: the `LearnerStream` service, one holder per actor id, the
//! books of each stream, and what it hands the training thread (`RemoteIntake`).

use std::collections::HashSet;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use fairgne_core::shutdown::Shutdown;
use fairgne_proto::auth::{Presented, check_bearer};
use fairgne_proto::listener::{self, ConnLimits, ConnStats};
use fairgne_proto::v1::learner_stream_server::{LearnerStream, LearnerStreamServer};
use fairgne_proto::v1::{RawPolicy, RawTransitions, StreamEnd, WatchPolicyRequest};
use tokio::sync::{mpsc, watch};
use tonic::{Request, Response, Status, Streaming};

use crate::claims::{Claims, StreamClaim};
use crate::shm::MAX_BATCH;
use crate::wire::{Dims, PolicyHeader, Transition, WireError};

use super::*;

/// TLS of the learner's stream: its certificate chain and key (PEM), and, for mutual TLS,
/// the CA whose certificates clients must present.
#[derive(Debug, Clone)]
pub struct ServerTls {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
    pub client_ca_pem: Option<Vec<u8>>,
}

/// Who may use the learner's stream: TLS (else plaintext) and a bearer token (else anyone
/// who reaches it).
#[derive(Debug, Clone, Default)]
pub struct ServerSecurity {
    pub tls: Option<ServerTls>,
    pub token: Option<String>,
}

/// What the server hands the learner's training thread.
#[derive(Debug)]
pub enum RemoteEvent {
    /// A stream of `actor_id` began (its first message arrived).
    Opened { actor_id: u32 },
    /// Valid transitions of one remote actor, in the order it sent them.
    Transitions {
        actor_id: u32,
        msgs: Vec<Transition>,
    },
    /// The stream of `actor_id` ended; `open` are its episodes that had started and not
    /// closed on that stream (discard them).
    Ended {
        actor_id: u32,
        open: Vec<u64>,
        why: String,
    },
}

/// The server's counters (read by the learner's metrics).
#[derive(Debug, Default)]
pub struct RemoteStats {
    /// Transition streams open now.
    pub streams_open: AtomicU64,
    pub streams_total: AtomicU64,
    /// Streams ended with INVALID_ARGUMENT (not a fairgne actor's stream).
    pub streams_refused: AtomicU64,
    pub transitions_valid: AtomicU64,
    pub transitions_invalid: AtomicU64,
    /// Valid step messages (env steps) received.
    pub env_steps: AtomicU64,
    /// Policy watchers connected now.
    pub watchers: AtomicU64,
    /// Calls refused for a missing or wrong bearer token.
    pub unauthenticated: AtomicU64,
    /// Streams refused because another live holder has their actor id (ALREADY_EXISTS).
    pub streams_claim_refused: AtomicU64,
    /// Streams ended because a newer stream of the same actor incarnation took over.
    pub streams_superseded: AtomicU64,
    /// Valid transitions whose connection died before they reached the training thread
    /// (received, never forwarded: their episodes end discarded as the stream's open ones).
    pub transitions_lost_in_flight: AtomicU64,
    /// Messages refused for being larger than the server decodes.
    pub messages_oversized: AtomicU64,
    /// The accept loop's connection counts.
    pub connections: Arc<ConnStats>,
}

/// The learner's end of the network transport, held by its training thread.
pub struct RemoteIntake {
    pub events: mpsc::Receiver<RemoteEvent>,
    policy: watch::Sender<Option<Arc<RawPolicy>>>,
    pub stats: Arc<RemoteStats>,
    /// Who holds each actor id; the training thread holds its shared-memory actors' here.
    pub claims: Arc<Claims>,
    pub bound: SocketAddr,
}

impl RemoteIntake {
    /// Offers new weights to every watcher (each gets the newest when it is ready).
    pub fn publish(&self, header: &PolicyHeader, params: &[f32]) {
        self.policy
            .send_replace(Some(Arc::new(policy_message(header, params))));
    }
}

#[derive(Clone)]
pub(crate) struct Service {
    pub(super) token: Option<Arc<str>>,
    pub(super) dims: Dims,
    pub(super) events: mpsc::Sender<RemoteEvent>,
    pub(super) policy: watch::Receiver<Option<Arc<RawPolicy>>>,
    pub(super) stats: Arc<RemoteStats>,
    pub(super) claims: Arc<Claims>,
}

/// What one transition stream saw.
#[derive(Default)]
pub(crate) struct StreamState {
    /// The actor id and incarnation the stream holds (from its first message).
    pub(super) claim: Option<(StreamClaim, u64)>,
    /// Episodes whose start reached the training thread and whose end did not.
    pub(super) open: HashSet<u64>,
    pub(super) received: u64,
    pub(super) invalid: u64,
    /// Valid transitions being handed to the training thread right now (an await the
    /// connection's death can cancel).
    pub(super) in_flight: u64,
}

impl Service {
    pub(super) fn authorize<T>(&self, req: &Request<T>) -> Result<(), Status> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        if check_bearer(req.metadata(), token) == Presented::Valid {
            return Ok(());
        }
        self.stats.unauthenticated.fetch_add(1, Ordering::Relaxed);
        Err(Status::unauthenticated("missing or wrong bearer token"))
    }

    /// Checks and forwards one message of a stream; `Err` ends the stream.
    pub(super) async fn take(&self, m: RawTransitions, st: &mut StreamState) -> Result<(), Status> {
        self.check_claim(&m, st).await?;
        let Some(msgs) = decode_transitions(&m.transitions) else {
            return Err(Status::invalid_argument(format!(
                "{} bytes of transitions: not a whole number of {TRANSITION_BYTES}-byte \
                 transitions, or more than {MAX_BATCH}",
                m.transitions.len()
            )));
        };
        let valid = self.validate(msgs, m.actor_id, st)?;
        if valid.is_empty() {
            return Ok(());
        }
        // Counted, and its episodes' starts and ends recorded, only once the training
        // thread has them: a send the dropped connection cancels sent nothing, and the
        // guard counts it as lost with the stream.
        st.in_flight = valid.len() as u64;
        let forwarded: Vec<(bool, bool, u64)> = valid
            .iter()
            .map(|t| (t.is_first(), t.is_last(), t.episode_id))
            .collect();
        self.events
            .send(RemoteEvent::Transitions {
                actor_id: m.actor_id,
                msgs: valid,
            })
            .await
            .map_err(|_| Status::unavailable("the learner is stopping"))?;
        st.in_flight = 0;
        for (first, last, episode) in forwarded {
            if first {
                st.open.insert(episode);
            }
            if last {
                st.open.remove(&episode);
            } else {
                self.stats.env_steps.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    /// The first message claims the actor id for the stream's incarnation; later ones must
    /// carry the same id and incarnation.
    pub(super) async fn check_claim(
        &self,
        m: &RawTransitions,
        st: &mut StreamState,
    ) -> Result<(), Status> {
        if let Some((c, incarnation)) = &st.claim {
            if c.actor_id != m.actor_id || *incarnation != m.incarnation {
                return Err(Status::invalid_argument(format!(
                    "a stream carries one actor incarnation's transitions: it began as actor {} \
                     (incarnation {incarnation}), now actor {} (incarnation {})",
                    c.actor_id, m.actor_id, m.incarnation
                )));
            }
            return Ok(());
        }
        let claim = self
            .claims
            .claim_stream(m.actor_id, m.incarnation)
            .map_err(|e| {
                self.stats
                    .streams_claim_refused
                    .fetch_add(1, Ordering::Relaxed);
                Status::already_exists(e.to_string())
            })?;
        if claim.took_over {
            tracing::info!(
                actor = m.actor_id,
                incarnation = m.incarnation,
                "a new stream of the same actor incarnation took over its id"
            );
        }
        st.claim = Some((claim, m.incarnation));
        self.events
            .send(RemoteEvent::Opened {
                actor_id: m.actor_id,
            })
            .await
            .map_err(|_| Status::unavailable("the learner is stopping"))
    }

    /// The valid transitions of a message (invalid ones are dropped and counted); `Err`
    /// for what cannot be this actor's stream.
    pub(super) fn validate(
        &self,
        msgs: Vec<Transition>,
        actor_id: u32,
        st: &mut StreamState,
    ) -> Result<Vec<Transition>, Status> {
        let mut valid = Vec::with_capacity(msgs.len());
        for t in msgs {
            st.received += 1;
            match t.validate(self.dims) {
                Ok(()) if t.actor_id == actor_id => valid.push(t),
                Err(e @ (WireError::DimsMismatch { .. } | WireError::SchemaVersion { .. })) => {
                    return Err(Status::invalid_argument(e.to_string()));
                }
                Ok(()) => {
                    return Err(Status::invalid_argument(format!(
                        "a transition of actor {} on actor {actor_id}'s stream",
                        t.actor_id
                    )));
                }
                Err(_) => {
                    st.invalid += 1;
                    self.stats
                        .transitions_invalid
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        self.stats
            .transitions_valid
            .fetch_add(valid.len() as u64, Ordering::Relaxed);
        Ok(valid)
    }
}

/// Counts a transition stream open while it lives, and when it goes (returned, failed, or
/// dropped with its connection) hands the learner the stream's end with the episodes it
/// left open, after everything the stream forwarded; only then is the actor id free again,
/// so a new holder's episodes never queue before the old one's end.
pub(crate) struct StreamGuard {
    pub(super) events: mpsc::Sender<RemoteEvent>,
    pub(super) stats: Arc<RemoteStats>,
    pub(super) claims: Arc<Claims>,
    pub(super) st: StreamState,
    pub(super) why: String,
}

impl StreamGuard {
    pub(super) fn new(svc: &Service) -> Self {
        svc.stats.streams_open.fetch_add(1, Ordering::Relaxed);
        svc.stats.streams_total.fetch_add(1, Ordering::Relaxed);
        Self {
            events: svc.events.clone(),
            stats: svc.stats.clone(),
            claims: svc.claims.clone(),
            st: StreamState::default(),
            why: "connection lost".to_string(),
        }
    }

    /// Completes when a newer stream of the same incarnation took the actor id over.
    pub(super) async fn superseded(&self) {
        match &self.st.claim {
            Some((c, _)) => c.superseded.notified().await,
            None => std::future::pending().await,
        }
    }
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.stats.streams_open.fetch_sub(1, Ordering::Relaxed);
        self.stats
            .transitions_lost_in_flight
            .fetch_add(self.st.in_flight, Ordering::Relaxed);
        let Some((claim, _)) = self.st.claim.take() else {
            return;
        };
        let event = RemoteEvent::Ended {
            actor_id: claim.actor_id,
            open: self.st.open.drain().collect(),
            why: std::mem::take(&mut self.why),
        };
        // Every send of this stream has completed (a cancelled one sent nothing), so the
        // end queues behind all of them.
        let (events, claims) = (self.events.clone(), self.claims.clone());
        match tokio::runtime::Handle::try_current() {
            Ok(rt) => {
                rt.spawn(async move {
                    let _ = events.send(event).await;
                    claims.release_stream(&claim);
                });
            }
            Err(_) => claims.release_stream(&claim),
        }
    }
}

pub(crate) type PolicyStream =
    Pin<Box<dyn tokio_stream::Stream<Item = Result<RawPolicy, Status>> + Send>>;

#[tonic::async_trait]
impl LearnerStream for Service {
    async fn stream_transitions(
        &self,
        request: Request<Streaming<RawTransitions>>,
    ) -> Result<Response<StreamEnd>, Status> {
        self.authorize(&request)?;
        let mut stream = request.into_inner();
        // The server drops this future when the connection goes (a killed actor): the
        // guard tells the learner then too.
        let mut guard = StreamGuard::new(self);
        let outcome = loop {
            let next = tokio::select! {
                m = stream.message() => m,
                () = guard.superseded() => {
                    self.stats.streams_superseded.fetch_add(1, Ordering::Relaxed);
                    break Err(Status::aborted(
                        "a newer stream of this actor incarnation took its id over",
                    ));
                }
            };
            match next {
                Ok(Some(m)) => {
                    if let Err(e) = self.take(m, &mut guard.st).await {
                        if e.code() == tonic::Code::InvalidArgument {
                            self.stats.streams_refused.fetch_add(1, Ordering::Relaxed);
                        }
                        break Err(e);
                    }
                }
                Ok(None) => break Ok(()),
                Err(e) => {
                    // tonic's decoder refuses a message over the size limit with OUT_OF_RANGE.
                    if e.code() == tonic::Code::OutOfRange {
                        self.stats
                            .messages_oversized
                            .fetch_add(1, Ordering::Relaxed);
                    }
                    break Err(e);
                }
            }
        };
        guard.why = match &outcome {
            Ok(()) => "stream closed".to_string(),
            Err(e) => format!("stream ended: {}", e.message()),
        };
        let (received, invalid) = (guard.st.received, guard.st.invalid);
        drop(guard);
        outcome.map(|()| Response::new(StreamEnd { received, invalid }))
    }

    type WatchPolicyStream = PolicyStream;

    async fn watch_policy(
        &self,
        request: Request<WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        self.authorize(&request)?;
        let mut rx = self.policy.clone();
        let stats = self.stats.clone();
        // One message in flight: a watcher that is slower than the versions skips to the
        // newest (the watch keeps only that one).
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            stats.watchers.fetch_add(1, Ordering::Relaxed);
            loop {
                let newest = rx.borrow_and_update().clone();
                if let Some(p) = newest
                    && tx.send(Ok(RawPolicy::clone(&p))).await.is_err()
                {
                    break;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { break },
                    () = tx.closed() => break,
                }
            }
            stats.watchers.fetch_sub(1, Ordering::Relaxed);
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out),
        )))
    }
}

/// HTTP/2 flow-control windows of the learner's server (see `serve`).
pub(crate) const STREAM_WINDOW: u32 = 128 << 10;

/// Most concurrent HTTP/2 streams one connection may open (an actor uses two: its
/// transitions and its policy watch). tonic's default is no limit: 2000 streams on one
/// connection were accepted (issue #25). The coordinator's `--max-streams` default.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

pub(crate) const CONNECTION_WINDOW: u32 = 4 << 20;

/// Transition batches (rounds) the server holds for the training thread, all remote actors
/// together: a small queue, like the 64-sample shared-memory buffer, keeps the episodes
/// trained on close to the newest weights (256 gave 3× the policy lag of shared memory).
pub(crate) const EVENT_QUEUE: usize = 32;

/// The learner's server limits: the accept loop's (connections, handshake and idle
/// timeouts, keepalive) and HTTP/2 streams per connection; each a `fairgne-learner` flag.
#[derive(Debug, Clone, Copy)]
pub struct ServerLimits {
    pub conn: ConnLimits,
    pub max_streams: u32,
}

impl Default for ServerLimits {
    fn default() -> Self {
        Self {
            conn: ConnLimits::DEFAULT,
            max_streams: MAX_STREAMS_PER_CONNECTION,
        }
    }
}

/// Binds `addr` and serves the learner's stream on a thread of its own until `stop`;
/// returns the training thread's end of it.
pub fn serve(
    addr: SocketAddr,
    dims: Dims,
    security: ServerSecurity,
    limits: ServerLimits,
    stop: Shutdown,
) -> Result<RemoteIntake, GrpcError> {
    let (events_tx, events) = mpsc::channel(EVENT_QUEUE);
    let (policy, policy_rx) = watch::channel(None);
    let stats = Arc::new(RemoteStats::default());
    let claims = Arc::new(Claims::default());
    let service = Service {
        token: security.token.map(Arc::from),
        dims,
        events: events_tx,
        policy: policy_rx,
        stats: stats.clone(),
        claims: claims.clone(),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("fairgne-grpc")
        .enable_all()
        .build()
        .map_err(|e| GrpcError::Setup(format!("runtime: {e}")))?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(addr))
        .map_err(|e| GrpcError::Setup(format!("binding {addr}: {e}")))?;
    let bound = listener
        .local_addr()
        .map_err(|e| GrpcError::Setup(format!("{e}")))?;
    // Flow control is the backpressure: a stream may have STREAM_WINDOW bytes in flight
    // (about 70 transitions, the 64 samples a shared-memory actor may have buffered), not
    // hyper's default megabyte, which let remote actors run episodes ahead (twice the
    // policy lag of shared memory). The pings keep a quiet policy watcher's connection
    // reading (it answers them), so the idle timeout cuts only silent or dead peers.
    let keepalive = limits.conn.tcp_keepalive;
    let mut server = tonic::transport::Server::builder()
        .max_concurrent_streams(Some(limits.max_streams))
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .http2_max_pending_accept_reset_streams(Some(64))
        .http2_keepalive_interval(Some(keepalive))
        .http2_keepalive_timeout(Some(keepalive));
    if let Some(t) = security.tls {
        let cfg = fairgne_proto::auth::server_tls(t.cert_pem, t.key_pem, t.client_ca_pem);
        server = server
            .tls_config(cfg)
            .map_err(|e| GrpcError::Setup(format!("TLS: {e}")))?;
    }
    let conns = stats.connections.clone();
    std::thread::Builder::new()
        .name("fairgne-grpc".into())
        .spawn(move || {
            rt.block_on(async move {
                let incoming = listener::incoming(listener, limits.conn, conns, stop.clone());
                let result = server
                    .add_service(LearnerStreamServer::new(service))
                    .serve_with_incoming_shutdown(incoming, stop.requested())
                    .await;
                if let Err(e) = result {
                    tracing::error!(error = %e, "the learner's gRPC server failed");
                }
            });
        })
        .map_err(|e| GrpcError::Setup(format!("spawning the server thread: {e}")))?;
    Ok(RemoteIntake {
        events,
        policy,
        stats,
        claims,
        bound,
    })
}
