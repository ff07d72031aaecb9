//! The model's layers on the tape (dense, heads, the GRU, LayerNorm, sampling), the
//! parameter layout they read, and the parameter snapshot an update takes (rounded to int8
//! rows for quantisation-aware training).

use super::tape::{Mat, Node, Tape};
use crate::error::{Result, TrainError};
use crate::model::{HostModel, HostSampling};
use filter_core::{Dims, math};

/// Where each layer's first tensor sits in [`HostModel::names`]. A dense layer is
/// `w, ln.g, ln.b`; a head is `w1, ln.g, ln.b, w2, b2` (that order, as in the blob).
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    pub(super) obs_shift: usize,
    pub(super) obs_scale: usize,
    pub(super) enc: usize,
    pub(super) img: usize,
    pub(super) gru: usize,
    pub(super) prior: usize,
    pub(super) post: usize,
    pub(super) actor: usize,
    pub(super) dec: usize,
    pub(super) reward: usize,
    pub(super) cont: usize,
    pub(super) critic: usize,
    /// Hidden layers of the training-only heads (reward, continuation, critic).
    pub(super) head_layers: usize,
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
pub fn round_device_matrices_to_int8(params: &mut [Mat]) -> Result<()> {
    let device = filter_core::blob::TENSOR_NAMES.len();
    for (idx, m) in params.iter_mut().enumerate().take(device) {
        if !filter_core::blob::is_weight_matrix(idx) || m.cols == 0 {
            continue;
        }
        for row in m.data.chunks_exact_mut(m.cols) {
            let scale = filter_core::writer::int8_row_scale(row.iter().copied()).map_err(|e| {
                // Not a valid int8 blob row, as the export would find (non-finite weights).
                TrainError::BadBlob(format!(
                    "{}: {e} (did training diverge?)",
                    filter_core::blob::TENSOR_NAMES.get(idx).copied().unwrap_or("?")
                ))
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
pub(super) struct Net<'t, 'p> {
    pub(super) t: &'t mut Tape<'p>,
    pub(super) l: Layout,
    pub(super) d: Dims,
}

impl Net<'_, '_> {
    /// `silu(LN(x w^T))` with the layer at `base`, reading `w`'s columns from `col0`.
    pub(super) fn dense(&mut self, x: Node, base: usize, col0: usize) -> Node {
        let w = self.t.param(base);
        let y = self.t.matmul_t(x, w, col0);
        self.ln_silu(y, base + 1)
    }

    pub(super) fn ln_silu(&mut self, y: Node, gain: usize) -> Node {
        let (g, b) = (self.t.param(gain), self.t.param(gain + 1));
        let y = self.t.layer_norm(y, g, b, math::LN_EPS);
        self.t.silu(y)
    }

    /// A head's logits `silu(LN(x w1^T)) w2^T + b2`.
    pub(super) fn head(&mut self, x: Node, base: usize) -> Node {
        let h = self.dense(x, base, 0);
        let (w2, b2) = (self.t.param(base + 3), self.t.param(base + 4));
        let y = self.t.matmul_t(h, w2, 0);
        self.t.add_bias(y, b2)
    }

    /// A training-only head (reward, continuation, critic) at `base`: `head_layers` hidden
    /// layers of three tensors each, then the output `w2, b2`.
    pub(super) fn train_head(&mut self, x: Node, base: usize) -> Node {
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
    pub(super) fn head_with(&mut self, x: Node, p: &[Node]) -> Node {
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
    pub(super) fn transition(&mut self, deter: Node, stoch: Node, action: Node) -> Node {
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
    pub(super) fn post_logits(&mut self, deter: Node, embed_part: Node) -> Node {
        let w = self.t.param(self.l.post);
        let y = self.t.matmul_t(deter, w, 0);
        let y = self.t.add(y, embed_part);
        let h = self.ln_silu(y, self.l.post + 1);
        let (w2, b2) = (self.t.param(self.l.post + 3), self.t.param(self.l.post + 4));
        let y = self.t.matmul_t(h, w2, 0);
        self.t.add_bias(y, b2)
    }

    /// `embed w1[:, deter..]^T`: the embedding's half of the posterior's first layer.
    pub(super) fn embed_part(&mut self, embed: Node) -> Node {
        let w = self.t.param(self.l.post);
        self.t.matmul_t(embed, w, self.d.deter as usize)
    }

    pub(super) fn probs(&mut self, logits: Node) -> Node {
        self.t.probs(logits, self.d.classes as usize, math::UNIMIX)
    }

    /// The stochastic state from probabilities (straight-through for one-hot modes).
    pub(super) fn stoch(
        &mut self,
        probs: Node,
        mode: HostSampling,
        u: Option<&[Vec<f32>]>,
    ) -> Node {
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
pub(super) fn prepare(obs: &[f32], shift: &[f32], scale: &[f32]) -> Vec<f32> {
    let o = shift.len();
    obs.iter()
        .enumerate()
        .map(|(i, v)| {
            let x = (v - shift[i % o]) / scale[i % o];
            if x == 0.0 { 0.0 } else { x.signum() * (x.abs() + 1.0).ln() }
        })
        .collect()
}
