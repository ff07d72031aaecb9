//! The filter's settings: sampling, the recompute policy and the step budget.

use crate::model::Sampling;

/// How much of the window the filter recomputes each tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Recompute {
    /// Only from the earliest tick whose input changed (the default).
    #[default]
    Incremental,
    /// Always from the checkpoint at `kappa - 1`, as in the paper (a baseline).
    FromCheckpoint,
}

/// Filter settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FilterConfig {
    /// Seed of the latent-sample stream.
    pub seed: u64,
    /// Sample, mode or probabilities for the stochastic state.
    pub sampling: Sampling,
    /// Recompute policy.
    pub recompute: Recompute,
    /// Most steps per tick (see the module docs' *Step budget*); `None`: unlimited. A budget
    /// below [`MIN_STEP_BUDGET`] is raised to it (a catch-up pass needs one step to carry the
    /// belief forward, one to keep pace with the new tick, and one to gain on the backlog). Applies to [`Recompute::Incremental`];
    /// [`Recompute::FromCheckpoint`] is the paper's unbounded baseline and ignores it.
    pub max_steps_per_tick: Option<u32>,
    /// Compute [`Health::surprise`](super::Health::surprise): one prior head per tick that fuses a newer frame, about
    /// 87k instructions on a Cortex-M4F (14% of an on-time tick), so off by default.
    pub surprise: bool,
}

/// The smallest step budget: one step carries the published belief forward, one keeps pace
/// with the new tick a catch-up pass must also cover, and one gains on the backlog.
pub const MIN_STEP_BUDGET: u32 = 3;

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            seed: 0,
            sampling: Sampling::Sample,
            recompute: Recompute::Incremental,
            max_steps_per_tick: None,
            surprise: false,
        }
    }
}
