//! The coordinator's state: the dual controller plus everything that must survive a
//! restart (counters, the dedup table, λ history, recent-episode window), what one batch
//! changed of it ([`Delta`], for the log in [`crate::store`]), and the snapshot format.
//!
//! Snapshot format (`<state-dir>/coordinator-state.json`): one header line
//! `fairgne-dual-state v2 <body length> <FNV-1a 64 of the body, hex>` and the JSON body.
//! A file whose length or checksum does not match, or whose JSON has unknown or missing
//! fields, is refused with its path — never silently reset.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use crate::dedup::{ActorSeen, DedupLimits, DedupRefusal};
use std::path::Path;

use anyhow::{Context as _, bail};
use fairgne_core::dual::{
    DualConfig, DualController, DualError, DualState, EpisodeBounds, EpisodeSummary,
};
use fairgne_core::hash::fnv1a64;
use serde::{Deserialize, Serialize};

/// How many λ updates the history keeps individually.
pub const HISTORY_LEN: usize = 64;

const MAGIC: &str = "fairgne-dual-state v2";
/// Before incarnations: read, and its per-actor dedup taken as incarnation 0's.
const MAGIC_V1: &str = "fairgne-dual-state v1";
/// Most recent-episode entries a replayed log keeps (the largest `stats_window`).
const MAX_WINDOW: usize = 1_000_000;

/// Settings of the service that shape the state (not the dual rule itself).
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_batch: usize,
    /// The longest episode accepted, in rounds (bounds what one report can weigh).
    pub episode_limit: u32,
    pub max_actors: usize,
    pub stats_window: usize,
    pub kkt_epsilon: f64,
    pub dedup: DedupLimits,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counters {
    pub accepted: u64,
    pub duplicates: u64,
    pub refused_episodes: u64,
    pub refused_batches: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LambdaPoint {
    pub version: u64,
    pub lambda: f64,
    pub tau: f64,
    pub g_bar: f64,
    pub update: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct History {
    pub min: f64,
    pub max: f64,
    /// Σ λ after each update (for the mean).
    pub sum: f64,
    pub recent: VecDeque<LambdaPoint>,
}

/// What the recent-episode statistics need of one accepted episode, judged with the λ and
/// τ in effect when it was accepted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecentEpisode {
    pub final_jfi: f64,
    pub success: bool,
    pub constraint_ok: bool,
    pub kkt_ok: bool,
    pub ret: f64,
    pub length: u32,
    pub lambda_lag: u64,
}

/// Everything written to disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Persisted {
    /// The dual config the state was written under (a change is logged on resume).
    pub config: DualConfig,
    pub dual: DualState,
    pub counters: Counters,
    pub dedup: BTreeMap<String, ActorSeen>,
    pub history: History,
    pub window: VecDeque<RecentEpisode>,
    /// The number of the last [`Delta`] this state includes.
    pub seq: u64,
}

/// What one batch (or refusal, or τ request) changed: the small parts whole, the touched
/// actors' dedup records whole, and what was appended to the history and the window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Delta {
    pub seq: u64,
    pub dual: DualState,
    pub counters: Counters,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub actors: Vec<(String, ActorSeen)>,
    pub history_min: f64,
    pub history_max: f64,
    pub history_sum: f64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub points: Vec<LambdaPoint>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub window: Vec<RecentEpisode>,
}

impl Persisted {
    /// Applies a logged change (recovery); `d.seq` must follow `self.seq`.
    pub fn replay(&mut self, d: Delta) {
        self.seq = d.seq;
        self.dual = d.dual;
        self.counters = d.counters;
        self.dedup.extend(d.actors);
        let h = &mut self.history;
        (h.min, h.max, h.sum) = (d.history_min, d.history_max, d.history_sum);
        h.recent.extend(d.points);
        while h.recent.len() > HISTORY_LEN {
            h.recent.pop_front();
        }
        self.window.extend(d.window);
        while self.window.len() > MAX_WINDOW {
            self.window.pop_front();
        }
    }
}

/// What changed since the last [`Coordinator::take_delta`].
#[derive(Debug, Default)]
struct Changes {
    actors: BTreeSet<String>,
    points: usize,
    window: usize,
}

/// Why a batch was refused; nothing of it was applied.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    Invalid(String),
    TooManyActors(String),
    /// An id beyond its incarnation's out-of-order window or below its first id.
    OutOfWindow(String),
    /// A report for an incarnation retired to keep the per-actor bound.
    Retired(String),
}

/// One episode summary as the wire gives it: with the reporting process's incarnation
/// (0 for clients that send none; it is deduplicated like any other).
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub incarnation: u64,
    pub summary: EpisodeSummary,
}

/// The dedup verdict on a batch: the touched actors' new records, and per report whether
/// it was a duplicate.
struct Judged {
    actors: BTreeMap<String, ActorSeen>,
    duplicate: Vec<bool>,
}

/// What one accepted batch did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchOutcome {
    pub accepted: u32,
    pub duplicates: u32,
    pub lambda: f64,
    pub version: u64,
}

/// The live state: controller + the rest of [`Persisted`].
#[derive(Debug)]
pub struct Coordinator {
    pub controller: DualController,
    pub counters: Counters,
    pub dedup: BTreeMap<String, ActorSeen>,
    pub history: History,
    pub window: VecDeque<RecentEpisode>,
    pub limits: Limits,
    pub seq: u64,
    changes: Changes,
}

impl Coordinator {
    pub fn new(cfg: DualConfig, limits: Limits) -> Result<Self, DualError> {
        let controller = DualController::new(cfg)?;
        let l0 = controller.lambda();
        Ok(Self {
            controller,
            counters: Counters::default(),
            dedup: BTreeMap::new(),
            history: History {
                min: l0,
                max: l0,
                sum: 0.0,
                recent: VecDeque::new(),
            },
            window: VecDeque::new(),
            limits,
            seq: 0,
            changes: Changes::default(),
        })
    }

    /// Continues from `dual` (a run's checkpoint), keeping the counters and dedup records:
    /// the multiplier, its version and the episodes pending for the next update are the
    /// checkpoint's. The caller has checked `dual` is newer than the current state.
    pub fn adopt_dual(&mut self, dual: DualState) -> Result<(), DualError> {
        self.controller = DualController::from_state(self.controller.config().clone(), dual)?;
        let l = self.controller.lambda();
        self.history.min = self.history.min.min(l);
        self.history.max = self.history.max.max(l);
        Ok(())
    }

    pub fn from_persisted(
        cfg: DualConfig,
        limits: Limits,
        p: Persisted,
    ) -> Result<Self, DualError> {
        let controller = DualController::from_state(cfg, p.dual)?;
        let mut window = p.window;
        while window.len() > limits.stats_window {
            window.pop_front();
        }
        Ok(Self {
            controller,
            counters: p.counters,
            dedup: p.dedup,
            history: p.history,
            window,
            limits,
            seq: p.seq,
            changes: Changes::default(),
        })
    }

    pub fn to_persisted(&self) -> Persisted {
        Persisted {
            config: self.controller.config().clone(),
            dual: self.controller.state().clone(),
            counters: self.counters.clone(),
            dedup: self.dedup.clone(),
            history: self.history.clone(),
            window: self.window.clone(),
            seq: self.seq,
        }
    }

    /// Everything changed since the last call, as the next log record.
    pub fn take_delta(&mut self) -> Delta {
        let ch = std::mem::take(&mut self.changes);
        self.seq += 1;
        let h = &self.history;
        let tail = |n: usize, len: usize| len - n.min(len);
        Delta {
            seq: self.seq,
            dual: self.controller.state().clone(),
            counters: self.counters.clone(),
            actors: ch
                .actors
                .into_iter()
                .filter_map(|a| self.dedup.get(&a).map(|s| (a, s.clone())))
                .collect(),
            history_min: h.min,
            history_max: h.max,
            history_sum: h.sum,
            points: h
                .recent
                .range(tail(ch.points, h.recent.len())..)
                .copied()
                .collect(),
            window: self
                .window
                .range(tail(ch.window, self.window.len())..)
                .copied()
                .collect(),
        }
    }

    /// Records a batch refused before it reached [`Coordinator::apply`] (e.g. too large).
    pub fn count_refused(&mut self, episodes: usize) {
        self.counters.refused_batches += 1;
        self.counters.refused_episodes += episodes as u64;
    }

    /// Validates the whole batch, then applies it: nothing is applied if any episode is
    /// invalid. `episodes` were already converted from the wire; conversion errors are
    /// refusals too (use [`Coordinator::count_refused`]).
    pub fn apply(&mut self, reports: &[Report]) -> Result<BatchOutcome, Refusal> {
        if let Err(r) = self.check(reports) {
            self.count_refused(reports.len());
            return Err(r);
        }
        let seen = match self.judge(reports) {
            Ok(seen) => seen,
            Err(r) => {
                self.count_refused(reports.len());
                return Err(r);
            }
        };
        let (mut accepted, mut duplicates) = (0u32, 0u32);
        for (r, &duplicate) in reports.iter().zip(&seen.duplicate) {
            if duplicate {
                duplicates += 1;
            } else {
                accepted += 1;
                self.count_episode(&r.summary);
            }
        }
        self.changes.actors.extend(seen.actors.keys().cloned());
        self.dedup.extend(seen.actors);
        self.counters.accepted += u64::from(accepted);
        self.counters.duplicates += u64::from(duplicates);
        Ok(BatchOutcome {
            accepted,
            duplicates,
            lambda: self.controller.lambda(),
            version: self.controller.version(),
        })
    }

    /// Phase 1: each summary on its own (shape, bounds, version) and the batch's size.
    fn check(&self, reports: &[Report]) -> Result<(), Refusal> {
        if reports.len() > self.limits.max_batch {
            return Err(Refusal::Invalid(format!(
                "episodes: batch of {} exceeds the limit of {}",
                reports.len(),
                self.limits.max_batch
            )));
        }
        let bounds = EpisodeBounds {
            gamma: self.controller.config().gamma,
            episode_limit: self.limits.episode_limit,
        };
        let newest = self.controller.version();
        for (i, Report { summary: ep, .. }) in reports.iter().enumerate() {
            ep.validate_within(&bounds)
                .map_err(|e| Refusal::Invalid(format!("episodes[{i}].{e}")))?;
            // Versions are published only once durable, so no honest actor can be ahead.
            if ep.lambda_version > newest {
                return Err(Refusal::Invalid(format!(
                    "episodes[{i}].lambda_version: {} is ahead of the newest version {newest}",
                    ep.lambda_version
                )));
            }
        }
        let new_actors: BTreeSet<&str> = reports
            .iter()
            .map(|r| r.summary.actor_id.as_str())
            .filter(|a| !self.dedup.contains_key(*a))
            .collect();
        if self.dedup.len() + new_actors.len() > self.limits.max_actors {
            return Err(Refusal::TooManyActors(format!(
                "episodes: {} new actor ids would exceed the limit of {} actors",
                new_actors.len(),
                self.limits.max_actors
            )));
        }
        Ok(())
    }

    /// Phase 2: dedup on copies of the touched actors, so a refusal changes nothing.
    fn judge(&self, reports: &[Report]) -> Result<Judged, Refusal> {
        // A new incarnation starts at the smallest id the batch has for it.
        let mut first: BTreeMap<(&str, u64), u64> = BTreeMap::new();
        for r in reports {
            let k = (r.summary.actor_id.as_str(), r.incarnation);
            let f = first.entry(k).or_insert(r.summary.episode_id);
            *f = (*f).min(r.summary.episode_id);
        }
        let seq = self.seq + 1;
        let mut actors: BTreeMap<String, ActorSeen> = BTreeMap::new();
        let mut duplicate = Vec::with_capacity(reports.len());
        for (i, r) in reports.iter().enumerate() {
            let (actor, id, inc) = (&r.summary.actor_id, r.summary.episode_id, r.incarnation);
            let seen = actors
                .entry(actor.clone())
                .or_insert_with(|| self.dedup.get(actor).cloned().unwrap_or_default());
            let f = first[&(actor.as_str(), inc)];
            match seen.record(inc, id, f, seq, self.limits.dedup) {
                Ok(d) => duplicate.push(d),
                Err(DedupRefusal::BelowFirst { first }) => {
                    return Err(Refusal::OutOfWindow(format!(
                        "episodes[{i}].episode_id: {id} is below {first}, the first id \
                         incarnation {inc} of actor {actor:?} reported"
                    )));
                }
                Err(DedupRefusal::BeyondWindow { low, window }) => {
                    return Err(Refusal::OutOfWindow(format!(
                        "episodes[{i}].episode_id: {id} is beyond the out-of-order window of \
                         {window} ids past {low}, the first id not yet counted for incarnation \
                         {inc} of actor {actor:?}; report the earlier ids or start a new incarnation"
                    )));
                }
                Err(DedupRefusal::Retired) => {
                    return Err(Refusal::Retired(format!(
                        "episodes[{i}].incarnation: {inc} of actor {actor:?} was retired (at most \
                         {} incarnations are kept per actor); start a new incarnation",
                        self.limits.dedup.max_incarnations
                    )));
                }
            }
        }
        Ok(Judged { actors, duplicate })
    }

    /// Phase 3: one accepted episode into the statistics and the dual controller.
    fn count_episode(&mut self, ep: &EpisodeSummary) {
        self.record_episode(ep);
        if let Some(u) = self.controller.observe(ep) {
            let h = &mut self.history;
            h.min = h.min.min(u.lambda);
            h.max = h.max.max(u.lambda);
            h.sum += u.lambda;
            h.recent.push_back(LambdaPoint {
                version: u.version,
                lambda: u.lambda,
                tau: u.tau,
                g_bar: u.g_bar,
                update: self.controller.state().updates,
            });
            if h.recent.len() > HISTORY_LEN {
                h.recent.pop_front();
            }
            self.changes.points += 1;
            tracing::info!(
                lambda = u.lambda,
                version = u.version,
                g_bar = u.g_bar,
                tau = u.tau,
                changed = u.changed,
                "dual update"
            );
        }
    }

    fn record_episode(&mut self, ep: &EpisodeSummary) {
        if self.limits.stats_window == 0 {
            return;
        }
        let (lambda, tau) = (self.controller.lambda(), self.controller.tau());
        self.window.push_back(RecentEpisode {
            final_jfi: ep.final_jfi,
            success: ep.success,
            constraint_ok: ep.meets(tau),
            kkt_ok: ep.kkt_holds(lambda, tau, self.limits.kkt_epsilon),
            ret: ep.ret,
            length: ep.length,
            lambda_lag: self.controller.version().saturating_sub(ep.lambda_version),
        });
        self.changes.window += 1;
        while self.window.len() > self.limits.stats_window {
            self.window.pop_front();
        }
    }

    pub fn lambda_mean(&self) -> f64 {
        let n = self.controller.state().updates;
        if n == 0 {
            self.controller.config().lambda_0
        } else {
            self.history.sum / n as f64
        }
    }
}

pub fn encode(p: &Persisted) -> anyhow::Result<Vec<u8>> {
    let body = serde_json::to_vec(p).context("serialising the coordinator state")?;
    let mut out = format!("{MAGIC} {} {:016x}\n", body.len(), fnv1a64(&body)).into_bytes();
    out.extend_from_slice(&body);
    Ok(out)
}

pub fn decode(bytes: &[u8], path: &Path) -> anyhow::Result<Persisted> {
    let shown = path.display();
    let Some(nl) = bytes.iter().position(|&b| b == b'\n') else {
        bail!("corrupt state file {shown}: no header line");
    };
    let header = std::str::from_utf8(&bytes[..nl])
        .with_context(|| format!("corrupt state file {shown}: header is not UTF-8"))?;
    let body = &bytes[nl + 1..];
    let mut parts = header.rsplitn(3, ' ');
    let (Some(sum), Some(len), Some(magic)) = (parts.next(), parts.next(), parts.next()) else {
        bail!("corrupt state file {shown}: bad header {header:?}");
    };
    if magic != MAGIC && magic != MAGIC_V1 {
        bail!("corrupt state file {shown}: expected header {MAGIC:?}, got {magic:?}");
    }
    let len: usize = len
        .parse()
        .with_context(|| format!("corrupt state file {shown}: bad length {len:?}"))?;
    if body.len() != len {
        bail!(
            "corrupt state file {shown}: body is {} bytes, header says {len} (torn write?)",
            body.len()
        );
    }
    let sum = u64::from_str_radix(sum, 16)
        .with_context(|| format!("corrupt state file {shown}: bad checksum {sum:?}"))?;
    if fnv1a64(body) != sum {
        bail!("corrupt state file {shown}: checksum mismatch");
    }
    if magic == MAGIC_V1 {
        let old: PersistedV1 =
            serde_json::from_slice(body).with_context(|| format!("corrupt state file {shown}"))?;
        return Ok(old.into());
    }
    serde_json::from_slice(body).with_context(|| format!("corrupt state file {shown}"))
}

/// The v1 body: one dedup record per actor, ids below `low` plus the set `above`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PersistedV1 {
    config: DualConfig,
    dual: DualState,
    counters: Counters,
    dedup: BTreeMap<String, SeenV1>,
    history: History,
    window: VecDeque<RecentEpisode>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SeenV1 {
    low: u64,
    above: BTreeSet<u64>,
}

impl From<PersistedV1> for Persisted {
    fn from(v: PersistedV1) -> Self {
        let dedup = v
            .dedup
            .into_iter()
            .map(|(actor, s)| {
                let mut inc = crate::dedup::IncarnationSeen::new(0, 0);
                inc.low = s.low;
                for id in s.above.into_iter().filter(|&id| id > s.low) {
                    inc.insert(id);
                }
                let mut seen = ActorSeen::default();
                seen.incarnations.insert(0, inc);
                (actor, seen)
            })
            .collect();
        Persisted {
            config: v.config,
            dual: v.dual,
            counters: v.counters,
            dedup,
            history: v.history,
            window: v.window,
            seq: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            max_batch: 4,
            episode_limit: 50,
            max_actors: 2,
            stats_window: 3,
            kkt_epsilon: 0.1,
            dedup: DedupLimits {
                window: 4096,
                max_incarnations: 4,
            },
        }
    }

    fn ep(actor: &str, id: u64, f: f64) -> Report {
        let summary = EpisodeSummary {
            actor_id: actor.into(),
            episode_id: id,
            disc_f_active: f * 10.0,
            disc_active: 10.0,
            final_jfi: f,
            success: id.is_multiple_of(2),
            ret: 1.0,
            length: 20,
            lambda_version: 0,
        };
        Report {
            incarnation: 1,
            summary,
        }
    }

    fn cfg() -> DualConfig {
        DualConfig {
            update_every: 2,
            eta: 0.1,
            ..DualConfig::default()
        }
    }

    #[test]
    fn an_episode_id_past_the_dedup_range_is_refused_and_changes_nothing() {
        let mut c = Coordinator::new(cfg(), limits()).unwrap();
        c.apply(&[ep("a", 7, 0.5)]).unwrap();
        let before = c.dedup.clone();
        let err = c.apply(&[ep("a", u64::MAX, 0.5)]).unwrap_err();
        assert!(matches!(&err, Refusal::Invalid(m) if m.starts_with("episodes[0].episode_id")));
        assert_eq!(c.dedup, before);
        assert_eq!(c.counters.accepted, 1);
        // The largest allowed id is taken, and counted once.
        let max = fairgne_core::dual::MAX_EPISODE_ID;
        // (under its own incarnation: under the first one it is far past the window).
        let mut m = ep("a", max, 0.5);
        assert!(matches!(
            c.apply(&[m.clone()]),
            Err(Refusal::OutOfWindow(_))
        ));
        m.incarnation = 2;
        c.apply(&[m.clone()]).unwrap();
        c.apply(&[m]).unwrap();
        assert_eq!((c.counters.accepted, c.counters.duplicates), (2, 1));
        assert_eq!(c.counters.refused_batches, 2);
    }

    /// Issue #18, items 1 and 10: one forged episode moved λ to λ_max; a λ version ahead
    /// of any published one was taken silently.
    #[test]
    fn forged_weights_lengths_and_future_versions_are_refused_and_change_nothing() {
        let mut c = Coordinator::new(cfg(), limits()).unwrap();
        c.apply(&[ep("a", 0, 0.5)]).unwrap();
        let before = (c.controller.state().clone(), c.dedup.clone());
        let mut forged = ep("a", 1, 0.0);
        forged.summary.disc_active = 4e9;
        forged.summary.length = u32::MAX;
        let mut heavy = ep("a", 1, 0.0);
        heavy.summary.disc_active = 18.3; // > Σ_{t<20} 0.99^t = 18.21
        let mut future = ep("a", 1, 0.5);
        future.summary.lambda_version = 1;
        for (bad, want) in [
            (
                forged,
                "episodes[0].length: must be at most the episode limit 50",
            ),
            (heavy, "episodes[0].disc_active: must be <="),
            (
                future,
                "episodes[0].lambda_version: 1 is ahead of the newest version 0",
            ),
        ] {
            match c.apply(&[bad]) {
                Err(Refusal::Invalid(m)) => assert!(m.starts_with(want), "{m}"),
                other => panic!("{want}: got {other:?}"),
            }
            assert_eq!((c.controller.state().clone(), c.dedup.clone()), before);
        }
        assert_eq!(c.counters.refused_episodes, 3);
        // The version the coordinator has published is fine.
        c.apply(&[ep("a", 1, 0.5)]).unwrap();
        let mut now = ep("a", 2, 0.5);
        now.summary.lambda_version = c.controller.version();
        assert_eq!(c.apply(&[now]).unwrap().accepted, 1);
    }

    #[test]
    fn batch_is_all_or_nothing() {
        let mut c = Coordinator::new(cfg(), limits()).unwrap();
        let mut bad = ep("a", 1, 0.5);
        bad.summary.final_jfi = 1.5;
        let err = c.apply(&[ep("a", 0, 0.5), bad]).unwrap_err();
        assert!(matches!(&err, Refusal::Invalid(m) if m.starts_with("episodes[1].final_jfi")));
        assert_eq!(c.counters.accepted, 0);
        assert!(c.dedup.is_empty());
        assert_eq!(c.controller.state().pending.len(), 0);
        assert_eq!(
            (c.counters.refused_batches, c.counters.refused_episodes),
            (1, 2)
        );
        // Over the size limit.
        let big: Vec<_> = (0..5).map(|i| ep("a", i, 0.5)).collect();
        assert!(matches!(c.apply(&big), Err(Refusal::Invalid(m)) if m.contains("limit of 4")));
        // Too many actors.
        let three = [ep("a", 0, 0.5), ep("b", 0, 0.5), ep("c", 0, 0.5)];
        assert!(matches!(c.apply(&three), Err(Refusal::TooManyActors(_))));
        assert_eq!(c.counters.accepted, 0);
    }

    #[test]
    fn duplicates_within_and_across_batches() {
        let mut c = Coordinator::new(cfg(), limits()).unwrap();
        // g = 8.5 − 5 = 3.5 per episode; the second accepted one triggers λ = 0.35.
        let o = c.apply(&[ep("a", 0, 0.5), ep("a", 0, 0.5)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.version), (1, 1, 0));
        let o = c.apply(&[ep("a", 0, 0.5), ep("a", 1, 0.5)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.version), (1, 1, 1));
        assert!((o.lambda - 0.35).abs() < 1e-12);
        assert_eq!(c.counters.duplicates, 2);
        assert_eq!(c.history.recent.len(), 1);
        // Window stats judged at acceptance: ep 2 at λ 0.35: |0.85 − 0.5|·0.35 = 0.1225 > 0.1.
        c.apply(&[ep("a", 2, 0.5)]).unwrap();
        let w: Vec<_> = c.window.iter().map(|r| r.kkt_ok).collect();
        assert_eq!(w, [true, true, false]);
    }

    #[test]
    fn encode_decode_round_trip_and_corruption() {
        let mut c = Coordinator::new(cfg(), limits()).unwrap();
        c.apply(&[ep("a", 0, 0.5), ep("a", 1, 0.9), ep("b", 7, 0.2)])
            .unwrap();
        let p = c.to_persisted();
        let bytes = encode(&p).unwrap();
        let path = Path::new("/x/state.json");
        assert_eq!(decode(&bytes, path).unwrap(), p);
        // Torn: truncated body.
        let e = decode(&bytes[..bytes.len() - 3], path).unwrap_err();
        assert!(format!("{e:#}").contains("/x/state.json"), "{e:#}");
        // Flipped byte in the body.
        let mut b = bytes.clone();
        let last = b.len() - 2;
        b[last] ^= 1;
        assert!(format!("{:#}", decode(&b, path).unwrap_err()).contains("checksum"));
        for junk in [&b""[..], b"hello\n{}"] {
            let e = format!("{:#}", decode(junk, path).unwrap_err());
            assert!(e.contains("/x/state.json"), "the error names the file: {e}");
        }
    }

    /// Issue #25: λ = 1.4250000000000003 came back from the state file as
    /// 1.4250000000000005, so one version named two λ. serde_json's `float_roundtrip` reads
    /// back every float its writer wrote, bit for bit.
    #[test]
    fn floats_read_back_bit_for_bit() {
        let c = Coordinator::new(cfg(), limits()).unwrap();
        let mut p = c.to_persisted();
        let path = Path::new("/x/state.json");
        let mut x = 1.4250000000000003f64;
        for _ in 0..2000 {
            p.dual.lambda = x;
            p.dual.integral = x / 3.0;
            let back = decode(&encode(&p).unwrap(), path).unwrap();
            assert_eq!(back.dual.lambda.to_bits(), x.to_bits(), "{x}");
            assert_eq!(back.dual.integral.to_bits(), (x / 3.0).to_bits(), "{x}");
            x = x * 1.000_000_7 + 1e-9;
        }
    }
}
