//! Which episodes have been counted, per (actor id, incarnation).
//!
//! An actor process picks a random 64-bit *incarnation* when it starts (SEED RL keys its
//! per-environment runs the same way) and numbers its episodes upward from there. Within
//! one incarnation the coordinator keeps "every id in [first, low) is counted" plus a
//! bitmap of the ids counted out of order in `[low, low + window)`. An id beyond the window
//! or below the first one is **refused**, never acknowledged as a duplicate: an OK always
//! means "counted now or counted before". Each actor keeps at most `max_incarnations`;
//! the least recently used is retired (a bounded list of retired incarnations refuses their
//! late reports instead of counting them again).

use std::collections::{BTreeMap, VecDeque};

use serde::{Deserialize, Serialize};

/// Retired incarnations remembered per actor (beyond these, the oldest is forgotten).
pub const RETIRED_KEPT: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DedupLimits {
    /// Ids accepted past the first uncounted one (the out-of-order window).
    pub window: u64,
    pub max_incarnations: usize,
}

/// The ids one incarnation has had counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IncarnationSeen {
    /// The smallest id of the batch that created it: ids below were never counted.
    pub first: u64,
    /// Every id in `[first, low)` is counted; `low` itself is not.
    pub low: u64,
    /// Bit `j` (of word `j / 64`): id `low + j` is counted; bit 0 is always clear. Trailing
    /// zero words are trimmed, so an actor reporting in order keeps an empty vector.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bits: Vec<u64>,
    /// The coordinator's record number at its last use (for least-recently-used retiring).
    pub last_used: u64,
}

/// Why an id cannot be judged; the batch holding it is refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DedupRefusal {
    BelowFirst { first: u64 },
    BeyondWindow { low: u64, window: u64 },
    Retired,
}

impl IncarnationSeen {
    pub fn new(first: u64, seq: u64) -> Self {
        Self {
            first,
            low: first,
            bits: Vec::new(),
            last_used: seq,
        }
    }

    fn bit(&self, j: u64) -> bool {
        let w = (j / 64) as usize;
        self.bits.get(w).is_some_and(|x| (x >> (j % 64)) & 1 == 1)
    }

    /// Whether `id` is already counted, or why it cannot be judged.
    pub fn check(&self, id: u64, window: u64) -> Result<bool, DedupRefusal> {
        if id < self.first {
            return Err(DedupRefusal::BelowFirst { first: self.first });
        }
        if id < self.low {
            return Ok(true);
        }
        if id - self.low >= window {
            return Err(DedupRefusal::BeyondWindow {
                low: self.low,
                window,
            });
        }
        Ok(self.bit(id - self.low))
    }

    /// Marks `id` counted (after [`IncarnationSeen::check`] said it is new).
    pub fn insert(&mut self, id: u64) {
        let j = id - self.low;
        let w = (j / 64) as usize;
        if self.bits.len() <= w {
            self.bits.resize(w + 1, 0);
        }
        self.bits[w] |= 1 << (j % 64);
        // Move `low` past the run of counted ids that now starts at it.
        let mut run = 0u64;
        for &word in &self.bits {
            run += u64::from(word.trailing_ones());
            if word != u64::MAX {
                break;
            }
        }
        self.low += run;
        self.shift(run);
    }

    /// Drops the lowest `s` bits (ids that fell below `low`).
    fn shift(&mut self, s: u64) {
        let (words, r) = ((s / 64) as usize, (s % 64) as u32);
        if words >= self.bits.len() {
            self.bits.clear();
            return;
        }
        self.bits.drain(..words);
        if r > 0 {
            for i in 0..self.bits.len() {
                let hi = self.bits.get(i + 1).copied().unwrap_or(0);
                self.bits[i] = (self.bits[i] >> r) | (hi << (64 - r));
            }
        }
        while self.bits.last() == Some(&0) {
            self.bits.pop();
        }
    }
}

/// Everything one actor id has had counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorSeen {
    pub incarnations: BTreeMap<u64, IncarnationSeen>,
    /// Retired incarnations, oldest first (at most [`RETIRED_KEPT`]).
    #[serde(default, skip_serializing_if = "VecDeque::is_empty")]
    pub retired: VecDeque<u64>,
}

impl ActorSeen {
    /// Judges one report and, when it is new, counts it. `first` is the smallest id the
    /// batch carries for this incarnation (used only if the incarnation is new). Returns
    /// whether it was a duplicate.
    pub fn record(
        &mut self,
        incarnation: u64,
        id: u64,
        first: u64,
        seq: u64,
        limits: DedupLimits,
    ) -> Result<bool, DedupRefusal> {
        if self.retired.contains(&incarnation) {
            return Err(DedupRefusal::Retired);
        }
        if !self.incarnations.contains_key(&incarnation) {
            self.make_room(limits.max_incarnations);
            self.incarnations
                .insert(incarnation, IncarnationSeen::new(first, seq));
        }
        let inc = self
            .incarnations
            .get_mut(&incarnation)
            .ok_or(DedupRefusal::Retired)?;
        inc.last_used = seq;
        let duplicate = inc.check(id, limits.window)?;
        if !duplicate {
            inc.insert(id);
        }
        Ok(duplicate)
    }

    /// Retires least-recently-used incarnations until one more fits.
    fn make_room(&mut self, max: usize) {
        while self.incarnations.len() >= max.max(1) {
            let Some((&oldest, _)) = self
                .incarnations
                .iter()
                .min_by_key(|(id, s)| (s.last_used, **id))
            else {
                return;
            };
            self.incarnations.remove(&oldest);
            self.retired.push_back(oldest);
            if self.retired.len() > RETIRED_KEPT {
                self.retired.pop_front();
            }
            tracing::info!(incarnation = oldest, "incarnation retired");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: DedupLimits = DedupLimits {
        window: 4096,
        max_incarnations: 2,
    };

    #[test]
    fn prefix_bitmap_and_window() {
        let mut s = IncarnationSeen::new(10, 0);
        for id in [10, 11, 13, 15, 200] {
            assert_eq!(s.check(id, 4096), Ok(false));
            s.insert(id);
        }
        assert_eq!(s.low, 12);
        assert_eq!(s.check(13, 4096), Ok(true));
        assert_eq!(s.check(12, 4096), Ok(false));
        s.insert(12);
        assert_eq!(s.low, 14);
        s.insert(14);
        assert_eq!(s.low, 16);
        assert!(s.check(200, 4096).unwrap() && !s.check(199, 4096).unwrap());
        // Fill up to 200: everything is contiguous and the bitmap empties.
        for id in 16..200 {
            s.insert(id);
        }
        assert_eq!((s.low, s.bits.len()), (201, 0));
        assert_eq!(
            s.check(9, 4096),
            Err(DedupRefusal::BelowFirst { first: 10 })
        );
        assert_eq!(
            s.check(201 + 4096, 4096),
            Err(DedupRefusal::BeyondWindow {
                low: 201,
                window: 4096
            })
        );
        assert_eq!(s.check(201 + 4095, 4096), Ok(false));
    }

    #[test]
    fn even_then_odd_ids_are_all_counted_once() {
        let mut a = ActorSeen::default();
        let mut counted = 0;
        let wide = DedupLimits { window: 8192, ..L };
        for id in (0..4200u64).step_by(2).chain((1..4200).step_by(2)) {
            if !a.record(7, id, 0, 1, wide).unwrap() {
                counted += 1;
            }
        }
        assert_eq!(counted, 4200);
        let s = &a.incarnations[&7];
        assert_eq!((s.low, s.bits.len()), (4200, 0));
    }

    #[test]
    fn incarnations_are_bounded_and_retired_ones_refused() {
        let mut a = ActorSeen::default();
        assert_eq!(a.record(1, 5, 5, 1, L), Ok(false));
        assert_eq!(a.record(2, 9, 9, 2, L), Ok(false));
        assert_eq!(a.record(1, 6, 6, 3, L), Ok(false));
        // A third retires the least recently used (2), whose late reports are refused.
        assert_eq!(a.record(3, 0, 0, 4, L), Ok(false));
        assert_eq!(a.record(2, 9, 9, 5, L), Err(DedupRefusal::Retired));
        assert_eq!(a.record(1, 5, 5, 6, L), Ok(true));
        assert_eq!(a.incarnations.len(), 2);
        for inc in 10..10 + RETIRED_KEPT as u64 + 5 {
            a.record(inc, 0, 0, inc, L).unwrap();
        }
        assert_eq!(a.retired.len(), RETIRED_KEPT);
    }
}
