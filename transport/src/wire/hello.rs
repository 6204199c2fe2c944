//! The start-up handshake over shared memory: an actor's `HelloRequest` (its dims) and
//! the learner's `HelloReply`.

use iceoryx2::prelude::ZeroCopySend;

use super::*;

/// Start-up handshake, actor → learner (iceoryx2 request–response). Sent after the actor has
/// created its transition publisher; the learner's reply proves its subscriber is connected
/// to that publisher, so nothing sent afterwards can be silently lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("fairgne.wire.HelloRequest.v2")]
pub struct HelloRequest {
    /// [`HELLO_MAGIC`].
    pub magic: u32,
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Echoed in the reply so a late reply to an earlier try is recognised.
    pub nonce: u64,
    pub actor_id: u32,
    /// The dims the actor's scenario produces; the learner refuses a mismatch.
    pub obs_dim: u32,
    pub state_dim: u32,
    pub _pad: u32,
}

/// [`HelloReply::status`]: the learner accepted the actor.
pub const HELLO_ACCEPTED: u32 = 0;

/// [`HelloReply::status`]: the actor's obs/state dims differ from the learner's.
pub const HELLO_DIMS_MISMATCH: u32 = 1;

/// [`HelloReply::status`]: the request was malformed (magic or schema version).
pub const HELLO_BAD_REQUEST: u32 = 2;

/// Start-up handshake, learner → actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("fairgne.wire.HelloReply.v2")]
pub struct HelloReply {
    /// [`HELLO_MAGIC`].
    pub magic: u32,
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// The request's nonce.
    pub nonce: u64,
    pub actor_id: u32,
    /// [`HELLO_ACCEPTED`], [`HELLO_DIMS_MISMATCH`] or [`HELLO_BAD_REQUEST`].
    pub status: u32,
    /// The learner's dims (so a refusal can say what was expected).
    pub obs_dim: u32,
    pub state_dim: u32,
}

impl HelloRequest {
    pub fn new(actor_id: u32, nonce: u64, dims: Dims) -> Self {
        Self {
            magic: HELLO_MAGIC,
            schema_version: SCHEMA_VERSION,
            nonce,
            actor_id,
            obs_dim: dims.obs_dim as u32,
            state_dim: dims.state_dim as u32,
            _pad: 0,
        }
    }

    /// The learner's answer to this request given its own dims.
    pub fn answer(&self, learner: Dims) -> HelloReply {
        let status = if check_header(self.magic, HELLO_MAGIC, self.schema_version).is_err() {
            HELLO_BAD_REQUEST
        } else if self.obs_dim as usize != learner.obs_dim
            || self.state_dim as usize != learner.state_dim
        {
            HELLO_DIMS_MISMATCH
        } else {
            HELLO_ACCEPTED
        };
        HelloReply {
            magic: HELLO_MAGIC,
            schema_version: SCHEMA_VERSION,
            nonce: self.nonce,
            actor_id: self.actor_id,
            status,
            obs_dim: learner.obs_dim as u32,
            state_dim: learner.state_dim as u32,
        }
    }
}

impl HelloReply {
    /// Header check of a reply (the status is the caller's to interpret).
    pub fn validate(&self) -> Result<(), WireError> {
        check_header(self.magic, HELLO_MAGIC, self.schema_version)
    }
}
