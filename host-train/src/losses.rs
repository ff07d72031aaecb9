//! The world model's loss terms by name, their weights and the free nats: one home for what
//! both engines ([`crate::reference::learn`], the candle oracle, and [`crate::engine`], the tape that
//! trains) and the metrics files say about them. A new term is a field here, one line in
//! each engine, and a column in [`WorldLoss::COLUMNS`].

use serde::{Deserialize, Serialize};

/// Weight of the dynamics KL `KL[sg(q) || p]` (DreamerV3: 0.5).
pub const DYN_SCALE: f32 = 0.5;
/// Weight of the representation KL `KL[q || sg(p)]` (DreamerV3: 0.1).
pub const REP_SCALE: f32 = 0.1;
/// Free nats: each KL term is clipped from below at this value (its gradient is zero there).
pub const FREE_NATS: f32 = 1.0;

/// The world model's loss parts of one update (means over the batch). The KL parts are the
/// raw KLs, before the free-nats clip; the total is
/// `dec + rew + cont + DYN_SCALE max(FREE_NATS, dyn) + REP_SCALE max(FREE_NATS, rep)` per row.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f32; 5]", into = "[f32; 5]")]
pub struct WorldLoss {
    /// Decoder symlog squared error.
    pub dec: f32,
    /// Reward head two-hot cross-entropy.
    pub rew: f32,
    /// Continuation head binary cross-entropy.
    pub cont: f32,
    /// Dynamics KL (nats).
    pub dyn_kl: f32,
    /// Representation KL (nats).
    pub rep_kl: f32,
}

impl WorldLoss {
    /// Column names in metrics.csv, in [`WorldLoss::values`] order.
    pub const COLUMNS: [&'static str; 5] = ["wm_dec", "wm_rew", "wm_cont", "wm_dyn", "wm_rep"];

    /// The parts in [`WorldLoss::COLUMNS`] order.
    pub fn values(&self) -> [f32; 5] {
        [self.dec, self.rew, self.cont, self.dyn_kl, self.rep_kl]
    }
}

// Checkpoints and metrics.jsonl written before the parts had names hold them as an array in
// this order; the array stays their serialised form.
impl From<[f32; 5]> for WorldLoss {
    fn from(v: [f32; 5]) -> Self {
        WorldLoss { dec: v[0], rew: v[1], cont: v[2], dyn_kl: v[3], rep_kl: v[4] }
    }
}

impl From<WorldLoss> for [f32; 5] {
    fn from(w: WorldLoss) -> Self {
        w.values()
    }
}
