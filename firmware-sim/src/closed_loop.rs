//! The closed loop: plant -> delay line (bus) -> filter-core -> actuators, one control tick
//! at a time, exactly as the device would run it.
//!
//! Per tick `t`: the plant's observation `o_t` is emitted (as `f32`, as a sensor sends it),
//! everything that has arrived by the controller's read point is handed to the agent with its
//! emission tick, the agent picks a normalised action, the blob's bounds map it to actuator
//! units, and the plant steps. Agents:
//! - `belief`: filter-core's delay filter (window D) and the blob's actor on its features.
//! - `memoryless`: the newest frame received so far, fed to a zero-delay filter as if it
//!   were the current observation.
//! - `wait`: like memoryless on ticks where a newer frame arrived, the zero action otherwise.
//! - `stack`: the last D + 1 frames, zero-filled, with received flags, as the observation of
//!   a zero-window filter (the `stack` baseline; needs a stacked-input blob).
//!
//! The controllers live in [`crate::controller`], what a run reports in [`crate::summary`];
//! this module holds the settings and the loop: a tick step and an episode end.

pub use crate::agent::Agent;
use crate::controller::{Controller, FrameController, StackController};
use crate::delay::{DelayLine, DelaySpec, delay_line};
use crate::error::SimError;
use crate::models::{
    ModelVisitor, StackVisitor, WindowVisitor, with_model, with_stack_model, with_window,
};
use crate::plant::{Plant, Task, assets_dir};
use crate::rng::SimRng;
use crate::summary::{Compute, FrameCounts, HealthAcc, ModelInfo};
pub use crate::summary::{
    EpisodeSummary, HealthSummary, RunSummary, StepRow, steps_csv, summary_text,
};
use crate::video::VideoTick;
use filter_core::{
    ActionMode, DelayFilter, FilterConfig, FrameError, FrameStack, Input, Model, ModelDims,
    Receipt, Sampling, Vector, Weights,
};
use std::collections::BTreeMap;
use std::time::Instant;

/// A closed-loop run's settings.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Task.
    pub task: Task,
    /// Delay spec text (for reports).
    pub delay_label: String,
    /// Parsed delay model.
    pub delay: DelaySpec,
    /// Window D in ticks.
    pub max_delay: u32,
    /// Episodes.
    pub episodes: usize,
    /// Seed of everything (plant resets, bus, filter samples).
    pub seed: u64,
    /// Controller.
    pub agent: Agent,
    /// Observation index whose decoded belief is recorded (for the plot).
    pub signal: usize,
    /// Show a progress bar.
    pub progress: bool,
    /// Explore: sample actions from the actor (keyed by the seed) instead of its mean.
    pub explore: bool,
    /// End episodes after this many ticks (truncation), if shorter than the task's limit.
    pub time_limit: Option<usize>,
    /// The delay filter's step budget (`FilterConfig::max_steps_per_tick`); `None`: unlimited.
    pub step_budget: Option<u32>,
    /// Compute the surprise health figure (one extra prior head per newly fused frame; on by
    /// default, off where nobody reads it, e.g. host-train's collection).
    pub surprise: bool,
    /// Record every bus transmission into `RunSummary::bus_log` (`--log-candump`).
    pub log_bus: bool,
    /// Record this episode's states and belief into `RunSummary::video` (`--video`).
    pub video_episode: Option<usize>,
    /// Gaussian noise of this variance added to each component of the normalised action
    /// before the plant, clipped to [-1, 1] (the paper's stochastic tasks, alpha; `None`: a
    /// deterministic plant). The agent, its filter and the recorded episode keep the action
    /// it chose; only the plant sees the noise.
    pub action_noise: Option<f64>,
}

/// The largest action-noise variance a run takes (the normalised action spans [-1, 1]).
pub const MAX_ACTION_NOISE: f64 = 100.0;

/// Refuses an action-noise variance that is not finite, not positive or above
/// [`MAX_ACTION_NOISE`].
pub fn check_action_noise(noise: Option<f64>) -> Result<(), SimError> {
    match noise {
        Some(a) if !(a.is_finite() && a > 0.0 && a <= MAX_ACTION_NOISE) => {
            Err(SimError::BadOption(format!(
                "--action-noise {a}: a variance in (0, {MAX_ACTION_NOISE}] (the paper's alpha; leave it out for a deterministic plant)"
            )))
        }
        _ => Ok(()),
    }
}

/// Refuses a step budget below filter-core's [`filter_core::MIN_STEP_BUDGET`] (the filter
/// would raise it silently; a user who asked for 2 steps a tick should hear that 3 is least).
pub fn check_step_budget(budget: Option<u32>) -> Result<(), SimError> {
    match budget {
        Some(b) if b < filter_core::MIN_STEP_BUDGET => Err(SimError::BadOption(format!(
            "--step-budget {b} is below the minimum of {} (one step carries the belief forward, one keeps pace with the new tick, one catches up)",
            filter_core::MIN_STEP_BUDGET
        ))),
        _ => Ok(()),
    }
}

/// Adds the task's action noise (`variance`: the paper's alpha) to the normalised action
/// the plant will see, one draw of `rng` per component, clipped to [-1, 1]; nothing without
/// it. The closed loop and [`crate::env`] share it, so that both draw the same numbers.
pub fn add_action_noise(applied: &mut [f32], variance: Option<f64>, rng: &mut SimRng) {
    if let Some(variance) = variance {
        let sd = variance.sqrt();
        for a in applied {
            *a = (f64::from(*a) + sd * rng.normal()).clamp(-1.0, 1.0) as f32;
        }
    }
}

impl RunConfig {
    /// One episode of `task` under `delay` with window `max_delay`, seed 0, the belief agent,
    /// acting on the actor's mean, no progress bar, the task's own time limit. Parses both
    /// names; adjust the rest with struct-update syntax.
    pub fn new(task: &str, delay: &str, max_delay: u32) -> Result<RunConfig, SimError> {
        Ok(RunConfig {
            task: Task::parse(task)?,
            delay_label: delay.to_string(),
            delay: DelaySpec::parse(delay, max_delay)?,
            max_delay,
            episodes: 1,
            seed: 0,
            agent: Agent::Belief,
            signal: 0,
            progress: false,
            explore: false,
            time_limit: None,
            step_budget: None,
            surprise: true,
            log_bus: false,
            video_episode: None,
            action_noise: None,
        })
    }
}

/// One recorded episode, complete and time-ordered, with each observation's delay: what
/// host-train stores in its replay buffer.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    /// `obs[t]`: the observation of tick t as the sensors sent it (`f32`), t = 0..=T.
    pub obs: Vec<Vec<f32>>,
    /// `actions[t]`: the normalised action applied after tick t, t = 0..T.
    pub actions: Vec<Vec<f32>>,
    /// `rewards[t]`: the reward of step t.
    pub rewards: Vec<f64>,
    /// Whether the last step terminated (rather than hit the time limit).
    pub terminated: bool,
    /// `delays[t]`: ticks until obs t was usable by the filter, `None` if never (lost, or
    /// later than D). Observations in flight at the end are waited for, up to D ticks.
    pub delays: Vec<Option<u32>>,
}

/// An observation as a sensor sends it.
fn to_f32(o: &[f64]) -> Vec<f32> {
    o.iter().map(|v| *v as f32).collect()
}

/// Summary, per-tick rows and recorded episodes.
pub type Outcome = (RunSummary, Vec<StepRow>, Vec<Episode>);

struct Typed<'a> {
    blob: &'a [u8],
    cfg: &'a RunConfig,
}

impl ModelVisitor for Typed<'_> {
    type Out = Result<Outcome, SimError>;
    fn visit<M: ModelDims>(self) -> Self::Out {
        with_window::<M, _>(self.cfg.max_delay, self)?
    }
}

impl WindowVisitor for Typed<'_> {
    type Out = Result<Outcome, SimError>;
    fn visit<M: ModelDims, const D: usize>(self) -> Self::Out {
        let model =
            Model::<M>::from_blob(self.blob).map_err(|e| SimError::Blob("model".into(), e))?;
        let config = filter_config(self.cfg);
        let ctl = FrameController {
            filter: DelayFilter::<M, D, 1>::new(&model, config),
            latest_filter: DelayFilter::<M, 0, 1>::new(&model, config),
            latest: None,
            agent: self.cfg.agent,
        };
        run_loop(&model, self.cfg, ctl)
    }
}

impl StackVisitor for Typed<'_> {
    type Out = Result<Outcome, SimError>;
    fn visit<M: ModelDims, const W: usize>(self) -> Self::Out {
        let model =
            Model::<M>::from_blob(self.blob).map_err(|e| SimError::Blob("model".into(), e))?;
        FrameStack::<M, W>::check(&model).map_err(|e| SimError::Blob("model".into(), e))?;
        let ctl = StackController {
            stack: FrameStack::<M, W>::new(),
            filter: DelayFilter::<M, 0, 1>::new(&model, filter_config(self.cfg)),
            lag: 0,
        };
        run_loop(&model, self.cfg, ctl)
    }
}

/// Runs the closed loop and returns the summary and every tick's row.
pub fn run(blob: &[u8], cfg: &RunConfig) -> Result<(RunSummary, Vec<StepRow>), SimError> {
    run_recorded(blob, cfg).map(|(s, r, _)| (s, r))
}

/// Runs the closed loop and also returns every episode's trajectory with its delays.
pub fn run_recorded(blob: &[u8], cfg: &RunConfig) -> Result<Outcome, SimError> {
    check_action_noise(cfg.action_noise)?;
    let weights = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
    let plant = Plant::new(cfg.task, &assets_dir()?)?;
    crate::models::check_blob_fits(&weights, &plant, cfg.task)?;
    let frame = weights.input.frame_len(weights.dims.obs).unwrap_or(0);
    match (weights.input, cfg.agent) {
        (Input::Stack { window }, Agent::Stack) => {
            if window != cfg.max_delay + 1 {
                return Err(SimError::BlobMismatch(format!(
                    "the blob stacks {window} frames (trained for max delay {}); run it with --max-delay {}",
                    window - 1,
                    window - 1
                )));
            }
            with_stack_model(weights.dims, frame, window, Typed { blob, cfg })?
        }
        (Input::Stack { .. }, agent) => Err(SimError::BlobMismatch(format!(
            "the blob's model takes stacked frames (method stack); the {} agent needs a frame model: use --agent stack",
            agent.name()
        ))),
        (_, Agent::Stack) => Err(SimError::BlobMismatch(
            "the stack agent needs a blob trained with --method stack (stacked-frame input); this one takes single frames".into(),
        )),
        _ => with_model(weights.dims, Typed { blob, cfg })?,
    }
}

fn filter_config(cfg: &RunConfig) -> FilterConfig {
    FilterConfig {
        seed: cfg.seed,
        sampling: Sampling::Sample,
        max_steps_per_tick: cfg.step_budget,
        surprise: cfg.surprise,
        ..FilterConfig::default()
    }
}

/// The run-wide state of the loop: the plant, the delay line, the controller and everything
/// the summary accumulates.
struct Loop<'a, 'm, M: ModelDims, C: Controller<M>> {
    model: &'a Model<'m, M>,
    cfg: &'a RunConfig,
    ctl: C,
    plant: Plant,
    line: Box<dyn DelayLine>,
    mode: ActionMode,
    rows: Vec<StepRow>,
    frames: FrameCounts,
    hist: BTreeMap<u64, u64>,
    newest_age: crate::summary::NewestAge,
    /// With a step budget: the newest fused frame's age ([`RunSummary::newest_fused_age`]).
    newest_fused_age: Option<crate::summary::NewestAge>,
    total_steps: u64,
    total_ticks: u64,
    total_ns: u128,
    health: HealthAcc,
    has_health: bool,
    video: Vec<VideoTick>,
}

/// One episode's state.
struct EpisodeRun {
    index: usize,
    obs: Vec<f64>,
    rec: Episode,
    /// Emission tick -> the tick its frame was first usable.
    used_at: BTreeMap<u64, u64>,
    newest_arrived: Option<u64>,
    /// Emission tick of the newest frame accepted so far.
    newest_accepted: Option<u64>,
    /// The plant's action noise (drawn only with `RunConfig::action_noise`).
    noise: SimRng,
    /// Delay of the newest frame received so far, when it arrived.
    newest_delay: Option<u64>,
    ret: f64,
    t: u64,
    /// Ticks that ended with the torso upside down ([`crate::plant::Plant::upside_down`]).
    upside_down_ticks: u64,
}

impl<M: ModelDims, C: Controller<M>> Loop<'_, '_, M, C> {
    /// One control tick: emit, deliver, act, step the plant, record. Returns the plant step
    /// (its termination flags end the episode).
    fn tick(&mut self, ep: &mut EpisodeRun) -> Result<crate::plant::StepResult, SimError> {
        let (cfg, model, t) = (self.cfg, self.model, ep.t);
        let signal_true = ep.obs.get(cfg.signal).copied().unwrap_or(f64::NAN);
        let filmed = cfg.video_episode == Some(ep.index);
        let qpos = if filmed { self.plant.state().0 } else { Vec::new() };
        let sent = to_f32(&ep.obs);
        self.line.emit(t, &sent);
        ep.rec.obs.push(sent);
        self.frames.emitted += 1;
        let arrivals = self.line.arrivals(t);
        let start = Instant::now();
        let before = self.ctl.model_steps();
        let (mut accepted, mut late, mut fresh) = (0u32, 0u32, false);
        for a in &arrivals {
            if ep.newest_arrived.is_some_and(|n| a.tick < n) {
                self.frames.reordered += 1;
            }
            if ep.newest_arrived.is_none_or(|n| a.tick > n) {
                fresh = true;
                ep.newest_delay = Some(t - a.tick);
            }
            ep.newest_arrived = Some(ep.newest_arrived.map_or(a.tick, |n| n.max(a.tick)));
            match self.ctl.receive(a.tick, &a.obs) {
                Ok(Receipt::Accepted) => {
                    accepted += 1;
                    *self.hist.entry(t - a.tick).or_default() += 1;
                    ep.newest_accepted = Some(ep.newest_accepted.map_or(a.tick, |n| n.max(a.tick)));
                    ep.used_at.insert(a.tick, t);
                }
                Ok(Receipt::Duplicate) => self.frames.duplicate += 1,
                Err(FrameError::TooLate { .. }) => late += 1,
                Err(_) => {}
            }
        }
        self.newest_age.add(ep.newest_accepted.map(|n| t - n));
        let (action, features) = self.ctl.act(model, self.mode, fresh);
        self.total_ns += start.elapsed().as_nanos();
        let health = self.ctl.health();
        if let Some(h) = &health {
            self.health.add(h);
            self.has_health = true;
        }
        if let (Some(fused), Some(h)) = (self.newest_fused_age.as_mut(), &health) {
            // The belief is exact given the frames received by t - lag: the newest of them.
            let by = t.checked_sub(h.lag);
            let newest = ep
                .used_at
                .iter()
                .rev()
                .find(|(_, arrived)| by.is_some_and(|by| **arrived <= by))
                .map(|(tick, _)| t - tick);
            fused.add(newest);
        }
        let mut applied = action;
        add_action_noise(applied.as_mut_slice(), cfg.action_noise, &mut ep.noise);
        let actuator = model.to_actuator(&applied);
        let cmd: Vec<f64> = actuator.as_slice().iter().map(|v| *v as f64).collect();
        let step = self.plant.step(&cmd)?;
        if self.plant.upside_down() == Some(true) {
            ep.upside_down_ticks += 1;
        }
        ep.rec.actions.push(action.as_slice().to_vec());
        ep.rec.rewards.push(step.reward);
        self.ctl.advance(action.as_slice());
        let kappa_lag = self.ctl.kappa_lag(t);
        self.frames.delivered += accepted as u64;
        self.frames.late += late as u64;
        let recomputed = self.ctl.model_steps().saturating_sub(before);
        self.total_steps += recomputed as u64;
        self.total_ticks += 1;
        let belief_obs = model.decode(&features);
        let decoded = belief_obs.as_ref().and_then(|o| o.as_slice().get(cfg.signal).copied());
        self.rows.push(StepRow {
            episode: ep.index,
            tick: t,
            reward: step.reward,
            arrived: arrivals.len() as u32,
            accepted,
            late,
            kappa_lag,
            recomputed,
            missing: health.map_or(0, |h| h.missing_in_window),
            lost: health.map_or(0, |h| h.lost),
            dropped: health.map_or(0, |h| h.budget_dropped),
            catchup_lag: health.map_or(0, |h| h.lag),
            surprise: health.and_then(|h| h.surprise).map(f64::from),
            signal_true,
            signal_belief: decoded.map_or(f64::NAN, |v| v as f64),
            action_0: cmd.first().copied().unwrap_or(0.0),
        });
        ep.ret += step.reward;
        if filmed {
            self.video.push(VideoTick {
                tick: t,
                qpos,
                belief_obs: belief_obs.map(|o| o.as_slice().to_vec()),
                newest_delay: ep.newest_delay,
                staleness: ep.newest_arrived.map(|n| t - n),
                kappa_lag,
                return_so_far: ep.ret,
            });
        }
        ep.t += 1;
        Ok(step)
    }

    /// Closes an episode: the final observation, the delays of the frames still in flight
    /// (waited for up to D ticks, as the filter would have taken them while within its
    /// window), and the episode's result.
    fn end_episode(&mut self, mut ep: EpisodeRun, terminated: bool) -> (Episode, EpisodeSummary) {
        if let Some(h) = self.ctl.health() {
            self.health.end_episode(&h);
        }
        let d = self.cfg.max_delay as u64;
        ep.rec.obs.push(to_f32(&ep.obs));
        for extra in ep.t..ep.t + d + 1 {
            for a in self.line.arrivals(extra) {
                if extra - a.tick <= d {
                    ep.used_at.entry(a.tick).or_insert(extra);
                }
            }
        }
        ep.rec.delays =
            (0..=ep.t).map(|tau| ep.used_at.get(&tau).map(|at| (at - tau) as u32)).collect();
        ep.rec.terminated = terminated;
        let success = self.cfg.task.success_threshold().map(|th| ep.ret >= th);
        let upside_down =
            self.cfg.task.pitch_qpos().map(|_| ep.upside_down_ticks as f64 / ep.t.max(1) as f64);
        let summary = EpisodeSummary { ret: ep.ret, steps: ep.t, terminated, success, upside_down };
        (ep.rec, summary)
    }
}

fn progress_bar(cfg: &RunConfig) -> indicatif::ProgressBar {
    if !cfg.progress {
        return indicatif::ProgressBar::hidden();
    }
    let max_steps = cfg.time_limit.map_or(cfg.task.max_steps(), |l| l.min(cfg.task.max_steps()));
    let b = indicatif::ProgressBar::new((cfg.episodes * max_steps) as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {bar:40} {pos}/{len} ticks  {per_sec}  eta {eta}  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

fn run_loop<M: ModelDims, C: Controller<M>>(
    model: &Model<'_, M>,
    cfg: &RunConfig,
    ctl: C,
) -> Result<Outcome, SimError> {
    let w = model.weights();
    let info = ModelInfo {
        random_init: w.provenance.random_init,
        method: w.provenance.method.to_string(),
        task: w.provenance.task.to_string(),
        delay: w.provenance.delay.to_string(),
        crc: format!("{:08x}", w.crc),
        train_ratio: w.training.map(|t| t.train_ratio),
    };
    let plant = Plant::new(cfg.task, &assets_dir()?)?;
    let mut line = delay_line(&cfg.delay, cfg.max_delay, plant.dt(), plant.obs_dim(), cfg.seed)?;
    if cfg.log_bus {
        line.enable_log();
    }
    let mut lp = Loop {
        model,
        cfg,
        ctl,
        plant,
        line,
        mode: if cfg.explore { ActionMode::Sample { seed: cfg.seed } } else { ActionMode::Mean },
        rows: Vec::new(),
        frames: FrameCounts::default(),
        hist: BTreeMap::new(),
        newest_age: Default::default(),
        newest_fused_age: cfg.step_budget.map(|_| Default::default()),
        total_steps: 0,
        total_ticks: 0,
        total_ns: 0,
        health: HealthAcc::default(),
        has_health: false,
        video: Vec::new(),
    };
    let mut reset_rng = SimRng::new(cfg.seed, 1);
    let bar = progress_bar(cfg);
    let mut episodes = Vec::new();
    let mut recorded = Vec::new();
    for index in 0..cfg.episodes {
        let obs = lp.plant.reset(&mut reset_rng);
        lp.line.reset();
        lp.ctl.reset();
        let mut ep = EpisodeRun {
            index,
            obs,
            rec: Episode::default(),
            used_at: BTreeMap::new(),
            newest_arrived: None,
            newest_accepted: None,
            noise: SimRng::new(
                cfg.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                0xAC7,
            ),
            newest_delay: None,
            ret: 0.0,
            t: 0,
            upside_down_ticks: 0,
        };
        let terminated = loop {
            let step = lp.tick(&mut ep)?;
            ep.obs = step.obs;
            bar.inc(1);
            let limit = cfg.time_limit.is_some_and(|l| ep.t as usize >= l);
            if step.terminated || step.truncated || limit {
                break step.terminated;
            }
        };
        let ret = ep.ret;
        let (rec, summary) = lp.end_episode(ep, terminated);
        recorded.push(rec);
        episodes.push(summary);
        bar.set_message(format!("episode {} return {ret:.1}", index + 1));
    }
    bar.finish_and_clear();
    let mut frames = lp.frames;
    frames.lost = frames.emitted - frames.delivered;
    let returns: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
    let crate::stats::Summary { mean: mean_return, ci95, .. } = crate::stats::summarise(&returns);
    let success_rate = cfg.task.success_threshold().map(|_| {
        episodes.iter().filter(|e| e.success == Some(true)).count() as f64
            / episodes.len().max(1) as f64
    });
    let ticks = lp.total_ticks.max(1) as f64;
    let mut summary = RunSummary {
        task: cfg.task.name(),
        delay: cfg.delay_label.clone(),
        max_delay: cfg.max_delay,
        agent: cfg.agent,
        seed: cfg.seed,
        sample_actions: cfg.explore,
        signal: cfg.signal,
        action_noise: cfg.action_noise,
        model: info,
        episodes,
        mean_return,
        ci95,
        success_rate,
        frames,
        delay_histogram: lp.hist,
        newest_age: std::mem::take(&mut lp.newest_age).finish(),
        newest_fused_age: lp.newest_fused_age.take().map(crate::summary::NewestAge::finish),
        compute: Compute {
            steps_per_tick: lp.total_steps as f64 / ticks,
            host_ns_per_tick: lp.total_ns as f64 / ticks,
        },
        health: lp.has_health.then(|| lp.health.finish(cfg.step_budget)),
        bus: lp.line.bus().map(|b| b.counters().clone()),
        warnings: Vec::new(),
        bus_log: lp.line.take_log(),
        video: std::mem::take(&mut lp.video),
    };
    let share = summary.frames.delivered as f64 / summary.frames.emitted.max(1) as f64;
    if summary.frames.delivered == 0 {
        summary.warnings.push(format!(
            "no observation of {} was delivered: the bus is saturated or drops everything",
            summary.frames.emitted
        ));
    } else if share < 0.5 {
        summary.warnings.push(format!(
            "only {:.1}% of the observations were delivered within D = {}: the bus is near saturation",
            100.0 * share,
            cfg.max_delay
        ));
    }
    Ok((summary, lp.rows, recorded))
}
