//! `firmware-sim replay`: a recorded bus log through the filter.
//!
//! Log format (JSON lines, one object per control tick, in tick order):
//! `{"tick": 12, "frames": [{"tick": 9, "obs": [..]}, {"tick": 12, "obs": [..]}], "action": [..]}`
//! `frames` are the observations received during that tick with their emission ticks (any
//! order); `action` (optional) is the normalised action that was applied; without it the
//! blob's actor picks one. Output (JSON lines, one per tick):
//! `{"tick", "kappa", "features": [..], "action": [..], "receipts": ["accepted" | "duplicate" | error text],
//!   "health": {"staleness", "missing", "lost", "dropped", "steps", "lag", "surprise", "surprise_tick"}}`
//! (`filter_core::Health`: ticks, counts, steps this tick, nats; `surprise` null before the
//! first fused frame).

use crate::error::{SimError, write_atomic};
use crate::models::{ModelVisitor, WindowVisitor, with_model, with_window};
use filter_core::{
    ActionMode, DelayFilter, FilterConfig, Model, ModelDims, Receipt, Vector, Weights,
};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LogFrame {
    tick: u64,
    obs: Vec<f32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LogTick {
    tick: u64,
    #[serde(default)]
    frames: Vec<LogFrame>,
    #[serde(default)]
    action: Option<Vec<f32>>,
}

fn parse_log(text: &str, path: &Path) -> Result<Vec<LogTick>, SimError> {
    let mut out: Vec<LogTick> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let t: LogTick = serde_json::from_str(line).map_err(|e| {
            SimError::BadInput(format!(
                "{} line {}: {e} (see the log format in the README)",
                path.display(),
                i + 1
            ))
        })?;
        let expected = out.len() as u64;
        if t.tick != expected {
            return Err(SimError::BadInput(format!(
                "{} line {}: tick {} out of sequence, expected {expected} (one line per tick from 0)",
                path.display(),
                i + 1,
                t.tick
            )));
        }
        out.push(t);
    }
    Ok(out)
}

struct Replay<'a> {
    blob: &'a [u8],
    log: &'a [LogTick],
    seed: u64,
    step_budget: Option<u32>,
}

impl ModelVisitor for Replay<'_> {
    type Out = Result<String, SimError>;
    fn visit<M: ModelDims>(self) -> Self::Out {
        with_window::<M, _>(REPLAY_D, self)?
    }
}

/// The replay filter's window.
pub const REPLAY_D: u32 = 20;

impl WindowVisitor for Replay<'_> {
    type Out = Result<String, SimError>;
    fn visit<M: ModelDims, const D: usize>(self) -> Self::Out {
        let model =
            Model::<M>::from_blob(self.blob).map_err(|e| SimError::Blob("model".into(), e))?;
        let mut filter = DelayFilter::<M, D, 1>::new(
            &model,
            FilterConfig {
                seed: self.seed,
                max_steps_per_tick: self.step_budget,
                surprise: true,
                ..FilterConfig::default()
            },
        );
        let mut out = String::new();
        for t in self.log {
            let mut receipts = Vec::new();
            for f in &t.frames {
                receipts.push(match filter.receive(f.tick, &f.obs) {
                    Ok(Receipt::Accepted) => "accepted".to_string(),
                    Ok(Receipt::Duplicate) => "duplicate".to_string(),
                    Err(e) => e.to_string(),
                });
            }
            let features = filter.features();
            let h = filter.health();
            let action: Vec<f32> = match &t.action {
                Some(a) => a.clone(),
                None => model.act(&features, ActionMode::Mean, t.tick).as_slice().to_vec(),
            };
            let line = serde_json::json!({
                "tick": t.tick,
                "kappa": filter.kappa(),
                "features": features.as_slice(),
                "action": action,
                "receipts": receipts,
                "health": {
                    "staleness": h.staleness, "missing": h.missing_in_window, "lost": h.lost,
                    "dropped": h.budget_dropped, "steps": h.steps_this_tick, "lag": h.lag,
                    "surprise": h.surprise, "surprise_tick": h.surprise_tick,
                },
            });
            out.push_str(&line.to_string());
            out.push('\n');
            filter
                .advance(&action)
                .map_err(|e| SimError::BadInput(format!("tick {}: action refused: {e}", t.tick)))?;
        }
        Ok(out)
    }
}

/// The whole `replay` command; returns the number of ticks.
pub fn run(
    blob: &[u8],
    log_path: &Path,
    out: &Path,
    seed: u64,
    step_budget: Option<u32>,
) -> Result<usize, SimError> {
    let text =
        std::fs::read_to_string(log_path).map_err(|e| SimError::Io(log_path.to_path_buf(), e))?;
    let log = parse_log(&text, log_path)?;
    let weights = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
    if weights.input != filter_core::Input::Frames {
        return Err(SimError::BlobMismatch(
            "replay feeds frames to the delay filter; this blob takes stacked frames (method stack): run it with `firmware-sim run --agent stack`".into(),
        ));
    }
    let lines = with_model(weights.dims, Replay { blob, log: &log, seed, step_budget })??;
    write_atomic(out, lines.as_bytes())?;
    Ok(log.len())
}
