//! The Python face of firmware-sim (module `dafilter._dafilter`): the closed loop stepped from
//! Python ([`firmware_sim::env`]), the blob's actor, and the renderer of `run --video`, in
//! process. The `dafilter` package (`python/dafilter`) wraps them as gymnasium environments.
//!
//! Arrays cross as little-endian `f32` bytes (numpy reads them without a copy per element);
//! every refusal is a `ValueError` carrying firmware-sim's own message. A step releases the
//! GIL, so vector environments in threads run side by side.

use firmware_sim::delay::{Arrival, DelaySpec};
use firmware_sim::env::{Env, EnvConfig, ObservationKind, Policy, TickObservation};
use firmware_sim::error::SimError;
use firmware_sim::plant::Task;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

fn value_error(e: SimError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn f32_bytes<'py>(py: Python<'py>, v: &[f32]) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    PyBytes::new(py, &bytes)
}

fn frame<'py>(py: Python<'py>, a: &Arrival) -> PyResult<Bound<'py, PyAny>> {
    Ok((a.tick, f32_bytes(py, &a.obs)).into_pyobject(py)?.into_any())
}

/// One tick's observation as a dict: `tick`, `emitted` (bytes), `frames` (a list of
/// `(emission tick, bytes)`), `newest` (one or `None`), `features` (bytes or `None`),
/// `health` (a dict or `None`), `accepted`, `late`.
fn observation<'py>(py: Python<'py>, o: &TickObservation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("tick", o.tick)?;
    d.set_item("emitted", f32_bytes(py, &o.emitted))?;
    let frames = PyList::empty(py);
    for a in &o.frames {
        frames.append(frame(py, a)?)?;
    }
    d.set_item("frames", frames)?;
    match &o.newest {
        Some(a) => d.set_item("newest", frame(py, a)?)?,
        None => d.set_item("newest", py.None())?,
    }
    match &o.features {
        Some(f) => d.set_item("features", f32_bytes(py, f))?,
        None => d.set_item("features", py.None())?,
    }
    match &o.health {
        Some(h) => {
            let hd = PyDict::new(py);
            hd.set_item("staleness", h.staleness)?;
            hd.set_item("lag", h.lag)?;
            hd.set_item("missing_in_window", h.missing_in_window)?;
            hd.set_item("lost", h.lost)?;
            hd.set_item("budget_dropped", h.budget_dropped)?;
            hd.set_item("steps_this_tick", h.steps_this_tick)?;
            hd.set_item("catching_up", h.catching_up)?;
            hd.set_item("surprise", h.surprise)?;
            d.set_item("health", hd)?;
        }
        None => d.set_item("health", py.None())?,
    }
    d.set_item("accepted", o.accepted)?;
    d.set_item("late", o.late)?;
    Ok(d)
}

/// What `Core.step` returns: the observation, the reward, terminated, truncated and the
/// actuator command.
type StepTuple<'py> = (Bound<'py, PyDict>, f64, bool, bool, Vec<f64>);

/// The closed loop of one task, stepped from Python.
#[pyclass(module = "dafilter._dafilter")]
struct Core {
    env: Env,
}

#[pymethods]
impl Core {
    /// `Core(task, delay, max_delay, observation, model=None, force=False,
    /// action_noise=None, step_budget=None, time_limit=None)`: `model` is a blob's bytes
    /// (`None`: the task's shipped blob, if any).
    #[new]
    #[pyo3(signature = (task, delay, max_delay, observation, model=None, force=false, action_noise=None, step_budget=None, time_limit=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        task: &str,
        delay: &str,
        max_delay: u32,
        observation: &str,
        model: Option<Vec<u8>>,
        force: bool,
        action_noise: Option<f64>,
        step_budget: Option<u32>,
        time_limit: Option<usize>,
    ) -> PyResult<Core> {
        let cfg = EnvConfig {
            task: Task::parse(task).map_err(value_error)?,
            delay: DelaySpec::parse(delay, max_delay).map_err(value_error)?,
            max_delay,
            observation: ObservationKind::parse(observation).map_err(value_error)?,
            blob: model,
            force,
            action_noise,
            step_budget,
            time_limit,
        };
        Ok(Core { env: Env::new(cfg).map_err(value_error)? })
    }

    /// Observation length (one frame).
    #[getter]
    fn obs_len(&self) -> usize {
        self.env.obs_len()
    }

    /// Action length.
    #[getter]
    fn act_len(&self) -> usize {
        self.env.act_len()
    }

    /// Belief feature length (0 without a model).
    #[getter]
    fn features_len(&self) -> usize {
        self.env.features_len()
    }

    /// Whether a model (the filter) runs.
    #[getter]
    fn has_model(&self) -> bool {
        self.env.config().blob.is_some()
    }

    /// The control period, seconds.
    #[getter]
    fn dt(&self) -> f64 {
        self.env.dt()
    }

    /// The task's short name.
    #[getter]
    fn task(&self) -> String {
        self.env.config().task.name()
    }

    /// The time limit in ticks (the task's, or the one given if sooner).
    #[getter]
    fn max_steps(&self) -> usize {
        let task = self.env.config().task.max_steps();
        self.env.config().time_limit.map_or(task, |l| l.min(task))
    }

    /// Starts an episode (`seed`: the run's episode 0 of `--seed SEED`; `None`: the next
    /// episode).
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyDict>> {
        let env = &mut self.env;
        let o = py.detach(|| env.reset(seed)).map_err(value_error)?;
        observation(py, &o)
    }

    /// Applies the normalised action and returns `(observation, reward, terminated,
    /// truncated, command)`.
    fn step<'py>(&mut self, py: Python<'py>, action: Vec<f64>) -> PyResult<StepTuple<'py>> {
        let env = &mut self.env;
        let s = py.detach(|| env.step(&action)).map_err(value_error)?;
        Ok((observation(py, &s.obs)?, s.reward, s.terminated, s.truncated, s.command))
    }

    /// The plant's joint positions (for rendering).
    fn qpos(&self) -> Vec<f64> {
        self.env.plant().state().0
    }

    /// The joint positions the belief decodes to (`run --video`'s ghost), if the model has a
    /// decoder.
    fn belief_qpos(&self) -> Option<Vec<f64>> {
        self.env.belief_qpos()
    }
}

/// A blob's actor, as the firmware runs it.
#[pyclass(module = "dafilter._dafilter", name = "Policy")]
struct PyPolicy {
    policy: Policy,
}

#[pymethods]
impl PyPolicy {
    /// `Policy(blob_bytes)`.
    #[new]
    fn new(blob: Vec<u8>) -> PyResult<PyPolicy> {
        Ok(PyPolicy { policy: Policy::new(&blob).map_err(value_error)? })
    }

    /// The normalised action for belief `features` (float32 values).
    fn act(&self, features: Vec<f32>) -> PyResult<Vec<f32>> {
        self.policy.act(&features).map_err(value_error)
    }

    /// Feature length.
    #[getter]
    fn features_len(&self) -> usize {
        self.policy.features_len()
    }

    /// Action length.
    #[getter]
    fn actions_len(&self) -> usize {
        self.policy.actions_len()
    }
}

/// The offscreen renderer of `run --video` (MuJoCo's, through EGL): one per thread.
#[pyclass(module = "dafilter._dafilter", unsendable)]
struct Renderer {
    renderer: firmware_sim::video::SceneRenderer,
}

#[pymethods]
impl Renderer {
    /// `Renderer(task, width, height)`.
    #[new]
    fn new(task: &str, width: u32, height: u32) -> PyResult<Renderer> {
        let task = Task::parse(task).map_err(value_error)?;
        let assets = firmware_sim::plant::assets_dir().map_err(value_error)?;
        let renderer = firmware_sim::video::SceneRenderer::new(task, &assets, (width, height))
            .map_err(value_error)?;
        Ok(Renderer { renderer })
    }

    /// RGB bytes (`height * width * 3`, top row first) of the plant at `qpos` and, if given,
    /// the belief's ghost at `ghost`.
    #[pyo3(signature = (qpos, ghost=None))]
    fn render<'py>(
        &mut self,
        py: Python<'py>,
        qpos: Vec<f64>,
        ghost: Option<Vec<f64>>,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let rgb = self.renderer.render(&qpos, ghost.as_deref()).map_err(value_error)?;
        Ok(PyBytes::new(py, rgb))
    }
}

/// The short names of the tasks, velocities-included first.
#[pyfunction]
fn task_names() -> Vec<String> {
    Task::all_names()
}

/// gymnasium's id of a task's family (`HalfCheetah-v5`).
#[pyfunction]
fn gym_id(task: &str) -> PyResult<&'static str> {
    Ok(Task::parse(task).map_err(value_error)?.gym_id())
}

/// The task's shipped trained blob, if it has one.
#[pyfunction]
fn shipped_blob<'py>(py: Python<'py>, task: &str) -> PyResult<Option<Bound<'py, PyBytes>>> {
    let task = Task::parse(task).map_err(value_error)?;
    Ok(firmware_sim::models::shipped_blob(task).map(|b| PyBytes::new(py, b)))
}

#[pymodule]
fn _dafilter(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Core>()?;
    m.add_class::<PyPolicy>()?;
    m.add_class::<Renderer>()?;
    m.add_function(wrap_pyfunction!(task_names, m)?)?;
    m.add_function(wrap_pyfunction!(gym_id, m)?)?;
    m.add_function(wrap_pyfunction!(shipped_blob, m)?)?;
    Ok(())
}
