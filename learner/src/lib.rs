//! fairgne learner: EPyMARL's QMIX (hand-written forward/backward), the
//! episode replay buffer with reward shaping at sample time, and the
//! in-process Fair-GNE training loop (evaluation, metrics, checkpoints).

pub mod adam;
pub mod qmix;

#[cfg(test)]
mod qmix_tests;
#[cfg(test)]
mod reference;
