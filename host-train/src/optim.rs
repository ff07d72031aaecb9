//! Adam with global-norm gradient clipping over a chosen set of parameters.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// Adam state for a list of parameters.
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// Global gradient-norm limit.
    pub clip: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    /// Adam over `vars` (betas 0.9, 0.999, eps 1e-8).
    pub fn new(vars: Vec<Var>, lr: f64, clip: f64) -> Result<Adam> {
        let m = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        let v2 = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(Adam { lr, clip, beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, vars, m, v: v2 })
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The moment tensors (for checkpoints): m then v, in parameter order.
    pub fn moments(&self) -> impl Iterator<Item = &Tensor> {
        self.m.iter().chain(self.v.iter())
    }

    /// Restores moments and the step count from a checkpoint.
    pub fn restore(&mut self, step: u64, moments: Vec<Tensor>) {
        let n = self.m.len();
        let mut it = moments.into_iter();
        self.m = it.by_ref().take(n).collect();
        self.v = it.collect();
        self.step = step;
    }

    /// The global gradient norm of `grads` over this optimiser's parameters.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0.0f64;
        for var in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(sq.sqrt())
    }

    /// One step; returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        let scale = if norm > self.clip { self.clip / norm } else { 1.0 };
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        for i in 0..self.vars.len() {
            let Some(g) = grads.get(self.vars[i].as_tensor()) else { continue };
            let g = (g * scale)?;
            self.m[i] = ((&self.m[i] * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
            self.v[i] = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let mhat = (&self.m[i] / c1)?;
            let vhat = (&self.v[i] / c2)?;
            let update = (mhat / (vhat.sqrt()? + self.eps)?)?;
            let next = (self.vars[i].as_tensor() - (update * self.lr)?)?;
            self.vars[i].set(&next)?;
        }
        Ok(norm)
    }
}
