//! What both engines compute alike (the tape engine the trainer runs, [`crate::engine`], and
//! the candle oracle, [`crate::reference`]), in plain values: the imagination settings and the
//! actor-critic state kept across updates, the two-hot bins, straight-through uniforms,
//! lambda-returns of replayed sequences, continuation weights, the action rescale and the
//! return scale; and the slow critic's update.

use crate::model::{BINS, HostModel};
use crate::replay::Batch;
use candle_core::{Result, Tensor};
use firmware_sim::rng::SimRng;

/// Two-hot bins in symlog space.
pub fn bins() -> Vec<f32> {
    (0..BINS).map(|i| -20.0 + 40.0 * i as f32 / (BINS - 1) as f32).collect()
}

fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

/// Two-hot encoding of `symlog(values)`, row-major `[N, BINS]`.
pub fn two_hot_values(values: &[f32]) -> Vec<f32> {
    let b = bins();
    let mut out = vec![0f32; values.len() * BINS];
    for (i, v) in values.iter().enumerate() {
        let y = symlog(*v).clamp(b[0], b[BINS - 1]);
        let k = b.iter().rposition(|x| *x <= y).unwrap_or(0).min(BINS - 2);
        let w = ((y - b[k]) / (b[k + 1] - b[k])).clamp(0.0, 1.0);
        out[i * BINS + k] = 1.0 - w;
        out[i * BINS + k + 1] = w;
    }
    out
}

/// Uniform draws `[rows][groups]` for straight-through sampling.
pub fn uniforms(rng: &mut SimRng, rows: usize, groups: usize) -> Vec<Vec<f32>> {
    (0..rows).map(|_| (0..groups).map(|_| rng.uniform() as f32).collect()).collect()
}

/// Imagination settings.
#[derive(Clone, Copy, Debug)]
pub struct ImagConfig {
    /// Horizon (DreamerV3: 15).
    pub horizon: usize,
    /// Discount (0.997).
    pub gamma: f64,
    /// Lambda (0.95).
    pub lambda: f64,
    /// Entropy bonus (3e-4).
    pub entropy: f64,
    /// Imagination starts drawn from the replayed beliefs (by the caller, [`crate::replay::pick_rows`];
    /// [`crate::engine::actor_critic`] imagines from every start it is given).
    pub starts: usize,
    /// Actor gradient: through the imagined dynamics (reparameterised actions,
    /// straight-through latents) instead of REINFORCE.
    pub backprop: bool,
    /// The returns bootstrap from the critic being trained (held constant), as DreamerV3;
    /// otherwise from the slow critic.
    pub fast_targets: bool,
    /// Weight of the critic's regulariser towards the slow critic: the critic's two-hot
    /// cross-entropy on the slow critic's values (DreamerV3's `slowreg`, 1.0); 0 turns it off.
    pub slowreg: f64,
    /// Backprop actor objective `(R - V) / S` with the critic's value `V` of each imagined
    /// state as baseline (DreamerV3 2023), instead of `R / S`.
    pub actor_baseline: bool,
    /// Backprop actions `a / sg(max(1, |a|))` (DreamerV3): the clamp's values with a gradient
    /// that still flows for saturated actions; otherwise a clamp, whose gradient is zero there.
    pub action_rescale: bool,
    /// Imagination weights `prod (gamma c)`, with the discount (DreamerV3), instead of
    /// `prod c`.
    pub discount_weights: bool,
    /// Weight of the replay critic loss (today's DreamerV3 `repval`, 0.3): the critic's
    /// two-hot cross-entropy on lambda-returns of the replayed rewards at the posterior
    /// states, bootstrapped by the target critic ([`replay_returns`]); 0 turns it off.
    pub repval: f64,
}

impl Default for ImagConfig {
    /// The trainer's settings before the DreamerV3 critic and actor options existed.
    fn default() -> Self {
        ImagConfig {
            horizon: 15,
            gamma: 0.997,
            lambda: 0.95,
            entropy: 3e-4,
            starts: 256,
            backprop: false,
            fast_targets: false,
            slowreg: 0.0,
            actor_baseline: false,
            action_rescale: false,
            discount_weights: false,
            repval: 0.0,
        }
    }
}

impl ImagConfig {
    /// The per-step factor of the imagination weights besides the continuation.
    pub fn weight_discount(&self) -> f32 {
        if self.discount_weights { self.gamma as f32 } else { 1.0 }
    }
}

/// Lambda-returns of replayed sequences and their weights, time-major (row `t * b + i`), from
/// the target critic's values `values` at the posterior states of the same rows:
/// `R_t = r_{t+1} + gamma c_{t+1} ((1 - lambda) V_{t+1} + lambda R_{t+1})`, where `r` and
/// `c` are the replayed reward and continuation of arriving at `t + 1`. A sequence's last row,
/// and a row whose successor starts a new episode, have no successor in the window: their
/// return is their value and their weight 0; every other row weighs 1.
pub fn replay_returns(
    values: &[f32],
    batch: &Batch,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let (b, len) = (batch.b, batch.len);
    let (mut ret, mut w) = (vec![0f32; b * len], vec![0f32; b * len]);
    for i in 0..b {
        let last = (len - 1) * b + i;
        ret[last] = values[last];
        for t in (0..len - 1).rev() {
            let (row, next) = (t * b + i, (t + 1) * b + i);
            let arrive = &batch.steps[i * len + t + 1];
            if arrive.is_first {
                ret[row] = values[row];
                continue;
            }
            let c = if arrive.is_terminal { 0.0 } else { 1.0 };
            let boot = (1.0 - lambda) * values[next] as f64 + lambda * ret[next] as f64;
            ret[row] = (arrive.prev_reward as f64 + gamma * c * boot) as f32;
            w[row] = 1.0;
        }
    }
    (ret, w)
}

/// `1 / max(1, |a|)` of each action: multiplied in as a constant it gives the clamp's value
/// and passes the gradient, scaled, for saturated actions.
pub fn rescale_factors(a: &[f32]) -> Vec<f32> {
    a.iter().map(|v| 1.0 / v.abs().max(1.0)).collect()
}

/// The weights of imagined step `k` as plain values, row `k * n + i`: the product of
/// `discount * c` over the steps before (`discount` 1 gives the continuations alone).
pub fn continuation_weight_values(conts: &[f32], h: usize, n: usize, discount: f32) -> Vec<f32> {
    let mut w = vec![0f32; h * n];
    for i in 0..n {
        let mut acc = 1.0f32;
        for k in 0..h {
            w[k * n + i] = acc;
            acc *= discount * conts[k * n + i];
        }
    }
    w
}

/// Updates the EMA of the returns' 5th-95th percentile range and returns the scale
/// (at least 1) that normalises them.
pub fn update_return_scale(ac: &mut AcState, returns: &[f32]) -> f64 {
    let mut sorted = returns.to_vec();
    let range = (percentile(&mut sorted, 0.95) - percentile(&mut sorted, 0.05)) as f64;
    ac.range_ema = 0.99 * ac.range_ema + 0.01 * range;
    ac.range_ema.max(1.0)
}

/// Actor-critic state kept across updates: the slow critic and the return scale.
pub struct AcState {
    /// Slow (EMA) critic parameters.
    pub slow: Vec<Tensor>,
    /// EMA of the returns' 5th-95th percentile range.
    pub range_ema: f64,
}

fn percentile(v: &mut [f32], p: f64) -> f32 {
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Moves the slow critic 2% towards the critic.
pub fn update_slow(m: &HostModel, ac: &mut AcState) -> Result<()> {
    let now = m.critic_params();
    for (s, c) in ac.slow.iter_mut().zip(now) {
        *s = ((&*s * 0.98)? + (c * 0.02)?)?;
    }
    Ok(())
}
