//! # filter-core
//!
//! A `no_std`, allocation-free runtime that keeps a belief over the *current*
//! latent state of a Dreamer-style RSSM world model while sensor frames arrive late, out of
//! order or not at all, and picks actions from that belief (DA-Dreamer's inference mode).
//!
//! ## Architecture
//! - [`dims`]: compile-time model dimensions ([`ModelDims`], [`model_dims!`]); every buffer
//!   is an array sized by them.
//! - [`blob`]: the versioned, CRC-checked weight file (`FORMAT.md` has the byte layout): the
//!   format types, the parser in stages (preamble, header, tensor table, values) and its
//!   errors; [`writer`] writes one without allocation.
//! - [`tensor`]: a tensor's view of the blob (read in place as `f32` from flash, or decoded
//!   word by word from a misaligned buffer; or int8 codes with one `f32` scale per row) and
//!   the matrix-vector kernels, `f32` and int8 (exact integer sums, so host and device agree
//!   bit for bit on both).
//! - [`model`]: the RSSM step (encoder, GRU transition, prior and posterior heads), the actor
//!   and the optional decoder, evaluated from the blob's tensors. Equations in its docs.
//! - [`filter`]: the delay filter: checkpoint at `kappa - 1`, a `D`-slot ring of actions,
//!   received frames and cached beliefs, incremental recompute, loss and rejection rules;
//!   its settings, refusals and health figures each in a submodule of their own.
//! - [`stack`]: the `stack` baseline's input (the last `D + 1` frames, zero-filled, with
//!   received flags), fed to a zero-window filter; its blobs say so in their header.
//! - [`can`]: CAN frame signals on the device (DBC layouts, decode into the observation,
//!   encode actuator frames, rolling-counter unwrap), for signal tables generated on the host.
//! - [`rng`]: counter-based random numbers keyed by (seed, tick, particle), so recomputed
//!   steps draw the same samples.
//! - [`math`], [`crc32`]: the shared numerics (all through `libm`, so host and device agree
//!   bit for bit) and the blob checksum.
//! - `dsp` (Armv7E-M targets only, `thumbv7em-*`): `SXTB16` and `SMLAD` as register-only
//!   inline assembly for the int8 kernel, bit-equal to the portable kernel every other target
//!   runs. It is the crate's only `unsafe`: the crate is `#![deny(unsafe_code)]` and that
//!   module alone allows it, because LLVM does not select these instructions from plain code
//!   and their `core::arch::arm` intrinsics are unstable; each block touches registers only.
//!
//! ## Why `libm`, and not micromath or nalgebra
//! The design first suggested micromath (fast approximations) and nalgebra (matrix types).
//! Both would cost the property everything else rests on: that the device computes the same
//! beliefs as the host, bit for bit, so the host's oracle tests, the trainer's parity test and
//! the firmware-sim goldens speak for the firmware (the QEMU checksum test checks it).
//! micromath's `exp`/`tanh` are approximations that differ from any host `f32` library (and
//! micromath 2 has no `tanh`); nalgebra's products choose their own summation order and, with
//! its SIMD paths, differ between targets. `libm` is a plain Rust port of musl's correctly
//! specified routines, compiled from the same source for x86-64 and Cortex-M, and the matrix
//! kernels in [`tensor`] fix every sum's order.
//!
//! ## Timing on a Cortex-M4F
//! Every step costs the same; a tick's cost is its number of steps (one per recomputed tick,
//! up to `D + 1` when late frames land at once) plus the actor. `FilterConfig::max_steps_per_tick`
//! bounds it by construction ([`filter`]'s *Step budget*). `scripts/bench.sh` measures
//! instructions under QEMU and turns them into a cycle range for a 168 MHz STM32F405.
//!
//! ## Use
//! ```
//! use filter_core::{writer, ActionMode, DelayFilter, Dims, FilterConfig, Model, RefModel};
//! // On a device the blob comes from `include_bytes!`; here we make a random one.
//! let mut buf = vec![0u8; 1 << 20];
//! let n = writer::write_random_blob(&mut buf, Dims::of::<RefModel>(), 0, false, "doc").unwrap();
//! let model = Model::<RefModel>::from_blob(&buf[..n]).unwrap();
//! let mut filter = DelayFilter::<RefModel, 10, 1>::new(&model, FilterConfig::default());
//! for tick in 0..5u64 {
//!     // Frames that arrived this tick, each with its emission tick (here: 2 ticks late).
//!     if tick >= 2 {
//!         filter.receive(tick - 2, &[0.0; 17]).unwrap();
//!     }
//!     let action = model.act(&filter.features(), ActionMode::Mean, filter.now());
//!     let _actuator = model.to_actuator(&action);
//!     filter.advance(&action).unwrap();
//! }
//! assert_eq!(filter.counters().received, 3);
//! ```
#![no_std]
#![deny(unsafe_code)]
#![deny(missing_docs)]

pub mod blob;
pub mod can;
pub mod crc32;
pub mod dims;
#[cfg(filter_core_dsp)]
mod dsp;
pub mod filter;
pub mod math;
pub mod model;
pub mod rng;
#[cfg(feature = "selftest")]
pub mod selftest;
pub mod stack;
pub mod tensor;
pub mod writer;

pub use blob::{Input, LoadError, TensorId, Weights};
pub use dims::{Dims, LargeModel, ModelDims, RefModel, Vector};
pub use filter::{
    Counters, DelayFilter, FilterConfig, FrameError, Health, MIN_STEP_BUDGET, Receipt, Recompute,
    state_bytes,
};
pub use model::{ActionMode, Latent, Model, Sampling, StepKey};
pub use stack::FrameStack;
