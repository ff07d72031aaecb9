//! The brute-force reference filter: it remembers every frame handed to it and, for every
//! belief, recomputes the whole history from tick 0 with the same keyed samples. It shares
//! only `Model::step` with `filter-core`; the acceptance rules are written out again here,
//! from the specification, as simply as possible.

use filter_core::{Latent, Model, ModelDims, Sampling, StepKey, Vector};
use std::collections::BTreeMap;

/// Reference filter state: every frame in arrival order and every action.
pub struct Oracle<'m, M: ModelDims> {
    model: &'m Model<'m, M>,
    d: u64,
    seed: u64,
    sampling: Sampling,
    /// (arrival tick, emission tick, values), in arrival order.
    arrivals: Vec<(u64, u64, Vec<f32>)>,
    /// `actions[t]` closed tick `t`.
    actions: Vec<Vec<f32>>,
}

impl<'m, M: ModelDims> Oracle<'m, M> {
    /// An empty history.
    pub fn new(model: &'m Model<'m, M>, d: usize, seed: u64, sampling: Sampling) -> Self {
        Oracle { model, d: d as u64, seed, sampling, arrivals: Vec::new(), actions: Vec::new() }
    }

    /// The current tick.
    pub fn now(&self) -> u64 {
        self.actions.len() as u64
    }

    /// Records a frame handed in during the current tick.
    pub fn receive(&mut self, tick: u64, obs: &[f32]) {
        self.arrivals.push((self.now(), tick, obs.to_vec()));
    }

    /// Records the action that closes the current tick.
    pub fn advance(&mut self, action: &[f32]) {
        self.actions.push(action.to_vec());
    }

    /// The frames usable at the current tick: valid length, finite, not from the future,
    /// delay at most D, and the first copy of each tick.
    pub fn accepted(&self) -> BTreeMap<u64, Vec<f32>> {
        let mut used = BTreeMap::new();
        for (arrived, tick, obs) in &self.arrivals {
            let ok = obs.len() == M::Obs::LEN
                && obs.iter().all(|v| v.is_finite())
                && tick <= arrived
                && arrived - tick <= self.d;
            if ok {
                used.entry(*tick).or_insert_with(|| obs.clone());
            }
        }
        used
    }

    /// The belief at the current tick, recomputed from tick 0.
    pub fn belief<const K: usize>(&self) -> [Latent<M>; K] {
        self.belief_given::<K>(self.now(), u64::MAX, &std::collections::BTreeSet::new())
    }

    /// The belief at tick `now` (`<=` the current tick) given only the frames handed in
    /// during ticks `<= horizon`, without the frames of the ticks in `dropped`, recomputed
    /// from tick 0 (the budgeted filter's guarantee).
    pub fn belief_given<const K: usize>(
        &self,
        now: u64,
        horizon: u64,
        dropped: &std::collections::BTreeSet<u64>,
    ) -> [Latent<M>; K] {
        let mut used = BTreeMap::new();
        for (arrived, tick, obs) in &self.arrivals {
            let ok = *arrived <= horizon
                && obs.len() == M::Obs::LEN
                && obs.iter().all(|v| v.is_finite())
                && tick <= arrived
                && arrived - tick <= self.d
                && !dropped.contains(tick);
            if ok {
                used.entry(*tick).or_insert_with(|| obs.clone());
            }
        }
        let mut x = [Latent::<M>::ZERO; K];
        for tau in 0..=now {
            let mut a = M::Act::ZERO;
            if tau > 0 {
                a.as_mut_slice().copy_from_slice(&self.actions[tau as usize - 1]);
            }
            let obs = used.get(&tau).map(|v| {
                let mut o = M::Obs::ZERO;
                o.as_mut_slice().copy_from_slice(v);
                o
            });
            for (k, p) in x.iter_mut().enumerate() {
                let key = StepKey { seed: self.seed, tick: tau, particle: k as u32 };
                *p = self.model.step(p, &a, obs.as_ref(), self.sampling, key);
            }
        }
        x
    }

    /// Oldest tick that is neither received nor out of the window (`now + 1` if none).
    pub fn kappa(&self) -> u64 {
        let used = self.accepted();
        let now = self.now();
        (now.saturating_sub(self.d)..=now).find(|t| !used.contains_key(t)).unwrap_or(now + 1)
    }

    /// Frames that were not used because they were duplicates of a usable tick.
    pub fn duplicates(&self) -> u32 {
        let mut seen = std::collections::BTreeSet::new();
        let mut dups = 0;
        for (arrived, tick, obs) in &self.arrivals {
            let valid = obs.len() == M::Obs::LEN && obs.iter().all(|v| v.is_finite());
            if valid && tick <= arrived && arrived - tick <= self.d && !seen.insert(*tick) {
                dups += 1;
            }
        }
        dups
    }

    /// Ticks lost by now: out of the window without a usable frame.
    pub fn lost(&self) -> u32 {
        let used = self.accepted();
        let now = self.now();
        (0..now).filter(|t| t + self.d < now && !used.contains_key(t)).count() as u32
    }
}
