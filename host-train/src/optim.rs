//! Adam with global-norm gradient clipping over a chosen set of parameters.
//!
//! The moments are plain `f32` vectors and the update is one loop per parameter, so a step
//! costs a pass over the parameters instead of a dozen candle ops per tensor. Gradients come
//! either from candle's autograd ([`Adam::step`]) or from the tape engine
//! ([`Adam::step_flat`]); both run the same arithmetic.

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
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    /// Adam over `vars` (betas 0.9, 0.999, eps 1e-8).
    pub fn new(vars: Vec<Var>, lr: f64, clip: f64) -> Result<Adam> {
        let zeros = |v: &Var| vec![0f32; v.as_tensor().elem_count()];
        let m = vars.iter().map(zeros).collect();
        let v2 = vars.iter().map(zeros).collect();
        Ok(Adam { lr, clip, beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, vars, m, v: v2 })
    }

    /// The same optimiser with Adam's epsilon `eps` (the denominator's floor).
    pub fn with_eps(mut self, eps: f64) -> Adam {
        self.eps = eps;
        self
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The moment tensors (for checkpoints): m then v, in parameter order.
    pub fn moments(&self) -> Result<Vec<Tensor>> {
        self.m
            .iter()
            .chain(self.v.iter())
            .zip(self.vars.iter().chain(self.vars.iter()))
            .map(|(data, var)| Tensor::from_slice(data, var.as_tensor().shape(), var.device()))
            .collect()
    }

    /// Restores moments and the step count from a checkpoint.
    pub fn restore(&mut self, step: u64, moments: Vec<Tensor>) -> Result<()> {
        let n = self.m.len();
        let flat = moments
            .iter()
            .map(|t| t.flatten_all()?.to_vec1::<f32>())
            .collect::<Result<Vec<_>>>()?;
        let mut it = flat.into_iter();
        self.m = it.by_ref().take(n).collect();
        self.v = it.collect();
        self.step = step;
        Ok(())
    }

    /// The global gradient norm of `grads` over this optimiser's parameters.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        Ok(norm(&self.candle_grads(grads)?))
    }

    fn candle_grads(&self, grads: &GradStore) -> Result<Vec<Option<Vec<f32>>>> {
        self.vars
            .iter()
            .map(|var| grads.get(var.as_tensor()).map(|g| g.flatten_all()?.to_vec1()).transpose())
            .collect()
    }

    /// One step with candle's gradients; returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let g = self.candle_grads(grads)?;
        self.apply(&g)
    }

    /// One step with gradients indexed like `all` (a model's whole parameter list, as the tape
    /// engine returns them); returns the gradient norm before clipping.
    pub fn step_flat(&mut self, grads: &[Option<Vec<f32>>], all: &[Var]) -> Result<f64> {
        let mine: Vec<Option<Vec<f32>>> = self
            .vars
            .iter()
            .map(|var| {
                let i = all
                    .iter()
                    .position(|a| a.as_tensor().id() == var.as_tensor().id())
                    .expect("the optimiser's parameters are the model's");
                grads[i].clone()
            })
            .collect();
        self.apply(&mine)
    }

    fn apply(&mut self, grads: &[Option<Vec<f32>>]) -> Result<f64> {
        let norm = norm(grads);
        let scale = if norm > self.clip { self.clip / norm } else { 1.0 };
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        let (b1, b2, lr, eps) =
            (self.beta1 as f32, self.beta2 as f32, self.lr as f32, self.eps as f32);
        let (c1, c2, scale) = (c1 as f32, c2 as f32, scale as f32);
        for (i, g) in grads.iter().enumerate() {
            let Some(g) = g else { continue };
            let var = &self.vars[i];
            let mut p = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            for j in 0..p.len() {
                let gj = g[j] * scale;
                m[j] = m[j] * b1 + gj * (1.0 - b1);
                v[j] = v[j] * b2 + gj * gj * (1.0 - b2);
                p[j] -= lr * ((m[j] / c1) / ((v[j] / c2).sqrt() + eps));
            }
            var.set(&Tensor::from_vec(p, var.as_tensor().shape(), var.device())?)?;
        }
        Ok(norm)
    }
}

fn norm(grads: &[Option<Vec<f32>>]) -> f64 {
    grads
        .iter()
        .flatten()
        .flat_map(|g| g.iter())
        .map(|v| (*v as f64) * (*v as f64))
        .sum::<f64>()
        .sqrt()
}
