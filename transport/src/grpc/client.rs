//! The actor's side of the stream: `TransitionSender` (a round's messages, retried with
//! backoff across reconnects) and `PolicyWatcher` (the newest weights), on a small runtime.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use fairgne_core::backoff::Backoff;
use fairgne_core::shutdown::Shutdown;
use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;

use fairgne_proto::v1::{RawPolicy, RawTransitions, StreamEnd, WatchPolicyRequest};
use tokio::sync::mpsc;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Response, Status};

use crate::shm::ReceivedPolicy;
use crate::wire::{Transition, WireError, validate_policy};

use super::*;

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

/// Reconnection delays of a remote actor.
pub(crate) const RETRY_BASE: Duration = Duration::from_millis(100);

pub(crate) const RETRY_MAX: Duration = Duration::from_secs(5);

/// Transition messages queued towards one stream before a send blocks.
pub(crate) const STREAM_QUEUE: usize = 4;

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
