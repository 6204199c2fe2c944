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

use std::io::Write;
use std::path::Path;

use fairgne_core::dual::{DualController, DualState};
use fairgne_hospital::N_AGENTS;
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::learner::Learner;
use crate::replay::{Episode, ReplayBuffer};
use crate::trainer::{Progress, Trainer, Window};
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
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn put_f32s(out: &mut Vec<u8>, xs: &[f32]) {
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Serialises a trainer.
pub fn encode(t: &Trainer) -> Vec<u8> {
    let l = &t.learner;
    let header = Header {
        format: FORMAT,
        config_toml: t.cfg.to_toml(),
        progress: t.progress.clone(),
        updates: l.updates,
        adam_step: l.adam.step,
        n_params: l.params.len(),
        dual: t.dual.state().clone(),
        replay_capacity: t.buffer.capacity(),
        replay_next: t.buffer.next_slot(),
        replay_len: t.buffer.len(),
        wall_s: t.wall_s(),
        window: Some(t.window().clone()),
    };
    let json = serde_json::to_vec(&header).expect("checkpoint header serialises");
    let mut out = Vec::with_capacity(64 + json.len() + 16 * l.params.len() + 160 * t.buffer.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for xs in [&l.params, &l.target, &l.adam.m, &l.adam.v] {
        put_f32s(&mut out, xs);
    }
    for i in 0..t.buffer.len() {
        let ep = t.buffer.get(i);
        out.extend_from_slice(&(ep.len as u32).to_le_bytes());
        out.extend_from_slice(&ep.actions);
    }
    let sum = fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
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
    if fnv1a(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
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
    let mut learner = Learner::new(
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
    let mut slots = Vec::with_capacity(header.replay_len);
    for _ in 0..header.replay_len {
        let len = r.u32()? as usize;
        let actions = r.take(
            len.checked_mul(N_AGENTS)
                .ok_or_else(|| bad("episode too long"))?,
        )?;
        slots.push(
            Episode::replay(&cfg.scenario, actions)
                .map_err(|e| bad(format!("replay episode: {e}")))?,
        );
    }
    if r.at != body.len() {
        return Err(bad("trailing bytes"));
    }
    if header.replay_capacity != cfg.qmix.buffer_size
        || header.replay_next >= header.replay_capacity.max(1)
    {
        return Err(bad("replay buffer shape does not match the config"));
    }
    let buffer = ReplayBuffer::restore(header.replay_capacity, header.replay_next, slots);
    let dual = DualController::from_state(cfg.dual.clone(), header.dual)?;
    let mut t = Trainer::assemble_parts(cfg, learner, Some(buffer), dual, header.progress)?;
    t.wall_offset = header.wall_s;
    t.reset_window_clock();
    if let Some(w) = header.window {
        t.restore_window(w);
    }
    Ok(t)
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    let io = |e| TrainError::Io {
        path: tmp.clone(),
        error: e,
    };
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| TrainError::Io {
        path: path.to_path_buf(),
        error: e,
    })
}
