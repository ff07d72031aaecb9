//! Drives a [`Trainer`] to its last step: episodes with their updates, the progress bar,
//! periodic checkpoints with the curve and blob so far, and the blob of every periodic
//! evaluation. Above [`crate::train`] and
//! [`crate::checkpoint`], which it uses.

use crate::error::{Result, TrainError};
use crate::train::Trainer;
use firmware_sim::atomic::write_atomic;
use std::path::Path;
use std::time::Instant;

/// Progress figures for the bar.
pub struct Rate {
    start: Instant,
    steps0: u64,
    updates0: u64,
}

impl Rate {
    /// Starts timing at these counters.
    pub fn new(t: &Trainer) -> Rate {
        Rate { start: Instant::now(), steps0: t.env_steps, updates0: t.updates }
    }
    /// (env steps/s, updates/s) since the start.
    pub fn rates(&self, t: &Trainer) -> (f64, f64) {
        let s = self.start.elapsed().as_secs_f64().max(1e-9);
        let (steps, updates) =
            (t.env_steps.saturating_sub(self.steps0), t.updates.saturating_sub(self.updates0));
        (steps as f64 / s, updates as f64 / s)
    }
}

/// The trainer's progress bar over `len` environment steps (`train` and the sweep's runs).
pub fn steps_bar(len: u64) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len);
    b.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps  eta {eta}  {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

/// Where [`train_to_end`] keeps the blob of each periodic evaluation: `evaluated/` in the
/// run folder, `model-STEPS.blob` (steps zero-padded to 7 digits, so that names sort by step).
pub fn evaluated_blob_path(dir: &Path, env_steps: u64) -> std::path::PathBuf {
    dir.join("evaluated").join(format!("model-{env_steps:07}.blob"))
}

/// Keeps the blob just evaluated: a run's checkpoints are only its newest two, so without
/// these its earlier policies (a 150k policy of a run that later turns over) are gone; with
/// them any of them can be evaluated again or shipped (`firmware-sim run --model`).
fn write_evaluated_blob(t: &Trainer, dir: &Path, commit: &str) -> Result<()> {
    let path = evaluated_blob_path(dir, t.env_steps);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| TrainError::io_at(parent, e))?;
    }
    write_atomic(&path, &t.blob(commit)?).map_err(TrainError::io)
}

/// What [`train_to_end`] reports.
#[derive(Clone, Copy, Debug)]
pub struct Finished {
    /// The last evaluation return of this stretch, if it evaluated.
    pub last_eval: Option<f64>,
    /// Environment steps per second over this stretch.
    pub steps_per_sec: f64,
    /// Updates per second over this stretch.
    pub updates_per_sec: f64,
}

/// Trains `t` to its step budget: collects episodes (each with its updates), shows progress
/// on `bar`, checkpoints into `dir` every `checkpoint_every` episodes together with the
/// curve and blob so far, and saves at the end. `on_episode` runs after every episode (the
/// sweep writes its progress file there). Stopping the process at any point loses at most
/// the work since the last checkpoint.
pub fn train_to_end(
    t: &mut Trainer,
    dir: &Path,
    commit: &str,
    bar: &indicatif::ProgressBar,
    on_episode: &mut dyn FnMut(&Trainer) -> Result<()>,
) -> Result<Finished> {
    bar.set_position(t.env_steps);
    let rate = Rate::new(t);
    let (started, before) = (Instant::now(), t.train_seconds);
    let mut last_eval = None;
    while t.env_steps < t.cfg.steps {
        let m = t.episode()?;
        t.train_seconds = before.map(|b| b + started.elapsed().as_secs_f64());
        if m.eval_return.is_some() {
            last_eval = m.eval_return;
            write_evaluated_blob(t, dir, commit)?;
        }
        let (sps, ups) = rate.rates(t);
        bar.set_position(t.env_steps);
        bar.set_message(format!(
            "{sps:.0} steps/s {ups:.2} upd/s | eval {} | wm dec {:.2} kl {:.2} | actor {:.3} critic {:.2}",
            last_eval.map_or("-".into(), |v: f64| format!("{v:.1}")),
            m.wm.dec,
            m.wm.dyn_kl,
            m.actor_loss,
            m.critic_loss
        ));
        if t.episodes.is_multiple_of(t.cfg.checkpoint_every) {
            t.save(dir)?;
            // The curve and blob so far, so that a run stopped early still shows its result.
            t.write_outputs(dir, commit)?;
        }
        on_episode(t)?;
    }
    bar.finish_and_clear();
    t.save(dir)?;
    t.write_outputs(dir, commit)?;
    let (steps_per_sec, updates_per_sec) = rate.rates(t);
    Ok(Finished { last_eval, steps_per_sec, updates_per_sec })
}
