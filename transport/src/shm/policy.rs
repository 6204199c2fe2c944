//! The weights' service: the learner's `PolicyPublisher` and an actor's `PolicySubscriber`
//! (the newest valid weights, checked against the actor's layout).

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::wire::{PolicyHeader, WireError, validate_policy};
use fairgne_core::qnet::AgentLayout;

use super::*;

pub(crate) type PolicyFactory = PubSubFactory<Ipc, [f32], PolicyHeader>;

pub(crate) fn policy_service(node: &Node<Ipc>, cfg: &ShmConfig) -> Result<PolicyFactory, ShmError> {
    cfg.validate()?;
    node.service_builder(&cfg.service_name("policy")?)
        .publish_subscribe::<[f32]>()
        .user_header::<PolicyHeader>()
        // Only the newest weights matter: overwrite, keep one for late subscribers.
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .max_publishers(cfg.max_subscribers)
        .max_subscribers(cfg.max_publishers())
        .max_nodes(cfg.max_nodes())
        .open_or_create()
        .map_err(|e| iox(format!("open {}/policy", cfg.prefix), e))
}

/// The learner's end of the policy broadcast.
pub struct PolicyPublisher {
    publisher: Publisher<Ipc, [f32], PolicyHeader>,
    _service: PolicyFactory,
}

impl PolicyPublisher {
    /// `param_count` sizes the first allocation; larger vectors still fit (power-of-two
    /// growth).
    pub fn open(node: &Node<Ipc>, cfg: &ShmConfig, param_count: usize) -> Result<Self, ShmError> {
        let service = policy_service(node, cfg)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(param_count.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| iox("create policy publisher", e))?;
        Ok(Self {
            publisher,
            _service: service,
        })
    }

    /// Publishes `params` under `header` (whose `param_count` must match); returns the number
    /// of subscribers reached.
    pub fn publish(&self, header: &PolicyHeader, params: &[f32]) -> Result<usize, ShmError> {
        if header.param_count != params.len() as u64 {
            return Err(WireError::ParamCount {
                header: header.param_count,
                payload: params.len(),
            }
            .into());
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(params.len())
            .map_err(|e| iox("loan policy", e))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(params);
        sample.send().map_err(|e| iox("send policy", e))
    }

    /// Delivers the stored newest weights to subscribers that appeared since the last
    /// `publish`. iceoryx2 hands history out only when the *publisher* updates its
    /// connections, so the learner must call this regularly (e.g. every loop turn): an idle
    /// learner would otherwise never serve a new actor, which waits for weights.
    pub fn update_connections(&self) -> Result<(), ShmError> {
        self.publisher
            .update_connections()
            .map_err(|e| iox("policy connections", e))
    }
}

/// The actor's end of the policy broadcast.
pub struct PolicySubscriber {
    subscriber: Subscriber<Ipc, [f32], PolicyHeader>,
    _service: PolicyFactory,
    obs_dim: usize,
    scratch: Vec<f32>,
    invalid: u64,
    last_invalid: Option<WireError>,
}

/// Weights that passed validation: the header and the layout to run them with.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedPolicy {
    pub header: PolicyHeader,
    pub layout: AgentLayout,
}

impl PolicySubscriber {
    /// Accepts only weights of a network for observations of `obs_dim` features (the
    /// actor's scenario); the network's other dims come with the weights.
    pub fn open(node: &Node<Ipc>, cfg: &ShmConfig, obs_dim: usize) -> Result<Self, ShmError> {
        let service = policy_service(node, cfg)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| iox("create policy subscriber", e))?;
        Ok(Self {
            subscriber,
            _service: service,
            obs_dim,
            scratch: Vec::new(),
            invalid: 0,
            last_invalid: None,
        })
    }

    /// The newest valid weights that arrived since the last call, copied into `params`
    /// (left untouched when there are none). Refused ones are counted.
    pub fn try_latest(
        &mut self,
        params: &mut Vec<f32>,
    ) -> Result<Option<ReceivedPolicy>, ShmError> {
        let mut newest = None;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| iox("receive policy", e))?
        {
            // Copy first, validate the copy: the publisher could still write the original.
            let header = *sample.user_header();
            self.scratch.clear();
            self.scratch.extend_from_slice(sample.payload());
            drop(sample);
            match validate_policy(&header, &self.scratch, self.obs_dim) {
                Ok(layout) => {
                    std::mem::swap(params, &mut self.scratch);
                    newest = Some(ReceivedPolicy { header, layout });
                }
                Err(e) => {
                    self.invalid += 1;
                    self.last_invalid = Some(e);
                }
            }
        }
        Ok(newest)
    }

    /// Refused policy messages so far.
    pub fn invalid(&self) -> u64 {
        self.invalid
    }

    pub fn last_invalid(&self) -> Option<&WireError> {
        self.last_invalid.as_ref()
    }
}
