//! Checkpoints: everything `--resume` needs to continue a run exactly (weights, optimiser
//! moments, slow critic, return-scale EMA, random-number state, counters, metrics, replay).
//!
//! # Crash safety
//! A checkpoint is a folder `ckpt-<episodes>` (a `.<n>` suffix if that name is taken, e.g. by
//! the end of a run that had just checkpointed), written in this order: the files into a
//! temporary folder; the folder renamed in under its new name; the `latest` pointer replaced
//! atomically to name it; then the checkpoints older than the previous one deleted. A kill at
//! any point leaves `latest` naming a complete checkpoint (or no `latest` before the first),
//! and [`clean_run_dir`] removes the temporaries a kill leaves. The crash test stops a quick
//! run at every rename and checks that resuming ends byte-equal to an uninterrupted run.

use crate::error::{Result, TrainError};
use crate::model::HostModel;
use crate::train::{TrainConfig, Trainer, group};
use candle_core::Tensor;
use firmware_sim::atomic::{clean_stale_temporaries, rename, temporary_for, write_atomic};
use std::path::Path;

/// The checkpoint folder names in `dir`, oldest first.
fn checkpoints(dir: &Path) -> Result<Vec<String>> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| TrainError::io_at(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with("ckpt-"))
        .collect();
    // `ckpt-000010` < `ckpt-000010.1` < `ckpt-000012`: name order is save order.
    names.sort_by_key(|n| {
        let (base, suffix) = n.split_once('.').unwrap_or((n, "0"));
        (base.to_string(), suffix.parse::<u64>().unwrap_or(0))
    });
    Ok(names)
}

/// `ckpt-<episodes>`, or with the first free `.<n>` suffix.
fn fresh_name(dir: &Path, episodes: usize) -> String {
    let base = format!("ckpt-{episodes:06}");
    let mut name = base.clone();
    let mut n = 0;
    while dir.join(&name).exists() {
        n += 1;
        name = format!("{base}.{n}");
    }
    name
}

/// The environment steps of the checkpoint `latest` names in `dir`, if it has a readable one.
pub fn latest_env_steps(dir: &Path) -> Option<u64> {
    let name = std::fs::read_to_string(dir.join("latest")).ok()?;
    let state = std::fs::read_to_string(dir.join(name.trim()).join("state.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&state).ok()?["env_steps"].as_u64()
}

/// Removes every checkpoint of `dir` but the one `latest` names (after a restart of the run,
/// whose new attempt's checkpoints would otherwise sort before the old attempt's).
pub fn remove_all_but_latest(dir: &Path) -> Result<()> {
    let latest =
        std::fs::read_to_string(dir.join("latest")).map_err(|e| TrainError::io_at(dir, e))?;
    for name in checkpoints(dir)? {
        if name != latest.trim() {
            let path = dir.join(&name);
            std::fs::remove_dir_all(&path).map_err(|e| TrainError::io_at(&path, e))?;
        }
    }
    Ok(())
}

/// Removes what a killed run left in its folder: temporary files and folders.
pub fn clean_run_dir(dir: &Path) -> usize {
    clean_stale_temporaries(dir)
}

impl Trainer {
    /// Writes a checkpoint into `dir` (see the module docs for the order that makes it
    /// crash-safe).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let name = fresh_name(dir, self.episodes);
        let tmp = temporary_for(&dir.join(&name));
        std::fs::create_dir_all(&tmp).map_err(TrainError::io)?;
        let mut tensors: Vec<Tensor> =
            self.model.vars.iter().map(|v| v.as_tensor().clone()).collect();
        tensors.extend(self.wm_opt.moments()?);
        tensors.extend(self.actor_opt.moments()?);
        tensors.extend(self.critic_opt.moments()?);
        tensors.extend(self.ac.slow.iter().cloned());
        let mut bytes = Vec::new();
        let mut shapes = Vec::new();
        for t in &tensors {
            shapes.push(t.dims().to_vec());
            for v in t.flatten_all()?.to_vec1::<f32>()? {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(tmp.join("tensors.bin"), &bytes).map_err(TrainError::io)?;
        let state = serde_json::json!({
            "config": self.cfg,
            "dims": [self.model.dims.obs, self.model.dims.act, self.model.dims.deter, self.model.dims.groups, self.model.dims.classes, self.model.dims.hidden],
            "shapes": shapes,
            "steps": [self.wm_opt.steps(), self.actor_opt.steps(), self.critic_opt.steps()],
            "range_ema": self.ac.range_ema,
            "rng": self.rng,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "next_eval": self.next_eval,
            "train_seconds": self.train_seconds,
            "metrics": self.metrics,
        });
        std::fs::write(
            tmp.join("state.json"),
            serde_json::to_string(&state).map_err(TrainError::io)?,
        )
        .map_err(TrainError::io)?;
        std::fs::write(
            tmp.join("replay.json"),
            serde_json::to_string(&self.replay).map_err(TrainError::io)?,
        )
        .map_err(TrainError::io)?;
        // The new folder goes in under a name no checkpoint has, then `latest` names it, and
        // only then do old checkpoints go: `latest` always names a complete folder.
        rename(&tmp, &dir.join(&name)).map_err(TrainError::io)?;
        write_atomic(&dir.join("latest"), name.as_bytes()).map_err(TrainError::io)?;
        // Keep the two newest checkpoints, never the one `latest` names.
        let mut old = checkpoints(dir)?;
        old.retain(|n| *n != name);
        for n in old.iter().rev().skip(1) {
            let _ = std::fs::remove_dir_all(dir.join(n));
        }
        Ok(())
    }

    /// Loads the latest checkpoint of `dir`; `steps` may extend the run.
    pub fn load(dir: &Path, steps: Option<u64>) -> Result<Trainer> {
        let name =
            firmware_sim::inputs::read_state_to_string(&dir.join("latest")).map_err(|e| {
                TrainError::BadRun(format!("{}: no checkpoint to resume ({e})", dir.display()))
            })?;
        let ck = dir.join(name.trim());
        if !ck.join("replay.json").is_file() {
            return Err(TrainError::BadRun(format!(
                "{}: `latest` names {}, which is not a complete checkpoint",
                dir.display(),
                ck.display()
            )));
        }
        // Every refusal of a damaged checkpoint names the file and what in it is wrong.
        let state_file = ck.join("state.json");
        let damaged = |file: &Path, what: &str, e: &dyn std::fmt::Display| {
            TrainError::BadRun(format!(
                "{}: {what}: {e} (a damaged checkpoint: delete {} and `latest` to resume from the one before, or train again)",
                file.display(),
                ck.display()
            ))
        };
        let field = |what: &'static str| {
            let (damaged, state_file) = (&damaged, &state_file);
            move |e: serde_json::Error| damaged(state_file, what, &e)
        };
        let state: serde_json::Value =
            serde_json::from_str(&firmware_sim::inputs::read_state_to_string(&state_file)?)
                .map_err(field("not JSON"))?;
        // A run of a retired setting is not continued without it.
        for settings in [&state["config"], &state] {
            crate::retired::check_json(settings, &format!("{}", state_file.display()))
                .map_err(TrainError::BadRun)?;
        }
        let mut cfg: TrainConfig =
            serde_json::from_value(state["config"].clone()).map_err(field("its config"))?;
        if let Some(s) = steps {
            // A run is continued, never cut back: a smaller --steps was ignored before.
            let trained = state["env_steps"].as_u64().unwrap_or(0);
            if s < trained {
                return Err(TrainError::BadSetting(format!(
                    "--steps {s} is below the {trained} environment steps {} has trained: a run is continued, never cut back (its evaluated/ blobs hold its earlier policies)",
                    dir.display()
                )));
            }
            cfg.steps = s;
        }
        let mut t = Trainer::new(cfg)?;
        let dims: Vec<u32> =
            serde_json::from_value(state["dims"].clone()).map_err(field("its model dims"))?;
        let d = t.model.dims;
        if dims != vec![d.obs, d.act, d.deter, d.groups, d.classes, d.hidden] {
            return Err(TrainError::BadRun(format!(
                "{}: the checkpoint's model dims {dims:?} differ from this build's",
                dir.display()
            )));
        }
        let shapes: Vec<Vec<usize>> =
            serde_json::from_value(state["shapes"].clone()).map_err(field("its tensor shapes"))?;
        let tensors_file = ck.join("tensors.bin");
        let bytes = firmware_sim::inputs::read_state(&tensors_file)?;
        let mut at = 0;
        let mut tensors = Vec::new();
        for s in &shapes {
            let n: usize = s.iter().product();
            let chunk = bytes.get(at..at + 4 * n).ok_or_else(|| {
                let why = format!("{} bytes, the shapes need more", bytes.len());
                damaged(&tensors_file, "truncated", &why)
            })?;
            let v: Vec<f32> = chunk
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            tensors.push(Tensor::from_vec(v, s.as_slice(), &t.model.device)?);
            at += 4 * n;
        }
        let nv = t.model.vars.len();
        let held = tensors.len();
        if held < nv {
            let why = format!("{held} tensors, the model has {nv}");
            return Err(damaged(&state_file, "too few tensors", &why));
        }
        let mut it = tensors.into_iter();
        for var in &t.model.vars {
            var.set(&it.next().ok_or_else(|| damaged(&tensors_file, "truncated", &"no tensor"))?)?;
        }
        let steps3: Vec<u64> =
            serde_json::from_value(state["steps"].clone()).map_err(field("its optimiser steps"))?;
        if steps3.len() < 3 {
            return Err(damaged(&state_file, "its optimiser steps", &"fewer than 3"));
        }
        let take = |it: &mut std::vec::IntoIter<Tensor>, n: usize| -> Vec<Tensor> {
            it.by_ref().take(n).collect()
        };
        let (a, b, c) = (
            group(&t.model, HostModel::is_world_model).len(),
            group(&t.model, |n| n.starts_with("actor.")).len(),
            group(&t.model, |n| n.starts_with("critic.")).len(),
        );
        t.wm_opt.restore(steps3[0], take(&mut it, 2 * a))?;
        t.actor_opt.restore(steps3[1], take(&mut it, 2 * b))?;
        t.critic_opt.restore(steps3[2], take(&mut it, 2 * c))?;
        t.ac.slow = it.collect();
        t.ac.range_ema = state["range_ema"].as_f64().unwrap_or(0.0);
        t.rng = serde_json::from_value(state["rng"].clone()).map_err(field("its generator"))?;
        t.env_steps = state["env_steps"].as_u64().unwrap_or(0);
        t.updates = state["updates"].as_u64().unwrap_or(0);
        t.episodes = state["episodes"].as_u64().unwrap_or(0) as usize;
        t.next_eval = state["next_eval"].as_u64().unwrap_or(0);
        t.train_seconds = state["train_seconds"].as_f64();
        t.metrics =
            serde_json::from_value(state["metrics"].clone()).map_err(field("its metrics"))?;
        let replay_file = ck.join("replay.json");
        t.replay = serde_json::from_str(&firmware_sim::inputs::read_state_to_string(&replay_file)?)
            .map_err(|e| damaged(&replay_file, "its replay buffer", &e))?;
        Ok(t)
    }
}

/// Remembers every file of the run folder `dir` and of its checkpoint folders as inputs
/// ([`firmware_sim::inputs::remember`]), so that a command reading the run (`export`) does
/// not write its output over one of them.
pub fn remember_as_inputs(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            for f in std::fs::read_dir(&p).into_iter().flatten().flatten() {
                firmware_sim::inputs::remember(&f.path());
            }
        } else {
            firmware_sim::inputs::remember(&p);
        }
    }
}
