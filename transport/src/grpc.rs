//! The network transport, for actors on other hosts: the learner serves
//! `fairgne.v1.LearnerStream` (`proto/fairgne/v1/learner.proto`) beside its shared memory,
//! and a remote actor streams its transitions to it and watches its weights over gRPC.
//!
//! What travels is what travels over shared memory — whole [`Transition`] structs, and a
//! [`PolicyHeader`] with the flat agent parameters, as little-endian bytes — and it is
//! checked by the same code ([`Transition::validate`], [`validate_policy`]). A remote
//! actor's episodes are assembled by the learner exactly as a local actor's; when its stream
//! ends (the actor stopped, was killed, or the connection broke) the episodes it had open are
//! discarded, never trained on in part.
//!
//! Threads: the learner's server runs on a runtime thread of its own and hands what it
//! received to the training thread through a bounded channel (a full channel holds the
//! stream back, and HTTP/2 flow control holds the actor: the same backpressure as a full
//! shared-memory buffer). An actor's client owns a small runtime that the rollout thread
//! blocks on.

use std::collections::HashSet;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fairgne_core::backoff::Backoff;
use fairgne_core::shutdown::Shutdown;
use fairgne_proto::auth::{Presented, check_bearer};
use fairgne_proto::listener::{self, ConnLimits, ConnStats};
use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
use fairgne_proto::v1::learner_stream_server::{LearnerStream, LearnerStreamServer};
use fairgne_proto::v1::{RawPolicy, RawTransitions, StreamEnd, WatchPolicyRequest};
use tokio::sync::{mpsc, watch};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Response, Status, Streaming};

use crate::claims::{Claims, StreamClaim};
use crate::shm::{MAX_BATCH, ReceivedPolicy};
use crate::wire::{Dims, PolicyHeader, Transition, WireError, validate_policy};

// The bytes on the wire are the structs' in-memory bytes.
const _: () = assert!(
    cfg!(target_endian = "little"),
    "the gRPC transport sends little-endian structs"
);

const TRANSITION_BYTES: usize = size_of::<Transition>();
const HEADER_BYTES: usize = size_of::<PolicyHeader>();
/// The largest weights message a client accepts (a 4096-wide network's parameters).
const MAX_POLICY_MESSAGE: usize = 256 << 20;

/// The bytes of `msgs`, back to back, as they lie in memory.
pub fn encode_transitions(msgs: &[Transition]) -> Vec<u8> {
    let mut out = vec![0u8; std::mem::size_of_val(msgs)];
    // SAFETY: `Transition` is `#[repr(C)]` integers and floats with no implicit padding
    // (`wire`'s `layout_is_fixed` test), so all its bytes are initialised.
    unsafe {
        std::ptr::copy_nonoverlapping(msgs.as_ptr().cast::<u8>(), out.as_mut_ptr(), out.len());
    }
    out
}

/// Transitions from bytes (any bit pattern is a valid `Transition`; whether it makes sense
/// is [`Transition::validate`]'s to say). `None` unless the length is a whole number of
/// transitions, at most [`MAX_BATCH`].
pub fn decode_transitions(bytes: &[u8]) -> Option<Vec<Transition>> {
    if !bytes.len().is_multiple_of(TRANSITION_BYTES) || bytes.len() / TRANSITION_BYTES > MAX_BATCH {
        return None;
    }
    let n = bytes.len() / TRANSITION_BYTES;
    let mut out: Vec<Transition> = Vec::with_capacity(n);
    // SAFETY: the destination has room for `n` transitions, every bit pattern is a valid
    // `Transition` (integers, floats and arrays of them), and all `n` are written before
    // the length is set.
    unsafe {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), out.as_mut_ptr().cast::<u8>(), bytes.len());
        out.set_len(n);
    }
    Some(out)
}

/// The weights message for `header` and `params`.
pub fn policy_message(header: &PolicyHeader, params: &[f32]) -> RawPolicy {
    let mut bytes = vec![0u8; HEADER_BYTES];
    // SAFETY: `PolicyHeader` is `#[repr(C)]` integers and floats with no implicit padding.
    unsafe {
        std::ptr::copy_nonoverlapping(
            std::ptr::from_ref(header).cast::<u8>(),
            bytes.as_mut_ptr(),
            HEADER_BYTES,
        );
    }
    RawPolicy {
        header: bytes,
        params: params.to_vec(),
    }
}

/// The header of a weights message; `None` unless it is exactly one header long.
pub fn decode_header(bytes: &[u8]) -> Option<PolicyHeader> {
    if bytes.len() != HEADER_BYTES {
        return None;
    }
    let mut h = PolicyHeader::default();
    // SAFETY: every bit pattern is a valid `PolicyHeader` (integers and floats).
    unsafe {
        std::ptr::copy_nonoverlapping(
            bytes.as_ptr(),
            std::ptr::from_mut(&mut h).cast::<u8>(),
            HEADER_BYTES,
        );
    }
    Some(h)
}

#[derive(Debug, thiserror::Error)]
pub enum GrpcError {
    #[error("gRPC transport: {0}")]
    Setup(String),
    #[error("stopped by a shutdown request")]
    Stopped,
    #[error("the learner refused this actor's stream: {0}")]
    Refused(String),
}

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

/// TLS of a remote actor: the CA that signed the learner's certificate, this actor's
/// certificate and key (PEM) for mutual TLS, and the name to check the learner's
/// certificate against (default: the address's host).
#[derive(Debug, Clone)]
pub struct ClientTls {
    pub ca_pem: Vec<u8>,
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    pub domain: Option<String>,
}

/// How a remote actor reaches the learner: address, TLS, bearer token.
#[derive(Debug, Clone)]
pub struct Remote {
    endpoint: Endpoint,
    token: Option<MetadataValue<Ascii>>,
}

impl Remote {
    /// `url`: `host:port`, `http://…` or (with `tls`) `https://…`.
    pub fn new(url: &str, tls: Option<ClientTls>, token: Option<&str>) -> Result<Self, GrpcError> {
        let scheme = if tls.is_some() { "https" } else { "http" };
        let url = if url.contains("://") {
            url.to_string()
        } else {
            format!("{scheme}://{url}")
        };
        let mut endpoint = Endpoint::from_shared(url.clone())
            .map_err(|e| GrpcError::Setup(format!("learner address {url}: {e}")))?
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(5));
        if let Some(t) = tls {
            let cfg = fairgne_proto::auth::client_tls(t.ca_pem, t.identity, t.domain);
            endpoint = endpoint
                .tls_config(cfg)
                .map_err(|e| GrpcError::Setup(format!("TLS for {url}: {e}")))?;
        }
        let token = token
            .map(|t| MetadataValue::try_from(format!("Bearer {t}")))
            .transpose()
            .map_err(|_| GrpcError::Setup("the bearer token is not ASCII text".into()))?;
        Ok(Self { endpoint, token })
    }

    fn request<T>(&self, msg: T) -> Request<T> {
        let mut req = Request::new(msg);
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        req
    }
}

// ---------------------------------------------------------------------------------------
// The learner's side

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
struct Service {
    token: Option<Arc<str>>,
    dims: Dims,
    events: mpsc::Sender<RemoteEvent>,
    policy: watch::Receiver<Option<Arc<RawPolicy>>>,
    stats: Arc<RemoteStats>,
    claims: Arc<Claims>,
}

/// What one transition stream saw.
#[derive(Default)]
struct StreamState {
    /// The actor id and incarnation the stream holds (from its first message).
    claim: Option<(StreamClaim, u64)>,
    /// Episodes whose start reached the training thread and whose end did not.
    open: HashSet<u64>,
    received: u64,
    invalid: u64,
    /// Valid transitions being handed to the training thread right now (an await the
    /// connection's death can cancel).
    in_flight: u64,
}

impl Service {
    fn authorize<T>(&self, req: &Request<T>) -> Result<(), Status> {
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
    async fn take(&self, m: RawTransitions, st: &mut StreamState) -> Result<(), Status> {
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
    async fn check_claim(&self, m: &RawTransitions, st: &mut StreamState) -> Result<(), Status> {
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
    fn validate(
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
struct StreamGuard {
    events: mpsc::Sender<RemoteEvent>,
    stats: Arc<RemoteStats>,
    claims: Arc<Claims>,
    st: StreamState,
    why: String,
}

impl StreamGuard {
    fn new(svc: &Service) -> Self {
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
    async fn superseded(&self) {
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

type PolicyStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<RawPolicy, Status>> + Send>>;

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
const STREAM_WINDOW: u32 = 128 << 10;
/// Most concurrent HTTP/2 streams one connection may open (an actor uses two: its
/// transitions and its policy watch). tonic's default is no limit: 2000 streams on one
/// connection were accepted (issue #25). The coordinator's `--max-streams` default.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;
const CONNECTION_WINDOW: u32 = 4 << 20;

/// Transition batches (rounds) the server holds for the training thread, all remote actors
/// together: a small queue, like the 64-sample shared-memory buffer, keeps the episodes
/// trained on close to the newest weights (256 gave 3× the policy lag of shared memory).
const EVENT_QUEUE: usize = 32;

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

// ---------------------------------------------------------------------------------------
// The actor's side

/// Reconnection delays of a remote actor.
const RETRY_BASE: Duration = Duration::from_millis(100);
const RETRY_MAX: Duration = Duration::from_secs(5);
/// Transition messages queued towards one stream before a send blocks.
const STREAM_QUEUE: usize = 4;

/// A remote actor's transition stream: [`TransitionSender::handshake`] (re)connects, with
/// backoff; [`TransitionSender::send_batch`] sends a round.
pub struct TransitionSender {
    rt: Arc<tokio::runtime::Runtime>,
    remote: Remote,
    actor_id: u32,
    incarnation: u64,
    stop: Shutdown,
    backoff: Backoff,
    /// Waits between streams refused because another holder has this actor id.
    claim_backoff: Backoff,
    claims_refused: u64,
    tx: Option<mpsc::Sender<RawTransitions>>,
    call: Option<tokio::task::JoinHandle<Result<StreamEnd, Status>>>,
    sent: u64,
    undelivered: u64,
}

/// The client runtime an actor's two gRPC links share.
pub fn client_runtime() -> Result<Arc<tokio::runtime::Runtime>, GrpcError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("fairgne-grpc-client")
        .enable_all()
        .build()
        .map(Arc::new)
        .map_err(|e| GrpcError::Setup(format!("runtime: {e}")))
}

impl TransitionSender {
    /// `incarnation`: this actor process's (`fairgne_proto::client::new_incarnation`), the
    /// same on every stream it opens, so a reconnect takes its id over from a stream the
    /// learner has not seen die yet.
    pub fn new(
        rt: Arc<tokio::runtime::Runtime>,
        remote: Remote,
        actor_id: u32,
        incarnation: u64,
        stop: Shutdown,
    ) -> Self {
        Self {
            rt,
            remote,
            actor_id,
            incarnation,
            stop,
            backoff: Backoff::new(RETRY_BASE, RETRY_MAX, u64::from(actor_id)),
            claim_backoff: Backoff::new(RETRY_BASE * 5, RETRY_MAX, incarnation),
            claims_refused: 0,
            tx: None,
            call: None,
            sent: 0,
            undelivered: 0,
        }
    }

    /// Connects (again) until it succeeds or `stop`; `on_wait` is called after every
    /// failed try.
    pub fn handshake(&mut self, mut on_wait: impl FnMut(u32, &str)) -> Result<(), GrpcError> {
        self.close();
        let mut tries = 0u32;
        loop {
            if self.stop.is_requested() {
                return Err(GrpcError::Stopped);
            }
            tries += 1;
            match self.rt.block_on(self.remote.endpoint.connect()) {
                Ok(channel) => {
                    self.open_stream(channel);
                    self.backoff.reset();
                    return Ok(());
                }
                Err(e) => {
                    on_wait(tries, &e.to_string());
                    if self.stop.sleep(self.backoff.next_delay()) {
                        return Err(GrpcError::Stopped);
                    }
                }
            }
        }
    }

    fn open_stream(&mut self, channel: Channel) {
        let (tx, rx) = mpsc::channel(STREAM_QUEUE);
        let mut client = LearnerStreamClient::new(channel);
        let req = self
            .remote
            .request(tokio_stream::wrappers::ReceiverStream::new(rx));
        let call = self.rt.spawn(async move {
            client
                .stream_transitions(req)
                .await
                .map(Response::into_inner)
        });
        self.tx = Some(tx);
        self.call = Some(call);
    }

    /// Sends `msgs` as one message; `Some(1)` when it went out, `Some(0)` when no stream is
    /// up (the connection broke: reconnect with [`handshake`](Self::handshake)), `None` for
    /// an empty round. Blocks while the learner holds the stream back, until `stop`. A
    /// stream the learner refused (INVALID_ARGUMENT) is an error naming its reason.
    pub fn send_batch(&mut self, msgs: &[Transition]) -> Result<Option<usize>, GrpcError> {
        if msgs.is_empty() {
            return Ok(None);
        }
        let n = msgs.len() as u64;
        let Some(tx) = self.tx.clone() else {
            self.undelivered += n;
            return Ok(Some(0));
        };
        let msg = RawTransitions {
            actor_id: self.actor_id,
            transitions: encode_transitions(msgs),
            incarnation: self.incarnation,
        };
        let stop = self.stop.clone();
        let sent = self.rt.block_on(async move {
            tokio::select! {
                r = tx.send(msg) => Some(r.is_ok()),
                () = stop.requested() => None,
            }
        });
        match sent {
            None => Err(GrpcError::Stopped),
            Some(true) => {
                self.sent += n;
                Ok(Some(1))
            }
            Some(false) => {
                self.undelivered += n;
                self.broken()?;
                Ok(Some(0))
            }
        }
    }

    /// The stream is gone: why (an error if the learner refused it).
    fn broken(&mut self) -> Result<(), GrpcError> {
        self.tx = None;
        let Some(call) = self.call.take() else {
            return Ok(());
        };
        match self.rt.block_on(call) {
            Ok(Err(status))
                if matches!(
                    status.code(),
                    tonic::Code::InvalidArgument | tonic::Code::Unauthenticated
                ) =>
            {
                Err(GrpcError::Refused(status.message().to_string()))
            }
            Ok(Err(status)) if status.code() == tonic::Code::AlreadyExists => {
                // Another process holds this id (or our old connection is not closed yet):
                // wait longer each time, never give up (the other may stop).
                self.claims_refused += 1;
                let wait = self.claim_backoff.next_delay();
                tracing::warn!(
                    error = %status.message(), refused = self.claims_refused,
                    retry_in_ms = wait.as_millis() as u64, "the learner refused this actor id"
                );
                if self.stop.sleep(wait) {
                    return Err(GrpcError::Stopped);
                }
                Ok(())
            }
            Ok(Err(status)) => {
                self.claim_backoff.reset();
                tracing::warn!(error = %status.message(), "transition stream lost");
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Ends the stream cleanly (the learner discards what is still open).
    pub fn close(&mut self) {
        self.tx = None;
        if let Some(call) = self.call.take() {
            let _ = self.rt.block_on(call);
        }
    }

    /// (transitions sent, transitions sent to nobody).
    pub fn counts(&self) -> (u64, u64) {
        (self.sent, self.undelivered)
    }
}

impl Drop for TransitionSender {
    fn drop(&mut self) {
        self.close();
    }
}

/// A remote actor's policy watch: a task keeps the newest weights the learner sent
/// (reconnecting with backoff); [`PolicyWatcher::try_latest`] validates and takes them.
pub struct PolicyWatcher {
    latest: Arc<Mutex<Option<RawPolicy>>>,
    obs_dim: usize,
    invalid: u64,
    last_invalid: Option<WireError>,
    task: tokio::task::JoinHandle<()>,
}

impl PolicyWatcher {
    pub fn spawn(
        rt: &tokio::runtime::Runtime,
        remote: Remote,
        obs_dim: usize,
        seed: u64,
        stop: Shutdown,
    ) -> Self {
        let latest = Arc::new(Mutex::new(None));
        let slot = latest.clone();
        let task = rt.spawn(async move {
            let mut backoff = Backoff::new(RETRY_BASE, RETRY_MAX, seed);
            loop {
                if let Ok(channel) = remote.endpoint.connect().await {
                    let mut client = LearnerStreamClient::new(channel)
                        .max_decoding_message_size(MAX_POLICY_MESSAGE);
                    match client.watch_policy(remote.request(WatchPolicyRequest {})).await {
                        Err(e) if e.code() == tonic::Code::Unauthenticated => {
                            tracing::error!(error = %e.message(), "the learner refused the policy watch");
                        }
                        Err(_) => {}
                        Ok(stream) => {
                            let mut stream = stream.into_inner();
                            while let Ok(Some(p)) = stream.message().await {
                                backoff.reset();
                                *slot.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
                            }
                        }
                    }
                }
                tokio::select! {
                    () = tokio::time::sleep(backoff.next_delay()) => {}
                    () = stop.requested() => return,
                }
            }
        });
        Self {
            latest,
            obs_dim,
            invalid: 0,
            last_invalid: None,
            task,
        }
    }

    /// The newest valid weights that arrived since the last call, moved into `params`
    /// (left untouched when there are none). Refused ones are counted.
    pub fn try_latest(&mut self, params: &mut Vec<f32>) -> Option<ReceivedPolicy> {
        let p = self
            .latest
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()?;
        let Some(header) = decode_header(&p.header) else {
            self.invalid += 1;
            self.last_invalid = Some(WireError::HeaderLength {
                found: p.header.len(),
                expected: HEADER_BYTES,
            });
            return None;
        };
        match validate_policy(&header, &p.params, self.obs_dim) {
            Ok(layout) => {
                *params = p.params;
                Some(ReceivedPolicy { header, layout })
            }
            Err(e) => {
                self.invalid += 1;
                self.last_invalid = Some(e);
                None
            }
        }
    }

    pub fn invalid(&self) -> u64 {
        self.invalid
    }

    pub fn last_invalid(&self) -> Option<&WireError> {
        self.last_invalid.as_ref()
    }
}

impl Drop for PolicyWatcher {
    fn drop(&mut self) {
        self.task.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A watcher that does not read while 199 versions are published gets the newest after
    /// at most the few messages already in flight: never the backlog.
    #[test]
    fn a_slow_policy_watcher_skips_to_the_newest() {
        let stop = Shutdown::new();
        let dims = Dims::new(58, 174).unwrap();
        let intake = serve(
            "127.0.0.1:0".parse().unwrap(),
            dims,
            ServerSecurity::default(),
            ServerLimits::default(),
            stop.clone(),
        )
        .unwrap();
        // Weights the size of the default network's (more than a stream window).
        let params = vec![0.5f32; 40_000];
        let header = |v| PolicyHeader {
            policy_version: v,
            ..PolicyHeader::default()
        };
        intake.publish(&header(1), &params);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let seen = rt.block_on(async {
            let mut c = LearnerStreamClient::connect(format!("http://{}", intake.bound))
                .await
                .unwrap();
            let mut s = c
                .watch_policy(WatchPolicyRequest {})
                .await
                .unwrap()
                .into_inner();
            let first = s.message().await.unwrap().unwrap();
            assert_eq!(decode_header(&first.header).unwrap().policy_version, 1);
            for v in 2..=200 {
                intake.publish(&header(v), &params);
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
            let mut seen = Vec::new();
            while seen.last() != Some(&200) {
                let m = s.message().await.unwrap().unwrap();
                seen.push(decode_header(&m.header).unwrap().policy_version);
            }
            seen
        });
        stop.request();
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
        // What can be in flight is bounded by buffers, not by the 199 versions: the
        // client's HTTP/2 receive window, tonic's encoder and the one-slot channel, each
        // message the newest when it was taken.
        assert!(
            seen.len() < 20,
            "a backlog of {} versions: {seen:?}",
            seen.len()
        );
    }

    #[test]
    fn transitions_and_headers_round_trip_as_bytes() {
        let dims = Dims::new(58, 174).unwrap();
        let mut a = Transition::new(3, 9, 0, dims);
        a.reward = -0.5;
        a.logp = [-0.1, -0.2, -0.3];
        let mut b = Transition::new(3, 9, 1, dims);
        b.obs[2][57] = 4.25;
        let bytes = encode_transitions(&[a, b]);
        assert_eq!(bytes.len(), 2 * TRANSITION_BYTES);
        assert_eq!(decode_transitions(&bytes), Some(vec![a, b]));
        assert_eq!(decode_transitions(&bytes[1..]), None);
        assert_eq!(decode_transitions(&[]), Some(vec![]));
        let too_many = vec![0u8; (MAX_BATCH + 1) * TRANSITION_BYTES];
        assert_eq!(decode_transitions(&too_many), None);

        let h = PolicyHeader {
            policy_version: 7,
            t_env: 123,
            eps_start: 0.5,
            ..PolicyHeader::default()
        };
        let m = policy_message(&h, &[1.0, 2.0]);
        assert_eq!(decode_header(&m.header), Some(h));
        assert_eq!(decode_header(&m.header[..HEADER_BYTES - 1]), None);
        assert_eq!(m.params, [1.0, 2.0]);
    }

    const SMALL: Dims = Dims {
        obs_dim: 2,
        state_dim: 6,
    };

    /// A valid first message of episode `ep` of `actor`.
    fn first(actor: u32, ep: u64) -> Transition {
        let mut m = Transition::new(actor, ep, 0, SMALL);
        for a in 0..crate::wire::N_AGENTS {
            let mut avail = [false; crate::wire::N_ACTIONS];
            avail[0] = true;
            m.set_avail(a, &avail);
        }
        m.validate(SMALL).unwrap();
        m
    }

    fn raw(actor: u32, incarnation: u64, msgs: &[Transition]) -> RawTransitions {
        RawTransitions {
            actor_id: actor,
            transitions: encode_transitions(msgs),
            incarnation,
        }
    }

    fn small_server(stop: &Shutdown) -> RemoteIntake {
        let addr = "127.0.0.1:0".parse().unwrap();
        let limits = ServerLimits::default();
        serve(addr, SMALL, ServerSecurity::default(), limits, stop.clone()).unwrap()
    }

    /// A stream that stays open: its sender, and the call's result when it ends.
    type OpenStream = (
        mpsc::Sender<RawTransitions>,
        tokio::task::JoinHandle<Result<Response<StreamEnd>, Status>>,
    );

    async fn open_stream(url: &str) -> OpenStream {
        let mut c = LearnerStreamClient::connect(url.to_string()).await.unwrap();
        let (tx, rx) = mpsc::channel(64);
        let call = tokio::spawn(async move {
            c.stream_transitions(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        });
        (tx, call)
    }

    async fn next_event(intake: &mut RemoteIntake) -> RemoteEvent {
        tokio::time::timeout(Duration::from_secs(5), intake.events.recv())
            .await
            .expect("an event within 5 s")
            .expect("the server is up")
    }

    #[test]
    fn an_actor_id_is_held_by_one_live_stream_and_its_own_incarnation_takes_over() {
        let stop = Shutdown::new();
        let mut intake = small_server(&stop);
        let url = format!("http://{}", intake.bound);
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            let (tx_a, call_a) = open_stream(&url).await;
            tx_a.send(raw(5, 1, &[first(5, 100)])).await.unwrap();
            assert!(matches!(
                next_event(&mut intake).await,
                RemoteEvent::Opened { actor_id: 5 }
            ));
            assert!(matches!(
                next_event(&mut intake).await,
                RemoteEvent::Transitions { .. }
            ));

            // Another incarnation (a second process with the same id, or a forger).
            let mut c = LearnerStreamClient::connect(url.clone()).await.unwrap();
            let refused = c
                .stream_transitions(tokio_stream::iter([raw(5, 2, &[first(5, 200)])]))
                .await
                .unwrap_err();
            assert_eq!(refused.code(), tonic::Code::AlreadyExists, "{refused:?}");
            // A shared-memory actor's id cannot be spoken for over the network.
            assert!(intake.claims.hold_shm(6));
            let refused = c
                .stream_transitions(tokio_stream::iter([raw(6, 2, &[first(6, 1)])]))
                .await
                .unwrap_err();
            assert_eq!(refused.code(), tonic::Code::AlreadyExists, "{refused:?}");
            assert!(refused.message().contains("shared-memory"), "{refused:?}");
            assert_eq!(
                intake.stats.streams_claim_refused.load(Ordering::Relaxed),
                2
            );

            // The same incarnation reconnecting takes the id over; the old stream ends
            // with ABORTED and its open episode is handed back to be discarded.
            let (tx_c, _call_c) = open_stream(&url).await;
            tx_c.send(raw(5, 1, &[first(5, 300)])).await.unwrap();
            let old = call_a.await.unwrap().unwrap_err();
            assert_eq!(old.code(), tonic::Code::Aborted, "{old:?}");
            let mut ended = None;
            let mut opened = 0;
            while ended.is_none() || opened == 0 {
                match next_event(&mut intake).await {
                    RemoteEvent::Ended { actor_id, open, .. } => ended = Some((actor_id, open)),
                    RemoteEvent::Opened { actor_id: 5 } => opened += 1,
                    RemoteEvent::Transitions { msgs, .. } => assert_eq!(msgs[0].episode_id, 300),
                    other => panic!("{other:?}"),
                }
            }
            assert_eq!(ended, Some((5, vec![100])));
            assert_eq!(intake.stats.streams_superseded.load(Ordering::Relaxed), 1);
            drop(tx_a);
        });
        stop.request();
    }

    /// A connection that dies while its batch waits for the training thread: the batch is
    /// counted lost in flight, and the stream's end names exactly the episodes whose start
    /// reached the learner (the books balance).
    #[test]
    fn a_connection_dying_mid_send_keeps_the_books_exact() {
        let stop = Shutdown::new();
        let mut intake = small_server(&stop);
        let url = format!("http://{}", intake.bound);
        let rt = tokio::runtime::Runtime::new().unwrap();
        let stats = intake.stats.clone();
        rt.block_on(async {
            let (tx, call) = open_stream(&url).await;
            for ep in 0..(EVENT_QUEUE as u64 + 8) {
                tx.send(raw(9, 4, &[first(9, ep)])).await.unwrap();
            }
            // Nobody reads the events: the server fills the queue and blocks on one send.
            let valid = || stats.transitions_valid.load(Ordering::Relaxed);
            let mut last = 0;
            loop {
                tokio::time::sleep(Duration::from_millis(200)).await;
                if valid() == last && last > 0 {
                    break;
                }
                last = valid();
            }
            call.abort(); // the connection goes, as under kill -9
            drop(tx);
            let mut forwarded = Vec::new();
            let open = loop {
                match next_event(&mut intake).await {
                    RemoteEvent::Opened { .. } => {}
                    RemoteEvent::Transitions { msgs, .. } => {
                        forwarded.extend(msgs.iter().map(|m| m.episode_id));
                    }
                    RemoteEvent::Ended { mut open, .. } => {
                        open.sort_unstable();
                        break open;
                    }
                }
            };
            assert_eq!(open, forwarded);
            // The blocked send either completed once the queue drained or was cancelled
            // with the handler; either way every valid transition is accounted for.
            let lost = stats.transitions_lost_in_flight.load(Ordering::Relaxed);
            assert!(lost <= 1, "{lost}");
            assert_eq!(valid(), forwarded.len() as u64 + lost);
        });
        stop.request();
    }

    /// The cancellation itself, at the handler's await: nothing of the cancelled batch is
    /// recorded as open, and the stream's guard counts it lost.
    #[test]
    fn a_cancelled_send_records_nothing_and_is_counted_lost() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            let (events, mut rx) = mpsc::channel(1);
            let (_policy, policy_rx) = watch::channel(None);
            let svc = Service {
                token: None,
                dims: SMALL,
                events,
                policy: policy_rx,
                stats: Arc::default(),
                claims: Arc::default(),
            };
            let mut guard = StreamGuard::new(&svc);
            // The claim's Opened fills the one-slot queue; the batch's send then blocks.
            let take = svc.take(raw(3, 8, &[first(3, 41)]), &mut guard.st);
            assert!(
                tokio::time::timeout(Duration::from_millis(100), take)
                    .await
                    .is_err()
            );
            assert!(guard.st.open.is_empty());
            assert_eq!(guard.st.in_flight, 1);
            drop(guard);
            assert_eq!(
                svc.stats.transitions_lost_in_flight.load(Ordering::Relaxed),
                1
            );
            assert!(matches!(
                rx.recv().await,
                Some(RemoteEvent::Opened { actor_id: 3 })
            ));
            match rx.recv().await {
                Some(RemoteEvent::Ended {
                    actor_id: 3, open, ..
                }) => assert!(open.is_empty()),
                other => panic!("{other:?}"),
            }
            // Only after its end is queued is the id free for another process.
            tokio::time::sleep(Duration::from_millis(50)).await;
            svc.claims.claim_stream(3, 99).unwrap();
        });
    }
}
