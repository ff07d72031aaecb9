//! Beliefs as filter-core computes them, on the host: the same acceptance rules (a frame is
//! used iff it is the first copy of its tick and arrived no more than D ticks late) and the
//! same recursion (posterior where a frame is in, prior where not), recomputing from the
//! earliest tick whose input changed. Used for the parity test and for rebuilding, from
//! stored delays, the partial buffers the agent had at each tick.

use crate::model::{HostModel, HostSampling, LatentT};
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
