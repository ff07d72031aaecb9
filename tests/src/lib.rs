//! Shared helpers for the workspace tests and the benchmark: small model types, blob
//! builders, and the brute-force reference filter (the oracle).
#![deny(missing_docs)]

use filter_core::blob::{self, Provenance, TENSOR_NAMES, Training, tensor_shape};
use filter_core::writer::{self, TensorSource};
use filter_core::{Dims, Input, Latent, Model, ModelDims, Sampling, StepKey, Vector};

pub mod cycles;
pub mod node;
pub mod oracle;
pub mod qemu;

filter_core::model_dims! {
    /// A tiny model for property tests (fast enough for 10,000 cases).
    pub struct Tiny { obs: 3, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

filter_core::model_dims! {
    /// A model with other dims, for mismatch tests.
    pub struct Other { obs: 4, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

/// [`random_blob`] with the weight matrices stored as `weights` (int8: quantised row by
/// row, format version 5).
pub fn random_blob_as<M: ModelDims>(
    seed: u64,
    with_decoder: bool,
    weights: blob::Encoding,
) -> Vec<u8> {
    let (dims, input) = (Dims::of::<M>(), Input::Frames);
    let write = |out: &mut [u8]| {
        writer::write_random_blob_as(out, dims, input, seed, with_decoder, "test", weights)
    };
    let needed = match write(&mut []) {
        Err(writer::WriteError::BufferTooSmall { needed }) => needed,
        other => panic!("sizing the blob failed: {other:?}"),
    };
    let mut out = vec![0u8; needed];
    let n = write(&mut out).expect("random blob fits its own size");
    out.truncate(n);
    out
}

/// A deterministic random-weight blob for `M` in a `Vec`.
pub fn random_blob<M: ModelDims>(seed: u64, with_decoder: bool) -> Vec<u8> {
    let dims = Dims::of::<M>();
    let needed = match writer::write_random_blob(&mut [], dims, seed, with_decoder, "test") {
        Err(writer::WriteError::BufferTooSmall { needed }) => needed,
        other => panic!("sizing the blob failed: {other:?}"),
    };
    let mut out = vec![0u8; needed];
    let n = writer::write_random_blob(&mut out, dims, seed, with_decoder, "test")
        .expect("random blob fits its own size");
    out.truncate(n);
    out
}

/// Makes a blob's trailing CRC-32 valid again after an edit.
pub fn fix_crc(b: &mut [u8]) {
    let n = b.len();
    let crc = filter_core::crc32::crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
}

/// Flips every byte of `good` (a blob that loads), one at a time (all bits, and the low
/// bit), and asserts that loading fails every time (CRC-32 detects every single-byte error).
pub fn assert_every_single_byte_corruption_refused(good: &[u8]) {
    assert!(filter_core::Weights::parse(good).is_ok());
    for i in 0..good.len() {
        for mask in [0xFFu8, 0x01] {
            let mut b = good.to_vec();
            b[i] ^= mask;
            assert!(filter_core::Weights::parse(&b).is_err(), "byte {i} ^ {mask:#x} accepted");
        }
    }
}

/// Provenance used by the test blobs.
pub fn test_provenance() -> Provenance<'static> {
    Provenance {
        task: "test",
        delay: "none",
        method: "test",
        seed: 0,
        commit: "0000000",
        env_steps: 0,
        random_init: false,
    }
}

/// Writes a blob from explicit tensors `(name, rows, cols, values)`.
pub fn blob_from(dims: Dims, tensors: &[(&str, u32, u32, Vec<f32>)]) -> Vec<u8> {
    write_from(tensors, |out, sources| writer::write_blob(out, dims, test_provenance(), sources))
        .expect("write")
}

/// Writes a trained blob (format version 3, with `training`) from explicit tensors; the
/// writer's error if it refuses.
pub fn trained_blob_from(
    dims: Dims,
    input: Input,
    training: Training<'_>,
    tensors: &[(&str, u32, u32, Vec<f32>)],
) -> Result<Vec<u8>, writer::WriteError> {
    write_from(tensors, |out, sources| {
        writer::write_trained_blob(out, dims, input, test_provenance(), training, sources)
    })
}

/// Writes a trained blob with a learner description (format version 4) from explicit
/// tensors; the writer's error if it refuses.
pub fn learned_blob_from(
    dims: Dims,
    training: Training<'_>,
    learner: &str,
    tensors: &[(&str, u32, u32, Vec<f32>)],
) -> Result<Vec<u8>, writer::WriteError> {
    write_from(tensors, |out, sources| {
        writer::write_learned_blob(
            out,
            dims,
            Input::Frames,
            test_provenance(),
            training,
            learner,
            sources,
        )
    })
}

/// Writes a blob as `spec` says from explicit tensors; the writer's error if it refuses.
pub fn blob_as_from(
    spec: &writer::BlobSpec<'_>,
    tensors: &[(&str, u32, u32, Vec<f32>)],
) -> Result<Vec<u8>, writer::WriteError> {
    write_from(tensors, |out, sources| writer::write_blob_as(out, spec, sources))
}

/// Runs a blob writer over explicit tensors: once to size the buffer, once to write.
fn write_from(
    tensors: &[(&str, u32, u32, Vec<f32>)],
    write: impl Fn(&mut [u8], &[TensorSource<'_>]) -> Result<usize, writer::WriteError>,
) -> Result<Vec<u8>, writer::WriteError> {
    let fills: Vec<Box<dyn Fn(usize) -> f32 + '_>> = tensors
        .iter()
        .map(|(_, _, _, v)| Box::new(move |i: usize| v[i]) as Box<dyn Fn(usize) -> f32>)
        .collect();
    let sources: Vec<TensorSource<'_>> = tensors
        .iter()
        .zip(&fills)
        .map(|((name, rows, cols, _), f)| TensorSource {
            name,
            rows: *rows,
            cols: *cols,
            values: f.as_ref(),
        })
        .collect();
    let needed = match write(&mut [], &sources) {
        Err(writer::WriteError::BufferTooSmall { needed }) => needed,
        Err(e) => return Err(e),
        Ok(n) => n,
    };
    let mut out = vec![0u8; needed];
    let n = write(&mut out, &sources)?;
    out.truncate(n);
    Ok(out)
}

/// The full tensor list of a random-init model of `dims`, as explicit values (to edit).
pub fn random_tensors(
    dims: Dims,
    seed: u64,
    with_decoder: bool,
) -> Vec<(&'static str, u32, u32, Vec<f32>)> {
    let count = blob::REQUIRED_TENSORS + if with_decoder { blob::DECODER_TENSORS } else { 0 };
    (0..count)
        .map(|idx| {
            let (rows, cols) = tensor_shape(idx, &dims);
            let vals = (0..(rows * cols) as usize)
                .map(|i| writer::random_init_value(idx, &dims, seed, i))
                .collect();
            (TENSOR_NAMES[idx], rows, cols, vals)
        })
        .collect()
}

/// Runs the plain (undelayed) posterior filter over `obs` and `actions` (`actions[t]` is
/// applied after tick `t`), returning the latent at every tick.
pub fn posterior_filter<M: ModelDims, const K: usize>(
    model: &Model<'_, M>,
    obs: &[M::Obs],
    actions: &[M::Act],
    sampling: Sampling,
    seed: u64,
) -> Vec<[Latent<M>; K]> {
    let mut x = [Latent::<M>::ZERO; K];
    let mut out = Vec::new();
    for (t, o) in obs.iter().enumerate() {
        let a = if t == 0 { M::Act::ZERO } else { actions[t - 1] };
        for (k, p) in x.iter_mut().enumerate() {
            *p = model.step(
                p,
                &a,
                Some(o),
                sampling,
                StepKey { seed, tick: t as u64, particle: k as u32 },
            );
        }
        out.push(x);
    }
    out
}
