//! The candle implementation of the update: the oracle the tape engine ([`crate::engine`]) is
//! tested against, and the baseline of `host-train bench`. The trainer does not run it.
//!
//! - [`learn`]: DreamerV3's world-model losses and the imagination actor-critic.
//! - [`belief`]: the delay-aware beliefs rebuilt from stored delays, beside the
//!   single-sequence host filter they must agree with (filter-core's rules).

pub mod belief;
pub mod learn;
