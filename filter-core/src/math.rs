//! Scalar and vector math shared by every layer.
//!
//! All transcendental functions come from `libm` on every target, so the host and the
//! Cortex-M build compute bit-identical results (the QEMU checksum test depends on it).
//! Sums run in index order from 0.0; nothing relies on fused multiply-add.

/// LayerNorm epsilon (DreamerV3 uses 1e-3).
pub const LN_EPS: f32 = 1e-3;
/// Uniform mixture weight on every categorical (1% unimix).
pub const UNIMIX: f32 = 0.01;

/// `sign(x) * ln(1 + |x|)`.
#[inline]
pub fn symlog(x: f32) -> f32 {
    libm::copysignf(libm::log1pf(libm::fabsf(x)), x)
}

/// `sign(x) * (exp(|x|) - 1)`, the inverse of [`symlog`].
#[inline]
pub fn symexp(x: f32) -> f32 {
    libm::copysignf(libm::expm1f(libm::fabsf(x)), x)
}

/// `1 / (1 + exp(-x))`.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// `x * sigmoid(x)`.
#[inline]
pub fn silu(x: f32) -> f32 {
    x * sigmoid(x)
}

/// In-place LayerNorm with gain `g` and bias `b` (any source of `f32`: a slice's
/// `iter().copied()`, a blob tensor's [`iter`](crate::tensor::Tensor::iter)):
/// `y = (x - mean) * (1 / sqrt(var + LN_EPS)) * g + b`, with the biased variance.
pub fn layer_norm(
    x: &mut [f32],
    g: impl IntoIterator<Item = f32>,
    b: impl IntoIterator<Item = f32>,
) {
    let n = x.len() as f32;
    let mut sum = 0.0f32;
    for v in x.iter() {
        sum += *v;
    }
    let mean = sum / n;
    let mut sq = 0.0f32;
    for v in x.iter() {
        let d = *v - mean;
        sq += d * d;
    }
    let inv = 1.0 / libm::sqrtf(sq / n + LN_EPS);
    for ((v, g), b) in x.iter_mut().zip(g).zip(b) {
        *v = (*v - mean) * inv * g + b;
    }
}

/// Softmax of `logits` with 1% unimix, in place: `0.99 * softmax + 0.01 / C`.
pub fn unimix_softmax(logits: &mut [f32]) {
    let mut max = f32::NEG_INFINITY;
    for v in logits.iter() {
        max = max.max(*v);
    }
    let mut sum = 0.0f32;
    for v in logits.iter_mut() {
        *v = libm::expf(*v - max);
        sum += *v;
    }
    let uniform = UNIMIX / logits.len() as f32;
    for v in logits.iter_mut() {
        *v = (1.0 - UNIMIX) * (*v / sum) + uniform;
    }
}
