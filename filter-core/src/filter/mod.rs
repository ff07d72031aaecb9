//! The delay-aware belief filter (the paper's Algorithm 1, inference mode).
//!
//! # Timeline
//! Ticks count from 0 at [`DelayFilter::reset`]. During tick `t` the caller hands in every
//! frame that arrived ([`receive`](DelayFilter::receive)), asks for the belief
//! ([`belief`](DelayFilter::belief)), picks an action, and closes the tick with
//! [`advance`](DelayFilter::advance)`(a_t)`. A frame emitted at tick `tau` with delay
//! `d <= D` arrives during tick `tau + d`, so during tick `t` the frames of ticks
//! `t - D ..= t` are usable.
//!
//! # State
//! `kappa` is the oldest tick whose observation has not arrived (and is not yet lost). The
//! filter keeps the belief at `kappa - 1` (the checkpoint, final: every input before it is
//! known) and, for each tick `tau` in `kappa ..= t`, a slot with `a_{tau-1}`, `o_tau` if it
//! arrived, and the cached belief at `tau`. Ticks `kappa ..= t-1` live in a `D`-slot ring
//! (indexed by `tau % D`), tick `t` in the head slot, so `D + 1` slots in all.
//!
//! # Incremental recompute
//! The paper recomputes `kappa ..= t` from the checkpoint every tick. This filter also
//! remembers the earliest tick whose input changed since the cache was last valid
//! (`fresh_until`) and recomputes only from there; the cached beliefs before it were
//! computed from the same inputs with the same keyed random numbers, so the result is
//! bit-identical to a full recompute ([`Recompute::FromCheckpoint`] keeps the paper's
//! behaviour as a baseline, and the oracle tests prove the equality).
//!
//! # Loss
//! When tick `kappa` reaches `t - D` at the end of tick `t` without its frame, it can never
//! arrive in time: it is declared lost, keeps its prior, and the checkpoint moves on. A frame
//! for it that turns up later is refused as [`FrameError::TooLate`].
//!
//! # Step budget (a bounded worst case)
//! With [`FilterConfig::max_steps_per_tick`] set to `B`, no tick computes more than `B`
//! steps (a step is one tick of the RSSM for all `K` particles; the optional surprise signal
//! adds one prior head on top, see [`FilterConfig::surprise`]). When late frames need more
//! recompute than the budget leaves, the filter starts a *catch-up pass*: it fixes the set of
//! frames received so far as the pass's target, keeps publishing its last exact belief carried
//! forward by one prior step per tick, and spends the rest of each tick's budget recomputing
//! the window from the earliest changed tick for that target. When the pass reaches the
//! current tick its belief is published. Frames received during a pass wait for the next one.
//!
//! **Guarantee.** At every tick `t` the belief is, bit for bit, the unbudgeted filter's belief
//! given the frames received by tick `t - lag` ([`Health::lag`]) minus the frames the budget
//! dropped ([`Counters::budget_dropped`]). A frame is dropped only when its tick leaves the
//! window before a pass could fuse it (it waited behind a running pass, or arrived at the
//! window edge after the tick's budget was spent). `lag` is 0 whenever the frames that arrived
//! need no more recompute than the budget allows; under a sustained overload it stays
//! bounded, because each pass fixes its target. With no budget (`None`, the default) the
//! filter is exactly the incremental filter above. Hand a tick's frames in before reading its
//! belief; a frame handed in after that counts from the next tick on.
//!
//! # Health
//! [`DelayFilter::health`] gives the figures a firmware's safety logic can act on each tick:
//! staleness, frames missing in the window, lost and dropped frames, steps computed this
//! tick, catch-up lag and the surprise (KL) of the newest fused frame. All but the surprise
//! are counters the filter keeps anyway (reading them scans the `D + 1` slots, no model
//! math); the surprise costs one prior head (`H*DET + Z*H` MACs, about a sixth of a step)
//! per tick that fuses a newer frame, so it is opt-in ([`FilterConfig::surprise`]).
//!
//! # Memory
//! `size_of::<DelayFilter<M, D, K>>()` is fixed at compile time; see [`state_bytes`].

mod config;
mod error;
mod health;
mod slot;

pub use config::{FilterConfig, MIN_STEP_BUDGET, Recompute};
pub use error::{FrameError, Receipt};
pub use health::{Counters, Health};

use crate::dims::{ModelDims, Vector, check_dims};
use crate::model::{Latent, Model, StepKey};
use health::bump;
use slot::Slot;

/// The delay-aware belief filter over model `M`, with at most `D` ticks of delay and `K`
/// particles.
///
/// ```
/// use filter_core::{writer, DelayFilter, Dims, FilterConfig, Model, Receipt};
/// filter_core::model_dims! {
///     /// Tiny.
///     pub struct Tiny { obs: 2, act: 1, deter: 4, groups: 2, classes: 3, hidden: 4 }
/// }
/// let mut buf = [0u8; 4096];
/// let n = writer::write_random_blob(&mut buf, Dims::of::<Tiny>(), 1, false, "doc").unwrap();
/// let model = Model::<Tiny>::from_blob(&buf[..n]).unwrap();
/// let mut filter = DelayFilter::<Tiny, 3, 1>::new(&model, FilterConfig::default());
/// // Tick 0: nothing arrives yet.
/// let _ = filter.belief();
/// filter.advance(&[0.5]).unwrap();
/// // Tick 1: the frames of ticks 1 and 0 arrive, out of order.
/// assert_eq!(filter.receive(1, &[0.1, 0.2]), Ok(Receipt::Accepted));
/// assert_eq!(filter.receive(0, &[0.0, 0.1]), Ok(Receipt::Accepted));
/// assert_eq!(filter.receive(0, &[0.0, 0.1]), Ok(Receipt::Duplicate));
/// let action = model.act(&filter.features(), filter_core::ActionMode::Mean, filter.now());
/// filter.advance(&action).unwrap();
/// assert_eq!(filter.counters().received, 2);
/// ```
pub struct DelayFilter<'m, M: ModelDims, const D: usize, const K: usize> {
    model: &'m Model<'m, M>,
    config: FilterConfig,
    now: u64,
    kappa: u64,
    /// Ticks `>= fresh_until` need recomputing before their cached belief is valid.
    fresh_until: u64,
    checkpoint: [Latent<M>; K],
    head: Slot<M, K>,
    ring: [Slot<M, K>; D],
    counters: Counters,
    /// The belief handed out for tick `published_tick`, exact given the frames received by
    /// tick `horizon`.
    published: [Latent<M>; K],
    published_tick: u64,
    horizon: u64,
    /// A catch-up pass runs: its cursor is `fresh_until`, its target every frame received
    /// before it started (through tick `pass_horizon`).
    catching_up: bool,
    pass_horizon: u64,
    /// Earliest tick with a pending frame (`NONE`: none).
    pending_from: u64,
    steps_this_tick: u32,
    /// Surprise of the newest fused frame and its tick (`NONE`: none yet).
    surprise: f32,
    surprise_tick: u64,
}

/// "No tick" in the tick-valued fields.
const NONE: u64 = u64::MAX;

/// Bytes of filter state for model `M`, window `D` and `K` particles, by the documented
/// formula (checked against `size_of` in the tests):
///
/// ```text
/// slot  = 4 * (ACT + OBS + K * (DETER + S*C)) + 4      (two bools padded to a word)
/// state = (D + 1) * slot + 2 * 4 * K * (DETER + S*C) + FIXED   (checkpoint, published)
/// FIXED = P + 24 (config) + 64 (eight u64 ticks) + 40 (counters) + 4 (steps this tick)
///         + 4 (surprise) + 1 (catching_up); the total is rounded up to 8 (u64's alignment).
///         P is the pointer size: 8 on x86-64, 4 on Cortex-M.
/// ```
pub const fn state_bytes<M: ModelDims, const D: usize, const K: usize>() -> usize {
    let latent = <M::Deter as Vector>::LEN + <M::Stoch as Vector>::LEN;
    let slot = 4 * (<M::Act as Vector>::LEN + <M::Obs as Vector>::LEN + K * latent) + 4;
    let fixed = core::mem::size_of::<usize>() + 24 + 64 + 40 + 4 + 4 + 1;
    ((D + 1) * slot + 2 * 4 * K * latent + fixed).next_multiple_of(8)
}

fn first_non_finite(v: &[f32]) -> Option<usize> {
    v.iter().position(|x| !x.is_finite())
}

impl<'m, M: ModelDims, const D: usize, const K: usize> DelayFilter<'m, M, D, K> {
    /// A filter at tick 0 with nothing received.
    pub fn new(model: &'m Model<'m, M>, config: FilterConfig) -> Self {
        const {
            check_dims::<M>();
            assert!(K >= 1, "need at least one particle");
            assert!(K <= u32::MAX as usize, "too many particles");
        };
        DelayFilter {
            model,
            config,
            now: 0,
            kappa: 0,
            fresh_until: 0,
            checkpoint: [Latent::ZERO; K],
            head: Slot::EMPTY,
            ring: [Slot::EMPTY; D],
            counters: Counters::default(),
            published: [Latent::ZERO; K],
            published_tick: NONE,
            horizon: 0,
            catching_up: false,
            pass_horizon: 0,
            pending_from: NONE,
            steps_this_tick: 0,
            surprise: 0.0,
            surprise_tick: NONE,
        }
    }

    /// Starts a new episode: tick 0, nothing received, counters cleared.
    pub fn reset(&mut self) {
        *self = DelayFilter::new(self.model, self.config);
    }

    /// The current tick `t`.
    pub fn now(&self) -> u64 {
        self.now
    }

    /// `kappa`: the oldest tick whose frame has neither arrived nor been declared lost
    /// (`now + 1` when everything up to now has arrived).
    pub fn kappa(&self) -> u64 {
        // The field is the checkpoint's tick + 1, folded forward lazily in `update`; frames
        // received since then may already have moved the true kappa.
        let mut k = self.kappa;
        while k <= self.now && self.slot(k).is_some_and(|s| s.received) {
            k += 1;
        }
        k
    }

    /// Event counters since the last reset.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The filter settings.
    pub fn config(&self) -> FilterConfig {
        self.config
    }

    /// The oldest tick whose frame is still accepted now.
    pub fn oldest_usable(&self) -> u64 {
        self.now.saturating_sub(D as u64)
    }

    fn slot(&self, tau: u64) -> Option<&Slot<M, K>> {
        if tau == self.now {
            Some(&self.head)
        } else if tau < self.now {
            let i = tau.checked_rem(D as u64)? as usize;
            self.ring.get(i)
        } else {
            None
        }
    }

    fn slot_mut(&mut self, tau: u64) -> Option<&mut Slot<M, K>> {
        if tau == self.now {
            Some(&mut self.head)
        } else if tau < self.now {
            let i = tau.checked_rem(D as u64)? as usize;
            self.ring.get_mut(i)
        } else {
            None
        }
    }

    /// Hands in the frame emitted at tick `tick`. Frames may come in any order and any
    /// number per tick; see [`FrameError`] for what is refused.
    pub fn receive(&mut self, tick: u64, obs: &[f32]) -> Result<Receipt, FrameError> {
        if obs.len() != <M::Obs as Vector>::LEN {
            bump(&mut self.counters.rejected_length, 1);
            return Err(FrameError::WrongLength {
                expected: <M::Obs as Vector>::LEN,
                found: obs.len(),
            });
        }
        if let Some(index) = first_non_finite(obs) {
            bump(&mut self.counters.rejected_non_finite, 1);
            return Err(FrameError::NonFinite { index });
        }
        if tick > self.now {
            bump(&mut self.counters.rejected_future, 1);
            return Err(FrameError::Future { tick, now: self.now });
        }
        if tick.saturating_add(D as u64) < self.now {
            bump(&mut self.counters.rejected_late, 1);
            return Err(FrameError::TooLate { tick, oldest: self.oldest_usable() });
        }
        // Within the window, every tick before kappa has arrived (a tick is declared lost
        // only once it leaves the window), so an older frame is a duplicate.
        if tick < self.kappa {
            bump(&mut self.counters.duplicate, 1);
            return Ok(Receipt::Duplicate);
        }
        let catching_up = self.catching_up;
        let Some(slot) = self.slot_mut(tick) else {
            // Unreachable with the checks above; refuse rather than panic.
            bump(&mut self.counters.rejected_late, 1);
            return Err(FrameError::TooLate { tick, oldest: self.oldest_usable() });
        };
        if slot.received {
            bump(&mut self.counters.duplicate, 1);
            return Ok(Receipt::Duplicate);
        }
        slot.obs.as_mut_slice().copy_from_slice(obs);
        slot.received = true;
        if catching_up {
            // Not part of the running pass's target: the next pass fuses it.
            slot.pending = true;
            self.pending_from = self.pending_from.min(tick);
        } else {
            self.fresh_until = self.fresh_until.min(tick);
        }
        bump(&mut self.counters.received, 1);
        Ok(Receipt::Accepted)
    }

    /// The tick budget in steps (`u32::MAX`: unlimited).
    fn budget(&self) -> u32 {
        match (self.config.recompute, self.config.max_steps_per_tick) {
            (Recompute::Incremental, Some(b)) => b.max(MIN_STEP_BUDGET),
            _ => u32::MAX,
        }
    }

    fn budget_left(&self) -> u64 {
        self.budget().saturating_sub(self.steps_this_tick) as u64
    }

    /// Recomputes ticks `from ..= to` (all `>= kappa`, the ticks before `from` cached) for
    /// the current target: frames that are received and not pending.
    fn run(&mut self, from: u64, to: u64) {
        if from > to {
            return;
        }
        let mut prev = if from == self.kappa {
            self.checkpoint
        } else {
            self.slot(from - 1).map_or(self.checkpoint, |s| s.latent)
        };
        let (model, config) = (self.model, self.config);
        // The surprise belongs to the newest fused frame: at most one extra prior head a run.
        let mut surprise_at = NONE;
        if config.surprise {
            let mut tau = to;
            while tau >= from {
                if self.slot(tau).is_some_and(|s| s.received && !s.pending) {
                    if self.surprise_tick == NONE || tau >= self.surprise_tick {
                        surprise_at = tau;
                    }
                    break;
                }
                if tau == 0 {
                    break;
                }
                tau -= 1;
            }
        }
        let mut posterior = 0u32;
        let mut tau = from;
        while tau <= to {
            let newer = tau == surprise_at;
            let Some(slot) = self.slot_mut(tau) else {
                break;
            };
            let obs = (slot.received && !slot.pending).then_some(&slot.obs);
            let mut next = prev;
            let mut kl = 0.0f32;
            for (k, (n, p)) in next.iter_mut().zip(prev.iter()).enumerate() {
                let key = StepKey { seed: config.seed, tick: tau, particle: k as u32 };
                *n = match obs {
                    Some(o) if newer => {
                        let (latent, surprise) =
                            model.step_with_surprise(p, &slot.action, o, config.sampling, key);
                        kl += surprise;
                        latent
                    }
                    _ => model.step(p, &slot.action, obs, config.sampling, key),
                };
            }
            if obs.is_some() {
                posterior = posterior.saturating_add(K as u32);
                if newer {
                    self.surprise = kl / K as f32;
                    self.surprise_tick = tau;
                }
            }
            if let Some(slot) = self.slot_mut(tau) {
                slot.latent = next;
            }
            prev = next;
            tau += 1;
        }
        let steps = to + 1 - from;
        self.steps_this_tick =
            self.steps_this_tick.saturating_add(u32::try_from(steps).unwrap_or(u32::MAX));
        let evaluated = steps.saturating_mul(K as u64);
        bump(&mut self.counters.ticks_recomputed, u32::try_from(evaluated).unwrap_or(u32::MAX));
        bump(&mut self.counters.posterior_steps, posterior);
    }

    /// Publishes the head slot's belief (exact given the frames received by `horizon`).
    fn publish_head(&mut self, horizon: u64) {
        self.published = self.head.latent;
        self.published_tick = self.now;
        self.horizon = horizon;
    }

    /// Carries the published belief forward to `now` with prior steps (no frame of a tick
    /// after `horizon`'s can have been received by `horizon`).
    fn carry_published(&mut self) {
        let (model, config) = (self.model, self.config);
        let action = self.head.action;
        if self.published_tick == self.now.wrapping_sub(1) {
            for (k, p) in self.published.iter_mut().enumerate() {
                let key = StepKey { seed: config.seed, tick: self.now, particle: k as u32 };
                *p = model.step(p, &action, None, config.sampling, key);
            }
            self.published_tick = self.now;
            self.steps_this_tick = self.steps_this_tick.saturating_add(1);
            let evaluated = u32::try_from(K).unwrap_or(u32::MAX);
            bump(&mut self.counters.ticks_recomputed, evaluated);
        }
    }

    /// Brings the beliefs up to date through `now` within the tick's budget, publishes the
    /// newest exact one, and folds final ticks into the checkpoint.
    fn update(&mut self) {
        if !self.catching_up && self.fresh_until <= self.now {
            let start = match self.config.recompute {
                Recompute::Incremental => self.fresh_until.max(self.kappa),
                Recompute::FromCheckpoint => self.kappa,
            };
            let work = self.now + 1 - start;
            if work <= self.budget_left() {
                self.run(start, self.now);
                self.fresh_until = self.now + 1;
                self.publish_head(self.now);
            } else if self.budget_left() > u64::from(self.published_tick != self.now) {
                // Too much for this tick: a catch-up pass over everything received so far
                // (started only if this tick leaves it a step after any carry-forward, so a
                // running pass always gains on the window's edge).
                self.catching_up = true;
                self.pass_horizon = self.now;
                self.fresh_until = start;
            }
            // Else this tick's budget is spent on work already published for `now`; the
            // change waits for the next tick.
        }
        if self.catching_up {
            let remaining = self.now + 1 - self.fresh_until;
            if remaining <= self.budget_left() {
                self.run(self.fresh_until, self.now);
                self.fresh_until = self.now + 1;
                self.publish_head(self.pass_horizon);
                self.finish_pass();
            } else {
                self.carry_published();
                let steps = self.budget_left().min(remaining);
                if steps > 0 {
                    let from = self.fresh_until;
                    self.run(from, from + steps - 1);
                    self.fresh_until = from + steps;
                }
            }
        }
        if self.published_tick != self.now {
            // A new tick whose work cannot start this tick (no budget left for it).
            self.carry_published();
        }
        self.fold_received();
    }

    /// Ends a catch-up pass: its pending frames become ordinary, due from the earliest.
    fn finish_pass(&mut self) {
        self.catching_up = false;
        if self.pending_from != NONE {
            let mut tau = self.pending_from;
            while tau <= self.now {
                if let Some(s) = self.slot_mut(tau) {
                    s.pending = false;
                }
                tau += 1;
            }
            self.fresh_until = self.fresh_until.min(self.pending_from);
            self.pending_from = NONE;
        }
    }

    /// Moves the checkpoint over every leading tick whose frame is fused and final.
    fn fold_received(&mut self) {
        while self.kappa <= self.now && self.kappa < self.fresh_until {
            match self.slot(self.kappa) {
                Some(s) if s.received && !s.pending => {
                    self.checkpoint = s.latent;
                    self.kappa += 1;
                }
                _ => break,
            }
        }
    }

    /// The belief at the current tick: `K` particles `(h, z)`.
    pub fn belief(&mut self) -> &[Latent<M>; K] {
        self.update();
        &self.published
    }

    /// Belief features `[h, z]` at the current tick, averaged over particles (the actor's
    /// input).
    pub fn features(&mut self) -> M::Feat {
        self.update();
        self.model.features(&self.published)
    }

    /// This tick's health figures (see [`Health`]); computes nothing.
    pub fn health(&self) -> Health {
        let oldest = self.now.saturating_sub(D as u64);
        let mut missing = 0u32;
        let mut tau = oldest;
        while tau <= self.now {
            // Every tick of the window has its slot (lost and dropped ones unreceived).
            if !self.slot(tau).is_some_and(|s| s.received) {
                missing += 1;
            }
            tau += 1;
        }
        let has_surprise = self.surprise_tick != NONE;
        Health {
            staleness: self.now.saturating_sub(self.kappa()),
            missing_in_window: missing,
            lost: self.counters.lost,
            budget_dropped: self.counters.budget_dropped,
            steps_this_tick: self.steps_this_tick,
            lag: self.now.saturating_sub(self.horizon),
            catching_up: self.catching_up,
            surprise: has_surprise.then_some(self.surprise),
            surprise_tick: has_surprise.then_some(self.surprise_tick),
        }
    }

    /// Closes tick `t` with the action `a_t` that was applied, and moves to tick `t + 1`.
    /// Ticks whose frame can no longer arrive are declared lost.
    pub fn advance(&mut self, action: &[f32]) -> Result<(), FrameError> {
        if action.len() != <M::Act as Vector>::LEN {
            bump(&mut self.counters.rejected_length, 1);
            return Err(FrameError::WrongLength {
                expected: <M::Act as Vector>::LEN,
                found: action.len(),
            });
        }
        if let Some(index) = first_non_finite(action) {
            bump(&mut self.counters.rejected_non_finite, 1);
            return Err(FrameError::NonFinite { index });
        }
        // `now` stays below u64::MAX, so `now + 1` (used for kappa and the cache) cannot overflow.
        let next =
            self.now.checked_add(1).filter(|n| *n < u64::MAX).ok_or(FrameError::TickOverflow)?;
        self.update();
        // A tick tau is still receivable during tick now+1 only if tau + D >= now + 1.
        while self.kappa <= self.now && self.kappa.saturating_add(D as u64) <= self.now {
            // fold_received stopped here: the frame is missing, pending behind a catch-up
            // pass, or arrived after this tick's budget was spent. Its cached belief follows
            // from the checkpoint (a running pass's cursor is always past the window edge),
            // so it becomes the checkpoint as it is.
            let tau = self.kappa;
            let stale = tau >= self.fresh_until;
            let mut dropped = false;
            if let Some(s) = self.slot_mut(tau) {
                if s.received && (s.pending || stale) {
                    // Accepted, never fused, and now out of the window: dropped.
                    s.received = false;
                    s.pending = false;
                    dropped = true;
                }
                self.checkpoint = s.latent;
            }
            if dropped {
                bump(&mut self.counters.budget_dropped, 1);
                if stale {
                    // Later ticks follow this one but may lack frames received since.
                    self.fresh_until = tau + 1;
                }
                if self.pending_from == tau {
                    self.pending_from = self.first_pending(tau + 1);
                }
            } else {
                bump(&mut self.counters.lost, 1);
            }
            self.kappa += 1;
            self.fold_received();
        }
        // Tick `now` moves from the head into the ring (the slot it takes held tick
        // `now - D`, which has just left the window).
        if let Some(i) = self.now.checked_rem(D as u64)
            && let Some(r) = self.ring.get_mut(i as usize)
        {
            *r = self.head;
        }
        self.now = next;
        let mut head: Slot<M, K> = Slot::EMPTY;
        head.action.as_mut_slice().copy_from_slice(action);
        head.latent = self.head.latent;
        self.head = head;
        self.steps_this_tick = 0;
        Ok(())
    }

    /// The earliest tick `>= from` with a pending frame, or `NONE`.
    fn first_pending(&self, from: u64) -> u64 {
        let mut tau = from;
        while tau <= self.now {
            if self.slot(tau).is_some_and(|s| s.pending) {
                return tau;
            }
            tau += 1;
        }
        NONE
    }
}
