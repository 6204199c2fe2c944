//! What several fairgne roles share.
//!
//! Each module has one owner concern; nothing here performs I/O but `durable`'s atomic
//! file writes (the transport is `fairgne-transport`).

pub mod action;
pub mod backoff;
pub mod constraint;
pub mod dual;
pub mod durable;
pub mod hash;
pub mod matrix;
pub mod qnet;
pub mod range;
pub mod real;
pub mod rng;
pub mod sgemm;
pub mod shutdown;
pub mod skip;
pub mod strided;
