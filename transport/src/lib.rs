//! How transitions reach the learner and weights reach the actors, on one host: `wire` (the
//! `#[repr(C)]` messages, their validation) and `shm` (the iceoryx2 services, the start-up
//! handshake, dead-node cleanup, and the signal claiming iceoryx2 needs). Only the actor
//! and the learner build this (and iceoryx2); the coordinator and the simulator's users do
//! not.
//!
//! The seam for a second transport (a network stream for actors on other hosts) is the
//! pair of endpoints the actor and the learner hold: [`shm::TransitionPublisher`] /
//! [`shm::PolicySubscriber`] on the actor's side and [`shm::TransitionSubscriber`] /
//! [`shm::PolicyPublisher`] on the learner's; what travels is [`wire::Transition`] and a
//! [`wire::PolicyHeader`] plus the flat agent parameters, already validated here.

pub mod shm;
pub mod wire;
