//! Beliefs as filter-core computes them, on the host: the same acceptance rules (a frame is
//! used iff it is the first copy of its tick and arrived no more than D ticks late) and the
//! same recursion (posterior where a frame is in, prior where not), recomputing from the
//! earliest tick whose input changed. Used for the parity test and for rebuilding, from
//! stored delays, the partial buffers the agent had at each tick.
//!
//! Batched delay-aware beliefs for training ([`beliefs`]): for each step `t` of a window, the
//! belief the filter held at `t` given the stored delays: the "final" chain (posterior where
//! the frame was ever usable, prior where it was lost) up to `kappa_t - 1`, then
//! `kappa_t ..= t` with the posterior only where the frame had arrived by `t`. A window's
//! start is taken as fully received before it (its first state is the initial latent), a
//! documented approximation.

use crate::model::{HostModel, HostSampling, LatentT};
use crate::replay::{Batch, BeliefKind, Windows, windows};
use candle_core::{Result, Tensor};

/// A single-sequence host filter.
pub struct HostFilter<'m> {
    model: &'m HostModel,
    d: u64,
    mode: HostSampling,
    /// `obs[tau]`: the accepted frame of tick tau (prepared: symlog-normalised), if any.
    obs: Vec<Option<Tensor>>,
    /// `actions[tau]`: a_tau (closes tick tau).
    actions: Vec<Tensor>,
    /// `chain[tau]`: belief at tau (valid below `fresh`).
    chain: Vec<LatentT>,
    fresh: usize,
}

impl<'m> HostFilter<'m> {
    /// A filter with window `d`.
    pub fn new(model: &'m HostModel, d: u64, mode: HostSampling) -> Self {
        HostFilter {
            model,
            d,
            mode,
            obs: vec![None],
            actions: Vec::new(),
            chain: Vec::new(),
            fresh: 0,
        }
    }

    /// The current tick.
    pub fn now(&self) -> u64 {
        self.actions.len() as u64
    }

    /// Hands in a raw observation emitted at `tick`; returns whether it is used.
    pub fn receive(&mut self, tick: u64, obs: &[f32]) -> Result<bool> {
        let now = self.now();
        if tick > now
            || now - tick > self.d
            || obs.len() != self.model.dims.obs as usize
            || obs.iter().any(|v| !v.is_finite())
        {
            return Ok(false);
        }
        if self.obs[tick as usize].is_some() {
            return Ok(false);
        }
        let raw = Tensor::from_slice(obs, (1, obs.len()), &self.model.device)?;
        self.obs[tick as usize] = Some(self.model.encode(&self.model.prepare_obs(&raw)?)?);
        self.fresh = self.fresh.min(tick as usize);
        Ok(true)
    }

    /// The belief at the current tick.
    pub fn belief(&mut self) -> Result<LatentT> {
        let now = self.now() as usize;
        self.chain.truncate(self.fresh);
        let act_dim = self.model.dims.act as usize;
        while self.chain.len() <= now {
            let tau = self.chain.len();
            let prev = if tau == 0 { self.model.initial(1)? } else { self.chain[tau - 1].clone() };
            let a = if tau == 0 {
                Tensor::zeros((1, act_dim), candle_core::DType::F32, &self.model.device)?
            } else {
                self.actions[tau - 1].clone()
            };
            let x = self.model.step(&prev, &a, self.obs[tau].as_ref(), self.mode, None)?;
            self.chain.push(x);
        }
        self.fresh = now + 1;
        Ok(self.chain[now].clone())
    }

    /// Closes the tick with action `a` (normalised).
    pub fn advance(&mut self, a: &[f32]) -> Result<()> {
        self.actions.push(Tensor::from_slice(a, (1, a.len()), &self.model.device)?);
        self.obs.push(None);
        Ok(())
    }
}

/// What the world model's posterior pass over a batch leaves for the beliefs: the
/// posterior latents per step (time-major per sequence), the encoder embeddings (row
/// `i * len + t`) and the uniforms each posterior sample was drawn with (`[i * len +
/// t][group]`). The candle oracle's [`crate::reference::learn::WorldOut::pass`] gives it.
#[derive(Clone, Copy)]
pub struct PosteriorPass<'a> {
    /// Posterior latents per step, detached.
    pub post: &'a [LatentT],
    /// Encoder embeddings `[B*L, H]`, detached.
    pub embed: &'a Tensor,
    /// The sampling uniforms of every posterior step.
    pub draws: &'a [Vec<f32>],
}

/// The beliefs at batch rows `rows` (batch-major `i * len + t`, in that order, repeats
/// allowed), detached. Only the chosen rows' windows are rolled, so asking for the
/// imagination starts alone costs a fraction of every row. Samples use the world-model
/// pass's draws for the same (row, step), so where every frame so far was usable the final
/// chain is the world model's posterior chain.
pub fn beliefs(
    m: &HostModel,
    batch: &Batch,
    out: &PosteriorPass<'_>,
    kind: BeliefKind,
    sampling: HostSampling,
    rows: &[usize],
) -> Result<LatentT> {
    let dev = &m.device;
    let (b, len) = (batch.b, batch.len);
    let order: Vec<u32> = (0..b).flat_map(|i| (0..len).map(move |t| (t * b + i) as u32)).collect();
    let order = Tensor::from_vec(order, b * len, dev)?;
    let stack = |v: &[LatentT]| -> Result<LatentT> {
        let deter = Tensor::cat(&v.iter().map(|x| x.deter.clone()).collect::<Vec<_>>(), 0)?
            .index_select(&order, 0)?;
        let stoch = Tensor::cat(&v.iter().map(|x| x.stoch.clone()).collect::<Vec<_>>(), 0)?
            .index_select(&order, 0)?;
        Ok(LatentT { deter, stoch })
    };
    let select = |x: &LatentT, rows: &[usize]| -> Result<LatentT> {
        let idx =
            Tensor::from_vec(rows.iter().map(|r| *r as u32).collect::<Vec<_>>(), rows.len(), dev)?;
        Ok(LatentT { deter: x.deter.index_select(&idx, 0)?, stoch: x.stoch.index_select(&idx, 0)? })
    };
    let BeliefKind::Delayed(d) = kind else {
        return select(&stack(out.post)?, rows);
    };
    let d = d as usize;
    // Keyed draws per (row, step), shared by the world-model pass, the final chain and the
    // window rolls, as filter-core keys its samples by tick.
    let draws = out.draws;
    let step = |i: usize, t: usize| &batch.steps[i * len + t];
    // Window start: a fresh latent (the step is marked first), as in the world-model pass.
    let usable = |i: usize, tau: usize, by: usize| -> bool {
        step(i, tau).delay.is_some_and(|dl| dl as usize <= d && tau + dl as usize <= by)
    };
    // The final chain: posterior where the frame was ever usable, prior where lost.
    let mut chain: Vec<LatentT> = Vec::with_capacity(len);
    let mut x = m.initial(b)?;
    for t in 0..len {
        let first: Vec<f32> = (0..b).map(|i| step(i, t).is_first as u8 as f32).collect();
        let keep = Tensor::from_vec(first, (b, 1), dev)?.affine(-1.0, 1.0)?;
        x = LatentT { deter: x.deter.broadcast_mul(&keep)?, stoch: x.stoch.broadcast_mul(&keep)? };
        let a = Tensor::from_vec(
            (0..b).flat_map(|i| step(i, t).prev_action.clone()).collect::<Vec<_>>(),
            (b, m.dims.act as usize),
            dev,
        )?
        .broadcast_mul(&keep)?;
        let rows: Vec<u32> = (0..b).map(|i| (i * len + t) as u32).collect();
        let e = out.embed.index_select(&Tensor::from_vec(rows.clone(), b, dev)?, 0)?;
        let mask: Vec<u8> =
            (0..b).map(|i| step(i, t).delay.is_some_and(|dl| dl as usize <= d) as u8).collect();
        let u: Vec<Vec<f32>> = rows.iter().map(|r| draws[*r as usize].clone()).collect();
        x = masked_step(m, &x, &a, &e, &mask, sampling, &u)?;
        chain.push(LatentT { deter: x.deter.detach(), stoch: x.stoch.detach() });
    }
    let chain_all = stack(&chain)?;
    // kappa for each chosen (i, t), then roll its window from the checkpoint at kappa - 1.
    let r = rows.len();
    let Windows { starts, kappa, init_rows } = windows(batch, d, rows);
    let at_start: Vec<f32> = (0..r).map(|k| (kappa[k] <= starts[k]) as u8 as f32).collect();
    let keep0 = Tensor::from_vec(at_start, (r, 1), dev)?.affine(-1.0, 1.0)?;
    let init = select(&chain_all, &init_rows)?;
    let mut state = LatentT {
        deter: init.deter.broadcast_mul(&keep0)?,
        stoch: init.stoch.broadcast_mul(&keep0)?,
    };
    let act = m.dims.act as usize;
    for j in 0..=d {
        let taus: Vec<Option<usize>> =
            (0..r).map(|k| Some(kappa[k] + j).filter(|tau| *tau <= rows[k] % len)).collect();
        if taus.iter().all(|t| t.is_none()) {
            break;
        }
        let src: Vec<u32> = (0..r)
            .map(|k| (rows[k] - rows[k] % len + taus[k].unwrap_or(rows[k] % len)) as u32)
            .collect();
        let e = out.embed.index_select(&Tensor::from_vec(src.clone(), r, dev)?, 0)?;
        let a: Vec<f32> = (0..r)
            .flat_map(|k| {
                let tau = taus[k].unwrap_or(rows[k] % len);
                if tau == starts[k] {
                    vec![0.0; act]
                } else {
                    batch.steps[src[k] as usize].prev_action.clone()
                }
            })
            .collect();
        let a = Tensor::from_vec(a, (r, act), dev)?;
        let mask: Vec<u8> = (0..r)
            .map(|k| taus[k].is_some_and(|tau| usable(rows[k] / len, tau, rows[k] % len)) as u8)
            .collect();
        let u: Vec<Vec<f32>> = src.iter().map(|s| draws[*s as usize].clone()).collect();
        let next = masked_step(m, &state, &a, &e, &mask, sampling, &u)?;
        let active: Vec<f32> = taus.iter().map(|t| t.is_some() as u8 as f32).collect();
        let on = Tensor::from_vec(active, (r, 1), dev)?;
        let off = on.affine(-1.0, 1.0)?;
        state = LatentT {
            deter: (next.deter.broadcast_mul(&on)? + state.deter.broadcast_mul(&off)?)?,
            stoch: (next.stoch.broadcast_mul(&on)? + state.stoch.broadcast_mul(&off)?)?,
        };
    }
    Ok(LatentT { deter: state.deter.detach(), stoch: state.stoch.detach() })
}

/// One step for a batch where row `k` uses the posterior iff `mask[k] == 1`, sampled with the
/// given uniforms.
fn masked_step(
    m: &HostModel,
    x: &LatentT,
    a: &Tensor,
    e: &Tensor,
    mask: &[u8],
    sampling: HostSampling,
    u: &[Vec<f32>],
) -> Result<LatentT> {
    let dev = &m.device;
    let deter = m.transition(x, a)?;
    let prior = m.prior_logits(&deter)?;
    let post = m.post_logits(&deter, e)?;
    let sel = Tensor::from_vec(mask.to_vec(), (mask.len(), 1), dev)?
        .broadcast_as(prior.shape())?
        .contiguous()?;
    let logits = sel.where_cond(&post, &prior)?;
    let probs = m.probs(&logits)?;
    Ok(LatentT { stoch: m.stoch(&probs, sampling, Some(u))?, deter })
}
