//! The controllers the closed loop runs: frames in, an action out, one tick at a time.
//! - [`FrameController`]: the belief, memoryless and wait agents (frames into the delay
//!   filter; memoryless and wait act on the newest frame through a zero-window filter).
//! - [`StackController`]: the stack agent (the last D + 1 frames as one observation).

use crate::agent::Agent;
use filter_core::{
    ActionMode, DelayFilter, FrameError, FrameStack, Health, Model, ModelDims, Receipt, Vector,
};

/// What the closed loop needs from a controller: frames in, an action out, one tick at a
/// time.
pub(crate) trait Controller<M: ModelDims> {
    /// Back to tick 0.
    fn reset(&mut self);
    /// Hands in a frame that arrived (by the window's rules: the result says whether it is
    /// used).
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError>;
    /// The action for the current tick (`fresh`: a newer frame than any before arrived
    /// this tick) and the belief features it was computed from.
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, fresh: bool) -> (M::Act, M::Feat);
    /// Applies the action and moves to the next tick.
    fn advance(&mut self, action: &[f32]);
    /// Model steps evaluated so far.
    fn model_steps(&self) -> u32;
    /// The delay filter's health after `act` (none for a controller without one).
    fn health(&self) -> Option<Health>;
    /// After advancing from tick `t`: ticks between `t` and the oldest frame still missing
    /// within the window.
    fn kappa_lag(&self, t: u64) -> u64;
}

/// The belief, memoryless and wait agents: the frames go to the delay filter (window D); the
/// memoryless and wait agents act on the newest frame through a zero-window filter.
pub(crate) struct FrameController<'m, M: ModelDims, const D: usize> {
    pub(crate) filter: DelayFilter<'m, M, D, 1>,
    pub(crate) latest_filter: DelayFilter<'m, M, 0, 1>,
    pub(crate) latest: Option<(u64, M::Obs)>,
    pub(crate) agent: Agent,
}

impl<M: ModelDims, const D: usize> Controller<M> for FrameController<'_, M, D> {
    fn reset(&mut self) {
        self.filter.reset();
        self.latest_filter.reset();
        self.latest = None;
    }
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        if self.latest.as_ref().is_none_or(|(lt, _)| tick > *lt)
            && frame.len() == <M::Obs as Vector>::LEN
        {
            let mut o = M::Obs::ZERO;
            o.as_mut_slice().copy_from_slice(frame);
            self.latest = Some((tick, o));
        }
        self.filter.receive(tick, frame)
    }
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, fresh: bool) -> (M::Act, M::Feat) {
        let t = self.filter.now();
        let features = self.filter.features();
        let action = match self.agent {
            Agent::Memoryless | Agent::Wait => {
                if let Some((_, o)) = &self.latest {
                    let _ = self.latest_filter.receive(self.latest_filter.now(), o.as_slice());
                }
                let f = self.latest_filter.features();
                if self.agent == Agent::Wait && !fresh {
                    M::Act::ZERO
                } else {
                    model.act(&f, ActionMode::Mean, t)
                }
            }
            _ => model.act(&features, mode, t),
        };
        (action, features)
    }
    fn advance(&mut self, action: &[f32]) {
        let _ = self.filter.advance(action);
        let _ = self.latest_filter.advance(action);
    }
    fn model_steps(&self) -> u32 {
        self.filter.counters().ticks_recomputed
    }
    fn health(&self) -> Option<Health> {
        Some(self.filter.health())
    }
    fn kappa_lag(&self, t: u64) -> u64 {
        t.saturating_sub(self.filter.kappa().min(t))
    }
}

/// The stack agent: the last D + 1 frames, zero-filled, with received flags, as the current
/// observation of a zero-window filter.
pub(crate) struct StackController<'m, M: ModelDims, const W: usize> {
    pub(crate) stack: FrameStack<M, W>,
    pub(crate) filter: DelayFilter<'m, M, 0, 1>,
    /// The lag at the last action.
    pub(crate) lag: u64,
}

impl<M: ModelDims, const W: usize> Controller<M> for StackController<'_, M, W> {
    fn reset(&mut self) {
        self.stack.reset();
        self.filter.reset();
    }
    fn receive(&mut self, tick: u64, frame: &[f32]) -> Result<Receipt, FrameError> {
        self.stack.receive(tick, frame)
    }
    fn act(&mut self, model: &Model<'_, M>, mode: ActionMode, _fresh: bool) -> (M::Act, M::Feat) {
        self.lag = self.stack.oldest_missing_age().unwrap_or(0) as u64;
        let _ = self.filter.receive(self.filter.now(), self.stack.stacked().as_slice());
        let features = self.filter.features();
        (model.act(&features, mode, self.filter.now()), features)
    }
    fn advance(&mut self, action: &[f32]) {
        let _ = self.filter.advance(action);
        let _ = self.stack.advance();
    }
    fn model_steps(&self) -> u32 {
        self.filter.counters().ticks_recomputed
    }
    fn health(&self) -> Option<Health> {
        None
    }
    fn kappa_lag(&self, _t: u64) -> u64 {
        self.lag
    }
}
