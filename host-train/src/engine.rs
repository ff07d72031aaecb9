//! One training update on the [`crate::tape`]: the world-model loss, the delay-aware beliefs of
//! the imagination starts, and the imagination actor-critic, with the same equations, the same
//! random draws in the same order and the same outputs as the candle implementation in
//! [`crate::learn`] and [`crate::belief`] (which stays as the oracle the tests compare with).
//!
//! Layout: the world-model pass is time-major (row `t * b + i`), so step `t`'s rows are one
//! contiguous block; everything outside the recurrence runs once on all `b * len` rows: the
//! encoder, the embedding's half of the posterior's first layer, the prior head, the decoder,
//! reward and continuation heads, and the losses. Inside the recurrence a step is three matrix
//! products (transition input, the three GRU gates at once, the posterior's deterministic half)
//! and one for the posterior logits.

use crate::belief::BeliefKind;
use crate::learn::{AcState, ImagConfig, bins, two_hot_values, uniforms};
use crate::losses::{DYN_SCALE, FREE_NATS, REP_SCALE, WorldLoss};
use crate::model::{HostModel, HostSampling};
use crate::replay::Batch;
use crate::tape::{Mat, Node, Tape};
use filter_core::{Dims, math};
use firmware_sim::rng::SimRng;

/// Where each layer's first tensor sits in [`HostModel::names`]. A dense layer is
/// `w, ln.g, ln.b`; a head is `w1, ln.g, ln.b, w2, b2` (that order, as in the blob).
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    obs_shift: usize,
    obs_scale: usize,
    enc: usize,
    img: usize,
    gru: usize,
    prior: usize,
    post: usize,
    actor: usize,
    dec: usize,
    reward: usize,
    cont: usize,
    critic: usize,
    /// Hidden layers of the training-only heads (reward, continuation, critic).
    head_layers: usize,
}

impl Layout {
    /// The layout of a model's parameter list.
    pub fn new(m: &HostModel) -> Layout {
        let at = |name: &str| {
            m.names.iter().position(|n| n == name).unwrap_or_else(|| panic!("no parameter {name}"))
        };
        Layout {
            obs_shift: at("obs.shift"),
            obs_scale: at("obs.scale"),
            enc: at("enc.w"),
            img: at("img.w"),
            gru: at("gru.w"),
            prior: at("prior.w1"),
            post: at("post.w1"),
            actor: at("actor.w1"),
            dec: at("dec.w1"),
            reward: at("reward.w1"),
            cont: at("cont.w1"),
            critic: at("critic.w1"),
            head_layers: m.heads.layers,
        }
    }
}

/// The model's parameter values, in [`HostModel::vars`] order.
pub fn snapshot(m: &HostModel) -> candle_core::Result<Vec<Mat>> {
    m.vars
        .iter()
        .map(|v| {
            let (r, c) = v.as_tensor().dims2()?;
            Ok(Mat::new(r, c, v.as_tensor().flatten_all()?.to_vec1::<f32>()?))
        })
        .collect()
}

/// Rounds the device's weight matrices in `params` (a [`snapshot`]) to the values an int8
/// blob stores, `scale * q` row by row with filter-core's rule
/// ([`filter_core::writer::int8_row_scale`], [`filter_core::writer::int8_code`]), so that
/// `export --weights int8` of the same weights gives these values bit for bit. Quantisation-
/// aware training takes an update's losses at these values and applies the gradients to the
/// `f32` weights unchanged (the straight-through estimator: rounding counts as the identity
/// in the backward pass). Vectors and the training-only tensors stay as they are.
pub fn round_device_matrices_to_int8(params: &mut [Mat]) -> Result<(), String> {
    let device = filter_core::blob::TENSOR_NAMES.len();
    for (idx, m) in params.iter_mut().enumerate().take(device) {
        if !filter_core::blob::is_weight_matrix(idx) || m.cols == 0 {
            continue;
        }
        for row in m.data.chunks_exact_mut(m.cols) {
            let scale = filter_core::writer::int8_row_scale(row.iter().copied()).map_err(|e| {
                format!(
                    "{}: {e} (did training diverge?)",
                    filter_core::blob::TENSOR_NAMES.get(idx).copied().unwrap_or("?")
                )
            })?;
            for w in row.iter_mut() {
                *w = scale * f32::from(filter_core::writer::int8_code(*w, scale));
            }
        }
    }
    Ok(())
}

/// Which parameters a loss trains.
pub fn trainable(m: &HostModel, pick: impl Fn(&str) -> bool) -> Vec<bool> {
    m.names.iter().map(|n| pick(n)).collect()
}

/// The model's layers on a tape.
struct Net<'t, 'p> {
    t: &'t mut Tape<'p>,
    l: Layout,
    d: Dims,
}

impl Net<'_, '_> {
    /// `silu(LN(x w^T))` with the layer at `base`, reading `w`'s columns from `col0`.
    fn dense(&mut self, x: Node, base: usize, col0: usize) -> Node {
        let w = self.t.param(base);
        let y = self.t.matmul_t(x, w, col0);
        self.ln_silu(y, base + 1)
    }

    fn ln_silu(&mut self, y: Node, gain: usize) -> Node {
        let (g, b) = (self.t.param(gain), self.t.param(gain + 1));
        let y = self.t.layer_norm(y, g, b, math::LN_EPS);
        self.t.silu(y)
    }

    /// A head's logits `silu(LN(x w1^T)) w2^T + b2`.
    fn head(&mut self, x: Node, base: usize) -> Node {
        let h = self.dense(x, base, 0);
        let (w2, b2) = (self.t.param(base + 3), self.t.param(base + 4));
        let y = self.t.matmul_t(h, w2, 0);
        self.t.add_bias(y, b2)
    }

    /// A training-only head (reward, continuation, critic) at `base`: `head_layers` hidden
    /// layers of three tensors each, then the output `w2, b2`.
    fn train_head(&mut self, x: Node, base: usize) -> Node {
        let mut h = x;
        for k in 0..self.l.head_layers {
            h = self.dense(h, base + 3 * k, 0);
        }
        let out = base + 3 * self.l.head_layers;
        let (w2, b2) = (self.t.param(out), self.t.param(out + 1));
        let y = self.t.matmul_t(h, w2, 0);
        self.t.add_bias(y, b2)
    }

    /// A training-only head with explicit (constant) parameters in
    /// [`crate::model::HeadShape::names`] order (the slow critic, a frozen copy of the critic).
    fn head_with(&mut self, x: Node, p: &[Node]) -> Node {
        let hidden = (p.len() - 2) / 3;
        let mut h = x;
        for k in 0..hidden {
            let y = self.t.matmul_t(h, p[3 * k], 0);
            let y = self.t.layer_norm(y, p[3 * k + 1], p[3 * k + 2], math::LN_EPS);
            h = self.t.silu(y);
        }
        let y = self.t.matmul_t(h, p[3 * hidden], 0);
        self.t.add_bias(y, p[3 * hidden + 1])
    }

    /// The GRU transition `h_t` from `(h_{t-1}, z_{t-1}, a_{t-1})`.
    fn transition(&mut self, deter: Node, stoch: Node, action: Node) -> Node {
        let xin = self.t.cat_cols(&[stoch, action]);
        let x = self.dense(xin, self.l.img, 0);
        let gin = self.t.cat_cols(&[x, deter]);
        let w = self.t.param(self.l.gru);
        let g = self.t.matmul_t(gin, w, 0);
        let (lg, lb) = (self.t.param(self.l.gru + 1), self.t.param(self.l.gru + 2));
        let g = self.t.layer_norm(g, lg, lb, math::LN_EPS);
        self.t.gru(g, deter)
    }

    /// Posterior logits from `h` and the embedding's precomputed half of the first layer.
    fn post_logits(&mut self, deter: Node, embed_part: Node) -> Node {
        let w = self.t.param(self.l.post);
        let y = self.t.matmul_t(deter, w, 0);
        let y = self.t.add(y, embed_part);
        let h = self.ln_silu(y, self.l.post + 1);
        let (w2, b2) = (self.t.param(self.l.post + 3), self.t.param(self.l.post + 4));
        let y = self.t.matmul_t(h, w2, 0);
        self.t.add_bias(y, b2)
    }

    /// `embed w1[:, deter..]^T`: the embedding's half of the posterior's first layer.
    fn embed_part(&mut self, embed: Node) -> Node {
        let w = self.t.param(self.l.post);
        self.t.matmul_t(embed, w, self.d.deter as usize)
    }

    fn probs(&mut self, logits: Node) -> Node {
        self.t.probs(logits, self.d.classes as usize, math::UNIMIX)
    }

    /// The stochastic state from probabilities (straight-through for one-hot modes).
    fn stoch(&mut self, probs: Node, mode: HostSampling, u: Option<&[Vec<f32>]>) -> Node {
        if mode == HostSampling::Probs {
            return probs;
        }
        let hard = one_hot(self.t.value(probs), self.d.classes as usize, mode, u);
        self.t.straight_through(probs, hard)
    }
}

/// One-hot picks per group of `classes` (inverse-CDF samples from `u[row][group]`, or argmax).
fn one_hot(p: &[f32], classes: usize, mode: HostSampling, u: Option<&[Vec<f32>]>) -> Vec<f32> {
    let mut out = vec![0f32; p.len()];
    let groups_per_row = u.and_then(|u| u.first()).map_or(0, |r| r.len()).max(1);
    for (k, group) in p.chunks_exact(classes).enumerate() {
        let pick = match (mode, u) {
            (HostSampling::Sample, Some(u)) => {
                filter_core::model::sample_index(group, u[k / groups_per_row][k % groups_per_row])
            }
            _ => filter_core::model::argmax(group),
        };
        out[k * classes + pick] = 1.0;
    }
    out
}

/// `symlog((o - shift) / scale)` row by row, as [`HostModel::prepare_obs`].
fn prepare(obs: &[f32], shift: &[f32], scale: &[f32]) -> Vec<f32> {
    let o = shift.len();
    obs.iter()
        .enumerate()
        .map(|(i, v)| {
            let x = (v - shift[i % o]) / scale[i % o];
            if x == 0.0 { 0.0 } else { x.signum() * (x.abs() + 1.0).ln() }
        })
        .collect()
}

/// The world model's update: gradients and what the beliefs reuse.
pub struct WorldStep {
    /// Total loss.
    pub loss: f32,
    /// The loss parts (means).
    pub parts: WorldLoss,
    /// Gradients of the world-model parameters ([`HostModel::vars`] order).
    pub grads: Vec<Option<Vec<f32>>>,
    /// Encoder embeddings, time-major `[len * b, hidden]`.
    pub embed: Vec<f32>,
    /// The posterior states of the pass, time-major.
    pub post: Latents,
    /// The uniforms of each posterior sample, `[i * len + t][group]` (as
    /// [`crate::learn::WorldOut::draws`]).
    pub draws: Vec<Vec<f32>>,
}

fn time_major(batch: &Batch) -> impl Iterator<Item = &crate::replay::Step> {
    (0..batch.len).flat_map(move |t| (0..batch.b).map(move |i| &batch.steps[i * batch.len + t]))
}

/// The world-model loss and its gradients (as [`crate::learn::world_loss`], whose random draws
/// it repeats in order).
pub fn world_step(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    rng: &mut SimRng,
    threads: usize,
) -> WorldStep {
    let (tape, loss, mut step) = world_forward(m, params, batch, rng, threads);
    step.grads = tape.backward(loss);
    step
}

/// The world-model pass without its backward pass: the tape, the loss node and the step's
/// outputs (`grads` empty), so that the backward pass can run beside the beliefs.
pub fn world_forward<'p>(
    m: &HostModel,
    params: &'p [Mat],
    batch: &Batch,
    rng: &mut SimRng,
    threads: usize,
) -> (Tape<'p>, Node, WorldStep) {
    let (d, l) = (m.dims, Layout::new(m));
    let (b, len) = (batch.b, batch.len);
    let rows = b * len;
    let (tdim, zdim, odim, adim) =
        (d.deter as usize, d.stoch() as usize, d.obs as usize, d.act as usize);
    let mut tape = Tape::new(params, trainable(m, HostModel::is_world_model), threads);
    let mut n = Net { t: &mut tape, l, d };
    let obs: Vec<f32> = time_major(batch).flat_map(|s| s.obs.iter().copied()).collect();
    let target = prepare(&obs, &params[l.obs_shift].data, &params[l.obs_scale].data);
    let x = n.t.leaf(rows, odim, target.clone());
    let embed = n.dense(x, l.enc, 0);
    let embed_part = n.embed_part(embed);
    let mut deter = n.t.leaf(b, tdim, vec![0.0; b * tdim]);
    let mut stoch = n.t.leaf(b, zdim, vec![0.0; b * zdim]);
    let (mut deters, mut stochs, mut posts) = (Vec::new(), Vec::new(), Vec::new());
    let mut draws = vec![Vec::new(); rows];
    for t in 0..len {
        let step = |i: usize| &batch.steps[i * len + t];
        let keep: Vec<f32> = (0..b).map(|i| if step(i).is_first { 0.0 } else { 1.0 }).collect();
        if keep.contains(&0.0) {
            deter = n.t.scale_rows(deter, keep.clone());
            stoch = n.t.scale_rows(stoch, keep.clone());
        }
        let a: Vec<f32> = (0..b)
            .flat_map(|i| {
                let k = keep[i];
                step(i).prev_action.iter().map(move |v| v * k)
            })
            .collect();
        let a = n.t.leaf(b, adim, a);
        let h = n.transition(deter, stoch, a);
        let ep = n.t.narrow_rows(embed_part, t * b, b);
        let logits = n.post_logits(h, ep);
        let post = n.probs(logits);
        let u = uniforms(rng, b, d.groups as usize);
        stoch = n.stoch(post, HostSampling::Sample, Some(&u));
        for (i, ui) in u.into_iter().enumerate() {
            draws[i * len + t] = ui;
        }
        deter = h;
        deters.push(deter);
        stochs.push(stoch);
        posts.push(post);
    }
    let deter_all = n.t.cat_rows(&deters);
    let stoch_all = n.t.cat_rows(&stochs);
    let post_all = n.t.cat_rows(&posts);
    let prior_logits = n.head(deter_all, l.prior);
    let prior_all = n.probs(prior_logits);
    let feat = n.t.cat_cols(&[deter_all, stoch_all]);
    let post_sg = n.t.detach(post_all);
    let prior_sg = n.t.detach(prior_all);
    let dyn_kl = n.t.kl(post_sg, prior_all);
    let rep_kl = n.t.kl(post_all, prior_sg);
    let dyn_free = n.t.at_least(dyn_kl, FREE_NATS);
    let dyn_loss = n.t.mean(dyn_free);
    let rep_free = n.t.at_least(rep_kl, FREE_NATS);
    let rep_loss = n.t.mean(rep_free);
    let dec = n.head(feat, l.dec);
    let dec = n.t.sq_err(dec, target);
    let dec = n.t.mean(dec);
    let rewards: Vec<f32> = time_major(batch).map(|s| s.prev_reward).collect();
    let rew = n.train_head(feat, l.reward);
    let rew = n.t.softmax_xent(rew, two_hot_values(&rewards));
    let rew = n.t.mean(rew);
    let cont_target: Vec<f32> =
        time_major(batch).map(|s| if s.is_terminal { 0.0 } else { 1.0 }).collect();
    let cont = n.train_head(feat, l.cont);
    let cont = n.t.bce_logits(cont, cont_target);
    let cont = n.t.mean(cont);
    let a = n.t.add(dec, rew);
    let a = n.t.add(a, cont);
    let dl = n.t.scale(dyn_loss, DYN_SCALE);
    let rl = n.t.scale(rep_loss, REP_SCALE);
    let kls = n.t.add(dl, rl);
    let loss = n.t.add(a, kls);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let parts = WorldLoss {
        dec: tape.scalar(dec),
        rew: tape.scalar(rew),
        cont: tape.scalar(cont),
        dyn_kl: mean(tape.value(dyn_kl)),
        rep_kl: mean(tape.value(rep_kl)),
    };
    let step = WorldStep {
        loss: tape.scalar(loss),
        parts,
        grads: Vec::new(),
        embed: tape.value(embed).to_vec(),
        post: Latents {
            deter: tape.value(deter_all).to_vec(),
            stoch: tape.value(stoch_all).to_vec(),
            n: rows,
        },
        draws,
    };
    (tape, loss, step)
}

/// The world-model step and the beliefs of `starts` imagination starts drawn from its rows
/// (as [`world_step`], [`crate::belief::pick_rows`] and [`beliefs`] in turn, same random
/// draws), with the world model's backward pass on a second thread beside the beliefs when
/// `threads > 1`; also the seconds the beliefs took.
#[allow(clippy::too_many_arguments)]
pub fn world_step_and_starts(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    kind: BeliefKind,
    sampling: HostSampling,
    starts: usize,
    rng: &mut SimRng,
    threads: usize,
) -> (WorldStep, Latents, f64) {
    let (tape, loss, mut step) = world_forward(m, params, batch, rng, 1);
    let rows = crate::belief::pick_rows(batch.b * batch.len, starts, rng);
    let timed_beliefs = |step: &WorldStep| {
        let clock = std::time::Instant::now();
        let latents = beliefs(m, params, batch, step, kind, sampling, &rows);
        (latents, clock.elapsed().as_secs_f64())
    };
    if threads > 1 {
        let (grads, (latents, secs)) = std::thread::scope(|s| {
            let backward = s.spawn(|| tape.backward(loss));
            let latents = timed_beliefs(&step);
            (backward.join().expect("world-model backward thread"), latents)
        });
        step.grads = grads;
        (step, latents, secs)
    } else {
        step.grads = tape.backward(loss);
        let (latents, secs) = timed_beliefs(&step);
        (step, latents, secs)
    }
}

/// A batch of latent states as plain rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Latents {
    /// `[n, deter]`.
    pub deter: Vec<f32>,
    /// `[n, stoch]`.
    pub stoch: Vec<f32>,
    /// Rows.
    pub n: usize,
}

/// One forward step for `r` rows where row `k` uses the posterior iff `mask[k]`.
#[allow(clippy::too_many_arguments)]
fn masked_step(
    n: &mut Net<'_, '_>,
    deter: Node,
    stoch: Node,
    action: Vec<f32>,
    embed: Vec<f32>,
    mask: &[bool],
    sampling: HostSampling,
    u: &[Vec<f32>],
) -> (Node, Node) {
    let r = mask.len();
    let a = n.t.leaf(r, n.d.act as usize, action);
    let h = n.transition(deter, stoch, a);
    let (zdim, tdim, hdim) = (n.d.stoch() as usize, n.d.deter as usize, n.d.hidden as usize);
    let mut logits = vec![0f32; r * zdim];
    // Each head runs on the rows that use it only (forward only: the rows are copied out).
    for posterior in [false, true] {
        let pick: Vec<usize> = (0..r).filter(|k| mask[*k] == posterior).collect();
        if pick.is_empty() {
            continue;
        }
        let hv = n.t.value(h);
        let rows: Vec<f32> =
            pick.iter().flat_map(|k| hv[k * tdim..(k + 1) * tdim].to_vec()).collect();
        let hs = n.t.leaf(pick.len(), tdim, rows);
        let p = if posterior {
            let e: Vec<f32> =
                pick.iter().flat_map(|k| embed[k * hdim..(k + 1) * hdim].to_vec()).collect();
            let e = n.t.leaf(pick.len(), hdim, e);
            let ep = n.embed_part(e);
            n.post_logits(hs, ep)
        } else {
            n.head(hs, n.l.prior)
        };
        let pv = n.t.value(p);
        for (j, k) in pick.iter().enumerate() {
            logits[k * zdim..(k + 1) * zdim].copy_from_slice(&pv[j * zdim..(j + 1) * zdim]);
        }
    }
    let logits = n.t.leaf(r, zdim, logits);
    let probs = n.probs(logits);
    let z = n.stoch(probs, sampling, Some(u));
    (h, z)
}

/// The beliefs at batch rows `rows` (batch-major `i * len + t`), as
/// [`crate::belief::beliefs`] (same acceptance rules, recursion and random draws), computed
/// forward only from the world-model step's embeddings, posteriors and draws. `params` must
/// be the parameters that step ran with: then the final chain (posterior where a frame was
/// ever usable, prior where it was lost) is the world model's posterior chain until a
/// sequence's first lost frame, and only the sequences past one are stepped.
#[allow(clippy::too_many_arguments)]
pub fn beliefs(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    wm: &WorldStep,
    kind: BeliefKind,
    sampling: HostSampling,
    rows: &[usize],
) -> Latents {
    let (b, len) = (batch.b, batch.len);
    let (tdim, zdim, hdim, adim) = (
        m.dims.deter as usize,
        m.dims.stoch() as usize,
        m.dims.hidden as usize,
        m.dims.act as usize,
    );
    let tm = |row: usize| (row % len) * b + row / len;
    let select = |x: &Latents, rows: &[usize]| Latents {
        deter: rows
            .iter()
            .flat_map(|r| x.deter[tm(*r) * tdim..(tm(*r) + 1) * tdim].to_vec())
            .collect(),
        stoch: rows
            .iter()
            .flat_map(|r| x.stoch[tm(*r) * zdim..(tm(*r) + 1) * zdim].to_vec())
            .collect(),
        n: rows.len(),
    };
    let BeliefKind::Delayed(d) = kind else {
        return select(&wm.post, rows);
    };
    let d = d as usize;
    let mut tape = Tape::new(params, vec![false; params.len()], 1);
    let mut n = Net { t: &mut tape, l: Layout::new(m), d: m.dims };
    let draws = &wm.draws;
    let step = |i: usize, t: usize| &batch.steps[i * len + t];
    let usable = |i: usize, tau: usize, by: usize| -> bool {
        step(i, tau).delay.is_some_and(|dl| dl as usize <= d && tau + dl as usize <= by)
    };
    let embed_row = |i: usize, t: usize| &wm.embed[(t * b + i) * hdim..(t * b + i + 1) * hdim];
    // The final chain (time-major): the world model's chain while a sequence has lost no
    // frame since its start (same parameters, inputs and draws); stepped past a loss. With
    // sampling other than the world model's, every sequence is stepped.
    let mut chain = wm.post.clone();
    let mut diverged = vec![sampling != HostSampling::Sample; b];
    for t in 0..len {
        for (i, div) in diverged.iter_mut().enumerate() {
            if step(i, t).is_first && sampling == HostSampling::Sample {
                *div = false;
            }
            if step(i, t).delay.is_none_or(|dl| dl as usize > d) {
                *div = true;
            }
        }
        let live: Vec<usize> = (0..b).filter(|i| diverged[*i]).collect();
        if live.is_empty() {
            continue;
        }
        let keep: Vec<f32> =
            live.iter().map(|i| if t == 0 || step(*i, t).is_first { 0.0 } else { 1.0 }).collect();
        let prev = |x: &[f32], w: usize, i: usize, k: f32| -> Vec<f32> {
            if k == 0.0 {
                vec![0.0; w]
            } else {
                x[((t - 1) * b + i) * w..((t - 1) * b + i + 1) * w].to_vec()
            }
        };
        let pd: Vec<f32> =
            live.iter().zip(&keep).flat_map(|(i, k)| prev(&chain.deter, tdim, *i, *k)).collect();
        let pz: Vec<f32> =
            live.iter().zip(&keep).flat_map(|(i, k)| prev(&chain.stoch, zdim, *i, *k)).collect();
        let a: Vec<f32> = live
            .iter()
            .zip(&keep)
            .flat_map(|(i, k)| step(*i, t).prev_action.iter().map(|v| v * k).collect::<Vec<_>>())
            .collect();
        let e: Vec<f32> = live.iter().flat_map(|i| embed_row(*i, t).to_vec()).collect();
        let mask: Vec<bool> =
            live.iter().map(|i| step(*i, t).delay.is_some_and(|dl| dl as usize <= d)).collect();
        let u: Vec<Vec<f32>> = live.iter().map(|i| draws[i * len + t].clone()).collect();
        let dn = n.t.leaf(live.len(), tdim, pd);
        let zn = n.t.leaf(live.len(), zdim, pz);
        let (h, z) = masked_step(&mut n, dn, zn, a, e, &mask, sampling, &u);
        for (k, i) in live.iter().enumerate() {
            let row = t * b + i;
            chain.deter[row * tdim..(row + 1) * tdim]
                .copy_from_slice(&n.t.value(h)[k * tdim..(k + 1) * tdim]);
            chain.stoch[row * zdim..(row + 1) * zdim]
                .copy_from_slice(&n.t.value(z)[k * zdim..(k + 1) * zdim]);
        }
    }
    let r = rows.len();
    let crate::belief::Windows { starts, kappa, init_rows } =
        crate::belief::windows(batch, d, rows);
    let keep0: Vec<f32> = (0..r).map(|k| if kappa[k] <= starts[k] { 0.0 } else { 1.0 }).collect();
    let init = select(&chain, &init_rows);
    let mut state_d = init.deter;
    let mut state_z = init.stoch;
    for k in 0..r {
        state_d[k * tdim..(k + 1) * tdim].iter_mut().for_each(|v| *v *= keep0[k]);
        state_z[k * zdim..(k + 1) * zdim].iter_mut().for_each(|v| *v *= keep0[k]);
    }
    for j in 0..=d {
        let taus: Vec<Option<usize>> =
            (0..r).map(|k| Some(kappa[k] + j).filter(|tau| *tau <= rows[k] % len)).collect();
        if taus.iter().all(|t| t.is_none()) {
            break;
        }
        // Only the rows still rolling take the step.
        let live: Vec<usize> = (0..r).filter(|k| taus[*k].is_some()).collect();
        let src: Vec<usize> =
            live.iter().map(|k| rows[*k] - rows[*k] % len + taus[*k].unwrap_or(0)).collect();
        let e: Vec<f32> = src.iter().flat_map(|s| embed_row(s / len, s % len).to_vec()).collect();
        let a: Vec<f32> = live
            .iter()
            .zip(&src)
            .flat_map(|(k, s)| {
                if taus[*k] == Some(starts[*k]) {
                    vec![0.0; adim]
                } else {
                    batch.steps[*s].prev_action.clone()
                }
            })
            .collect();
        let mask: Vec<bool> = live
            .iter()
            .map(|k| taus[*k].is_some_and(|tau| usable(rows[*k] / len, tau, rows[*k] % len)))
            .collect();
        let u: Vec<Vec<f32>> = src.iter().map(|s| draws[*s].clone()).collect();
        let dn = n.t.leaf(
            live.len(),
            tdim,
            live.iter().flat_map(|k| state_d[k * tdim..(k + 1) * tdim].to_vec()).collect(),
        );
        let zn = n.t.leaf(
            live.len(),
            zdim,
            live.iter().flat_map(|k| state_z[k * zdim..(k + 1) * zdim].to_vec()).collect(),
        );
        let (h, z) = masked_step(&mut n, dn, zn, a, e, &mask, sampling, &u);
        for (row, k) in live.iter().enumerate() {
            state_d[k * tdim..(k + 1) * tdim]
                .copy_from_slice(&n.t.value(h)[row * tdim..(row + 1) * tdim]);
            state_z[k * zdim..(k + 1) * zdim]
                .copy_from_slice(&n.t.value(z)[row * zdim..(row + 1) * zdim]);
        }
    }
    Latents { deter: state_d, stoch: state_z, n: r }
}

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
}

/// One part's imagined rollout and heads, before the return scale is known.
struct Imagined<'p> {
    tape: Tape<'p>,
    /// Features of every imagined step, `[(h + 1) * count, feat]`, step-major.
    all: Node,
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
    starts: &Latents,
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
    let mut deter =
        n.t.leaf(count, tdim, starts.deter[range.start * tdim..range.end * tdim].to_vec());
    let mut stoch =
        n.t.leaf(count, zdim, starts.stoch[range.start * zdim..range.end * zdim].to_vec());
    let (mut feats, mut logps, mut ents) = (Vec::new(), Vec::new(), Vec::new());
    let clock = std::time::Instant::now();
    let h = cfg.horizon;
    for step in draws.iter().take(h) {
        let feat = n.t.cat_cols(&[deter, stoch]);
        let y = n.head(feat, l.actor);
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
                let f = crate::learn::rescale_factors(n.t.value(raw));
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
        feats.push(feat);
    }
    feats.push(n.t.cat_cols(&[deter, stoch]));
    let imagine_secs = clock.elapsed().as_secs_f64();
    let all = n.t.cat_rows(&feats);
    let after = n.t.narrow_rows(all, count, h * count);
    let rew = n.train_head(after, l.reward);
    let rewards = n.t.two_hot_mean(rew, bins());
    let cont = n.train_head(after, l.cont);
    let conts = n.t.sigmoid(cont);
    let critic_in = if cfg.backprop { all } else { n.t.detach(all) };
    let values = n.head_with(critic_in, &targets);
    let values = n.t.two_hot_mean(values, bins());
    let conts_v = n.t.value(conts).to_vec();
    let w = crate::learn::continuation_weight_values(&conts_v, h, count, cfg.weight_discount());
    // The slow critic's values at the imagined steps, the critic's regulariser's targets.
    let slow_values = if cfg.slowreg > 0.0 {
        let slow = consts(n.t, slow);
        let before = n.t.narrow_rows(all, 0, h * count);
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
        all,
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

/// A part's actor loss, critic loss and gradients.
type PartResult = (f32, f32, Vec<Option<Vec<f32>>>);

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
    let before = n.t.narrow_rows(im.all, 0, h * count);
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
    let total = n.t.add(actor, critic);
    (im.tape.scalar(actor), im.tape.scalar(critic), im.tape.backward(total))
}

/// Imagines `cfg.horizon` steps from every start and returns the actor's and critic's losses
/// and gradients (as [`crate::learn::actor_critic`], whose random draws it repeats in order).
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
    let (targets, slow) = critic_constants(m, params, ac, cfg)?;
    let (count, act, groups) = (starts.n, m.dims.act as usize, m.dims.groups as usize);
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
        imagine_part(m, params, &targets, &slow, starts, r, &draws, cfg, 1)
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
    for (a, c, g) in finished {
        actor += a;
        critic += c;
        add_grads(&mut grads, g);
    }
    Ok(AcStep { actor, critic, grads, mean_return, scale, imagine_secs, diagnostics })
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

/// The replay critic loss and its gradients (as [`crate::learn::replay_critic_loss`]) at the
/// world model's posterior states `post` (time-major, as [`WorldStep::post`]).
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
    let (ret, w) = crate::learn::replay_returns(&values, batch, cfg.gamma, cfg.lambda);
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
    crate::learn::update_return_scale(ac, returns)
}
