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

use crate::delay::{DelaySpec, delay_line};
use crate::error::SimError;
use crate::models::{
    ModelVisitor, StackVisitor, WindowVisitor, with_model, with_stack_model, with_window,
};
use crate::plant::{Plant, Task, assets_dir};
use crate::rng::SimRng;
use filter_core::{
    ActionMode, DelayFilter, FilterConfig, FrameError, FrameStack, Health, Input, Model, ModelDims,
    Receipt, Sampling, Vector, Weights,
};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

/// Which controller runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Agent {
    /// The delay-aware belief filter (the blob's policy).
    Belief,
    /// The newest frame as if it were current.
    Memoryless,
    /// The zero action until a newer frame arrives.
    Wait,
    /// The last D + 1 frames, zero-filled, with received flags (a `--method stack` blob).
    Stack,
}

impl Agent {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Agent::Belief => "belief",
            Agent::Memoryless => "memoryless",
            Agent::Wait => "wait",
            Agent::Stack => "stack",
        }
    }
}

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

/// One recorded control tick.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StepRow {
    /// Episode.
    pub episode: usize,
    /// Tick.
    pub tick: u64,
    /// Reward of the step.
    pub reward: f64,
    /// Frames that arrived this tick.
    pub arrived: u32,
    /// Of those, accepted by the filter.
    pub accepted: u32,
    /// Of those, refused as too late.
    pub late: u32,
    /// Ticks between now and the oldest missing observation (`t - kappa`).
    pub kappa_lag: u64,
    /// Model steps the filter evaluated this tick.
    pub recomputed: u32,
    /// Ticks of the window whose frame has not arrived (`Health::missing_in_window`).
    pub missing: u32,
    /// Frames declared lost so far this episode.
    pub lost: u32,
    /// Frames the step budget dropped so far this episode.
    pub dropped: u32,
    /// Catch-up lag in ticks: the belief is exact given the frames of tick `t - lag`.
    pub catchup_lag: u64,
    /// KL(posterior || prior) of the newest fused frame, nats (none before the first).
    pub surprise: Option<f64>,
    /// The recorded signal's true value.
    pub signal_true: f64,
    /// The belief's decoded estimate of it (NaN without a decoder).
    pub signal_belief: f64,
    /// First actuator command.
    pub action_0: f64,
}

/// Per-episode results.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EpisodeSummary {
    /// Return.
    #[serde(rename = "return")]
    pub ret: f64,
    /// Ticks run.
    pub steps: u64,
    /// Ended by termination (fell, unhealthy).
    pub terminated: bool,
    /// Reached the task's success threshold, where the task defines one.
    pub success: Option<bool>,
}

/// Everything a run reports.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    /// Task name.
    pub task: String,
    /// Delay spec.
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Agent.
    pub agent: Agent,
    /// Seed.
    pub seed: u64,
    /// Observation index recorded as the signal (steps.csv, the plot).
    pub signal: usize,
    /// The model's provenance, as the blob states it.
    pub model: ModelInfo,
    /// Per-episode results.
    pub episodes: Vec<EpisodeSummary>,
    /// Mean return.
    pub mean_return: f64,
    /// Half-width of the 95% confidence interval of the mean (Student t).
    pub ci95: f64,
    /// Fraction of episodes that reached the success threshold (if the task has one).
    pub success_rate: Option<f64>,
    /// Frame counts.
    pub frames: FrameCounts,
    /// Accepted frames by delay in ticks.
    pub delay_histogram: BTreeMap<u64, u64>,
    /// Filter work per tick.
    pub compute: Compute,
    /// The delay filter's health figures over the run (none for the stack agent).
    pub health: Option<HealthSummary>,
    /// Bus counters (CAN delay models only).
    pub bus: Option<crate::can::bus::BusCounters>,
    /// What makes the run's figures doubtful (a bus that delivers little or nothing).
    pub warnings: Vec<String>,
}

/// The blob's identity.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ModelInfo {
    /// Random weights (not trained).
    pub random_init: bool,
    /// Training method.
    pub method: String,
    /// Training task.
    pub task: String,
    /// Training delay model.
    pub delay: String,
    /// Blob CRC.
    pub crc: String,
}

/// Frame counts over the run.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct FrameCounts {
    /// Observations emitted by the plant.
    pub emitted: u64,
    /// Accepted by the filter (delivered within the window).
    pub delivered: u64,
    /// Arrived, but after the window (refused as too late).
    pub late: u64,
    /// Never usable: emitted minus delivered.
    pub lost: u64,
    /// Arrived after a newer observation had already arrived.
    pub reordered: u64,
    /// Duplicates ignored.
    pub duplicate: u64,
}

/// Filter compute.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Compute {
    /// Mean model steps evaluated per tick.
    pub steps_per_tick: f64,
    /// Mean host nanoseconds per tick for receive + belief + actor (not deterministic).
    pub host_ns_per_tick: f64,
}

/// The delay filter's health over a run (`filter_core::Health`, aggregated over every tick).
#[derive(Clone, Debug, Default, Serialize)]
pub struct HealthSummary {
    /// The step budget the filter ran with (`None`: unlimited).
    pub step_budget: Option<u32>,
    /// Most steps the filter computed in one tick.
    pub max_steps_per_tick: u32,
    /// Mean and largest staleness (`t - kappa`), ticks.
    pub mean_staleness: f64,
    /// See `mean_staleness`.
    pub max_staleness: u64,
    /// Mean and largest catch-up lag, ticks (0 without a binding budget).
    pub mean_lag: f64,
    /// See `mean_lag`.
    pub max_lag: u64,
    /// Share of ticks acting on a lagging belief.
    pub lagging_share: f64,
    /// Frames declared lost (window passed without them), all episodes.
    pub lost: u64,
    /// Accepted frames the step budget dropped, all episodes.
    pub budget_dropped: u64,
    /// Mean and largest surprise, nats (over ticks where one is known; none if never).
    pub mean_surprise: Option<f64>,
    /// See `mean_surprise`.
    pub max_surprise: Option<f64>,
}

#[derive(Default)]
struct HealthAcc {
    ticks: u64,
    staleness: u64,
    lag: u64,
    lagging: u64,
    surprise: f64,
    surprise_n: u64,
    out: HealthSummary,
}

impl HealthAcc {
    fn add(&mut self, h: &Health) {
        self.ticks += 1;
        self.staleness += h.staleness;
        self.lag += h.lag;
        self.lagging += u64::from(h.lag > 0);
        let o = &mut self.out;
        o.max_steps_per_tick = o.max_steps_per_tick.max(h.steps_this_tick);
        o.max_staleness = o.max_staleness.max(h.staleness);
        o.max_lag = o.max_lag.max(h.lag);
        if let Some(s) = h.surprise {
            self.surprise += s as f64;
            self.surprise_n += 1;
            o.max_surprise = Some(o.max_surprise.map_or(s as f64, |m| m.max(s as f64)));
        }
    }
    /// Adds an episode's final counts.
    fn end_episode(&mut self, h: &Health) {
        self.out.lost += h.lost as u64;
        self.out.budget_dropped += h.budget_dropped as u64;
    }
    fn finish(mut self, step_budget: Option<u32>) -> HealthSummary {
        let n = self.ticks.max(1) as f64;
        self.out.step_budget = step_budget;
        self.out.mean_staleness = self.staleness as f64 / n;
        self.out.mean_lag = self.lag as f64 / n;
        self.out.lagging_share = self.lagging as f64 / n;
        self.out.mean_surprise =
            (self.surprise_n > 0).then(|| self.surprise / self.surprise_n as f64);
        self.out
    }
}

/// Student-t 97.5% quantiles for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// Mean and 95% CI half-width.
pub fn mean_ci(xs: &[f64]) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, f64::NAN);
    }
    let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1) as f64;
    let t = T975.get(n - 2).copied().unwrap_or(1.96);
    (mean, t * (var / n as f64).sqrt())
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
    let weights = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
    let plant = Plant::new(cfg.task, &assets_dir()?)?;
    let frame = weights.input.frame_len(weights.dims.obs).unwrap_or(0);
    if frame as usize != plant.obs_dim() || weights.dims.act as usize != plant.act_dim() {
        return Err(SimError::BlobMismatch(format!(
            "the blob's model takes {} observations{} and {} actions; {} has {} and {} (train or pick a blob for this task)",
            frame,
            if weights.input == Input::Frames { "" } else { " per stacked frame" },
            weights.dims.act,
            cfg.task.name(),
            plant.obs_dim(),
            plant.act_dim()
        )));
    }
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
        // On a host the surprise's extra prior head is cheap; firmware opts in.
        surprise: true,
        ..FilterConfig::default()
    }
}

/// What the closed loop needs from a controller: frames in, an action out, one tick at a
/// time.
trait Controller<M: ModelDims> {
    /// Back to tick 0.
    fn reset(&mut self);
    /// Hands in a frame that arrived (by the window's rules: the result says whether it is
    /// used).
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError>;
    /// The action for the current tick (`fresh`: a newer frame than any before arrived
    /// this tick) and the belief features it was computed from.
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, fresh: bool) -> (M::Act, M::Feat);
    /// Applies the action and moves to the next tick.
    fn advance(&mut self, action: &[f32]);
    /// Model steps evaluated so far.
    fn model_steps(&self) -> u32;
    /// The delay filter's health after `act` (none for a controller without one).
    fn health(&self) -> Option<Health>;
    /// After advancing from tick `t`: ticks between `t` and the oldest frame still missing
    /// within the window.
    fn kappa_lag(&self, t: u64) -> u64;
}

/// The belief, memoryless and wait agents: the frames go to the delay filter (window D); the
/// memoryless and wait agents act on the newest frame through a zero-window filter.
struct FrameController<'m, M: ModelDims, const D: usize> {
    filter: DelayFilter<'m, M, D, 1>,
    latest_filter: DelayFilter<'m, M, 0, 1>,
    latest: Option<(u64, M::Obs)>,
    agent: Agent,
}

impl<M: ModelDims, const D: usize> Controller<M> for FrameController<'_, M, D> {
    fn reset(&mut self) {
        self.filter.reset();
        self.latest_filter.reset();
        self.latest = None;
    }
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        if self.latest.as_ref().is_none_or(|(lt, _)| tick > *lt)
            && frame.len() == <M::Obs as Vector>::LEN
        {
            let mut o = M::Obs::ZERO;
            o.as_mut_slice().copy_from_slice(frame);
            self.latest = Some((tick, o));
        }
        self.filter.receive(tick, frame)
    }
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, fresh: bool) -> (M::Act, M::Feat) {
        let t = self.filter.now();
        let features = self.filter.features();
        let action = match self.agent {
            Agent::Memoryless | Agent::Wait => {
                if let Some((_, o)) = &self.latest {
                    let _ = self.latest_filter.receive(self.latest_filter.now(), o.as_slice());
                }
                let f = self.latest_filter.features();
                if self.agent == Agent::Wait && !fresh {
                    M::Act::ZERO
                } else {
                    model.act(&f, ActionMode::Mean, t)
                }
            }
            _ => model.act(&features, mode, t),
        };
        (action, features)
    }
    fn advance(&mut self, action: &[f32]) {
        let _ = self.filter.advance(action);
        let _ = self.latest_filter.advance(action);
    }
    fn model_steps(&self) -> u32 {
        self.filter.counters().ticks_recomputed
    }
    fn health(&self) -> Option<Health> {
        Some(self.filter.health())
    }
    fn kappa_lag(&self, t: u64) -> u64 {
        t.saturating_sub(self.filter.kappa().min(t))
    }
}

/// The stack agent: the last D + 1 frames, zero-filled, with received flags, as the current
/// observation of a zero-window filter.
struct StackController<'m, M: ModelDims, const W: usize> {
    stack: FrameStack<M, W>,
    filter: DelayFilter<'m, M, 0, 1>,
    /// The lag at the last action.
    lag: u64,
}

impl<M: ModelDims, const W: usize> Controller<M> for StackController<'_, M, W> {
    fn reset(&mut self) {
        self.stack.reset();
        self.filter.reset();
    }
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        self.stack.receive(tick, frame)
    }
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, _fresh: bool) -> (M::Act, M::Feat) {
        self.lag = self.stack.oldest_missing_age().unwrap_or(0) as u64;
        let _ = self.filter.receive(self.filter.now(), self.stack.stacked().as_slice());
        let features = self.filter.features();
        (model.act(&features, mode, self.filter.now()), features)
    }
    fn advance(&mut self, action: &[f32]) {
        let _ = self.filter.advance(action);
        let _ = self.stack.advance();
    }
    fn model_steps(&self) -> u32 {
        self.filter.counters().ticks_recomputed
    }
    fn health(&self) -> Option<Health> {
        None
    }
    fn kappa_lag(&self, _t: u64) -> u64 {
        self.lag
    }
}

fn run_loop<M: ModelDims, C: Controller<M>>(
    model: &Model<'_, M>,
    cfg: &RunConfig,
    mut ctl: C,
) -> Result<Outcome, SimError> {
    let w = model.weights();
    let info = ModelInfo {
        random_init: w.provenance.random_init,
        method: w.provenance.method.to_string(),
        task: w.provenance.task.to_string(),
        delay: w.provenance.delay.to_string(),
        crc: format!("{:08x}", w.crc),
    };
    let mut plant = Plant::new(cfg.task, &assets_dir()?)?;
    let obs_len = plant.obs_dim();
    let mut line = delay_line(&cfg.delay, cfg.max_delay, plant.dt(), obs_len, cfg.seed)?;
    let mut reset_rng = SimRng::new(cfg.seed, 1);
    let max_steps = cfg.time_limit.map_or(cfg.task.max_steps(), |l| l.min(cfg.task.max_steps()));
    let mode = if cfg.explore { ActionMode::Sample { seed: cfg.seed } } else { ActionMode::Mean };
    let bar = if cfg.progress {
        let b = indicatif::ProgressBar::new((cfg.episodes * max_steps) as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {bar:40} {pos}/{len} ticks  {per_sec}  eta {eta}  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut rows = Vec::new();
    let mut episodes = Vec::new();
    let mut recorded = Vec::new();
    let mut frames = FrameCounts::default();
    let mut hist: BTreeMap<u64, u64> = BTreeMap::new();
    let (mut total_steps, mut total_ticks, mut total_ns) = (0u64, 0u64, 0u128);
    let mut health_acc = HealthAcc::default();
    let mut has_health = false;
    for ep in 0..cfg.episodes {
        let mut obs = plant.reset(&mut reset_rng);
        line.reset();
        ctl.reset();
        let mut rec = Episode::default();
        let mut used_at: BTreeMap<u64, u64> = BTreeMap::new();
        let mut newest_arrived: Option<u64> = None;
        let mut ret = 0.0;
        let mut t = 0u64;
        let terminated = loop {
            let signal_true = obs.get(cfg.signal).copied().unwrap_or(f64::NAN);
            let sent = to_f32(&obs);
            line.emit(t, &sent);
            rec.obs.push(sent);
            frames.emitted += 1;
            let arrivals = line.arrivals(t);
            let start = Instant::now();
            let before = ctl.model_steps();
            let (mut accepted, mut late, mut fresh) = (0u32, 0u32, false);
            for a in &arrivals {
                if newest_arrived.is_some_and(|n| a.tick < n) {
                    frames.reordered += 1;
                }
                if newest_arrived.is_none_or(|n| a.tick > n) {
                    fresh = true;
                }
                newest_arrived = Some(newest_arrived.map_or(a.tick, |n| n.max(a.tick)));
                match ctl.receive(a.tick, &a.obs) {
                    Ok(Receipt::Accepted) => {
                        accepted += 1;
                        *hist.entry(t - a.tick).or_default() += 1;
                        used_at.insert(a.tick, t);
                    }
                    Ok(Receipt::Duplicate) => frames.duplicate += 1,
                    Err(FrameError::TooLate { .. }) => late += 1,
                    Err(_) => {}
                }
            }
            let (action, features) = ctl.act(model, mode, fresh);
            total_ns += start.elapsed().as_nanos();
            let health = ctl.health();
            if let Some(h) = &health {
                health_acc.add(h);
                has_health = true;
            }
            let actuator = model.to_actuator(&action);
            let cmd: Vec<f64> = actuator.as_slice().iter().map(|v| *v as f64).collect();
            let step = plant.step(&cmd)?;
            rec.actions.push(action.as_slice().to_vec());
            rec.rewards.push(step.reward);
            ctl.advance(action.as_slice());
            let kappa_lag = ctl.kappa_lag(t);
            frames.delivered += accepted as u64;
            frames.late += late as u64;
            let recomputed = ctl.model_steps().saturating_sub(before);
            total_steps += recomputed as u64;
            total_ticks += 1;
            let decoded =
                model.decode(&features).and_then(|o| o.as_slice().get(cfg.signal).copied());
            rows.push(StepRow {
                episode: ep,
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
            ret += step.reward;
            obs = step.obs;
            t += 1;
            bar.inc(1);
            let limit = cfg.time_limit.is_some_and(|l| t as usize >= l);
            if step.terminated || step.truncated || limit {
                if let Some(h) = ctl.health() {
                    health_acc.end_episode(&h);
                }
                break step.terminated;
            }
        };
        // The final observation, and the frames still in flight: wait up to D ticks for them
        // (the filter would have taken them while within its window).
        rec.obs.push(to_f32(&obs));
        for extra in t..t + cfg.max_delay as u64 + 1 {
            for a in line.arrivals(extra) {
                if extra - a.tick <= cfg.max_delay as u64 {
                    used_at.entry(a.tick).or_insert(extra);
                }
            }
        }
        rec.delays = (0..=t).map(|tau| used_at.get(&tau).map(|at| (at - tau) as u32)).collect();
        rec.terminated = terminated;
        recorded.push(rec);
        bar.set_message(format!("episode {} return {ret:.1}", ep + 1));
        let success = cfg.task.success_threshold().map(|th| ret >= th);
        episodes.push(EpisodeSummary { ret, steps: t, terminated, success });
    }
    bar.finish_and_clear();
    frames.lost = frames.emitted - frames.delivered;
    let returns: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
    let (mean_return, ci95) = mean_ci(&returns);
    let success_rate = cfg.task.success_threshold().map(|_| {
        episodes.iter().filter(|e| e.success == Some(true)).count() as f64
            / episodes.len().max(1) as f64
    });
    let summary = RunSummary {
        task: cfg.task.name(),
        delay: cfg.delay_label.clone(),
        max_delay: cfg.max_delay,
        agent: cfg.agent,
        seed: cfg.seed,
        signal: cfg.signal,
        model: info,
        episodes,
        mean_return,
        ci95,
        success_rate,
        frames,
        delay_histogram: hist,
        compute: Compute {
            steps_per_tick: total_steps as f64 / total_ticks.max(1) as f64,
            host_ns_per_tick: total_ns as f64 / total_ticks.max(1) as f64,
        },
        health: has_health.then(|| health_acc.finish(cfg.step_budget)),
        bus: line.bus().map(|b| b.counters().clone()),
        warnings: Vec::new(),
    };
    let mut summary = summary;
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
    Ok((summary, rows, recorded))
}

/// The per-step CSV.
pub fn steps_csv(rows: &[StepRow]) -> String {
    let mut s = String::from(
        "episode,tick,reward,arrived,accepted,late,kappa_lag,recomputed,missing,lost,dropped,catchup_lag,surprise,signal_true,signal_belief,action_0\n",
    );
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.episode,
            r.tick,
            r.reward,
            r.arrived,
            r.accepted,
            r.late,
            r.kappa_lag,
            r.recomputed,
            r.missing,
            r.lost,
            r.dropped,
            r.catchup_lag,
            r.surprise.map_or(String::new(), |v| v.to_string()),
            r.signal_true,
            r.signal_belief,
            r.action_0
        ));
    }
    s
}

/// The human-readable summary.
pub fn summary_text(s: &RunSummary) -> String {
    let mut out = String::new();
    let label = if s.model.random_init {
        "RANDOM WEIGHTS (not trained: a deterministic random-init blob)".to_string()
    } else {
        format!(
            "trained: method {}, task {}, delay {}",
            s.model.method, s.model.task, s.model.delay
        )
    };
    out.push_str(&format!("model      {label}, crc {}\n", s.model.crc));
    out.push_str(&format!(
        "run        task {}, delay {}, D = {}, agent {}, seed {}, {} episodes\n",
        s.task,
        s.delay,
        s.max_delay,
        s.agent.name(),
        s.seed,
        s.episodes.len()
    ));
    if s.ci95.is_finite() {
        out.push_str(&format!("return     {:.2} +- {:.2} (mean, 95% CI)\n", s.mean_return, s.ci95));
    } else {
        out.push_str(&format!(
            "return     {:.2} (one episode: no confidence interval)\n",
            s.mean_return
        ));
    }
    if let Some(r) = s.success_rate {
        out.push_str(&format!("success    {:.0}% of episodes\n", 100.0 * r));
    }
    let f = &s.frames;
    out.push_str(&format!(
        "frames     {} emitted, {} delivered, {} late, {} lost, {} reordered, {} duplicate\n",
        f.emitted, f.delivered, f.late, f.lost, f.reordered, f.duplicate
    ));
    let total: u64 = s.delay_histogram.values().sum();
    out.push_str("delay      ticks: share of delivered frames\n");
    for (d, n) in &s.delay_histogram {
        let share = *n as f64 / total.max(1) as f64;
        out.push_str(&format!(
            "  {d:>3}  {:>6.2}%  {}\n",
            100.0 * share,
            "#".repeat((share * 50.0).round() as usize)
        ));
    }
    out.push_str(&format!(
        "compute    {:.2} model steps per tick, {:.1} us per tick on this host\n",
        s.compute.steps_per_tick,
        s.compute.host_ns_per_tick / 1000.0
    ));
    if let Some(h) = &s.health {
        let budget = h.step_budget.map_or("unlimited".to_string(), |b| format!("{b} steps"));
        out.push_str(&format!(
            "health     step budget {budget}: at most {} steps in a tick; staleness {:.2} mean, {} max ticks; catch-up lag {:.2} mean, {} max ({:.1}% of ticks lagging)\n",
            h.max_steps_per_tick,
            h.mean_staleness,
            h.max_staleness,
            h.mean_lag,
            h.max_lag,
            100.0 * h.lagging_share
        ));
        out.push_str(&format!(
            "           {} frames lost, {} dropped by the budget; surprise {} mean, {} max nats\n",
            h.lost,
            h.budget_dropped,
            h.mean_surprise.map_or("-".into(), |v| format!("{v:.2}")),
            h.max_surprise.map_or("-".into(), |v| format!("{v:.2}"))
        ));
    }
    for w in &s.warnings {
        out.push_str(&format!("WARNING    {w}\n"));
    }
    if let Some(b) = &s.bus {
        out.push_str(&format!(
            "bus        {} frames ok, {} error frames, {} dropped, {} bus-off events, {} frames reordered in mailboxes\n",
            b.frames_ok, b.errors, b.dropped, b.bus_off_events, b.reordered_frames
        ));
    }
    out
}
