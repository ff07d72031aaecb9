//! The world-model update (decoder, reward, continuation and KL losses over a replayed
//! batch) and the delay-aware beliefs of the imagination starts, rebuilt from the stored
//! delays.

use super::layers::{Layout, Net, prepare, trainable};
use super::tape::{Mat, Node, Tape, gather};
use crate::imagination::{two_hot_values, uniforms};
use crate::losses::{DYN_SCALE, FREE_NATS, REP_SCALE, WorldLoss};
use crate::model::{HostModel, HostSampling};
use crate::replay::{Batch, BeliefKind};
use firmware_sim::rng::SimRng;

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
    /// [`crate::reference::learn::WorldOut::draws`]).
    pub draws: Vec<Vec<f32>>,
}

fn time_major(batch: &Batch) -> impl Iterator<Item = &crate::replay::Step> {
    (0..batch.len).flat_map(move |t| (0..batch.b).map(move |i| &batch.steps[i * batch.len + t]))
}

/// The world-model loss and its gradients (as [`crate::reference::learn::world_loss`], whose random draws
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
/// (as [`world_step`], [`crate::replay::pick_rows`] and [`beliefs`] in turn, same random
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
    let (step, latents, _, secs) =
        world_step_and_start_rows(m, params, batch, kind, sampling, starts, rng, threads);
    (step, latents, secs)
}

/// [`world_step_and_starts`], also returning the starts' batch rows (batch-major
/// `i * len + t`, as [`crate::replay::pick_rows`] drew them).
#[allow(clippy::too_many_arguments)]
pub fn world_step_and_start_rows(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    kind: BeliefKind,
    sampling: HostSampling,
    starts: usize,
    rng: &mut SimRng,
    threads: usize,
) -> (WorldStep, Latents, Vec<usize>, f64) {
    let (tape, loss, mut step) = world_forward(m, params, batch, rng, 1);
    let rows = crate::replay::pick_rows(batch.b * batch.len, starts, rng);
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
        (step, latents, rows, secs)
    } else {
        step.grads = tape.backward(loss);
        let (latents, secs) = timed_beliefs(&step);
        (step, latents, rows, secs)
    }
}

/// Rows `rows` (batch-major `i * len + t`) of the time-major states `x` of `batch`.
pub fn rows_of(x: &Latents, batch: &Batch, rows: &[usize]) -> Latents {
    let (tdim, zdim) = (x.deter.len() / x.n.max(1), x.stoch.len() / x.n.max(1));
    let tm = |row: usize| (row % batch.len) * batch.b + row / batch.len;
    Latents {
        deter: gather(&x.deter, tdim, rows.iter().map(|r| tm(*r))),
        stoch: gather(&x.stoch, zdim, rows.iter().map(|r| tm(*r))),
        n: rows.len(),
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
        let rows: Vec<f32> = gather(hv, tdim, pick.iter().copied());
        let hs = n.t.leaf(pick.len(), tdim, rows);
        let p = if posterior {
            let e: Vec<f32> = gather(&embed, hdim, pick.iter().copied());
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
/// [`crate::reference::belief::beliefs`] (same acceptance rules, recursion and random draws), computed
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
        deter: gather(&x.deter, tdim, rows.iter().map(|r| tm(*r))),
        stoch: gather(&x.stoch, zdim, rows.iter().map(|r| tm(*r))),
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
    let crate::replay::Windows { starts, kappa, init_rows } =
        crate::replay::windows(batch, d, rows);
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
        let dn = n.t.leaf(live.len(), tdim, gather(&state_d, tdim, live.iter().copied()));
        let zn = n.t.leaf(live.len(), zdim, gather(&state_z, zdim, live.iter().copied()));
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
