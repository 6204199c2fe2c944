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

use fairgne_proto::v1::RawPolicy;

use crate::shm::MAX_BATCH;
use crate::wire::{PolicyHeader, Transition};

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

mod client;
mod server;

pub use client::*;
pub use server::*;

#[cfg(test)]
mod tests {
    use super::*;

    use std::sync::Arc;
    use std::sync::atomic::Ordering;
    use std::time::Duration;

    use fairgne_core::shutdown::Shutdown;

    use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
    use fairgne_proto::v1::{RawTransitions, StreamEnd, WatchPolicyRequest};
    use tokio::sync::{mpsc, watch};

    use tonic::{Response, Status};

    use crate::shm::MAX_BATCH;
    use crate::wire::{Dims, PolicyHeader, Transition};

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
