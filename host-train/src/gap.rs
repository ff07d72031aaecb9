//! `host-train belief-gap`: the day-one check of delay-aware imagination. A trained blob's
//! own episodes (collected under a delay law, as the trainer collects) are replayed in
//! batches, and on each batch [`crate::engine::belief_gap`] measures, by the newest frame's
//! age, the delay filter's gap to the posterior, the open-loop prediction's gap on real data,
//! and the gap between two imagined rolls from one state (what a belief branch anchored at
//! the imagined world charges). Forward only; one seed gives one table.

use crate::engine::{BeliefGap, belief_gap, snapshot, world_forward};
use crate::error::{Result, TrainError};
use crate::model::HostModel;
use crate::replay::Replay;
use firmware_sim::closed_loop::{Agent, RunConfig, run_recorded};
use firmware_sim::rng::SimRng;
use serde::Serialize;
use std::path::Path;

/// What to measure on.
#[derive(Clone, Debug)]
pub struct GapConfig {
    /// Task of the episodes.
    pub task: String,
    /// Delay law the episodes are collected under (a `--delay` spec).
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Episodes collected.
    pub episodes: usize,
    /// Batches replayed (16 sequences of 64 steps each, the trainer's shape).
    pub batches: usize,
    /// Seed of the episodes and of every draw.
    pub seed: u64,
}

/// One age's three mean gaps (decoded-observation mean absolute difference) and row counts.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct GapRow {
    /// Age of the newest frame (ticks).
    pub age: usize,
    /// The filter's belief against the posterior.
    pub filter: Option<f64>,
    /// Rows of the filter's figure.
    pub filter_rows: u64,
    /// The open-loop prediction on real data against the later posterior.
    pub open_loop: Option<f64>,
    /// Two imagined rolls from one state.
    pub imagined: Option<f64>,
    /// `imagined / open_loop`.
    pub imagined_over_open_loop: Option<f64>,
}

/// The table, by age.
#[derive(Clone, Debug, Serialize)]
pub struct GapReport {
    /// The blob measured.
    pub blob: String,
    /// Delay law of the episodes.
    pub delay: String,
    /// Episodes, batches, seed.
    pub episodes: usize,
    /// Batches replayed.
    pub batches: usize,
    /// Seed.
    pub seed: u64,
    /// Mean return of the collected episodes.
    pub collected_return: f64,
    /// One row per age `0..=D`.
    pub rows: Vec<GapRow>,
}

const BATCH: usize = 16;
const SEQ_LEN: usize = 64;

/// Collects, replays and measures ([module docs](self)).
pub fn run(blob_path: &Path, cfg: &GapConfig) -> Result<GapReport> {
    if cfg.episodes == 0 || cfg.episodes > 1000 {
        return Err(TrainError::BadSetting(format!(
            "--episodes {}: takes 1 to 1000",
            cfg.episodes
        )));
    }
    if cfg.batches == 0 || cfg.batches > 10_000 {
        return Err(TrainError::BadSetting(format!("--batches {}: takes 1 to 10000", cfg.batches)));
    }
    let bytes = firmware_sim::models::read_blob_file(blob_path)?;
    let model = HostModel::from_blob(&bytes, cfg.seed)
        .map_err(|e| TrainError::BadBlob(format!("{}: {e}", blob_path.display())))?;
    let rc = RunConfig {
        episodes: cfg.episodes,
        seed: cfg.seed,
        agent: Agent::Belief,
        explore: true,
        surprise: false,
        ..RunConfig::new(&cfg.task, &cfg.delay, cfg.max_delay)?
    };
    let (summary, _, eps) = run_recorded(&bytes, &rc)?;
    let mut replay = Replay::default();
    for e in &eps {
        replay.push(e);
    }
    let params = snapshot(&model)?;
    let mut rng = SimRng::new(cfg.seed, 0x6761_7073);
    let d = cfg.max_delay as usize;
    let mut total: Option<BeliefGap> = None;
    for _ in 0..cfg.batches {
        let batch = replay.sample_as(&mut rng, BATCH, SEQ_LEN, model.input).ok_or_else(|| {
            TrainError::BadSetting(format!(
                "{} steps collected, fewer than one sequence of {SEQ_LEN}",
                replay.len()
            ))
        })?;
        let (_, _, wm) = world_forward(&model, &params, &batch, &mut rng, 1);
        let g = belief_gap(&model, &params, &batch, &wm, d, &mut rng);
        match &mut total {
            None => total = Some(g),
            Some(t) => {
                t.filter.merge(&g.filter);
                t.open_loop.merge(&g.open_loop);
                t.imagined.merge(&g.imagined);
            }
        }
    }
    let total = total.expect("at least one batch");
    let rows = (0..=d)
        .map(|age| {
            let (ol, im) = (total.open_loop.mean(age), total.imagined.mean(age));
            GapRow {
                age,
                filter: total.filter.mean(age),
                filter_rows: total.filter.count[age],
                open_loop: ol,
                imagined: im,
                imagined_over_open_loop: ol.zip(im).map(|(o, i)| i / o),
            }
        })
        .collect();
    Ok(GapReport {
        blob: blob_path.display().to_string(),
        delay: cfg.delay.clone(),
        episodes: cfg.episodes,
        batches: cfg.batches,
        seed: cfg.seed,
        collected_return: summary.mean_return,
        rows,
    })
}

/// The report as a table.
pub fn text(r: &GapReport) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
    let mut s = format!(
        "belief gap of {} ({} episodes under {}, return {:.1}; {} batches of {BATCH} x {SEQ_LEN}, seed {})\n\
         decoded-observation mean |difference|, by the newest frame's age\n\
         age  filter-vs-posterior (rows)  open-loop-vs-posterior  imagined-vs-imagined  imagined/open-loop\n",
        firmware_sim::printable::escaped(&r.blob),
        r.episodes,
        r.delay,
        r.collected_return,
        r.batches,
        r.seed
    );
    for row in &r.rows {
        s += &format!(
            "{:>3}  {:>10} ({:>7})        {:>10}              {:>10}            {:>6}\n",
            row.age,
            f(row.filter),
            row.filter_rows,
            f(row.open_loop),
            f(row.imagined),
            row.imagined_over_open_loop.map_or("-".into(), |v| format!("{v:.2}"))
        );
    }
    s
}
