//! The rollout's two links to the learner — transitions out, weights in — over shared
//! memory (a local actor) or gRPC (`--transport grpc`, an actor on another host). Both carry
//! the same messages, validated by the same code (`fairgne_transport`).

use anyhow::Context as _;
use fairgne_transport::grpc::{GrpcError, PolicyWatcher, Remote, TransitionSender};
use fairgne_transport::shm::{PolicySubscriber, ReceivedPolicy, ShmError, TransitionPublisher};
use fairgne_transport::wire::{Dims, Transition, WireError};

/// Which transport an actor uses.
#[derive(Debug, Clone)]
pub enum Transport {
    Shm,
    /// The learner's gRPC stream: address, TLS, token (boxed: a tonic endpoint is large).
    Grpc(Box<Remote>),
}

impl Transport {
    pub fn name(&self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Grpc(_) => "grpc",
        }
    }
}

pub enum Transitions {
    Shm(TransitionPublisher),
    /// Boxed: it holds a tonic endpoint (720 bytes), once per actor.
    Grpc(Box<TransitionSender>),
}

/// How a round's send went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sent {
    /// To the learner (or an empty round).
    Delivered,
    /// To nobody: no learner is connected (shm), or the stream broke (grpc). What is being
    /// played can never be trained on; connect again with [`Transitions::handshake`].
    Nowhere,
    /// A shutdown request ended the send.
    Stopped,
}

impl Transitions {
    pub fn send_round(&mut self, msgs: &[Transition]) -> anyhow::Result<Sent> {
        let sent = match self {
            Transitions::Shm(p) => match p.send_batch(msgs) {
                Ok(n) => n,
                Err(ShmError::Stopped) => return Ok(Sent::Stopped),
                Err(e) => return Err(e).context("publishing a round of transitions"),
            },
            Transitions::Grpc(s) => match s.send_batch(msgs) {
                Ok(n) => n,
                Err(GrpcError::Stopped) => return Ok(Sent::Stopped),
                Err(e) => return Err(e).context("streaming a round of transitions"),
            },
        };
        Ok(if sent == Some(0) {
            Sent::Nowhere
        } else {
            Sent::Delivered
        })
    }

    /// Until the learner accepts this actor (shm: the start-up handshake; grpc: a new
    /// stream, reconnecting with backoff); false on stop. `on_wait` is called while it
    /// waits.
    pub fn handshake(&mut self, dims: Dims, mut on_wait: impl FnMut(&str)) -> anyhow::Result<bool> {
        let result = match self {
            Transitions::Shm(p) => match p.handshake(dims, |_| on_wait("no answer yet")) {
                Ok(_) => Ok(()),
                Err(ShmError::Stopped) => return Ok(false),
                Err(e) => Err(anyhow::Error::new(e)),
            },
            Transitions::Grpc(s) => match s.handshake(|_, why| on_wait(why)) {
                Ok(()) => Ok(()),
                Err(GrpcError::Stopped) => return Ok(false),
                Err(e) => Err(anyhow::Error::new(e)),
            },
        };
        result.context("handshake with the learner")?;
        Ok(true)
    }

    /// (transitions sent, transitions sent to nobody).
    pub fn counts(&self) -> (u64, u64) {
        match self {
            Transitions::Shm(p) => p.counts(),
            Transitions::Grpc(s) => s.counts(),
        }
    }
}

pub enum Policies {
    Shm(PolicySubscriber),
    Grpc(PolicyWatcher),
}

impl Policies {
    /// The newest valid weights since the last call, moved into `params`.
    pub fn try_latest(&mut self, params: &mut Vec<f32>) -> anyhow::Result<Option<ReceivedPolicy>> {
        match self {
            Policies::Shm(s) => s.try_latest(params).context("receiving weights"),
            Policies::Grpc(w) => Ok(w.try_latest(params)),
        }
    }

    /// Refused weights so far.
    pub fn invalid(&self) -> u64 {
        match self {
            Policies::Shm(s) => s.invalid(),
            Policies::Grpc(w) => w.invalid(),
        }
    }

    pub fn last_invalid(&self) -> Option<&WireError> {
        match self {
            Policies::Shm(s) => s.last_invalid(),
            Policies::Grpc(w) => w.last_invalid(),
        }
    }
}
