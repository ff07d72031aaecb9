//! The `stack` baseline's input: the last `W = D + 1` frames, zero-filled where a frame has
//! not arrived, each followed by its received flag.
//!
//! A stack model is an ordinary RSSM whose observation vector is the stack
//! ([`crate::blob::Input::Stack`] in its blob); it runs in a zero-window
//! [`DelayFilter`](crate::DelayFilter) that is handed [`FrameStack::stacked`] as the current
//! observation on every tick. Nothing is inferred about missing frames: that is the point of
//! the baseline.
//!
//! Layout of the stacked vector, slot `a` (age `a` ticks, `a = 0` the current tick) at
//! `a * (F + 1)`: the `F` elements of frame `now - a`, then `1.0` if it has arrived, else
//! `0.0` (and the frame zero). Advancing a tick moves every slot one age older and drops
//! the oldest, so a slot's contents never change once the frame is in.
//!
//! ```
//! filter_core::model_dims! {
//!     /// Frames of 2 values, 3 slots (D = 2): 3 * (2 + 1) = 9 inputs.
//!     pub struct Stacked { obs: 9, act: 1, deter: 4, groups: 2, classes: 3, hidden: 4 }
//! }
//! use filter_core::stack::FrameStack;
//! let mut stack = FrameStack::<Stacked, 3>::new();
//! stack.receive(0, &[1.0, 2.0]).unwrap();
//! stack.advance().unwrap(); // now tick 1; frame 1 is late
//! assert_eq!(stack.stacked(), &[0.0, 0.0, 0.0, 1.0, 2.0, 1.0, 0.0, 0.0, 0.0]);
//! stack.receive(1, &[3.0, 4.0]).unwrap();
//! assert_eq!(stack.stacked()[..3], [3.0, 4.0, 1.0]);
//! ```

use crate::blob::{Input, LoadError};
use crate::dims::{ModelDims, Vector};
use crate::filter::{FrameError, Receipt};
use crate::model::Model;

/// The stacked input of a model `M` over `W` slots (the window `D + 1`).
#[derive(Clone, Copy, Debug)]
pub struct FrameStack<M: ModelDims, const W: usize> {
    stacked: M::Obs,
    now: u64,
}

impl<M: ModelDims, const W: usize> Default for FrameStack<M, W> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M: ModelDims, const W: usize> FrameStack<M, W> {
    /// Elements per slot: a frame and its flag.
    const SLOT: usize = <M::Obs as Vector>::LEN / W;
    /// Frame length `F`.
    pub const FRAME_LEN: usize = Self::SLOT - 1;

    /// An empty stack at tick 0.
    pub const fn new() -> Self {
        const {
            assert!(W >= 1, "a stack needs at least one slot");
            assert!(
                <M::Obs as Vector>::LEN % W == 0 && <M::Obs as Vector>::LEN / W >= 2,
                "the model's Obs must be W slots of a frame plus a flag"
            );
        };
        FrameStack { stacked: M::Obs::ZERO, now: 0 }
    }

    /// Checks that `model`'s blob declares this stack ([`Input::Stack`] with window `W`).
    pub fn check(model: &Model<'_, M>) -> Result<(), LoadError> {
        let input = model.weights().input;
        if input == (Input::Stack { window: W as u32 }) {
            Ok(())
        } else {
            let window = match input {
                Input::Stack { window } => window,
                _ => 0,
            };
            Err(LoadError::DimMismatch { field: "stack window", expected: W as u32, found: window })
        }
    }

    /// Back to tick 0, nothing received.
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    /// The current tick.
    pub fn now(&self) -> u64 {
        self.now
    }

    /// The stacked vector for the current tick (the model's observation).
    pub fn stacked(&self) -> &M::Obs {
        &self.stacked
    }

    /// Whether the frame of tick `now - age` has arrived.
    pub fn received(&self, age: usize) -> bool {
        let flag = age.checked_mul(Self::SLOT).and_then(|i| i.checked_add(Self::FRAME_LEN));
        flag.and_then(|i| self.stacked.as_slice().get(i)).is_some_and(|f| *f != 0.0)
    }

    /// Age of the oldest frame within the window (and not before tick 0) that has not
    /// arrived.
    pub fn oldest_missing_age(&self) -> Option<usize> {
        let newest_valid = (W as u64 - 1).min(self.now) as usize;
        (0..=newest_valid).rev().find(|a| !self.received(*a))
    }

    /// Hands in the frame emitted at tick `tick`. Refused, leaving the stack unchanged:
    /// wrong length, NaN or infinite elements, a future tick, or one older than `W - 1`
    /// ticks. A second copy of a frame is ignored.
    pub fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        if frame.len() != Self::FRAME_LEN {
            return Err(FrameError::WrongLength { expected: Self::FRAME_LEN, found: frame.len() });
        }
        if let Some(index) = frame.iter().position(|v| !v.is_finite()) {
            return Err(FrameError::NonFinite { index });
        }
        if tick > self.now {
            return Err(FrameError::Future { tick, now: self.now });
        }
        let age = self.now - tick;
        let oldest = self.now.saturating_sub(W as u64 - 1);
        if age >= W as u64 {
            return Err(FrameError::TooLate { tick, oldest });
        }
        let at = age as usize * Self::SLOT;
        let Some(slot) = self.stacked.as_mut_slice().get_mut(at..at + Self::SLOT) else {
            // Unreachable: age < W.
            return Err(FrameError::TooLate { tick, oldest });
        };
        let (values, flag) = slot.split_at_mut(Self::FRAME_LEN);
        if flag.first().is_some_and(|f| *f != 0.0) {
            return Ok(Receipt::Duplicate);
        }
        values.copy_from_slice(frame);
        flag.fill(1.0);
        Ok(Receipt::Accepted)
    }

    /// Moves to the next tick: every slot ages by one, the oldest drops out, the current
    /// slot is empty.
    pub fn advance(&mut self) -> Result<(), FrameError> {
        self.now = self.now.checked_add(1).ok_or(FrameError::TickOverflow)?;
        let v = self.stacked.as_mut_slice();
        let len = v.len();
        v.copy_within(0..len - Self::SLOT, Self::SLOT);
        if let Some(first) = v.get_mut(..Self::SLOT) {
            first.fill(0.0);
        }
        Ok(())
    }
}
