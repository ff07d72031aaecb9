//! # host-train
//!
//! Trains the delay-aware Dreamer world model and actor-critic on the CPU and exports
//! filter-core blobs.
//!
//! ## Architecture
//! - [`model`]: filter-core's RSSM, actor and decoder in candle, layer by layer, plus the
//!   training-only reward, continuation and critic heads; blob import and export.
//! - [`belief`]: beliefs computed as filter-core computes them, on the host.
//! - [`replay`]: episodes with per-observation delays, sampled as fixed-length windows.
//! - [`learn`]: DreamerV3's world-model losses on that architecture, the beliefs rebuilt
//!   from stored delays, and the imagination actor-critic, in candle: the reference
//!   implementation (and the oracle of the tape engine's tests).
//! - [`engine`]: the same update on [`tape`] (a small reverse-mode autodiff with fused,
//!   hand-differentiated layers, `gemm` products and [`fastmath`]'s vectorisable `exp`), which
//!   the trainer runs: every loss of an update at one parameter set, the world model's
//!   backward pass beside the beliefs, the actor-critic in two parts on two threads.
//! - [`losses`]: the world model's loss terms by name, their weights and free nats.
//! - [`optim`]: Adam with global-norm clipping.
//! - [`bench`]: per-update cost by part, for two model sizes.
//! - [`train`]: the collect / update / evaluate loop and its outputs, for every method
//!   (`da`, `undelayed`, `memoryless`, `stack`, `wait`, `da-inference`); [`checkpoint`]:
//!   crash-safe save and exact resume.
//! - [`compare`]: several runs' evaluation curves in one plot and table.
//! - [`sweep`]: a grid of runs (tasks x delays x methods x seeds) from a plan file, run by a
//!   local process pool or a Slurm job array, aggregated over seeds with [`stats`].
#![deny(missing_docs)]

pub mod belief;
pub mod bench;
pub mod checkpoint;
pub mod compare;
pub mod engine;
pub mod fastmath;
pub mod learn;
pub mod losses;
pub mod model;
pub mod optim;
pub mod replay;
pub mod stats;
pub mod sweep;
pub mod tape;
pub mod train;
