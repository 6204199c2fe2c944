//! The messages actors and the learner exchange over iceoryx2 shared memory, and their
//! validation.
//!
//! Every type here is `#[repr(C)]` and made of integers, floats and arrays of them only —
//! no `bool`, no enum, no pointer — so *any* bit pattern a peer (or a buggy or hostile
//! publisher) leaves in shared memory is a valid Rust value, and reading it is sound. Whether
//! the value makes sense is then decided by the `validate*` functions, which return a
//! [`WireError`] so the receiver can drop the message and count it.
//!
//! # How an episode is streamed
//!
//! An episode of `T` rounds has `T + 1` observations (the one before every round and the one
//! after the last, needed to bootstrap a truncated episode). It is sent as `T + 1`
//! [`Transition`]s with the same `(actor_id, episode_id)` and `t = 0, 1, …, T`:
//!
//! * **step** messages, `t < T`: `obs`/`state`/`avail` observed *before* round `t`, the
//!   `actions` chosen from them, and the outcome of round `t` — raw `reward` r_t, `jfi`
//!   F(w_t), `gini` G(w_t), [`flags::ACTIVE`] (Σw_t > 0) and `workloads` w_t after the round.
//!   `t = 0` carries [`flags::FIRST`]. The step whose round ended the episode (`t = T − 1`)
//!   carries [`flags::TERMINATED`] and/or [`flags::TRUNCATED`], and [`flags::SUCCESS`] if
//!   the patient was saved.
//! * one **last** message, `t = T`, with [`flags::LAST`]: the `obs`/`state`/`avail` after
//!   the final round. Its end flags, `jfi`, `gini` and `workloads` repeat the final round's
//!   (so F(w_T) can be read from it alone); `actions` are 0 and `reward` is 0 — they belong
//!   to no round and a receiver must not use them.
//!
//! One publisher delivers its messages in order and, once the start-up handshake is done
//! (see `crate::shm`), without loss, so a receiver sees `t = 0, 1, …, T` back to back for
//! each episode (episodes of several environments of one actor interleave; a sample carries
//! one round of them, see `crate::shm`'s "Batches"). The learner's rules for assembling
//! episodes are in the docs of its `service::assemble` module.
//!
//! # Policy weights
//!
//! The learner publishes the agent network's flat parameter vector as an iceoryx2 slice
//! `[f32]` with a [`PolicyHeader`] user header (version, t_env, ε schedule, layout hash,
//! parameter count); see [`validate_policy`].

use iceoryx2::prelude::ZeroCopySend;

use fairgne_hospital::Task;
pub use fairgne_hospital::{N_ACTIONS, N_AGENTS};

/// The longest per-agent observation (58 base features + 15 extras).
pub const MAX_OBS: usize = fairgne_hospital::OBS_BASE + fairgne_hospital::EXTRAS;
/// The longest global state (all agents' observations side by side).
pub const MAX_STATE: usize = N_AGENTS * MAX_OBS;

/// "FGNT" little-endian: a fairgne transition.
pub const TRANSITION_MAGIC: u32 = u32::from_le_bytes(*b"FGNT");
/// "FGNP": a fairgne policy header.
pub const POLICY_MAGIC: u32 = u32::from_le_bytes(*b"FGNP");
/// "FGNH": a handshake request or reply.
pub const HELLO_MAGIC: u32 = u32::from_le_bytes(*b"FGNH");
/// Bumped on every change of a message's meaning or layout. iceoryx2 also refuses to connect
/// ports whose payload type name, size or alignment differ, so a layout change without a
/// bump is caught at `open` time; this number catches changes of meaning.
pub const SCHEMA_VERSION: u32 = 2;

/// [`PolicyHeader::action_rule`]: ε-greedy over the outputs (QMIX), ε from the header's
/// schedule.
pub const ACT_EPSILON_GREEDY: u32 = 0;
/// [`PolicyHeader::action_rule`]: one draw from the masked softmax of the outputs
/// (MAPPO/IPPO), its log-probability sent in [`Transition::logp`].
pub const ACT_SAMPLE: u32 = 1;

/// The range a behaviour log-probability `ln(p + 1e-10)` can take (with rounding slack):
/// [`Transition::logp`] outside it is refused, so a forged value cannot blow up an
/// importance ratio.
pub const LOGP_MIN: f64 = -23.1;
pub const LOGP_MAX: f64 = 1e-6;

/// Bits of [`Transition::flags`].
pub mod flags {
    /// `t == 0`: the first message of an episode.
    pub const FIRST: u32 = 1 << 0;
    /// The episode ended in a terminal state (no bootstrap from the next observation).
    pub const TERMINATED: u32 = 1 << 1;
    /// The episode hit the round limit (bootstrap from the next observation).
    pub const TRUNCATED: u32 = 1 << 2;
    /// The patient was saved (only with an end flag).
    pub const SUCCESS: u32 = 1 << 3;
    /// Σw_t > 0 after this round: the fairness constraint counts this round.
    pub const ACTIVE: u32 = 1 << 4;
    /// The closing message `t = T`: the observation after the final round.
    pub const LAST: u32 = 1 << 5;
    /// Every defined bit.
    pub const ALL: u32 = FIRST | TERMINATED | TRUNCATED | SUCCESS | ACTIVE | LAST;
    /// Either end flag.
    pub const ENDED: u32 = TERMINATED | TRUNCATED;
}

/// One message of the transition stream (1896 bytes). See the module docs for what a step
/// and a last message carry. Field order puts 8-byte fields first so there is no implicit
/// padding; the explicit `_pad*` bytes are written as 0.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fairgne.wire.Transition.v2")]
pub struct Transition {
    /// [`TRANSITION_MAGIC`].
    pub magic: u32,
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Unique per actor process incarnation and actor (see the actor's docs); together with
    /// `actor_id` it keys an episode.
    pub episode_id: u64,
    /// The version of the policy weights the actions were chosen with (0 = none yet).
    pub policy_version: u64,
    /// The λ version in force when the round was played (for staleness metrics only: the
    /// learner shapes with its own newest λ).
    pub lambda_version: u64,
    /// Raw (unshaped) reward r_t of round `t`.
    pub reward: f64,
    /// F(w_t): Jain's index of the workloads after round `t`, in [0, 1].
    pub jfi: f64,
    /// G(w_t): the Gini coefficient of the workloads after round `t`, in [0, 1].
    pub gini: f64,
    pub actor_id: u32,
    /// Round index, 0-based; `T` on the last message.
    pub t: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// Valid entries per agent in `obs` (58 or 73).
    pub obs_dim: u32,
    /// Valid entries in `state`.
    pub state_dim: u32,
    /// Which of the actor's environments played the episode (diagnostics only).
    pub env_index: u32,
    /// w_t after round `t`.
    pub workloads: [u32; N_AGENTS],
    /// Each agent's `ln π(a_t | ·)` under the behaviour policy, when the policy header's
    /// rule is [`ACT_SAMPLE`]; 0 otherwise and on a last message. In
    /// [`LOGP_MIN`]`..=`[`LOGP_MAX`].
    pub logp: [f32; N_AGENTS],
    pub _pad2: u32,
    /// The action of each agent at round `t` (< [`N_ACTIONS`], available); 0 on a last
    /// message.
    pub actions: [u8; N_AGENTS],
    pub _pad0: u8,
    /// Availability mask before round `t`: 1 = available, 0 = not.
    pub avail: [[u8; N_ACTIONS]; N_AGENTS],
    pub _pad1: [u8; 2],
    /// Per-agent observation before round `t`; entries past `obs_dim` are 0.
    pub obs: [[f32; MAX_OBS]; N_AGENTS],
    /// Global state before round `t`; entries past `state_dim` are 0.
    pub state: [f32; MAX_STATE],
}

/// Observation and state sizes a receiver expects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub obs_dim: usize,
    pub state_dim: usize,
}

impl Dims {
    /// Checks the sizes fit the fixed message arrays.
    pub fn new(obs_dim: usize, state_dim: usize) -> Result<Self, WireError> {
        if obs_dim == 0 || obs_dim > MAX_OBS || state_dim == 0 || state_dim > MAX_STATE {
            return Err(WireError::DimsTooLarge {
                obs_dim: obs_dim as u64,
                state_dim: state_dim as u64,
            });
        }
        Ok(Self { obs_dim, state_dim })
    }
}

/// Why a message was refused. Every variant names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("bad magic {found:#010x}, expected {expected:#010x}")]
    BadMagic { found: u32, expected: u32 },
    #[error("schema version {found}, this build speaks {expected}")]
    SchemaVersion { found: u32, expected: u32 },
    #[error(
        "obs_dim {obs_dim} / state_dim {state_dim} out of range (1..={MAX_OBS} / 1..={MAX_STATE})"
    )]
    DimsTooLarge { obs_dim: u64, state_dim: u64 },
    #[error(
        "obs_dim {obs_dim} / state_dim {state_dim}, the receiver expects {expected_obs} / {expected_state}"
    )]
    DimsMismatch {
        obs_dim: u32,
        state_dim: u32,
        expected_obs: usize,
        expected_state: usize,
    },
    #[error("undefined flag bits in {flags:#x}")]
    UnknownFlags { flags: u32 },
    #[error("flags {flags:#x} at t = {t}: {reason}")]
    InconsistentFlags {
        flags: u32,
        t: u32,
        reason: &'static str,
    },
    #[error("agent {agent}: action {action} out of range 0..{N_ACTIONS}")]
    ActionOutOfRange { agent: usize, action: u8 },
    #[error("agent {agent}: action {action} is not available")]
    ActionUnavailable { agent: usize, action: u8 },
    #[error("agent {agent}: avail[{action}] = {value}, must be 0 or 1")]
    AvailNotBinary {
        agent: usize,
        action: usize,
        value: u8,
    },
    #[error("agent {agent}: no action available")]
    NoActionAvailable { agent: usize },
    #[error("{field}[{index}] is not finite")]
    NonFinite { field: &'static str, index: usize },
    #[error("{field} = {value} outside [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("a sample of {len} transitions, more than the {max} a publisher may batch")]
    BatchTooLong { len: u64, max: usize },
    #[error("header says {header} parameters, payload holds {payload}")]
    ParamCount { header: u64, payload: usize },
    #[error(
        "network obs_dim {obs_dim}, agents {n_agents}, actions {n_actions}, hidden {hidden}, \
         last_action {last_action}: this actor needs obs_dim {expected_obs}, {N_AGENTS} agents, \
         {N_ACTIONS} actions, hidden 1..={MAX_HIDDEN}, last_action 0 or 1"
    )]
    NetworkShape {
        obs_dim: u32,
        n_agents: u32,
        n_actions: u32,
        hidden: u32,
        last_action: u32,
        expected_obs: usize,
    },
    #[error("{found} parameters, the layout the header describes has {expected}")]
    ParamCountMismatch { found: u64, expected: usize },
    #[error("parameter layout hash {found:#018x}, this network's is {expected:#018x}")]
    LayoutMismatch { found: u64, expected: u64 },
    #[error("policy_version 0 is reserved for \"no policy\"")]
    ZeroPolicyVersion,
    #[error("action_rule {found}: 0 (ε-greedy) or 1 (sample)")]
    ActionRule { found: u32 },
    #[error("a policy header of {found} bytes, expected {expected}")]
    HeaderLength { found: usize, expected: usize },
}

/// Field names for [`WireError::NonFinite`] (one per agent; fails to compile if the team
/// size changes without this list).
const OBS_FIELDS: [&str; N_AGENTS] = ["obs[0]", "obs[1]", "obs[2]"];

fn check_header(magic: u32, expected: u32, version: u32) -> Result<(), WireError> {
    if magic != expected {
        return Err(WireError::BadMagic {
            found: magic,
            expected,
        });
    }
    if version != SCHEMA_VERSION {
        return Err(WireError::SchemaVersion {
            found: version,
            expected: SCHEMA_VERSION,
        });
    }
    Ok(())
}

/// Whether no value is NaN or ±inf, branch-free over the whole slice. NaN and ±inf are
/// exactly the values whose exponent bits are all ones, and adding one exponent step to the
/// exponent bits carries into bit 31 exactly then: plain integer and/add/or, which the
/// compiler vectorises with any SIMD set.
fn all_finite(values: &[f32]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    const STEP: u32 = 0x0080_0000;
    let carries = values
        .iter()
        .fold(0u32, |acc, v| acc | ((v.to_bits() & EXP) + STEP));
    carries & 0x8000_0000 == 0
}

/// Whether every value lies in [0, 1] (−0 included), branch-free: the range every
/// observation and state feature of the simulator has (`hospital.md` §8: binary groups, and
/// extras normalised to [0, 1]). NaN, ±inf and negatives fail it by their bits.
fn all_unit(values: &[f32]) -> bool {
    const ONE: u32 = 0x3f80_0000;
    const NEG_ZERO: u32 = 0x8000_0000;
    values.iter().fold(true, |ok, v| {
        let b = v.to_bits();
        ok & ((b <= ONE) | (b == NEG_ZERO))
    })
}

/// Observation and state features: finite and in [0, 1], the first offender named.
fn check_features(field: &'static str, values: &[f32]) -> Result<(), WireError> {
    if all_unit(values) {
        return Ok(());
    }
    check_finite(field, values)?;
    match values.iter().find(|v| !(0.0..=1.0).contains(*v)) {
        Some(&v) => Err(WireError::OutOfRange {
            field,
            value: f64::from(v),
            min: 0.0,
            max: 1.0,
        }),
        None => Ok(()),
    }
}

fn check_finite(field: &'static str, values: &[f32]) -> Result<(), WireError> {
    if all_finite(values) {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(WireError::NonFinite { field, index }),
        None => Ok(()),
    }
}

fn check_unit(field: &'static str, value: f64) -> Result<(), WireError> {
    if !value.is_finite() {
        return Err(WireError::NonFinite { field, index: 0 });
    }
    // A rounding error past 1 (Jain's index of equal loads computed in floating point) is
    // not corruption; anything further out is.
    const SLACK: f64 = 1e-9;
    if !(-SLACK..=1.0 + SLACK).contains(&value) {
        return Err(WireError::OutOfRange {
            field,
            value,
            min: 0.0,
            max: 1.0,
        });
    }
    Ok(())
}

impl Transition {
    /// All zero except magic, schema version and the ids; the caller fills in the rest.
    pub fn new(actor_id: u32, episode_id: u64, t: u32, dims: Dims) -> Self {
        Self {
            magic: TRANSITION_MAGIC,
            schema_version: SCHEMA_VERSION,
            episode_id,
            policy_version: 0,
            lambda_version: 0,
            reward: 0.0,
            jfi: 0.0,
            gini: 0.0,
            actor_id,
            t,
            flags: if t == 0 { flags::FIRST } else { 0 },
            obs_dim: dims.obs_dim as u32,
            state_dim: dims.state_dim as u32,
            env_index: 0,
            workloads: [0; N_AGENTS],
            logp: [0.0; N_AGENTS],
            _pad2: 0,
            actions: [0; N_AGENTS],
            _pad0: 0,
            avail: [[0; N_ACTIONS]; N_AGENTS],
            _pad1: [0; 2],
            obs: [[0.0; MAX_OBS]; N_AGENTS],
            state: [0.0; MAX_STATE],
        }
    }

    fn dims(&self) -> (usize, usize) {
        (
            (self.obs_dim as usize).min(MAX_OBS),
            (self.state_dim as usize).min(MAX_STATE),
        )
    }

    /// Asks the CPU to start loading this message's cache lines: a hint, with no effect on
    /// any value (and none at all off x86-64). A reader of a batch calls it on the next
    /// message while it works on the current one, so the loads from another core's cache
    /// overlap that work instead of waiting for it.
    #[inline]
    pub fn prefetch(&self) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            let p = std::ptr::from_ref(self).cast::<i8>();
            for off in (0..size_of::<Self>()).step_by(64) {
                // SAFETY: `p + off` stays inside `self`, and a prefetch never faults.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(p.add(off)) };
            }
        }
    }

    /// Agent `agent`'s observation (the first `obs_dim` entries).
    pub fn obs(&self, agent: usize) -> &[f32] {
        &self.obs[agent][..self.dims().0]
    }

    /// Writable observation of `agent`, `obs_dim` long (for `Hospital::write_obs`).
    pub fn obs_mut(&mut self, agent: usize) -> &mut [f32] {
        let n = self.dims().0;
        &mut self.obs[agent][..n]
    }

    /// The global state (the first `state_dim` entries).
    pub fn state(&self) -> &[f32] {
        &self.state[..self.dims().1]
    }

    /// Writable state, `state_dim` long (for `Hospital::write_state`).
    pub fn state_mut(&mut self) -> &mut [f32] {
        let n = self.dims().1;
        &mut self.state[..n]
    }

    pub fn set_avail(&mut self, agent: usize, avail: &[bool; N_ACTIONS]) {
        for (dst, &a) in self.avail[agent].iter_mut().zip(avail) {
            *dst = u8::from(a);
        }
    }

    pub fn is_available(&self, agent: usize, action: usize) -> bool {
        self.avail[agent][action] == 1
    }

    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }

    pub fn set_flag(&mut self, flag: u32, on: bool) {
        if on {
            self.flags |= flag;
        } else {
            self.flags &= !flag;
        }
    }

    pub fn is_first(&self) -> bool {
        self.has(flags::FIRST)
    }

    pub fn is_last(&self) -> bool {
        self.has(flags::LAST)
    }

    pub fn terminated(&self) -> bool {
        self.has(flags::TERMINATED)
    }

    pub fn truncated(&self) -> bool {
        self.has(flags::TRUNCATED)
    }

    pub fn success(&self) -> bool {
        self.has(flags::SUCCESS)
    }

    pub fn active(&self) -> bool {
        self.has(flags::ACTIVE)
    }

    /// Checks everything a receiver relies on: header, dims (`expect`), flags, action
    /// indices and masks, finiteness and ranges (reward, jfi, gini, log-probabilities, and
    /// every observation and state feature in [0, 1]). Entries past `obs_dim`/`state_dim` are not
    /// read by receivers and not checked.
    pub fn validate(&self, expect: Dims) -> Result<(), WireError> {
        // Every received message goes through here, so the common case — a valid message —
        // is one branch-free pass; only a message that fails it is walked again, by
        // `diagnose`, to say what is wrong. The pass checks every float of `obs` and
        // `state`, padding included: a NaN in the padding, which `diagnose` ignores, only
        // costs the second walk.
        if all_unit(self.obs.as_flattened()) & all_unit(&self.state) & self.plainly_valid(expect) {
            return Ok(());
        }
        self.diagnose(expect)
    }

    /// The checks of [`diagnose`](Self::diagnose) but the floats', without early exits:
    /// true implies that `diagnose` passes those checks.
    fn plainly_valid(&self, expect: Dims) -> bool {
        let header = (self.magic == TRANSITION_MAGIC)
            & (self.schema_version == SCHEMA_VERSION)
            & (self.obs_dim as usize == expect.obs_dim)
            & (self.state_dim as usize == expect.state_dim);
        let last = self.is_last();
        let mut avail = true;
        for agent in 0..N_AGENTS {
            let row = &self.avail[agent];
            // All bytes 0 or 1 and one of them 1: their OR is exactly 1.
            avail &= row.iter().fold(0u8, |acc, &v| acc | v) == 1;
            let action = self.actions[agent] as usize;
            avail &= last || row.get(action) == Some(&1);
        }
        let logp = self.logp.iter().fold(true, |ok, &l| {
            ok & (LOGP_MIN..=LOGP_MAX).contains(&f64::from(l))
        });
        header
            & avail
            & logp
            & self.validate_flags().is_ok()
            & (self.reward.abs() <= Task::MAX_POTENTIAL)
            & check_unit("jfi", self.jfi).is_ok()
            & check_unit("gini", self.gini).is_ok()
    }

    /// The checks of [`validate`](Self::validate) in order, returning the first failure.
    fn diagnose(&self, expect: Dims) -> Result<(), WireError> {
        check_header(self.magic, TRANSITION_MAGIC, self.schema_version)?;
        if self.obs_dim as usize != expect.obs_dim || self.state_dim as usize != expect.state_dim {
            return Err(WireError::DimsMismatch {
                obs_dim: self.obs_dim,
                state_dim: self.state_dim,
                expected_obs: expect.obs_dim,
                expected_state: expect.state_dim,
            });
        }
        self.validate_flags()?;
        for agent in 0..N_AGENTS {
            let mut any = false;
            for (action, &value) in self.avail[agent].iter().enumerate() {
                if value > 1 {
                    return Err(WireError::AvailNotBinary {
                        agent,
                        action,
                        value,
                    });
                }
                any |= value == 1;
            }
            if !any {
                return Err(WireError::NoActionAvailable { agent });
            }
            if !self.is_last() {
                let action = self.actions[agent];
                if action as usize >= N_ACTIONS {
                    return Err(WireError::ActionOutOfRange { agent, action });
                }
                // Actors mask their choices, so an unavailable action means the message
                // is not what an actor wrote.
                if !self.is_available(agent, action as usize) {
                    return Err(WireError::ActionUnavailable { agent, action });
                }
            }
        }
        if !self.reward.is_finite() {
            return Err(WireError::NonFinite {
                field: "reward",
                index: 0,
            });
        }
        // A finite poison (1e300) is refused too: no round of any task pays more than the
        // goal's potential, or takes more back (hospital.md §6).
        if self.reward.abs() > Task::MAX_POTENTIAL {
            return Err(WireError::OutOfRange {
                field: "reward",
                value: self.reward,
                min: -Task::MAX_POTENTIAL,
                max: Task::MAX_POTENTIAL,
            });
        }
        check_unit("jfi", self.jfi)?;
        check_unit("gini", self.gini)?;
        check_finite("logp", &self.logp)?;
        for &l in &self.logp {
            if !(LOGP_MIN..=LOGP_MAX).contains(&f64::from(l)) {
                return Err(WireError::OutOfRange {
                    field: "logp",
                    value: f64::from(l),
                    min: LOGP_MIN,
                    max: LOGP_MAX,
                });
            }
        }
        for agent in 0..N_AGENTS {
            check_features(OBS_FIELDS[agent], self.obs(agent))?;
        }
        check_features("state", self.state())
    }

    fn validate_flags(&self) -> Result<(), WireError> {
        let f = self.flags;
        if f & !flags::ALL != 0 {
            return Err(WireError::UnknownFlags { flags: f });
        }
        let bad = |reason| {
            Err(WireError::InconsistentFlags {
                flags: f,
                t: self.t,
                reason,
            })
        };
        if (f & flags::FIRST != 0) != (self.t == 0) {
            return bad("FIRST must be set exactly when t = 0");
        }
        if f & flags::LAST != 0 && f & flags::FIRST != 0 {
            return bad("an episode has at least one round, so t = 0 cannot be LAST");
        }
        if f & flags::LAST != 0 && f & flags::ENDED == 0 {
            return bad("LAST needs TERMINATED or TRUNCATED");
        }
        if f & flags::SUCCESS != 0 && f & flags::ENDED == 0 {
            return bad("SUCCESS needs TERMINATED or TRUNCATED");
        }
        Ok(())
    }
}

mod hello;
mod policy;

pub use hello::*;
pub use policy::*;

#[cfg(test)]
mod tests {
    use super::*;
    use fairgne_core::action::ActionRule;
    use fairgne_core::qnet::{AgentDims, AgentLayout};

    const DIMS: Dims = Dims {
        obs_dim: 58,
        state_dim: 174,
    };

    /// A well-formed step message: t = 3, agents 0/1/2 chose 4/0/9.
    fn step() -> Transition {
        let mut m = Transition::new(7, 42, 3, DIMS);
        m.reward = -0.25;
        m.jfi = 0.8;
        m.gini = 0.1;
        m.workloads = [3, 1, 2];
        m.actions = [4, 0, 9];
        m.set_flag(flags::ACTIVE, true);
        for agent in 0..N_AGENTS {
            let mut avail = [false; N_ACTIONS];
            avail[0] = true;
            avail[4] = agent == 0;
            avail[9] = agent == 2;
            m.set_avail(agent, &avail);
            // Features lie in [0, 1] (hospital.md §8); distinct values tell them apart.
            for (i, v) in m.obs_mut(agent).iter_mut().enumerate() {
                *v = (agent * 100 + i) as f32 / 1000.0;
            }
        }
        for (i, v) in m.state_mut().iter_mut().enumerate() {
            *v = i as f32 / 256.0;
        }
        m
    }

    #[test]
    fn layout_is_fixed() {
        assert_eq!(std::mem::size_of::<Transition>(), 1896);
        assert_eq!(std::mem::align_of::<Transition>(), 8);
        assert_eq!(std::mem::offset_of!(Transition, logp), 92);
        assert_eq!(std::mem::offset_of!(Transition, obs), 144);
        assert_eq!(std::mem::offset_of!(Transition, state), 144 + 3 * 73 * 4);
        assert_eq!(std::mem::size_of::<PolicyHeader>(), 88);
        assert_eq!(std::mem::size_of::<HelloRequest>(), 32);
        assert_eq!(std::mem::size_of::<HelloReply>(), 32);
        assert_eq!(TRANSITION_MAGIC.to_le_bytes(), *b"FGNT");
    }

    #[test]
    fn step_round_trips_through_bytes() {
        let m = step();
        assert_eq!(m.validate(DIMS), Ok(()));
        // What a subscriber sees is the publisher's bytes at another address.
        let bytes: [u8; std::mem::size_of::<Transition>()] = unsafe { std::mem::transmute(m) };
        let back: Transition = unsafe { std::mem::transmute(bytes) };
        assert_eq!(back, m);
        assert_eq!(back.validate(DIMS), Ok(()));
        assert_eq!(back.obs(1).len(), 58);
        assert_eq!(back.obs(1)[5], 0.105);
        assert_eq!(back.state().len(), 174);
        assert_eq!(back.state()[173], 173.0 / 256.0);
        assert!(back.is_available(2, 9) && !back.is_available(1, 9));
        assert!(back.active() && !back.is_first() && !back.is_last());
        assert_eq!((back.actor_id, back.episode_id, back.t), (7, 42, 3));
        // Padding entries stay zero: only obs_dim are writable through obs_mut.
        assert_eq!(back.obs[1][58], 0.0);
    }

    /// `validate`'s one-pass fast path must never accept what the field-by-field checks
    /// refuse, nor refuse what they accept: corrupt well-formed messages a few bytes at a
    /// time (single bits, whole bytes, NaN/inf floats, in the used and the padding parts)
    /// and compare the two verdicts.
    #[test]
    fn fast_path_agrees_with_the_field_by_field_checks() {
        const SIZE: usize = std::mem::size_of::<Transition>();
        let mut rng = fairgne_core::rng::Rng::seed_from_u64(11);
        let (mut refused, mut accepted) = (0, 0);
        for case in 0..20_000 {
            let mut m = step();
            if case % 3 == 0 {
                m.t = 20;
                m.flags = flags::LAST | flags::TRUNCATED;
            }
            let mut bytes: [u8; SIZE] = unsafe { std::mem::transmute(m) };
            for _ in 0..=rng.index(3) {
                let at = rng.index(SIZE);
                match rng.index(4) {
                    0 => bytes[at] ^= 1 << rng.index(8),
                    1 => bytes[at] = rng.next_u64() as u8,
                    // A NaN or an infinity over a float-aligned spot of obs/state.
                    _ => {
                        const FLOATS: usize = std::mem::offset_of!(Transition, obs);
                        let float_at = FLOATS + 4 * rng.index((SIZE - FLOATS) / 4);
                        let v = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][rng.index(3)];
                        bytes[float_at..float_at + 4].copy_from_slice(&v.to_le_bytes());
                    }
                }
            }
            let m: Transition = unsafe { std::mem::transmute(bytes) };
            let verdict = m.validate(DIMS);
            assert_eq!(verdict, m.diagnose(DIMS), "case {case}");
            if verdict.is_ok() {
                accepted += 1;
            } else {
                refused += 1;
            }
        }
        // Both verdicts occur (the corruptions reach fields that matter and some that do
        // not: padding, raw ids), so the comparison is not vacuous.
        assert!(
            refused > 1000 && accepted > 1000,
            "{refused} refused, {accepted} accepted"
        );
    }

    #[test]
    fn first_and_last_messages_validate() {
        let mut first = step();
        first.t = 0;
        first.set_flag(flags::FIRST, true);
        assert_eq!(first.validate(DIMS), Ok(()));
        assert!(Transition::new(1, 1, 0, DIMS).is_first());

        let mut last = step();
        last.t = 20;
        last.actions = [0; N_AGENTS];
        last.reward = 0.0;
        last.flags = flags::LAST | flags::TERMINATED | flags::SUCCESS;
        assert_eq!(last.validate(DIMS), Ok(()));
        // A last message's actions belong to no round and are not checked against masks.
        last.actions = [200, 200, 200];
        assert_eq!(last.validate(DIMS), Ok(()));
    }

    #[test]
    fn refuses_bad_header_and_dims() {
        let mut m = step();
        m.magic = 0xdead_beef;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::BadMagic {
                found: 0xdead_beef,
                expected: TRANSITION_MAGIC
            })
        );
        let mut m = step();
        m.schema_version = 1;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::SchemaVersion {
                found: 1,
                expected: SCHEMA_VERSION
            })
        );
        let m = step();
        let wide = Dims::new(73, 219).unwrap();
        assert_eq!(
            m.validate(wide),
            Err(WireError::DimsMismatch {
                obs_dim: 58,
                state_dim: 174,
                expected_obs: 73,
                expected_state: 219
            })
        );
        // A garbage obs_dim far past the arrays is a mismatch, and the accessors clamp.
        let mut m = step();
        m.obs_dim = u32::MAX;
        assert!(matches!(
            m.validate(DIMS),
            Err(WireError::DimsMismatch { .. })
        ));
        assert_eq!(m.obs(0).len(), MAX_OBS);
        assert_eq!(
            Dims::new(74, 219),
            Err(WireError::DimsTooLarge {
                obs_dim: 74,
                state_dim: 219
            })
        );
        assert_eq!(
            Dims::new(0, 10),
            Err(WireError::DimsTooLarge {
                obs_dim: 0,
                state_dim: 10
            })
        );
        assert_eq!(
            Dims::new(73, 220),
            Err(WireError::DimsTooLarge {
                obs_dim: 73,
                state_dim: 220
            })
        );
    }

    #[test]
    fn refuses_bad_flags() {
        let mut m = step();
        m.flags |= 1 << 9;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::UnknownFlags {
                flags: (1 << 9) | flags::ACTIVE
            })
        );
        let reason = |m: &Transition| match m.validate(DIMS) {
            Err(WireError::InconsistentFlags { reason, .. }) => reason,
            other => panic!("expected InconsistentFlags, got {other:?}"),
        };
        let mut m = step();
        m.set_flag(flags::FIRST, true); // t = 3
        assert_eq!(reason(&m), "FIRST must be set exactly when t = 0");
        let mut m = step();
        m.t = 0; // FIRST missing
        assert_eq!(reason(&m), "FIRST must be set exactly when t = 0");
        let mut m = step();
        m.t = 0;
        m.flags = flags::FIRST | flags::LAST | flags::TRUNCATED;
        assert!(reason(&m).contains("cannot be LAST"));
        let mut m = step();
        m.flags = flags::LAST;
        assert_eq!(reason(&m), "LAST needs TERMINATED or TRUNCATED");
        let mut m = step();
        m.flags = flags::SUCCESS;
        assert_eq!(reason(&m), "SUCCESS needs TERMINATED or TRUNCATED");
    }

    #[test]
    fn refuses_bad_actions_and_masks() {
        let mut m = step();
        m.actions[1] = 10;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::ActionOutOfRange {
                agent: 1,
                action: 10
            })
        );
        let mut m = step();
        m.actions[1] = 4; // only agent 0 may do 4
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::ActionUnavailable {
                agent: 1,
                action: 4
            })
        );
        let mut m = step();
        m.avail[2][3] = 7;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::AvailNotBinary {
                agent: 2,
                action: 3,
                value: 7
            })
        );
        let mut m = step();
        m.avail[1] = [0; N_ACTIONS];
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NoActionAvailable { agent: 1 })
        );
    }

    #[test]
    fn refuses_a_reward_no_round_can_pay() {
        // Issue #25: twelve episodes of reward 1e300 (finite) poisoned a run.
        for r in [1e300, -1e300, 150.5, -151.0] {
            let mut m = step();
            m.reward = r;
            assert_eq!(
                m.validate(DIMS),
                Err(WireError::OutOfRange {
                    field: "reward",
                    value: r,
                    min: -150.0,
                    max: 150.0
                }),
                "{r}"
            );
        }
        for r in [150.0, -150.0, 76.0, 0.0] {
            let mut m = step();
            m.reward = r;
            assert_eq!(m.validate(DIMS), Ok(()), "{r}");
        }
        // Every task's goal lies within the bound.
        for task in [Task::RescueBreath, Task::Cpr] {
            assert!(task.goal_potential() <= Task::MAX_POTENTIAL);
        }
    }

    #[test]
    fn refuses_non_finite_and_out_of_range_values() {
        let mut m = step();
        m.reward = f64::NAN;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NonFinite {
                field: "reward",
                index: 0
            })
        );
        let mut m = step();
        m.jfi = 1.5;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::OutOfRange {
                field: "jfi",
                value: 1.5,
                min: 0.0,
                max: 1.0
            })
        );
        let mut m = step();
        m.gini = f64::INFINITY;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NonFinite {
                field: "gini",
                index: 0
            })
        );
        let mut m = step();
        m.obs[2][57] = f32::NAN;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NonFinite {
                field: "obs[2]",
                index: 57
            })
        );
        // Past obs_dim nothing is read, so nothing is checked.
        let mut m = step();
        m.obs[2][58] = f32::NAN;
        assert_eq!(m.validate(DIMS), Ok(()));
        let mut m = step();
        m.state[100] = f32::NEG_INFINITY;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NonFinite {
                field: "state",
                index: 100
            })
        );
        // Floating-point Jain's index of equal loads may land a hair above 1.
        let mut m = step();
        m.jfi = 1.0 + 1e-12;
        assert_eq!(m.validate(DIMS), Ok(()));
        // Behaviour log-probabilities: ln(p + 1e-10) of a sampled action, or 0.
        let mut m = step();
        m.logp = [-0.1, (1e-10f64).ln() as f32, 0.0];
        assert_eq!(m.validate(DIMS), Ok(()));
        m.logp[1] = f32::NAN;
        assert_eq!(
            m.validate(DIMS),
            Err(WireError::NonFinite {
                field: "logp",
                index: 1
            })
        );
        // A forged ratio exp(ln π − ln μ) must not be possible: below ln 1e-10 or above 0.
        for bad in [-1e30f32, -30.0, 0.5] {
            m.logp[1] = bad;
            assert_eq!(
                m.validate(DIMS),
                Err(WireError::OutOfRange {
                    field: "logp",
                    value: f64::from(bad),
                    min: LOGP_MIN,
                    max: LOGP_MAX
                }),
                "{bad}"
            );
        }
    }

    fn small_layout() -> AgentLayout {
        AgentLayout::new(
            AgentDims {
                obs_dim: 58,
                n_agents: 3,
                n_actions: 10,
                hidden: 4,
                last_action: false,
            },
            0,
        )
    }

    #[test]
    fn epsilon_schedule_is_linear_then_flat() {
        let h = PolicyHeader::for_agent(
            &small_layout(),
            1,
            0,
            (1.0, 0.05, 50_000),
            ACT_EPSILON_GREEDY,
        );
        assert_eq!(h.epsilon(0), 1.0);
        // 1 + (0.05 − 1)·0.5 = 0.525
        assert!((h.epsilon(25_000) - 0.525).abs() < 1e-12);
        // Exactly the learner's f64 arithmetic (which lands a hair above 0.05).
        assert_eq!(h.epsilon(50_000), 1.0 + (0.05 - 1.0) * 1.0);
        assert_eq!(h.epsilon(10_000_000), h.epsilon(50_000));
        let flat = PolicyHeader {
            eps_anneal_steps: 0,
            ..h
        };
        assert_eq!(flat.epsilon(0), 0.05);
    }

    #[test]
    fn layout_hash_tells_layouts_apart() {
        let base = small_layout();
        let h = agent_layout_hash(&base);
        assert_eq!(h, agent_layout_hash(&small_layout()));
        let mut dims = base.dims;
        dims.hidden = 5;
        assert_ne!(h, agent_layout_hash(&AgentLayout::new(dims, 0)));
        let mut dims = base.dims;
        dims.last_action = true;
        assert_ne!(h, agent_layout_hash(&AgentLayout::new(dims, 0)));
        assert_ne!(h, agent_layout_hash(&AgentLayout::new(base.dims, 8)));
    }

    #[test]
    fn policy_validation() {
        let layout = small_layout();
        // fc1 (58+3)·4+4, GRU 2·(4·12+12), fc2 4·10+10
        assert_eq!(layout.len(), 248 + 120 + 50);
        let params: Vec<f32> = (0..layout.len()).map(|i| i as f32 * 1e-3).collect();
        let h = PolicyHeader::for_agent(&layout, 3, 1000, (1.0, 0.05, 50_000), ACT_EPSILON_GREEDY);
        assert_eq!((h.param_count, h.hidden, h.obs_dim), (418, 4, 58));
        assert_eq!(validate_policy(&h, &params, 58), Ok(layout.clone()));
        let bytes: [u8; std::mem::size_of::<PolicyHeader>()] = unsafe { std::mem::transmute(h) };
        let back: PolicyHeader = unsafe { std::mem::transmute(bytes) };
        assert_eq!(back, h);

        let check = |h: PolicyHeader, p: &[f32]| validate_policy(&h, p, 58).map(|_| ());
        assert!(matches!(
            check(
                PolicyHeader {
                    magic: TRANSITION_MAGIC,
                    ..h
                },
                &params
            ),
            Err(WireError::BadMagic { .. })
        ));
        assert!(matches!(
            check(
                PolicyHeader {
                    schema_version: 0,
                    ..h
                },
                &params
            ),
            Err(WireError::SchemaVersion { found: 0, .. })
        ));
        assert_eq!(
            check(
                PolicyHeader {
                    policy_version: 0,
                    ..h
                },
                &params
            ),
            Err(WireError::ZeroPolicyVersion)
        );
        assert_eq!(
            check(
                PolicyHeader {
                    action_rule: 2,
                    ..h
                },
                &params
            ),
            Err(WireError::ActionRule { found: 2 })
        );
        assert_eq!(h.rule(0), ActionRule::EpsilonGreedy(1.0));
        let sample = PolicyHeader {
            action_rule: ACT_SAMPLE,
            ..h
        };
        assert_eq!(check(sample, &params), Ok(()));
        assert_eq!(sample.rule(0), ActionRule::Sample);
        // Weights for the 73-feature scenario offered to a 58-feature actor.
        assert!(matches!(
            validate_policy(&h, &params, 73),
            Err(WireError::NetworkShape {
                obs_dim: 58,
                expected_obs: 73,
                ..
            })
        ));
        for bad in [
            PolicyHeader { n_agents: 2, ..h },
            PolicyHeader { n_actions: 9, ..h },
            PolicyHeader { hidden: 0, ..h },
            PolicyHeader {
                hidden: 1 << 20,
                ..h
            },
            PolicyHeader {
                last_action: 2,
                ..h
            },
        ] {
            assert!(
                matches!(check(bad, &params), Err(WireError::NetworkShape { .. })),
                "{bad:?}"
            );
        }
        assert_eq!(
            check(h, &params[..417]),
            Err(WireError::ParamCount {
                header: 418,
                payload: 417
            })
        );
        // The header claims hidden 5 but counts hidden 4's parameters.
        assert_eq!(
            check(PolicyHeader { hidden: 5, ..h }, &params),
            Err(WireError::ParamCountMismatch {
                found: 418,
                expected: (58 + 3) * 5 + 5 + 2 * (5 * 15 + 15) + 5 * 10 + 10
            })
        );
        assert_eq!(
            check(
                PolicyHeader {
                    layout_hash: h.layout_hash ^ 1,
                    ..h
                },
                &params
            ),
            Err(WireError::LayoutMismatch {
                found: h.layout_hash ^ 1,
                expected: h.layout_hash
            })
        );
        let mut nan = params.clone();
        nan[7] = f32::NAN;
        assert_eq!(
            check(h, &nan),
            Err(WireError::NonFinite {
                field: "params",
                index: 7
            })
        );
        assert!(matches!(
            check(
                PolicyHeader {
                    eps_start: 2.0,
                    ..h
                },
                &params
            ),
            Err(WireError::OutOfRange {
                field: "eps_start",
                ..
            })
        ));
    }

    #[test]
    fn hello_answers() {
        let req = HelloRequest::new(5, 99, DIMS);
        let ok = req.answer(DIMS);
        assert_eq!(ok.validate(), Ok(()));
        assert_eq!((ok.status, ok.nonce, ok.actor_id), (HELLO_ACCEPTED, 99, 5));
        let wide = Dims::new(73, 219).unwrap();
        let refused = req.answer(wide);
        assert_eq!(refused.status, HELLO_DIMS_MISMATCH);
        assert_eq!((refused.obs_dim, refused.state_dim), (73, 219));
        let garbage = HelloRequest { magic: 1, ..req };
        assert_eq!(garbage.answer(DIMS).status, HELLO_BAD_REQUEST);
        let stale = HelloRequest {
            schema_version: 9,
            ..req
        };
        assert_eq!(stale.answer(DIMS).status, HELLO_BAD_REQUEST);
        let bad_reply = HelloReply { magic: 0, ..ok };
        assert!(matches!(
            bad_reply.validate(),
            Err(WireError::BadMagic { found: 0, .. })
        ));
    }
}
