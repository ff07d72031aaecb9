//! The training update the trainer runs, on [`tape`] (a small reverse-mode autodiff): the
//! world-model loss, the delay-aware beliefs of the imagination starts, and the imagination
//! actor-critic, with the same equations, the same random draws in the same order and the same
//! outputs as the candle implementation in [`crate::reference`] (the oracle the tests compare
//! with). From the bottom up: [`tape`] and [`fastmath`]; `layers` (the model's layers on the
//! tape, the parameter layout and snapshot); `world` (the world-model losses and the beliefs);
//! `imagine` (the actor-critic and the replay critic); `gap` (the belief gap by age, a
//! forward-only check).
//!
//! Layout: the world-model pass is time-major (row `t * b + i`), so step `t`'s rows are one
//! contiguous block; everything outside the recurrence runs once on all `b * len` rows: the
//! encoder, the embedding's half of the posterior's first layer, the prior head, the decoder,
//! reward and continuation heads, and the losses. Inside the recurrence a step is three matrix
//! products (transition input, the three GRU gates at once, the posterior's deterministic half)
//! and one for the posterior logits.

pub mod fastmath;
pub mod tape;

mod gap;
mod imagine;
mod layers;
mod world;

pub use gap::{BeliefGap, GapSums, belief_gap};
pub use imagine::{
    AcStep, AgeBucket, AgeError, BeliefBranch, Diagnostics, ImagStarts, actor_critic,
    actor_critic_from, add_grads, replay_critic,
};
pub use layers::{Layout, round_device_matrices_to_int8, snapshot, trainable};
pub use world::{
    Latents, WorldStep, beliefs, rows_of, world_forward, world_step, world_step_and_start_rows,
    world_step_and_starts,
};
