//! What several fairgne roles share.
//!
//! Each module has one owner concern; nothing here performs I/O except the
//! iceoryx2 wire helpers.

pub mod backoff;
pub mod dual;
pub mod qnet;
pub mod rng;
pub mod sgemm;
pub mod shm;
pub mod shutdown;
pub mod wire;
