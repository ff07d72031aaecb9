//! `firmware-sim rollout`: logged actuator commands through the plant from a given state.

use crate::atomic::write_atomic;
use crate::error::SimError;
use crate::plant::{Plant, Task, assets_dir};
use std::path::Path;

/// A `{"qpos": [...], "qvel": [...]}` state file.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateFile {
    /// Positions.
    pub qpos: Vec<f64>,
    /// Velocities.
    pub qvel: Vec<f64>,
}

/// Reads a state JSON file.
pub fn read_state(path: &Path) -> Result<StateFile, SimError> {
    let text = crate::inputs::read_to_string(path)?;
    let state: StateFile = serde_json::from_str(&text).map_err(|e| {
        SimError::BadFile(format!(
            "{}: not a {{\"qpos\": [...], \"qvel\": [...]}} state: {e}",
            path.display()
        ))
    })?;
    // MuJoCo silently resets a state it cannot integrate; refuse absurd ones up front.
    for (name, v) in [("qpos", &state.qpos), ("qvel", &state.qvel)] {
        if let Some(i) = v.iter().position(|x| !(x.is_finite() && x.abs() <= MAX_STATE)) {
            return Err(SimError::BadFile(format!(
                "{}: {name}[{i}] = {:e} is not a finite value within +-{MAX_STATE:e}",
                path.display(),
                v[i]
            )));
        }
    }
    Ok(state)
}

/// Largest magnitude of a state value `rollout` accepts.
pub const MAX_STATE: f64 = 1e6;

/// Reads an actions CSV: one row per step, comma-separated, no header.
pub fn read_actions(path: &Path, act_dim: usize) -> Result<Vec<Vec<f64>>, SimError> {
    let text = crate::inputs::read_to_string(path)?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let row: Result<Vec<f64>, _> = line.split(',').map(|v| v.trim().parse::<f64>()).collect();
        let row =
            row.map_err(|e| SimError::BadFile(format!("{} line {}: {e}", path.display(), i + 1)))?;
        if row.len() != act_dim {
            return Err(SimError::BadFile(format!(
                "{} line {}: {} values, the task has {act_dim} actuators",
                path.display(),
                i + 1,
                row.len()
            )));
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Formats a value with 17 significant digits (round-trips an f64).
pub fn f17(v: f64) -> String {
    format!("{v:.16e}")
}

/// Runs the rollout and returns the CSV text (header `step,obs_0..,reward,terminated,truncated`).
pub fn rollout_csv(
    task: Task,
    state: &StateFile,
    actions: &[Vec<f64>],
) -> Result<String, SimError> {
    let mut plant = Plant::new(task, &assets_dir()?)?;
    plant.set_state(&state.qpos, &state.qvel)?;
    let n = plant.obs_dim();
    let mut out = String::from("step");
    for i in 0..n {
        out.push_str(&format!(",obs_{i}"));
    }
    out.push_str(",reward,terminated,truncated\n");
    for (step, a) in actions.iter().enumerate() {
        let r = plant.step(a)?;
        if !(r.reward.is_finite() && r.obs.iter().all(|v| v.is_finite())) {
            return Err(SimError::Mujoco(format!(
                "the simulation diverged at step {step} (non-finite state or reward); nothing written"
            )));
        }
        out.push_str(&step.to_string());
        for v in &r.obs {
            out.push(',');
            out.push_str(&f17(*v));
        }
        out.push_str(&format!(",{},{},{}\n", f17(r.reward), r.terminated as u8, r.truncated as u8));
    }
    Ok(out)
}

/// The whole `rollout` command.
pub fn run(task: &str, state: &Path, actions: &Path, out: &Path) -> Result<usize, SimError> {
    let task = Task::parse(task)?;
    let state = read_state(state)?;
    let plant = Plant::new(task, &assets_dir()?)?;
    let actions = read_actions(actions, plant.act_dim())?;
    let csv = rollout_csv(task, &state, &actions)?;
    write_atomic(out, csv.as_bytes())?;
    Ok(actions.len())
}
