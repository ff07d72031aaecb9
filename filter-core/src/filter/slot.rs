//! A slot of the filter's window: a tick's action, frame, flags and cached belief. The
//! window is `D` such slots in a ring (indexed by `tau % D`) plus the head slot.

use crate::dims::{ModelDims, Vector};
use crate::model::Latent;

/// One tick of the window: its input and its cached belief.
pub(super) struct Slot<M: ModelDims, const K: usize> {
    /// `a_{tau-1}`, the action that led into this tick.
    pub(super) action: M::Act,
    /// `o_tau`, valid when `received`.
    pub(super) obs: M::Obs,
    pub(super) received: bool,
    /// Received while a catch-up pass runs: not part of that pass's target.
    pub(super) pending: bool,
    /// Cached belief at `tau` (valid for ticks before `fresh_until`).
    pub(super) latent: [Latent<M>; K],
}

impl<M: ModelDims, const K: usize> Clone for Slot<M, K> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M: ModelDims, const K: usize> Copy for Slot<M, K> {}

impl<M: ModelDims, const K: usize> Slot<M, K> {
    pub(super) const EMPTY: Self = Slot {
        action: M::Act::ZERO,
        obs: M::Obs::ZERO,
        received: false,
        pending: false,
        latent: [Latent::ZERO; K],
    };
}
