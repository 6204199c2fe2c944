//! What several fairgne roles share.
//!
//! Each module has one owner concern; nothing here performs I/O (the transport is
//! `fairgne-transport`).

pub mod backoff;
pub mod constraint;
pub mod dual;
pub mod qnet;
pub mod rng;
pub mod sgemm;
pub mod shutdown;
