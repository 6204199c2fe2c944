//! Who speaks for an actor id (issue #25): one live holder per id, across both transports.
//!
//! A network stream claims its actor id with the actor's incarnation (a random number the
//! actor process draws at start) on its first message. A claim on a free id is granted. A
//! claim on an id a live stream of *another* incarnation holds, or that a shared-memory
//! actor of this learner holds, is refused (ALREADY_EXISTS: a second process started with
//! the same id by mistake, or a forger, keeps retrying until the first is gone). A claim by
//! the *same* incarnation takes over: it is that process reconnecting after its connection
//! broke, before the server noticed; the old stream is told to end, and its open episodes
//! are discarded exactly as at any stream's end.
//!
//! Shared-memory actors are held from their first message until their iceoryx2 node is
//! gone; a shared-memory message for an id a stream holds is dropped and counted by the
//! learner.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::Notify;

#[derive(Debug)]
enum Holder {
    Shm,
    Stream {
        incarnation: u64,
        serial: u64,
        /// Tells the holding stream to end (a takeover).
        superseded: Arc<Notify>,
    },
}

/// Actor ids and who holds each; shared by the learner's gRPC server and its training thread.
#[derive(Debug, Default)]
pub struct Claims {
    held: Mutex<HashMap<u32, Holder>>,
    next_serial: AtomicU64,
}

/// A stream's hold on an actor id.
#[derive(Debug, Clone)]
pub struct StreamClaim {
    pub actor_id: u32,
    pub serial: u64,
    /// Notified when a newer stream of the same incarnation takes the id over.
    pub superseded: Arc<Notify>,
    /// Whether this claim took the id over from a stream of the same incarnation.
    pub took_over: bool,
}

/// Why a claim was refused (the stream's status message).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClaimRefused {
    #[error("actor id {0} is held by a shared-memory actor of this learner")]
    Shm(u32),
    #[error(
        "actor id {0} is held by a live stream of another actor process (another incarnation); \
         two actors were started with the same id, or the old one's connection is not closed yet"
    )]
    OtherIncarnation(u32),
}

impl Claims {
    fn held(&self) -> std::sync::MutexGuard<'_, HashMap<u32, Holder>> {
        self.held.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A stream's claim on `actor_id` for `incarnation` (see the module's rules).
    pub fn claim_stream(
        &self,
        actor_id: u32,
        incarnation: u64,
    ) -> Result<StreamClaim, ClaimRefused> {
        let mut held = self.held();
        let took_over = match held.get(&actor_id) {
            None => false,
            Some(Holder::Shm) => return Err(ClaimRefused::Shm(actor_id)),
            Some(Holder::Stream {
                incarnation: i,
                superseded,
                ..
            }) if *i == incarnation => {
                // A permit is stored if the old stream is not waiting right now.
                superseded.notify_one();
                true
            }
            Some(Holder::Stream { .. }) => return Err(ClaimRefused::OtherIncarnation(actor_id)),
        };
        let serial = self.next_serial.fetch_add(1, Ordering::Relaxed) + 1;
        let superseded = Arc::new(Notify::new());
        held.insert(
            actor_id,
            Holder::Stream {
                incarnation,
                serial,
                superseded: superseded.clone(),
            },
        );
        Ok(StreamClaim {
            actor_id,
            serial,
            superseded,
            took_over,
        })
    }

    /// Gives up a stream's claim (if it still holds the id: after a takeover it does not).
    pub fn release_stream(&self, claim: &StreamClaim) {
        let mut held = self.held();
        if matches!(held.get(&claim.actor_id), Some(Holder::Stream { serial, .. }) if *serial == claim.serial)
        {
            held.remove(&claim.actor_id);
        }
    }

    /// Holds `actor_id` for a shared-memory actor; false if a stream holds it.
    pub fn hold_shm(&self, actor_id: u32) -> bool {
        let mut held = self.held();
        match held.get(&actor_id) {
            Some(Holder::Stream { .. }) => false,
            Some(Holder::Shm) => true,
            None => {
                held.insert(actor_id, Holder::Shm);
                true
            }
        }
    }

    /// Frees a shared-memory actor's id (its node is gone).
    pub fn release_shm(&self, actor_id: u32) {
        let mut held = self.held();
        if matches!(held.get(&actor_id), Some(Holder::Shm)) {
            held.remove(&actor_id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_holder_per_id_across_transports() {
        let c = Claims::default();
        let a = c.claim_stream(1, 77).unwrap();
        assert!(!a.took_over);
        assert_eq!(
            c.claim_stream(1, 78).unwrap_err(),
            ClaimRefused::OtherIncarnation(1)
        );
        assert!(
            !c.hold_shm(1),
            "a stream's id cannot be spoken for over shared memory"
        );
        assert!(c.hold_shm(2));
        assert_eq!(c.claim_stream(2, 77).unwrap_err(), ClaimRefused::Shm(2));
        c.release_shm(2);
        c.claim_stream(2, 5).unwrap();
        c.release_stream(&a);
        c.claim_stream(1, 78).unwrap();
    }

    #[tokio::test]
    async fn the_same_incarnation_takes_over_and_the_old_stream_is_told() {
        let c = Claims::default();
        let old = c.claim_stream(3, 9).unwrap();
        let new = c.claim_stream(3, 9).unwrap();
        assert!(new.took_over);
        // The permit waits for the old stream even if it was not listening yet.
        tokio::time::timeout(std::time::Duration::from_secs(1), old.superseded.notified())
            .await
            .unwrap();
        // The old stream's release at its end leaves the new claim in place.
        c.release_stream(&old);
        assert_eq!(
            c.claim_stream(3, 10).unwrap_err(),
            ClaimRefused::OtherIncarnation(3)
        );
        c.release_stream(&new);
        c.claim_stream(3, 10).unwrap();
    }
}
