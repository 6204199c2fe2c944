//! Checkpoints: everything needed to continue a run exactly where it was.
//!
//! One file, written to a temporary name and renamed over the old one (atomic
//! on POSIX), so an interrupted write never leaves a torn checkpoint. Layout:
//! `FGNECKPT`, a little-endian u64 length and a JSON header (config, counters,
//! random streams, dual state, Adam scalars, array lengths), the f32 arrays
//! (parameters, target parameters, Adam m and v) as little-endian bytes, the
//! replay buffer as each slot's recorded actions (a few bytes per round: the
//! simulator is deterministic, so [`Episode::replay`] rebuilds observations,
//! states, masks and rewards exactly), and an FNV-1a checksum of all before it.
//! A MAPPO/IPPO checkpoint has the same frame: its header carries a `ppo` part, its
//! arrays are the policy (and its Adam m, v), the critic, the target critic (and the
//! critic's Adam m, v), and the episodes collected towards the next update follow as
//! their actions and behaviour log-probabilities.

use std::path::Path;

use fairgne_core::dual::{DualController, DualState};
use fairgne_core::hash::fnv1a64;
use fairgne_hospital::N_AGENTS;
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::ppo_learner::{PpoLearner, RunningStats};
use crate::qmix_learner::QmixLearner;
use crate::replay::{Episode, ReplayBuffer};
use crate::trainer::{Algorithm, Progress, Trainer, Window};
use fairgne_config::TrainConfig;

const MAGIC: &[u8; 8] = b"FGNECKPT";
const FORMAT: u32 = 1;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: u32,
    config_toml: String,
    progress: Progress,
    updates: u64,
    adam_step: u64,
    n_params: usize,
    dual: DualState,
    replay_capacity: usize,
    replay_next: usize,
    replay_len: usize,
    wall_s: f64,
    /// Training statistics since the last evaluation (absent in older checkpoints, which
    /// were only written right after one).
    #[serde(default)]
    window: Option<Window>,
    /// MAPPO/IPPO runs only (`n_params`, `updates` and `adam_step` are then the policy's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ppo: Option<PpoHeader>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PpoHeader {
    critic_len: usize,
    adam_critic_step: u64,
    reward_stats: RunningStats,
    pending: usize,
    /// The cost critic's Adam step (`constraint_shaping = "advantage"`); its parameters,
    /// target and Adam m, v follow the value critic's arrays.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    cost_adam_step: Option<u64>,
}

fn put_f32s(out: &mut Vec<u8>, xs: &[f32]) {
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Serialises a trainer.
pub fn encode(t: &Trainer) -> Vec<u8> {
    let (learner_len, updates, adam_step, replay, ppo) = match &t.algorithm {
        Algorithm::Qmix { learner, buffer } => (
            learner.params.len(),
            learner.updates,
            learner.adam.step,
            (buffer.capacity(), buffer.next_slot(), buffer.len()),
            None,
        ),
        Algorithm::Ppo { learner, pending } => (
            learner.policy.len(),
            learner.updates,
            learner.adam_policy.step,
            (0, 0, 0),
            Some(PpoHeader {
                critic_len: learner.critic.len(),
                adam_critic_step: learner.adam_critic.step,
                reward_stats: learner.reward_stats.clone(),
                pending: pending.len(),
                cost_adam_step: learner.cost.as_ref().map(|c| c.adam.step),
            }),
        ),
    };
    let header = Header {
        format: FORMAT,
        config_toml: t.cfg.to_toml(),
        progress: t.progress.clone(),
        updates,
        adam_step,
        n_params: learner_len,
        dual: t.dual.state().clone(),
        replay_capacity: replay.0,
        replay_next: replay.1,
        replay_len: replay.2,
        wall_s: t.wall_s(),
        window: Some(t.window().clone()),
        ppo,
    };
    let json = serde_json::to_vec(&header).expect("checkpoint header serialises");
    let mut out = Vec::with_capacity(64 + json.len() + 16 * learner_len + 160 * replay.2);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    match &t.algorithm {
        Algorithm::Qmix { learner: l, buffer } => {
            for xs in [&l.params, &l.target, &l.adam.m, &l.adam.v] {
                put_f32s(&mut out, xs);
            }
            for i in 0..buffer.len() {
                put_episode(&mut out, buffer.get(i), false);
            }
        }
        Algorithm::Ppo {
            learner: l,
            pending,
        } => put_ppo(&mut out, l, pending),
    }
    let sum = fnv1a64(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// A PPO learner's arrays (policy and its Adam, critic, target, the critic's Adam, then the
/// cost critic's when there is one) and the episodes pending towards the next update.
fn put_ppo(out: &mut Vec<u8>, l: &PpoLearner, pending: &[Episode]) {
    for xs in [
        &l.policy,
        &l.adam_policy.m,
        &l.adam_policy.v,
        &l.critic,
        &l.critic_target,
        &l.adam_critic.m,
        &l.adam_critic.v,
    ] {
        put_f32s(out, xs);
    }
    if let Some(c) = &l.cost {
        for xs in [&c.params, &c.target, &c.adam.m, &c.adam.v] {
            put_f32s(out, xs);
        }
    }
    for ep in pending {
        put_episode(out, ep, true);
    }
}

/// An episode as its length and actions (and, for MAPPO/IPPO, its behaviour log-probs).
fn put_episode(out: &mut Vec<u8>, ep: &Episode, logp: bool) {
    out.extend_from_slice(&(ep.len as u32).to_le_bytes());
    out.extend_from_slice(&ep.actions);
    if logp {
        put_f32s(out, &ep.logp);
    }
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], TrainError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| bad("truncated file"))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64, TrainError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn u32(&mut self) -> Result<u32, TrainError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, TrainError> {
        let bytes = self.take(n.checked_mul(4).ok_or_else(|| bad("array too long"))?)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
}

fn bad(what: impl Into<String>) -> TrainError {
    TrainError::Checkpoint(what.into())
}

/// The checksummed body's reader, past the header, and the header.
fn read_header(bytes: &[u8]) -> Result<(Header, Reader<'_>), TrainError> {
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return Err(bad("not a fairgne checkpoint (bad magic)"));
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    if fnv1a64(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
        return Err(bad("checksum mismatch (corrupt or truncated file)"));
    }
    let mut r = Reader { b: body, at: 8 };
    let hlen = r.u64()? as usize;
    let header: Header =
        serde_json::from_slice(r.take(hlen)?).map_err(|e| bad(format!("header: {e}")))?;
    if header.format != FORMAT {
        return Err(bad(format!(
            "format {} is not the supported {FORMAT}",
            header.format
        )));
    }
    Ok((header, r))
}

/// The multiplier's state a checkpoint was written with (λ, version, τ, the episodes
/// pending for the next update): what a coordinator resuming the run starts from.
pub fn read_dual_state(bytes: &[u8]) -> Result<DualState, TrainError> {
    Ok(read_header(bytes)?.0.dual)
}

/// Rebuilds a trainer. `cfg` is the config to continue with: it must equal the
/// checkpoint's except for `run.t_max` (a run may be extended).
pub fn decode(bytes: &[u8], cfg: TrainConfig) -> Result<Trainer, TrainError> {
    let (header, mut r) = read_header(bytes)?;
    let body = r.b;
    let saved = TrainConfig::from_toml(&header.config_toml)
        .map_err(|e| bad(format!("embedded config: {e}")))?;
    let mut cmp = saved.clone();
    // Only the length of the run and the thread count (results do not depend on it) may change.
    cmp.run.t_max = cfg.run.t_max;
    cmp.qmix.threads = cfg.qmix.threads;
    if cmp != cfg {
        return Err(bad(
            "the config differs from the one the checkpoint was written with (only run.t_max and qmix.threads may change)",
        ));
    }
    let backbone = match (cfg.algorithm.kind.is_policy_gradient(), &header.ppo) {
        (false, None) => read_qmix(&header, &mut r, &cfg)?,
        (true, Some(ph)) => read_ppo(&header, ph, &mut r, &cfg)?,
        _ => {
            return Err(bad(
                "the header's learner does not match its config's algorithm.kind",
            ));
        }
    };
    if r.at != body.len() {
        return Err(bad("trailing bytes"));
    }
    let dual = DualController::from_state(cfg.dual.clone(), header.dual)?;
    let mut t = Trainer::assemble_parts(cfg, backbone, dual, header.progress)?;
    t.wall_offset = header.wall_s;
    t.reset_window_clock();
    if let Some(w) = header.window {
        t.restore_window(w);
    }
    Ok(t)
}

fn read_episode(r: &mut Reader<'_>, cfg: &TrainConfig, logp: bool) -> Result<Episode, TrainError> {
    let len = r.u32()? as usize;
    let rounds = len
        .checked_mul(N_AGENTS)
        .ok_or_else(|| bad("episode too long"))?;
    let actions = r.take(rounds)?;
    let mut ep =
        Episode::replay(&cfg.scenario, actions).map_err(|e| bad(format!("replay episode: {e}")))?;
    if logp {
        ep.logp = r.f32s(rounds)?;
    }
    Ok(ep)
}

fn read_qmix(
    header: &Header,
    r: &mut Reader<'_>,
    cfg: &TrainConfig,
) -> Result<Algorithm, TrainError> {
    let mut learner = QmixLearner::new(
        &cfg.qmix,
        &cfg.scenario,
        &mut fairgne_core::rng::Rng::seed_from_u64(0),
    );
    if header.n_params != learner.params.len() {
        return Err(bad(format!(
            "{} parameters, the config needs {}",
            header.n_params,
            learner.params.len()
        )));
    }
    let n = header.n_params;
    learner.params = r.f32s(n)?;
    learner.target = r.f32s(n)?;
    learner.adam.m = r.f32s(n)?;
    learner.adam.v = r.f32s(n)?;
    learner.adam.step = header.adam_step;
    learner.updates = header.updates;
    if header.replay_capacity != cfg.qmix.buffer_size
        || header.replay_next >= header.replay_capacity.max(1)
        || header.replay_len > header.replay_capacity
    {
        return Err(bad("replay buffer shape does not match the config"));
    }
    let slots = (0..header.replay_len)
        .map(|_| read_episode(r, cfg, false))
        .collect::<Result<Vec<_>, _>>()?;
    let buffer = ReplayBuffer::restore(header.replay_capacity, header.replay_next, slots);
    Ok(Algorithm::Qmix { learner, buffer })
}

fn read_ppo(
    header: &Header,
    ph: &PpoHeader,
    r: &mut Reader<'_>,
    cfg: &TrainConfig,
) -> Result<Algorithm, TrainError> {
    let mut l = PpoLearner::new(
        cfg.algorithm.kind,
        &cfg.ppo,
        &cfg.scenario,
        &mut fairgne_core::rng::Rng::seed_from_u64(0),
    );
    if header.n_params != l.policy.len() || ph.critic_len != l.critic.len() {
        return Err(bad(format!(
            "{} policy and {} critic parameters, the config needs {} and {}",
            header.n_params,
            ph.critic_len,
            l.policy.len(),
            l.critic.len()
        )));
    }
    if ph.pending >= cfg.ppo.batch_size.max(1) {
        return Err(bad("more pending episodes than a batch holds"));
    }
    let (n, c) = (header.n_params, ph.critic_len);
    l.policy = r.f32s(n)?;
    l.adam_policy.m = r.f32s(n)?;
    l.adam_policy.v = r.f32s(n)?;
    l.critic = r.f32s(c)?;
    l.critic_target = r.f32s(c)?;
    l.adam_critic.m = r.f32s(c)?;
    l.adam_critic.v = r.f32s(c)?;
    l.adam_policy.step = header.adam_step;
    l.adam_critic.step = ph.adam_critic_step;
    l.updates = header.updates;
    l.reward_stats = ph.reward_stats.clone();
    match (&mut l.cost, ph.cost_adam_step) {
        (Some(cc), Some(step)) => {
            cc.params = r.f32s(c)?;
            cc.target = r.f32s(c)?;
            cc.adam.m = r.f32s(c)?;
            cc.adam.v = r.f32s(c)?;
            cc.adam.step = step;
        }
        (None, None) => {}
        (Some(_), None) => return Err(bad("the config has a cost critic, the checkpoint none")),
        (None, Some(_)) => return Err(bad("the checkpoint has a cost critic, the config none")),
    }
    let pending = (0..ph.pending)
        .map(|_| read_episode(r, cfg, true))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Algorithm::Ppo {
        learner: l,
        pending,
    })
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    fairgne_core::durable::write_atomic(path, bytes).map_err(|e| TrainError::Io {
        path: path.to_path_buf(),
        error: e,
    })
}
