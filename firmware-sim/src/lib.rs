//! # firmware-sim
//!
//! The simulator firmware and ML engineers run before flashing: a MuJoCo plant, a bus whose
//! timing creates random, out-of-order observation delays, and `filter-core` on the other
//! end, stepped at the control period exactly as on the device.
//!
//! ## Architecture
//! - [`plant`]: gymnasium-v5-identical MuJoCo tasks (and `-pos` variants without
//!   velocities), with gymnasium's reset noise, rewards, termination and time limits.
//! - [`rollout`]: replaying logged actuator commands from a given state (CSV in and out).
//! - [`rng`]: the seeded generator every random choice uses (same seed, same numbers).
//! - [`error`]: one error type with one-line, actionable messages; atomic file writes.
#![deny(missing_docs)]

pub mod bench;
pub mod bus_report;
pub mod can;
pub mod closed_loop;
pub mod delay;
pub mod error;
pub mod models;
pub mod plant;
pub mod plot;
pub mod replay;
pub mod rng;
pub mod rollout;

pub use error::SimError;
pub use plant::{Plant, StepResult, Task};
