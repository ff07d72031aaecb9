//! Hand-checkable numbers for the model math. The expected values were computed in float64
//! by a plain Python transcription of the equations in `filter_core::model` (no numpy):
//! LayerNorm with eps 1e-3 and biased variance, DreamerV3's GRU
//! `h' = σ(u-1)·tanh(σ(r)·c) + (1-σ(u-1))·h`, softmax with 1% unimix.

use da_tests::{blob_from, random_tensors};
use filter_core::math::{layer_norm, symlog, unimix_softmax};
use filter_core::{Dims, Latent, Model};

filter_core::model_dims! {
    /// Two-unit model for the GRU golden vector.
    pub struct Golden { obs: 2, act: 1, deter: 2, groups: 1, classes: 2, hidden: 2 }
}

fn close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((*g as f64 - w).abs() <= tol, "element {i}: got {g}, want {w}");
    }
}

#[test]
fn layer_norm_golden() {
    let mut x = [1.0f32, 2.0, 3.0, 4.0];
    layer_norm(&mut x, [1.0; 4], [0.0; 4]);
    close(
        &x,
        &[-1.3411044519645503, -0.4470348173215168, 0.4470348173215168, 1.3411044519645503],
        1e-6,
    );
    // Gain and bias apply after normalisation.
    let mut y = [1.0f32, 2.0, 3.0, 4.0];
    layer_norm(&mut y, [2.0; 4], [0.5; 4]);
    close(
        &y,
        &[-2.1822089039291006, -0.3940696346430336, 1.3940696346430336, 3.1822089039291006],
        1e-6,
    );
}

#[test]
fn unimix_softmax_and_symlog_golden() {
    let mut l = [1.0f32, 2.0, 0.5];
    unimix_softmax(&mut l);
    close(&l, &[0.2322449919792609, 0.6255797353529781, 0.14217527266776092], 1e-7);
    close(
        &[symlog(-2.5), symlog(0.0), symlog(2.5)],
        &[-1.252762968495368, 0.0, 1.252762968495368],
        1e-7,
    );
}

#[test]
fn gru_transition_golden() {
    let dims = Dims::of::<Golden>();
    let mut tensors = random_tensors(dims, 1, false);
    let mut set = |name: &str, v: Vec<f32>| {
        let t = tensors.iter_mut().find(|t| t.0 == name).unwrap();
        assert_eq!(t.3.len(), v.len(), "{name}");
        t.3 = v;
    };
    set("img.w", vec![0.5, -0.25, 1.0, 0.0, 0.75, -0.5]);
    set("img.ln.g", vec![1.0, 0.5]);
    set("img.ln.b", vec![0.1, -0.2]);
    #[rustfmt::skip]
    set("gru.w", vec![
        0.2, -0.1, 0.3, 0.05,
        0.4, 0.1, -0.2, 0.3,
        -0.3, 0.2, 0.1, 0.6,
        0.1, 0.5, -0.4, 0.2,
        0.25, -0.35, 0.15, -0.05,
        -0.15, 0.45, 0.35, 0.1,
    ]);
    set("gru.ln.g", vec![1.0, 0.9, 1.1, 0.8, 1.2, 1.0]);
    set("gru.ln.b", vec![0.0, 0.1, -0.1, 0.05, 0.2, -0.3]);
    let blob = blob_from(dims, &tensors);
    let model = Model::<Golden>::from_blob(&blob).unwrap();
    let prev = Latent::<Golden> { deter: [0.3, -0.6], stoch: [1.0, 0.0] };
    let h = model.transition(&prev, &[0.4]);
    close(&h, &[-0.5000952697744491, -0.5458156404476627], 2e-6);
}
