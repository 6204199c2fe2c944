//! The two iceoryx2 services between actors and the learner, opened with the settings the
//! system needs (iceoryx2 0.10's defaults are wrong for it), plus the start-up handshake,
//! dead-node cleanup and shutdown integration.
//!
//! | service | pattern | payload | settings |
//! |---|---|---|---|
//! | `{prefix}/transitions` | publish–subscribe | `[Transition]` (a batch) | lossless: no safe overflow, publishers `RetryUntilDelivered`; `max_publishers = max_actors + spare_ports` |
//! | `{prefix}/policy` | publish–subscribe | `[f32]` + [`PolicyHeader`] | history 1, buffer 1, safe overflow: a subscriber always gets the newest weights, a new one at once |
//! | `{prefix}/hello` | request–response | [`HelloRequest`] → [`HelloReply`] | the start-up handshake of the transition stream |
//!
//! # Batches
//!
//! A sample of the transition service is a slice of 1..=[`MAX_BATCH`] [`Transition`]s, each
//! a whole, separately validated message. An actor writes the messages of one round of its
//! environments into one buffer and publishes them together
//! ([`TransitionPublisher::send_batch`]) before it does anything else, so batching delays no
//! message past the round that produced it. The reason is cost: every iceoryx2 sample moves
//! the cache lines of two lock-free queues (submission and completion; their read and write
//! positions share a line) between the two cores, about 0.7 µs per sample on the project's
//! VM: about 1.0–1.2 M transitions/s one per sample, 4.4–5.1 M/s eight or sixteen per
//! sample (`cargo bench -p fairgne-actor --bench transport`). With one environment a round
//! is one message (two at an episode's end) and a sample carries just that.
//!
//! At eight or more per sample the cost is the message bytes crossing between the cores:
//! the publisher copies a round once, from the actor's buffer into the loaned sample, and
//! the subscriber, while it copies one message out and validates it, prefetches the next
//! ([`Transition::prefetch`]) so that its loads from the publisher's cache overlap the work.
//! Before both (a staging copy on the publisher, no prefetch) it was 3.7–4.2 M/s, and
//! either change alone gained nothing, the other side being the limit. Now the publisher's
//! copy, whose stores must take each line back from the subscriber's cache, is the limit,
//! with iceoryx2's bookkeeping; a bare two-thread ring doing the same copies reaches
//! 6.4–7.3 M/s on the same VM (the bench's `ring` column).
//!
//! # Why a handshake
//!
//! iceoryx2 only blocks a `RetryUntilDelivered` publisher on a full buffer once the
//! subscriber side of their connection exists, i.e. once the subscriber has updated its
//! connections (`receive()` does) after the publisher appeared. Until then samples pile up in
//! the connection's buffer and, once it is full, are dropped with `send()` returning `Ok(0)`.
//! So an actor, after creating its publisher, sends a [`HelloRequest`] and waits for the
//! [`HelloReply`]; the learner updates its subscriber's connections *before* replying, so a
//! reply proves every later transition is delivered or blocks — never silently lost. The
//! reply also refuses an actor whose scenario has other obs/state dims than the learner's.
//!
//! # Shutdown and signals
//!
//! iceoryx2 installs its own handlers for SIGINT, SIGTERM and several other signals the first
//! time it touches its signal module (on `Node::wait`, a `WaitSet`, or creating zeroed shared
//! memory — which happens inside port creation, at a time the application does not control).
//! Installed after tokio's handlers, they would silently replace them and Ctrl-C would be
//! lost. [`claim_signals_first`] makes iceoryx2 install its handlers at a known moment; tokio
//! (signal-hook) registered afterwards chains to them, so both see every signal. Nodes are
//! then created with [`SignalHandlingMode::Disabled`]: the binary owns shutdown through a
//! [`Shutdown`](fairgne_core::shutdown::Shutdown), which also ends a `send()` blocked on a full buffer.
//!
//! # Dead peers
//!
//! After `kill -9` a node is reported dead within ~0.5 s, but its ports stay registered —
//! and a publisher blocked on a dead subscriber's full buffer stays blocked — until someone
//! runs the dead-node cleanup. Every process calls [`cleanup_dead_nodes`] every
//! `cleanup_interval_ms` (the actor from a thread of its own, so it also runs while the
//! rollout thread is blocked in `send`). Actor nodes are named [`actor_node_name`] so the
//! learner can tell which actor died ([`parse_actor_node_name`]) and discard its partial
//! episodes.

use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use crate::wire::WireError;
use fairgne_core::range::{Bounded, Range};
use fairgne_core::shutdown::{SecondSignal, Shutdown};

/// The iceoryx2 service flavour: inter-process, ports not `Send` (each lives on the thread
/// that created it).
pub type Ipc = ipc::Service;

/// Transport settings; every process of one system must use the same values (the first
/// process to open a service fixes its limits, and a later one that asks for more is
/// refused).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShmConfig {
    /// Service-name prefix: `{prefix}/transitions`, `{prefix}/policy`, `{prefix}/hello`.
    /// Distinct prefixes keep parallel runs (and tests) apart on one host.
    pub prefix: String,
    /// Most actors connected at once.
    pub max_actors: usize,
    /// Extra publisher slots, for an actor restarted before its dead predecessor is cleaned
    /// up, and for tools.
    pub spare_ports: usize,
    /// Most transition subscribers: the learner, a restarted learner before its dead
    /// predecessor is cleaned up, and a monitor.
    pub max_subscribers: usize,
    /// Samples (rounds of an actor's environments, see "Batches") buffered per actor →
    /// learner connection before the actor blocks. 64 (about one 50-round episode with one
    /// environment): the learner is the bottleneck, so a full buffer is staleness, not
    /// throughput — 512 gave the same env steps/s with 4–5× the policy lag
    /// (`cargo bench -p fairgne-tests --bench system_throughput`, README).
    pub buffer_size: usize,
    /// How often each process runs the dead-node cleanup.
    pub cleanup_interval_ms: u64,
    /// How long an actor waits for a handshake reply before asking again.
    pub hello_retry_ms: u64,
}

impl Default for ShmConfig {
    fn default() -> Self {
        Self {
            prefix: "fairgne".to_string(),
            max_actors: 16,
            spare_ports: 4,
            max_subscribers: 3,
            buffer_size: 64,
            cleanup_interval_ms: 500,
            hello_retry_ms: 200,
        }
    }
}

/// iceoryx2 keeps service and node names in fixed-size strings (node names: 128 bytes);
/// leave room for the suffixes and for [`actor_node_name`]'s `fairgne-actor-{id}@`.
const MAX_PREFIX_LEN: usize = 100;

/// The most transitions one sample carries. A publisher preallocates
/// `max_subscribers × (buffer_size + 2) + 2` samples of `max_batch × 1896` bytes (0.75 MiB
/// with the defaults and a batch of 2, 12 MiB with 32), so it is opened with the batch its
/// actor needs (two messages per environment: a step and, at an episode's end, its last),
/// up to this.
pub const MAX_BATCH: usize = 32;

/// `value` of `key` inside `range`, or the config error naming both.
fn in_range<T: Bounded>(key: &'static str, value: T, range: Range<T>) -> Result<(), ShmError> {
    range.require(key, value).map_err(|e| ShmError::Config {
        key,
        reason: format!("must be {}, got {}", e.range, e.value),
    })
}

impl ShmConfig {
    pub fn validate(&self) -> Result<(), ShmError> {
        let bad = |key, reason: String| Err(ShmError::Config { key, reason });
        if self.prefix.is_empty() || self.prefix.len() > MAX_PREFIX_LEN {
            return bad(
                "prefix",
                format!(
                    "must be 1..={MAX_PREFIX_LEN} bytes, got {}",
                    self.prefix.len()
                ),
            );
        }
        if let Some(c) = self
            .prefix
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || "-_./".contains(*c)))
        {
            return bad(
                "prefix",
                format!("may hold only A-Z a-z 0-9 - _ . /, got {c:?}"),
            );
        }
        for (key, value, max) in [
            ("max_actors", self.max_actors, 1024),
            ("max_subscribers", self.max_subscribers, 64),
            ("buffer_size", self.buffer_size, 1 << 16),
        ] {
            in_range(key, value, Range::Ints(1, max))?;
        }
        in_range("spare_ports", self.spare_ports, Range::Ints(0, 1024))?;
        for (key, value) in [
            ("cleanup_interval_ms", self.cleanup_interval_ms),
            ("hello_retry_ms", self.hello_retry_ms),
        ] {
            in_range(key, value, Range::Ints(1, 60_000))?;
        }
        Ok(())
    }

    fn max_publishers(&self) -> usize {
        self.max_actors + self.spare_ports
    }

    /// Every node that may attach to one of the services at once.
    fn max_nodes(&self) -> usize {
        self.max_publishers() + self.max_subscribers + 2
    }

    fn service_name(&self, suffix: &str) -> Result<ServiceName, ShmError> {
        let name = format!("{}/{suffix}", self.prefix);
        ServiceName::new(&name).map_err(|e| iox(format!("service name {name:?}"), e))
    }

    pub fn cleanup_interval(&self) -> Duration {
        Duration::from_millis(self.cleanup_interval_ms)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error("transport config: {key} {reason}")]
    Config { key: &'static str, reason: String },
    #[error("iceoryx2: {what}: {detail}")]
    Iceoryx { what: String, detail: String },
    #[error("stopped by a shutdown request")]
    Stopped,
    #[error(
        "the learner refused actor {actor_id}: it expects obs_dim {learner_obs} / state_dim \
         {learner_state}, this actor's scenario has {obs_dim} / {state_dim}"
    )]
    DimsRefused {
        actor_id: u32,
        obs_dim: u32,
        state_dim: u32,
        learner_obs: u32,
        learner_state: u32,
    },
    #[error("the learner answered the handshake with status {status} (malformed request)")]
    HandshakeRefused { status: u32 },
    #[error("refused message: {0}")]
    Wire(WireError),
}

// By hand, not `#[from]`: the message holds the inner text, so it is no `source()` too.
impl From<WireError> for ShmError {
    fn from(e: WireError) -> Self {
        ShmError::Wire(e)
    }
}

fn iox(what: impl Into<String>, e: impl std::fmt::Debug) -> ShmError {
    ShmError::Iceoryx {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

/// Makes iceoryx2 install its signal handlers now. Call it first thing in `main`, before
/// tokio (or anything else) registers handlers for SIGINT/SIGTERM: handlers registered
/// later chain to iceoryx2's, whereas iceoryx2's, installed later, would replace them.
pub fn claim_signals_first() -> Result<(), ShmError> {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| iox("create node", e))?;
    // The first termination check instantiates iceoryx2's signal handler.
    let _ = node.wait(Duration::ZERO);
    Ok(())
}

/// The signal set-up of a binary that uses iceoryx2: iceoryx2 claims the signals first
/// ([`claim_signals_first`]), then `shutdown`'s handlers chain to it.
pub fn install_shutdown(shutdown: &Shutdown, second: SecondSignal) -> Result<(), ShmError> {
    claim_signals_first()?;
    shutdown
        .install_signal_handlers(second)
        .map_err(|e| iox("installing the SIGINT/SIGTERM handlers", e))
}

/// A node named `name` whose signal handling is left to the application (see the module
/// docs).
/// A process's iceoryx2 node (it holds the ports, and its liveness is the process's).
pub type ShmNode = Node<Ipc>;

pub fn create_node(name: &str) -> Result<Node<Ipc>, ShmError> {
    let node_name = NodeName::new(name).map_err(|e| iox(format!("node name {name:?}"), e))?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| iox(format!("create node {name:?}"), e))
}

/// The node name of actor `actor_id` of the run whose services live under `prefix`: node
/// names are host-wide, so two runs with the same actor ids must not see each other's
/// actors as their own.
pub fn actor_node_name(prefix: &str, actor_id: u32) -> String {
    format!("fairgne-actor-{actor_id}@{prefix}")
}

/// The actor id in a node name made by [`actor_node_name`] for this `prefix`; `None` for
/// any other node, another run's actors included.
pub fn parse_actor_node_name(prefix: &str, name: &str) -> Option<u32> {
    let (id, rest) = name.strip_prefix("fairgne-actor-")?.split_once('@')?;
    if rest != prefix || id.starts_with('+') {
        return None;
    }
    id.parse().ok()
}

/// What one dead-node cleanup found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeadNodes {
    /// Names of the dead nodes seen (cleaned or not).
    pub names: Vec<String>,
    pub cleaned: u64,
    pub failed: u64,
}

/// Finds nodes whose process died and removes their ports and files, so their slots free
/// up and publishers blocked on their buffers resume. Any thread may call it (it needs no
/// node); iceoryx2 serialises concurrent cleanups.
pub fn cleanup_dead_nodes() -> DeadNodes {
    let mut out = DeadNodes::default();
    let listed = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if let Some(details) = view.details() {
                out.names.push(details.name().as_str().to_string());
            }
            match view.try_remove_stale_resources() {
                Ok(()) => out.cleaned += 1,
                Err(_) => out.failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        out.failed += 1;
    }
    out
}

/// A node registered on this host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// Empty when the node's details are unreadable.
    pub name: String,
    /// `false`: its process died and nobody has cleaned it up yet.
    pub alive: bool,
}

/// Every node on this host (all prefixes), alive or dead-but-not-cleaned; nodes whose
/// state cannot be read are left out.
pub fn list_nodes() -> Vec<NodeInfo> {
    let mut out = Vec::new();
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        let (details, alive) = match &state {
            NodeState::Alive(view) => (view.details(), true),
            NodeState::Dead(view) => (view.details(), false),
            _ => return CallbackProgression::Continue,
        };
        out.push(NodeInfo {
            name: details
                .as_ref()
                .map(|d| d.name().as_str().to_string())
                .unwrap_or_default(),
            alive,
        });
        CallbackProgression::Continue
    });
    out
}

/// Runs [`cleanup_dead_nodes`] every `interval` on a thread of its own until `stop`; each
/// non-empty result goes to `report`.
pub fn spawn_cleaner(
    interval: Duration,
    stop: Shutdown,
    mut report: impl FnMut(DeadNodes) + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("iox-cleanup".to_string())
        .spawn(move || {
            while !stop.sleep(interval) {
                let dead = cleanup_dead_nodes();
                if !dead.names.is_empty() || dead.failed > 0 {
                    report(dead);
                }
            }
        })
}

mod policy;
mod transitions;

pub use policy::*;
pub use transitions::*;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_validate_and_refusals_name_the_key() {
        assert!(ShmConfig::default().validate().is_ok());
        let refusal = |cfg: ShmConfig| match cfg.validate() {
            Err(ShmError::Config { key, reason }) => format!("{key}: {reason}"),
            other => panic!("expected a config error, got {other:?}"),
        };
        let d = ShmConfig::default;
        assert_eq!(
            refusal(ShmConfig {
                prefix: String::new(),
                ..d()
            }),
            "prefix: must be 1..=100 bytes, got 0"
        );
        assert_eq!(
            refusal(ShmConfig {
                prefix: "a b".into(),
                ..d()
            }),
            "prefix: may hold only A-Z a-z 0-9 - _ . /, got ' '"
        );
        assert_eq!(
            refusal(ShmConfig {
                max_actors: 0,
                ..d()
            }),
            "max_actors: must be in 1..=1024, got 0"
        );
        assert_eq!(
            refusal(ShmConfig {
                buffer_size: 1 << 20,
                ..d()
            }),
            "buffer_size: must be in 1..=65536, got 1048576"
        );
        assert_eq!(
            refusal(ShmConfig {
                cleanup_interval_ms: 0,
                ..d()
            }),
            "cleanup_interval_ms: must be in 1..=60000, got 0"
        );
        // Defaults: 16 actors + 4 spare publishers, 3 subscribers, and 2 more nodes.
        assert_eq!(d().max_publishers(), 20);
        assert_eq!(d().max_nodes(), 25);
    }

    #[test]
    fn config_deserializes_with_defaults_and_denies_unknown_keys() {
        use serde::de::value::{Error, MapDeserializer};
        let parse = |pairs: Vec<(&'static str, &'static str)>| {
            ShmConfig::deserialize(MapDeserializer::<_, Error>::new(pairs.into_iter()))
        };
        let cfg = parse(vec![("prefix", "run7")]).unwrap();
        assert_eq!(cfg.prefix, "run7");
        assert_eq!(cfg.buffer_size, 64);
        let err = parse(vec![("prefixx", "a")]).unwrap_err().to_string();
        assert!(err.contains("unknown field `prefixx`"), "{err}");
    }

    #[test]
    fn actor_node_names_round_trip_within_their_run_only() {
        let name = actor_node_name("fairgne/run-7", 12);
        assert_eq!(name, "fairgne-actor-12@fairgne/run-7");
        assert_eq!(parse_actor_node_name("fairgne/run-7", &name), Some(12));
        // Another run's actor 12 is not ours.
        assert_eq!(parse_actor_node_name("fairgne/run-8", &name), None);
        assert_eq!(parse_actor_node_name("fairgne/run", &name), None);
        assert_eq!(parse_actor_node_name("fairgne", "fairgne-learner"), None);
        assert_eq!(
            parse_actor_node_name("fairgne", "fairgne-actor-x@fairgne"),
            None
        );
        assert_eq!(parse_actor_node_name("fairgne", "fairgne-actor-12"), None);
        assert_eq!(
            parse_actor_node_name("fairgne", "fairgne-actor-+1@fairgne"),
            None
        );
        // The longest prefix the config allows still makes a valid node name.
        let long = "p".repeat(MAX_PREFIX_LEN);
        assert!(NodeName::new(&actor_node_name(&long, u32::MAX)).is_ok());
    }
}
