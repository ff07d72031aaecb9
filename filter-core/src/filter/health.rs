//! The figures a firmware's safety logic reads: event counters since the reset and the
//! per-tick health.

/// Event counters since the last reset (saturating).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Frames accepted.
    pub received: u32,
    /// Duplicate frames ignored.
    pub duplicate: u32,
    /// Frames refused as too late.
    pub rejected_late: u32,
    /// Frames refused as from the future.
    pub rejected_future: u32,
    /// Frames or actions refused for length.
    pub rejected_length: u32,
    /// Frames or actions refused for NaN/inf.
    pub rejected_non_finite: u32,
    /// Ticks whose frame never arrived within the window.
    pub lost: u32,
    /// Model steps evaluated (ticks recomputed, counting each particle once per tick).
    pub ticks_recomputed: u32,
    /// Of those, steps that used the posterior (a frame was in); the rest used the prior.
    pub posterior_steps: u32,
    /// Accepted frames the step budget could not fuse before their tick left the window.
    pub budget_dropped: u32,
}

/// Per-tick figures for a firmware's safety logic ([`DelayFilter::health`](super::DelayFilter::health)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Health {
    /// Ticks: `now - kappa`, how far the oldest still-missing frame lies behind the current
    /// tick (0 when nothing older than the current tick is missing).
    pub staleness: u64,
    /// Ticks of the window `max(0, now - D) ..= now` whose frame has not arrived.
    pub missing_in_window: u32,
    /// Frames declared lost since the reset (their tick left the window without a frame).
    pub lost: u32,
    /// Accepted frames dropped by the step budget since the reset.
    pub budget_dropped: u32,
    /// Steps computed so far in this tick (each for all particles; catch-up included).
    pub steps_this_tick: u32,
    /// Ticks: the belief is exact given the frames received by tick `now - lag` (0 unless a
    /// step budget is catching up).
    pub lag: u64,
    /// Whether a catch-up pass is running.
    pub catching_up: bool,
    /// Nats: `KL(posterior || prior)` of the newest fused frame, summed over the categorical
    /// groups and averaged over particles (`None` before the first frame, or when
    /// [`FilterConfig::surprise`](super::FilterConfig::surprise) is off). A large value: the frame disagreed with the model.
    pub surprise: Option<f32>,
    /// The tick of the frame [`surprise`](Self::surprise) belongs to.
    pub surprise_tick: Option<u64>,
}

/// Adds `by` to a counter, saturating.
pub(super) fn bump(c: &mut u32, by: u32) {
    *c = c.saturating_add(by);
}
