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
//! # Memory
//! `size_of::<DelayFilter<M, D, K>>()` is fixed at compile time; see [`state_bytes`].

use crate::dims::{ModelDims, Vector, check_dims};
use crate::model::{Latent, Model, Sampling, StepKey};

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
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig { seed: 0, sampling: Sampling::Sample, recompute: Recompute::Incremental }
    }
}

/// Why a frame or an action was refused. A refused input leaves the belief state unchanged
/// (only the rejection counters move).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum FrameError {
    /// The frame's tick is older than `now - D`, or it was declared lost: it can never be
    /// used.
    TooLate {
        /// The frame's emission tick.
        tick: u64,
        /// The oldest tick still accepted.
        oldest: u64,
    },
    /// The frame's tick is after the current tick.
    Future {
        /// The frame's emission tick.
        tick: u64,
        /// The current tick.
        now: u64,
    },
    /// The vector has the wrong number of elements.
    WrongLength {
        /// Expected elements.
        expected: usize,
        /// Given elements.
        found: usize,
    },
    /// An element is NaN or infinite.
    NonFinite {
        /// Index of the first bad element.
        index: usize,
    },
    /// The tick counter would overflow (after 2^64 ticks).
    TickOverflow,
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            FrameError::TooLate { tick, oldest } => {
                write!(f, "frame of tick {tick} is too late (oldest usable tick is {oldest})")
            }
            FrameError::Future { tick, now } => {
                write!(f, "frame of tick {tick} is from the future (now is tick {now})")
            }
            FrameError::WrongLength { expected, found } => {
                write!(f, "vector has {found} elements, expected {expected}")
            }
            FrameError::NonFinite { index } => write!(f, "element {index} is NaN or infinite"),
            FrameError::TickOverflow => write!(f, "tick counter overflow"),
        }
    }
}

impl core::error::Error for FrameError {}

/// What happened to an accepted frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Receipt {
    /// First copy of this tick's frame: it will be used.
    Accepted,
    /// This tick's frame had already arrived: ignored (the first copy wins).
    Duplicate,
}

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
}

fn bump(c: &mut u32, by: u32) {
    *c = c.saturating_add(by);
}

struct Slot<M: ModelDims, const K: usize> {
    /// `a_{tau-1}`, the action that led into this tick.
    action: M::Act,
    /// `o_tau`, valid when `received`.
    obs: M::Obs,
    received: bool,
    /// Cached belief at `tau` (valid for ticks before `fresh_until`).
    latent: [Latent<M>; K],
}

impl<M: ModelDims, const K: usize> Clone for Slot<M, K> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M: ModelDims, const K: usize> Copy for Slot<M, K> {}

impl<M: ModelDims, const K: usize> Slot<M, K> {
    const EMPTY: Self = Slot {
        action: M::Act::ZERO,
        obs: M::Obs::ZERO,
        received: false,
        latent: [Latent::ZERO; K],
    };
}

/// The delay-aware belief filter over model `M`, with at most `D` ticks of delay and `K`
/// particles.
///
/// ```
/// use filter_core::{blob, DelayFilter, Dims, FilterConfig, Model, Receipt};
/// filter_core::model_dims! {
///     /// Tiny.
///     pub struct Tiny { obs: 2, act: 1, deter: 4, groups: 2, classes: 3, hidden: 4 }
/// }
/// let mut buf = [0u8; 4096];
/// let n = blob::write_random_blob(&mut buf, Dims::of::<Tiny>(), 1, false, "doc").unwrap();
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
}

/// Bytes of filter state for model `M`, window `D` and `K` particles, by the documented
/// formula (checked against `size_of` in the tests):
///
/// ```text
/// slot  = 4 * (ACT + OBS + K * (DETER + S*C)) + 4      (bool padded to a word)
/// state = (D + 1) * slot + 4 * K * (DETER + S*C) + FIXED
/// FIXED = P + 16 (config: seed and two one-byte enums) + 24 (now, kappa, fresh_until)
///         + 36 (counters); the total is rounded up to 8 (the alignment of u64).
///         P is the pointer size: 8 on x86-64, 4 on Cortex-M.
/// ```
pub const fn state_bytes<M: ModelDims, const D: usize, const K: usize>() -> usize {
    let latent = <M::Deter as Vector>::LEN + <M::Stoch as Vector>::LEN;
    let slot = 4 * (<M::Act as Vector>::LEN + <M::Obs as Vector>::LEN + K * latent) + 4;
    let fixed = core::mem::size_of::<usize>() + 16 + 24 + 36;
    ((D + 1) * slot + 4 * K * latent + fixed).next_multiple_of(8)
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
        }
    }

    /// Starts a new episode: tick 0, nothing received, counters cleared.
    pub fn reset(&mut self) {
        self.now = 0;
        self.kappa = 0;
        self.fresh_until = 0;
        self.checkpoint = [Latent::ZERO; K];
        self.head = Slot::EMPTY;
        self.ring = [Slot::EMPTY; D];
        self.counters = Counters::default();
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
        self.fresh_until = self.fresh_until.min(tick);
        bump(&mut self.counters.received, 1);
        Ok(Receipt::Accepted)
    }

    /// Brings the cached beliefs up to date through `now` and folds final ticks into the
    /// checkpoint.
    fn update(&mut self) {
        if self.fresh_until > self.now {
            // Nothing changed since the last update (both policies compute once per tick).
            self.fold_received();
            return;
        }
        let start = match self.config.recompute {
            Recompute::Incremental => self.fresh_until.max(self.kappa),
            Recompute::FromCheckpoint => self.kappa,
        };
        if start <= self.now {
            let mut prev = if start == self.kappa {
                self.checkpoint
            } else {
                self.slot(start - 1).map_or(self.checkpoint, |s| s.latent)
            };
            let (model, config) = (self.model, self.config);
            let mut posterior = 0u32;
            let mut tau = start;
            while tau <= self.now {
                let Some(slot) = self.slot_mut(tau) else {
                    break;
                };
                let obs = slot.received.then_some(&slot.obs);
                if obs.is_some() {
                    posterior = posterior.saturating_add(K as u32);
                }
                let mut next = prev;
                for (k, (n, p)) in next.iter_mut().zip(prev.iter()).enumerate() {
                    let key = StepKey { seed: config.seed, tick: tau, particle: k as u32 };
                    *n = model.step(p, &slot.action, obs, config.sampling, key);
                }
                slot.latent = next;
                prev = next;
                tau += 1;
            }
            let steps = (self.now + 1 - start).saturating_mul(K as u64);
            bump(&mut self.counters.ticks_recomputed, u32::try_from(steps).unwrap_or(u32::MAX));
            bump(&mut self.counters.posterior_steps, posterior);
        }
        self.fresh_until = self.now + 1;
        self.fold_received();
    }

    /// Moves the checkpoint over every leading tick whose frame has arrived.
    fn fold_received(&mut self) {
        while self.kappa <= self.now {
            match self.slot(self.kappa) {
                Some(s) if s.received => {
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
        &self.head.latent
    }

    /// Belief features `[h, z]` at the current tick, averaged over particles (the actor's
    /// input).
    pub fn features(&mut self) -> M::Feat {
        self.update();
        self.model.features(&self.head.latent)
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
            // Not received (fold_received stopped here): lost, keeps its prior belief.
            if let Some(s) = self.slot(self.kappa) {
                self.checkpoint = s.latent;
            }
            bump(&mut self.counters.lost, 1);
            self.kappa += 1;
            self.fold_received();
        }
        // Tick `now` moves from the head into the ring if it is still needed.
        if self.kappa <= self.now
            && let Some(i) = self.now.checked_rem(D as u64)
            && let Some(r) = self.ring.get_mut(i as usize)
        {
            *r = self.head;
        }
        self.now = next;
        let mut head: Slot<M, K> = Slot::EMPTY;
        head.action.as_mut_slice().copy_from_slice(action);
        head.latent = self.head.latent;
        self.head = head;
        Ok(())
    }
}
