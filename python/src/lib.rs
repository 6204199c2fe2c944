//! `fairgne._core`: the hospital simulator (`fairgne-hospital`) for Python.
//!
//! Two classes; the Python package (`python/fairgne/`) builds the PettingZoo and EPyMARL
//! interfaces on them:
//! - [`Env`]: one simulator. `step_dicts` builds PettingZoo's five dicts here, in Rust,
//!   because a wrapper that builds them in Python costs several times the simulator step.
//! - [`VecHospital`]: N simulators stepped per call, writing into numpy arrays allocated
//!   once, so Python creates no object per agent per step.
//!
//! Every argument is checked before any simulator moves, and every refusal is a
//! `ValueError` (bad argument) or `RuntimeError` (bad moment: stepping a finished episode);
//! nothing here panics on input (PyO3 would turn a panic into `PanicException` anyway, but
//! a panic is a bug, not an error message).

use numpy::{
    PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use fairgne_hospital::{
    Hospital, HospitalError, N_ACTIONS, N_AGENTS, OBS_BASE, Scenario, StepOutcome,
};

/// Where agent i's availability of actions 1..9 sits in its observation (hospital.md §8):
/// the mask is read back from the observation instead of running the moves' search again.
const OFF_AVAIL: usize = OBS_BASE - (N_ACTIONS - 1);

fn hospital_err(e: HospitalError) -> PyErr {
    match e {
        HospitalError::EpisodeOver => PyRuntimeError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// The scenario from the constructor's keywords; names are parsed by the simulator's own
/// `FromStr`, so an unknown one is refused with the list of allowed names.
fn scenario(
    team: &str,
    task: &str,
    workload: &str,
    extras: bool,
    episode_limit: Option<u32>,
) -> PyResult<Scenario> {
    let mut sc = Scenario {
        team: team.parse().map_err(hospital_err)?,
        task: task.parse().map_err(hospital_err)?,
        workload: workload.parse().map_err(hospital_err)?,
        extras,
        ..Scenario::default()
    };
    if let Some(limit) = episode_limit {
        sc.episode_limit = limit;
    }
    sc.validate().map_err(hospital_err)?;
    Ok(sc)
}

fn check_action(agent: usize, action: i64) -> PyResult<usize> {
    if (0..N_ACTIONS as i64).contains(&action) {
        Ok(action as usize)
    } else {
        Err(PyValueError::new_err(format!(
            "agent {agent}: action {action} is out of range 0..{N_ACTIONS}"
        )))
    }
}

/// Writes the three observations (`obs`: 3 × obs_dim, which is the state's layout) and
/// masks (`avail`: 3 × 10).
fn observe(env: &Hospital, obs: &mut [f32], avail: &mut [i8]) {
    let d = env.scenario().obs_dim();
    env.write_state(obs);
    for a in 0..N_AGENTS {
        let o = &obs[a * d..(a + 1) * d];
        let m = &mut avail[a * N_ACTIONS..(a + 1) * N_ACTIONS];
        m[0] = 1; // noop is always available (§8)
        for k in 1..N_ACTIONS {
            m[k] = o[OFF_AVAIL + k - 1] as i8;
        }
    }
}

/// One simulator (`fairgne._core.Env`).
#[pyclass(module = "fairgne._core")]
pub struct Env {
    env: Hospital,
    obs: Vec<f32>,
    avail: Vec<i8>,
    names: [Py<PyString>; N_AGENTS],
}

impl Env {
    fn refresh(&mut self) {
        observe(&self.env, &mut self.obs, &mut self.avail);
    }

    fn step_checked(&mut self, actions: [i64; N_AGENTS]) -> PyResult<StepOutcome> {
        if self.env.is_done() {
            return Err(hospital_err(HospitalError::EpisodeOver));
        }
        let mut a = [0usize; N_AGENTS];
        for i in 0..N_AGENTS {
            a[i] = check_action(i, actions[i])?;
        }
        let out = self.env.step(a).map_err(hospital_err)?;
        self.refresh();
        Ok(out)
    }

    /// One dict per agent of the current observations and of `{"action_mask": ...}` plus
    /// `extra` (the outcome's fields, shared by the agents).
    fn obs_and_infos<'py>(
        &self,
        py: Python<'py>,
        out: Option<&StepOutcome>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let d = self.env.scenario().obs_dim();
        let obs = PyDict::new(py);
        let infos = PyDict::new(py);
        let w = self.env.workloads();
        let workloads = PyArray1::from_slice(py, &w.map(i64::from));
        let jfi = fairgne_hospital::jain_index(&w);
        let gini = fairgne_hospital::gini(&w);
        for a in 0..N_AGENTS {
            let name = self.names[a].bind(py);
            obs.set_item(
                name,
                PyArray1::from_slice(py, &self.obs[a * d..(a + 1) * d]),
            )?;
            let info = PyDict::new(py);
            info.set_item(
                intern!(py, "action_mask"),
                PyArray1::from_slice(py, &self.avail[a * N_ACTIONS..(a + 1) * N_ACTIONS]),
            )?;
            info.set_item(intern!(py, "workloads"), &workloads)?;
            info.set_item(intern!(py, "jfi"), jfi)?;
            info.set_item(intern!(py, "gini"), gini)?;
            if let Some(o) = out {
                info.set_item(intern!(py, "success"), o.success)?;
                info.set_item(intern!(py, "invalid"), o.invalid[a])?;
            }
            infos.set_item(name, info)?;
        }
        Ok((obs, infos))
    }
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (team="specialists", task="rescue_breath", workload="progress", extras=true, episode_limit=None))]
    fn new(
        py: Python<'_>,
        team: &str,
        task: &str,
        workload: &str,
        extras: bool,
        episode_limit: Option<u32>,
    ) -> PyResult<Self> {
        let sc = scenario(team, task, workload, extras, episode_limit)?;
        let env = Hospital::new(sc).map_err(hospital_err)?;
        let mut me = Env {
            obs: vec![0.0; N_AGENTS * sc.obs_dim()],
            avail: vec![0; N_AGENTS * N_ACTIONS],
            env,
            names: std::array::from_fn(|i| PyString::new(py, &format!("agent_{i}")).unbind()),
        };
        me.refresh();
        Ok(me)
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.scenario().obs_dim()
    }

    #[getter]
    fn state_dim(&self) -> usize {
        self.env.scenario().state_dim()
    }

    #[getter]
    fn episode_limit(&self) -> u32 {
        self.env.scenario().episode_limit
    }

    /// Rounds done in this episode.
    #[getter]
    fn t(&self) -> u32 {
        self.env.t()
    }

    #[getter]
    fn done(&self) -> bool {
        self.env.is_done()
    }

    #[getter]
    fn workloads(&self) -> [u32; N_AGENTS] {
        self.env.workloads()
    }

    fn reset(&mut self) {
        self.env.reset();
        self.refresh();
    }

    /// PettingZoo's `(observations, infos)` after a reset.
    fn reset_dicts<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        self.reset();
        self.obs_and_infos(py, None)
    }

    /// PettingZoo's `(observations, rewards, terminations, truncations, infos)`; `actions`
    /// maps every agent name to an action index.
    fn step_dicts<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
        let actions = actions.cast::<PyDict>().map_err(|_| {
            PyValueError::new_err(format!(
                "actions must be a dict mapping each of agent_0..agent_{} to an action, got {}",
                N_AGENTS - 1,
                actions
                    .get_type()
                    .name()
                    .map_or("?".into(), |n| n.to_string())
            ))
        })?;
        if actions.len() != N_AGENTS {
            return Err(PyValueError::new_err(format!(
                "actions must hold exactly one action for each of agent_0..agent_{}, got {} entries",
                N_AGENTS - 1,
                actions.len()
            )));
        }
        let mut a = [0i64; N_AGENTS];
        for i in 0..N_AGENTS {
            let name = self.names[i].bind(py);
            let v = actions.get_item(name)?.ok_or_else(|| {
                PyValueError::new_err(format!("actions has no entry for agent_{i}"))
            })?;
            a[i] = v.extract::<i64>().map_err(|_| {
                PyValueError::new_err(format!(
                    "agent {i}: action must be an integer in 0..{N_ACTIONS}, got {v}"
                ))
            })?;
        }
        let out = self.step_checked(a)?;
        let (obs, infos) = self.obs_and_infos(py, Some(&out))?;
        let rewards = PyDict::new(py);
        let terms = PyDict::new(py);
        let truncs = PyDict::new(py);
        for i in 0..N_AGENTS {
            let name = self.names[i].bind(py);
            // The team reward, given to every agent.
            rewards.set_item(name, out.reward)?;
            terms.set_item(name, out.terminated)?;
            truncs.set_item(name, out.truncated)?;
        }
        pyo3::types::PyTuple::new(
            py,
            [
                obs.into_any(),
                rewards.into_any(),
                terms.into_any(),
                truncs.into_any(),
                infos.into_any(),
            ],
        )
    }

    /// One round with actions `(a0, a1, a2)`: `(reward, terminated, truncated, info)` with
    /// info's workloads, jfi, gini, success and invalid (the EPyMARL wrapper's step).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<Bound<'py, PyAny>>,
    ) -> PyResult<(f64, bool, bool, Bound<'py, PyDict>)> {
        if actions.len() != N_AGENTS {
            return Err(PyValueError::new_err(format!(
                "expected {N_AGENTS} actions (one per agent), got {}",
                actions.len()
            )));
        }
        let mut a = [0i64; N_AGENTS];
        for (i, v) in actions.iter().enumerate() {
            a[i] = v.extract::<i64>().map_err(|_| {
                PyValueError::new_err(format!(
                    "agent {i}: action must be an integer in 0..{N_ACTIONS}, got {v}"
                ))
            })?;
        }
        let out = self.step_checked(a)?;
        let info = PyDict::new(py);
        info.set_item("workloads", out.workloads.to_vec())?;
        info.set_item("jfi", out.jfi)?;
        info.set_item("gini", out.gini)?;
        info.set_item("success", out.success)?;
        info.set_item("invalid", out.invalid.to_vec())?;
        Ok((out.reward, out.terminated, out.truncated, info))
    }

    /// The three observations, shape (3, obs_dim), float32 (a new array).
    fn obs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let d = self.env.scenario().obs_dim();
        PyArray1::from_slice(py, &self.obs).reshape([N_AGENTS, d])
    }

    /// The action masks, shape (3, 10), int8 (a new array).
    fn avail<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i8>>> {
        PyArray1::from_slice(py, &self.avail).reshape([N_AGENTS, N_ACTIONS])
    }

    /// The global state (the observations concatenated), float32 (a new array).
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, &self.obs)
    }

    /// The text drawing of `fairgne env show`.
    fn render(&self) -> String {
        self.env.render()
    }
}

/// N simulators stepped in one call (`fairgne._core.VecHospital`).
#[pyclass(module = "fairgne._core")]
pub struct VecHospital {
    envs: Vec<Hospital>,
    auto_reset: bool,
    obs: Py<PyArray3<f32>>,
    state: Py<PyArray2<f32>>,
    avail: Py<PyArray3<i8>>,
    reward: Py<PyArray1<f64>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    workloads: Py<PyArray2<i64>>,
    final_obs: Py<PyArray3<f32>>,
    final_state: Py<PyArray2<f32>>,
}

fn borrow_err(what: &str) -> impl FnOnce(numpy::BorrowError) -> PyErr + '_ {
    move |e| PyRuntimeError::new_err(format!("VecHospital.{what} cannot be written: {e}"))
}

/// Contiguous mutable view of one of the output arrays (always C-contiguous: we made them).
macro_rules! out_slice {
    ($py:expr, $arr:expr, $name:literal, $guard:ident) => {
        let mut $guard = $arr.bind($py).try_readwrite().map_err(borrow_err($name))?;
        let $guard = $guard
            .as_slice_mut()
            .map_err(|e| PyRuntimeError::new_err(format!("VecHospital.{}: {e}", $name)))?;
    };
}

impl VecHospital {
    /// Observations, state and masks of env `i` into the output rows.
    fn write_env(env: &Hospital, i: usize, obs: &mut [f32], state: &mut [f32], avail: &mut [i8]) {
        let sd = env.scenario().state_dim();
        let o = &mut obs[i * sd..(i + 1) * sd];
        observe(
            env,
            o,
            &mut avail[i * N_AGENTS * N_ACTIONS..(i + 1) * N_AGENTS * N_ACTIONS],
        );
        // The state is the observations concatenated (§8): a copy, not a second pass.
        state[i * sd..(i + 1) * sd].copy_from_slice(o);
    }

    fn actions_from(&self, actions: &Bound<'_, PyAny>) -> PyResult<Vec<[usize; N_AGENTS]>> {
        let n = self.envs.len();
        // Any integer dtype is accepted (numpy's random integers are int64, torch's argmax
        // int64, a user's own buffer perhaps int32 or uint8): converted once, here.
        let shape_err = |shape: &[usize]| {
            let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
            let comma = if dims.len() == 1 { "," } else { "" };
            PyValueError::new_err(format!(
                "actions must have shape ({n}, {N_AGENTS}), got ({}{comma})",
                dims.join(", ")
            ))
        };
        let arr: PyReadonlyArray2<'_, i64> = match actions.extract() {
            Ok(a) => a,
            Err(_) => {
                let np = actions.py().import("numpy")?;
                let any = np.call_method1("asarray", (actions,))?;
                let kind: String = any.getattr("dtype")?.getattr("kind")?.extract()?;
                if kind != "i" && kind != "u" {
                    return Err(PyValueError::new_err(format!(
                        "actions must be an integer array of shape ({n}, {N_AGENTS}), got dtype kind '{kind}'"
                    )));
                }
                let shape: Vec<usize> = any.getattr("shape")?.extract()?;
                if shape != [n, N_AGENTS] {
                    return Err(shape_err(&shape));
                }
                any.call_method1("astype", (np.getattr("int64")?,))?
                    .extract()
                    .map_err(|_| shape_err(&shape))?
            }
        };
        if arr.shape() != [n, N_AGENTS] {
            return Err(shape_err(arr.shape()));
        }
        let view = arr.as_array();
        let mut out = Vec::with_capacity(n);
        for (e, row) in view.outer_iter().enumerate() {
            let mut a = [0usize; N_AGENTS];
            for (i, &x) in row.iter().enumerate() {
                a[i] = check_action(i, x).map_err(|_| {
                    PyValueError::new_err(format!(
                        "env {e}, agent {i}: action {x} is out of range 0..{N_ACTIONS}"
                    ))
                })?;
            }
            out.push(a);
        }
        Ok(out)
    }
}

#[pymethods]
impl VecHospital {
    #[new]
    #[pyo3(signature = (n_envs, team="specialists", task="rescue_breath", workload="progress", extras=true, episode_limit=None, auto_reset=true))]
    fn new(
        py: Python<'_>,
        n_envs: usize,
        team: &str,
        task: &str,
        workload: &str,
        extras: bool,
        episode_limit: Option<u32>,
        auto_reset: bool,
    ) -> PyResult<Self> {
        if n_envs == 0 {
            return Err(PyValueError::new_err("n_envs must be at least 1, got 0"));
        }
        let sc = scenario(team, task, workload, extras, episode_limit)?;
        let env = Hospital::new(sc).map_err(hospital_err)?;
        let (od, sd) = (sc.obs_dim(), sc.state_dim());
        let mut me = VecHospital {
            envs: vec![env; n_envs],
            auto_reset,
            obs: PyArray3::zeros(py, [n_envs, N_AGENTS, od], false).unbind(),
            state: PyArray2::zeros(py, [n_envs, sd], false).unbind(),
            avail: PyArray3::zeros(py, [n_envs, N_AGENTS, N_ACTIONS], false).unbind(),
            reward: PyArray1::zeros(py, [n_envs], false).unbind(),
            terminated: PyArray1::zeros(py, [n_envs], false).unbind(),
            truncated: PyArray1::zeros(py, [n_envs], false).unbind(),
            workloads: PyArray2::zeros(py, [n_envs, N_AGENTS], false).unbind(),
            final_obs: PyArray3::zeros(py, [n_envs, N_AGENTS, od], false).unbind(),
            final_state: PyArray2::zeros(py, [n_envs, sd], false).unbind(),
        };
        me.reset(py, None)?;
        Ok(me)
    }

    /// Resets the environments whose entry of `mask` (n_envs bools) is true, every one
    /// without a mask, and writes their rows of obs, state and avail (their reward, flags
    /// and workloads become 0).
    #[pyo3(signature = (mask=None))]
    fn reset(&mut self, py: Python<'_>, mask: Option<Vec<bool>>) -> PyResult<()> {
        let n = self.envs.len();
        if let Some(m) = &mask
            && m.len() != n
        {
            return Err(PyValueError::new_err(format!(
                "mask must have {n} entries, got {}",
                m.len()
            )));
        }
        out_slice!(py, self.obs, "obs", obs);
        out_slice!(py, self.state, "state", state);
        out_slice!(py, self.avail, "avail", avail);
        out_slice!(py, self.reward, "reward", reward);
        out_slice!(py, self.terminated, "terminated", terminated);
        out_slice!(py, self.truncated, "truncated", truncated);
        out_slice!(py, self.workloads, "workloads", workloads);
        for (i, env) in self.envs.iter_mut().enumerate() {
            if mask.as_ref().is_some_and(|m| !m[i]) {
                continue;
            }
            env.reset();
            Self::write_env(env, i, obs, state, avail);
            reward[i] = 0.0;
            terminated[i] = false;
            truncated[i] = false;
            workloads[i * N_AGENTS..(i + 1) * N_AGENTS].fill(0);
        }
        Ok(())
    }

    /// One round in every environment; `actions` is an integer array (n_envs, 3). Fills
    /// reward, terminated, truncated and workloads with the round's outcome and obs, state
    /// and avail with the next observation. With `auto_reset` a finished environment is
    /// reset at once: obs/state/avail then hold the new episode's first observation and
    /// `final_obs`/`final_state` the finished one's last (rows of other environments are
    /// left as they were). Without it, stepping a finished environment is an error
    /// (`reset(mask)` it first). Nothing moves unless every action is valid.
    fn step(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let acts = self.actions_from(actions)?;
        if !self.auto_reset
            && let Some(e) = self.envs.iter().position(Hospital::is_done)
        {
            return Err(PyRuntimeError::new_err(format!(
                "env {e}: the episode is over; reset it (reset(mask)) before stepping again"
            )));
        }
        out_slice!(py, self.obs, "obs", obs);
        out_slice!(py, self.state, "state", state);
        out_slice!(py, self.avail, "avail", avail);
        out_slice!(py, self.reward, "reward", reward);
        out_slice!(py, self.terminated, "terminated", terminated);
        out_slice!(py, self.truncated, "truncated", truncated);
        out_slice!(py, self.workloads, "workloads", workloads);
        out_slice!(py, self.final_obs, "final_obs", final_obs);
        out_slice!(py, self.final_state, "final_state", final_state);
        let sd = state.len() / self.envs.len();
        for (i, (env, a)) in self.envs.iter_mut().zip(&acts).enumerate() {
            // Auto-reset environments are never left done, so this only fails on a bug.
            let out = env.step(*a).map_err(hospital_err)?;
            reward[i] = out.reward;
            terminated[i] = out.terminated;
            truncated[i] = out.truncated;
            for (w, &x) in workloads[i * N_AGENTS..(i + 1) * N_AGENTS]
                .iter_mut()
                .zip(&out.workloads)
            {
                *w = i64::from(x);
            }
            Self::write_env(env, i, obs, state, avail);
            if self.auto_reset && out.done() {
                final_obs[i * sd..(i + 1) * sd].copy_from_slice(&obs[i * sd..(i + 1) * sd]);
                final_state[i * sd..(i + 1) * sd].copy_from_slice(&state[i * sd..(i + 1) * sd]);
                env.reset();
                Self::write_env(env, i, obs, state, avail);
            }
        }
        Ok(())
    }

    #[getter]
    fn n_envs(&self) -> usize {
        self.envs.len()
    }

    #[getter]
    fn auto_reset(&self) -> bool {
        self.auto_reset
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.envs[0].scenario().obs_dim()
    }

    #[getter]
    fn state_dim(&self) -> usize {
        self.envs[0].scenario().state_dim()
    }

    #[getter]
    fn episode_limit(&self) -> u32 {
        self.envs[0].scenario().episode_limit
    }

    /// (n_envs, 3, obs_dim) float32, rewritten in place by every step and reset.
    #[getter]
    fn obs(&self, py: Python<'_>) -> Py<PyArray3<f32>> {
        self.obs.clone_ref(py)
    }

    /// (n_envs, state_dim) float32.
    #[getter]
    fn state(&self, py: Python<'_>) -> Py<PyArray2<f32>> {
        self.state.clone_ref(py)
    }

    /// (n_envs, 3, 10) int8 action masks.
    #[getter]
    fn avail(&self, py: Python<'_>) -> Py<PyArray3<i8>> {
        self.avail.clone_ref(py)
    }

    /// (n_envs,) float64 team reward of the last round.
    #[getter]
    fn reward(&self, py: Python<'_>) -> Py<PyArray1<f64>> {
        self.reward.clone_ref(py)
    }

    #[getter]
    fn terminated(&self, py: Python<'_>) -> Py<PyArray1<bool>> {
        self.terminated.clone_ref(py)
    }

    #[getter]
    fn truncated(&self, py: Python<'_>) -> Py<PyArray1<bool>> {
        self.truncated.clone_ref(py)
    }

    /// (n_envs, 3) int64 workloads after the last round.
    #[getter]
    fn workloads(&self, py: Python<'_>) -> Py<PyArray2<i64>> {
        self.workloads.clone_ref(py)
    }

    #[getter]
    fn final_obs(&self, py: Python<'_>) -> Py<PyArray3<f32>> {
        self.final_obs.clone_ref(py)
    }

    #[getter]
    fn final_state(&self, py: Python<'_>) -> Py<PyArray2<f32>> {
        self.final_state.clone_ref(py)
    }

    /// The text drawing of environment `i`.
    fn render(&self, i: usize) -> PyResult<String> {
        self.envs.get(i).map(Hospital::render).ok_or_else(|| {
            PyValueError::new_err(format!(
                "env index {i} is out of range 0..{}",
                self.envs.len()
            ))
        })
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecHospital>()?;
    m.add("N_AGENTS", N_AGENTS)?;
    m.add("N_ACTIONS", N_ACTIONS)?;
    let names: Vec<&str> = fairgne_hospital::action::NAMES.to_vec();
    m.add("ACTION_NAMES", names)?;
    Ok(())
}
