//! fairgne's learning algorithms, with hand-written forward and backward passes: the
//! recurrent agent network over a batch of episodes (`recurrent`), QMIX (`mixer`, `qmix`,
//! `qmix_learner`), MAPPO/IPPO (`ppo`, `ppo_learner`), Adam (`adam`), and the episode replay
//! buffer with reward shaping at sample time (`replay`). No training loop, no I/O: the
//! `fairgne-learner` library drives these.

pub mod adam;
pub mod mixer;
pub mod ppo;
pub mod ppo_learner;
pub mod qmix;
pub mod qmix_learner;
pub mod recurrent;
pub mod replay;
mod target_memo;

#[cfg(test)]
mod ppo_tests;
#[cfg(test)]
mod qmix_tests;
#[cfg(test)]
mod reference;
