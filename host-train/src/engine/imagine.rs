//! The actor-critic update in imagination (two parts on two threads), the replay critic
//! loss, and the diagnostics an update reports.

use super::layers::{Layout, Net, trainable};
use super::tape::gather;
use super::tape::{Mat, Node, Tape};
use super::world::Latents;
use crate::imagination::{
    AcState, Anchor, BeliefSchedule, ImagConfig, belief_schedule, belief_uniforms, bins,
    two_hot_values, uniforms,
};
use crate::model::{HostModel, HostSampling};
use crate::replay::Batch;
use firmware_sim::rng::SimRng;

/// The actor-critic step's results.
pub struct AcStep {
    /// Actor loss.
    pub actor: f32,
    /// Critic loss.
    pub critic: f32,
    /// Gradients of the actor's and critic's parameters.
    pub grads: Vec<Option<Vec<f32>>>,
    /// Mean imagined lambda-return.
    pub mean_return: f32,
    /// Return scale used.
    pub scale: f64,
    /// Seconds in the imagined rollout itself.
    pub imagine_secs: f64,
    /// Entropy, advantages and imagined rewards.
    pub diagnostics: Diagnostics,
    /// With [`ImagConfig::critic_by_age`]: the trained critic's error by the belief's age
    /// (ordered by bucket); empty otherwise.
    pub critic_by_age: Vec<AgeError>,
}

/// How old the belief the actor acts on is at an imagined step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AgeBucket {
    /// The newest arrived frame is this many ticks old.
    Age(u32),
    /// No frame of the window has arrived: the filter's own belief, rolled on.
    NoFrame,
    /// No belief branch: the actor acts on the imagined world itself.
    NoBranch,
}

/// The trained critic's error `(V - R) / S` over the imagined steps of one [`AgeBucket`]:
/// its value against the lambda-return it learns, in units of the return scale `S`, weighted
/// by the imagination weights the critic's loss uses. Sums, so that batches add up.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct AgeError {
    /// The belief's age.
    pub bucket: AgeBucket,
    /// Imagined steps.
    pub steps: usize,
    /// Sum of their weights.
    pub weight: f64,
    /// Weighted sum of `(V - R) / S`.
    pub error: f64,
    /// Weighted sum of `|V - R| / S`.
    pub abs_error: f64,
}

impl AgeError {
    /// One imagined step of weight `weight` and error `error`.
    pub fn step(bucket: AgeBucket, weight: f64, error: f64) -> AgeError {
        AgeError {
            bucket,
            steps: 1,
            weight,
            error: weight * error,
            abs_error: weight * error.abs(),
        }
    }

    /// Adds `other` (the same bucket) into `self`.
    pub fn add(&mut self, other: &AgeError) {
        self.steps += other.steps;
        self.weight += other.weight;
        self.error += other.error;
        self.abs_error += other.abs_error;
    }

    /// The weighted mean error and mean absolute error (`NaN` without weight).
    pub fn means(&self) -> (f64, f64) {
        (self.error / self.weight, self.abs_error / self.weight)
    }
}

/// One part's imagined rollout and heads, before the return scale is known.
struct Imagined<'p> {
    tape: Tape<'p>,
    /// The critic's input at every imagined step, `[(h + 1) * count, _]`, step-major: the
    /// world's features, and with the belief branch the belief's beside them.
    critic_feats: Node,
    ents: Vec<Node>,
    logps: Vec<Node>,
    /// The lambda-returns as a node (backprop: the actor's objective).
    rets: Option<Node>,
    /// The critic's values at the first `h` steps as a node (backprop with a baseline).
    baseline: Option<Node>,
    returns: Vec<f32>,
    values: Vec<f32>,
    /// The slow critic's values at the first `h` steps (when the critic is regularised).
    slow_values: Vec<f32>,
    /// Predicted rewards of the `h` imagined steps.
    rewards: Vec<f32>,
    w: Vec<f32>,
    count: usize,
    imagine_secs: f64,
}

/// The random draws of one imagined step for every start, in the order the sequential
/// rollout takes them: the actions' normals, then the latents' uniforms.
struct StepDraws {
    noise: Vec<f32>,
    uniforms: Vec<Vec<f32>>,
}

/// Imagination and heads for the starts `range` (forward only; the losses wait for the
/// return scale of all parts).
#[allow(clippy::too_many_arguments)]
fn imagine_part<'p>(
    m: &HostModel,
    params: &'p [Mat],
    targets: &[Mat],
    slow: &[Mat],
    starts: &ImagStarts<'_>,
    schedule: Option<&BeliefSchedule>,
    range: std::ops::Range<usize>,
    draws: &[StepDraws],
    cfg: &ImagConfig,
    threads: usize,
) -> Imagined<'p> {
    let (d, l) = (m.dims, Layout::new(m));
    let pick = |name: &str| name.starts_with("actor.") || name.starts_with("critic.");
    let mut tape = Tape::new(params, trainable(m, pick), threads);
    let mut n = Net { t: &mut tape, l, d };
    let consts = |t: &mut Tape<'p>, p: &[Mat]| -> Vec<Node> {
        p.iter().map(|m| t.leaf(m.rows, m.cols, m.data.clone())).collect()
    };
    // The critic that bootstraps the returns (the slow one, or a frozen copy of the critic).
    let targets = consts(n.t, targets);
    let (tdim, zdim, act) = (d.deter as usize, d.stoch() as usize, d.act as usize);
    let count = range.len();
    let world = &starts.world;
    let mut deter =
        n.t.leaf(count, tdim, world.deter[range.start * tdim..range.end * tdim].to_vec());
    let mut stoch =
        n.t.leaf(count, zdim, world.stoch[range.start * zdim..range.end * zdim].to_vec());
    let (mut feats, mut logps, mut ents) = (Vec::new(), Vec::new(), Vec::new());
    let clock = std::time::Instant::now();
    let mut chains = match (&starts.branch, schedule) {
        (Some(b), Some(sched)) => Some(Chains::new(&mut n, params, b, sched, range.clone())),
        _ => None,
    };
    let detach_branch = !cfg.backprop || cfg.detach_belief;
    let mut bfeats = Vec::new();
    let h = cfg.horizon;
    for (k, step) in draws.iter().take(h).enumerate() {
        let feat = n.t.cat_cols(&[deter, stoch]);
        // The actor acts on the belief where there is a branch, else on the world.
        let seen = match &chains {
            Some(c) => c.belief(&mut n, k),
            None => feat,
        };
        bfeats.push(seen);
        let y = n.head(seen, l.actor);
        let mean = n.t.narrow_cols(y, 0, act);
        let mean = n.t.tanh(mean);
        let std = n.t.narrow_cols(y, act, act);
        let std = n.t.std_head(std);
        let noise = step.noise[range.start * act..range.end * act].to_vec();
        let log_std = n.t.log(std);
        ents.push(n.t.sum_cols(log_std));
        let a = if cfg.backprop {
            let spread = n.t.mul_const(std, noise);
            let raw = n.t.add(mean, spread);
            if cfg.action_rescale {
                let f = crate::imagination::rescale_factors(n.t.value(raw));
                n.t.mul_const(raw, f)
            } else {
                n.t.clamp(raw, -1.0, 1.0)
            }
        } else {
            let (mv, sv) = (n.t.value(mean), n.t.value(std));
            let raw: Vec<f32> = (0..count * act).map(|i| mv[i] + sv[i] * noise[i]).collect();
            logps.push(n.t.gauss_logp(mean, std, raw.clone()));
            let clamped = raw.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
            n.t.leaf(count, act, clamped)
        };
        let u = &step.uniforms[range.clone()];
        let next = n.transition(deter, stoch, a);
        let prior = n.head(next, l.prior);
        let prior = n.probs(prior);
        stoch = n.stoch(prior, HostSampling::Sample, Some(u));
        deter = next;
        if !cfg.backprop {
            deter = n.t.detach(deter);
            stoch = n.t.detach(stoch);
        }
        if let Some(c) = chains.as_mut() {
            c.step(&mut n, k, a, deter, stoch, detach_branch);
        }
        feats.push(feat);
    }
    feats.push(n.t.cat_cols(&[deter, stoch]));
    if let Some(c) = &chains {
        bfeats.push(c.belief(&mut n, h));
    }
    let imagine_secs = clock.elapsed().as_secs_f64();
    let all = n.t.cat_rows(&feats);
    // The critic sees the world's state and, with the branch, the belief beside it: a value
    // of the world alone is biased for a policy that acts on beliefs.
    let critic_feats = if chains.is_some() {
        let beliefs = n.t.cat_rows(&bfeats);
        n.t.cat_cols(&[all, beliefs])
    } else {
        all
    };
    let after = n.t.narrow_rows(all, count, h * count);
    let rew = n.train_head(after, l.reward);
    let rewards = n.t.two_hot_mean(rew, bins());
    let cont = n.train_head(after, l.cont);
    let conts = n.t.sigmoid(cont);
    let critic_in = if cfg.backprop { critic_feats } else { n.t.detach(critic_feats) };
    let values = n.head_with(critic_in, &targets);
    let values = n.t.two_hot_mean(values, bins());
    let conts_v = n.t.value(conts).to_vec();
    let w =
        crate::imagination::continuation_weight_values(&conts_v, h, count, cfg.weight_discount());
    // The slow critic's values at the imagined steps, the critic's regulariser's targets.
    let slow_values = if cfg.slowreg > 0.0 {
        let slow = consts(n.t, slow);
        let before = n.t.narrow_rows(critic_feats, 0, h * count);
        let before = n.t.detach(before);
        let v = n.head_with(before, &slow);
        let v = n.t.two_hot_mean(v, bins());
        n.t.value(v).to_vec()
    } else {
        Vec::new()
    };
    let rewards_v = n.t.value(rewards).to_vec();
    let values_v = n.t.value(values).to_vec();
    let (rets, returns) = if cfg.backprop {
        let at = |t: &mut Tape, x: Node, k: usize| t.narrow_rows(x, k * count, count);
        let mut next = at(n.t, values, h);
        let mut rets = vec![next; h];
        for k in (0..h).rev() {
            let v = at(n.t, values, k + 1);
            let v = n.t.scale(v, (1.0 - cfg.lambda) as f32);
            let nl = n.t.scale(next, cfg.lambda as f32);
            let boot = n.t.add(v, nl);
            let c = at(n.t, conts, k);
            let cb = n.t.mul(c, boot);
            let cb = n.t.scale(cb, cfg.gamma as f32);
            let r = at(n.t, rewards, k);
            next = n.t.add(r, cb);
            rets[k] = next;
        }
        let returns = n.t.cat_rows(&rets);
        (Some(returns), n.t.value(returns).to_vec())
    } else {
        let (rv, vv, cv) = (n.t.value(rewards), &values_v, &conts_v);
        let mut returns = vec![0f32; h * count];
        for i in 0..count {
            let mut next = vv[h * count + i];
            for k in (0..h).rev() {
                let c = cv[k * count + i] as f64;
                let boot =
                    (1.0 - cfg.lambda) * vv[(k + 1) * count + i] as f64 + cfg.lambda * next as f64;
                next = (rv[k * count + i] as f64 + cfg.gamma * c * boot) as f32;
                returns[k * count + i] = next;
            }
        }
        (None, returns)
    };
    let baseline =
        (cfg.backprop && cfg.actor_baseline).then(|| n.t.narrow_rows(values, 0, h * count));
    Imagined {
        tape,
        critic_feats,
        ents,
        logps,
        rets,
        baseline,
        returns,
        values: values_v,
        slow_values,
        rewards: rewards_v,
        w,
        count,
        imagine_secs,
    }
}

/// A part's actor loss, critic loss, gradients and (with [`ImagConfig::critic_by_age`]) the
/// trained critic's values at the imagined steps.
type PartResult = (f32, f32, Vec<Option<Vec<f32>>>, Vec<f32>);

/// One part's losses at the common return scale, each weighted by the part's share of the
/// starts (so that the parts' losses and gradients add up to those of one whole batch), and
/// their gradients.
fn finish_part(
    m: &HostModel,
    mut im: Imagined<'_>,
    scale: f64,
    share: f32,
    cfg: &ImagConfig,
) -> PartResult {
    let (d, l) = (m.dims, Layout::new(m));
    let n = &mut Net { t: &mut im.tape, l, d };
    let (h, count, w) = (cfg.horizon, im.count, &im.w);
    let ent = n.t.cat_rows(&im.ents);
    let a2 = n.t.weighted_mean(ent, w.iter().map(|w| -w * cfg.entropy as f32 * share).collect());
    let a1 = match im.rets {
        Some(returns) => {
            let objective = match im.baseline {
                Some(base) => n.t.sub(returns, base),
                None => returns,
            };
            n.t.weighted_mean(objective, w.iter().map(|w| -w / scale as f32 * share).collect())
        }
        None => {
            let adv: Vec<f32> = (0..h * count)
                .map(|j| ((im.returns[j] - im.values[j]) as f64 / scale) as f32)
                .collect();
            let logp = n.t.cat_rows(&im.logps);
            n.t.weighted_mean(logp, (0..h * count).map(|j| -adv[j] * w[j] * share).collect())
        }
    };
    let actor = n.t.add(a1, a2);
    // The critic learns on the (detached) features of the imagined steps.
    let before = n.t.narrow_rows(im.critic_feats, 0, h * count);
    let before = n.t.detach(before);
    let logits = n.train_head(before, l.critic);
    let ce = n.t.softmax_xent(logits, two_hot_values(&im.returns));
    let mut critic = n.t.weighted_mean(ce, w.iter().map(|w| w * share).collect());
    if cfg.slowreg > 0.0 {
        let reg = n.t.softmax_xent(logits, two_hot_values(&im.slow_values));
        let k = cfg.slowreg as f32 * share;
        let reg = n.t.weighted_mean(reg, w.iter().map(|w| w * k).collect());
        critic = n.t.add(critic, reg);
    }
    let critic_values = if cfg.critic_by_age {
        // Off the loss: a node nothing downstream of `total` reads.
        let v = n.t.two_hot_mean(logits, bins());
        n.t.value(v).to_vec()
    } else {
        Vec::new()
    };
    let total = n.t.add(actor, critic);
    (im.tape.scalar(actor), im.tape.scalar(critic), im.tape.backward(total), critic_values)
}

/// Imagines `cfg.horizon` steps from every start and returns the actor's and critic's losses
/// and gradients (as [`crate::reference::learn::actor_critic`], whose random draws it repeats in order).
///
/// The starts are split into two parts that run on two threads when `threads > 1` (in turn
/// otherwise, with the same result): the rollouts and heads first, then, with the return
/// scale of all returns, each part's losses and backward pass; the gradients are summed.
pub fn actor_critic(
    m: &HostModel,
    params: &[Mat],
    starts: &Latents,
    ac: &mut AcState,
    cfg: &ImagConfig,
    rng: &mut SimRng,
    threads: usize,
) -> candle_core::Result<AcStep> {
    let starts = ImagStarts { world: starts.clone(), branch: None };
    actor_critic_from(m, params, &starts, ac, cfg, rng, threads)
}

/// What imagination starts from: the world's state at each start and, for the belief
/// branch ([`crate::imagination::ImagMode::Belief`]), what its anchors are taken from.
pub struct ImagStarts<'a> {
    /// The imagined world's state at each start.
    pub world: Latents,
    /// The belief branch's inputs, if the actor acts on a belief.
    pub branch: Option<BeliefBranch<'a>>,
}

impl<'a> ImagStarts<'a> {
    /// The starts of `mode` at batch rows `rows`: the delay filter's (or the posterior's)
    /// beliefs `filter` at the rows, or, for the belief branch, the posterior `post` (every row,
    /// time-major) with the branch anchored there and at `filter`, its draws keyed by `key`.
    pub fn of(
        mode: crate::imagination::ImagMode,
        batch: &'a Batch,
        rows: &'a [usize],
        post: &'a Latents,
        filter: &'a Latents,
        key: u64,
    ) -> ImagStarts<'a> {
        use crate::imagination::ImagMode;
        match mode {
            ImagMode::FilterStart | ImagMode::PosteriorStart => {
                ImagStarts { world: filter.clone(), branch: None }
            }
            ImagMode::Belief => ImagStarts {
                world: super::rows_of(post, batch, rows),
                branch: Some(BeliefBranch { batch, rows, post, filter, key }),
            },
        }
    }
}

/// The belief branch's inputs ([`belief_schedule`]).
pub struct BeliefBranch<'a> {
    /// The replayed batch (stored delays and actions).
    pub batch: &'a Batch,
    /// The starts' batch rows (batch-major `i * len + t`).
    pub rows: &'a [usize],
    /// The world model's posterior states of every row, time-major (real ticks' anchors).
    pub post: &'a Latents,
    /// The delay filter's belief at each start (the anchor while no frame has arrived).
    pub filter: &'a Latents,
    /// The key of the branch's draws (the update's; see [`crate::imagination::belief_rng`]).
    pub key: u64,
}

/// [`actor_critic`] from [`ImagStarts`]: with a belief branch the actor acts on the belief
/// and the critic sees world and belief; rewards, continuation and bootstrap stay on the
/// world. The branch draws from its own keyed streams only, so the main stream `rng` is
/// drawn exactly as without it.
pub fn actor_critic_from(
    m: &HostModel,
    params: &[Mat],
    starts: &ImagStarts<'_>,
    ac: &mut AcState,
    cfg: &ImagConfig,
    rng: &mut SimRng,
    threads: usize,
) -> candle_core::Result<AcStep> {
    let (targets, slow) = critic_constants(m, params, ac, cfg)?;
    let (count, act, groups) = (starts.world.n, m.dims.act as usize, m.dims.groups as usize);
    let schedule = starts.branch.as_ref().map(|b| {
        belief_schedule(b.batch, b.rows, cfg.max_delay, cfg.horizon, cfg.step_budget, b.key)
    });
    let draws: Vec<StepDraws> = (0..cfg.horizon)
        .map(|_| StepDraws {
            noise: (0..count * act).map(|_| rng.normal() as f32).collect(),
            uniforms: uniforms(rng, count, groups),
        })
        .collect();
    let half = count / 2;
    let ranges: Vec<std::ops::Range<usize>> =
        if half == 0 { std::iter::once(0..count).collect() } else { vec![0..half, half..count] };
    // Each part's matrix products run on its part's thread (gemm's own threads only
    // contend with the other part).
    let run = |r: std::ops::Range<usize>| {
        imagine_part(m, params, &targets, &slow, starts, schedule.as_ref(), r, &draws, cfg, 1)
    };
    let parts: Vec<Imagined<'_>> = if threads > 1 && ranges.len() == 2 {
        std::thread::scope(|s| {
            let second = s.spawn(|| run(ranges[1].clone()));
            let first = run(ranges[0].clone());
            vec![first, second.join().expect("imagination thread")]
        })
    } else {
        ranges.iter().map(|r| run(r.clone())).collect()
    };
    // The return scale and the mean return over all parts, returns step-major within each.
    let all_returns: Vec<f32> = parts.iter().flat_map(|p| p.returns.iter().copied()).collect();
    let scale = update_scale(ac, &all_returns);
    let mean_return = all_returns.iter().sum::<f32>() / all_returns.len() as f32;
    let imagine_secs = if threads > 1 {
        parts.iter().map(|p| p.imagine_secs).fold(0.0, f64::max)
    } else {
        parts.iter().map(|p| p.imagine_secs).sum()
    };
    let diagnostics = Diagnostics::of(&parts, scale, m.dims.act as usize);
    // The returns and weights of each part, kept for the critic's error by age.
    let kept: Vec<(Vec<f32>, Vec<f32>)> = if cfg.critic_by_age {
        parts.iter().map(|p| (p.returns.clone(), p.w.clone())).collect()
    } else {
        Vec::new()
    };
    let shares: Vec<f32> = parts.iter().map(|p| p.count as f32 / count as f32).collect();
    let finished: Vec<PartResult> = if threads > 1 && parts.len() == 2 {
        let mut it = parts.into_iter();
        let (p0, p1) = (it.next().expect("two parts"), it.next().expect("two parts"));
        std::thread::scope(|s| {
            let second = s.spawn(|| finish_part(m, p1, scale, shares[1], cfg));
            let first = finish_part(m, p0, scale, shares[0], cfg);
            vec![first, second.join().expect("actor-critic thread")]
        })
    } else {
        parts.into_iter().zip(&shares).map(|(p, s)| finish_part(m, p, scale, *s, cfg)).collect()
    };
    let (mut actor, mut critic) = (0.0, 0.0);
    let mut grads: Vec<Option<Vec<f32>>> = vec![None; m.vars.len()];
    let mut by_age = std::collections::BTreeMap::<AgeBucket, AgeError>::new();
    for (p, (a, c, g, values)) in finished.into_iter().enumerate() {
        actor += a;
        critic += c;
        add_grads(&mut grads, g);
        if let Some((returns, w)) = kept.get(p) {
            let (first, n) = (ranges[p].start, ranges[p].len());
            for (j, ((v, r), w)) in values.iter().zip(returns).zip(w).enumerate() {
                let (k, i) = (j / n, j % n);
                let bucket = match schedule.as_ref().map(|s| s.newest[first + i][k]) {
                    Some(Anchor::Tick(o)) => AgeBucket::Age((k as i64 - o) as u32),
                    Some(Anchor::Filter) => AgeBucket::NoFrame,
                    None => AgeBucket::NoBranch,
                };
                let one = AgeError::step(bucket, *w as f64, (v - r) as f64 / scale);
                by_age.entry(bucket).and_modify(|s| s.add(&one)).or_insert(one);
            }
        }
    }
    let critic_by_age = by_age.into_values().collect();
    Ok(AcStep {
        actor,
        critic,
        grads,
        mean_return,
        scale,
        imagine_secs,
        diagnostics,
        critic_by_age,
    })
}

/// The critic parameters the returns bootstrap from (with fast targets the critic being
/// trained, held constant; else the slow critic) and the slow critic's, as matrices.
fn critic_constants(
    m: &HostModel,
    params: &[Mat],
    ac: &AcState,
    cfg: &ImagConfig,
) -> candle_core::Result<(Vec<Mat>, Vec<Mat>)> {
    let slow: Vec<Mat> = ac
        .slow
        .iter()
        .map(|t| {
            let (r, c) = t.dims2()?;
            Ok(Mat::new(r, c, t.flatten_all()?.to_vec1::<f32>()?))
        })
        .collect::<candle_core::Result<_>>()?;
    let targets = if cfg.fast_targets {
        let at = Layout::new(m).critic;
        params[at..at + m.heads.tensors()].to_vec()
    } else {
        slow.clone()
    };
    Ok((targets, slow))
}

/// Adds the gradients `part` into `total` (both indexed like [`HostModel::vars`]; a missing
/// entry is no gradient).
pub fn add_grads(total: &mut [Option<Vec<f32>>], part: Vec<Option<Vec<f32>>>) {
    for (total, part) in total.iter_mut().zip(part) {
        match (total.as_mut(), part) {
            (Some(t), Some(p)) => t.iter_mut().zip(&p).for_each(|(t, p)| *t += p),
            (None, Some(p)) => *total = Some(p),
            _ => {}
        }
    }
}

/// What an actor-critic step shows of the policy and of the imagination it learns from.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Diagnostics {
    /// Mean entropy of the actor's Gaussian before the clamp, nats per action vector.
    pub entropy: f32,
    /// Mean of the normalised advantages `(R - V) / S`.
    pub adv_mean: f32,
    /// Standard deviation of the normalised advantages.
    pub adv_std: f32,
    /// Mean reward the reward head predicts per imagined step.
    pub imag_reward: f32,
}

impl Diagnostics {
    fn of(parts: &[Imagined<'_>], scale: f64, act: usize) -> Diagnostics {
        let (mut ent, mut n_ent) = (0f64, 0usize);
        let (mut rew, mut n_rew) = (0f64, 0usize);
        let mut adv = Vec::new();
        for p in parts {
            for e in &p.ents {
                let v = p.tape.value(*e);
                ent += v.iter().map(|x| *x as f64).sum::<f64>();
                n_ent += v.len();
            }
            rew += p.rewards.iter().map(|x| *x as f64).sum::<f64>();
            n_rew += p.rewards.len();
            adv.extend(p.returns.iter().zip(&p.values).map(|(r, v)| (r - v) as f64 / scale));
        }
        // A Gaussian's entropy: sum of log std plus half of ln(2 pi e) per dimension.
        let gauss = 0.5 * act as f64 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
        let mean = |s: f64, n: usize| if n == 0 { 0.0 } else { s / n as f64 };
        let adv_mean = mean(adv.iter().sum(), adv.len());
        let adv_var = mean(adv.iter().map(|a| (a - adv_mean).powi(2)).sum(), adv.len());
        Diagnostics {
            entropy: (mean(ent, n_ent) + gauss) as f32,
            adv_mean: adv_mean as f32,
            adv_std: adv_var.sqrt() as f32,
            imag_reward: mean(rew, n_rew) as f32,
        }
    }
}

/// The replay critic loss and its gradients (as [`crate::reference::learn::replay_critic_loss`]) at the
/// world model's posterior states `post` (time-major, as [`WorldStep::post`](super::WorldStep::post)).
pub fn replay_critic(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    post: &Latents,
    ac: &AcState,
    cfg: &ImagConfig,
    threads: usize,
) -> candle_core::Result<(f32, Vec<Option<Vec<f32>>>)> {
    let (targets, slow) = critic_constants(m, params, ac, cfg)?;
    let l = Layout::new(m);
    let mut tape = Tape::new(params, trainable(m, |n| n.starts_with("critic.")), threads);
    let mut n = Net { t: &mut tape, l, d: m.dims };
    let rows = batch.b * batch.len;
    let (tdim, zdim) = (m.dims.deter as usize, m.dims.stoch() as usize);
    let deter = n.t.leaf(rows, tdim, post.deter[..rows * tdim].to_vec());
    let stoch = n.t.leaf(rows, zdim, post.stoch[..rows * zdim].to_vec());
    let feat = n.t.cat_cols(&[deter, stoch]);
    let consts = |t: &mut Tape<'_>, p: &[Mat]| -> Vec<Node> {
        p.iter().map(|m| t.leaf(m.rows, m.cols, m.data.clone())).collect()
    };
    let target = consts(n.t, &targets);
    let v = n.head_with(feat, &target);
    let v = n.t.two_hot_mean(v, bins());
    let values = n.t.value(v).to_vec();
    let (ret, w) = crate::imagination::replay_returns(&values, batch, cfg.gamma, cfg.lambda);
    let logits = n.train_head(feat, l.critic);
    let ce = n.t.softmax_xent(logits, two_hot_values(&ret));
    let k = cfg.repval as f32;
    let mut loss = n.t.weighted_mean(ce, w.iter().map(|w| w * k).collect());
    if cfg.slowreg > 0.0 {
        let slow = consts(n.t, &slow);
        let sv = n.head_with(feat, &slow);
        let sv = n.t.two_hot_mean(sv, bins());
        let sv = n.t.value(sv).to_vec();
        let reg = n.t.softmax_xent(logits, two_hot_values(&sv));
        let k = (cfg.repval * cfg.slowreg) as f32;
        let reg = n.t.weighted_mean(reg, w.iter().map(|w| w * k).collect());
        loss = n.t.add(loss, reg);
    }
    Ok((tape.scalar(loss), tape.backward(loss)))
}

fn update_scale(ac: &mut AcState, returns: &[f32]) -> f64 {
    crate::imagination::update_return_scale(ac, returns)
}

/// The belief branch of one part's starts: chains of belief states, each rolled with the
/// prior from one anchor (a real tick's posterior, an imagined world state, or the filter's
/// belief), kept only while its anchor is or will be a start's newest arrived frame. Every
/// live chain of the part takes one batched prior step per imagined step.
struct Chains {
    /// The part's first start (global index: the key of the draws).
    first: usize,
    /// Each local start's anchor at every step (`0..=horizon`).
    newest: Vec<Vec<Anchor>>,
    /// Each chain's local start, anchor, first step alive and last step used.
    start_of: Vec<usize>,
    anchor: Vec<Anchor>,
    birth: Vec<usize>,
    last: Vec<usize>,
    /// The chains alive at the current step, in the row order of `deter` and `stoch`.
    live: Vec<usize>,
    deter: Node,
    stoch: Node,
    key: u64,
    groups: usize,
}

impl Chains {
    /// The chains of starts `range` and their states at the start's tick (real anchors are
    /// rolled to it with the replayed actions, forward only: they are constants).
    fn new(
        n: &mut Net<'_, '_>,
        params: &[Mat],
        b: &BeliefBranch<'_>,
        sched: &BeliefSchedule,
        range: std::ops::Range<usize>,
    ) -> Chains {
        let (tdim, zdim, groups) = (n.d.deter as usize, n.d.stoch() as usize, n.d.groups as usize);
        let (bsz, len) = (b.batch.b, b.batch.len);
        let newest: Vec<Vec<Anchor>> = sched.newest[range.clone()].to_vec();
        let (mut start_of, mut anchor, mut birth, mut last) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (s, steps) in newest.iter().enumerate() {
            let mut mine: Vec<Anchor> = Vec::new();
            for (k, a) in steps.iter().enumerate() {
                match mine.iter().position(|x| x == a) {
                    Some(c) => {
                        let base = last.len() - mine.len();
                        last[base + c] = k;
                    }
                    None => {
                        mine.push(*a);
                        start_of.push(s);
                        anchor.push(*a);
                        birth.push(match a {
                            Anchor::Tick(o) if *o > 0 => *o as usize,
                            _ => 0,
                        });
                        last.push(k);
                    }
                }
            }
        }
        // States at the start's tick of the chains alive at step 0, forward only.
        let live: Vec<usize> = (0..anchor.len()).filter(|&c| birth[c] == 0).collect();
        let mut sd = Vec::with_capacity(live.len() * tdim);
        let mut sz = Vec::with_capacity(live.len() * zdim);
        for &c in &live {
            let g = range.start + start_of[c];
            let (i, t) = (b.rows[g] / len, b.rows[g] % len);
            let (src, row) = match anchor[c] {
                Anchor::Filter => (b.filter, g),
                Anchor::Tick(o) => (b.post, (t as i64 + o) as usize * bsz + i),
            };
            sd.extend_from_slice(&src.deter[row * tdim..(row + 1) * tdim]);
            sz.extend_from_slice(&src.stoch[row * zdim..(row + 1) * zdim]);
        }
        let oldest = live
            .iter()
            .filter_map(|&c| match anchor[c] {
                Anchor::Tick(o) => Some(o),
                Anchor::Filter => None,
            })
            .min()
            .unwrap_or(0);
        if oldest < 0 {
            let mut tape = Tape::new(params, vec![false; params.len()], 1);
            let mut f = Net { t: &mut tape, l: n.l, d: n.d };
            for q in oldest + 1..=0 {
                // The chains anchored before tick t + q step into it.
                let rolling: Vec<usize> = (0..live.len())
                    .filter(|&r| matches!(anchor[live[r]], Anchor::Tick(o) if o < q))
                    .collect();
                let step_of = |r: usize| {
                    let g = range.start + start_of[live[r]];
                    let (i, t) = (b.rows[g] / len, b.rows[g] % len);
                    &b.batch.steps[i * len + (t as i64 + q) as usize]
                };
                let acts: Vec<f32> =
                    rolling.iter().flat_map(|&r| step_of(r).prev_action.clone()).collect();
                let u: Vec<Vec<f32>> = rolling
                    .iter()
                    .map(|&r| belief_uniforms(b.key, range.start + start_of[live[r]], q, groups))
                    .collect();
                let rows = rolling.len();
                let dn = f.t.leaf(rows, tdim, gather(&sd, tdim, rolling.iter().copied()));
                let zn = f.t.leaf(rows, zdim, gather(&sz, zdim, rolling.iter().copied()));
                let a = f.t.leaf(rows, n.d.act as usize, acts);
                let (hn, znext) = prior_step(&mut f, dn, zn, a, &u);
                let (hv, zv) = (f.t.value(hn), f.t.value(znext));
                for (j, &r) in rolling.iter().enumerate() {
                    sd[r * tdim..(r + 1) * tdim].copy_from_slice(&hv[j * tdim..(j + 1) * tdim]);
                    sz[r * zdim..(r + 1) * zdim].copy_from_slice(&zv[j * zdim..(j + 1) * zdim]);
                }
            }
        }
        let deter = n.t.leaf(live.len(), tdim, sd);
        let stoch = n.t.leaf(live.len(), zdim, sz);
        Chains {
            first: range.start,
            newest,
            start_of,
            anchor,
            birth,
            last,
            live,
            deter,
            stoch,
            key: b.key,
            groups,
        }
    }

    /// The features of every start's belief at step `k` (one row per start).
    fn belief(&self, n: &mut Net<'_, '_>, k: usize) -> Node {
        let rows: Vec<usize> = self
            .newest
            .iter()
            .enumerate()
            .map(|(s, steps)| {
                self.live
                    .iter()
                    .position(|&c| self.start_of[c] == s && self.anchor[c] == steps[k])
                    .expect("the newest anchor's chain is alive")
            })
            .collect();
        let d = n.t.gather_rows(self.deter, &rows);
        let z = n.t.gather_rows(self.stoch, &rows);
        n.t.cat_cols(&[d, z])
    }

    /// Steps the chains still needed from step `k` to `k + 1` with the starts' actions
    /// `action`, and starts those anchored at the world's new state (`deter`, `stoch`).
    fn step(
        &mut self,
        n: &mut Net<'_, '_>,
        k: usize,
        action: Node,
        deter: Node,
        stoch: Node,
        detach: bool,
    ) {
        let keep: Vec<usize> =
            (0..self.live.len()).filter(|&r| self.last[self.live[r]] > k).collect();
        let born: Vec<usize> = (0..self.anchor.len()).filter(|&c| self.birth[c] == k + 1).collect();
        let (mut ds, mut zs) = (Vec::new(), Vec::new());
        if !keep.is_empty() {
            let dn = n.t.gather_rows(self.deter, &keep);
            let zn = n.t.gather_rows(self.stoch, &keep);
            let starts: Vec<usize> = keep.iter().map(|&r| self.start_of[self.live[r]]).collect();
            let a = n.t.gather_rows(action, &starts);
            let u: Vec<Vec<f32>> = starts
                .iter()
                .map(|&s| belief_uniforms(self.key, self.first + s, k as i64 + 1, self.groups))
                .collect();
            let (h, z) = prior_step(n, dn, zn, a, &u);
            ds.push(h);
            zs.push(z);
        }
        if !born.is_empty() {
            let starts: Vec<usize> = born.iter().map(|&c| self.start_of[c]).collect();
            ds.push(n.t.gather_rows(deter, &starts));
            zs.push(n.t.gather_rows(stoch, &starts));
        }
        let mut live: Vec<usize> = keep.iter().map(|&r| self.live[r]).collect();
        live.extend(born);
        self.live = live;
        self.deter = if ds.len() == 1 { ds[0] } else { n.t.cat_rows(&ds) };
        self.stoch = if zs.len() == 1 { zs[0] } else { n.t.cat_rows(&zs) };
        if detach {
            self.deter = n.t.detach(self.deter);
            self.stoch = n.t.detach(self.stoch);
        }
    }
}

/// One prior step: the transition with `action`, the prior's sample drawn with `u`.
pub(super) fn prior_step(
    n: &mut Net<'_, '_>,
    deter: Node,
    stoch: Node,
    action: Node,
    u: &[Vec<f32>],
) -> (Node, Node) {
    let next = n.transition(deter, stoch, action);
    let prior = n.head(next, n.l.prior);
    let prior = n.probs(prior);
    (next, n.stoch(prior, HostSampling::Sample, Some(u)))
}
