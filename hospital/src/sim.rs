//! The world state and one round of play (hospital.md §2–§8).

use serde::Serialize;

use crate::grid::{self, N_STATIONS, Station, Tile};
use crate::scenario::{Scenario, Skills, Task, WorkloadMode};
use crate::{EXTRAS, HospitalError, N_ACTIONS, N_AGENTS, OBS_BASE, action, gini, jain_index};

/// Items, in the spec's order (the order of the `at` and `has` observation groups).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Item {
    Patient = 0,
    Board = 1,
    Bvm = 2,
}

pub const N_ITEMS: usize = 3;

impl Item {
    pub const ALL: [Item; N_ITEMS] = [Item::Patient, Item::Board, Item::Bvm];

    pub const fn index(self) -> usize {
        self as usize
    }

    pub const fn name(self) -> &'static str {
        match self {
            Item::Patient => "patient",
            Item::Board => "board",
            Item::Bvm => "bvm",
        }
    }
}

/// A station's stack, bottom first. There are only three items, so three slots suffice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stack {
    items: [Item; N_ITEMS],
    len: u8,
}

impl Stack {
    const EMPTY: Stack = Stack {
        items: [Item::Patient; N_ITEMS],
        len: 0,
    };

    fn of(item: Item) -> Stack {
        let mut s = Stack::EMPTY;
        s.push(item);
        s
    }

    fn as_slice(&self) -> &[Item] {
        &self.items[..self.len as usize]
    }

    fn len(&self) -> usize {
        self.len as usize
    }

    fn push(&mut self, item: Item) {
        self.items[self.len as usize] = item;
        self.len += 1;
    }

    fn pop(&mut self) -> Item {
        self.len -= 1;
        self.items[self.len as usize]
    }

    fn push_bottom(&mut self, item: Item) {
        self.items.copy_within(0..self.len as usize, 1);
        self.items[0] = item;
        self.len += 1;
    }

    fn is(&self, items: &[Item]) -> bool {
        self.as_slice() == items
    }
}

/// What one round reports (the `info` of §7 plus reward and episode end).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepOutcome {
    /// Σ over the round's sub-steps of H(after) − H(before) = H(end) − H(start).
    pub reward: f64,
    /// The goal first holds at the end of this round.
    pub terminated: bool,
    /// `episode_limit` rounds done without reaching the goal. Never true together with
    /// `terminated`: a goal reached in the last allowed round is a termination.
    pub truncated: bool,
    /// The goal holds (equal to `terminated`; kept separate because `info` names it).
    pub success: bool,
    pub workloads: [u32; N_AGENTS],
    pub jfi: f64,
    pub gini: f64,
    /// Agent i's action was not valid at its turn and ran as `noop`.
    pub invalid: [bool; N_AGENTS],
}

impl StepOutcome {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }

    /// Σw > 0: the constraint cost is only charged on such steps (§7).
    pub fn active(&self) -> bool {
        self.workloads.iter().any(|&w| w > 0)
    }
}

/// The simulator: a few dozen bytes of plain data; `Clone` copies an episode in flight.
#[derive(Debug, Clone)]
pub struct Hospital {
    scenario: Scenario,
    skills: [Skills; N_AGENTS],
    stacks: [Stack; N_STATIONS],
    held: [Option<Item>; N_AGENTS],
    tile: [u8; N_AGENTS],
    station: [Station; N_AGENTS],
    /// Signed: a compression takes `cost + recharge`, which can dip below zero for one
    /// moment before the end-of-round recharge.
    energy: [i64; N_AGENTS],
    tired: [bool; N_AGENTS],
    compressions: u32,
    breaths: u32,
    /// Where `stack_under` put the board (it never leaves: the patient lies on it and a
    /// patient on a placed board cannot be unstacked).
    board_placed: Option<Station>,
    chest_compressed: bool,
    rescue_breathed: bool,
    t: u32,
    done: bool,
    /// H of the current state (kept so a move, which cannot change H, costs nothing).
    h: f64,
    /// Highest H reached so far this episode (for `WorkloadMode::Progress`).
    h_max: f64,
    workloads: [u32; N_AGENTS],
}

const START_TILES: [Tile; N_AGENTS] = [Tile::new(0, 3), Tile::new(3, 3), Tile::new(4, 3)];
const START_STATIONS: [Station; N_AGENTS] = [Station::CartLeft, Station::CartRight, Station::Table];

// Offsets of the observation groups (§8).
const OFF_STATUS: usize = 0;
const OFF_LOC: usize = OFF_STATUS + 4;
const OFF_AT: usize = OFF_LOC + N_AGENTS * N_STATIONS;
const OFF_HAS: usize = OFF_AT + N_ITEMS * N_STATIONS;
const OFF_AVAIL: usize = OFF_HAS + N_AGENTS * N_ITEMS;
const _: () = assert!(OFF_AVAIL + N_ACTIONS - 1 == OBS_BASE);
const _: () = assert!(N_AGENTS * 4 + 3 == EXTRAS);

impl Hospital {
    /// A validated simulator, already reset.
    pub fn new(scenario: Scenario) -> Result<Self, HospitalError> {
        scenario.validate()?;
        let mut env = Hospital {
            scenario,
            skills: scenario.team.skills(),
            stacks: [Stack::EMPTY; N_STATIONS],
            held: [None; N_AGENTS],
            tile: [0; N_AGENTS],
            station: START_STATIONS,
            energy: [0; N_AGENTS],
            tired: [false; N_AGENTS],
            compressions: 0,
            breaths: 0,
            board_placed: None,
            chest_compressed: false,
            rescue_breathed: false,
            t: 0,
            done: false,
            h: 0.0,
            h_max: 0.0,
            workloads: [0; N_AGENTS],
        };
        env.reset();
        Ok(env)
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Back to the initial state of §1: patient on the bed, BVM on cart_right, board on
    /// cart_small, full energy.
    pub fn reset(&mut self) {
        self.stacks = [Stack::EMPTY; N_STATIONS];
        self.stacks[Station::CartRight.index()] = Stack::of(Item::Bvm);
        self.stacks[Station::Bed.index()] = Stack::of(Item::Patient);
        self.stacks[Station::CartSmall.index()] = Stack::of(Item::Board);
        self.held = [None; N_AGENTS];
        self.tile = START_TILES.map(Tile::index);
        self.station = START_STATIONS;
        let max = i64::from(self.scenario.energy_max);
        self.energy = [max; N_AGENTS];
        self.tired = [max < i64::from(self.scenario.energy_cost); N_AGENTS];
        self.compressions = 0;
        self.breaths = 0;
        self.board_placed = None;
        self.chest_compressed = false;
        self.rescue_breathed = false;
        self.t = 0;
        self.done = false;
        self.workloads = [0; N_AGENTS];
        self.h = self.compute_potential();
        self.h_max = self.h;
    }

    /// One round: agents act in order 0, 1, 2, each checked against the state the earlier
    /// ones left; then energy recharges. Refuses (changing nothing) an action index
    /// `>= N_ACTIONS` or a step after the episode ended.
    pub fn step(&mut self, actions: [usize; N_AGENTS]) -> Result<StepOutcome, HospitalError> {
        if self.done {
            return Err(HospitalError::EpisodeOver);
        }
        if let Some(agent) = actions.iter().position(|&a| a >= N_ACTIONS) {
            return Err(HospitalError::ActionOutOfRange {
                agent,
                action: actions[agent],
            });
        }
        let h_start = self.h;
        let mut invalid = [false; N_AGENTS];
        for (i, &a) in actions.iter().enumerate() {
            if a == action::NOOP {
                continue;
            }
            if !self.execute(i, a) {
                invalid[i] = true;
                continue;
            }
            if action::is_move(a) {
                // Positions are not part of H: nothing to recompute or count.
                continue;
            }
            if self.scenario.workload == WorkloadMode::Actions {
                self.workloads[i] += 1;
            }
            self.h = self.compute_potential();
            if self.h > self.h_max {
                self.h_max = self.h;
                if self.scenario.workload == WorkloadMode::Progress {
                    self.workloads[i] += 1;
                }
            }
        }
        let sc = &self.scenario;
        let (cost, recharge, max) = (
            i64::from(sc.energy_cost),
            i64::from(sc.energy_recharge),
            i64::from(sc.energy_max),
        );
        for i in 0..N_AGENTS {
            self.energy[i] = (self.energy[i] + recharge).min(max);
            self.tired[i] = self.energy[i] < cost;
        }
        self.t += 1;
        let terminated = self.goal_reached();
        let truncated = !terminated && self.t >= sc.episode_limit;
        self.done = terminated || truncated;
        Ok(StepOutcome {
            reward: self.h - h_start,
            terminated,
            truncated,
            success: terminated,
            workloads: self.workloads,
            jfi: jain_index(&self.workloads),
            gini: gini(&self.workloads),
            invalid,
        })
    }

    /// Rounds done in this episode.
    pub fn t(&self) -> u32 {
        self.t
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    pub fn workloads(&self) -> [u32; N_AGENTS] {
        self.workloads
    }

    /// H of the current state (§6).
    pub fn potential(&self) -> f64 {
        self.h
    }

    pub fn goal_reached(&self) -> bool {
        match self.scenario.task {
            Task::RescueBreath => self.rescue_breathed,
            Task::Cpr => self.chest_compressed,
        }
    }

    // --- read-only views of the state (rendering, tests, other implementations) ---

    pub fn agent_tile(&self, agent: usize) -> Tile {
        Tile::from_index(self.tile[agent])
    }

    pub fn agent_station(&self, agent: usize) -> Station {
        self.station[agent]
    }

    pub fn held(&self, agent: usize) -> Option<Item> {
        self.held[agent]
    }

    pub fn energy(&self, agent: usize) -> i64 {
        self.energy[agent]
    }

    pub fn tired(&self, agent: usize) -> bool {
        self.tired[agent]
    }

    pub fn skills(&self, agent: usize) -> Skills {
        self.skills[agent]
    }

    /// The items on `station`, bottom first.
    pub fn stack(&self, station: Station) -> &[Item] {
        self.stacks[station.index()].as_slice()
    }

    pub fn board_placed(&self) -> Option<Station> {
        self.board_placed
    }

    pub fn compressions(&self) -> u32 {
        self.compressions
    }

    pub fn breaths(&self) -> u32 {
        self.breaths
    }

    pub fn chest_compressed(&self) -> bool {
        self.chest_compressed
    }

    pub fn rescue_breathed(&self) -> bool {
        self.rescue_breathed
    }

    // --- availability (§3) ---

    /// Which actions agent `agent` may take in the current state. `[0]` (noop) is always
    /// true. Because agents act in order, this is exact for the first agent to act; for a
    /// later agent an earlier agent's sub-step can still make the action invalid (it then
    /// runs as noop).
    ///
    /// # Panics
    /// If `agent >= N_AGENTS`.
    pub fn avail_actions(&self, agent: usize) -> [bool; N_ACTIONS] {
        let mut m = [false; N_ACTIONS];
        m[action::NOOP] = true;
        m[action::TREATMENT] = self.compress_valid(agent) || self.breaths_valid(agent);
        let reach = grid::reachable(self.tile[agent], self.others_mask(agent));
        let own = self.station[agent];
        for k in Station::ALL {
            m[action::move_to(k)] = k != own && reach & grid::ADJACENT[k.index()] != 0;
        }
        m[action::MOVE_ITEM] = self.move_item_valid(agent);
        m[action::STACK_UNDER] = self.stack_under_valid(agent);
        m
    }

    fn others_mask(&self, agent: usize) -> u64 {
        let mut m = 0;
        for j in 0..N_AGENTS {
            if j != agent {
                m |= grid::tile_bit(self.tile[j]);
            }
        }
        m
    }

    fn bed_ready(&self, items: &[Item]) -> bool {
        self.board_placed == Some(Station::Bed) && self.stacks[Station::Bed.index()].is(items)
    }

    fn compress_valid(&self, i: usize) -> bool {
        self.station[i] == Station::Bed
            && !self.tired[i]
            && !self.chest_compressed
            && self.bed_ready(&[Item::Board, Item::Patient])
    }

    fn breaths_valid(&self, i: usize) -> bool {
        self.station[i] == Station::Bed
            && self.chest_compressed
            && !self.rescue_breathed
            && self.bed_ready(&[Item::Board, Item::Patient, Item::Bvm])
    }

    /// `true` when the top of `s` is the patient lying on the board `stack_under` placed
    /// there: the one stack top that cannot be unstacked.
    fn top_is_patient_on_placed_board(&self, s: Station) -> bool {
        let st = self.stack(s);
        self.board_placed == Some(s)
            && st.len() >= 2
            && st[st.len() - 1] == Item::Patient
            && st[st.len() - 2] == Item::Board
    }

    fn move_item_valid(&self, i: usize) -> bool {
        if self.held[i].is_some() {
            // place (empty station) or stack (non-empty): one of them always applies.
            return true;
        }
        let s = self.station[i];
        match self.stacks[s.index()].len() {
            0 => false,
            1 => true,
            _ => !self.top_is_patient_on_placed_board(s),
        }
    }

    fn stack_under_valid(&self, i: usize) -> bool {
        self.held[i] == Some(Item::Board)
            && self.stacks[self.station[i].index()].as_slice().first() == Some(&Item::Patient)
    }

    // --- effects (§3); each returns false, changing nothing, when the action is invalid ---

    fn execute(&mut self, i: usize, a: usize) -> bool {
        match a {
            action::TREATMENT => self.treatment(i),
            action::MOVE_ITEM => self.move_item(i),
            action::STACK_UNDER => self.stack_under(i),
            _ => self.move_to(i, Station::ALL[a - action::move_to(Station::CartLeft)]),
        }
    }

    fn treatment(&mut self, i: usize) -> bool {
        let sc = self.scenario;
        if self.compress_valid(i) {
            // `tired` already implies energy < cost, so this test only matters if the two
            // ever disagree; the spec states both and we keep both.
            if self.energy[i] >= i64::from(sc.energy_cost) {
                self.compressions = self.compressions.saturating_add(self.skills[i].compress);
                // Paid now, and the end-of-round recharge is paid back too, so the round
                // nets −cost and the agent sits out the recharge (§4 defaults: tired for
                // exactly the next 3 rounds).
                self.energy[i] -= i64::from(sc.energy_cost) + i64::from(sc.energy_recharge);
                if self.compressions >= sc.n_compressions {
                    self.chest_compressed = true;
                }
            }
            true
        } else if self.breaths_valid(i) {
            self.breaths = self.breaths.saturating_add(self.skills[i].breaths);
            if self.breaths >= sc.n_breaths {
                self.rescue_breathed = true;
            }
            true
        } else {
            false
        }
    }

    fn move_to(&mut self, i: usize, k: Station) -> bool {
        if k == self.station[i] {
            return false;
        }
        match grid::bfs_destination(self.tile[i], self.others_mask(i), k) {
            Some(t) => {
                self.tile[i] = t;
                self.station[i] = k;
                true
            }
            None => false,
        }
    }

    fn move_item(&mut self, i: usize) -> bool {
        if !self.move_item_valid(i) {
            return false;
        }
        let s = self.station[i].index();
        match self.held[i].take() {
            // place on an empty station, or stack on its top item: the same push.
            Some(item) => self.stacks[s].push(item),
            None => {
                // pick_up (single item) or unstack (top item): the same pop.
                let item = self.stacks[s].pop();
                if item == Item::Board {
                    // Unreachable while the patient lies on a placed board; keeps the
                    // flag from outliving the placement if the rules ever change.
                    self.board_placed = None;
                }
                self.held[i] = Some(item);
            }
        }
        true
    }

    fn stack_under(&mut self, i: usize) -> bool {
        if !self.stack_under_valid(i) {
            return false;
        }
        let s = self.station[i];
        self.held[i] = None;
        self.stacks[s.index()].push_bottom(Item::Board);
        self.board_placed = Some(s);
        true
    }

    // --- progress potential (§6) ---

    fn compute_potential(&self) -> f64 {
        let sc = &self.scenario;
        if self.goal_reached() {
            return sc.task.goal_potential();
        }
        // "X lies on Y": X directly on top of Y in some station's stack (anywhere: the
        // spec does not restrict these two terms to the bed).
        let mut patient_on_board = false;
        let mut bvm_on_patient = false;
        for st in &self.stacks {
            for w in st.as_slice().windows(2) {
                patient_on_board |= w == [Item::Board, Item::Patient];
                bvm_on_patient |= w == [Item::Patient, Item::Bvm];
            }
        }
        let holds = |item| self.held.contains(&Some(item));
        let mut h = 0.0;
        if patient_on_board {
            h += 8.0;
            if bvm_on_patient {
                h += 16.0;
            }
        }
        if self.stack(Station::Bed).first() == Some(&Item::Board) {
            h += 8.0;
        } else if holds(Item::Board) {
            h += 4.0;
        }
        h += (20.0 * f64::from(self.compressions) / f64::from(sc.n_compressions)).min(20.0);
        if self.chest_compressed {
            h += 12.0;
        }
        if bvm_on_patient {
            h += 10.0;
        } else if holds(Item::Bvm) {
            h += 5.0;
        }
        h += (20.0 * f64::from(self.breaths) / f64::from(sc.n_breaths)).min(20.0);
        h
    }

    // --- observation and state (§8) ---

    /// Agent `agent`'s observation: status 4, loc 3×6, at 3×6, has 3×3, avail of actions
    /// 1..9 for this agent (58), then the 15 extras when enabled. Every group is laid out
    /// first index major: `loc[a][s]` at `4 + 6a + s`, `at[item][s]` at `22 + 6·item + s`,
    /// `has[a][item]` at `40 + 3a + item`, `avail[k]` at `48 + k` (k = 1..9).
    ///
    /// # Panics
    /// If `out.len() != self.scenario().obs_dim()` or `agent >= N_AGENTS`.
    pub fn write_obs(&self, agent: usize, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            self.scenario.obs_dim(),
            "observation buffer has the wrong length"
        );
        let avail = self.avail_actions(agent);
        self.write_common(out);
        for k in 1..N_ACTIONS {
            out[OFF_AVAIL + k - 1] = f32::from(u8::from(avail[k]));
        }
    }

    /// The global state: the three agents' observations concatenated (174 or 219).
    ///
    /// # Panics
    /// If `out.len() != self.scenario().state_dim()`.
    pub fn write_state(&self, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            self.scenario.state_dim(),
            "state buffer has the wrong length"
        );
        let d = self.scenario.obs_dim();
        // The agents' observations differ only in their availability bits: the common part
        // is written once and copied (vectorised environments write this every step).
        let (first, rest) = out.split_at_mut(d);
        self.write_common(first);
        for chunk in rest.chunks_exact_mut(d) {
            chunk.copy_from_slice(first);
        }
        for (i, chunk) in out.chunks_exact_mut(d).enumerate() {
            let avail = self.avail_actions(i);
            for k in 1..N_ACTIONS {
                chunk[OFF_AVAIL + k - 1] = f32::from(u8::from(avail[k]));
            }
        }
    }

    /// Everything of an observation except the agent's own availability bits.
    fn write_common(&self, out: &mut [f32]) {
        out.fill(0.0);
        out[OFF_STATUS] = f32::from(u8::from(self.chest_compressed));
        out[OFF_STATUS + 1] = f32::from(u8::from(self.rescue_breathed));
        for a in 0..N_AGENTS {
            out[OFF_LOC + a * N_STATIONS + self.station[a].index()] = 1.0;
            if let Some(item) = self.held[a] {
                out[OFF_HAS + a * N_ITEMS + item.index()] = 1.0;
            }
        }
        for (s, st) in self.stacks.iter().enumerate() {
            for item in st.as_slice() {
                out[OFF_AT + item.index() * N_STATIONS + s] = 1.0;
            }
        }
        if self.scenario.extras {
            let sc = &self.scenario;
            let e = &mut out[OBS_BASE..];
            for j in 0..N_AGENTS {
                e[4 * j] = (self.workloads[j] as f32 / 10.0).min(1.0);
                e[4 * j + 1] = f32::from(u8::from(self.tired[j]));
                e[4 * j + 2] = self.skills[j].compress as f32 / 3.0;
                e[4 * j + 3] = self.skills[j].breaths as f32 / 3.0;
            }
            let base = 4 * N_AGENTS;
            e[base] = (self.compressions as f32 / sc.n_compressions as f32).min(1.0);
            e[base + 1] = (self.breaths as f32 / sc.n_breaths as f32).min(1.0);
            e[base + 2] = self.t as f32 / sc.episode_limit as f32;
        }
    }

    /// Test-only: put an agent on any floor tile facing any station, to pin the BFS on
    /// layouts legal play cannot reach.
    #[cfg(test)]
    pub(crate) fn place_agent(&mut self, agent: usize, tile: Tile, station: Station) {
        self.tile[agent] = tile.index();
        self.station[agent] = station;
    }

    /// Checks the structural invariants (each item in exactly one place, agents on
    /// distinct floor tiles next to their stations, H cached correctly). For tests.
    #[doc(hidden)]
    pub fn check_invariants(&self) -> Result<(), String> {
        let mut seen = [0u8; N_ITEMS];
        for st in &self.stacks {
            for item in st.as_slice() {
                seen[item.index()] += 1;
            }
        }
        for item in self.held.iter().flatten() {
            seen[item.index()] += 1;
        }
        if seen != [1; N_ITEMS] {
            return Err(format!("item counts {seen:?}"));
        }
        for a in 0..N_AGENTS {
            if grid::FLOOR & grid::tile_bit(self.tile[a]) == 0 {
                return Err(format!("agent {a} off the floor"));
            }
            if self.others_mask(a) & grid::tile_bit(self.tile[a]) != 0 {
                return Err(format!("agent {a} shares a tile"));
            }
            if !grid::is_adjacent(self.tile[a], self.station[a]) {
                return Err(format!("agent {a} is not next to its station"));
            }
        }
        if self.h != self.compute_potential() {
            return Err("stale H".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::move_to;

    /// Layouts legal play cannot reach (on this map no tile that an agent can stand on is
    /// a lone corridor), so the agents are placed directly.
    #[test]
    fn move_through_the_only_corridor_and_blocked_in_it() {
        let mut env = Hospital::new(Scenario::default()).unwrap();
        // a1 on (0,4) leaves (0,2) as the only way out of (0,3) (cart_left is east).
        env.place_agent(1, Tile::new(0, 4), Station::CartLeft);
        // Queue from (0,3), by hand: (0,2) (0,1) (1,2) (0,0) (1,1) (1,0) (2,0) (3,0) (3,1)
        // (4,0) (3,2) (4,1) (5,0) (3,3): (3,3) is the first tile next to cart_right (2,3)
        // (a2 on (4,3) is not on the way).
        let mut a = env.clone();
        let out = a.step([move_to(Station::CartRight), 0, 0]).unwrap();
        assert_eq!(out.invalid, [false; 3]);
        assert_eq!(a.agent_tile(0), Tile::new(3, 3));
        assert_eq!(a.agent_station(0), Station::CartRight);

        // a2 stands in the corridor (0,2): a0 is shut in; every move is masked and runs
        // as noop.
        env.place_agent(2, Tile::new(0, 2), Station::CartLeft);
        let m = env.avail_actions(0);
        for k in Station::ALL {
            assert!(!m[move_to(k)], "{k}");
        }
        let out = env.step([move_to(Station::CartRight), 0, 0]).unwrap();
        assert_eq!(out.invalid, [true, false, false]);
        assert_eq!(env.agent_tile(0), Tile::new(0, 3));
        assert_eq!(env.agent_station(0), Station::CartLeft);
    }

    #[test]
    fn own_tile_counts_for_a_move() {
        // (1,2) is next to both cart_left and the bed: turning costs no tile.
        let mut env = Hospital::new(Scenario::default()).unwrap();
        env.step([move_to(Station::Bed), 0, 0]).unwrap();
        assert_eq!(env.agent_tile(0), Tile::new(1, 2));
        env.step([move_to(Station::CartLeft), 0, 0]).unwrap();
        assert_eq!(env.agent_tile(0), Tile::new(1, 2));
        assert_eq!(env.agent_station(0), Station::CartLeft);
    }
}
