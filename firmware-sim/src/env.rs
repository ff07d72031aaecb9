//! The closed loop one tick at a time for an agent outside this crate (the Python package's
//! environments, `firmware-sim/python`): [`Env::reset`] gives the first tick's observation,
//! [`Env::step`] applies an action and gives the next. The same plant, delay line, filter
//! and seeds as [`crate::closed_loop`], in the same order, so that an agent stepping the
//! blob's actor on [`ObservationKind::Belief`] reproduces `firmware-sim run` bit for bit
//! (episode k after `reset(seed)` and k - 1 plain resets is the run's episode k).
//!
//! What the agent sees each tick ([`TickObservation`]): the frames the bus delivered this
//! tick with their emission ticks (never a frame from the future: the delay line hands out
//! only what has arrived by the tick's read point), the newest frame received so far with its
//! age, and with a blob the delay filter's belief features and health. Actions are
//! normalised to [-1, 1] and mapped to actuator units by the blob's bounds (the plant's
//! control range without a blob), as the device maps the actor's output.

use crate::delay::{Arrival, DelayLine, DelaySpec, delay_line};
use crate::error::SimError;
use crate::models::{ModelVisitor, WindowVisitor, with_model, with_window};
use crate::plant::{Plant, Task, assets_dir};
use crate::rng::SimRng;
use filter_core::{
    ActionMode, DelayFilter, FilterConfig, FrameError, Health, Input, Model, ModelDims, Receipt,
    Sampling, Vector, Weights,
};
use std::any::Any;
use std::sync::{Mutex, OnceLock};

/// What the agent is given each tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObservationKind {
    /// The frames that arrived this tick, with their emission ticks.
    Frames,
    /// The newest frame received so far and its age (the memoryless agent's input).
    Newest,
    /// The delay filter's belief features (the method's input to the policy).
    Belief,
}

impl ObservationKind {
    /// Parses `frames`, `newest` or `belief`.
    pub fn parse(name: &str) -> Result<ObservationKind, SimError> {
        match name {
            "frames" => Ok(ObservationKind::Frames),
            "newest" => Ok(ObservationKind::Newest),
            "belief" => Ok(ObservationKind::Belief),
            other => Err(SimError::BadOption(format!(
                "observation `{other}`: use frames (what arrived this tick), newest (the newest frame and its age) or belief (the filter's features)"
            ))),
        }
    }
}

/// An environment's settings.
#[derive(Clone, Debug)]
pub struct EnvConfig {
    /// Task.
    pub task: Task,
    /// The delay model.
    pub delay: DelaySpec,
    /// Window D in ticks (one of [`crate::models::SUPPORTED_D`] with a blob).
    pub max_delay: u32,
    /// What the agent sees.
    pub observation: ObservationKind,
    /// The weight blob (the filter's model and the action bounds); `None`: with
    /// [`ObservationKind::Belief`] the task's shipped blob, else firmware-sim's random-weight
    /// one (as `run` without `--model`); with the other kinds no filter runs.
    pub blob: Option<Vec<u8>>,
    /// Run a blob trained on another task of the same sizes.
    pub force: bool,
    /// Gaussian noise of this variance on the normalised action before the plant
    /// ([`crate::closed_loop::RunConfig::action_noise`]).
    pub action_noise: Option<f64>,
    /// The filter's step budget per tick.
    pub step_budget: Option<u32>,
    /// End episodes (as truncated) after this many steps, if sooner than the task's limit.
    pub time_limit: Option<usize>,
}

/// One tick's observation.
#[derive(Clone, Debug, PartialEq)]
pub struct TickObservation {
    /// The tick.
    pub tick: u64,
    /// The frame the sensors sent this tick (for analysis: an agent under delays does not
    /// have it).
    pub emitted: Vec<f32>,
    /// The frames that arrived this tick (emission tick and values), in arrival order.
    pub frames: Vec<Arrival>,
    /// The newest frame received so far: its emission tick and values.
    pub newest: Option<Arrival>,
    /// The belief features (with a blob).
    pub features: Option<Vec<f32>>,
    /// The filter's health after this tick's frames (with a blob).
    pub health: Option<Health>,
    /// Of this tick's frames, how many the filter took, and how many came too late for it.
    pub accepted: u32,
    /// Frames too late for the window.
    pub late: u32,
}

/// What a step gives back.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    /// The next tick's observation.
    pub obs: TickObservation,
    /// The step's reward.
    pub reward: f64,
    /// The task ended (a fall, a goal).
    pub terminated: bool,
    /// The time limit was reached.
    pub truncated: bool,
    /// The actuator command the plant got.
    pub command: Vec<f64>,
}

/// A blob's model and window, behind one type: the filter and the actor.
trait Belief: Send + Sync {
    fn reset(&mut self, seed: u64);
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError>;
    fn features(&mut self) -> Vec<f32>;
    fn health(&self) -> Health;
    fn advance(&mut self, action: &[f32]);
    fn to_actuator(&self, action: &[f32]) -> Vec<f64>;
    fn decode(&self, features: &[f32]) -> Option<Vec<f32>>;
}

struct BeliefOf<M: ModelDims, const D: usize> {
    model: &'static Model<'static, M>,
    filter: DelayFilter<'static, M, D, 1>,
    config: FilterConfig,
}

impl<M: ModelDims, const D: usize> Belief for BeliefOf<M, D> {
    fn reset(&mut self, seed: u64) {
        self.config.seed = seed;
        self.filter = DelayFilter::new(self.model, self.config);
    }
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        self.filter.receive(tick, frame)
    }
    fn features(&mut self) -> Vec<f32> {
        self.filter.features().as_slice().to_vec()
    }
    fn health(&self) -> Health {
        self.filter.health()
    }
    fn advance(&mut self, action: &[f32]) {
        let _ = self.filter.advance(action);
    }
    fn to_actuator(&self, action: &[f32]) -> Vec<f64> {
        let mut a = M::Act::ZERO;
        a.as_mut_slice().iter_mut().zip(action).for_each(|(o, v)| *o = *v);
        self.model.to_actuator(&a).as_slice().iter().map(|v| f64::from(*v)).collect()
    }
    fn decode(&self, features: &[f32]) -> Option<Vec<f32>> {
        let mut f = M::Feat::ZERO;
        f.as_mut_slice().iter_mut().zip(features).for_each(|(o, v)| *o = *v);
        self.model.decode(&f).map(|o| o.as_slice().to_vec())
    }
}

/// The blob's model (interned: loaded once per distinct blob and kept for the process, as
/// the filter and the actor borrow it).
fn interned_model<M: ModelDims>(blob: &[u8]) -> Result<&'static Model<'static, M>, SimError> {
    type Entry = (&'static [u8], &'static (dyn Any + Send + Sync));
    static MODELS: OnceLock<Mutex<Vec<Entry>>> = OnceLock::new();
    let mut models = MODELS.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner());
    if let Some(m) = models.iter().find(|(b, _)| *b == blob).and_then(|(_, m)| m.downcast_ref()) {
        return Ok(m);
    }
    let bytes: &'static [u8] = Box::leak(blob.to_vec().into_boxed_slice());
    let model = Model::<M>::from_blob(bytes).map_err(|e| SimError::Blob("model".into(), e))?;
    let model: &'static Model<'static, M> = Box::leak(Box::new(model));
    models.push((bytes, model));
    Ok(model)
}

struct MakeBelief<'a> {
    blob: &'a [u8],
    max_delay: u32,
    config: FilterConfig,
}

impl ModelVisitor for MakeBelief<'_> {
    type Out = Result<Box<dyn Belief>, SimError>;
    fn visit<M: ModelDims>(self) -> Self::Out {
        with_window::<M, _>(self.max_delay, self)?
    }
}

impl WindowVisitor for MakeBelief<'_> {
    type Out = Result<Box<dyn Belief>, SimError>;
    fn visit<M: ModelDims, const D: usize>(self) -> Self::Out {
        let model = interned_model::<M>(self.blob)?;
        let filter = DelayFilter::<M, D, 1>::new(model, self.config);
        Ok(Box::new(BeliefOf { model, filter, config: self.config }))
    }
}

/// The blob's actor, as the firmware runs it (the mean action on the belief features).
pub struct Policy {
    actor: Box<dyn Actor>,
    features: usize,
    actions: usize,
}

trait Actor: Send + Sync {
    fn act(&self, features: &[f32]) -> Vec<f32>;
}

struct ActorOf<M: ModelDims>(&'static Model<'static, M>);

impl<M: ModelDims> Actor for ActorOf<M> {
    fn act(&self, features: &[f32]) -> Vec<f32> {
        let mut f = M::Feat::ZERO;
        f.as_mut_slice().iter_mut().zip(features).for_each(|(o, v)| *o = *v);
        self.0.act(&f, ActionMode::Mean, 0).as_slice().to_vec()
    }
}

struct MakeActor<'a>(&'a [u8]);

impl ModelVisitor for MakeActor<'_> {
    type Out = Result<Policy, SimError>;
    fn visit<M: ModelDims>(self) -> Self::Out {
        let model = interned_model::<M>(self.0)?;
        let features = <M::Feat as Vector>::LEN;
        let actions = <M::Act as Vector>::LEN;
        Ok(Policy { actor: Box::new(ActorOf(model)), features, actions })
    }
}

impl Policy {
    /// The actor of `blob` (a frame-input blob: the belief agent's).
    pub fn new(blob: &[u8]) -> Result<Policy, SimError> {
        let w = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
        if w.input != Input::Frames {
            return Err(SimError::BlobMismatch(
                "the blob's model takes stacked frames (method stack); a policy on belief features needs a frame model".into(),
            ));
        }
        with_model(w.dims, MakeActor(blob))?
    }

    /// The normalised action (in [-1, 1]) for belief `features`.
    pub fn act(&self, features: &[f32]) -> Result<Vec<f32>, SimError> {
        if features.len() != self.features {
            return Err(SimError::BadInput(format!(
                "features of length {}, the blob's model has {}",
                features.len(),
                self.features
            )));
        }
        if let Some(i) = features.iter().position(|v| !v.is_finite()) {
            return Err(SimError::BadInput(format!("feature {i} is not finite")));
        }
        Ok(self.actor.act(features))
    }

    /// Length of the features it takes.
    pub fn features_len(&self) -> usize {
        self.features
    }

    /// Length of the action it gives.
    pub fn actions_len(&self) -> usize {
        self.actions
    }
}

/// A closed loop stepped by an outside agent.
pub struct Env {
    cfg: EnvConfig,
    plant: Plant,
    line: Box<dyn DelayLine>,
    belief: Option<Box<dyn Belief>>,
    features: usize,
    ctrl: Vec<(f64, f64)>,
    seed: u64,
    reset_rng: SimRng,
    noise: SimRng,
    episode: u64,
    obs: Vec<f64>,
    newest: Option<Arrival>,
    /// The belief features of the last observation (for [`Env::belief_qpos`]).
    features_now: Option<Vec<f32>>,
    t: u64,
    started: bool,
}

impl Env {
    /// An environment for `cfg` (checks the blob against the task, the window and the
    /// observation kind; nothing runs until [`Env::reset`]).
    pub fn new(mut cfg: EnvConfig) -> Result<Env, SimError> {
        crate::closed_loop::check_action_noise(cfg.action_noise)?;
        crate::closed_loop::check_step_budget(cfg.step_budget)?;
        let plant = Plant::new(cfg.task, &assets_dir()?)?;
        if cfg.blob.is_none() && cfg.observation == ObservationKind::Belief {
            // As `firmware-sim run` without --model: the task's shipped blob, else the
            // deterministic random-weight one (its provenance says `random_init`).
            cfg.blob = Some(crate::models::shipped_blob(cfg.task).map_or_else(
                || crate::models::default_blob(plant.obs_dim(), plant.act_dim()),
                <[u8]>::to_vec,
            ));
        }
        let (belief, features) = match &cfg.blob {
            Some(blob) => {
                let w = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
                crate::models::check_blob_task(&w, cfg.task, cfg.force)?;
                crate::models::check_blob_fits(&w, &plant, cfg.task)?;
                if w.input != Input::Frames {
                    return Err(SimError::BlobMismatch(
                        "the blob's model takes stacked frames (method stack); these environments run the delay filter on single frames".into(),
                    ));
                }
                if !crate::models::SUPPORTED_D.contains(&cfg.max_delay) {
                    return Err(SimError::BadOption(format!(
                        "max_delay {}: the filter is compiled for D in {:?}",
                        cfg.max_delay,
                        crate::models::SUPPORTED_D
                    )));
                }
                let config = FilterConfig {
                    seed: 0,
                    sampling: Sampling::Sample,
                    max_steps_per_tick: cfg.step_budget,
                    surprise: true,
                    ..FilterConfig::default()
                };
                let make = MakeBelief { blob, max_delay: cfg.max_delay, config };
                let features = (w.dims.deter + w.dims.groups * w.dims.classes) as usize;
                (Some(with_model(w.dims, make)??), features)
            }
            None => (None, 0),
        };
        let line = delay_line(&cfg.delay, cfg.max_delay, plant.dt(), plant.obs_dim(), 0)?;
        let ctrl = plant.ctrl_range();
        Ok(Env {
            cfg,
            plant,
            line,
            belief,
            features,
            ctrl,
            seed: 0,
            reset_rng: SimRng::new(0, 1),
            noise: SimRng::new(0, 0xAC7),
            episode: 0,
            obs: Vec::new(),
            newest: None,
            features_now: None,
            t: 0,
            started: false,
        })
    }

    /// The settings.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Observation length (one frame).
    pub fn obs_len(&self) -> usize {
        self.plant.obs_dim()
    }

    /// Action length.
    pub fn act_len(&self) -> usize {
        self.plant.act_dim()
    }

    /// Belief feature length (0 without a blob).
    pub fn features_len(&self) -> usize {
        self.features
    }

    /// The control period, seconds.
    pub fn dt(&self) -> f64 {
        self.plant.dt()
    }

    /// The plant (its state, for rendering).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The joint positions the belief decodes to (the ghost `run --video` draws): the blob's
    /// decoder on the last observation's features, mapped back to positions
    /// ([`Task::positions_from_obs`]); `None` without a filter or a decoder. Reads only what
    /// the last step computed: it changes nothing.
    pub fn belief_qpos(&self) -> Option<Vec<f64>> {
        let obs = self.belief.as_ref()?.decode(self.features_now.as_deref()?)?;
        let obs: Vec<f64> = obs.iter().map(|v| f64::from(*v)).collect();
        self.cfg.task.positions_from_obs(&obs, &self.plant.state().0)
    }

    /// Starts an episode: with `seed`, everything from that seed (the run's episode 0 of
    /// `--seed SEED`); without, the next episode of the current seed.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<TickObservation, SimError> {
        if let Some(seed) = seed.or((!self.started).then_some(0)) {
            self.seed = seed;
            self.episode = 0;
            self.reset_rng = SimRng::new(seed, 1);
            self.line = delay_line(
                &self.cfg.delay,
                self.cfg.max_delay,
                self.plant.dt(),
                self.plant.obs_dim(),
                seed,
            )?;
        } else {
            self.episode += 1;
        }
        self.started = true;
        self.obs = self.plant.reset(&mut self.reset_rng);
        self.line.reset();
        if let Some(b) = &mut self.belief {
            b.reset(self.seed);
        }
        self.noise =
            SimRng::new(self.seed ^ self.episode.wrapping_mul(0x9E37_79B9_7F4A_7C15), 0xAC7);
        self.newest = None;
        self.t = 0;
        Ok(self.observe())
    }

    /// Emits this tick's observation and takes what arrived.
    fn observe(&mut self) -> TickObservation {
        let sent: Vec<f32> = self.obs.iter().map(|v| *v as f32).collect();
        self.line.emit(self.t, &sent);
        let frames = self.line.arrivals(self.t);
        let (mut accepted, mut late) = (0, 0);
        for a in &frames {
            if self.newest.as_ref().is_none_or(|n| a.tick > n.tick) {
                self.newest = Some(a.clone());
            }
            if let Some(b) = &mut self.belief {
                match b.receive(a.tick, &a.obs) {
                    Ok(Receipt::Accepted) => accepted += 1,
                    Err(FrameError::TooLate { .. }) => late += 1,
                    _ => {}
                }
            }
        }
        let (features, health) = self.belief_now();
        TickObservation {
            tick: self.t,
            emitted: sent,
            frames,
            newest: self.newest.clone(),
            features,
            health,
            accepted,
            late,
        }
    }

    /// Applies the normalised `action` (each in [-1, 1]) and moves to the next tick.
    pub fn step(&mut self, action: &[f64]) -> Result<StepOutcome, SimError> {
        if !self.started {
            return Err(SimError::BadInput("step before reset".into()));
        }
        if action.len() != self.act_len() {
            return Err(SimError::BadInput(format!(
                "an action of {} values; {} takes {}",
                action.len(),
                self.cfg.task.name(),
                self.act_len()
            )));
        }
        if let Some(i) = action.iter().position(|v| !v.is_finite()) {
            return Err(SimError::BadInput(format!("action {i} is not finite")));
        }
        // As the agent's output reaches the device: f32, within [-1, 1].
        let chosen: Vec<f32> = action.iter().map(|v| (*v as f32).clamp(-1.0, 1.0)).collect();
        let mut applied = chosen.clone();
        crate::closed_loop::add_action_noise(&mut applied, self.cfg.action_noise, &mut self.noise);
        let command = match &self.belief {
            Some(b) => b.to_actuator(&applied),
            None => applied
                .iter()
                .zip(&self.ctrl)
                .map(|(a, (lo, hi))| lo + (f64::from(*a) + 1.0) * 0.5 * (hi - lo))
                .collect(),
        };
        let step = self.plant.step(&command)?;
        if let Some(b) = &mut self.belief {
            b.advance(&chosen);
        }
        self.t += 1;
        self.obs = step.obs;
        let limit = self.cfg.time_limit.is_some_and(|l| self.t >= l as u64);
        let truncated = step.truncated || (limit && !step.terminated);
        // After the last step the episode is over: its final frame is not sent (as in the
        // closed loop, whose delay line and seeds the next episode then continues alike).
        let obs =
            if step.terminated || truncated { self.final_observation() } else { self.observe() };
        Ok(StepOutcome {
            obs,
            reward: step.reward,
            terminated: step.terminated,
            truncated,
            command,
        })
    }

    /// The filter's features and health at this point of the tick (with a filter), the
    /// features kept for [`Env::belief_qpos`].
    fn belief_now(&mut self) -> (Option<Vec<f32>>, Option<Health>) {
        let (features, health) = match &mut self.belief {
            Some(b) => (Some(b.features()), Some(b.health())),
            None => (None, None),
        };
        self.features_now.clone_from(&features);
        (features, health)
    }

    /// The observation after an episode's last step: the plant's final frame, nothing
    /// delivered, the belief as the filter predicts it. The frames still in flight are
    /// drained for D + 1 ticks as the closed loop drains them (for the recorded delays; the
    /// delay line's draws then continue alike into the next episode).
    fn final_observation(&mut self) -> TickObservation {
        for extra in self.t..self.t + u64::from(self.cfg.max_delay) + 1 {
            let _ = self.line.arrivals(extra);
        }
        let (features, health) = self.belief_now();
        TickObservation {
            tick: self.t,
            emitted: self.obs.iter().map(|v| *v as f32).collect(),
            frames: Vec::new(),
            newest: self.newest.clone(),
            features,
            health,
            accepted: 0,
            late: 0,
        }
    }
}
