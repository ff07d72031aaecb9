//! `host-train sweep`: a grid of runs from a plan file, on this machine or on Slurm.
//!
//! - [`plan`]: the TOML plan and its expansion into runs (deduplicated) and table rows.
//! - [`run`]: one run start to finish (train or resume, then evaluate the final blob), the
//!   code both a local worker and a Slurm array task execute; its `result.json`.
//! - [`pool`]: the local process pool with whole-grid progress.
//! - [`slurm`]: the job-array script.
//! - [`collect`]: tables (CSV, Markdown) and learning curves over seeds from whatever has
//!   finished.
//!
//! A sweep folder holds `runs/<id>/` per run (checkpoints, metrics, blob, `result.json`);
//! killing a sweep loses at most each run's work since its last checkpoint, and the next
//! invocation skips finished runs and resumes the others.

pub mod collect;
pub mod plan;
pub mod pool;
pub mod run;
pub mod slurm;
