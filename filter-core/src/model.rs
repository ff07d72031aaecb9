//! The RSSM world model and actor, evaluated in `f32` straight from the blob.
//!
//! # Equations
//! Notation: `W·x` is a matrix-vector product with a row-major `[out, in]` weight (no
//! bias), `[a, b]` concatenation, `LN` LayerNorm with gain and bias ([`crate::math::layer_norm`],
//! eps 1e-3), `σ` the logistic sigmoid, `silu(x) = x σ(x)`. One step from latent
//! `(h_{t-1}, z_{t-1})` with action `a_{t-1}` and, if it has arrived, observation `o_t`:
//!
//! ```text
//! x_t   = silu(LN_img(W_img · [z_{t-1}, a_{t-1}]))                       (H)
//! g     = LN_gru(W_gru · [x_t, h_{t-1}])                                (3·DET)
//! r, c, u = g[0..DET], g[DET..2DET], g[2DET..3DET]
//! h_t   = σ(u - 1) ⊙ tanh(σ(r) ⊙ c) + (1 - σ(u - 1)) ⊙ h_{t-1}         (DreamerV3's GRU)
//! prior:     l = W_p2 · silu(LN_p(W_p1 · h_t)) + b_p2                   (S·C)
//! posterior: e = silu(LN_enc(W_enc · symlog((o_t - shift) / scale)))    (H)
//!            l = W_q2 · silu(LN_q(W_q1 · [h_t, e])) + b_q2
//! p_g   = 0.99 · softmax(l_g) + 0.01 / C        for each group g of C logits
//! z_t   = one-hot sample of p_g (keyed RNG) | one-hot argmax | p itself   (see Sampling)
//! ```
//! The initial latent `x_{-1}` is all zeros and `a_{-1} = 0`, so tick 0 is an ordinary
//! step. Belief features are `[h_t, z_t]`, averaged over particles.
//!
//! Actor: `y = W_a2 · silu(LN_a(W_a1 · feat)) + b_a2`; mean `= tanh(y[0..A])`,
//! std `= 0.9 σ(y[A..2A] + 2) + 0.1`; a sampled action is `clamp(mean + std·n, -1, 1)`
//! with `n` a keyed standard normal. Actions are normalised to [-1, 1]; the blob's
//! `act.low`/`act.high` map them to actuator units. The optional decoder predicts
//! `symlog((o - shift) / scale)` as `W_d2 · silu(LN_d(W_d1 · feat)) + b_d2`.

use crate::blob::{LoadError, TensorId, Weights};
use crate::dims::{Dims, ModelDims, Vector, check_dims};
use crate::math::{sigmoid, silu, symexp, symlog, unimix_softmax};
use crate::rng::{self, Stream};
use crate::tensor::Tensor;

/// How a step turns the categorical probabilities into the stochastic state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Sampling {
    /// A one-hot sample per group from the counter-based RNG keyed by (seed, tick, particle).
    #[default]
    Sample,
    /// The one-hot argmax per group (first maximum on ties).
    Mode,
    /// The probabilities themselves (deterministic mean-field belief).
    Probs,
}

/// The random-number key of one step: a recomputed step gets the same key, hence the same
/// sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepKey {
    /// Run seed.
    pub seed: u64,
    /// Tick of the step.
    pub tick: u64,
    /// Particle index.
    pub particle: u32,
}

/// One latent state `x = (h, z)`.
pub struct Latent<M: ModelDims> {
    /// Deterministic GRU state `h`.
    pub deter: M::Deter,
    /// Stochastic state `z` (one-hot or probabilities per group).
    pub stoch: M::Stoch,
}

impl<M: ModelDims> Clone for Latent<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M: ModelDims> Copy for Latent<M> {}
impl<M: ModelDims> PartialEq for Latent<M> {
    fn eq(&self, other: &Self) -> bool {
        // Bitwise, so that -0.0 != 0.0 and the oracle comparison is exact.
        let bits = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        bits(self.deter.as_slice(), other.deter.as_slice())
            && bits(self.stoch.as_slice(), other.stoch.as_slice())
    }
}
impl<M: ModelDims> core::fmt::Debug for Latent<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Latent").field("deter", &self.deter).field("stoch", &self.stoch).finish()
    }
}

impl<M: ModelDims> Latent<M> {
    /// The initial latent `x_{-1}`: all zeros.
    pub const ZERO: Self = Latent { deter: M::Deter::ZERO, stoch: M::Stoch::ZERO };
}

struct Mlp<'a> {
    w1: Tensor<'a>,
    ln_g: Tensor<'a>,
    ln_b: Tensor<'a>,
    w2: Tensor<'a>,
    b2: Tensor<'a>,
}

impl<'a> Mlp<'a> {
    /// The head whose five tensors (`w1`, `ln.g`, `ln.b`, `w2`, `b2`) start at `first`.
    fn from(w: &Weights<'a>, first: TensorId) -> Mlp<'a> {
        let t = |k: usize| w.tensor(first as usize + k);
        Mlp { w1: t(0), ln_g: t(1), ln_b: t(2), w2: t(3), b2: t(4) }
    }

    /// `hidden = silu(LN(W1 · x))` in place (caller fills `hidden` with `W1 · x`).
    fn norm_act(&self, hidden: &mut [f32]) {
        self.ln_g.layer_norm(&self.ln_b, hidden);
        hidden.iter_mut().for_each(|v| *v = silu(*v));
    }

    fn out(&self, hidden: &[f32], out: &mut [f32]) {
        self.w2.matvec_acc(0, hidden, out);
        self.b2.add_to(out);
    }
}

/// A loaded model with compile-time dimensions `M`, borrowing its weights from the blob.
pub struct Model<'a, M: ModelDims> {
    weights: Weights<'a>,
    obs_shift: Tensor<'a>,
    obs_scale: Tensor<'a>,
    act_low: Tensor<'a>,
    act_high: Tensor<'a>,
    enc_w: Tensor<'a>,
    enc_g: Tensor<'a>,
    enc_b: Tensor<'a>,
    img_w: Tensor<'a>,
    img_g: Tensor<'a>,
    img_b: Tensor<'a>,
    gru_w: Tensor<'a>,
    gru_g: Tensor<'a>,
    gru_b: Tensor<'a>,
    prior: Mlp<'a>,
    post: Mlp<'a>,
    actor: Mlp<'a>,
    decoder: Option<Mlp<'a>>,
    _dims: core::marker::PhantomData<M>,
}

/// How the actor picks an action from the belief.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionMode {
    /// The tanh-bounded mean (deployment).
    Mean,
    /// Mean plus keyed Gaussian noise (exploration), keyed by (seed, tick).
    Sample {
        /// Seed of the action stream.
        seed: u64,
    },
}

impl<'a, M: ModelDims> Model<'a, M> {
    /// Parses a blob and checks it against the compile-time dimensions `M`.
    ///
    /// ```
    /// use filter_core::{Dims, Model, writer};
    /// filter_core::model_dims! {
    ///     /// Tiny.
    ///     pub struct Tiny { obs: 3, act: 1, deter: 8, groups: 2, classes: 4, hidden: 8 }
    /// }
    /// let mut buf = [0u8; 8192];
    /// let n = writer::write_random_blob(&mut buf, Dims::of::<Tiny>(), 7, false, "doc").unwrap();
    /// let model = Model::<Tiny>::from_blob(&buf[..n]).unwrap();
    /// assert!(model.weights().provenance.random_init);
    /// ```
    pub fn from_blob(blob: &'a [u8]) -> Result<Self, LoadError> {
        Self::from_weights(Weights::parse(blob)?)
    }

    /// Wraps already parsed weights, checking their dims against `M`.
    pub fn from_weights(weights: Weights<'a>) -> Result<Self, LoadError> {
        const { check_dims::<M>() };
        weights.check_dims(&Dims::of::<M>())?;
        let t = |id| weights.get(id);
        Ok(Model {
            obs_shift: t(TensorId::ObsShift),
            obs_scale: t(TensorId::ObsScale),
            act_low: t(TensorId::ActLow),
            act_high: t(TensorId::ActHigh),
            enc_w: t(TensorId::EncW),
            enc_g: t(TensorId::EncLnG),
            enc_b: t(TensorId::EncLnB),
            img_w: t(TensorId::ImgW),
            img_g: t(TensorId::ImgLnG),
            img_b: t(TensorId::ImgLnB),
            gru_w: t(TensorId::GruW),
            gru_g: t(TensorId::GruLnG),
            gru_b: t(TensorId::GruLnB),
            prior: Mlp::from(&weights, TensorId::PRIOR),
            post: Mlp::from(&weights, TensorId::POSTERIOR),
            actor: Mlp::from(&weights, TensorId::ACTOR),
            decoder: weights.has_decoder.then(|| Mlp::from(&weights, TensorId::DECODER)),
            weights,
            _dims: core::marker::PhantomData,
        })
    }

    /// The parsed blob (header, provenance, tensor views).
    pub fn weights(&self) -> &Weights<'a> {
        &self.weights
    }

    /// Encoder embedding `silu(LN(W_enc · symlog((o - shift) / scale)))`.
    pub fn encode(&self, obs: &M::Obs) -> M::Hidden {
        let mut x = M::Obs::ZERO;
        for (((x, o), s), c) in x
            .as_mut_slice()
            .iter_mut()
            .zip(obs.as_slice())
            .zip(self.obs_shift.iter())
            .zip(self.obs_scale.iter())
        {
            *x = symlog((*o - s) / c);
        }
        let mut e = M::Hidden::ZERO;
        self.enc_w.matvec_acc(0, x.as_slice(), e.as_mut_slice());
        self.enc_g.layer_norm(&self.enc_b, e.as_mut_slice());
        e.as_mut_slice().iter_mut().for_each(|v| *v = silu(*v));
        e
    }

    /// The deterministic part of a step: `h_t` from `(h_{t-1}, z_{t-1}, a_{t-1})`.
    pub fn transition(&self, prev: &Latent<M>, action: &M::Act) -> M::Deter {
        let z = <M::Stoch as Vector>::LEN;
        let mut x = M::Hidden::ZERO;
        self.img_w.matvec_acc_sparse(0, prev.stoch.as_slice(), x.as_mut_slice());
        self.img_w.matvec_acc(z, action.as_slice(), x.as_mut_slice());
        self.img_g.layer_norm(&self.img_b, x.as_mut_slice());
        x.as_mut_slice().iter_mut().for_each(|v| *v = silu(*v));

        // All three gates in one pass over W_gru's rows, input [x, h_{t-1}].
        let mut g = M::Gates::ZERO;
        self.gru_w.matvec_acc_parts(0, &[x.as_slice(), prev.deter.as_slice()], g.as_mut_slice());
        self.gru_g.layer_norm(&self.gru_b, g.as_mut_slice());
        let det = <M::Deter as Vector>::LEN;
        let (reset, rest) = g.as_slice().split_at(det.min(g.as_slice().len()));
        let (cand, update) = rest.split_at(det.min(rest.len()));
        let mut h = M::Deter::ZERO;
        for ((((h, hp), r), c), u) in
            h.as_mut_slice().iter_mut().zip(prev.deter.as_slice()).zip(reset).zip(cand).zip(update)
        {
            let u = sigmoid(*u - 1.0);
            let c = libm::tanhf(sigmoid(*r) * *c);
            *h = u * c + (1.0 - u) * *hp;
        }
        h
    }

    /// Categorical probabilities (with unimix) of the prior `p(z | h)`, or of the
    /// posterior `q(z | h, o)` when `obs` is given.
    pub fn stoch_probs(&self, deter: &M::Deter, obs: Option<&M::Obs>) -> M::Stoch {
        let mut hid = M::Hidden::ZERO;
        let mut logits = M::Stoch::ZERO;
        match obs {
            Some(o) => {
                let e = self.encode(o);
                let input = [deter.as_slice(), e.as_slice()];
                self.post.w1.matvec_acc_parts(0, &input, hid.as_mut_slice());
                self.post.norm_act(hid.as_mut_slice());
                self.post.out(hid.as_slice(), logits.as_mut_slice());
            }
            None => {
                self.prior.w1.matvec_acc(0, deter.as_slice(), hid.as_mut_slice());
                self.prior.norm_act(hid.as_mut_slice());
                self.prior.out(hid.as_slice(), logits.as_mut_slice());
            }
        }
        for group in logits.as_mut_slice().chunks_exact_mut(M::CLASSES) {
            unimix_softmax(group);
        }
        logits
    }

    /// One filter step: posterior if `obs` is given, prior otherwise.
    pub fn step(
        &self,
        prev: &Latent<M>,
        action: &M::Act,
        obs: Option<&M::Obs>,
        sampling: Sampling,
        key: StepKey,
    ) -> Latent<M> {
        let deter = self.transition(prev, action);
        let probs = self.stoch_probs(&deter, obs);
        Latent { deter, stoch: pick::<M>(&probs, sampling, key) }
    }

    /// A posterior [`step`](Self::step) that also returns the surprise of the frame:
    /// `KL(q(z | h, o) || p(z | h))` in nats, summed over the groups, at the step's `h_t`.
    /// Costs one prior head on top of the step; the latent is the same as `step`'s.
    pub fn step_with_surprise(
        &self,
        prev: &Latent<M>,
        action: &M::Act,
        obs: &M::Obs,
        sampling: Sampling,
        key: StepKey,
    ) -> (Latent<M>, f32) {
        let deter = self.transition(prev, action);
        let post = self.stoch_probs(&deter, Some(obs));
        let prior = self.stoch_probs(&deter, None);
        let mut kl = 0.0f32;
        for (q, p) in post.as_slice().iter().zip(prior.as_slice()) {
            // Unimix keeps every probability at least 1% / C, so both logs are finite.
            kl += *q * (libm::logf(*q) - libm::logf(*p));
        }
        (Latent { deter, stoch: pick::<M>(&post, sampling, key) }, kl)
    }

    /// Belief features `[h, z]`, averaged over the particles.
    pub fn features(&self, particles: &[Latent<M>]) -> M::Feat {
        let mut f = M::Feat::ZERO;
        let det = <M::Deter as Vector>::LEN;
        for p in particles {
            let (fd, fz) = f.as_mut_slice().split_at_mut(det.min(<M::Feat as Vector>::LEN));
            fd.iter_mut().zip(p.deter.as_slice()).for_each(|(a, b)| *a += *b);
            fz.iter_mut().zip(p.stoch.as_slice()).for_each(|(a, b)| *a += *b);
        }
        if particles.len() > 1 {
            let inv = 1.0 / particles.len() as f32;
            f.as_mut_slice().iter_mut().for_each(|v| *v *= inv);
        }
        f
    }

    /// The actor: a normalised action in [-1, 1] from belief features.
    pub fn act(&self, feat: &M::Feat, mode: ActionMode, tick: u64) -> M::Act {
        let mut hid = M::Hidden::ZERO;
        self.actor.w1.matvec_acc(0, feat.as_slice(), hid.as_mut_slice());
        self.actor.norm_act(hid.as_mut_slice());
        let mut y = M::ActorOut::ZERO;
        self.actor.out(hid.as_slice(), y.as_mut_slice());
        let act = <M::Act as Vector>::LEN;
        let (mean, std) = y.as_slice().split_at(act.min(y.as_slice().len()));
        let mut a = M::Act::ZERO;
        for (i, ((a, m), s)) in a.as_mut_slice().iter_mut().zip(mean).zip(std).enumerate() {
            let m = libm::tanhf(*m);
            *a = match mode {
                ActionMode::Mean => m,
                ActionMode::Sample { seed } => {
                    let s = 0.9 * sigmoid(*s + 2.0) + 0.1;
                    (m + s * rng::normal(seed, Stream::Action, tick, 0, i as u32)).clamp(-1.0, 1.0)
                }
            };
        }
        a
    }

    /// Maps a normalised action in [-1, 1] to actuator units with the blob's bounds.
    pub fn to_actuator(&self, action: &M::Act) -> M::Act {
        let mut out = M::Act::ZERO;
        for (((o, a), lo), hi) in out
            .as_mut_slice()
            .iter_mut()
            .zip(action.as_slice())
            .zip(self.act_low.iter())
            .zip(self.act_high.iter())
        {
            *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
        out
    }

    /// The decoder's observation estimate from belief features, if the blob has a decoder.
    pub fn decode(&self, feat: &M::Feat) -> Option<M::Obs> {
        let dec = self.decoder.as_ref()?;
        let mut hid = M::Hidden::ZERO;
        dec.w1.matvec_acc(0, feat.as_slice(), hid.as_mut_slice());
        dec.norm_act(hid.as_mut_slice());
        let mut y = M::Obs::ZERO;
        dec.out(hid.as_slice(), y.as_mut_slice());
        for ((v, s), c) in
            y.as_mut_slice().iter_mut().zip(self.obs_shift.iter()).zip(self.obs_scale.iter())
        {
            *v = symexp(*v) * c + s;
        }
        Some(y)
    }

    /// Multiply-accumulates of one step (posterior if `posterior`, else prior), counting
    /// dense matrix products only; `one_hot` counts the latent input as S nonzeros.
    pub const fn step_macs(posterior: bool, one_hot: bool) -> u64 {
        let d = Dims::of::<M>();
        let (o, a, h, det, z) =
            (d.obs as u64, d.act as u64, d.hidden as u64, d.deter as u64, d.stoch() as u64);
        let zin = if one_hot { d.groups as u64 } else { z };
        let trans = h * (zin + a) + 3 * det * (h + det);
        let head = if posterior { h * o + h * (det + h) + z * h } else { h * det + z * h };
        trans + head
    }

    /// Multiply-accumulates of one actor evaluation.
    pub const fn actor_macs() -> u64 {
        let d = Dims::of::<M>();
        d.hidden as u64 * d.feat() as u64 + 2 * d.act as u64 * d.hidden as u64
    }
}

/// The stochastic state from categorical probabilities: a keyed one-hot sample, the one-hot
/// argmax, or the probabilities themselves.
fn pick<M: ModelDims>(probs: &M::Stoch, sampling: Sampling, key: StepKey) -> M::Stoch {
    if sampling == Sampling::Probs {
        return *probs;
    }
    let mut z = M::Stoch::ZERO;
    let groups = probs.as_slice().chunks_exact(M::CLASSES);
    for (g, (p, zg)) in groups.zip(z.as_mut_slice().chunks_exact_mut(M::CLASSES)).enumerate() {
        let pick = match sampling {
            Sampling::Sample => {
                let u = rng::uniform(key.seed, Stream::Latent, key.tick, key.particle, g as u32);
                sample_index(p, u)
            }
            _ => argmax(p),
        };
        if let Some(v) = zg.get_mut(pick) {
            *v = 1.0;
        }
    }
    z
}

/// Inverse-CDF sample: the first class whose cumulative probability exceeds `u * sum(p)`
/// (the draw every categorical sample uses; host-train calls it too).
pub fn sample_index(p: &[f32], u: f32) -> usize {
    let mut total = 0.0f32;
    for v in p {
        total += *v;
    }
    let target = u * total;
    let mut acc = 0.0f32;
    for (i, v) in p.iter().enumerate() {
        acc += *v;
        if target < acc {
            return i;
        }
    }
    p.len().saturating_sub(1)
}

/// Index of the first maximum.
pub fn argmax(p: &[f32]) -> usize {
    let mut best = 0;
    let mut best_v = f32::NEG_INFINITY;
    for (i, v) in p.iter().enumerate() {
        if *v > best_v {
            best = i;
            best_v = *v;
        }
    }
    best
}
