//! filter-core's RSSM and actor in candle, layer by layer (the equations are in
//! `filter_core::model`), batched over a leading dimension, plus the training-only heads
//! (reward, continuation, critic). Parameters are candle `Var`s named as in the blob.
//!
//! candle traps avoided here (FIELD-NOTES): LayerNorm and softmax are composed from basic
//! ops so that every parameter gets a gradient (`candle_nn::LayerNorm`'s fast path and
//! `softmax_last_dim` record none).

use crate::error::TrainError;
use candle_core::{D, DType, Device, Result, Tensor, Var};
use filter_core::blob::{
    self, Provenance, REQUIRED_TENSORS, TENSOR_NAMES, Training, Weights, tensor_shape,
};
use filter_core::writer::{self, TensorSource};
use filter_core::{Dims, Input, math};

/// Bins of the two-hot symlog reward and value heads (DreamerV3).
pub const BINS: usize = 255;

/// The shape of the training-only heads (reward, continuation, critic): they never leave the
/// host, so they may be wider and deeper than the device's layers. `units` 0 means the
/// device's hidden width (the heads' size before they were sized on their own).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct HeadShape {
    /// Units of every hidden layer (0: the model's `hidden`).
    pub units: usize,
    /// Hidden layers (at least 1).
    pub layers: usize,
    /// The critic takes the belief's features beside the world's (twice the model's feature
    /// width in): imagination with a belief branch ([`crate::imagination::ImagMode::Belief`]).
    #[serde(default)]
    pub critic_belief: bool,
}

impl Default for HeadShape {
    /// One layer at the device's hidden width.
    fn default() -> Self {
        HeadShape { units: 0, layers: 1, critic_belief: false }
    }
}

impl HeadShape {
    /// The hidden width for a model of dimensions `d`.
    pub fn width(&self, d: &Dims) -> usize {
        if self.units == 0 { d.hidden as usize } else { self.units }
    }

    /// The tensor names of head `head`, in order: the first layer `w1, ln.g, ln.b`, each
    /// further hidden layer `hK.w, hK.ln.g, hK.ln.b` (K = 2, 3, ...), then `w2, b2`.
    pub fn names(&self, head: &str) -> Vec<String> {
        let mut v = vec![format!("{head}.w1"), format!("{head}.ln.g"), format!("{head}.ln.b")];
        for k in 2..=self.layers {
            v.extend([
                format!("{head}.h{k}.w"),
                format!("{head}.h{k}.ln.g"),
                format!("{head}.h{k}.ln.b"),
            ]);
        }
        v.extend([format!("{head}.w2"), format!("{head}.b2")]);
        v
    }

    /// Tensors per head: three per hidden layer and the output's two.
    pub fn tensors(&self) -> usize {
        3 * self.layers + 2
    }
}

/// Names and shapes of the training-only heads, after the blob's tensors.
pub fn extra_shapes(d: &Dims, heads: HeadShape) -> Vec<(String, usize, usize)> {
    let (h, f) = (heads.width(d), d.feat() as usize);
    let mut v = Vec::new();
    for (head, out) in [("reward", BINS), ("cont", 1), ("critic", BINS)] {
        let names = heads.names(head);
        let inputs = if head == "critic" && heads.critic_belief { 2 * f } else { f };
        v.push((names[0].clone(), h, inputs));
        v.push((names[1].clone(), h, 1));
        v.push((names[2].clone(), h, 1));
        for k in 1..heads.layers {
            v.push((names[3 * k].clone(), h, h));
            v.push((names[3 * k + 1].clone(), h, 1));
            v.push((names[3 * k + 2].clone(), h, 1));
        }
        v.push((format!("{head}.w2"), out, h));
        v.push((format!("{head}.b2"), out, 1));
    }
    v
}

/// The host model: every parameter of the world model, actor and critic.
pub struct HostModel {
    /// Dimensions.
    pub dims: Dims,
    /// What the observation vector is (frames, or the `stack` baseline's stacked frames).
    pub input: Input,
    /// Parameters in blob order (`TENSOR_NAMES`), then [`extra_shapes`].
    pub vars: Vec<Var>,
    /// Parameter names, same order.
    pub names: Vec<String>,
    /// The training-only heads' shape.
    pub heads: HeadShape,
    /// Device (CPU).
    pub device: Device,
}

/// A batch of latent states.
#[derive(Clone, Debug)]
pub struct LatentT {
    /// Deterministic state [B, T].
    pub deter: Tensor,
    /// Stochastic state [B, Z] (one-hot samples or probabilities).
    pub stoch: Tensor,
}

/// How the stochastic state is formed (as filter-core's `Sampling`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HostSampling {
    /// The probabilities themselves.
    Probs,
    /// One-hot argmax.
    Mode,
    /// One-hot samples from the given uniforms (straight-through gradients).
    Sample,
}

fn row_major(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl HostModel {
    /// Parameter `name`.
    pub fn p(&self, name: &str) -> &Tensor {
        let i = self
            .names
            .iter()
            .position(|n| n == name)
            .unwrap_or_else(|| panic!("no parameter {name}"));
        self.vars[i].as_tensor()
    }

    /// A model with every parameter taken from a blob (the training-only heads from `seed`).
    pub fn from_blob(bytes: &[u8], seed: u64) -> crate::error::Result<HostModel> {
        HostModel::from_blob_with_heads(bytes, HeadShape::default(), seed)
    }

    /// [`HostModel::from_blob`] with training-only heads of shape `heads`.
    pub fn from_blob_with_heads(
        bytes: &[u8],
        heads: HeadShape,
        seed: u64,
    ) -> crate::error::Result<HostModel> {
        let w = Weights::parse(bytes)?;
        if !w.has_decoder {
            return Err(TrainError::BadBlob(
                "the blob has no decoder; host-train needs one to train".into(),
            ));
        }
        let device = Device::Cpu;
        let mut m = HostModel::random_with_heads(w.dims, heads, seed)?;
        m.input = w.input;
        for (i, name) in TENSOR_NAMES.iter().enumerate() {
            let t = w.tensor(i);
            let values: Vec<f32> = t.iter().collect();
            let tensor = Tensor::from_vec(values, (t.rows(), t.cols()), &device)?;
            m.vars[i].set(&tensor).map_err(|e| TrainError::BadBlob(format!("{name}: {e}")))?;
        }
        Ok(m)
    }

    /// A model with DreamerV3-style initial weights (blob tensors as filter-core's random
    /// init, heads the same; the reward and critic output layers start at zero).
    pub fn random(dims: Dims, seed: u64) -> Result<HostModel> {
        HostModel::random_with_heads(dims, HeadShape::default(), seed)
    }

    /// [`HostModel::random`] with training-only heads of shape `heads`. The default shape
    /// gives the same numbers as [`HostModel::random`] (the heads' random streams are numbered
    /// by tensor, and the default has the tensors it always had).
    pub fn random_with_heads(dims: Dims, heads: HeadShape, seed: u64) -> Result<HostModel> {
        if heads.layers == 0 {
            candle_core::bail!("a head needs at least one hidden layer");
        }
        let device = Device::Cpu;
        let mut vars = Vec::new();
        let mut names = Vec::new();
        for (i, name) in TENSOR_NAMES.iter().enumerate() {
            let (rows, cols) = tensor_shape(i, &dims);
            let v: Vec<f32> = (0..(rows * cols) as usize)
                .map(|k| writer::random_init_value(i, &dims, seed, k))
                .collect();
            vars.push(Var::from_tensor(&Tensor::from_vec(
                v,
                (rows as usize, cols as usize),
                &device,
            )?)?);
            names.push(name.to_string());
        }
        for (j, (name, rows, cols)) in extra_shapes(&dims, heads).into_iter().enumerate() {
            let zero_out = (name == "reward.w2" || name == "critic.w2") as u8;
            let v: Vec<f32> = (0..rows * cols)
                .map(|k| {
                    if name.ends_with(".ln.g") {
                        1.0
                    } else if name.ends_with(".w1")
                        || name.ends_with(".w")
                        || (name.ends_with(".w2") && zero_out == 0)
                    {
                        let u = filter_core::rng::uniform(
                            seed,
                            filter_core::rng::Stream::User,
                            1000 + j as u64,
                            0,
                            k as u32,
                        );
                        (2.0 * u - 1.0) / (cols as f32).sqrt()
                    } else {
                        0.0
                    }
                })
                .collect();
            vars.push(Var::from_tensor(&Tensor::from_vec(v, (rows, cols), &device)?)?);
            names.push(name);
        }
        Ok(HostModel { dims, input: Input::Frames, vars, names, heads, device })
    }

    /// Writes the device blob (the first 33 tensors) with this provenance, and with the
    /// training settings if given (format version 3; without them the lowest version that
    /// can say the blob, as [`writer::write_blob_with_input`]).
    pub fn to_blob(
        &self,
        provenance: Provenance<'_>,
        training: Option<Training<'_>>,
    ) -> crate::error::Result<Vec<u8>> {
        self.to_blob_with_learner(provenance, training, None)
    }

    /// [`HostModel::to_blob`], with the learner's settings in words when both are given
    /// (format version 4).
    pub fn to_blob_with_learner(
        &self,
        provenance: Provenance<'_>,
        training: Option<Training<'_>>,
        learner: Option<&str>,
    ) -> crate::error::Result<Vec<u8>> {
        let data: Vec<Vec<f32>> = self.vars[..TENSOR_NAMES.len()]
            .iter()
            .map(|v| row_major(v.as_tensor()))
            .collect::<Result<_>>()?;
        let fills: Vec<Box<dyn Fn(usize) -> f32 + '_>> = data
            .iter()
            .map(|d| Box::new(move |i: usize| d[i]) as Box<dyn Fn(usize) -> f32>)
            .collect();
        let sources: Vec<TensorSource<'_>> = TENSOR_NAMES
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let (rows, cols) = tensor_shape(i, &self.dims);
                TensorSource { name, rows, cols, values: fills[i].as_ref() }
            })
            .collect();
        let (dims, input) = (self.dims, self.input);
        let write = |out: &mut [u8]| match (training, learner) {
            (Some(t), Some(l)) => {
                writer::write_learned_blob(out, dims, input, provenance, t, l, &sources)
            }
            (Some(t), None) => {
                writer::write_trained_blob(out, dims, input, provenance, t, &sources)
            }
            (None, _) => writer::write_blob_with_input(out, dims, input, provenance, &sources),
        };
        Ok(firmware_sim::models::write_to_vec(write)?)
    }

    /// Writes `blob` again with its weight matrices stored as `encoding` (int8 rows: post-
    /// training quantisation, `export --weights int8`; f32: an int8 blob's values written
    /// back), every header field kept, the decoder too if `keep_decoder`
    /// ([`writer::write_reencoded`]).
    pub fn reencode_blob(
        blob: &[u8],
        encoding: filter_core::blob::Encoding,
        keep_decoder: bool,
    ) -> crate::error::Result<Vec<u8>> {
        let weights = Weights::parse(blob)?;
        let write = |out: &mut [u8]| writer::write_reencoded(out, &weights, encoding, keep_decoder);
        firmware_sim::models::write_to_vec(write)
            .map_err(|e| TrainError::BadBlob(format!("cannot write the blob: {e}")))
    }

    fn linear(&self, x: &Tensor, w: &str) -> Result<Tensor> {
        x.matmul(&self.p(w).t()?)
    }

    fn bias(&self, x: &Tensor, b: &str) -> Result<Tensor> {
        x.broadcast_add(&self.p(b).t()?)
    }

    /// LayerNorm over the last dimension with gain and bias, composed from basic ops.
    pub fn layer_norm(&self, x: &Tensor, prefix: &str) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let d = x.broadcast_sub(&mean)?;
        let var = d.sqr()?.mean_keepdim(D::Minus1)?;
        let inv = (var + math::LN_EPS as f64)?.sqrt()?.recip()?;
        let g = self.p(&format!("{prefix}.ln.g")).t()?;
        let b = self.p(&format!("{prefix}.ln.b")).t()?;
        d.broadcast_mul(&inv)?.broadcast_mul(&g)?.broadcast_add(&b)
    }

    fn mlp_head(&self, x: &Tensor, head: &str) -> Result<Tensor> {
        let h = self.layer_norm(&self.linear(x, &format!("{head}.w1"))?, head)?.silu()?;
        self.bias(&self.linear(&h, &format!("{head}.w2"))?, &format!("{head}.b2"))
    }

    /// A training-only head: [`HeadShape::layers`] hidden layers, then the output layer.
    fn train_head(&self, x: &Tensor, head: &str) -> Result<Tensor> {
        let p: Vec<Tensor> = self.heads.names(head).iter().map(|n| self.p(n).clone()).collect();
        head_with(x, &p)
    }

    /// Normalised, symlogged observations [B, O] -> encoder embedding [B, H].
    pub fn encode(&self, obs_symlog: &Tensor) -> Result<Tensor> {
        self.layer_norm(&self.linear(obs_symlog, "enc.w")?, "enc")?.silu()
    }

    /// `symlog((o - shift) / scale)` of raw observations [B, O].
    pub fn prepare_obs(&self, obs: &Tensor) -> Result<Tensor> {
        let shift = self.p("obs.shift").t()?;
        let scale = self.p("obs.scale").t()?;
        let x = obs.broadcast_sub(&shift)?.broadcast_div(&scale)?;
        x.sign()?.mul(&(x.abs()? + 1.0)?.log()?)
    }

    /// The GRU transition: `h_t` from `(h_{t-1}, z_{t-1}, a_{t-1})`.
    pub fn transition(&self, prev: &LatentT, action: &Tensor) -> Result<Tensor> {
        let x = self
            .layer_norm(&self.linear(&Tensor::cat(&[&prev.stoch, action], 1)?, "img.w")?, "img")?
            .silu()?;
        let g =
            self.layer_norm(&self.linear(&Tensor::cat(&[&x, &prev.deter], 1)?, "gru.w")?, "gru")?;
        let t = self.dims.deter as usize;
        let reset = sigmoid(&g.narrow(1, 0, t)?)?;
        let cand = reset.mul(&g.narrow(1, t, t)?)?.tanh()?;
        let update = sigmoid(&(g.narrow(1, 2 * t, t)? - 1.0)?)?;
        update.mul(&cand)? + (update.affine(-1.0, 1.0)?).mul(&prev.deter)?
    }

    /// Prior logits [B, Z] from `h`.
    pub fn prior_logits(&self, deter: &Tensor) -> Result<Tensor> {
        let h = self.layer_norm(&self.linear(deter, "prior.w1")?, "prior")?.silu()?;
        self.bias(&self.linear(&h, "prior.w2")?, "prior.b2")
    }

    /// Posterior logits [B, Z] from `h` and the embedding.
    pub fn post_logits(&self, deter: &Tensor, embed: &Tensor) -> Result<Tensor> {
        let h = self
            .layer_norm(&self.linear(&Tensor::cat(&[deter, embed], 1)?, "post.w1")?, "post")?
            .silu()?;
        self.bias(&self.linear(&h, "post.w2")?, "post.b2")
    }

    /// Per-group softmax with 1% unimix: logits [B, S*C] -> probabilities [B, S*C].
    pub fn probs(&self, logits: &Tensor) -> Result<Tensor> {
        let (b, _) = logits.dims2()?;
        let (s, c) = (self.dims.groups as usize, self.dims.classes as usize);
        let l = logits.reshape((b, s, c))?;
        let max = l.max_keepdim(D::Minus1)?.detach();
        let e = l.broadcast_sub(&max)?.exp()?;
        let p = e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?;
        let p = p.affine(1.0 - math::UNIMIX as f64, math::UNIMIX as f64 / c as f64)?;
        p.reshape((b, s * c))
    }

    /// The stochastic state from probabilities. `uniforms` [B, S] are the draws for
    /// [`HostSampling::Sample`] (inverse CDF per group); gradients pass straight through.
    pub fn stoch(
        &self,
        probs: &Tensor,
        mode: HostSampling,
        uniforms: Option<&[Vec<f32>]>,
    ) -> Result<Tensor> {
        if mode == HostSampling::Probs {
            return Ok(probs.clone());
        }
        let (b, z) = probs.dims2()?;
        let c = self.dims.classes as usize;
        let p = probs.to_vec2::<f32>()?;
        let mut onehot = vec![0f32; b * z];
        for (bi, row) in p.iter().enumerate() {
            for (g, group) in row.chunks_exact(c).enumerate() {
                let pick = match (mode, uniforms) {
                    (HostSampling::Sample, Some(u)) => {
                        filter_core::model::sample_index(group, u[bi][g])
                    }
                    _ => filter_core::model::argmax(group),
                };
                onehot[bi * z + g * c + pick] = 1.0;
            }
        }
        let hard = Tensor::from_vec(onehot, (b, z), &self.device)?;
        // Straight-through: the value of the sample, the gradient of the probabilities.
        hard + (probs - probs.detach())?
    }

    /// One filter step as filter-core's `Model::step`: posterior where `embed` is given.
    pub fn step(
        &self,
        prev: &LatentT,
        action: &Tensor,
        embed: Option<&Tensor>,
        mode: HostSampling,
        uniforms: Option<&[Vec<f32>]>,
    ) -> Result<LatentT> {
        let deter = self.transition(prev, action)?;
        let logits = match embed {
            Some(e) => self.post_logits(&deter, e)?,
            None => self.prior_logits(&deter)?,
        };
        let probs = self.probs(&logits)?;
        Ok(LatentT { stoch: self.stoch(&probs, mode, uniforms)?, deter })
    }

    /// Belief features `[h, z]`.
    pub fn features(&self, x: &LatentT) -> Result<Tensor> {
        Tensor::cat(&[&x.deter, &x.stoch], 1)
    }

    /// The actor's mean action `tanh(y[..A])` and std `0.9 sigmoid(y[A..] + 2) + 0.1`.
    pub fn actor(&self, feat: &Tensor) -> Result<(Tensor, Tensor)> {
        let y = self.mlp_head(feat, "actor")?;
        let a = self.dims.act as usize;
        let mean = y.narrow(1, 0, a)?.tanh()?;
        let std = sigmoid(&(y.narrow(1, a, a)? + 2.0)?)?.affine(0.9, 0.1)?;
        Ok((mean, std))
    }

    /// The decoder's estimate of `symlog((o - shift) / scale)`.
    pub fn decode(&self, feat: &Tensor) -> Result<Tensor> {
        self.mlp_head(feat, "dec")
    }

    /// Reward head logits [B, BINS].
    pub fn reward_logits(&self, feat: &Tensor) -> Result<Tensor> {
        self.train_head(feat, "reward")
    }

    /// Continuation logit [B, 1].
    pub fn cont_logit(&self, feat: &Tensor) -> Result<Tensor> {
        self.train_head(feat, "cont")
    }

    /// Critic logits [B, BINS].
    pub fn critic_logits(&self, feat: &Tensor) -> Result<Tensor> {
        self.train_head(feat, "critic")
    }

    /// The critic's parameters in [`HeadShape::names`] order, detached (e.g. to start a slow
    /// copy, or as constants).
    pub fn critic_params(&self) -> Vec<Tensor> {
        self.heads.names("critic").iter().map(|n| self.p(n).detach()).collect()
    }

    /// Critic logits with explicit parameters (the slow critic), in [`HeadShape::names`] order.
    pub fn critic_logits_with(&self, feat: &Tensor, p: &[Tensor]) -> Result<Tensor> {
        head_with(feat, p)
    }

    /// The initial latent for a batch of `b`.
    pub fn initial(&self, b: usize) -> Result<LatentT> {
        Ok(LatentT {
            deter: Tensor::zeros((b, self.dims.deter as usize), DType::F32, &self.device)?,
            stoch: Tensor::zeros((b, self.dims.stoch() as usize), DType::F32, &self.device)?,
        })
    }

    /// Names of the world-model parameters (everything but actor and critic).
    pub fn is_world_model(name: &str) -> bool {
        !(name.starts_with("actor.")
            || name.starts_with("critic.")
            || name.starts_with("obs.")
            || name.starts_with("act."))
    }

    /// Index range of the blob's tensors.
    pub fn blob_tensors() -> std::ops::Range<usize> {
        0..REQUIRED_TENSORS + blob::DECODER_TENSORS
    }
}

/// `silu(LN(x w^T))` with explicit parameters `[w, g, b]`, composed.
fn dense_with(x: &Tensor, p: &[Tensor]) -> Result<Tensor> {
    let x = x.matmul(&p[0].t()?)?;
    let mean = x.mean_keepdim(D::Minus1)?;
    let d = x.broadcast_sub(&mean)?;
    let inv = (d.sqr()?.mean_keepdim(D::Minus1)? + math::LN_EPS as f64)?.sqrt()?.recip()?;
    d.broadcast_mul(&inv)?.broadcast_mul(&p[1].t()?)?.broadcast_add(&p[2].t()?)?.silu()
}

/// A head with explicit parameters in [`HeadShape::names`] order: hidden layers of three
/// tensors each, then `w2, b2`.
fn head_with(x: &Tensor, p: &[Tensor]) -> Result<Tensor> {
    let hidden = (p.len() - 2) / 3;
    let mut h = x.clone();
    for k in 0..hidden {
        h = dense_with(&h, &p[3 * k..3 * k + 3])?;
    }
    h.matmul(&p[3 * hidden].t()?)?.broadcast_add(&p[3 * hidden + 1].t()?)
}

/// `1 / (1 + exp(-x))`, composed (gradients flow).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}
