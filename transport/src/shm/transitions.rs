//! The transitions' service: an actor's `TransitionPublisher` (with the start-up handshake
//! on the hello service) and the learner's `TransitionSubscriber`.

use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::client::Client;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::wire::{
    Dims, HELLO_ACCEPTED, HELLO_DIMS_MISMATCH, HelloReply, HelloRequest, Transition, WireError,
};
use fairgne_core::shutdown::Shutdown;

use super::*;

pub(crate) type TransitionFactory = PubSubFactory<Ipc, [Transition], ()>;

pub(crate) fn transition_service(
    node: &Node<Ipc>,
    cfg: &ShmConfig,
) -> Result<TransitionFactory, ShmError> {
    cfg.validate()?;
    node.service_builder(&cfg.service_name("transitions")?)
        .publish_subscribe::<[Transition]>()
        .enable_safe_overflow(false)
        .max_publishers(cfg.max_publishers())
        .max_subscribers(cfg.max_subscribers)
        .max_nodes(cfg.max_nodes())
        .subscriber_max_buffer_size(cfg.buffer_size)
        .history_size(0)
        .open_or_create()
        .map_err(|e| iox(format!("open {}/transitions", cfg.prefix), e))
}

pub(crate) type HelloFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    Ipc,
    HelloRequest,
    (),
    HelloReply,
    (),
>;

pub(crate) fn hello_service(node: &Node<Ipc>, cfg: &ShmConfig) -> Result<HelloFactory, ShmError> {
    node.service_builder(&cfg.service_name("hello")?)
        .request_response::<HelloRequest, HelloReply>()
        .max_clients(cfg.max_publishers())
        .max_servers(cfg.max_subscribers)
        .max_nodes(cfg.max_nodes())
        .open_or_create()
        .map_err(|e| iox(format!("open {}/hello", cfg.prefix), e))
}

/// The actor's end of the transition stream.
pub struct TransitionPublisher {
    publisher: Publisher<Ipc, [Transition], ()>,
    client: Client<Ipc, HelloRequest, (), HelloReply, ()>,
    _service: TransitionFactory,
    _hello: HelloFactory,
    stop: Shutdown,
    retry: Duration,
    actor_id: u32,
    max_batch: usize,
    sent: u64,
    undelivered: u64,
}

impl TransitionPublisher {
    /// Opens (or creates) the services and this actor's publisher, whose samples carry up to
    /// `max_batch` transitions (1..=[`MAX_BATCH`]). A publication blocked on a full buffer
    /// gives up with [`ShmError::Stopped`] once `stop` is requested.
    pub fn open(
        node: &Node<Ipc>,
        cfg: &ShmConfig,
        actor_id: u32,
        max_batch: usize,
        stop: Shutdown,
    ) -> Result<Self, ShmError> {
        if !(1..=MAX_BATCH).contains(&max_batch) {
            return Err(ShmError::Config {
                key: "max_batch",
                reason: format!("must be in 1..={MAX_BATCH}, got {max_batch}"),
            });
        }
        let service = transition_service(node, cfg)?;
        let hello = hello_service(node, cfg)?;
        let blocked_stop = stop.clone();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_batch)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // Called on every retry while a subscriber's buffer is full.
            .set_backpressure_handler(move |_| {
                if blocked_stop.is_requested() {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| iox("create transition publisher", e))?;
        let client = hello
            .client_builder()
            .create()
            .map_err(|e| iox("create hello client", e))?;
        Ok(Self {
            publisher,
            client,
            _service: service,
            _hello: hello,
            stop,
            retry: Duration::from_millis(cfg.hello_retry_ms),
            actor_id,
            max_batch,
            sent: 0,
            undelivered: 0,
        })
    }

    /// Asks the learner, until it answers or `stop`, to connect to this publisher; `dims`
    /// are this actor's. Afterwards no transition is lost while that learner lives.
    /// `on_wait` is called after every unanswered try (for a log line).
    pub fn handshake(
        &self,
        dims: Dims,
        mut on_wait: impl FnMut(u32),
    ) -> Result<HelloReply, ShmError> {
        let mut tries = 0u32;
        loop {
            if self.stop.is_requested() {
                return Err(ShmError::Stopped);
            }
            tries += 1;
            let nonce = (u64::from(self.actor_id) << 32) | u64::from(tries);
            let pending = self
                .client
                .send_copy(HelloRequest::new(self.actor_id, nonce, dims))
                .map_err(|e| iox("send hello", e))?;
            let deadline = Instant::now() + self.retry;
            while Instant::now() < deadline && !self.stop.is_requested() {
                let response = pending.receive().map_err(|e| iox("receive hello", e))?;
                let Some(response) = response else {
                    std::thread::sleep(Duration::from_millis(1));
                    continue;
                };
                let reply = *response.payload();
                if reply.validate().is_err() || reply.nonce != nonce {
                    continue;
                }
                return match reply.status {
                    HELLO_ACCEPTED => Ok(reply),
                    HELLO_DIMS_MISMATCH => Err(ShmError::DimsRefused {
                        actor_id: self.actor_id,
                        obs_dim: dims.obs_dim as u32,
                        state_dim: dims.state_dim as u32,
                        learner_obs: reply.obs_dim,
                        learner_state: reply.state_dim,
                    }),
                    status => Err(ShmError::HandshakeRefused { status }),
                };
            }
            on_wait(tries);
        }
    }

    /// Publishes one transition as a sample of its own; returns to how many subscribers it
    /// went (see [`send_batch`](Self::send_batch)).
    pub fn send(&mut self, msg: &Transition) -> Result<usize, ShmError> {
        self.publish(std::slice::from_ref(msg))
    }

    /// Publishes `msgs`, in order, as samples of up to `max_batch` transitions, each copied
    /// once, straight into shared memory (an actor hands over one round of its environments
    /// this way), and returns to how many subscribers the samples went, the fewest of them
    /// (`None`: `msgs` was empty). Blocks while a connected subscriber's buffer is full
    /// (backpressure) until it drains, the subscriber's node is cleaned up as dead, or `stop`
    /// ([`ShmError::Stopped`]). `Some(0)` means no learner is connected: the transitions are
    /// gone (the learner discards the rest of an episode whose start it missed). On an error
    /// the samples before the failing one have gone out.
    pub fn send_batch(&mut self, msgs: &[Transition]) -> Result<Option<usize>, ShmError> {
        let mut fewest = None;
        for chunk in msgs.chunks(self.max_batch) {
            let n = self.publish(chunk)?;
            fewest = Some(fewest.map_or(n, |f: usize| f.min(n)));
        }
        Ok(fewest)
    }

    fn publish(&mut self, msgs: &[Transition]) -> Result<usize, ShmError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(msgs.len())
            .map_err(|e| iox("loan transitions", e))?;
        // One copy straight into shared memory.
        // SAFETY: `Transition` is plain old data; all `msgs.len()` elements of the payload
        // are written before `assume_init`.
        let sample = unsafe {
            sample
                .payload_mut()
                .as_mut_ptr()
                .cast::<Transition>()
                .copy_from_nonoverlapping(msgs.as_ptr(), msgs.len());
            sample.assume_init()
        };
        match sample.send() {
            Ok(n) => {
                let count = msgs.len() as u64;
                self.sent += count;
                if n == 0 {
                    self.undelivered += count;
                }
                Ok(n)
            }
            Err(_) if self.stop.is_requested() => Err(ShmError::Stopped),
            Err(e) => Err(iox("send transitions", e)),
        }
    }

    /// (transitions sent, transitions sent to nobody).
    pub fn counts(&self) -> (u64, u64) {
        (self.sent, self.undelivered)
    }
}

/// Counters of a [`TransitionSubscriber`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubscriberStats {
    /// Samples (batches of transitions) received.
    pub samples: u64,
    /// Transitions received (in samples that were not over-long), valid or not.
    pub received: u64,
    pub valid: u64,
    /// Dropped by validation (a transition each; an over-long sample, dropped whole, once).
    pub invalid: u64,
    pub handshakes_accepted: u64,
    pub handshakes_refused: u64,
}

/// What one [`TransitionSubscriber::poll`] took.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Polled {
    /// Samples (batches) received.
    pub samples: usize,
    /// Transitions in them, valid or not.
    pub transitions: usize,
}

/// The learner's end of the transition stream, with the handshake server.
pub struct TransitionSubscriber {
    subscriber: Subscriber<Ipc, [Transition], ()>,
    server: Server<Ipc, HelloRequest, (), HelloReply, ()>,
    _service: TransitionFactory,
    _hello: HelloFactory,
    dims: Dims,
    stats: SubscriberStats,
    last_invalid: Option<WireError>,
    scratch: Box<Transition>,
}

impl TransitionSubscriber {
    /// `dims` are the learner's; messages and actors with others are refused.
    pub fn open(node: &Node<Ipc>, cfg: &ShmConfig, dims: Dims) -> Result<Self, ShmError> {
        let service = transition_service(node, cfg)?;
        let hello = hello_service(node, cfg)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(cfg.buffer_size)
            .create()
            .map_err(|e| iox("create transition subscriber", e))?;
        let server = hello
            .server_builder()
            .create()
            .map_err(|e| iox("create hello server", e))?;
        // Connect to the publishers that exist already, so their buffered samples are kept.
        subscriber
            .update_connections()
            .map_err(|e| iox("connect transition subscriber", e))?;
        Ok(Self {
            subscriber,
            server,
            _service: service,
            _hello: hello,
            dims,
            stats: SubscriberStats::default(),
            last_invalid: None,
            scratch: Box::new(Transition::new(0, 0, 0, dims)),
        })
    }

    /// Answers pending handshakes, then receives up to `max_samples` samples (batches): each
    /// transition is copied out of shared memory (so a publisher cannot change it after
    /// validation), validated, and handed to `on_valid` if it passes; the rest are counted.
    /// Fewer samples than asked means every connection was emptied. Call it often: actors
    /// block while their buffers are full.
    pub fn poll(
        &mut self,
        max_samples: usize,
        mut on_valid: impl FnMut(&Transition),
    ) -> Result<Polled, ShmError> {
        self.answer_handshakes()?;
        let mut polled = Polled::default();
        while polled.samples < max_samples {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| iox("receive transitions", e))?
            else {
                break;
            };
            polled.samples += 1;
            self.stats.samples += 1;
            // The slice length is the publisher's word too: more than any of our publishers
            // sends is a sample from a broken (or other) build, dropped whole and counted as
            // one invalid message. (A peer that rewrites iceoryx2's own header while we read
            // is beyond this check: iceoryx2 trusts the processes that share its memory.)
            let len = sample.header().number_of_elements();
            if len > MAX_BATCH as u64 {
                self.stats.invalid += 1;
                self.last_invalid = Some(WireError::BatchTooLong {
                    len,
                    max: MAX_BATCH,
                });
                continue;
            }
            let payload = sample.payload();
            for (i, msg) in payload.iter().enumerate() {
                // The next message's lines start on their way from the publisher's core
                // while this one is copied and checked (see "Batches").
                if let Some(next) = payload.get(i + 1) {
                    next.prefetch();
                }
                // SAFETY: `Transition` is plain old data and any bit pattern is a valid value;
                // one copy out of shared memory into the box (so the publisher cannot change
                // it after validation).
                unsafe {
                    std::ptr::from_mut::<Transition>(&mut *self.scratch)
                        .copy_from_nonoverlapping(msg, 1);
                }
                polled.transitions += 1;
                self.stats.received += 1;
                match self.scratch.validate(self.dims) {
                    Ok(()) => {
                        self.stats.valid += 1;
                        on_valid(&self.scratch);
                    }
                    Err(e) => {
                        self.stats.invalid += 1;
                        self.last_invalid = Some(e);
                    }
                }
            }
        }
        Ok(polled)
    }

    fn answer_handshakes(&mut self) -> Result<(), ShmError> {
        while let Some(request) = self.server.receive().map_err(|e| iox("receive hello", e))? {
            // Connect to the asking actor's publisher before saying so.
            self.subscriber
                .update_connections()
                .map_err(|e| iox("connect transition subscriber", e))?;
            let reply = request.payload().answer(self.dims);
            if reply.status == HELLO_ACCEPTED {
                self.stats.handshakes_accepted += 1;
            } else {
                self.stats.handshakes_refused += 1;
            }
            // The actor may be gone already; it will ask again if it is not.
            let _ = request.send_copy(reply);
        }
        Ok(())
    }

    pub fn stats(&self) -> SubscriberStats {
        self.stats
    }

    /// Why the most recent refused message was refused.
    pub fn last_invalid(&self) -> Option<&WireError> {
        self.last_invalid.as_ref()
    }
}
