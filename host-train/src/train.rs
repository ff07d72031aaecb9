//! The training loop: collect an episode through filter-core (the current weights exported to
//! a blob in memory and run by firmware-sim's closed loop, exploring), store it with its
//! delays, then update the world model and the actor-critic; evaluate periodically in the
//! delayed task; checkpoint at episode boundaries so that `--resume` continues exactly.

use crate::engine::{self, Diagnostics, ImagStarts};
use crate::error::{Result, TrainError};
use crate::imagination::{AcState, ImagConfig, ImagMode, update_slow};
use crate::losses::WorldLoss;
use crate::metrics::{Metrics, metrics_csv};
use crate::model::{HeadShape, HostModel, HostSampling};
use crate::optim::Adam;
use crate::replay::{Batch, BeliefKind, Replay};
use candle_core::Var;
use filter_core::blob::{Provenance, Training};
use filter_core::{Dims, Input};
use firmware_sim::atomic::write_atomic;
use firmware_sim::closed_loop::{Agent, RunConfig, run_recorded};
use firmware_sim::delay::DelaySpec;
use firmware_sim::plant::{Plant, Task, assets_dir};
use firmware_sim::rng::SimRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One update's figures.
#[derive(Clone, Copy, Debug, Default)]
struct UpdateFigures {
    wm: WorldLoss,
    actor: f32,
    critic: f32,
    imag_return: f32,
    /// Global gradient norms before clipping: world model, actor, critic.
    grad_norms: [f32; 3],
    return_scale: f32,
    diagnostics: Diagnostics,
    repval_loss: f32,
}

impl UpdateFigures {
    /// The figures as one list, in a fixed order ([`UpdateFigures::from_values`]).
    fn values(&self) -> [f64; 17] {
        let (w, d) = (self.wm.values(), &self.diagnostics);
        let [g0, g1, g2] = self.grad_norms;
        [
            w[0],
            w[1],
            w[2],
            w[3],
            w[4],
            self.actor,
            self.critic,
            self.imag_return,
            g0,
            g1,
            g2,
            self.return_scale,
            d.entropy,
            d.adv_mean,
            d.adv_std,
            d.imag_reward,
            self.repval_loss,
        ]
        .map(f64::from)
    }

    fn from_values(v: [f64; 17]) -> UpdateFigures {
        let v = v.map(|x| x as f32);
        UpdateFigures {
            wm: WorldLoss { dec: v[0], rew: v[1], cont: v[2], dyn_kl: v[3], rep_kl: v[4] },
            actor: v[5],
            critic: v[6],
            imag_return: v[7],
            grad_norms: [v[8], v[9], v[10]],
            return_scale: v[11],
            diagnostics: Diagnostics {
                entropy: v[12],
                adv_mean: v[13],
                adv_std: v[14],
                imag_reward: v[15],
            },
            repval_loss: v[16],
        }
    }

    /// The mean of every figure over `updates` (the default when there are none).
    fn mean(updates: &[UpdateFigures]) -> UpdateFigures {
        if updates.is_empty() {
            return UpdateFigures::default();
        }
        let mut sum = [0f64; 17];
        for u in updates {
            for (s, v) in sum.iter_mut().zip(u.values()) {
                *s += v;
            }
        }
        UpdateFigures::from_values(sum.map(|s| s / updates.len() as f64))
    }
}

/// Named sets of the learner's settings: how the actor-critic learns, and the size of the
/// training-only heads. `legacy` is the trainer before these settings existed (runs saved
/// then resume with it); `dv3` is every DreamerV3 setting below except the learning rates;
/// the others change one group of settings from `legacy` (the ablation of
/// `plans/learner.toml`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerPreset {
    /// Slow-critic targets, no regulariser, `R / S`, clamped actions, weights without the
    /// discount, Adam eps 1e-8, one 96-unit layer per training-only head.
    #[default]
    Legacy,
    /// Every DreamerV3 change: `heads`, `critic`, `actor` and Adam eps 1e-5 for the actor
    /// and critic; learning rates as `legacy`.
    Dv3,
    /// `dv3` with DreamerV3's (2023) learning rates: world model 1e-4, actor and critic 3e-5.
    Dv3Lr,
    /// `dv3` with today's DreamerV3 replay critic loss (`repval` 0.3).
    Dv3Repval,
    /// `legacy` with training-only heads of 2 layers of 128 units (2 x 256 doubled the update
    /// time: 2.29 against 4.50 updates/s on one thread, measured side by side).
    Heads,
    /// `legacy` with fast-critic targets and the slow-critic regulariser (1.0).
    Critic,
    /// `legacy` with the actor baseline, the stop-gradient action rescale and the discount
    /// in the imagination weights.
    Actor,
}

/// The preset of a new run when none is given (`train`, and plan cells without `learner`).
/// Files that predate presets read as `legacy` whatever this is.
pub const TRAINER_DEFAULT: LearnerPreset = LearnerPreset::Legacy;

impl LearnerPreset {
    /// The name used in files.
    pub fn name(self) -> &'static str {
        match self {
            LearnerPreset::Legacy => "legacy",
            LearnerPreset::Dv3 => "dv3",
            LearnerPreset::Dv3Lr => "dv3-lr",
            LearnerPreset::Dv3Repval => "dv3-repval",
            LearnerPreset::Heads => "heads",
            LearnerPreset::Critic => "critic",
            LearnerPreset::Actor => "actor",
        }
    }

    /// The preset's settings and its (world-model, actor-critic) learning rates.
    pub fn settings(self) -> (Learner, f64, f64) {
        let legacy = Learner::default();
        let heads =
            Learner { heads: HeadShape { units: 128, layers: 2, critic_belief: false }, ..legacy };
        let critic = Learner { fast_targets: true, slowreg: 1.0, ..legacy };
        let actor = Learner {
            actor_baseline: true,
            action_rescale: true,
            discount_weights: true,
            ..legacy
        };
        let dv3 = Learner {
            heads: heads.heads,
            fast_targets: true,
            slowreg: 1.0,
            actor_baseline: true,
            action_rescale: true,
            discount_weights: true,
            ac_eps: 1e-5,
            repval: 0.0,
        };
        let (wm, ac) = (3e-4, 8e-5);
        match self {
            LearnerPreset::Legacy => (legacy, wm, ac),
            LearnerPreset::Dv3 => (dv3, wm, ac),
            LearnerPreset::Dv3Lr => (dv3, 1e-4, 3e-5),
            LearnerPreset::Dv3Repval => (Learner { repval: 0.3, ..dv3 }, wm, ac),
            LearnerPreset::Heads => (heads, wm, ac),
            LearnerPreset::Critic => (critic, wm, ac),
            LearnerPreset::Actor => (actor, wm, ac),
        }
    }
}

/// How the actor-critic learns and how large the training-only heads are (none of it
/// changes the exported blob). Field documentation: [`ImagConfig`], [`HeadShape`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Learner {
    /// Shape of the reward, continuation and critic heads.
    pub heads: HeadShape,
    /// [`ImagConfig::fast_targets`].
    pub fast_targets: bool,
    /// [`ImagConfig::slowreg`].
    pub slowreg: f64,
    /// [`ImagConfig::actor_baseline`].
    pub actor_baseline: bool,
    /// [`ImagConfig::action_rescale`].
    pub action_rescale: bool,
    /// [`ImagConfig::discount_weights`].
    pub discount_weights: bool,
    /// Adam's epsilon for the actor and critic (the world model's stays 1e-8).
    pub ac_eps: f64,
    /// [`ImagConfig::repval`] (runs saved before it existed: 0).
    #[serde(default)]
    pub repval: f64,
}

impl Default for Learner {
    /// The `legacy` settings.
    fn default() -> Self {
        Learner {
            heads: HeadShape::default(),
            fast_targets: false,
            slowreg: 0.0,
            actor_baseline: false,
            action_rescale: false,
            discount_weights: false,
            ac_eps: 1e-8,
            repval: 0.0,
        }
    }
}

/// Training methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Delay-aware: policy on beliefs rebuilt from the stored delays (the method).
    Da,
    /// Dreamer without delays (collects and evaluates undelayed): the upper reference.
    Undelayed,
    /// Acts on the newest frame as if current.
    Memoryless,
    /// The last D frames, zero-filled, plus a received mask, as the encoder input.
    Stack,
    /// The zero action until a newer frame arrives.
    Wait,
    /// Trained undelayed, deployed with the delay filter.
    DaInference,
}

impl Method {
    /// The name used in files.
    pub fn name(self) -> &'static str {
        match self {
            Method::Da => "da",
            Method::Undelayed => "undelayed",
            Method::Memoryless => "memoryless",
            Method::Stack => "stack",
            Method::Wait => "wait",
            Method::DaInference => "da-inference",
        }
    }
}

/// Model sizes host-train can train (and firmware-sim run).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ModelSize {
    /// The device-sized reference core: deter 128, 8 x 8 latents, hidden 96.
    #[default]
    Reference,
    /// The larger device model for int8 weights: deter 256, 16 x 16 latents, hidden 192
    /// (HalfCheetah and Walker2d, with velocities or without; fits the reference
    /// microcontroller's flash only as int8, `export --weights int8`).
    Large,
}

impl ModelSize {
    /// The name `--model` and plan files use.
    pub fn name(self) -> &'static str {
        match self {
            ModelSize::Reference => "reference",
            ModelSize::Large => "large",
        }
    }
}

/// Most sequences per batch.
pub const MAX_BATCH: usize = 1024;
/// Longest sequence.
pub const MAX_SEQ_LEN: usize = 1024;

/// Most environment steps of a `--quick` run.
pub const QUICK_STEPS: u64 = 300;
/// Episode length of a `--quick` run (ticks).
pub const QUICK_TIME_LIMIT: usize = 50;

/// Everything that defines a run (saved with its checkpoints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Task.
    pub task: String,
    /// Delay spec of the delayed task.
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Method.
    pub method: Method,
    /// Environment steps to train for.
    pub steps: u64,
    /// Seed.
    pub seed: u64,
    /// Batch size (sequences).
    pub batch: usize,
    /// Sequence length.
    pub seq_len: usize,
    /// One update per this many environment steps (the replay ratio is
    /// `batch * seq_len / train_every`, [`TrainConfig::train_ratio`]).
    pub train_every: u64,
    /// Imagination horizon.
    pub horizon: usize,
    /// Imagination starts per update.
    pub imag_starts: usize,
    /// World-model learning rate.
    pub wm_lr: f64,
    /// Actor and critic learning rate.
    pub ac_lr: f64,
    /// Evaluate every this many environment steps.
    pub eval_every: u64,
    /// Evaluation episodes during training (default 10; quick runs 1).
    pub eval_episodes: usize,
    /// Episode time limit override (quick runs), ticks.
    pub time_limit: Option<usize>,
    /// Checkpoint every this many episodes.
    pub checkpoint_every: usize,
    /// Model size.
    #[serde(default)]
    pub model: ModelSize,
    /// Actor gradient through the imagined dynamics (else REINFORCE). Runs saved before
    /// this option existed trained with REINFORCE, and resume so.
    #[serde(default)]
    pub actor_backprop: bool,
    /// The preset the learner settings came from (runs saved before presets: `legacy`).
    #[serde(default)]
    pub preset: LearnerPreset,
    /// The learner's settings (runs saved before they existed: `legacy`'s).
    #[serde(default)]
    pub learner: Learner,
    /// Quantisation-aware training after this environment step (`None`: f32 throughout):
    /// every later update takes its losses at the device's weight matrices rounded to int8 rows
    /// ([`engine::round_device_matrices_to_int8`]), the gradients go to the f32 weights
    /// straight through, and the run's blobs (evaluation, collection, `model.blob`) are int8.
    #[serde(default)]
    pub qat_from: Option<u64>,
    /// Where imagination starts and what the actor acts on in it (`da` only; runs saved
    /// before the setting existed: the filter-start imagination they trained with).
    #[serde(default)]
    pub imagination: ImagMode,
    /// The belief branch passes no gradient ([`ImagConfig::detach_belief`]).
    #[serde(default)]
    pub detach_belief: bool,
    /// The task's action noise: Gaussian noise of this variance on the normalised action
    /// before the plant, in collection and evaluation alike (firmware-sim's
    /// `RunConfig::action_noise`; runs saved before it: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<f64>,
    /// The delay filter's step budget (`FilterConfig::max_steps_per_tick`) in collection and
    /// evaluation, and the catch-up lag the belief branch follows ([`ImagConfig::step_budget`]);
    /// `None` (runs saved before it): unlimited. The filter-start imagination's starts stay
    /// the unbudgeted filter's beliefs (the replay rebuilds them from the stored delays).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_budget: Option<u32>,
}

impl TrainConfig {
    /// Replayed steps per environment step (DreamerV3's `train_ratio`).
    pub fn train_ratio(&self) -> f64 {
        (self.batch * self.seq_len) as f64 / self.train_every as f64
    }

    /// The model's input: stacked frames for `stack`, single frames otherwise.
    pub fn input(&self) -> Input {
        if self.method == Method::Stack {
            Input::Stack { window: self.max_delay + 1 }
        } else {
            Input::Frames
        }
    }

    /// Refuses settings under which training could not run, one line naming the option
    /// (`train` checks them before any work; [`Trainer::new`] checks every run, so a sweep's
    /// runs get the same checks).
    pub fn check(&self) -> Result<()> {
        let range = |name: &str, v: u64, lo: u64, hi: u64| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(TrainError::BadSetting(format!(
                    "--{name} {v} is out of range: it takes {lo} to {hi}"
                )))
            }
        };
        if self.steps == 0 {
            return Err(TrainError::BadSetting(
                "--steps 0: a run needs at least one environment step".into(),
            ));
        }
        range("batch", self.batch as u64, 1, MAX_BATCH as u64)?;
        range("seq-len", self.seq_len as u64, 2, MAX_SEQ_LEN as u64)?;
        range("train-every", self.train_every, 1, u64::MAX)?;
        range("eval-every", self.eval_every, 1, u64::MAX)?;
        range("imag-starts", self.imag_starts as u64, 1, (self.batch * self.seq_len) as u64)?;
        range("horizon", self.horizon as u64, 1, 1000)?;
        range("eval-episodes", self.eval_episodes as u64, 1, 10_000)?;
        if (self.seq_len as u64) > self.steps {
            return Err(TrainError::BadSetting(format!(
                "--seq-len {} exceeds the run's {} environment steps: no training window could ever be sampled",
                self.seq_len, self.steps
            )));
        }
        if let Some(limit) = self.time_limit
            && self.seq_len > limit + 1
        {
            return Err(TrainError::BadSetting(format!(
                "--seq-len {} is longer than a --quick episode ({limit} steps)",
                self.seq_len
            )));
        }
        let finite = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(TrainError::BadSetting(format!("{name} {v} must be finite and positive")))
            }
        };
        firmware_sim::closed_loop::check_action_noise(self.action_noise)?;
        firmware_sim::closed_loop::check_step_budget(self.step_budget)?;
        if self.step_budget.is_some() && !matches!(self.method, Method::Da | Method::DaInference) {
            return Err(TrainError::BadSetting(format!(
                "--step-budget: the budget is the delay filter's, and method {} does not act on the filter's belief (da and da-inference do)",
                self.method.name()
            )));
        }
        if self.imagination != ImagMode::FilterStart && self.method != Method::Da {
            return Err(TrainError::BadSetting(format!(
                "--imagination {}: only method da imagines from delayed beliefs (method {} imagines from the posterior already)",
                self.imagination.name(),
                self.method.name()
            )));
        }
        if self.detach_belief && self.imagination != ImagMode::Belief {
            return Err(TrainError::BadSetting(
                "--detach-belief: detaches the belief branch of --imagination belief, which is not set".into(),
            ));
        }
        if self.imagination == ImagMode::Belief && self.learner.repval > 0.0 {
            return Err(TrainError::BadSetting(format!(
                "--imagination belief with repval {}: the replay critic would need the filter's belief at every replayed row beside the posterior (V(s, b)); use a preset without repval",
                self.learner.repval
            )));
        }
        finite("the world-model learning rate", self.wm_lr)?;
        finite("the actor-critic learning rate", self.ac_lr)?;
        finite("the actor-critic Adam eps", self.learner.ac_eps)?;
        let weight = |w: f64| w.is_finite() && w >= 0.0;
        if !(weight(self.learner.slowreg) && weight(self.learner.repval)) {
            return Err(TrainError::BadSetting(
                "slowreg and repval must be finite and not negative".into(),
            ));
        }
        Ok(())
    }

    /// Applies a learner preset: its settings and learning rates.
    pub fn with_preset(mut self, preset: LearnerPreset) -> TrainConfig {
        let (learner, wm_lr, ac_lr) = preset.settings();
        self.preset = preset;
        self.learner = learner;
        self.wm_lr = wm_lr;
        self.ac_lr = ac_lr;
        self
    }

    /// The learner's settings in words, as the blob header records them (format version 4).
    pub fn learner_summary(&self) -> String {
        let l = &self.learner;
        let units =
            if l.heads.units == 0 { "hidden".to_string() } else { l.heads.units.to_string() };
        let on = |b: bool| if b { "on" } else { "off" };
        format!(
            "{}: training-only heads {} x {units} units; critic targets {}, slowreg {}, repval {}; actor baseline {}, action rescale {}, discounted weights {}; lr {:e} (world model) / {:e} (actor, critic), actor-critic Adam eps {:e}",
            self.preset.name(),
            l.heads.layers,
            if l.fast_targets { "fast" } else { "slow" },
            l.slowreg,
            l.repval,
            on(l.actor_baseline),
            on(l.action_rescale),
            on(l.discount_weights),
            self.wm_lr,
            self.ac_lr,
            l.ac_eps
        )
    }

    /// The beliefs an update's imagination starts from: the delay filter's for `da` (except
    /// the posterior-start ablation), the posterior otherwise.
    pub fn start_beliefs(&self) -> BeliefKind {
        if self.method == Method::Da && self.imagination != ImagMode::PosteriorStart {
            BeliefKind::Delayed(self.max_delay)
        } else {
            BeliefKind::Posterior
        }
    }

    /// The imagination settings of an update.
    pub fn imagination(&self) -> ImagConfig {
        let l = &self.learner;
        ImagConfig {
            horizon: self.horizon,
            starts: self.imag_starts,
            backprop: self.actor_backprop,
            fast_targets: l.fast_targets,
            slowreg: l.slowreg,
            actor_baseline: l.actor_baseline,
            action_rescale: l.action_rescale,
            discount_weights: l.discount_weights,
            repval: l.repval,
            mode: self.imagination,
            max_delay: self.max_delay,
            detach_belief: self.detach_belief,
            step_budget: self.step_budget,
            ..ImagConfig::default()
        }
    }

    /// Defaults for a task, delay, method, steps and seed; `quick` shrinks everything.
    pub fn new(
        task: &str,
        delay: &str,
        method: Method,
        steps: u64,
        seed: u64,
        quick: bool,
    ) -> TrainConfig {
        let mut c = TrainConfig {
            task: task.into(),
            delay: delay.into(),
            max_delay: 10,
            method,
            steps,
            seed,
            batch: 16,
            seq_len: 64,
            // Replay ratio 128 (batch 16 x 64 every 8 steps): DreamerV3 uses 512; 128 is what
            // fits the hour a 100k-step run may take here (README, host-train).
            train_every: 8,
            horizon: 15,
            imag_starts: 256,
            wm_lr: 3e-4,
            ac_lr: 8e-5,
            eval_every: 5_000,
            // 10: with 3 a fixed policy's mean swung by about +-650 on the reference model,
            // most of the "swings" seen in learning curves. Evaluation draws from its own seed
            // (`evaluate`), so the training itself does not change with this number.
            eval_episodes: 10,
            time_limit: None,
            checkpoint_every: 5,
            // DreamerV3's estimator for continuous actions.
            actor_backprop: true,
            model: ModelSize::Reference,
            preset: TRAINER_DEFAULT,
            learner: Learner::default(),
            qat_from: None,
            imagination: ImagMode::FilterStart,
            detach_belief: false,
            action_noise: None,
            step_budget: None,
        };
        c = c.with_preset(TRAINER_DEFAULT);
        if quick {
            c.steps = c.steps.min(QUICK_STEPS);
            c.batch = 4;
            c.seq_len = 16;
            c.train_every = 10;
            c.horizon = 5;
            c.imag_starts = 32;
            c.eval_every = 100;
            c.eval_episodes = 1;
            c.time_limit = Some(QUICK_TIME_LIMIT);
            c.checkpoint_every = 2;
        }
        c
    }
}

/// The run's mutable state (all of it goes into a checkpoint).
pub struct Trainer {
    /// Settings.
    pub cfg: TrainConfig,
    /// Model.
    pub model: HostModel,
    pub(crate) wm_opt: Adam,
    pub(crate) actor_opt: Adam,
    pub(crate) critic_opt: Adam,
    pub(crate) ac: AcState,
    /// Replay.
    pub replay: Replay,
    pub(crate) rng: SimRng,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Updates so far.
    pub updates: u64,
    /// Episodes collected.
    pub episodes: usize,
    /// Metrics so far.
    pub metrics: Vec<Metrics>,
    pub(crate) next_eval: u64,
    /// Wall-clock seconds of training that this state holds ([`crate::driver::train_to_end`] adds each
    /// episode's): a resumed run continues from its checkpoint's figure, so the work redone
    /// after a kill counts once. `None`: loaded from a checkpoint written before the figure
    /// was saved with it.
    pub train_seconds: Option<f64>,
}

/// The model dimensions and input of a run's config, with every check that depends on the
/// task, the model size, the method and the window (the trainer's, and a sweep plan's
/// before any run starts, so that `sweep --list` refuses what `train` would).
pub fn run_dims(cfg: &TrainConfig) -> Result<(Dims, Input)> {
    let task = Task::parse(&cfg.task)?;
    DelaySpec::parse(&cfg.delay, cfg.max_delay)?;
    if !firmware_sim::models::SUPPORTED_D.contains(&cfg.max_delay) {
        return Err(TrainError::BadSetting(format!(
            "--max-delay {} is not compiled into firmware-sim; use one of {:?}",
            cfg.max_delay,
            firmware_sim::models::SUPPORTED_D
        )));
    }
    let mut dims = task_dims(task)?;
    if cfg.model == ModelSize::Large {
        // Compiled into firmware-sim for 17 and 8 observations with 6 actions (HalfCheetah
        // and Walker2d, with and without velocities); the stack baseline for 17 only (at
        // D = 10, below).
        use firmware_sim::models::{LARGE_HALF_CHEETAH, LARGE_HALF_CHEETAH_POS};
        let large = [LARGE_HALF_CHEETAH, LARGE_HALF_CHEETAH_POS]
            .into_iter()
            .find(|l| (l.obs, l.act) == (dims.obs, dims.act))
            .filter(|l| cfg.method != Method::Stack || l.obs == LARGE_HALF_CHEETAH.obs);
        let Some(large) = large else {
            return Err(TrainError::BadSetting(format!(
                "--model large is compiled into firmware-sim for 17 or 8 observations and 6 actions with frame input (half-cheetah, walker2d, half-cheetah-pos, walker2d-pos; also with method stack at --max-delay 10 on the first two); {} with method {} is not",
                cfg.task,
                cfg.method.name()
            )));
        };
        dims = large;
    }
    let input = cfg.input();
    if let Input::Stack { window } = input {
        let shape = (dims.obs, dims.act, window);
        let compiled = if cfg.model == ModelSize::Large {
            firmware_sim::models::LARGE_STACK_SHAPES
        } else {
            firmware_sim::models::STACK_SHAPES
        };
        if !compiled.contains(&shape) {
            return Err(TrainError::BadSetting(format!(
                "method stack for {} at --max-delay {} with --model {} is not compiled into firmware-sim (frames of {}, {} actions); it runs (frame, actions, window D + 1) in {:?}",
                cfg.task,
                cfg.max_delay,
                cfg.model.name(),
                dims.obs,
                dims.act,
                compiled
            )));
        }
        dims.obs = window * (dims.obs + 1);
    }
    Ok((dims, input))
}

/// The reference model's dimensions (filter-core's [`filter_core::RefModel`]) with the
/// task's observation and action sizes.
pub fn task_dims(task: Task) -> Result<Dims> {
    let plant = Plant::new(task, &assets_dir()?)?;
    let obs = plant.obs_dim() as u32;
    Ok(Dims { obs, act: plant.act_dim() as u32, ..Dims::of::<filter_core::RefModel>() })
}

pub(crate) fn group(model: &HostModel, pick: impl Fn(&str) -> bool) -> Vec<Var> {
    model.names.iter().zip(&model.vars).filter(|(n, _)| pick(n)).map(|(_, v)| v.clone()).collect()
}

impl Trainer {
    /// The seed the run trains with.
    pub fn seed(&self) -> u64 {
        self.cfg.seed
    }

    /// The key of the next update's belief-branch draws: the run's seed and the update,
    /// outside the main stream ([`crate::imagination::belief_rng`]).
    pub fn branch_key(&self) -> u64 {
        self.seed().wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.updates
    }

    /// A fresh run.
    pub fn new(cfg: TrainConfig) -> Result<Trainer> {
        cfg.check()?;
        let seed = cfg.seed;
        let (dims, input) = run_dims(&cfg)?;
        let heads =
            HeadShape { critic_belief: cfg.imagination == ImagMode::Belief, ..cfg.learner.heads };
        if heads.layers == 0 || heads.layers > 4 || heads.units > 1024 {
            return Err(TrainError::BadSetting(format!(
                "training-only heads of {} layers of {} units: use 1 to 4 layers of at most 1024 units (0: the model's hidden width)",
                heads.layers, heads.units
            )));
        }
        let mut model = HostModel::random_with_heads(dims, heads, seed)?;
        model.input = input;
        let wm_opt = Adam::new(group(&model, HostModel::is_world_model), cfg.wm_lr, 1000.0)?;
        let eps = cfg.learner.ac_eps;
        let actor_opt =
            Adam::new(group(&model, |n| n.starts_with("actor.")), cfg.ac_lr, 100.0)?.with_eps(eps);
        let critic_opt =
            Adam::new(group(&model, |n| n.starts_with("critic.")), cfg.ac_lr, 100.0)?.with_eps(eps);
        let ac = AcState { slow: model.critic_params(), range_ema: 0.0 };
        Ok(Trainer {
            rng: SimRng::new(seed, 0x7A1),
            next_eval: cfg.eval_every,
            train_seconds: Some(0.0),
            cfg,
            model,
            wm_opt,
            actor_opt,
            critic_opt,
            ac,
            replay: Replay::default(),
            env_steps: 0,
            updates: 0,
            episodes: 0,
            metrics: Vec::new(),
        })
    }

    /// The blob of the current weights.
    pub fn blob(&self, commit: &str) -> Result<Vec<u8>> {
        let mut learner = self.cfg.learner_summary();
        if let (true, Some(s)) = (self.quantisation_aware(), self.cfg.qat_from) {
            learner +=
                &format!("; quantisation-aware (int8 rows, straight-through) from env step {s}");
        }
        let blob = self.model.to_blob_with_learner(
            Provenance {
                task: &self.cfg.task,
                delay: &self.cfg.delay,
                method: self.cfg.method.name(),
                seed: self.seed(),
                commit,
                env_steps: self.env_steps,
                random_init: false,
            },
            Some(Training {
                train_ratio: self.cfg.train_ratio() as f32,
                batch: self.cfg.batch as u32,
                seq_len: self.cfg.seq_len as u32,
                actor_grad: if self.cfg.actor_backprop { "backprop" } else { "reinforce" },
            }),
            Some(&learner),
        )?;
        // Never hand out a blob the device would refuse (NaN weights after a divergence).
        filter_core::Weights::parse(&blob).map_err(|e| {
            TrainError::BadBlob(format!(
                "the model's weights do not make a valid blob: {e} (did training diverge?)"
            ))
        })?;
        if self.quantisation_aware() {
            // A quantisation-aware run is trained for, evaluated and shipped as int8.
            return HostModel::reencode_blob(&blob, filter_core::blob::Encoding::Int8Rows, true);
        }
        Ok(blob)
    }

    /// Whether updates and blobs are quantisation-aware now ([`TrainConfig::qat_from`]):
    /// past the step, so that a run stopped at that step (its last update, evaluation and
    /// checkpoint all f32) continues exactly as one that ran through it.
    pub fn quantisation_aware(&self) -> bool {
        self.cfg.qat_from.is_some_and(|s| self.env_steps > s)
    }

    /// The environment step at which the last collected training episode started (0 before
    /// any): each episode adds one metrics row at its end.
    pub fn last_episode_start(&self) -> u64 {
        self.metrics.iter().rev().nth(1).map_or(0, |m| m.env_steps)
    }

    fn run_config(
        &self,
        delayed: bool,
        explore: bool,
        episodes: usize,
        seed: u64,
    ) -> Result<RunConfig> {
        let delay = if delayed { self.cfg.delay.clone() } else { "fixed:0".to_string() };
        let agent = match self.cfg.method {
            Method::Memoryless => Agent::Memoryless,
            Method::Wait => Agent::Wait,
            Method::Stack => Agent::Stack,
            _ => Agent::Belief,
        };
        Ok(RunConfig {
            episodes,
            seed,
            agent,
            explore,
            time_limit: self.cfg.time_limit,
            // Collection and evaluation read returns, not health: skip the extra prior head.
            surprise: false,
            // The task's noise, in collection and evaluation alike.
            action_noise: self.cfg.action_noise,
            // The deployed filter's budget, in collection and evaluation alike.
            step_budget: self.cfg.step_budget,
            ..RunConfig::new(&self.cfg.task, &delay, self.cfg.max_delay)?
        })
    }

    /// Collects with delays unless the method trains undelayed.
    fn collects_delayed(&self) -> bool {
        !matches!(self.cfg.method, Method::Undelayed | Method::DaInference)
    }

    /// Evaluates in the delayed task (the undelayed reference is evaluated undelayed): the
    /// mean return, and the share of ticks upside down where the task measures it.
    pub fn evaluate(&self) -> Result<(f64, Option<f64>)> {
        let blob = self.blob("eval")?;
        let delayed = self.cfg.method != Method::Undelayed;
        let seed = self.seed().wrapping_mul(7919).wrapping_add(1_000_000 + self.env_steps);
        let rc = self.run_config(delayed, false, self.cfg.eval_episodes, seed)?;
        let (summary, _, _) = run_recorded(&blob, &rc)?;
        let upside_down = firmware_sim::summary::upside_down(&summary.episodes).map(|u| u.1);
        Ok((summary.mean_return, upside_down))
    }

    fn update(&mut self) -> Result<Option<UpdateFigures>> {
        let Some(batch) = self.replay.sample_as(
            &mut self.rng,
            self.cfg.batch,
            self.cfg.seq_len,
            self.model.input,
        ) else {
            return Ok(None);
        };
        // The tape engine (crate::engine); crate::reference::learn is the candle oracle it is tested
        // against.
        let threads = crate::engine::tape::threads();
        // As DreamerV3, every loss of an update is taken at the same parameters (the world
        // model's, the beliefs' and imagination's), and the optimisers step afterwards.
        let mut params = engine::snapshot(&self.model)?;
        if self.quantisation_aware() {
            engine::round_device_matrices_to_int8(&mut params)?;
        }
        let imag = self.cfg.imagination();
        // Only the imagination starts' beliefs are rebuilt.
        let (wm, filter, rows, _) = engine::world_step_and_start_rows(
            &self.model,
            &params,
            &batch,
            self.cfg.start_beliefs(),
            HostSampling::Sample,
            self.cfg.imag_starts,
            &mut self.rng,
            threads,
        );
        let starts = ImagStarts::of(imag.mode, &batch, &rows, &wm.post, &filter, self.branch_key());
        let out = engine::actor_critic_from(
            &self.model,
            &params,
            &starts,
            &mut self.ac,
            &imag,
            &mut self.rng,
            threads,
        )?;
        let mut ac_grads = out.grads;
        let mut repval_loss = 0.0;
        if imag.repval > 0.0 {
            let (loss, grads) = engine::replay_critic(
                &self.model,
                &params,
                &batch,
                &wm.post,
                &self.ac,
                &imag,
                threads,
            )?;
            repval_loss = loss;
            engine::add_grads(&mut ac_grads, grads);
        }
        let wm_norm = self.wm_opt.step_flat(&wm.grads, &self.model.vars)?;
        // Actor and critic gradients are disjoint (the critic learns on detached features,
        // the actor's returns use a constant critic), so one backward pass serves both.
        let actor_norm = self.actor_opt.step_flat(&ac_grads, &self.model.vars)?;
        let critic_norm = self.critic_opt.step_flat(&ac_grads, &self.model.vars)?;
        update_slow(&self.model, &mut self.ac)?;
        self.updates += 1;
        Ok(Some(UpdateFigures {
            wm: wm.parts,
            actor: out.actor,
            critic: out.critic,
            imag_return: out.mean_return,
            grad_norms: [wm_norm as f32, actor_norm as f32, critic_norm as f32],
            return_scale: out.scale as f32,
            diagnostics: out.diagnostics,
            repval_loss,
        }))
    }

    /// The actor-critic steps an update would take on `batch` with each of the settings
    /// `imags` (world model and starts once, then imagination, losses and gradients for each
    /// setting from the same draws of `rng`, the branch's keyed by the next update), changing
    /// nothing of the run: no optimiser steps, the return scale's running range untouched
    /// (`host-train diagnose`). `rng` moves on as the first setting's step drew.
    pub fn probe_steps(
        &self,
        batch: &Batch,
        imags: &[ImagConfig],
        rng: &mut SimRng,
    ) -> Result<Vec<engine::AcStep>> {
        let threads = crate::engine::tape::threads();
        let mut params = engine::snapshot(&self.model)?;
        if self.quantisation_aware() {
            engine::round_device_matrices_to_int8(&mut params)?;
        }
        let (wm, filter, rows, _) = engine::world_step_and_start_rows(
            &self.model,
            &params,
            batch,
            self.cfg.start_beliefs(),
            HostSampling::Sample,
            self.cfg.imag_starts,
            rng,
            threads,
        );
        let after_world = rng.clone();
        let mut steps = Vec::with_capacity(imags.len());
        for (i, imag) in imags.iter().enumerate() {
            let starts =
                ImagStarts::of(imag.mode, batch, &rows, &wm.post, &filter, self.branch_key());
            let mut ac = AcState { slow: self.ac.slow.clone(), range_ema: self.ac.range_ema };
            let mut twin = after_world.clone();
            let draws = if i == 0 { &mut *rng } else { &mut twin };
            steps.push(engine::actor_critic_from(
                &self.model,
                &params,
                &starts,
                &mut ac,
                imag,
                draws,
                threads,
            )?);
        }
        Ok(steps)
    }

    /// Collects one episode and runs the updates it pays for. Returns the new metrics row.
    pub fn episode(&mut self) -> Result<Metrics> {
        let blob = self.blob("training")?;
        let seed = self.seed().wrapping_mul(1_000_003).wrapping_add(self.episodes as u64);
        let rc = self.run_config(self.collects_delayed(), true, 1, seed)?;
        let (summary, _, eps) = run_recorded(&blob, &rc)?;
        for e in &eps {
            self.replay.push(e);
        }
        self.episodes += 1;
        self.env_steps += summary.episodes.iter().map(|e| e.steps).sum::<u64>();
        let mut figures = Vec::new();
        while self.updates < self.env_steps / self.cfg.train_every {
            // Until the replay holds one window there is nothing to learn from; the updates
            // owed are made once it does.
            match self.update()? {
                Some(parts) => figures.push(parts),
                None => break,
            }
        }
        // The row's figures are the mean over the updates this episode paid for (not the
        // last one's: one update's entropy or ratio is noise).
        let last = UpdateFigures::mean(&figures);
        let (eval_return, eval_upside_down) =
            if self.env_steps >= self.next_eval || self.env_steps >= self.cfg.steps {
                while self.next_eval <= self.env_steps {
                    self.next_eval += self.cfg.eval_every;
                }
                let (ret, upside_down) = self.evaluate()?;
                (Some(ret), upside_down)
            } else {
                (None, None)
            };
        let steps: u64 = summary.episodes.iter().map(|e| e.steps).sum();
        let m = Metrics {
            env_steps: self.env_steps,
            updates: self.updates,
            episodes: self.episodes,
            train_return: summary.mean_return,
            eval_return,
            wm: last.wm,
            actor_loss: last.actor,
            critic_loss: last.critic,
            imag_return: last.imag_return,
            train_ratio: self.cfg.train_ratio(),
            grad_norms: last.grad_norms,
            actor_entropy: last.diagnostics.entropy,
            return_scale: last.return_scale,
            adv_mean: last.diagnostics.adv_mean,
            adv_std: last.diagnostics.adv_std,
            imag_reward: last.diagnostics.imag_reward,
            repval_loss: last.repval_loss,
            real_reward: (summary.mean_return * summary.episodes.len() as f64 / steps.max(1) as f64)
                as f32,
            train_upside_down: firmware_sim::summary::upside_down(&summary.episodes).map(|u| u.1),
            eval_upside_down,
        };
        self.metrics.push(m.clone());
        Ok(m)
    }

    /// Writes metrics.jsonl, metrics.csv, the learning curve and the final blob into `dir`.
    pub fn write_outputs(&self, dir: &Path, commit: &str) -> Result<()> {
        let jsonl: String = self
            .metrics
            .iter()
            .map(|m| serde_json::to_string(m).unwrap_or_default() + "\n")
            .collect();
        write_atomic(&dir.join("metrics.jsonl"), jsonl.as_bytes()).map_err(TrainError::io)?;
        let csv = metrics_csv(&self.metrics);
        write_atomic(&dir.join("metrics.csv"), csv.as_bytes()).map_err(TrainError::io)?;
        let eval: Vec<(f64, f64)> = self
            .metrics
            .iter()
            .filter_map(|m| m.eval_return.map(|r| (m.env_steps as f64, r)))
            .collect();
        let train: Vec<(f64, f64)> =
            self.metrics.iter().map(|m| (m.env_steps as f64, m.train_return)).collect();
        let title = format!(
            "{} | {} | method {} | seed {}",
            self.cfg.task,
            self.cfg.delay,
            self.cfg.method.name(),
            self.cfg.seed
        );
        firmware_sim::plot::write_curve(
            &dir.join("learning-curve.png"),
            &title,
            "environment steps",
            "return",
            &[("eval (delayed task)", eval), ("training episodes", train)],
        )?;
        write_atomic(&dir.join("model.blob"), &self.blob(commit)?).map_err(TrainError::io)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A metrics row's update figures are the mean over its episode's updates.
    #[test]
    fn update_figures_average_over_the_episode() {
        let one = UpdateFigures { actor: 1.0, grad_norms: [2.0, 4.0, 6.0], ..Default::default() };
        let two = UpdateFigures { actor: 3.0, grad_norms: [4.0, 8.0, 2.0], ..Default::default() };
        let m = UpdateFigures::mean(&[one, two]);
        assert_eq!((m.actor, m.grad_norms), (2.0, [3.0, 6.0, 4.0]));
        assert_eq!(UpdateFigures::mean(&[]).actor, 0.0);
        // Every figure goes through the list and back.
        let d = Diagnostics { entropy: -4.0, adv_mean: 0.1, adv_std: 0.5, imag_reward: 2.0 };
        let u = UpdateFigures { diagnostics: d, repval_loss: 7.0, ..one };
        let back = UpdateFigures::from_values(u.values());
        assert_eq!((back.diagnostics, back.repval_loss, back.actor), (d, 7.0, 1.0));
    }

    /// Every run, however its config was made (the `train` command or a sweep), goes through
    /// the same checks.
    #[test]
    fn trainer_new_checks_the_config() {
        let ok = TrainConfig::new("half-cheetah", "uniform:0:10", Method::Da, 1000, 0, true);
        ok.check().unwrap();
        for (bad, want) in [
            (TrainConfig { imag_starts: 0, ..ok.clone() }, "--imag-starts 0"),
            (TrainConfig { batch: 5000, ..ok.clone() }, "--batch 5000"),
            (TrainConfig { seq_len: 1, ..ok.clone() }, "--seq-len 1"),
            (TrainConfig { train_every: 0, ..ok.clone() }, "--train-every 0"),
            (TrainConfig { wm_lr: f64::NAN, ..ok.clone() }, "learning rate"),
            (TrainConfig { steps: 0, ..ok.clone() }, "--steps 0"),
            (TrainConfig { step_budget: Some(2), ..ok.clone() }, "--step-budget 2 is below"),
            (
                TrainConfig { step_budget: Some(4), method: Method::Memoryless, ..ok.clone() },
                "method memoryless does not act on the filter's belief",
            ),
        ] {
            let e = Trainer::new(bad).err().expect(want);
            assert!(matches!(e, TrainError::BadSetting(_)), "{want}: {e:?}");
            assert!(e.to_string().contains(want), "{want}: {e}");
        }
        // A budget reaches the imagination and the closed loop's filter.
        let budgeted = TrainConfig { step_budget: Some(4), ..ok.clone() };
        let t = Trainer::new(budgeted).unwrap();
        assert_eq!(t.cfg.imagination().step_budget, Some(4));
        assert_eq!(t.run_config(true, true, 1, 0).unwrap().step_budget, Some(4));
        assert_eq!(
            Trainer::new(ok).unwrap().run_config(true, true, 1, 0).unwrap().step_budget,
            None
        );
    }

    /// Training evaluates 10 episodes by default (noise of 3 passed for swings), one in a
    /// quick run; the number does not change the training's random draws.
    #[test]
    fn training_evaluates_ten_episodes_by_default() {
        let full = TrainConfig::new("half-cheetah", "uniform:0:10", Method::Da, 100_000, 0, false);
        assert_eq!(full.eval_episodes, 10);
        let quick = TrainConfig::new("half-cheetah", "uniform:0:10", Method::Da, 300, 0, true);
        assert_eq!(quick.eval_episodes, 1);
    }

    /// Every row of a HalfCheetah run records its collected episode's posture, and a row
    /// with an evaluation the evaluation's; a task without a pitch that turns over records
    /// none (an empty cell, not a zero).
    #[test]
    fn metrics_record_the_posture_where_the_task_measures_it() {
        for (task, measured) in [("half-cheetah", true), ("hopper", false)] {
            let mut cfg = TrainConfig::new(task, "uniform:0:10", Method::Da, 200, 0, true);
            cfg.eval_every = 1;
            let mut t = Trainer::new(cfg).unwrap();
            let m = t.episode().unwrap();
            assert!(m.eval_return.is_some(), "{task}: the quick run evaluates");
            for share in [m.train_upside_down, m.eval_upside_down] {
                assert_eq!(share.is_some(), measured, "{task}");
                assert!(share.is_none_or(|u| (0.0..=1.0).contains(&u)), "{task}: {share:?}");
            }
            let csv = metrics_csv(&t.metrics);
            let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
            let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
            let at = |c: &str| row[header.iter().position(|h| *h == c).unwrap()];
            assert_eq!(at("eval_upside_down").is_empty(), !measured, "{task}");
        }
    }
}
