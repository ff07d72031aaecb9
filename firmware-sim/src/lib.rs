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
//! - [`can`]: the CAN bus model (frames bit by bit, arbitration, mailboxes, errors, bus-off)
//!   and its response-time analysis; [`delay`] turns a delay spec (i.i.d. or a bus) into the
//!   delay line the closed loop reads; [`bus_report`] is the `bus` command's analysis.
//! - [`closed_loop`]: plant -> delay line -> filter-core -> actuators, one tick at a time,
//!   running a [`controller`] (which one: [`agent`]) and reporting a [`summary`] (its
//!   intervals from [`stats`], which host-train's sweep tables use too);
//!   [`models`] compiles filter-core's const-generic types for each task's dims and window.
//! - [`env`]: the same loop stepped by an outside agent (the Python package's environments):
//!   reset, step, and each tick's frames, newest frame and belief; the blob's actor as a
//!   [`env::Policy`].
//! - [`replay`]: a recorded bus log (JSON lines, or a candump log decoded with a DBC network
//!   by [`candump`]) through the filter; [`plot`]: the run and curve PNGs; [`video`]: an
//!   episode rendered offscreen by MuJoCo with the belief as a ghost (`run --video`); both
//!   draw their text in [`font`];
//!   [`bench`]: the simulator's throughput figures.
//! - [`error`]: one error type with one-line, actionable messages; [`atomic`]: crash-safe
//!   file and folder replacement (shared with host-train); [`inputs`]: reading the files a
//!   command is given (regular files only, and no output replaces one);
//!   [`printable`]: file text escaped for the terminal.
#![deny(missing_docs)]

pub mod agent;
pub mod atomic;
pub mod bench;
pub mod bus_report;
pub mod can;
pub mod candump;
pub mod closed_loop;
pub mod controller;
pub mod delay;
pub mod env;
pub mod error;
pub mod font;
pub mod inputs;
pub mod models;
pub mod plant;
pub mod plot;
pub mod printable;
pub mod replay;
pub mod rng;
pub mod rollout;
pub mod run_files;
pub mod stats;
pub mod summary;
pub mod video;

pub use error::SimError;
pub use plant::{Plant, StepResult, Task};
