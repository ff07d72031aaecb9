//! DreamerV3's losses on filter-core's architecture.
//!
//! World model (per step, averaged): symlog-MSE decoder on `symlog((o - shift) / scale)`,
//! two-hot symlog reward head (255 bins on [-20, 20]), continuation head (binary
//! cross-entropy), and KL balancing `0.5 max(1, KL[sg(q) || p]) + 0.1 max(1, KL[q || sg(p)])`
//! (1 nat free bits), with straight-through categorical samples and 1% unimix.
//!
//! The delay-aware beliefs the policy learns from ([`crate::reference::belief::beliefs`]) are rebuilt in
//! [`crate::reference::belief`], beside the single-sequence host filter they must agree with.
//!
//! Actor-critic in imagination: from (a random subset of) those beliefs, `horizon` steps of the
//! prior with actions sampled from the actor; rewards and continuation from the heads;
//! lambda-returns (gamma 0.997, lambda 0.95) bootstrapped by the slow critic; returns
//! normalised by the EMA of their 5th-95th percentile range (at least 1); REINFORCE actor
//! loss with entropy bonus 3e-4; two-hot critic loss.

use crate::imagination::{
    AcState, Anchor, BeliefSchedule, ImagConfig, belief_schedule, belief_uniforms, bins,
    continuation_weight_values, replay_returns, rescale_factors, two_hot_values, uniforms,
    update_return_scale,
};
use crate::losses::{DYN_SCALE, FREE_NATS, REP_SCALE, WorldLoss};
use crate::model::{BINS, HostModel, HostSampling, LatentT};
use crate::replay::Batch;
use candle_core::{D, Result, Tensor};
use firmware_sim::rng::SimRng;

fn symexp(x: f32) -> f32 {
    x.signum() * x.abs().exp_m1()
}

/// Two-hot encoding of `symlog(values)`: [N, BINS].
pub fn two_hot(values: &[f32], dev: &candle_core::Device) -> Result<Tensor> {
    Tensor::from_vec(two_hot_values(values), (values.len(), BINS), dev)
}

/// Log-softmax over the last dimension, composed.
pub fn log_softmax(l: &Tensor) -> Result<Tensor> {
    let max = l.max_keepdim(D::Minus1)?.detach();
    let s = l.broadcast_sub(&max)?;
    s.broadcast_sub(&s.exp()?.sum_keepdim(D::Minus1)?.log()?)
}

/// The expected value decoded from two-hot logits `[N, BINS]` -> `[N]`.
pub fn decode_two_hot(logits: &Tensor) -> Result<Vec<f32>> {
    let p = log_softmax(logits)?.exp()?.to_vec2::<f32>()?;
    let b = bins();
    Ok(p.iter().map(|row| symexp(row.iter().zip(&b).map(|(p, x)| p * x).sum())).collect())
}

/// Categorical KL per row, summed over groups: `sum p (log p - log q)` on probabilities.
fn kl(p: &Tensor, q: &Tensor) -> Result<Tensor> {
    p.mul(&(p.log()? - q.log()?)?)?.sum_keepdim(D::Minus1)
}

/// World-model losses and their parts.
pub struct WorldOut {
    /// Total loss (scalar).
    pub loss: Tensor,
    /// The loss parts (means).
    pub parts: WorldLoss,
    /// Posterior latents per step [B*L rows], detached, time-major per sequence.
    pub post: Vec<LatentT>,
    /// Encoder embeddings [B*L, H] (row i*len + t), detached.
    pub embed: Tensor,
    /// The uniforms each posterior sample was drawn with, `[i * len + t][group]`; the
    /// beliefs reuse them (filter-core keys a tick's sample by the tick, whatever the
    /// frames received).
    pub draws: Vec<Vec<f32>>,
}

impl WorldOut {
    /// What the beliefs need of this pass ([`crate::reference::belief::beliefs`]).
    pub fn pass(&self) -> crate::reference::belief::PosteriorPass<'_> {
        crate::reference::belief::PosteriorPass {
            post: &self.post,
            embed: &self.embed,
            draws: &self.draws,
        }
    }
}

fn rows_of(batch: &Batch, t: usize) -> Vec<usize> {
    (0..batch.b).map(|i| i * batch.len + t).collect()
}

fn column(
    batch: &Batch,
    t: usize,
    f: impl Fn(&crate::replay::Step) -> f32,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let v: Vec<f32> = rows_of(batch, t).iter().map(|r| f(&batch.steps[*r])).collect();
    Tensor::from_vec(v, (batch.b, 1), dev)
}

fn matrix(
    batch: &Batch,
    t: usize,
    f: impl Fn(&crate::replay::Step) -> &[f32],
    dev: &candle_core::Device,
) -> Result<Tensor> {
    let rows = rows_of(batch, t);
    let w = f(&batch.steps[rows[0]]).len();
    let v: Vec<f32> = rows.iter().flat_map(|r| f(&batch.steps[*r]).to_vec()).collect();
    Tensor::from_vec(v, (batch.b, w), dev)
}

/// The world-model loss on a batch.
pub fn world_loss(m: &HostModel, batch: &Batch, rng: &mut SimRng) -> Result<WorldOut> {
    let dev = &m.device;
    let (b, len) = (batch.b, batch.len);
    let obs: Vec<f32> = batch.steps.iter().flat_map(|s| s.obs.clone()).collect();
    let obs = Tensor::from_vec(obs, (b * len, m.dims.obs as usize), dev)?;
    let target = m.prepare_obs(&obs)?.detach();
    let embed_all = m.encode(&target)?;
    let mut x = m.initial(b)?;
    let (mut feats, mut priors, mut posts, mut states) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut draws = vec![Vec::new(); b * len];
    for t in 0..len {
        let first = column(batch, t, |s| s.is_first as u8 as f32, dev)?;
        let keep = first.affine(-1.0, 1.0)?;
        x = LatentT { deter: x.deter.broadcast_mul(&keep)?, stoch: x.stoch.broadcast_mul(&keep)? };
        let a = matrix(batch, t, |s| &s.prev_action, dev)?.broadcast_mul(&keep)?;
        let idx = Tensor::from_vec(
            rows_of(batch, t).iter().map(|r| *r as u32).collect::<Vec<_>>(),
            b,
            dev,
        )?;
        let e = embed_all.index_select(&idx, 0)?;
        let deter = m.transition(&x, &a)?;
        let prior = m.probs(&m.prior_logits(&deter)?)?;
        let post = m.probs(&m.post_logits(&deter, &e)?)?;
        let u = uniforms(rng, b, m.dims.groups as usize);
        let stoch = m.stoch(&post, HostSampling::Sample, Some(&u))?;
        for (i, ui) in u.into_iter().enumerate() {
            draws[i * len + t] = ui;
        }
        x = LatentT { deter, stoch };
        feats.push(m.features(&x)?);
        priors.push(prior);
        posts.push(post);
        states.push(LatentT { deter: x.deter.detach(), stoch: x.stoch.detach() });
    }
    // Time-major stacks [L*B, ...] -> reorder to batch-major rows i*len + t.
    let order: Vec<u32> = (0..b).flat_map(|i| (0..len).map(move |t| (t * b + i) as u32)).collect();
    let order = Tensor::from_vec(order, b * len, dev)?;
    let feat = Tensor::cat(&feats, 0)?.index_select(&order, 0)?;
    let prior = Tensor::cat(&priors, 0)?.index_select(&order, 0)?;
    let post = Tensor::cat(&posts, 0)?.index_select(&order, 0)?;
    let (s, c) = (m.dims.groups as usize, m.dims.classes as usize);
    let rows = b * len;
    let g = |p: &Tensor| p.reshape((rows, s, c));
    let dyn_kl = kl(&g(&post)?.detach(), &g(&prior)?)?.sum_keepdim(1)?.reshape((rows, 1))?;
    let rep_kl = kl(&g(&post)?, &g(&prior)?.detach())?.sum_keepdim(1)?.reshape((rows, 1))?;
    let free = |k: &Tensor| k.maximum(FREE_NATS as f64);
    let dyn_loss = free(&dyn_kl)?.mean_all()?;
    let rep_loss = free(&rep_kl)?.mean_all()?;
    let dec = (m.decode(&feat)? - &target)?.sqr()?.sum_keepdim(1)?.mean_all()?;
    let rewards: Vec<f32> = batch.steps.iter().map(|s| s.prev_reward).collect();
    let rew_target = two_hot(&rewards, dev)?;
    let rew =
        (log_softmax(&m.reward_logits(&feat)?)? * rew_target)?.sum_keepdim(1)?.neg()?.mean_all()?;
    let cont_target: Vec<f32> =
        batch.steps.iter().map(|s| if s.is_terminal { 0.0 } else { 1.0 }).collect();
    let ct = Tensor::from_vec(cont_target, (rows, 1), dev)?;
    let logit = m.cont_logit(&feat)?;
    // BCE with logits: softplus(l) - y l, with softplus(l) = max(l, 0) + log(1 + exp(-|l|)).
    let softplus = (logit.maximum(0.0)? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let cont = (softplus - ct.mul(&logit)?)?.mean_all()?;
    let kls = ((&dyn_loss * DYN_SCALE as f64)? + (&rep_loss * REP_SCALE as f64)?)?;
    let loss = (((&dec + &rew)? + &cont)? + kls)?;
    let part = |t: &Tensor| t.to_scalar::<f32>();
    let parts = WorldLoss {
        dec: part(&dec)?,
        rew: part(&rew)?,
        cont: part(&cont)?,
        dyn_kl: part(&dyn_kl.mean_all()?)?,
        rep_kl: part(&rep_kl.mean_all()?)?,
    };
    Ok(WorldOut { loss, parts, post: states, embed: embed_all.detach(), draws })
}

/// The replay critic loss ([`ImagConfig::repval`] times the weighted mean over all rows of
/// the critic's cross-entropy on [`replay_returns`], plus [`ImagConfig::slowreg`] times its
/// cross-entropy on the slow critic's values) at the world model's posterior states `out`.
pub fn replay_critic_loss(
    m: &HostModel,
    batch: &Batch,
    out: &WorldOut,
    ac: &AcState,
    cfg: &ImagConfig,
) -> Result<Tensor> {
    let dev = &m.device;
    let feats: Vec<Tensor> = out.post.iter().map(|x| m.features(x)).collect::<Result<_>>()?;
    let feat = Tensor::cat(&feats, 0)?.detach();
    let values = decode_two_hot(&m.critic_logits_with(&feat, &target_critic(m, ac, cfg))?)?;
    let (ret, w) = replay_returns(&values, batch, cfg.gamma, cfg.lambda);
    let rows = ret.len();
    let logp = log_softmax(&m.critic_logits(&feat)?)?;
    let mut ce = (&logp * two_hot(&ret, dev)?)?.sum_keepdim(1)?.neg()?;
    if cfg.slowreg > 0.0 {
        let slow = decode_two_hot(&m.critic_logits_with(&feat, &ac.slow)?)?;
        let reg = (&logp * two_hot(&slow, dev)?)?.sum_keepdim(1)?.neg()?;
        ce = (ce + (reg * cfg.slowreg)?)?;
    }
    let w = Tensor::from_vec(w, (rows, 1), dev)?;
    ce.mul(&w)?.mean_all()? * cfg.repval
}

/// The expected value of two-hot logits [N, BINS] as a differentiable tensor [N, 1].
fn two_hot_mean(logits: &Tensor) -> Result<Tensor> {
    let b = Tensor::from_vec(bins(), (BINS, 1), logits.device())?;
    let e = log_softmax(logits)?.exp()?.matmul(&b)?;
    // symexp(x) = sign(x) (exp(|x|) - 1)
    e.sign()?.mul(&(e.abs()?.exp()? - 1.0)?)
}

/// Weights of imagined step `k` (row `k * n + i`): the product of the continuation
/// probabilities before it, so steps after a likely termination count less.
fn continuation_weights(
    conts: &[f32],
    h: usize,
    n: usize,
    discount: f32,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    Tensor::from_vec(continuation_weight_values(conts, h, n, discount), (h * n, 1), dev)
}

/// The critic's two-hot cross-entropy on the lambda-returns, at the (detached) features of
/// the imagined steps, weighted by `w`.
fn critic_loss(
    m: &HostModel,
    before: &Tensor,
    returns: &[f32],
    w: &Tensor,
    slow: &[Tensor],
    cfg: &ImagConfig,
) -> Result<Tensor> {
    let logp = log_softmax(&m.critic_logits(before)?)?;
    let target = two_hot(returns, before.device())?;
    let mut ce = (&logp * target)?.sum_keepdim(1)?.neg()?;
    if cfg.slowreg > 0.0 {
        // DreamerV3's `slowreg`: the log-likelihood of the slow critic's value.
        let slow_values = decode_two_hot(&m.critic_logits_with(&before.detach(), slow)?)?;
        let reg = (&logp * two_hot(&slow_values, before.device())?)?.sum_keepdim(1)?.neg()?;
        ce = (ce + (reg * cfg.slowreg)?)?;
    }
    ce.mul(w)?.mean_all()
}

/// The critic parameters that bootstrap the returns: a constant copy of the critic with
/// [`ImagConfig::fast_targets`], else the slow critic.
fn target_critic(m: &HostModel, ac: &AcState, cfg: &ImagConfig) -> Vec<Tensor> {
    if cfg.fast_targets { m.critic_params() } else { ac.slow.clone() }
}

/// Actor loss by backpropagation through the imagined dynamics (Dreamer's continuous-action
/// estimator); the critic loss is as in [`actor_critic`].
fn actor_critic_backprop(
    m: &HostModel,
    starts: &LatentT,
    branch: Option<&RefBranch<'_>>,
    ac: &mut AcState,
    cfg: &ImagConfig,
    rng: &mut SimRng,
) -> Result<AcOut> {
    let dev = &m.device;
    let (mut x, n) = (starts.clone(), starts.deter.dims2()?.0);
    let act = m.dims.act as usize;
    let groups = m.dims.groups as usize;
    let (mut feats, mut ents) = (Vec::new(), Vec::new());
    let sched = branch.map(|b| b.schedule(cfg));
    let (mut worlds, mut acts, mut seens) = (vec![x.clone()], Vec::new(), Vec::new());
    let clock = std::time::Instant::now();
    for k in 0..cfg.horizon {
        let feat = m.features(&x)?;
        let seen = match (branch, &sched) {
            (Some(b), Some(sc)) => b.belief(m, sc, k, &worlds, &acts, cfg)?,
            _ => feat.clone(),
        };
        let (mean, std) = m.actor(&seen)?;
        seens.push(seen);
        let noise = Tensor::from_vec(
            (0..n * act).map(|_| rng.normal() as f32).collect::<Vec<_>>(),
            (n, act),
            dev,
        )?;
        let raw = (mean + std.mul(&noise)?)?;
        let a = if cfg.action_rescale {
            let f = rescale_factors(&raw.flatten_all()?.to_vec1::<f32>()?);
            raw.mul(&Tensor::from_vec(f, (n, act), dev)?)?
        } else {
            raw.clamp(-1.0f32, 1.0f32)?
        };
        ents.push(std.log()?.sum_keepdim(1)?);
        let u = uniforms(rng, n, groups);
        acts.push(a.clone());
        x = m.step(&x, &a, None, HostSampling::Sample, Some(&u))?;
        worlds.push(x.clone());
        feats.push(feat);
    }
    feats.push(m.features(&x)?);
    if let (Some(b), Some(sc)) = (branch, &sched) {
        seens.push(b.belief(m, sc, cfg.horizon, &worlds, &acts, cfg)?);
    }
    let imagine_secs = clock.elapsed().as_secs_f64();
    let h = cfg.horizon;
    let after = Tensor::cat(&feats[1..], 0)?;
    let rewards = two_hot_mean(&m.reward_logits(&after)?)?; // [h*n, 1]
    let conts = crate::model::sigmoid(&m.cont_logit(&after)?)?;
    let targets = target_critic(m, ac, cfg);
    // The critic sees world and belief with a branch.
    let critic_in: Vec<Tensor> = if branch.is_some() {
        feats.iter().zip(&seens).map(|(f, b)| Tensor::cat(&[f, b], 1)).collect::<Result<_>>()?
    } else {
        feats.clone()
    };
    let values = two_hot_mean(&m.critic_logits_with(&Tensor::cat(&critic_in, 0)?, &targets)?)?;
    let at = |t: &Tensor, k: usize| t.narrow(0, k * n, n);
    let mut next = at(&values, h)?;
    let mut rets = vec![next.clone(); h];
    for k in (0..h).rev() {
        let boot = ((at(&values, k + 1)? * (1.0 - cfg.lambda))? + (&next * cfg.lambda)?)?;
        next = (at(&rewards, k)? + (at(&conts, k)?.mul(&boot)? * cfg.gamma)?)?;
        rets[k] = next.clone();
    }
    // Weights: cumulative continuation, not differentiated.
    let c = conts.detach().flatten_all()?.to_vec1::<f32>()?;
    let w = continuation_weights(&c, h, n, cfg.weight_discount(), dev)?;
    let returns = Tensor::cat(&rets, 0)?;
    let ret_vals = returns.detach().flatten_all()?.to_vec1::<f32>()?;
    let scale = update_return_scale(ac, &ret_vals);
    let ent = Tensor::cat(&ents, 0)?;
    let objective =
        if cfg.actor_baseline { (&returns - values.narrow(0, 0, h * n)?)? } else { returns };
    let actor =
        ((objective.mul(&w)? / scale)?.neg()? - (ent.mul(&w)? * cfg.entropy)?)?.mean_all()?;
    let before = Tensor::cat(&critic_in[..h], 0)?.detach();
    let critic = critic_loss(m, &before, &ret_vals, &w, &ac.slow, cfg)?;
    let mean_return = ret_vals.iter().sum::<f32>() / ret_vals.len() as f32;
    Ok(AcOut { actor, critic, mean_return, scale, imagine_secs })
}

/// Actor and critic losses from imagined rollouts, and metrics (mean return, scale).
pub struct AcOut {
    /// Actor loss (REINFORCE with entropy bonus).
    pub actor: Tensor,
    /// Critic loss (two-hot on lambda-returns).
    pub critic: Tensor,
    /// Mean imagined lambda-return.
    pub mean_return: f32,
    /// Return scale used.
    pub scale: f64,
    /// Seconds spent in the imagined rollout itself (the rest of the call is losses).
    pub imagine_secs: f64,
}

/// Imagines `horizon` steps from every start in `starts` and returns the losses.
pub fn actor_critic(
    m: &HostModel,
    starts: &LatentT,
    ac: &mut AcState,
    cfg: &ImagConfig,
    rng: &mut SimRng,
) -> Result<AcOut> {
    actor_critic_from(m, starts, None, ac, cfg, rng)
}

/// [`actor_critic`] with the belief branch `branch` (the actor acts on the belief, the
/// critic sees world and belief), or without one.
pub fn actor_critic_from(
    m: &HostModel,
    starts: &LatentT,
    branch: Option<&RefBranch<'_>>,
    ac: &mut AcState,
    cfg: &ImagConfig,
    rng: &mut SimRng,
) -> Result<AcOut> {
    if cfg.backprop {
        return actor_critic_backprop(m, starts, branch, ac, cfg, rng);
    }
    let dev = &m.device;
    let (mut x, n) = (starts.clone(), starts.deter.dims2()?.0);
    let act = m.dims.act as usize;
    let groups = m.dims.groups as usize;
    let (mut feats, mut logps, mut ents) = (Vec::new(), Vec::new(), Vec::new());
    let sched = branch.map(|b| b.schedule(cfg));
    let (mut worlds, mut acts, mut seens) = (vec![x.clone()], Vec::new(), Vec::new());
    let clock = std::time::Instant::now();
    for k in 0..cfg.horizon {
        let feat = m.features(&x)?.detach();
        let seen = match (branch, &sched) {
            (Some(b), Some(sc)) => b.belief(m, sc, k, &worlds, &acts, cfg)?.detach(),
            _ => feat.clone(),
        };
        let (mean, std) = m.actor(&seen)?;
        seens.push(seen);
        let noise: Vec<f32> = (0..n * act).map(|_| rng.normal() as f32).collect();
        let noise = Tensor::from_vec(noise, (n, act), dev)?;
        let raw = (mean.detach() + std.detach().mul(&noise)?)?;
        let z = (raw.sub(&mean)?.div(&std))?;
        let logp = ((z.sqr()? * -0.5)? - std.log()?)?
            .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?
            .sum_keepdim(1)?;
        ents.push(std.log()?.sum_keepdim(1)?);
        logps.push(logp);
        let a = raw.clamp(-1.0f32, 1.0f32)?;
        let u = uniforms(rng, n, groups);
        acts.push(a.clone());
        x = m.step(&x, &a, None, HostSampling::Sample, Some(&u))?;
        x = LatentT { deter: x.deter.detach(), stoch: x.stoch.detach() };
        worlds.push(x.clone());
        feats.push(feat);
    }
    feats.push(m.features(&x)?.detach());
    if let (Some(b), Some(sc)) = (branch, &sched) {
        seens.push(b.belief(m, sc, cfg.horizon, &worlds, &acts, cfg)?.detach());
    }
    let critic_in: Vec<Tensor> = if branch.is_some() {
        feats.iter().zip(&seens).map(|(f, b)| Tensor::cat(&[f, b], 1)).collect::<Result<_>>()?
    } else {
        feats.clone()
    };
    let imagine_secs = clock.elapsed().as_secs_f64();
    // Rewards and continuation of arriving at h+1; slow-critic values at every h.
    let after = Tensor::cat(&feats[1..], 0)?;
    let rewards = decode_two_hot(&m.reward_logits(&after)?)?;
    let conts: Vec<f32> =
        crate::model::sigmoid(&m.cont_logit(&after)?)?.flatten_all()?.to_vec1()?;
    let all = Tensor::cat(&critic_in, 0)?;
    let values = decode_two_hot(&m.critic_logits_with(&all, &target_critic(m, ac, cfg))?)?;
    let h = cfg.horizon;
    let at = |k: usize, i: usize| k * n + i;
    let mut returns = vec![0f32; h * n];
    for i in 0..n {
        let mut next = values[at(h, i)];
        for k in (0..h).rev() {
            let c = conts[at(k, i)] as f64;
            let boot = (1.0 - cfg.lambda) * values[at(k + 1, i)] as f64 + cfg.lambda * next as f64;
            next = (rewards[at(k, i)] as f64 + cfg.gamma * c * boot) as f32;
            returns[at(k, i)] = next;
        }
    }
    let scale = update_return_scale(ac, &returns);
    let adv: Vec<f32> =
        (0..h * n).map(|j| ((returns[j] - values[j]) as f64 / scale) as f32).collect();
    let adv = Tensor::from_vec(adv, (h * n, 1), dev)?;
    let w = continuation_weights(&conts, h, n, cfg.weight_discount(), dev)?;
    let logp = Tensor::cat(&logps, 0)?;
    let ent = Tensor::cat(&ents, 0)?;
    let actor = ((logp.mul(&adv)?.neg()? - (ent * cfg.entropy)?)?.mul(&w)?).mean_all()?;
    let critic = critic_loss(m, &Tensor::cat(&critic_in[..h], 0)?, &returns, &w, &ac.slow, cfg)?;
    let mean_return = returns.iter().sum::<f32>() / returns.len() as f32;
    Ok(AcOut { actor, critic, mean_return, scale, imagine_secs })
}

/// The belief branch's inputs for the reference ([`crate::imagination::belief_schedule`]):
/// the batch, the starts' rows, the world model's posterior states of every row
/// (time-major, plain values) and the delay filter's belief at each start.
pub struct RefBranch<'a> {
    /// The replayed batch.
    pub batch: &'a Batch,
    /// The starts' batch rows (batch-major).
    pub rows: &'a [usize],
    /// Posterior deterministic states, time-major `[len * b, deter]`.
    pub post_deter: &'a [f32],
    /// Posterior stochastic states, time-major.
    pub post_stoch: &'a [f32],
    /// The filter's belief at each start.
    pub filter: &'a LatentT,
    /// The key of the branch's draws.
    pub key: u64,
}

impl RefBranch<'_> {
    fn schedule(&self, cfg: &ImagConfig) -> BeliefSchedule {
        belief_schedule(
            self.batch,
            self.rows,
            cfg.max_delay,
            cfg.horizon,
            cfg.step_budget,
            self.key,
        )
    }

    /// Every start's belief features at step `k`, each rolled afresh from its anchor (the
    /// exact version: as many prior steps as the newest frame's age, not the trainer's
    /// chains): real ticks' posteriors rolled with the replayed actions, imagined world
    /// states `worlds[o]` or the filter's belief with the imagined `actions`.
    fn belief(
        &self,
        m: &HostModel,
        sched: &BeliefSchedule,
        k: usize,
        worlds: &[LatentT],
        actions: &[Tensor],
        cfg: &ImagConfig,
    ) -> Result<Tensor> {
        let dev = &m.device;
        let (tdim, zdim) = (m.dims.deter as usize, m.dims.stoch() as usize);
        let (b, len, groups) = (self.batch.b, self.batch.len, m.dims.groups as usize);
        let mut rows = Vec::with_capacity(self.rows.len());
        for (s, &row) in self.rows.iter().enumerate() {
            let (i, t) = (row / len, row % len);
            let one = |x: &Tensor| x.narrow(0, s, 1);
            let (mut state, from) = match sched.newest[s][k] {
                Anchor::Tick(o) if o > 0 => {
                    let w = &worlds[o as usize];
                    (LatentT { deter: one(&w.deter)?, stoch: one(&w.stoch)? }, o)
                }
                Anchor::Tick(o) => {
                    let r = (t as i64 + o) as usize * b + i;
                    let mut x = LatentT {
                        deter: Tensor::from_slice(
                            &self.post_deter[r * tdim..(r + 1) * tdim],
                            (1, tdim),
                            dev,
                        )?,
                        stoch: Tensor::from_slice(
                            &self.post_stoch[r * zdim..(r + 1) * zdim],
                            (1, zdim),
                            dev,
                        )?,
                    };
                    for q in o + 1..=0 {
                        let step = &self.batch.steps[i * len + (t as i64 + q) as usize];
                        let a = Tensor::from_slice(
                            &step.prev_action,
                            (1, step.prev_action.len()),
                            dev,
                        )?;
                        let u = [belief_uniforms(self.key, s, q, groups)];
                        x = m.step(&x, &a, None, HostSampling::Sample, Some(&u))?;
                    }
                    (x, 0)
                }
                Anchor::Filter => (
                    LatentT { deter: one(&self.filter.deter)?, stoch: one(&self.filter.stoch)? },
                    0,
                ),
            };
            for q in from + 1..=k as i64 {
                let a = actions[(q - 1) as usize].narrow(0, s, 1)?;
                let u = [belief_uniforms(self.key, s, q, groups)];
                state = m.step(&state, &a, None, HostSampling::Sample, Some(&u))?;
            }
            let f = m.features(&state)?;
            rows.push(if cfg.detach_belief { f.detach() } else { f });
        }
        Tensor::cat(&rows, 0)
    }
}
