//! # host-train
//!
//! Trains the delay-aware Dreamer world model and actor-critic on the CPU and exports
//! filter-core blobs.
//!
//! ## Architecture
//! From the bottom up; no module imports one above it.
//! - [`error`]: the one error type; its kind says what went wrong (a setting, a plan, a run
//!   folder, a blob, a file, the simulator, the tensor code).
//! - [`model`]: the parameters (candle `Var`s named as in the blob): filter-core's RSSM, actor
//!   and decoder layer by layer, plus the training-only reward, continuation and critic
//!   heads; blob import and export.
//! - [`replay`]: episodes with per-observation delays, sampled as fixed-length windows, and
//!   where each row's belief window starts under those delays.
//! - [`losses`]: the world model's loss terms by name, their weights and free nats;
//!   [`imagination`]: the imagination settings, actor-critic state and return arithmetic;
//!   [`optim`]: Adam with global-norm clipping; [`catch_up`]: a budgeted filter's catch-up lag
//!   on the belief branch's arrivals (filter-core's own filter on a placeholder model). All
//!   four serve both implementations below.
//! - [`engine`]: the update the trainer runs, on [`engine::tape`] (a small reverse-mode
//!   autodiff with fused, hand-differentiated layers, `gemm` products and
//!   [`engine::fastmath`]'s vectorisable `exp`): every loss of an update at one parameter
//!   set, the world model's backward pass beside the beliefs, the actor-critic in two parts
//!   on two threads.
//! - [`reference`](mod@reference): the same update in candle ([`reference::learn`],
//!   [`reference::belief`]):
//!   the oracle the engine's tests compare with, and the baseline of [`bench`](mod@bench) (per-update
//!   cost by part, for two model sizes).
//! - [`metrics`]: one row of a run's training metrics and `metrics.csv`.
//! - [`retired`]: the settings that no longer exist (the posture aids), refused by name
//!   where a plan, result or checkpoint still carries one.
//! - [`train`]: the collect / update / evaluate step and its outputs, for every method
//!   (`da`, `undelayed`, `memoryless`, `stack`, `wait`, `da-inference`); [`checkpoint`]:
//!   crash-safe save and exact resume; [`driver`]: a run to its last step (progress,
//!   checkpoints, evaluated blobs).
//! - [`gap`]: `belief-gap`, how stale beliefs are by age on a blob's own replayed episodes
//!   (filter, open loop, imagination).
//! - [`diagnose`]: `diagnose`, a trained run's critic error by the belief's age and its
//!   actor's gradient by path, on its own replay (changes nothing of the run).
//! - [`compare`]: several runs' evaluation curves in one plot and table.
//! - [`sweep`]: a grid of runs (tasks x delays x methods x seeds) from a plan file, run by a
//!   local process pool or a Slurm job array, aggregated over seeds with
//!   [`firmware_sim::stats`] (the interval `firmware-sim run` prints too).

#![deny(missing_docs)]

pub mod bench;
pub mod catch_up;
pub mod checkpoint;
pub mod compare;
pub mod diagnose;
pub mod driver;
pub mod engine;
pub mod error;
pub mod gap;
pub use error::TrainError;
pub mod imagination;
pub mod losses;
pub mod metrics;
pub mod model;
pub mod optim;
pub mod reference;
pub mod replay;
pub mod retired;
pub mod sweep;
pub mod train;
