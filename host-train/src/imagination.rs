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

/// Where imagination starts and what the actor acts on in it.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum ImagMode {
    /// The imagined world starts at the delay filter's belief of the start's tick and the
    /// actor acts on the imagined state (the paper's method; every run before the belief
    /// branch existed).
    #[default]
    FilterStart,
    /// The world starts at the posterior of the start's tick, the actor acts on it (the
    /// ablation that separates the start from the belief branch).
    PosteriorStart,
    /// The world starts at the posterior; the actor acts on a belief branch that sees the
    /// imagined world's frames late, by delays drawn from the batch's stored ones
    /// ([`belief_schedule`]); the critic sees the world and the belief.
    Belief,
}

impl ImagMode {
    /// The name `--imagination` and plan files use.
    pub fn name(self) -> &'static str {
        match self {
            ImagMode::FilterStart => "filter-start",
            ImagMode::PosteriorStart => "posterior-start",
            ImagMode::Belief => "belief",
        }
    }

    /// The run id's suffix (none for the default).
    pub fn suffix(self) -> &'static str {
        match self {
            ImagMode::FilterStart => "",
            ImagMode::PosteriorStart => ".imagpost",
            ImagMode::Belief => ".imagbelief",
        }
    }
}

/// The tick whose state a belief is rolled from: an offset from the start's tick `t`
/// (`<= 0`: a real tick, anchored at its posterior; `k > 0`: imagined step `k`, anchored at
/// the imagined world's state there), or, when no frame has arrived at all, the delay
/// filter's belief at `t` itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Anchor {
    /// Tick `t + offset`.
    Tick(i64),
    /// No frame of the window has arrived: the filter's belief at `t`.
    Filter,
}

/// Which anchor each start's belief is rolled from at every imagined step.
#[derive(Clone, Debug, PartialEq)]
pub struct BeliefSchedule {
    /// `newest[s][k]`, `k` in `0..=horizon`: the anchor of start `s`'s belief at imagined
    /// step `k` (tick `t + k`).
    pub newest: Vec<Vec<Anchor>>,
    /// The delay of each start's imagined frames, `delays[s][k - 1]` for step `k` in
    /// `1..=horizon` (`None`: lost or beyond the window).
    pub delays: Vec<Vec<Option<u32>>>,
}

/// A keyed random stream of the belief branch: `(key, start, tick offset, what)` (outside
/// the trainer's main stream, so that a run without the branch draws nothing from it).
pub fn belief_rng(key: u64, start: usize, offset: i64, what: u64) -> SimRng {
    let stream = ((start as u64) << 24) ^ (((offset + (1 << 12)) as u64) << 4) ^ what;
    SimRng::new(key, stream.wrapping_add(0x5EED_BE11_EF00_0000))
}

/// The uniforms of the belief branch's prior sample into tick `t + offset` of start `start`
/// (one per latent group).
pub fn belief_uniforms(key: u64, start: usize, offset: i64, groups: usize) -> Vec<f32> {
    let mut rng = belief_rng(key, start, offset, 1);
    (0..groups).map(|_| rng.uniform() as f32).collect()
}

/// The belief branch's arrivals for starts at batch rows `rows` (batch-major `i * len + t`)
/// with window `d` over `horizon` imagined steps. A frame of tick `j` serves the action of
/// tick `k` iff `j + d_j <= k` and `d_j <= d` (as [`crate::replay::windows`]); real ticks
/// from the row's window start to `t` keep their stored delays, imagined ticks draw theirs
/// from the batch's stored delays (a step chosen uniformly, keyed by `key`, start and tick;
/// a lost frame never arrives). The anchor at each step is the newest frame that has arrived.
///
/// With a step budget `budget` that can bind in window `d` ([`crate::catch_up::binds`]) the
/// anchor is the newest frame the budgeted filter has fused: received by `k - lag_k` and not
/// dropped, with the lag and the drops of filter-core's own filter run on the start's
/// arrivals from the row's window start ([`crate::catch_up::trace`]; a filter started there
/// carries no backlog from before it, so starts near a window's start lag a little less than
/// a deployed filter can).
pub fn belief_schedule(
    batch: &Batch,
    rows: &[usize],
    d: u32,
    horizon: usize,
    budget: Option<u32>,
    key: u64,
) -> BeliefSchedule {
    let budget = budget.filter(|&b| crate::catch_up::binds(b, d));
    let len = batch.len;
    let total = batch.steps.len() as u64;
    let mut newest = Vec::with_capacity(rows.len());
    let mut delays = Vec::with_capacity(rows.len());
    for (s, &row) in rows.iter().enumerate() {
        let (i, t) = (row / len, row % len);
        let start = (0..=t).rev().find(|&u| batch.steps[i * len + u].is_first).unwrap_or(0);
        let drawn: Vec<Option<u32>> = (1..=horizon as i64)
            .map(|k| {
                let mut rng = belief_rng(key, s, k, 2);
                batch.steps[rng.below(total) as usize].delay.filter(|&x| x <= d)
            })
            .collect();
        // Arrival tick (offset from t) of each frame from the window start on.
        let arrival = |o: i64| -> Option<i64> {
            let dl = if o <= 0 {
                batch.steps[(i as i64 * len as i64 + t as i64 + o) as usize]
                    .delay
                    .filter(|&x| x <= d)
            } else {
                drawn[(o - 1) as usize]
            };
            dl.map(|x| o + x as i64)
        };
        let lo = start as i64 - t as i64;
        let catch_up = budget.map(|b| {
            let ticks = (lo..=horizon as i64).map(|o| arrival(o).map(|a| (a - lo) as u64));
            crate::catch_up::trace(&ticks.collect::<Vec<_>>(), d, b)
        });
        // Whether the frame of tick `o` is in the belief at step `k`.
        let fused = |o: i64, k: i64| match &catch_up {
            None => arrival(o).is_some_and(|a| a <= k),
            Some(c) => {
                let by = k - c.lag[(k - lo) as usize] as i64;
                !c.dropped[(o - lo) as usize] && arrival(o).is_some_and(|a| a <= by)
            }
        };
        let per_step: Vec<Anchor> = (0..=horizon as i64)
            .map(|k| (lo..=k).rev().find(|&o| fused(o, k)).map_or(Anchor::Filter, Anchor::Tick))
            .collect();
        newest.push(per_step);
        delays.push(drawn);
    }
    BeliefSchedule { newest, delays }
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
    /// Where imagination starts and what the actor acts on.
    pub mode: ImagMode,
    /// Window D of the belief branch ([`ImagMode::Belief`]).
    pub max_delay: u32,
    /// The belief branch passes no gradient (an ablation): the actor's return reaches it
    /// through the world's dynamics only.
    pub detach_belief: bool,
    /// The deployed filter's step budget (`FilterConfig::max_steps_per_tick`): the belief
    /// branch follows its catch-up lag ([`belief_schedule`]); `None`: unlimited.
    pub step_budget: Option<u32>,
    /// Also report the trained critic's error at every imagined step by the belief's age
    /// (`host-train diagnose`; one more forward pass of the critic's output, off the loss).
    pub critic_by_age: bool,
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
            mode: ImagMode::FilterStart,
            max_delay: 10,
            detach_belief: false,
            step_budget: None,
            critic_by_age: false,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Step;

    fn batch(delays: &[Option<u32>]) -> Batch {
        let steps = delays
            .iter()
            .enumerate()
            .map(|(t, d)| Step {
                obs: vec![0.0],
                prev_action: vec![0.0],
                prev_reward: 0.0,
                is_first: t == 0,
                is_terminal: false,
                delay: *d,
            })
            .collect();
        Batch { b: 1, len: delays.len(), steps }
    }

    #[test]
    fn the_newest_arrived_frame_anchors_each_step() {
        // Ticks 0-5; the start is tick 5. Frame 3 arrived at 3, frame 4 arrives at 7, frame
        // 5 at 7, frame 2 is lost, frame 1 too late for the window (delay 11 > D = 10).
        let b = batch(&[Some(0), Some(11), None, Some(0), Some(3), Some(2)]);
        let s = belief_schedule(&b, &[5], 10, 3, None, 42);
        let n = &s.newest[0];
        assert_eq!(n[0], Anchor::Tick(-2), "frame 3 is the newest at tick 5");
        // Later steps: real frames 4 and 5 land at tick 7 (offset 2); an imagined frame of
        // step j lands at j + its drawn delay. The newest landed one is the anchor.
        let real = [
            (-5i64, Some(0u32)),
            (-4, None),
            (-3, None),
            (-2, Some(0)),
            (-1, Some(3)),
            (0, Some(2)),
        ];
        for k in 1..=3i64 {
            let imagined = (1..=k).map(|j| (j, s.delays[0][(j - 1) as usize]));
            let want = real
                .iter()
                .copied()
                .chain(imagined)
                .filter(|(o, d)| d.is_some_and(|d| o + d as i64 <= k))
                .map(|(o, _)| o)
                .max()
                .map_or(Anchor::Filter, Anchor::Tick);
            assert_eq!(n[k as usize], want, "step {k}");
        }
        assert!(n[2] >= Anchor::Tick(0), "frame 5 has landed by tick 7");
        // Imagined frames are drawn from the batch's stored delays (lost and too-late ones
        // never arrive).
        assert!(s.delays[0].iter().all(|d| d.is_none_or(|d| [0, 3, 2].contains(&d))));
    }

    #[test]
    fn fresh_frames_make_every_step_its_own_anchor() {
        let b = batch(&[Some(0); 8]);
        let s = belief_schedule(&b, &[2, 7, 0], 10, 5, None, 1);
        for steps in &s.newest {
            assert_eq!(steps, &(0..=5).map(Anchor::Tick).collect::<Vec<_>>());
        }
    }

    #[test]
    fn a_step_budget_holds_anchors_back_by_the_filters_catch_up() {
        // Every stored frame D = 10 late: the unbudgeted filter's worst case, D + 1 steps a
        // tick. At a budget of 3 the filter falls behind; at 11 it never does.
        let b = batch(&[Some(10); 48]);
        let rows: Vec<usize> = (12..48).collect();
        let plain = belief_schedule(&b, &rows, 10, 15, None, 3);
        assert_eq!(plain, belief_schedule(&b, &rows, 10, 15, Some(11), 3), "cannot bind");
        let tight = belief_schedule(&b, &rows, 10, 15, Some(3), 3);
        assert_eq!(plain.delays, tight.delays, "the budget draws nothing");
        let tick = |a: &Anchor| match a {
            Anchor::Tick(o) => Some(*o),
            Anchor::Filter => None,
        };
        let mut held_back = 0;
        for (s, (p, q)) in plain.newest.iter().zip(&tight.newest).enumerate() {
            for (k, (p, q)) in p.iter().zip(q).enumerate() {
                // Never newer than the unbudgeted filter's newest frame, and, where it has
                // one, a frame received by k - lag that the budget did not drop.
                assert!(tick(q) <= tick(p), "start {s} step {k}: {q:?} after {p:?}");
                held_back += usize::from(q != p);
            }
        }
        assert!(held_back > 0, "the budget binds on this pattern");
        // The same as the filter's own trace, recomputed for one start.
        let (row, s) = (30usize, 18usize);
        let lo = -(row as i64);
        let arrival = |o: i64| -> Option<i64> {
            if o <= 0 {
                Some(o + 10)
            } else {
                tight.delays[s][(o - 1) as usize].map(|d| o + d as i64)
            }
        };
        let ticks: Vec<Option<u64>> =
            (lo..=15).map(|o| arrival(o).map(|a| (a - lo) as u64)).collect();
        let c = crate::catch_up::trace(&ticks, 10, 3);
        for k in 0..=15i64 {
            let by = k - c.lag[(k - lo) as usize] as i64;
            let want = (lo..=k)
                .rev()
                .find(|&o| !c.dropped[(o - lo) as usize] && arrival(o).is_some_and(|a| a <= by));
            assert_eq!(tick(&tight.newest[s][k as usize]), want, "step {k}");
        }
    }

    #[test]
    fn nothing_arrived_falls_back_to_the_filter_and_draws_are_keyed() {
        let b = batch(&[None, None, None]);
        let s = belief_schedule(&b, &[2, 1], 10, 4, None, 9);
        // Every stored frame is lost, so are the drawn ones.
        assert!(s.newest.iter().flatten().all(|a| *a == Anchor::Filter));
        // The same key draws the same; another key other delays (over many starts).
        let b = batch(&(0..64).map(|t| Some(t % 9)).collect::<Vec<_>>());
        let rows: Vec<usize> = (0..64).collect();
        let one = belief_schedule(&b, &rows, 10, 15, None, 5);
        assert_eq!(one, belief_schedule(&b, &rows, 10, 15, None, 5));
        assert_ne!(one.delays, belief_schedule(&b, &rows, 10, 15, None, 6).delays);
        assert_eq!(belief_uniforms(5, 3, 2, 4), belief_uniforms(5, 3, 2, 4));
        assert_ne!(belief_uniforms(5, 3, 2, 4), belief_uniforms(5, 4, 2, 4));
        assert_ne!(belief_uniforms(5, 3, 2, 4), belief_uniforms(5, 3, 1, 4));
    }
}
