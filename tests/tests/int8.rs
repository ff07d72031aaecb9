//! int8 weight matrices (format version 5): the writer's quantisation, the reader's checks,
//! the kernels against an independent reference, and the model's accuracy against `f32`.

use da_tests::{
    Tiny, blob_as_from, fix_crc, random_blob, random_blob_as, random_tensors, test_provenance,
};
use filter_core::blob::{
    Encoding, HeaderV5, LoadError, TENSOR_NAMES, TensorId, Weights, is_weight_matrix,
};
use filter_core::tensor::{INT8_BLOCK, Tensor};
use filter_core::writer::{self, BlobSpec};
use filter_core::{ActionMode, Dims, Input, Latent, Model, RefModel, Sampling, StepKey};

filter_core::model_dims! {
    /// A model whose `deter` (520) is wider than one quantisation block (512), so the prior
    /// head's and the actor's inputs are quantised in two blocks.
    pub struct Wide { obs: 3, act: 2, deter: 520, groups: 2, classes: 3, hidden: 5 }
}

const INT8: Encoding = Encoding::Int8Rows;

fn header_len(b: &[u8]) -> usize {
    u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize
}

/// `b` with its version-5 header edited by `f` (the edit must keep the encoded length) and
/// the CRC made valid again.
fn edit_header(b: &[u8], f: impl FnOnce(&mut HeaderV5<'_>)) -> Vec<u8> {
    let hl = header_len(b);
    let mut h: HeaderV5<'_> = postcard::from_bytes(&b[16..16 + hl]).unwrap();
    f(&mut h);
    let encoded = postcard::to_allocvec(&h).unwrap();
    assert_eq!(encoded.len(), hl, "the edit changed the header's length");
    let mut r = b.to_vec();
    r[16..16 + hl].copy_from_slice(&encoded);
    fix_crc(&mut r);
    r
}

/// The table entry of tensor `name`: (rows, cols, offset).
fn entry(b: &[u8], name: &str) -> (usize, usize, usize) {
    let h: HeaderV5<'_> = postcard::from_bytes(&b[16..16 + header_len(b)]).unwrap();
    let e = h.tensors.iter().find(|e| e.name == name).unwrap();
    (e.rows as usize, e.cols as usize, e.offset as usize)
}

#[test]
fn int8_blob_is_version_5_with_quantised_matrices_and_f32_vectors() {
    let f32_blob = random_blob::<RefModel>(4, true);
    let int8_blob = random_blob_as::<RefModel>(4, true, INT8);
    let (wf, wq) = (Weights::parse(&f32_blob).unwrap(), Weights::parse(&int8_blob).unwrap());
    assert_eq!((wf.version, wf.encoding), (1, Encoding::F32));
    assert_eq!((wq.version, wq.encoding), (5, INT8));
    assert_eq!(wq.provenance, wf.provenance);
    assert!(wq.has_decoder && wq.training.is_none() && wq.learner.is_none());
    // About a quarter of the size: one byte per weight plus a scale per row.
    assert!(int8_blob.len() * 3 < f32_blob.len(), "{} vs {}", int8_blob.len(), f32_blob.len());
    for (i, name) in TENSOR_NAMES.iter().enumerate() {
        let (f, q) = (wf.tensor(i), wq.tensor(i));
        assert_eq!((f.rows(), f.cols(), f.len()), (q.rows(), q.cols(), q.len()), "{name}");
        if !is_weight_matrix(i) {
            assert_eq!(q.encoding(), Encoding::F32, "{name}");
            assert!(f.iter().zip(q.iter()).all(|(a, b)| a.to_bits() == b.to_bits()), "{name}");
            continue;
        }
        assert_eq!(q.encoding(), INT8, "{name}");
        for row in 0..q.rows() {
            let scale = q.row_scale(row).unwrap();
            let cols = q.cols();
            let max = (0..cols).map(|j| f.get(row * cols + j).abs()).fold(0.0f32, f32::max);
            assert_eq!(scale, max / 127.0, "{name} row {row}: scale is max|w| / 127");
            for j in 0..cols {
                let (w, wq) = (f.get(row * cols + j), q.get(row * cols + j));
                assert!((w - wq).abs() <= 0.5 * scale * 1.0001, "{name}[{row},{j}]: {w} vs {wq}");
                assert_ne!(q.code(row * cols + j), Some(i8::MIN));
            }
        }
    }
}

/// The kernel's contract, computed independently: quantise each block of at most 512 input
/// elements to int16 with `s = max|x| / 32767`, sum `q * p` exactly (here in i64), and add
/// `(scale[i] * s) * sum` to each row, block after block.
fn reference_matvec(t: &Tensor<'_>, col: usize, x: &[f32], out: &mut [f32]) {
    for (b, block) in x.chunks(INT8_BLOCK).enumerate() {
        let max = block.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        if max == 0.0 {
            continue;
        }
        let inv = 32767.0 / max;
        let p: Vec<i64> =
            block.iter().map(|v| (v * inv).round().clamp(-32767.0, 32767.0) as i64).collect();
        let s = max / 32767.0;
        for (i, y) in out.iter_mut().enumerate() {
            let at = i * t.cols() + col + b * INT8_BLOCK;
            let sum: i64 =
                p.iter().enumerate().map(|(j, p)| t.code(at + j).unwrap() as i64 * p).sum();
            assert!(sum.abs() < i32::MAX as i64);
            *y += (t.row_scale(i).unwrap() * s) * sum as f32;
        }
    }
}

fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let h = (i as u32).wrapping_mul(2654435761).wrapping_add(seed.wrapping_mul(40503));
            ((h >> 8) as f32 / (1 << 24) as f32 - 0.5) * 3.0
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn int8_kernels_equal_the_reference_bit_for_bit() {
    let blob = random_blob_as::<Wide>(9, true, INT8);
    let w = Weights::parse(&blob).unwrap();
    // Two blocks (512 + 8), rows in fours plus a remainder of one (5 rows).
    let prior = w.get(TensorId::PriorW1);
    let x = pseudo_random(520, 1);
    let (mut got, mut want) = (vec![0.25f32; 5], vec![0.25f32; 5]);
    prior.matvec_acc(0, &x, &mut got);
    reference_matvec(&prior, 0, &x, &mut want);
    assert_eq!(bits(&got), bits(&want));
    // A column offset, and the decoder's 3 output rows (no four-row block at all).
    let actor = w.get(TensorId::ActorW1);
    let x = pseudo_random(100, 2);
    let (mut got, mut want) = (vec![0.0f32; 5], vec![0.0f32; 5]);
    actor.matvec_acc(7, &x, &mut got);
    reference_matvec(&actor, 7, &x, &mut want);
    assert_eq!(bits(&got), bits(&want));
    // Full chunks of eight columns and an odd tail (13 = 8 + 5): the tail's last code sits
    // alone in the low half of its word.
    let x = pseudo_random(13, 8);
    let (mut got, mut want) = (vec![0.0f32; 5], vec![0.0f32; 5]);
    actor.matvec_acc(3, &x, &mut got);
    reference_matvec(&actor, 3, &x, &mut want);
    assert_eq!(bits(&got), bits(&want));
    let dec = w.get(TensorId::DecW2);
    let x = pseudo_random(5, 3);
    let (mut got, mut want) = (vec![0.0f32; 3], vec![0.0f32; 3]);
    dec.matvec_acc(0, &x, &mut got);
    reference_matvec(&dec, 0, &x, &mut want);
    assert_eq!(bits(&got), bits(&want));
    // Side-by-side parts: each part quantised on its own, the same as one call per part.
    let gru = w.get(TensorId::GruW);
    let (xa, xh) = (pseudo_random(5, 4), pseudo_random(520, 5));
    let mut got = vec![0.0f32; gru.rows()];
    gru.matvec_acc_parts(0, &[&xa, &xh], &mut got);
    let mut want = vec![0.0f32; gru.rows()];
    reference_matvec(&gru, 0, &xa, &mut want);
    reference_matvec(&gru, 5, &xh, &mut want);
    assert_eq!(bits(&got), bits(&want));
    // An output shorter than the matrix: its rows only, each with its own scale (3 of 5
    // rows: one pair and a remainder row).
    let x = pseudo_random(520, 9);
    let (mut got, mut want) = (vec![0.0f32; 3], vec![0.0f32; 5]);
    prior.matvec_acc(0, &x, &mut got);
    reference_matvec(&prior, 0, &x, &mut want);
    assert_eq!(bits(&got), bits(&want[..3]));
    // Columns that do not fit: nothing, as for f32.
    let mut untouched = vec![1.0f32; 5];
    prior.matvec_acc(10, &pseudo_random(520, 6), &mut untouched);
    assert_eq!(untouched, vec![1.0; 5]);
    // A non-finite input poisons every output.
    let mut nan_in = pseudo_random(520, 7);
    nan_in[300] = f32::INFINITY;
    let mut out = vec![0.0f32; 5];
    prior.matvec_acc(0, &nan_in, &mut out);
    assert!(out.iter().all(|v| v.is_nan()));
}

#[test]
fn sparse_int8_kernel_equals_the_dense_one_exactly() {
    let blob = random_blob_as::<RefModel>(5, false, INT8);
    let w = Weights::parse(&blob).unwrap();
    let img = w.get(TensorId::ImgW);
    let z = Dims::of::<RefModel>().stoch() as usize;
    // One-hot latents (the model's use), and a dense vector past the sparse list's size.
    let mut one_hot = vec![0.0f32; z];
    one_hot.iter_mut().step_by(8).for_each(|v| *v = 1.0);
    let mut dense_x = pseudo_random(z, 8);
    dense_x[3] = 0.0;
    for x in [one_hot, dense_x] {
        let (mut sparse, mut dense) = (vec![0.5f32; img.rows()], vec![0.5f32; img.rows()]);
        img.matvec_acc_sparse(0, &x, &mut sparse);
        img.matvec_acc(0, &x, &mut dense);
        assert_eq!(bits(&sparse), bits(&dense));
    }
}

#[test]
fn int8_model_tracks_the_f32_model() {
    // The same random weights, f32 and int8: one posterior and one prior step from the same
    // latent, the actor and the decoder. Measured differences (max abs, random weights):
    // deter 3.8e-3, posterior 6.1e-4, prior 8.0e-4 (probabilities), action 3.5e-3, decoder
    // 5.8e-3; the bounds below leave a factor of about 5.
    let (bf, bq) = (random_blob::<RefModel>(6, true), random_blob_as::<RefModel>(6, true, INT8));
    let (mf, mq) =
        (Model::<RefModel>::from_blob(&bf).unwrap(), Model::<RefModel>::from_blob(&bq).unwrap());
    let mut prev = Latent::<RefModel>::ZERO;
    prev.stoch.iter_mut().step_by(8).for_each(|v| *v = 1.0);
    prev.deter.iter_mut().enumerate().for_each(|(i, v)| *v = ((i as f32) * 0.37).sin() * 0.8);
    let act = [0.3f32, -0.5, 0.1, 0.9, -0.9, 0.0];
    let obs: [f32; 17] = core::array::from_fn(|i| ((i as f32) * 0.71).cos() * 2.0);
    let max_diff =
        |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let (df, dq) = (mf.transition(&prev, &act), mq.transition(&prev, &act));
    let deter_err = max_diff(&df, &dq);
    let (pf, pq) = (mf.stoch_probs(&df, Some(&obs)), mq.stoch_probs(&df, Some(&obs)));
    let post_err = max_diff(&pf, &pq);
    let (qf, qq) = (mf.stoch_probs(&df, None), mq.stoch_probs(&df, None));
    let prior_err = max_diff(&qf, &qq);
    let key = StepKey { seed: 1, tick: 0, particle: 0 };
    let lf = mf.step(&prev, &act, Some(&obs), Sampling::Probs, key);
    let feat = mf.features(&[lf]);
    let (af, aq) = (mf.act(&feat, ActionMode::Mean, 0), mq.act(&feat, ActionMode::Mean, 0));
    let act_err = max_diff(af.as_slice(), aq.as_slice());
    let (of, oq) = (mf.decode(&feat).unwrap(), mq.decode(&feat).unwrap());
    let dec_err = max_diff(of.as_slice(), oq.as_slice());
    eprintln!(
        "int8 vs f32: deter {deter_err:.2e} posterior {post_err:.2e} prior {prior_err:.2e} action {act_err:.2e} decoder {dec_err:.2e}"
    );
    assert!(deter_err > 0.0, "int8 and f32 cannot agree exactly");
    assert!(
        deter_err < 5e-3 && post_err < 2e-3 && prior_err < 2e-3,
        "{deter_err} {post_err} {prior_err}"
    );
    assert!(act_err < 2e-2 && dec_err < 5e-2, "{act_err} {dec_err}");
}

#[test]
fn int8_blobs_read_alike_in_place_decoded_and_misaligned() {
    let blob = random_blob_as::<Tiny>(7, true, INT8);
    let mut shifted = vec![0u8; blob.len() + 1];
    shifted[1..].copy_from_slice(&blob);
    let views = [
        Weights::parse(&blob).unwrap(),
        Weights::parse_decoded(&blob).unwrap(),
        Weights::parse(&shifted[1..]).unwrap(),
    ];
    let models: Vec<_> =
        views.into_iter().map(|w| Model::<Tiny>::from_weights(w).unwrap()).collect();
    let prev = Latent::<Tiny>::ZERO;
    let key = StepKey { seed: 3, tick: 1, particle: 0 };
    let steps: Vec<_> = models
        .iter()
        .map(|m| m.step(&prev, &[0.2, -0.4], Some(&[0.5, 1.0, -2.0]), Sampling::Sample, key))
        .collect();
    assert_eq!(steps[0], steps[1]);
    assert_eq!(steps[0], steps[2]);
}

#[test]
fn bad_int8_data_is_refused_with_typed_errors() {
    let good = random_blob_as::<Tiny>(2, false, INT8);
    assert!(Model::<Tiny>::from_blob(&good).is_ok());
    let (rows, _cols, offset) = entry(&good, "gru.w");
    // A -128 code: row 1, column 2.
    let mut b = good.clone();
    let cols = entry(&good, "gru.w").1;
    b[offset + 4 * rows + cols + 2] = 0x80;
    fix_crc(&mut b);
    assert_eq!(
        Weights::parse(&b).unwrap_err(),
        LoadError::BadCode { name: "gru.w", index: (cols + 2) as u32 }
    );
    // Row scales that are zero, negative, NaN, infinite, or so large that 127 * s overflows.
    for scale in [0.0f32, -0.1, f32::NAN, f32::INFINITY, 3e36] {
        let mut b = good.clone();
        b[offset + 8..offset + 12].copy_from_slice(&scale.to_le_bytes());
        fix_crc(&mut b);
        assert_eq!(
            Weights::parse(&b).unwrap_err(),
            LoadError::BadRowScale { name: "gru.w", row: 2 },
            "scale {scale}"
        );
    }
    // A vector stored as int8.
    let b = edit_header(&good, |h| {
        h.tensors.iter_mut().find(|e| e.name == "obs.shift").unwrap().encoding = INT8
    });
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::Int8NotAllowed("obs.shift"));
    // One matrix f32 among int8 ones, and one int8 among f32 ones.
    let b = edit_header(&good, |h| {
        h.tensors.iter_mut().find(|e| e.name == "post.w1").unwrap().encoding = Encoding::F32
    });
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::MixedEncodings("post.w1"));
    let b = edit_header(&good, |h| {
        h.tensors.iter_mut().find(|e| e.name == "enc.w").unwrap().encoding = Encoding::F32
    });
    assert!(matches!(Weights::parse(&b).unwrap_err(), LoadError::MixedEncodings(_)));
    // An int8 table entry that runs past the data (its scales fit, its codes do not).
    let data_end = good.len() - 4;
    let b = edit_header(&good, |h| {
        let e = h.tensors.iter_mut().find(|e| e.name == "actor.w2").unwrap();
        e.offset = ((data_end - 4 * e.rows as usize) & !3) as u32;
    });
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::TensorRange("actor.w2"));
    // Every message names the problem.
    for e in [
        LoadError::BadCode { name: "gru.w", index: 3 },
        LoadError::BadRowScale { name: "gru.w", row: 2 },
        LoadError::Int8NotAllowed("obs.shift"),
        LoadError::MixedEncodings("post.w1"),
    ] {
        let text = e.to_string();
        assert!(text.contains("int8") || text.contains("f32"), "{text}");
    }
}

/// CRC-32 detects every single-byte error; the int8 blob is no exception.
#[test]
fn every_single_byte_corruption_of_an_int8_blob_is_refused() {
    let good = random_blob_as::<Tiny>(3, false, INT8);
    da_tests::assert_every_single_byte_corruption_refused(&good);
    // An int8 blob relabelled as an older version does not decode.
    for version in 1..=4u8 {
        let mut b = good.clone();
        b[4] = version;
        fix_crc(&mut b);
        assert!(Weights::parse(&b).is_err(), "version {version}");
    }
}

#[test]
fn the_writer_refuses_weights_it_cannot_quantise_and_keeps_f32_blobs_as_they_were() {
    let dims = Dims::of::<Tiny>();
    let mut tensors = random_tensors(dims, 1, false);
    tensors.iter_mut().find(|t| t.0 == "prior.w2").unwrap().3[4] = f32::NAN;
    let spec = |weights| BlobSpec {
        dims,
        input: Input::Frames,
        provenance: test_provenance(),
        training: None,
        learner: None,
        weights,
    };
    assert_eq!(
        blob_as_from(&spec(INT8), &tensors).unwrap_err(),
        writer::WriteError::NonFiniteWeight
    );
    // An all-zero row gets scale 1 and zero codes.
    let mut tensors = random_tensors(dims, 1, false);
    let cols = tensors.iter().find(|t| t.0 == "enc.w").unwrap().2 as usize;
    tensors.iter_mut().find(|t| t.0 == "enc.w").unwrap().3[..cols].fill(0.0);
    let b = blob_as_from(&spec(INT8), &tensors).unwrap();
    let enc = Weights::parse(&b).unwrap().get(TensorId::EncW);
    assert_eq!(enc.row_scale(0), Some(1.0));
    assert!((0..cols).all(|j| enc.code(j) == Some(0)));
    // f32 through the general writer is the same bytes as the f32 writer's.
    let tensors = random_tensors(dims, 1, false);
    assert_eq!(
        blob_as_from(&spec(Encoding::F32), &tensors).unwrap(),
        da_tests::blob_from(dims, &tensors)
    );
}

/// The large firmware's blob is the shipped trained model as flashed: no decoder, the device
/// tensors bit-equal, the same actions; what is not the larger int8 model is refused.
#[test]
fn large_firmware_blob_is_the_shipped_model_without_its_decoder() {
    use filter_core::LargeModel;
    use filter_core::selftest::{FirmwareBlobError, SHIPPED_LARGE_BLOB, write_large_firmware_blob};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let shipped = std::fs::read(root.join(SHIPPED_LARGE_BLOB)).unwrap();
    let mut out = vec![0u8; 1 << 20];
    let n = write_large_firmware_blob(&shipped, &mut out).unwrap();
    let (full, flashed) = (Weights::parse(&shipped).unwrap(), Weights::parse(&out[..n]).unwrap());
    assert!(full.has_decoder && !flashed.has_decoder);
    assert_eq!((flashed.encoding, flashed.provenance), (INT8, full.provenance));
    assert!(n < 800_000 && shipped.len() > 850_000, "{n} of {}", shipped.len());
    // The same policy: equal actions from equal beliefs over a few ticks of observations.
    let (a, b) = (
        Model::<LargeModel>::from_weights(full).unwrap(),
        Model::<LargeModel>::from_weights(flashed).unwrap(),
    );
    let (mut la, mut lb) = (Latent::<LargeModel>::ZERO, Latent::<LargeModel>::ZERO);
    let act = [0.0f32; 6];
    for tick in 0..5u64 {
        let obs: [f32; 17] = core::array::from_fn(|i| ((i as f32) * 0.37 + tick as f32).sin());
        let key = StepKey { seed: 3, tick, particle: 0 };
        la = a.step(&la, &act, Some(&obs), Sampling::Sample, key);
        lb = b.step(&lb, &act, Some(&obs), Sampling::Sample, key);
        assert!(la == lb, "tick {tick}");
        let (fa, fb) = (a.features(&[la]), b.features(&[lb]));
        assert_eq!(a.act(&fa, ActionMode::Mean, tick), b.act(&fb, ActionMode::Mean, tick));
    }
    // Refusals: a reference-model blob, a corrupt one, an output too small.
    let reference = random_blob_as::<RefModel>(1, false, INT8);
    assert_eq!(
        write_large_firmware_blob(&reference, &mut out),
        Err(FirmwareBlobError::NotLargeInt8)
    );
    let mut corrupt = shipped.clone();
    corrupt[shipped.len() / 2] ^= 0x10;
    assert!(matches!(
        write_large_firmware_blob(&corrupt, &mut out),
        Err(FirmwareBlobError::Load(LoadError::BadCrc { .. }))
    ));
    assert!(matches!(
        write_large_firmware_blob(&shipped, &mut out[..1000]),
        Err(FirmwareBlobError::Write(writer::WriteError::BufferTooSmall { .. }))
    ));
}

/// The portable int8 kernels (one row and two rows) equal an exact `i64` sum on random
/// shapes: every tail length, weight rows at every byte offset, full blocks at the
/// accumulator's bound (the QEMU test runs the same check with the DSP kernel beside them).
#[test]
fn int8_kernels_equal_exact_sums() {
    for seed in 0..4 {
        let c = filter_core::selftest::int8_kernel_check(500, seed).unwrap();
        assert_eq!(c.cases, 500);
        assert!(c.macs > 500 * 2 * 2, "{c:?}");
    }
}
