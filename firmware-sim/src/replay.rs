//! `firmware-sim replay`: a recorded bus log through the filter (this JSON-lines format, or a
//! candump log decoded with a DBC network, see [`crate::candump`]).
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

use crate::error::SimError;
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

/// Parses line `i` (0-based) of the log, which must be tick `expected`.
fn parse_line(line: &str, i: usize, expected: u64, path: &Path) -> Result<LogTick, SimError> {
    let t: LogTick = serde_json::from_str(line).map_err(|e| {
        SimError::BadFile(format!(
            "{} line {}: {e} (see the log format in docs/firmware-sim.md)",
            path.display(),
            i + 1
        ))
    })?;
    if t.tick != expected {
        return Err(SimError::BadFile(format!(
            "{} line {}: tick {} out of sequence, expected {expected} (one line per tick from 0)",
            path.display(),
            i + 1,
            t.tick
        )));
    }
    Ok(t)
}

/// Ticks decoded from a candump log, one at a time.
type DecodedTicks<'a> = Box<dyn Iterator<Item = Result<LogTick, SimError>> + 'a>;

/// The replay's input and output, streamed: one tick read, filtered and written at a time,
/// so a log of any length runs in constant memory.
struct Replay<'a> {
    blob: &'a [u8],
    log: &'a Path,
    /// Ticks decoded from a candump log, streamed (instead of reading `log` as JSON lines).
    decoded: Option<DecodedTicks<'a>>,
    window: u32,
    out: &'a mut dyn std::io::Write,
    seed: u64,
    step_budget: Option<u32>,
}

/// What a replay did: ticks written, frames handed to the filter, and how many it took.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ReplayCount {
    /// Ticks replayed (lines written).
    pub ticks: usize,
    /// Frames handed to the filter.
    pub frames: usize,
    /// Of those, accepted (not refused, not duplicates).
    pub accepted: usize,
    /// Why the first refused frame was refused.
    pub first_refusal: Option<String>,
}

impl ModelVisitor for Replay<'_> {
    type Out = Result<ReplayCount, SimError>;
    fn visit<M: ModelDims>(self) -> Self::Out {
        with_window::<M, _>(self.window, self)?
    }
}

/// The replay filter's window.
pub const REPLAY_D: u32 = 20;

impl WindowVisitor for Replay<'_> {
    type Out = Result<ReplayCount, SimError>;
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
        use std::io::BufRead;
        let source: Box<dyn Iterator<Item = Result<LogTick, SimError>>> = match self.decoded {
            Some(ticks) => ticks,
            None => {
                let file = crate::inputs::open(self.log)?;
                let log = self.log;
                let mut expected = 0u64;
                Box::new(
                    std::io::BufReader::new(file)
                        .lines()
                        .enumerate()
                        .filter(|(_, l)| l.as_ref().map_or(true, |l| !l.trim().is_empty()))
                        .map(move |(i, line)| {
                            let line = line.map_err(|e| SimError::Io(log.to_path_buf(), e))?;
                            let t = parse_line(&line, i, expected, log)?;
                            expected += 1;
                            Ok(t)
                        }),
                )
            }
        };
        let mut count = ReplayCount::default();
        for t in source {
            let t = &t?;
            count.ticks += 1;
            let mut receipts = Vec::new();
            for f in &t.frames {
                count.frames += 1;
                receipts.push(match filter.receive(f.tick, &f.obs) {
                    Ok(Receipt::Accepted) => {
                        count.accepted += 1;
                        "accepted".to_string()
                    }
                    Ok(Receipt::Duplicate) => "duplicate".to_string(),
                    Err(e) => {
                        let why = e.to_string();
                        count.first_refusal.get_or_insert_with(|| why.clone());
                        why
                    }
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
            let write_err = |e| SimError::OutputFailed(format!("writing the replay output: {e}"));
            serde_json::to_writer(&mut *self.out, &line).map_err(|e| write_err(e.into()))?;
            self.out.write_all(b"\n").map_err(write_err)?;
            filter
                .advance(&action)
                .map_err(|e| SimError::BadFile(format!("tick {}: action refused: {e}", t.tick)))?;
        }
        Ok(count)
    }
}

/// The whole `replay` command; returns what it did ([`ReplayCount`]). The output is written to a
/// temporary beside `out` and renamed in when the whole log has been replayed, so an error
/// (or a kill) part-way leaves no partial output.
pub fn run(
    blob: &[u8],
    log_path: &Path,
    out: &Path,
    seed: u64,
    step_budget: Option<u32>,
) -> Result<ReplayCount, SimError> {
    run_ticks(blob, log_path, None, REPLAY_D, out, seed, step_budget)
}

/// A candump log's decoded ticks ([`crate::candump::ticks_from_log`]) through a window-D
/// filter; otherwise as [`run`]. `log_path` names the log in errors.
pub fn run_decoded<'a>(
    blob: &'a [u8],
    log_path: &'a Path,
    ticks: impl Iterator<Item = Result<crate::candump::ReplayTick, SimError>> + 'a,
    window: u32,
    out: &'a Path,
    seed: u64,
    step_budget: Option<u32>,
) -> Result<ReplayCount, SimError> {
    let decoded = ticks.map(|t| {
        t.map(|t| LogTick {
            tick: t.tick,
            frames: t.frames.into_iter().map(|(tick, obs)| LogFrame { tick, obs }).collect(),
            action: None,
        })
    });
    run_ticks(blob, log_path, Some(Box::new(decoded)), window, out, seed, step_budget)
}

/// A JSON-lines log through a window-`window` filter (as [`run`], another D).
pub fn run_ticks_window(
    blob: &[u8],
    log_path: &Path,
    window: u32,
    out: &Path,
    seed: u64,
    step_budget: Option<u32>,
) -> Result<ReplayCount, SimError> {
    run_ticks(blob, log_path, None, window, out, seed, step_budget)
}

fn run_ticks<'a>(
    blob: &'a [u8],
    log_path: &'a Path,
    decoded: Option<DecodedTicks<'a>>,
    window: u32,
    out: &Path,
    seed: u64,
    step_budget: Option<u32>,
) -> Result<ReplayCount, SimError> {
    let weights = Weights::parse(blob).map_err(|e| SimError::Blob("model".into(), e))?;
    if weights.input != filter_core::Input::Frames {
        return Err(SimError::BlobMismatch(
            "replay feeds frames to the delay filter; this blob takes stacked frames (method stack): run it with `firmware-sim run --agent stack`".into(),
        ));
    }
    if decoded.is_none() {
        // A regular file only (a FIFO, directory or device is refused), checked before the
        // output is created.
        drop(crate::inputs::open(log_path)?);
    }
    let dir = out.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(dir.to_path_buf(), e))?;
    // A replay killed before its rename left its temporary beside `out`: removed now (as
    // `run` does for its stage), so a killed replay leaves nothing behind for long.
    crate::atomic::clean_stale_temporaries_for(out);
    let tmp = crate::atomic::temporary_for(out);
    let file = std::fs::File::create(&tmp).map_err(|e| SimError::Io(out.to_path_buf(), e))?;
    let mut writer = std::io::BufWriter::new(file);
    let result = with_model(
        weights.dims,
        Replay { blob, log: log_path, decoded, window, out: &mut writer, seed, step_budget },
    )
    .and_then(|r| r)
    .and_then(|n| {
        use std::io::Write;
        writer.flush().map_err(|e| SimError::Io(out.to_path_buf(), e))?;
        drop(writer);
        crate::atomic::rename(&tmp, out).map_err(|e| SimError::Io(out.to_path_buf(), e))?;
        Ok(n)
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
