//! How transitions reach the learner and weights reach the actors: `wire` (the
//! `#[repr(C)]` messages, their validation), `shm` (on one host: the iceoryx2 services, the
//! start-up handshake, dead-node cleanup, and the signal claiming iceoryx2 needs) and `grpc`
//! (from other hosts: the same messages over a gRPC stream). Only the actor
//! and the learner build this (and iceoryx2); the coordinator and the simulator's users do
//! not.
//!
//! Each transport is a pair of endpoints on each side: [`shm::TransitionPublisher`] /
//! [`shm::PolicySubscriber`] or [`grpc::TransitionSender`] / [`grpc::PolicyWatcher`] on the
//! actor's, [`shm::TransitionSubscriber`] / [`shm::PolicyPublisher`] and
//! [`grpc::RemoteIntake`] on the learner's; what travels is [`wire::Transition`] and a
//! [`wire::PolicyHeader`] plus the flat agent parameters, validated here. [`claims`] says
//! which transport and stream speaks for each actor id.

pub mod claims;
pub mod grpc;
pub mod shm;
pub mod wire;
