//! The world, the reset, the step and what a step reports (jobs.md §1–§8, §11).

use crate::rng::SplitMix64;
use crate::signals::{cv, jain_index, utility, utilization};
use crate::{GRID, JobsError, N_ACTIONS, N_AGENTS, OBS_BASE, STATE_BASE, Scenario, action};

/// Longest observation and state (extras on); shorter ones use a prefix.
const OBS_MAX: usize = OBS_BASE + crate::EXTRAS;
const STATE_MAX: usize = STATE_BASE + crate::EXTRAS;

/// A cell `(x, y)`, `0 ≤ x, y < 5` (§1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Cell {
    pub x: u8,
    pub y: u8,
}

impl Cell {
    pub const fn new(x: u8, y: u8) -> Self {
        Self { x, y }
    }

    pub const fn inside(x: i32, y: i32) -> bool {
        x >= 0 && y >= 0 && x < GRID as i32 && y < GRID as i32
    }

    /// The cell at `(x + dx, y + dy)`, or `None` off the grid (a wall).
    pub fn offset(self, dx: i32, dy: i32) -> Option<Cell> {
        let (x, y) = (i32::from(self.x) + dx, i32::from(self.y) + dy);
        Self::inside(x, y).then(|| Cell::new(x as u8, y as u8))
    }

    /// Where action `a` (< N_ACTIONS) aims; `None` off the grid.
    fn target(self, a: usize) -> Option<Cell> {
        let (dx, dy) = action::DELTAS[a];
        self.offset(dx, dy)
    }

    fn index(self) -> usize {
        usize::from(self.x) * GRID + usize::from(self.y)
    }
}

/// FEN's episode-end numbers (§11), reported once, with the truncating step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeMetrics {
    /// T.
    pub length: u32,
    /// `U = Σw / T`.
    pub utilization: f64,
    /// `u_i = w_i / T`.
    pub utilities: [f64; N_AGENTS],
    pub min_utility: f64,
    pub max_utility: f64,
    pub cv: f64,
    pub jfi: f64,
}

/// What a reset or a step reports: the reset's outcome has `t = 0`, no rewards and
/// nothing moved.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// Steps taken in the episode.
    pub t: u32,
    pub positions: [Cell; N_AGENTS],
    pub resource: Cell,
    /// The agent on the resource after the step (at reset: one that starts there).
    pub occupant: Option<usize>,
    /// The agent's cell changed in this step.
    pub moved: [bool; N_AGENTS],
    /// `r_i` (§5): 1 for the agent on the resource after the step.
    pub rewards: [f64; N_AGENTS],
    /// `Σ r_i`: 1 exactly when the resource is occupied after the step.
    pub team_reward: f64,
    /// Available actions for the next step (§6).
    pub avail: [[bool; N_ACTIONS]; N_AGENTS],
    /// `w_i` (§9).
    pub workloads: [u32; N_AGENTS],
    pub utilities: [f64; N_AGENTS],
    pub utilization: f64,
    pub jfi: f64,
    pub cv: f64,
    /// Always false: the task has no goal state (§4).
    pub terminated: bool,
    /// `t = T`.
    pub truncated: bool,
    /// `Some` exactly on the truncating step.
    pub episode: Option<EpisodeMetrics>,
    obs: [[f64; OBS_MAX]; N_AGENTS],
    obs_len: usize,
    state: [f64; STATE_MAX],
    state_len: usize,
}

impl StepOutcome {
    /// Agent `agent`'s observation (§7), `obs_len` values.
    ///
    /// # Panics
    /// If `agent >= N_AGENTS`.
    pub fn obs(&self, agent: usize) -> &[f64] {
        &self.obs[agent][..self.obs_len]
    }

    /// The global state (§8), `state_len` values.
    pub fn state(&self) -> &[f64] {
        &self.state[..self.state_len]
    }

    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One episode's world: what the state of §8 is made of.
#[derive(Debug, Clone, PartialEq, Eq)]
struct World {
    positions: [Cell; N_AGENTS],
    resource: Cell,
    t: u32,
    workloads: [u32; N_AGENTS],
}

impl World {
    /// §2: resource first (`x` before `y`), then agents 0..3 by rejection of held cells.
    fn draw(seed: u64) -> Self {
        let mut rng = SplitMix64::new(seed);
        let rx = 1 + rng.below(3) as u8;
        let ry = 1 + rng.below(3) as u8;
        let mut positions = [Cell::new(0, 0); N_AGENTS];
        for i in 0..N_AGENTS {
            positions[i] = loop {
                let c = rng.below((GRID * GRID) as u64) as u8;
                let cell = Cell::new(c / GRID as u8, c % GRID as u8);
                if !positions[..i].contains(&cell) {
                    break cell;
                }
            };
        }
        Self {
            positions,
            resource: Cell::new(rx, ry),
            t: 0,
            workloads: [0; N_AGENTS],
        }
    }

    fn occupied(&self, cell: Cell) -> bool {
        self.positions.contains(&cell)
    }

    fn occupant(&self) -> Option<usize> {
        self.positions.iter().position(|&p| p == self.resource)
    }

    /// §4: every start cell blocks, in index order a mover enters only an unblocked cell
    /// and blocks it. So a cell vacated this step stays blocked (no swaps, no following),
    /// and the lowest index wins a contest: FEN's rule, its fixed priority kept on purpose.
    fn move_agents(&mut self, actions: &[usize; N_AGENTS]) -> [bool; N_AGENTS] {
        let mut blocked = [false; GRID * GRID];
        for p in self.positions {
            blocked[p.index()] = true;
        }
        let mut moved = [false; N_AGENTS];
        for i in 0..N_AGENTS {
            if actions[i] == action::STAY {
                continue;
            }
            if let Some(q) = self.positions[i].target(actions[i])
                && !blocked[q.index()]
            {
                self.positions[i] = q;
                blocked[q.index()] = true;
                moved[i] = true;
            }
        }
        moved
    }

    /// §6: stay always; a move iff its cell is inside the grid and holds no agent now.
    fn avail(&self, agent: usize) -> [bool; N_ACTIONS] {
        std::array::from_fn(|a| {
            a == action::STAY
                || self.positions[agent]
                    .target(a)
                    .is_some_and(|q| !self.occupied(q))
        })
    }

    /// §7. Every value but the extras is a multiple of 1/8, exact; each extra is one
    /// division of two integers (§10).
    fn write_obs(&self, sc: &Scenario, agent: usize, out: &mut [f64]) {
        let Cell { x, y } = self.positions[agent];
        let (x, y) = (i32::from(x), i32::from(y));
        let (rx, ry) = (i32::from(self.resource.x), i32::from(self.resource.y));
        out[0] = f64::from(x) / 4.0;
        out[1] = f64::from(y) / 4.0;
        out[2] = f64::from(rx - x + 4) / 8.0;
        out[3] = f64::from(ry - y + 4) / 8.0;
        for a in -1..=1 {
            for b in -1..=1 {
                let blocked = Cell::inside(x + a, y + b)
                    .then(|| Cell::new((x + a) as u8, (y + b) as u8))
                    .is_none_or(|c| self.occupied(c));
                out[(4 + 3 * (a + 1) + (b + 1)) as usize] = f64::from(u8::from(blocked));
            }
        }
        if sc.extras {
            self.write_extras(sc, &mut out[OBS_BASE..]);
        }
    }

    /// `u_0..u_3` in agent order, then `t/T` (§7 indices 13..17, §8's last five).
    fn write_extras(&self, sc: &Scenario, out: &mut [f64]) {
        for (o, &w) in out.iter_mut().zip(&self.workloads) {
            *o = utility(w, self.t);
        }
        out[N_AGENTS] = f64::from(self.t) / f64::from(sc.episode_limit);
    }

    /// §8: positions and the resource over 4, then the extras.
    fn write_state(&self, sc: &Scenario, out: &mut [f64]) {
        for (i, p) in self.positions.iter().enumerate() {
            out[2 * i] = f64::from(p.x) / 4.0;
            out[2 * i + 1] = f64::from(p.y) / 4.0;
        }
        out[2 * N_AGENTS] = f64::from(self.resource.x) / 4.0;
        out[2 * N_AGENTS + 1] = f64::from(self.resource.y) / 4.0;
        if sc.extras {
            self.write_extras(sc, &mut out[STATE_BASE..]);
        }
    }

    fn episode_metrics(&self, sc: &Scenario) -> EpisodeMetrics {
        let t = sc.episode_limit;
        let w = &self.workloads;
        // The smallest and largest share are those of the smallest and largest workload:
        // division by T is monotone, and this keeps each one division (§10).
        let (lo, hi) = (*w.iter().min().unwrap(), *w.iter().max().unwrap());
        EpisodeMetrics {
            length: t,
            utilization: utilization(w, t),
            utilities: w.map(|wi| utility(wi, t)),
            min_utility: utility(lo, t),
            max_utility: utility(hi, t),
            cv: cv(w),
            jfi: jain_index(w),
        }
    }
}

/// The job-scheduling task. Created without an episode: `reset(seed)` (or
/// [`Jobs::with_layout`]) starts one; `step` before that is [`JobsError::NotReset`].
#[derive(Debug, Clone, PartialEq)]
pub struct Jobs {
    scenario: Scenario,
    world: Option<World>,
}

impl Jobs {
    pub fn new(scenario: Scenario) -> Result<Self, JobsError> {
        scenario.validate()?;
        Ok(Self {
            scenario,
            world: None,
        })
    }

    /// An episode at `t = 0` from a given layout instead of a seed (tests, curricula):
    /// the resource in the centre 3×3 block, agents on distinct cells of the grid.
    pub fn with_layout(
        scenario: Scenario,
        resource: Cell,
        positions: [Cell; N_AGENTS],
    ) -> Result<(Self, StepOutcome), JobsError> {
        let mut env = Self::new(scenario)?;
        let bad = |what: String| Err(JobsError::InvalidLayout(what));
        if !(1..=3).contains(&resource.x) || !(1..=3).contains(&resource.y) {
            return bad(format!(
                "resource {resource:?} is not in the centre 3×3 block"
            ));
        }
        for (i, p) in positions.iter().enumerate() {
            if usize::from(p.x) >= GRID || usize::from(p.y) >= GRID {
                return bad(format!("agent {i} at {p:?} is off the grid"));
            }
            if positions[..i].contains(p) {
                return bad(format!("agent {i} shares {p:?} with a lower index"));
            }
        }
        env.world = Some(World {
            positions,
            resource,
            t: 0,
            workloads: [0; N_AGENTS],
        });
        let out = env.started_outcome();
        Ok((env, out))
    }

    /// Starts a new episode from `seed` (§2); allowed at any time.
    pub fn reset(&mut self, seed: u64) -> StepOutcome {
        self.world = Some(World::draw(seed));
        self.started_outcome()
    }

    /// One step (§4) from one action per agent. Refused, leaving the environment as it
    /// was: before the first reset, after truncation, with a wrong number of actions or
    /// an action outside `0..5`. A masked action is legal and acts as `stay` (§6).
    pub fn step(&mut self, actions: &[usize]) -> Result<StepOutcome, JobsError> {
        let world = self.world.as_mut().ok_or(JobsError::NotReset)?;
        if world.t >= self.scenario.episode_limit {
            return Err(JobsError::EpisodeOver);
        }
        let actions: &[usize; N_AGENTS] = actions
            .try_into()
            .map_err(|_| JobsError::WrongActionCount { got: actions.len() })?;
        if let Some(agent) = actions.iter().position(|&a| a >= N_ACTIONS) {
            return Err(JobsError::ActionOutOfRange {
                agent,
                action: actions[agent],
            });
        }
        let moved = world.move_agents(actions);
        world.t += 1;
        let occupant = world.occupant();
        if let Some(i) = occupant {
            world.workloads[i] += 1;
        }
        let rewards = std::array::from_fn(|i| f64::from(u8::from(occupant == Some(i))));
        Ok(self.outcome(moved, rewards))
    }

    fn started_outcome(&self) -> StepOutcome {
        self.outcome([false; N_AGENTS], [0.0; N_AGENTS])
    }

    /// The report of the world as it is now, after a reset or a step.
    fn outcome(&self, moved: [bool; N_AGENTS], rewards: [f64; N_AGENTS]) -> StepOutcome {
        let sc = &self.scenario;
        let w = self.world.as_ref().expect("outcome of a started episode");
        let mut obs = [[0.0; OBS_MAX]; N_AGENTS];
        for (i, o) in obs.iter_mut().enumerate() {
            w.write_obs(sc, i, o);
        }
        let mut state = [0.0; STATE_MAX];
        w.write_state(sc, &mut state);
        let truncated = w.t == sc.episode_limit;
        StepOutcome {
            t: w.t,
            positions: w.positions,
            resource: w.resource,
            occupant: w.occupant(),
            moved,
            rewards,
            team_reward: rewards.iter().sum(),
            avail: std::array::from_fn(|i| w.avail(i)),
            workloads: w.workloads,
            utilities: w.workloads.map(|wi| utility(wi, w.t)),
            utilization: utilization(&w.workloads, w.t),
            jfi: jain_index(&w.workloads),
            cv: cv(&w.workloads),
            terminated: false,
            truncated,
            episode: truncated.then(|| w.episode_metrics(sc)),
            obs,
            obs_len: sc.obs_len(),
            state,
            state_len: sc.state_len(),
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn n_agents(&self) -> usize {
        N_AGENTS
    }

    pub fn n_actions(&self) -> usize {
        N_ACTIONS
    }

    pub fn obs_len(&self) -> usize {
        self.scenario.obs_len()
    }

    pub fn state_len(&self) -> usize {
        self.scenario.state_len()
    }

    pub fn episode_limit(&self) -> u32 {
        self.scenario.episode_limit
    }

    /// Steps taken in the current episode; `None` before the first reset.
    pub fn t(&self) -> Option<u32> {
        self.world.as_ref().map(|w| w.t)
    }

    /// The current episode is over (truncated); false before the first reset.
    pub fn is_done(&self) -> bool {
        self.t() == Some(self.scenario.episode_limit)
    }

    /// Agents' cells; `None` before the first reset.
    pub fn positions(&self) -> Option<[Cell; N_AGENTS]> {
        self.world.as_ref().map(|w| w.positions)
    }
}
