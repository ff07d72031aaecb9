//! One run of the grid, start to finish: train (fresh, or resumed from the folder's latest
//! checkpoint), then evaluate the final blob under each of its evaluations, recording each
//! step in `result.json`. The same function serves a local pool's worker process and a
//! Slurm array task, so a requeued or restarted task continues where the last one stopped.
//!
//! A run folder is locked (`flock` on `.lock`) while a process works in it: a second sweep
//! on the same folder skips the run instead of training it twice.

use super::plan::{EvalSpec, Grid, RunSpec};
use crate::driver::train_to_end;
use crate::error::{Result, TrainError};
use crate::imagination::ImagMode;
use crate::train::Trainer;
use firmware_sim::atomic::write_atomic;
use firmware_sim::closed_loop::{RunConfig, run};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A finished evaluation of a run's final blob.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalResult {
    /// Agent.
    pub agent: String,
    /// Delay spec.
    pub delay: String,
    /// Episodes.
    pub episodes: usize,
    /// Evaluation seed.
    pub seed: u64,
    /// Mean episode return.
    pub mean_return: f64,
    /// 95% CI half-width over the episodes (none for one episode).
    pub ci95: Option<f64>,
    /// Every episode's return.
    pub returns: Vec<f64>,
    /// Every episode's share of ticks with the torso upside down, for a task that measures it
    /// (firmware-sim's `EpisodeSummary::upside_down`; empty for the others and in results
    /// written before it was measured).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub upside_down: Vec<f64>,
}

impl EvalResult {
    /// `agent@delay`.
    pub fn key(&self) -> String {
        format!("{}@{}", self.agent, self.delay)
    }
}

/// `result.json`: what a finished (or partly evaluated) run reports. Together with the
/// trainer's `metrics.csv` this is everything `--collect` reads, so committing the two files
/// keeps a run's results.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunResult {
    /// Run id (folder name).
    pub id: String,
    /// Task.
    pub task: String,
    /// Method.
    pub method: String,
    /// Training delay.
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Seed.
    pub seed: u64,
    /// Environment steps trained.
    pub env_steps: u64,
    /// Updates.
    pub updates: u64,
    /// Replay ratio.
    pub train_ratio: f64,
    /// Learner preset (runs before presets: `legacy`).
    #[serde(default)]
    pub learner: crate::train::LearnerPreset,
    /// Model size (runs before sizes were plan settings: the reference model).
    #[serde(default)]
    pub model: crate::train::ModelSize,
    /// Quantisation-aware from this environment step on (`None`: f32 throughout).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qat_from: Option<u64>,
    /// Its imagination (runs before the setting existed: the filter-start default).
    #[serde(default, skip_serializing_if = "is_default_imagination")]
    pub imagination: ImagMode,
    /// Its belief branch passed no gradient.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub detach_belief: bool,
    /// Its task's action-noise variance.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<f64>,
    /// Its delay filter's step budget (collection, evaluation, the belief branch's lag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_budget: Option<u32>,
    /// A `--quick` run (tests, smoke runs), not a result.
    pub quick: bool,
    /// The commit of the binary that finished the training.
    pub commit: String,
    /// Wall-clock seconds of the training stretches that ended in this result (the work a
    /// kill lost after a checkpoint, redone on resume, counts once).
    pub train_seconds: f64,
    /// Evaluations done so far.
    pub evals: Vec<EvalResult>,
}

fn is_default_imagination(m: &ImagMode) -> bool {
    *m == ImagMode::FilterStart
}

impl RunResult {
    /// Reads `result.json` from a run folder (`None` when absent).
    pub fn read(dir: &Path) -> Result<Option<RunResult>> {
        let path = dir.join("result.json");
        // Absent: no result yet. Present: a regular file only (a FIFO, device or folder is
        // refused at once, as every input is), read as the run's own state: not remembered
        // as an input, since the sweep replaces it when an evaluation lands.
        if std::fs::symlink_metadata(&path).is_err() {
            return Ok(None);
        }
        let text = firmware_sim::inputs::read_state_to_string(&path)
            .map_err(|e| TrainError::BadRun(e.to_string()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| TrainError::BadRun(format!("{}: {e}", path.display())))?;
        // A result of a retired setting is not read as a plain run's.
        crate::retired::check_json(&value, &path.display().to_string())
            .map_err(TrainError::BadRun)?;
        serde_json::from_value(value)
            .map(Some)
            .map_err(|e| TrainError::BadRun(format!("{}: {e}", path.display())))
    }

    fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(TrainError::io)? + "\n";
        write_atomic(&dir.join("result.json"), text.as_bytes()).map_err(TrainError::io)
    }

    /// The evaluation with this key.
    pub fn eval(&self, e: &EvalSpec) -> Option<&EvalResult> {
        self.evals.iter().find(|r| r.key() == e.key())
    }
}

/// How runs are executed.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// `--quick`: a few hundred steps, tiny batches, one short evaluation episode.
    pub quick: bool,
    /// Also copy each finished run's `result.json`, `metrics.csv` and `model.blob` here
    /// (`<publish>/runs/<id>/`), e.g. into the repository's results folder.
    pub publish: Option<PathBuf>,
    /// Show the trainer's progress bar.
    pub progress: bool,
}

/// Whether a run is finished, and how far it got.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    /// Trained to the plan's steps and every evaluation done.
    Done,
    /// Trained, some evaluations missing.
    Evaluating,
    /// Checkpointed at this many steps.
    Partial(u64),
    /// Nothing yet.
    Fresh,
}

/// The steps a run trains for under these options.
pub fn run_steps(grid: &Grid, opts: &RunOptions) -> u64 {
    if opts.quick { grid.plan.steps.min(crate::train::QUICK_STEPS) } else { grid.plan.steps }
}

/// A run's folder in the sweep folder.
pub fn run_dir(sweep: &Path, id: &str) -> PathBuf {
    sweep.join("runs").join(id)
}

/// A run's published result when it is complete (trained to the plan's steps, every
/// evaluation done): a sweep on another machine, or after the sweep folder was lost, need
/// not train it again.
fn published(grid: &Grid, spec: &RunSpec, opts: &RunOptions) -> Option<RunResult> {
    let r = RunResult::read(&run_dir(opts.publish.as_ref()?, &spec.id)).ok()??;
    (r.env_steps >= run_steps(grid, opts)
        && r.quick == opts.quick
        && spec.evals.iter().all(|e| r.eval(e).is_some()))
    .then_some(r)
}

/// The run's status from its folder (or its published result).
pub fn status(grid: &Grid, spec: &RunSpec, sweep: &Path, opts: &RunOptions) -> Status {
    let dir = run_dir(sweep, &spec.id);
    if let Ok(Some(r)) = RunResult::read(&dir)
        && r.env_steps >= run_steps(grid, opts)
        && r.quick == opts.quick
    {
        return if spec.evals.iter().all(|e| r.eval(e).is_some()) {
            Status::Done
        } else {
            Status::Evaluating
        };
    }
    if published(grid, spec, opts).is_some() {
        return Status::Done;
    }
    match progress(&dir) {
        Some(s) if s > 0 => Status::Partial(s),
        _ => Status::Fresh,
    }
}

/// The environment steps a run folder has reached: its progress file (written every
/// episode), else its latest checkpoint's, if any. A checkpoint copied into a fresh folder
/// (plans/large-200k.toml continues a run so) has no progress file until its first episode,
/// and counting it from 0 made the pool read the checkpoint's steps as trained in the first
/// minute and estimate the time left from that.
pub fn progress(dir: &Path) -> Option<u64> {
    match std::fs::read_to_string(dir.join("progress")) {
        Ok(text) => text.trim().parse().ok(),
        Err(_) => crate::checkpoint::latest_env_steps(dir),
    }
}

/// An exclusive lock on a run folder, released when dropped or when the process dies.
struct RunLock {
    _file: std::fs::File,
}

impl RunLock {
    fn acquire(dir: &Path) -> Result<Option<RunLock>> {
        use std::os::fd::AsRawFd;
        let path = dir.join(".lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| TrainError::Io(format!("{}: {e}", path.display())))?;
        // SAFETY: flock on a file descriptor this function owns; no memory is involved.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        Ok((rc == 0).then_some(RunLock { _file: file }))
    }
}

/// What [`run_one`] did.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// The run is finished (now, or it already was).
    Finished(Box<RunResult>),
    /// Another process holds the run folder's lock.
    Busy,
}

/// Trains (or resumes) and evaluates one run; returns its result. Safe to call on a finished
/// run (returns at once) and on a run another process is working on ([`Outcome::Busy`]).
pub fn run_one(
    grid: &Grid,
    spec: &RunSpec,
    sweep: &Path,
    opts: &RunOptions,
    commit: &str,
) -> Result<Outcome> {
    if let Some(r) = published(grid, spec, opts) {
        return Ok(Outcome::Finished(Box::new(r)));
    }
    let dir = run_dir(sweep, &spec.id);
    std::fs::create_dir_all(&dir).map_err(|e| {
        TrainError::Io(format!("{}: cannot create the run folder: {e}", dir.display()))
    })?;
    let Some(_lock) = RunLock::acquire(&dir)? else {
        return Ok(Outcome::Busy);
    };
    crate::checkpoint::clean_run_dir(&dir);
    let steps = run_steps(grid, opts);
    let mut result = match RunResult::read(&dir)? {
        Some(r) if r.env_steps >= steps && r.quick == opts.quick => r,
        _ => train(spec, &dir, steps, opts, commit)?,
    };
    for e in &spec.evals {
        if result.eval(e).is_some() {
            continue;
        }
        result.evals.push(evaluate(grid, spec, &dir, e, opts)?);
        result.write(&dir)?;
    }
    if let Some(publish) = &opts.publish {
        let to = run_dir(publish, &spec.id);
        // A --quick run does not replace a full published result of the same id, and a
        // blob that does not load is not published (a table's numbers must re-evaluate).
        if opts.quick
            && let Ok(Some(old)) = RunResult::read(&to)
            && !old.quick
        {
            return Err(TrainError::BadSetting(format!(
                "{}: holds the published result of a full run of {}; a --quick run does not replace it (publish quick runs elsewhere)",
                to.display(),
                spec.id
            )));
        }
        let blob = firmware_sim::inputs::read_state(&dir.join("model.blob"))?;
        filter_core::Weights::parse(&blob).map_err(|e| {
            TrainError::BadBlob(format!(
                "{}: does not load ({e}); not published",
                dir.join("model.blob").display()
            ))
        })?;
        std::fs::create_dir_all(&to)
            .map_err(|e| TrainError::Io(format!("{}: {e}", to.display())))?;
        // The blob too, so that every number of a table can be re-evaluated from the
        // published files (`firmware-sim run --model <published run>/model.blob`).
        for f in ["result.json", "metrics.csv", "model.blob"] {
            let bytes =
                std::fs::read(dir.join(f)).map_err(|e| TrainError::Io(format!("{f}: {e}")))?;
            write_atomic(&to.join(f), &bytes)?;
        }
    }
    Ok(Outcome::Finished(Box::new(result)))
}

fn train(
    spec: &RunSpec,
    dir: &Path,
    steps: u64,
    opts: &RunOptions,
    commit: &str,
) -> Result<RunResult> {
    let mut t = if dir.join("latest").is_file() {
        let mut t = Trainer::load(dir, Some(steps))?;
        // An f32 run copied in before the cell's quantisation-aware step continues as the
        // cell says (the plan's way to fine-tune a trained run: plans/large-int8.toml).
        if t.cfg.qat_from.is_none() && spec.qat_from.is_some_and(|q| t.env_steps <= q) {
            t.cfg.qat_from = spec.qat_from;
        }
        let c = &t.cfg;
        if c.task != spec.task
            || c.method != spec.method
            || c.delay != spec.delay
            || c.seed != spec.seed
            || c.max_delay != spec.max_delay
            || c.preset != spec.learner
            || c.model != spec.model
            || c.qat_from != spec.qat_from
            || c.imagination != spec.imagination
            || c.detach_belief != spec.detach_belief
            || c.action_noise != spec.action_noise
            || c.step_budget != spec.step_budget
            || c.time_limit.is_some() != opts.quick
        {
            return Err(TrainError::BadRun(format!(
                "{}: the folder holds a different run ({} {} {} seed {} D {} learner {} model {}{}, imagination {}{}{}{}{}); move it away or use another --out",
                dir.display(),
                c.task,
                c.method.name(),
                c.delay,
                c.seed,
                c.max_delay,
                c.preset.name(),
                c.model.name(),
                c.qat_from.map_or(String::new(), |q| format!(" qat from {q}")),
                c.imagination.name(),
                if c.detach_belief { " detached" } else { "" },
                c.action_noise.map_or(String::new(), |a| format!(", action noise {a}")),
                c.step_budget.map_or(String::new(), |b| format!(", step budget {b}")),
                if c.time_limit.is_some() { ", quick" } else { "" }
            )));
        }
        t
    } else {
        Trainer::new(spec.train_config(steps, opts.quick))?
    };
    let bar = if opts.progress {
        crate::driver::steps_bar(t.cfg.steps)
    } else {
        indicatif::ProgressBar::hidden()
    };
    // A checkpoint written before it kept its own figure continues from the folder's, which
    // also counts the work redone since that checkpoint.
    if t.train_seconds.is_none() {
        t.train_seconds = Some(recorded_train_seconds(dir).unwrap_or(0.0));
    }
    let progress_file = dir.join("progress");
    let mut on_episode = |t: &Trainer| {
        write_atomic(&progress_file, format!("{}\n", t.env_steps).as_bytes())
            .map_err(TrainError::io)?;
        let secs = t.train_seconds.unwrap_or(0.0);
        write_atomic(&dir.join("train-seconds"), format!("{secs:.1}\n").as_bytes())
            .map_err(TrainError::io)?;
        Ok(())
    };
    train_to_end(&mut t, dir, commit, &bar, &mut on_episode)?;
    on_episode(&t)?;
    let result = RunResult {
        id: spec.id.clone(),
        task: spec.task.clone(),
        method: spec.method.name().into(),
        delay: spec.delay.clone(),
        max_delay: spec.max_delay,
        seed: spec.seed,
        env_steps: t.env_steps,
        updates: t.updates,
        train_ratio: t.cfg.train_ratio(),
        learner: t.cfg.preset,
        model: t.cfg.model,
        qat_from: t.cfg.qat_from,
        imagination: t.cfg.imagination,
        detach_belief: t.cfg.detach_belief,
        action_noise: t.cfg.action_noise,
        step_budget: t.cfg.step_budget,
        quick: opts.quick,
        commit: commit.into(),
        train_seconds: t.train_seconds.unwrap_or(0.0),
        evals: Vec::new(),
    };
    result.write(dir)?;
    Ok(result)
}

/// The training seconds a run folder records so far (its `train-seconds` file, written
/// with `progress` every episode), if any.
pub fn recorded_train_seconds(dir: &Path) -> Option<f64> {
    std::fs::read_to_string(dir.join("train-seconds")).ok()?.trim().parse().ok()
}

fn evaluate(
    grid: &Grid,
    spec: &RunSpec,
    dir: &Path,
    e: &EvalSpec,
    opts: &RunOptions,
) -> Result<EvalResult> {
    let blob = firmware_sim::models::read_blob_file(&dir.join("model.blob"))?;
    let episodes = if opts.quick { 1 } else { grid.plan.eval_episodes };
    let cfg = RunConfig {
        episodes,
        seed: grid.plan.eval_seed,
        agent: e.agent,
        time_limit: opts.quick.then_some(crate::train::QUICK_TIME_LIMIT),
        action_noise: spec.action_noise,
        step_budget: spec.step_budget,
        ..RunConfig::new(&spec.task, &e.delay, spec.max_delay)?
    };
    let (summary, _) = run(&blob, &cfg)
        .map_err(|err| TrainError::Sim(format!("{}: evaluating {}: {err}", spec.id, e.key())))?;
    Ok(EvalResult {
        agent: e.agent.name().into(),
        delay: e.delay.clone(),
        episodes,
        seed: grid.plan.eval_seed,
        mean_return: summary.mean_return,
        ci95: summary.ci95.is_finite().then_some(summary.ci95),
        returns: summary.episodes.iter().map(|ep| ep.ret).collect(),
        upside_down: summary.episodes.iter().filter_map(|ep| ep.upside_down).collect(),
    })
}
