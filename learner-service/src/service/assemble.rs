//! Episodes from the per-step transition stream, keyed by (actor id, episode id).
//!
//! The invariant this module keeps: *an episode is handed on only when every message
//! `t = 0, 1, …, T` arrived in order and the last one closed it*. Anything else — a gap,
//! a restart of the same key, a message after the end, an episode longer than the
//! scenario allows, an actor that vanished, an episode that went quiet — discards the
//! partial episode and counts it by reason. Messages reaching here already passed
//! `Transition::validate` (the subscriber drops and counts malformed ones).

use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use fairgne_learner::replay::Episode;
use fairgne_learner::trainer::Played;
use fairgne_transport::wire::{N_ACTIONS, N_AGENTS, Transition};

/// Why a partial episode was thrown away.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Discard {
    /// A message with `t` other than the next one expected.
    Gap,
    /// A new `t = 0` for a key whose episode was still open.
    Restarted,
    /// A step message after the step that ended the episode.
    AfterEnd,
    /// More rounds than the scenario's episode limit.
    TooLong,
    /// No message for the idle timeout.
    Timeout,
    /// The actor's iceoryx2 node died.
    ActorGone,
    /// Messages of an episode whose start this learner never saw (it started, or the
    /// stream was lost, before this learner connected).
    MissedStart,
    /// A new start of an episode this learner already handed on whole: a replay (the same
    /// episode sent twice, or forged), never trained twice.
    Replayed,
    /// A new start beyond the open-episode limits (per actor, or in total): refused, so a
    /// flood of opened episodes cannot grow the learner without bound.
    OverLimit,
}

impl Discard {
    pub const ALL: [Discard; 9] = [
        Discard::Gap,
        Discard::Restarted,
        Discard::AfterEnd,
        Discard::TooLong,
        Discard::Timeout,
        Discard::ActorGone,
        Discard::MissedStart,
        Discard::Replayed,
        Discard::OverLimit,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Discard::Gap => "gap",
            Discard::Restarted => "restarted",
            Discard::AfterEnd => "after_end",
            Discard::TooLong => "too_long",
            Discard::Timeout => "timeout",
            Discard::ActorGone => "actor_gone",
            Discard::MissedStart => "missed_start",
            Discard::Replayed => "replayed",
            Discard::OverLimit => "over_limit",
        }
    }
}

/// A complete episode, ready to train on.
#[derive(Debug, Clone)]
pub struct Completed {
    pub actor_id: u32,
    pub episode_id: u64,
    pub episode: Episode,
    pub played: Played,
    /// The λ the learner held when the episode's first message arrived.
    pub lambda_at_start: f64,
    /// Policy and λ versions of the first round (staleness metrics).
    pub policy_version: u64,
    pub lambda_version: u64,
}

/// One discarded partial episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Discarded {
    pub actor_id: u32,
    pub episode_id: u64,
    pub reason: Discard,
    /// Messages of it that had arrived.
    pub messages: u32,
}

#[derive(Debug)]
struct Partial {
    ep: Episode,
    /// The `t` the next message must carry.
    next_t: u32,
    /// The step that ended the episode arrived (only `LAST` may follow).
    ended: bool,
    success: bool,
    ret: f64,
    last_seen: Instant,
    lambda_at_start: f64,
    policy_version: u64,
    lambda_version: u64,
}

/// Bounds the set of keys remembered as "start missed" (so a long orphan fragment counts
/// once); cleared when full — the worst case is counting one fragment twice.
const MAX_ORPHAN_KEYS: usize = 4096;

/// Default open-episode limits: per actor (an actor runs one episode per environment) and
/// in total (`--max-open-per-actor`, `--max-open-episodes`).
pub const DEFAULT_MAX_OPEN_PER_ACTOR: usize = 256;
pub const DEFAULT_MAX_OPEN: usize = 4096;

/// Episode ids remembered per actor as handed on; older ones fold into [`Done::floor`].
const DONE_WINDOW: usize = 4096;

/// One actor's episodes already handed on: every id below `floor`, and those in `ids`.
/// An honest actor's ids only grow (a start time in µs plus a counter), so folding the
/// oldest into the floor never refuses one of its new episodes.
#[derive(Debug, Default, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Done {
    floor: u64,
    ids: std::collections::BTreeSet<u64>,
}

impl Done {
    fn contains(&self, id: u64) -> bool {
        id < self.floor || self.ids.contains(&id)
    }

    fn insert(&mut self, id: u64) {
        self.ids.insert(id);
        while self.ids.len() > DONE_WINDOW {
            if let Some(oldest) = self.ids.pop_first() {
                self.floor = self.floor.max(oldest.saturating_add(1));
            }
        }
    }
}

#[derive(Debug)]
pub struct Assembler {
    obs_dim: usize,
    state_dim: usize,
    /// Most rounds an episode may have.
    episode_limit: u32,
    open: HashMap<(u32, u64), Partial>,
    orphans: HashSet<(u32, u64)>,
    /// Messages that belonged to no open episode.
    pub orphan_messages: u64,
    /// Per actor id, the episodes already handed on (exactly once).
    done: HashMap<u32, Done>,
    /// Most episodes open at once for one actor id, and in total.
    max_open_per_actor: usize,
    max_open: usize,
    /// Copy each step's behaviour log-probabilities into the episode (MAPPO/IPPO).
    keep_logp: bool,
}

impl Assembler {
    pub fn new(obs_dim: usize, state_dim: usize, episode_limit: u32) -> Self {
        Self {
            obs_dim,
            state_dim,
            episode_limit,
            open: HashMap::new(),
            orphans: HashSet::new(),
            orphan_messages: 0,
            done: HashMap::new(),
            max_open_per_actor: DEFAULT_MAX_OPEN_PER_ACTOR,
            max_open: DEFAULT_MAX_OPEN,
            keep_logp: false,
        }
    }

    /// Also assembles `Episode::logp` from the messages' `logp` (for a policy-gradient
    /// learner; QMIX's episodes leave it empty, as in-process).
    pub fn keeping_logp(mut self, keep: bool) -> Self {
        self.keep_logp = keep;
        self
    }

    /// The open-episode limits: per actor id and in total (each at least 1).
    pub fn open_limits(mut self, per_actor: usize, total: usize) -> Self {
        self.max_open_per_actor = per_actor.max(1);
        self.max_open = total.max(1);
        self
    }

    /// The episodes handed on, per actor id (saved beside a checkpoint, so a replay after
    /// a restart is refused too).
    pub fn handed_on(&self) -> &HashMap<u32, Done> {
        &self.done
    }

    /// Takes back what [`handed_on`](Self::handed_on) saved.
    pub fn restore_handed_on(&mut self, done: HashMap<u32, Done>) {
        self.done = done;
    }

    /// Episodes in progress.
    pub fn open_episodes(&self) -> usize {
        self.open.len()
    }

    /// Takes one validated message. A completed episode goes to `done`, a discarded one to
    /// `discarded`. `lambda` is the learner's λ now (recorded at an episode's start).
    pub fn push(
        &mut self,
        m: &Transition,
        now: Instant,
        lambda: f64,
        done: &mut Vec<Completed>,
        discarded: &mut Vec<Discarded>,
    ) {
        let key = (m.actor_id, m.episode_id);
        if m.is_first() && !self.begin(key, m, now, lambda, discarded) {
            return;
        }
        let Some(mut p) = self.open.remove(&key) else {
            self.orphan_message(key, m, discarded);
            return;
        };
        if let Some((why, rest_is_orphan)) = self.out_of_order(&p, m) {
            discarded.push(self.discard(key, p, why));
            if rest_is_orphan {
                // The rest of this episode is an orphan fragment; don't count it again.
                self.orphans.insert(key);
            }
            return;
        }
        p.last_seen = now;
        self.observe(&mut p.ep, m);
        if m.is_last() {
            done.push(self.complete(key, p, m));
            return;
        }
        self.append_step(&mut p, m);
        self.open.insert(key, p);
    }

    /// An episode's first message: refused as a replay or over the open-episode limit
    /// (false), else opened, discarding an episode open under the same key as restarted.
    fn begin(
        &mut self,
        key: (u32, u64),
        m: &Transition,
        now: Instant,
        lambda: f64,
        discarded: &mut Vec<Discarded>,
    ) -> bool {
        if self.refused_replay(key, discarded) || self.refused_over_limit(key, discarded) {
            return false;
        }
        if let Some(old) = self.open.remove(&key) {
            discarded.push(self.discard(key, old, Discard::Restarted));
        }
        self.orphans.remove(&key);
        let p = Partial {
            ep: Episode::default(),
            next_t: 0,
            ended: false,
            success: false,
            ret: 0.0,
            last_seen: now,
            lambda_at_start: lambda,
            policy_version: m.policy_version,
            lambda_version: m.lambda_version,
        };
        self.open.insert(key, p);
        true
    }

    /// A message of no open episode: counted once per fragment, at its end or at its first
    /// message.
    fn orphan_message(&mut self, key: (u32, u64), m: &Transition, discarded: &mut Vec<Discarded>) {
        self.orphan_messages += 1;
        if self.orphans.len() >= MAX_ORPHAN_KEYS {
            self.orphans.clear();
        }
        if m.is_last() {
            if !self.orphans.remove(&key) {
                discarded.push(orphan(key, 1));
            }
        } else if self.orphans.insert(key) {
            discarded.push(orphan(key, 1));
        }
    }

    /// Why `m` cannot continue the open episode `p`, if it cannot, and whether the
    /// episode's later messages are then an orphan fragment.
    fn out_of_order(&self, p: &Partial, m: &Transition) -> Option<(Discard, bool)> {
        if m.t != p.next_t {
            return Some((Discard::Gap, !m.is_last()));
        }
        if p.ended && !m.is_last() {
            return Some((Discard::AfterEnd, true));
        }
        if !p.ended && m.is_last() {
            // validate() guarantees LAST carries an end flag, but the previous step did not.
            return Some((Discard::Gap, false));
        }
        if !m.is_last() && p.next_t >= self.episode_limit {
            return Some((Discard::TooLong, true));
        }
        None
    }

    /// A step message: round t's actions and outcome, appended to the open episode.
    fn append_step(&self, p: &mut Partial, m: &Transition) {
        let e = &mut p.ep;
        e.len += 1;
        e.actions.extend_from_slice(&m.actions);
        if self.keep_logp {
            e.logp.extend_from_slice(&m.logp);
        }
        e.reward.push(m.reward);
        e.jfi.push(m.jfi);
        e.gini.push(m.gini);
        e.active.push(m.active());
        // In-process sums the return round by round in the same order.
        p.ret += m.reward;
        if m.terminated() || m.truncated() {
            p.ended = true;
            p.success = m.success();
            e.terminated = m.terminated();
        }
        p.next_t += 1;
    }

    /// Hands on the episode `p` that message `m` closed, and remembers it as handed on.
    fn complete(&mut self, key: (u32, u64), p: Partial, m: &Transition) -> Completed {
        self.done.entry(key.0).or_default().insert(key.1);
        let ep = p.ep;
        let played = Played {
            ret: p.ret,
            len: ep.len as u32,
            success: p.success,
            final_jfi: *ep.jfi.last().expect("an ended episode has a round"),
            workloads: m.workloads,
        };
        Completed {
            actor_id: key.0,
            episode_id: key.1,
            episode: ep,
            played,
            lambda_at_start: p.lambda_at_start,
            policy_version: p.policy_version,
            lambda_version: p.lambda_version,
        }
    }

    /// Whether `key` was already handed on; if so its new start is discarded as a replay and
    /// the rest of it becomes a fragment counted with it.
    fn refused_replay(&mut self, key: (u32, u64), discarded: &mut Vec<Discarded>) -> bool {
        if !self.done.get(&key.0).is_some_and(|d| d.contains(key.1)) {
            return false;
        }
        discarded.push(Discarded {
            actor_id: key.0,
            episode_id: key.1,
            reason: Discard::Replayed,
            messages: 1,
        });
        self.orphans.insert(key);
        true
    }

    /// Whether a new start of `key` would pass the open-episode limits (a restart of an
    /// open key replaces it, so it always passes); if not it is discarded with its rest.
    fn refused_over_limit(&mut self, key: (u32, u64), discarded: &mut Vec<Discarded>) -> bool {
        if self.open.contains_key(&key) {
            return false;
        }
        let of_actor = self.open.keys().filter(|k| k.0 == key.0).count();
        if self.open.len() < self.max_open && of_actor < self.max_open_per_actor {
            return false;
        }
        discarded.push(Discarded {
            actor_id: key.0,
            episode_id: key.1,
            reason: Discard::OverLimit,
            messages: 1,
        });
        self.orphans.insert(key);
        true
    }

    /// Appends the observation step a message carries (before round `t`, or after the last).
    fn observe(&self, e: &mut Episode, m: &Transition) {
        for a in 0..N_AGENTS {
            e.obs.extend_from_slice(&m.obs(a)[..self.obs_dim]);
        }
        for a in 0..N_AGENTS {
            e.avail.extend((0..N_ACTIONS).map(|u| m.is_available(a, u)));
        }
        e.state.extend_from_slice(&m.state()[..self.state_dim]);
    }

    fn discard(&self, key: (u32, u64), p: Partial, reason: Discard) -> Discarded {
        Discarded {
            actor_id: key.0,
            episode_id: key.1,
            reason,
            messages: p.next_t,
        }
    }

    /// Actor ids with an episode open.
    pub fn open_actor_ids(&self) -> HashSet<u32> {
        self.open.keys().map(|k| k.0).collect()
    }

    /// Discards every open episode of `actor_id` (its process died).
    pub fn actor_gone(&mut self, actor_id: u32, discarded: &mut Vec<Discarded>) {
        let keys: Vec<_> = self
            .open
            .keys()
            .filter(|k| k.0 == actor_id)
            .copied()
            .collect();
        for key in keys {
            let p = self.open.remove(&key).expect("key listed above");
            discarded.push(self.discard(key, p, Discard::ActorGone));
        }
    }

    /// Discards episode `episode_id` of `actor_id` if it is open (its remote stream ended
    /// with it unfinished).
    pub fn episode_gone(&mut self, actor_id: u32, episode_id: u64, discarded: &mut Vec<Discarded>) {
        let key = (actor_id, episode_id);
        if let Some(p) = self.open.remove(&key) {
            discarded.push(self.discard(key, p, Discard::ActorGone));
        }
    }

    /// Discards open episodes with no message for `idle`. Call it only after the stream was
    /// drained, so a message waiting in shared memory is not mistaken for silence.
    pub fn expire(&mut self, now: Instant, idle: Duration, discarded: &mut Vec<Discarded>) {
        let keys: Vec<_> = self
            .open
            .iter()
            .filter(|(_, p)| now.saturating_duration_since(p.last_seen) >= idle)
            .map(|(k, _)| *k)
            .collect();
        for key in keys {
            let p = self.open.remove(&key).expect("key listed above");
            discarded.push(self.discard(key, p, Discard::Timeout));
        }
    }

    /// Pushes back the idle clock of every open episode (after the learner itself was busy
    /// and did not read the stream, e.g. during an evaluation).
    pub fn touch_all(&mut self, now: Instant) {
        for p in self.open.values_mut() {
            p.last_seen = now;
        }
    }
}

fn orphan(key: (u32, u64), messages: u32) -> Discarded {
    Discarded {
        actor_id: key.0,
        episode_id: key.1,
        reason: Discard::MissedStart,
        messages,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fairgne_transport::wire::{Dims, flags};

    const DIMS: Dims = Dims {
        obs_dim: 2,
        state_dim: 6,
    };

    /// Message `t` of an episode of `len` rounds; round t's reward is t + 1, F = 0.1·(t+1).
    fn msg(actor: u32, ep: u64, t: u32, len: u32) -> Transition {
        let mut m = Transition::new(actor, ep, t, DIMS);
        for a in 0..N_AGENTS {
            let mut avail = [false; N_ACTIONS];
            avail[0] = true;
            avail[a + 1] = true;
            m.set_avail(a, &avail);
            m.obs_mut(a).fill((t * 10 + a as u32) as f32 / 1024.0);
        }
        m.state_mut().fill(t as f32 / 1024.0);
        if t < len {
            m.actions = [1, 2, 0];
            m.logp = [-0.5 * t as f32, -1.0, 0.0];
            m.reward = f64::from(t + 1);
            m.jfi = 0.1 * f64::from(t + 1);
            m.gini = 0.05;
            m.set_flag(flags::ACTIVE, t > 0);
        }
        if t + 1 >= len {
            m.set_flag(flags::TERMINATED, true);
            m.set_flag(flags::SUCCESS, true);
            m.jfi = 0.1 * f64::from(len);
        }
        if t == len {
            m.set_flag(flags::LAST, true);
        }
        assert_eq!(m.validate(DIMS), Ok(()), "test message t={t}");
        m
    }

    fn feed(a: &mut Assembler, ms: &[Transition]) -> (Vec<Completed>, Vec<Discarded>) {
        let (mut done, mut gone) = (Vec::new(), Vec::new());
        for m in ms {
            a.push(m, Instant::now(), 0.5, &mut done, &mut gone);
        }
        (done, gone)
    }

    fn episode(actor: u32, ep: u64, len: u32) -> Vec<Transition> {
        (0..=len).map(|t| msg(actor, ep, t, len)).collect()
    }

    #[test]
    fn a_complete_episode_is_assembled_like_the_in_process_recorder() {
        let mut a = Assembler::new(2, 6, 20);
        let (done, gone) = feed(&mut a, &episode(3, 7, 2));
        assert!(gone.is_empty());
        assert_eq!(done.len(), 1);
        let c = &done[0];
        assert_eq!((c.actor_id, c.episode_id, c.lambda_at_start), (3, 7, 0.5));
        let e = &c.episode;
        assert_eq!(e.len, 2);
        // 3 observation steps × 3 agents × 2 features; t=2, agent 1 → 21 / 1024.
        assert_eq!(e.obs.len(), 18);
        assert_eq!(e.obs[2 * 6 + 2], 21.0 / 1024.0);
        assert_eq!(
            e.state,
            [0.0; 6]
                .iter()
                .chain(&[1.0 / 1024.0; 6])
                .chain(&[2.0 / 1024.0; 6])
                .copied()
                .collect::<Vec<_>>()
        );
        assert_eq!(e.avail.len(), 3 * 3 * 10);
        assert!(e.avail[0] && e.avail[1] && !e.avail[2] && e.avail[10 + 2]);
        assert_eq!(e.actions, [1, 2, 0, 1, 2, 0]);
        assert_eq!(e.reward, [1.0, 2.0]);
        assert_eq!(e.active, [false, true]);
        assert!(e.terminated);
        assert_eq!(c.played.ret, 3.0);
        assert_eq!(c.played.len, 2);
        assert!(c.played.success);
        assert_eq!(c.played.final_jfi, 0.2);
        assert_eq!(a.open_episodes(), 0);
        // QMIX's episodes carry no log-probabilities; a policy-gradient learner's do.
        assert!(e.logp.is_empty());
        let mut a = Assembler::new(2, 6, 20).keeping_logp(true);
        let (done, _) = feed(&mut a, &episode(3, 7, 2));
        assert_eq!(done[0].episode.logp, [0.0, -1.0, 0.0, -0.5, -1.0, 0.0]);
    }

    #[test]
    fn interleaved_episodes_of_several_actors_assemble_independently() {
        let mut a = Assembler::new(2, 6, 20);
        let (e1, e2) = (episode(0, 1, 3), episode(1, 1, 2));
        let mut ms = Vec::new();
        for t in 0..4 {
            ms.push(e1[t]);
            if t < 3 {
                ms.push(e2[t]);
            }
        }
        let (done, gone) = feed(&mut a, &ms);
        assert!(gone.is_empty());
        let keys: Vec<_> = done.iter().map(|c| (c.actor_id, c.episode.len)).collect();
        assert_eq!(keys, [(1, 2), (0, 3)]);
    }

    #[test]
    fn gaps_restarts_and_missed_starts_are_discarded_and_counted_once() {
        let mut a = Assembler::new(2, 6, 20);
        let e = episode(0, 5, 4);
        // t = 2 is lost: a gap; the rest of the episode is one fragment, not counted again.
        let ms = [e[0], e[1], e[3], e[4]];
        let (done, gone) = feed(&mut a, &ms);
        assert!(done.is_empty());
        assert_eq!(gone.len(), 1);
        assert_eq!((gone[0].reason, gone[0].messages), (Discard::Gap, 2));
        // A learner that joins mid-episode: one missed-start discard for the fragment.
        let (done, gone) = feed(&mut a, &episode(1, 9, 3)[1..]);
        assert!(done.is_empty());
        assert_eq!(
            gone.iter().map(|d| d.reason).collect::<Vec<_>>(),
            [Discard::MissedStart]
        );
        // The gap's closing message and the fragment's three.
        assert_eq!(a.orphan_messages, 1 + 3);
        // The same key restarted at t = 0 before its end.
        let e = episode(2, 1, 3);
        let (done, gone) = feed(&mut a, &[e[0], e[1], e[0], e[1], e[2], e[3]]);
        assert_eq!(
            gone.iter().map(|d| d.reason).collect::<Vec<_>>(),
            [Discard::Restarted]
        );
        assert_eq!(done.len(), 1);
    }

    #[test]
    fn too_long_after_end_vanished_actors_and_timeouts_are_discarded() {
        let mut a = Assembler::new(2, 6, 2);
        // Limit 2 rounds: the third step is refused.
        let long = episode(0, 1, 3);
        let (done, gone) = feed(&mut a, &long);
        assert!(done.is_empty());
        assert_eq!(gone[0].reason, Discard::TooLong);
        // A step after the ending step.
        let mut a = Assembler::new(2, 6, 20);
        let e = episode(0, 2, 2);
        let mut extra = msg(0, 2, 2, 5);
        extra.flags &= !flags::LAST;
        let (_, gone) = feed(&mut a, &[e[0], e[1], extra]);
        assert_eq!(gone[0].reason, Discard::AfterEnd);
        // Actor 4 dies with two episodes open; actor 5's stays.
        let (_, gone) = feed(&mut a, &[msg(4, 1, 0, 9), msg(4, 2, 0, 9), msg(5, 1, 0, 9)]);
        assert!(gone.is_empty());
        let mut gone = Vec::new();
        a.actor_gone(4, &mut gone);
        assert_eq!(gone.len(), 2);
        assert!(
            gone.iter()
                .all(|d| d.reason == Discard::ActorGone && d.actor_id == 4)
        );
        assert_eq!(a.open_episodes(), 1);
        // Quiet for longer than the timeout.
        let later = Instant::now() + Duration::from_secs(10);
        let mut gone = Vec::new();
        a.expire(later, Duration::from_secs(60), &mut gone);
        assert!(gone.is_empty());
        a.expire(later, Duration::from_secs(5), &mut gone);
        assert_eq!(gone.len(), 1);
        assert_eq!((gone[0].actor_id, gone[0].reason), (5, Discard::Timeout));
        // Its late messages are a fragment now.
        let (done, gone) = feed(&mut a, &episode(5, 1, 9)[1..]);
        assert!(done.is_empty());
        assert_eq!(gone.len(), 1);
    }

    /// Issue #25: the same complete episode sent twice was trained twice and advanced t_env
    /// twice. Now the second start is refused as a replay, its rest counted with it.
    #[test]
    fn an_episode_is_handed_on_exactly_once() {
        let mut a = Assembler::new(2, 6, 20);
        let e = episode(3, 7, 2);
        let (done, gone) = feed(&mut a, &e);
        assert_eq!((done.len(), gone.len()), (1, 0));
        let (done, gone) = feed(&mut a, &e);
        assert!(done.is_empty(), "a replay is never handed on");
        assert_eq!(
            gone.iter()
                .map(|d| (d.reason, d.messages))
                .collect::<Vec<_>>(),
            [(Discard::Replayed, 1)],
            "counted once, the fragment with it"
        );
        // Another actor may use the same episode id; the next episode of actor 3 trains.
        let (done, _) = feed(&mut a, &episode(4, 7, 2));
        assert_eq!(done.len(), 1);
        let (done, _) = feed(&mut a, &episode(3, 8, 2));
        assert_eq!(done.len(), 1);
        // Past the window the oldest ids fold into the floor and stay refused.
        let mut a = Assembler::new(2, 6, 20);
        for id in 0..(DONE_WINDOW as u64 + 10) {
            let (done, _) = feed(&mut a, &episode(1, 100 + id, 1));
            assert_eq!(done.len(), 1);
        }
        let (done, gone) = feed(&mut a, &episode(1, 100, 1));
        assert!(done.is_empty());
        assert_eq!(gone[0].reason, Discard::Replayed);
        assert_eq!(a.done[&1].ids.len(), DONE_WINDOW);
    }

    /// Issue #25: 64,000 episodes opened on one stream were all accepted (RSS 26 → 205 MB).
    #[test]
    fn episodes_beyond_the_open_limits_are_refused_and_counted() {
        let mut a = Assembler::new(2, 6, 20).open_limits(2, 3);
        let starts = |a: &mut Assembler, actor, ids: std::ops::Range<u64>| {
            let ms: Vec<_> = ids.map(|id| msg(actor, id, 0, 5)).collect();
            feed(a, &ms).1
        };
        // Actor 1: two open, the third refused (its rest counted with it).
        let gone = starts(&mut a, 1, 0..3);
        assert_eq!(
            gone.iter()
                .map(|d| (d.episode_id, d.reason))
                .collect::<Vec<_>>(),
            [(2, Discard::OverLimit)]
        );
        let (_, gone) = feed(&mut a, &episode(1, 2, 5)[1..]);
        assert!(
            gone.is_empty(),
            "the refused episode's rest is not counted again"
        );
        // Actor 2 takes the last of the total; actor 3 is refused by the total.
        assert!(starts(&mut a, 2, 0..1).is_empty());
        assert_eq!(starts(&mut a, 3, 0..1)[0].reason, Discard::OverLimit);
        assert_eq!(a.open_episodes(), 3);
        // A restart of an open key is not a new episode: it passes.
        let gone = starts(&mut a, 1, 0..1);
        assert_eq!(gone[0].reason, Discard::Restarted);
        // Finishing one frees room.
        let (done, _) = feed(&mut a, &episode(2, 0, 5)[1..]);
        assert_eq!(done.len(), 1);
        assert!(starts(&mut a, 3, 1..2).is_empty());
    }
}
