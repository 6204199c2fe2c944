//! QMIX's target pass, once per replayed episode per target copy.
//!
//! The target network's per-step Q-values over an episode (every action: the bootstrap
//! action is the online argmax, which changes every update) and its hypernetworks on the
//! episode's next states depend only on the target weights and the episode. Between two hard
//! copies (`qmix.target_update_interval` updates) the same episode is often sampled again
//! (at 50k steps about half of the sampled episodes were sampled since the last copy of
//! every 25 updates, four in five with a copy every 100), so each is computed on its first
//! use and copied after.
//!
//! The copies are the forward's own bits: every row of every product is one FMA chain per
//! element whatever the other rows are (`fairgne_core::sgemm`), and the GRU, the ReLUs and
//! the hypernetworks are row by row, so an episode's target outputs are the same in any
//! batch. The memo holds what the target forward wrote, and is dropped when the target
//! weights change (compared bit for bit each update, so any write to them counts, not only
//! the learner's copy). It is a cache: nothing of it is checkpointed.
//!
//! Memory: per episode of T transitions, `(T+1)·n·A` Q-values and `T·(2E + nE + 1)` mix
//! inputs: at the task's shapes (n 3, A 10, E 32) 9,580 floats (37 KiB) for T = 50. Only
//! episodes sampled since the last copy are held (at most `target_update_interval ×
//! batch_size`: 800 by default, 3,200 with a target copied every 100 updates), and never
//! more than [`MAX_HELD_FLOATS`] (64 MiB of f32): past that, episodes not held are computed
//! every time, as without the memo.

use std::collections::HashMap;

use fairgne_core::real::Real;

use crate::mixer::{HyperCache, hyper_forward};
use crate::qmix::QmixLayout;
use crate::recurrent::{AgentCache, Keep, Packed, agent_forward, resize};

/// The most floats the memo holds (64 MiB of f32).
pub(crate) const MAX_HELD_FLOATS: usize = 16 << 20;

/// One episode's target outputs.
#[derive(Debug, Clone)]
struct Entry<T> {
    /// Observation step by step, agent by agent: the A Q-values (`(T+1)·n·A`).
    q: Vec<T>,
    /// Transition by transition: the mix inputs on s_{t+1} (`HyperCache::read_mix_row`).
    mix: Vec<T>,
}

/// The target outputs of the episodes seen since the target weights last changed, by
/// episode key (`ReplayBuffer::key`).
#[derive(Debug, Clone, Default)]
pub(crate) struct TargetMemo<T> {
    /// The target weights the entries were computed with.
    weights: Vec<T>,
    entries: HashMap<u64, Entry<T>>,
    held: usize,
    /// Episodes whose outputs came from the memo / were computed, since the learner began.
    pub(crate) hits: u64,
    pub(crate) misses: u64,
    /// The episodes not held, packed (their rows copied from the batch's packing), and the
    /// target's forward over them.
    pk: Packed<T>,
    agent: AgentCache<T>,
    hyper: HyperCache<T>,
}

/// Transitions of packed episode `j`.
fn packed_len<T>(pk: &Packed<T>, j: usize) -> usize {
    (0..pk.steps).take_while(|&t| j < pk.k[t + 1]).count()
}

impl<T: Real> TargetMemo<T> {
    /// The target pass over the packed batch `pk`, whose episode `e` has key `keys[e]`:
    /// the target's Q-values of every packed agent row into `q` (`off[steps+1] × A`) and
    /// its hypernetworks on every s_{t+1} into `hyper`, equal bit for bit to
    /// `agent_forward(.., Keep::Q)` and `hyper_forward` on the whole batch.
    pub(crate) fn forward(
        &mut self,
        layout: &QmixLayout,
        target: &[T],
        pk: &Packed<T>,
        keys: &[u64],
        q: &mut Vec<T>,
        hyper: &mut HyperCache<T>,
    ) {
        let (al, ml) = (&layout.agent, &layout.mixer);
        let (md, na) = (ml.dims, al.dims.n_actions);
        self.follow(target);
        let key = |j: usize| keys[pk.order[j]];
        let missing: Vec<usize> = (0..pk.order.len())
            .filter(|&j| !self.entries.contains_key(&key(j)))
            .collect();
        self.hits += (pk.order.len() - missing.len()) as u64;
        self.misses += missing.len() as u64;
        if !missing.is_empty() {
            self.pack_missing(layout, pk, &missing);
            let sub = &self.pk;
            let (xs, _, ss_next) = sub.inputs(al.dims.input_dim(), md.state_dim);
            agent_forward(al, target, &xs, sub, &mut self.agent, Keep::Q);
            hyper_forward(
                ml,
                target,
                &ss_next,
                0,
                sub.moff[sub.steps],
                &mut self.hyper,
            );
            for i in 0..sub.order.len() {
                let entry = self.entry_of_missing(layout, i);
                let size = entry.q.len() + entry.mix.len();
                if self.held + size <= MAX_HELD_FLOATS {
                    self.held += size;
                    self.entries.insert(key(missing[sub.order[i]]), entry);
                } else {
                    // Over the bound: used for this batch only.
                    write_entry(layout, pk, missing[sub.order[i]], &entry, q, hyper);
                }
            }
        }
        resize(q, pk.off[pk.steps + 1] * na);
        hyper.resize_rows(&md, pk.moff[pk.steps]);
        for j in 0..pk.order.len() {
            if let Some(entry) = self.entries.get(&key(j)) {
                write_entry(layout, pk, j, entry, q, hyper);
            }
        }
    }

    /// Drops every entry when the target weights differ (in any bit) from those they were
    /// computed with.
    fn follow(&mut self, target: &[T]) {
        let same = self.weights.len() == target.len()
            && self
                .weights
                .iter()
                .zip(target)
                .all(|(a, b)| a.to_f64().to_bits() == b.to_f64().to_bits() && a == b);
        if !same {
            self.entries.clear();
            self.held = 0;
            self.weights.clear();
            self.weights.extend_from_slice(target);
        }
    }

    /// [`TargetMemo::pk`]: the packed episodes `missing` (ascending, so longest first), their
    /// agent inputs and next states copied from `pk`'s rows.
    fn pack_missing(&mut self, layout: &QmixLayout, pk: &Packed<T>, missing: &[usize]) {
        let (n, inp) = (layout.agent.dims.n_agents, layout.agent.dims.input_dim());
        let s = layout.mixer.dims.state_dim;
        let lens: Vec<usize> = missing.iter().map(|&j| packed_len(pk, j)).collect();
        let sub = &mut self.pk;
        sub.set_shape(&lens, n);
        sub.inputs.clear();
        for t in 0..=sub.steps {
            for &i in &sub.order[..sub.k[t]] {
                let r = pk.off[t] + missing[i] * n;
                sub.inputs
                    .extend_from_slice(&pk.inputs[r * inp..(r + n) * inp]);
            }
        }
        sub.states_next.clear();
        for t in 0..sub.steps {
            for &i in &sub.order[..sub.k[t + 1]] {
                let m = pk.moff[t] + missing[i];
                sub.states_next
                    .extend_from_slice(&pk.states_next[m * s..(m + 1) * s]);
            }
        }
    }

    /// Packed episode `i` of [`TargetMemo::pk`]'s outputs, as an entry.
    fn entry_of_missing(&self, layout: &QmixLayout, i: usize) -> Entry<T> {
        let (n, na) = (layout.agent.dims.n_agents, layout.agent.dims.n_actions);
        let md = layout.mixer.dims;
        let sub = &self.pk;
        let len = packed_len(sub, i);
        let mut q = Vec::with_capacity((len + 1) * n * na);
        for t in 0..=len {
            let r = sub.off[t] + i * n;
            q.extend_from_slice(&self.agent.q[r * na..(r + n) * na]);
        }
        let mut mix = Vec::with_capacity(len * HyperCache::<T>::mix_row_len(&md));
        for t in 0..len {
            self.hyper.read_mix_row(&md, sub.moff[t] + i, &mut mix);
        }
        Entry { q, mix }
    }
}

/// `entry` into packed episode `j`'s rows of `q` and `hyper`.
fn write_entry<T: Real>(
    layout: &QmixLayout,
    pk: &Packed<T>,
    j: usize,
    entry: &Entry<T>,
    q: &mut Vec<T>,
    hyper: &mut HyperCache<T>,
) {
    let (n, na) = (layout.agent.dims.n_agents, layout.agent.dims.n_actions);
    let md = layout.mixer.dims;
    resize(q, pk.off[pk.steps + 1] * na);
    hyper.resize_rows(&md, pk.moff[pk.steps]);
    let w = n * na;
    for (t, src) in entry.q.chunks_exact(w).enumerate() {
        let r = pk.off[t] + j * n;
        q[r * na..(r + n) * na].copy_from_slice(src);
    }
    let mw = HyperCache::<T>::mix_row_len(&md);
    for (t, src) in entry.mix.chunks_exact(mw).enumerate() {
        hyper.write_mix_row(&md, pk.moff[t] + j, src);
    }
}
