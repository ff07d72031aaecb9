//! The weight blob: round trip, and every corruption class gives its typed error.

use da_tests::{
    Other, Tiny, blob_from, fix_crc, learned_blob_from, random_blob, random_tensors,
    test_provenance, trained_blob_from,
};
use filter_core::blob::{
    self, FORMAT_VERSION, Header, LoadError, MAGIC, PREAMBLE_LEN, TableEntry, Weights,
};
use filter_core::crc32::crc32;
use filter_core::writer;
use filter_core::{Dims, FrameStack, Input, Model, RefModel};
use proptest::prelude::*;

/// `b` with its format version set to `version` and the CRC made valid again.
fn relabelled(b: &[u8], version: u8) -> Vec<u8> {
    let mut r = b.to_vec();
    r[4] = version;
    fix_crc(&mut r);
    r
}

#[test]
fn crc32_check_value() {
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
}

#[test]
fn round_trip_preserves_header_and_every_value() {
    let dims = Dims::of::<Tiny>();
    let tensors = random_tensors(dims, 42, true);
    let b = blob_from(dims, &tensors);
    let w = Weights::parse(&b).unwrap();
    assert_eq!(w.dims, dims);
    assert_eq!(w.provenance, test_provenance());
    assert!(w.has_decoder);
    for (name, rows, cols, values) in &tensors {
        let t = w.tensor_by_name(name);
        assert_eq!((t.rows() as u32, t.cols() as u32), (*rows, *cols), "{name}");
        let got: Vec<f32> = t.iter().collect();
        assert_eq!(&got, values, "{name}");
    }
    // Layout facts from FORMAT.md.
    assert_eq!(&b[0..4], &MAGIC);
    // A frame-input blob is written as version 1, which firmware from before version 2 reads.
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), 1);
    assert_eq!(w.input, Input::Frames);
    let header_len = u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize;
    let data_start = (PREAMBLE_LEN + header_len).next_multiple_of(4);
    assert!(b[PREAMBLE_LEN + header_len..data_start].iter().all(|p| *p == 0), "zero padding");
    assert_eq!(u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize, b.len());
    let (h, _): (Header<'_>, _) = postcard::take_from_bytes(&b[16..16 + header_len]).unwrap();
    for e in &h.tensors {
        assert_eq!(e.offset % 4, 0, "{} aligned", e.name);
        assert!(e.offset as usize >= data_start);
    }
    // The random blob is labelled as such.
    let r = random_blob::<Tiny>(1, false);
    let w = Weights::parse(&r).unwrap();
    assert!(w.provenance.random_init && !w.has_decoder);
    assert_eq!(w.provenance.method, "random-init");
}

#[test]
fn the_reference_model_blob_fits_the_stm32f405_flash() {
    let b = random_blob::<RefModel>(0, true);
    assert!(b.len() < 800 * 1024, "{} bytes", b.len());
    Model::<RefModel>::from_blob(&b).unwrap();
}

#[test]
fn preamble_errors() {
    let good = random_blob::<Tiny>(1, false);
    assert!(matches!(Weights::parse(&good[..10]), Err(LoadError::Truncated { .. })));
    assert!(matches!(Weights::parse(&good[..good.len() - 1]), Err(LoadError::Truncated { .. })));
    let mut b = good.clone();
    b[0] = b'X';
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::BadMagic);
    let mut b = good.clone();
    b[4] = FORMAT_VERSION as u8 + 1;
    assert_eq!(
        Weights::parse(&b).unwrap_err(),
        LoadError::UnsupportedVersion { found: FORMAT_VERSION + 1 }
    );
    let mut b = good.clone();
    b[4] = 0;
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::UnsupportedVersion { found: 0 });
    // A version-1 body relabelled as version 2 lacks the input field.
    assert_eq!(Weights::parse(&relabelled(&good, 2)).unwrap_err(), LoadError::BadHeader);
    let mut b = good.clone();
    b[6] = 1;
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::UnsupportedFlags(1));
    let mut b = good.clone();
    b.push(0);
    assert!(matches!(Weights::parse(&b), Err(LoadError::TrailingBytes { .. })));
    let mut b = good.clone();
    let mid = b.len() / 2;
    b[mid] ^= 0x10;
    assert!(matches!(Weights::parse(&b), Err(LoadError::BadCrc { .. })));
}

#[test]
fn dims_mismatch_names_the_field() {
    let b = random_blob::<Tiny>(1, false);
    match Model::<Other>::from_blob(&b) {
        Err(LoadError::DimMismatch { field: "obs", expected: 4, found: 3 }) => {}
        other => panic!("{:?}", other.err()),
    }
    let msg = Model::<Other>::from_blob(&b).err().unwrap().to_string();
    assert!(msg.contains("obs") && msg.contains('3') && msg.contains('4'), "{msg}");
}

#[test]
fn table_errors() {
    let dims = Dims::of::<Tiny>();
    let base = random_tensors(dims, 2, false);
    // Missing tensor.
    let t: Vec<_> = base.iter().filter(|t| t.0 != "gru.w").cloned().collect();
    assert_eq!(
        Weights::parse(&blob_from(dims, &t)).unwrap_err(),
        LoadError::MissingTensor("gru.w")
    );
    // Duplicate tensor.
    let mut t = base.clone();
    t.push(base[4].clone());
    assert_eq!(
        Weights::parse(&blob_from(dims, &t)).unwrap_err(),
        LoadError::DuplicateTensor("enc.w")
    );
    // Wrong shape.
    let mut t = base.clone();
    t[4].1 += 1;
    let cols = t[4].2 as usize;
    t[4].3.extend(std::iter::repeat_n(0.0, cols));
    assert!(matches!(
        Weights::parse(&blob_from(dims, &t)),
        Err(LoadError::TensorShape { name: "enc.w", .. })
    ));
    // Non-finite weight (valid CRC: the exporter wrote it).
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut t = base.clone();
        t[10].3[7] = bad;
        assert_eq!(
            Weights::parse(&blob_from(dims, &t)).unwrap_err(),
            LoadError::NonFinite { name: "gru.w", index: 7 }
        );
    }
    // Bad scaling.
    let mut t = base.clone();
    t[1].3[2] = 0.0;
    assert_eq!(
        Weights::parse(&blob_from(dims, &t)).unwrap_err(),
        LoadError::BadScaling { name: "obs.scale", index: 2 }
    );
    let mut t = base.clone();
    t[2].3[1] = 1.0;
    assert!(matches!(Weights::parse(&blob_from(dims, &t)), Err(LoadError::BadScaling { .. })));
    // Partial decoder.
    let mut t = base.clone();
    let full = random_tensors(dims, 2, true);
    t.push(full[28].clone());
    assert!(matches!(Weights::parse(&blob_from(dims, &t)), Err(LoadError::MissingTensor(_))));
    // Unknown extra tensors are skipped.
    let mut t = base.clone();
    t.push(("reward.w", 2, 2, vec![1.0; 4]));
    assert!(Weights::parse(&blob_from(dims, &t)).is_ok());
}

#[test]
fn tensor_outside_data_and_bad_header_are_refused() {
    let good = random_blob::<Tiny>(1, false);
    let header_len = u32::from_le_bytes(good[8..12].try_into().unwrap()) as usize;
    let (h, _): (Header<'_>, _) = postcard::take_from_bytes(&good[16..16 + header_len]).unwrap();
    for (edit, name) in
        [(u32::MAX - 3, "offset past end"), (4, "offset in header"), (1, "unaligned")]
    {
        let mut h2 = h.clone();
        h2.tensors[0] = TableEntry {
            offset: if name == "unaligned" { h.tensors[0].offset + 1 } else { edit },
            ..h.tensors[0]
        };
        let enc = postcard::to_allocvec(&h2).unwrap();
        let mut b = good.clone();
        if enc.len() > header_len {
            continue; // the varint grew; covered by the other cases
        }
        b[16..16 + enc.len()].copy_from_slice(&enc);
        b[16 + enc.len()..16 + header_len].fill(0);
        fix_crc(&mut b);
        // Padding after the header is part of header_len, so a shorter encoding is refused as
        // a bad header unless the lengths match exactly.
        let err = Weights::parse(&b).unwrap_err();
        assert!(
            matches!(err, LoadError::TensorRange("obs.shift") | LoadError::BadHeader),
            "{name}: {err:?}"
        );
    }
    // Garbage header with a valid CRC.
    let mut b = good.clone();
    b[16..16 + header_len].fill(0xFF);
    fix_crc(&mut b);
    assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::BadHeader);
}

/// Flip every byte of a small blob, one at a time (all bits, and the low bit): loading must
/// fail cleanly every time (CRC-32 detects every single-byte error).
#[test]
fn every_single_byte_corruption_is_refused() {
    let good = random_blob::<Tiny>(3, false);
    da_tests::assert_every_single_byte_corruption_refused(&good);
}

#[test]
fn writer_reports_the_size_it_needs() {
    let dims = Dims::of::<Tiny>();
    let mut small = [0u8; 64];
    match writer::write_random_blob(&mut small, dims, 0, false, "x") {
        Err(writer::WriteError::BufferTooSmall { needed }) => {
            assert_eq!(needed, random_blob::<Tiny>(0, false).len())
        }
        other => panic!("{other:?}"),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    /// Arbitrary bytes never panic the loader.
    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
        let _ = Weights::parse(&bytes);
    }

    /// A valid preamble with an arbitrary (CRC-fixed) body never panics and never loads
    /// into a model.
    #[test]
    fn arbitrary_bodies_with_valid_crc_never_panic(body in prop::collection::vec(any::<u8>(), 0..400), hl in 0u32..400) {
        let mut b = Vec::new();
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        b.extend_from_slice(&0u16.to_le_bytes());
        b.extend_from_slice(&hl.to_le_bytes());
        b.extend_from_slice(&((16 + body.len() + 4) as u32).to_le_bytes());
        b.extend_from_slice(&body);
        b.extend_from_slice(&[0; 4]);
        fix_crc(&mut b);
        let _ = Weights::parse(&b);
        prop_assert!(Model::<Tiny>::from_blob(&b).is_err());
    }

    /// CRC-valid blobs whose header decodes but holds arbitrary dims, windows and tensor
    /// entries never panic (tests build with overflow checks on, so any unchecked arithmetic
    /// on the header's numbers would), and never load into a model they do not fit.
    #[test]
    fn crc_valid_headers_with_arbitrary_dims_never_panic(
        dims in prop::array::uniform6(prop_oneof![1 => Just(0u32), 6 => 2u32..8, 3 => any::<u32>()]),
        // Per table slot: keep the shape the dims imply (so parsing goes on to the ranges) or
        // take an arbitrary one; an arbitrary offset; skip the entry or not.
        entries in prop::collection::vec(
            (any::<bool>(), any::<u32>(), any::<u32>(), prop_oneof![any::<u32>(), 0u32..512], 0u8..8),
            blob::TENSOR_NAMES.len() + 1),
        window in prop::option::of(any::<u32>()),
        data_len in 0usize..256,
    ) {
        #[derive(serde::Serialize)]
        struct Head<'a> {
            dims: Dims,
            provenance: blob::Provenance<'a>,
            tensors: Vec<TableEntry<'a>>,
            input: Option<Input>,
        }
        let [obs, act, deter, groups, classes, hidden] = dims;
        let dims = Dims { obs, act, deter, groups, classes, hidden };
        let tensors = entries
            .iter()
            .enumerate()
            .filter(|(_, e)| e.4 != 0)
            .map(|(i, (keep, rows, cols, offset, _))| {
                let (r, c) = if *keep { blob::tensor_shape(i, &dims) } else { (*rows, *cols) };
                TableEntry {
                    name: blob::TENSOR_NAMES.get(i).copied().unwrap_or("extra.w"),
                    rows: r,
                    cols: c,
                    offset: *offset & !3,
                }
            })
            .collect();
        let input = window.map(|window| Input::Stack { window });
        let head = Head { dims, provenance: test_provenance(), tensors, input };
        // Version 1 has no input field; postcard encodes `None` as one 0 byte, `Some(x)` as a 1
        // byte then x, so drop the option's tag to get the version-2 layout.
        let mut header = postcard::to_allocvec(&head).unwrap();
        let version: u16 = if input.is_some() { 2 } else { 1 };
        match input {
            Some(_) => {
                let tag = header.len() - postcard::to_allocvec(&input.unwrap()).unwrap().len() - 1;
                header.remove(tag);
            }
            None => {
                header.pop();
            }
        }
        let mut b = Vec::new();
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&version.to_le_bytes());
        b.extend_from_slice(&0u16.to_le_bytes());
        b.extend_from_slice(&(header.len() as u32).to_le_bytes());
        let data_start = (PREAMBLE_LEN + header.len()).next_multiple_of(4);
        let total = data_start + data_len + 4;
        b.extend_from_slice(&(total as u32).to_le_bytes());
        b.extend_from_slice(&header);
        b.resize(total, 0);
        fix_crc(&mut b);
        match Weights::parse(&b) {
            // Only the header's own refusals, never a panic.
            Err(_) => {}
            Ok(w) => prop_assert_eq!(w.dims, dims),
        }
        let tiny = Model::<Tiny>::from_blob(&b);
        prop_assert!(tiny.is_err() || dims == Dims::of::<Tiny>());
    }

    /// Tensor shapes and the derived sizes never overflow, whatever the dims.
    #[test]
    fn shapes_of_arbitrary_dims_never_overflow(dims in prop::array::uniform6(any::<u32>())) {
        let [obs, act, deter, groups, classes, hidden] = dims;
        let d = Dims { obs, act, deter, groups, classes, hidden };
        let _ = (d.stoch(), d.feat());
        for i in 0..blob::TENSOR_NAMES.len() + 2 {
            let _ = blob::tensor_shape(i, &d);
        }
    }
}

filter_core::model_dims! {
    /// Tiny's core with 3 stacked slots of a 2-element frame.
    struct Stacked3 { obs: 9, act: 1, deter: 4, groups: 2, classes: 3, hidden: 4 }
}

fn stacked_blob(window: u32, obs: u32) -> Vec<u8> {
    let dims = Dims { obs, ..Dims::of::<Stacked3>() };
    let mut buf = vec![0u8; 1 << 16];
    let n =
        writer::write_random_blob_with_input(&mut buf, dims, Input::Stack { window }, 3, true, "t")
            .unwrap();
    buf.truncate(n);
    buf
}

#[test]
fn stacked_input_blobs_are_version_2_and_checked() {
    let b = stacked_blob(3, 9);
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), 2);
    let w = Weights::parse(&b).unwrap();
    assert_eq!(w.input, Input::Stack { window: 3 });
    assert_eq!(w.input.frame_len(9), Some(2));
    let model = Model::<Stacked3>::from_blob(&b).unwrap();
    FrameStack::<Stacked3, 3>::check(&model).unwrap();
    // A different window, or a frame-input blob, is refused by the stack.
    assert!(matches!(
        FrameStack::<Stacked3, 9>::check(&model),
        Err(LoadError::DimMismatch { field: "stack window", expected: 9, found: 3 })
    ));
    let frames = random_blob::<Stacked3>(3, false);
    assert!(FrameStack::<Stacked3, 3>::check(&Model::from_blob(&frames).unwrap()).is_err());
    // Windows that do not split the observation vector into frame + flag slots.
    assert_eq!(
        Weights::parse(&stacked_blob(2, 9)).unwrap_err(),
        LoadError::BadInput { window: 2, obs: 9 }
    );
    assert_eq!(
        Weights::parse(&stacked_blob(9, 9)).unwrap_err(),
        LoadError::BadInput { window: 9, obs: 9 }
    );
    assert_eq!(
        Weights::parse(&stacked_blob(0, 9)).unwrap_err(),
        LoadError::BadInput { window: 0, obs: 9 }
    );
}

/// The two ways of reading tensors, chosen at load: in place as `f32` (an aligned buffer on
/// a little-endian host) and decoded word by word (a misaligned buffer, or a big-endian host,
/// forced here with `parse_decoded`). Same checksum of every belief and action on the
/// scripted run, so the kernels sum in the same order on both paths.
#[test]
fn in_place_and_decoded_tensors_give_identical_results() {
    use filter_core::selftest::{Pattern, ScriptedRun};
    use filter_core::{FilterConfig, Model, RefModel};
    let mut buf = vec![0u8; 1 << 20];
    let n = filter_core::selftest::write_firmware_blob(&mut buf).unwrap();
    // Vec<u8> comes from the allocator 8-aligned; offset 1 makes a misaligned copy.
    let aligned = &buf[..n];
    let mut shifted = vec![0u8; n + 1];
    shifted[1..].copy_from_slice(aligned);
    let misaligned = &shifted[1..];
    assert_eq!(aligned.as_ptr() as usize % 4, 0);
    assert_ne!(misaligned.as_ptr() as usize % 4, 0);

    let in_place = Weights::parse(aligned).unwrap();
    let decoded = Weights::parse_decoded(aligned).unwrap();
    let unaligned = Weights::parse(misaligned).unwrap();
    assert!(in_place.reads_in_place());
    assert!(!decoded.reads_in_place());
    assert!(!unaligned.reads_in_place());
    assert!(in_place.get(filter_core::TensorId::GruW).is_in_place());
    assert!(!unaligned.get(filter_core::TensorId::GruW).is_in_place());

    let checksum = |w: Weights<'_>| {
        let model = Model::<RefModel>::from_weights(w).unwrap();
        let config = FilterConfig { seed: 7, ..FilterConfig::default() };
        let mut run = ScriptedRun::<RefModel, 10, 1>::new(&model, config, Pattern::Scripted);
        for _ in 0..120 {
            run.step();
        }
        run.checksum()
    };
    let want = checksum(in_place);
    assert_eq!(checksum(decoded), want);
    assert_eq!(checksum(unaligned), want);
}

fn trained_blob(dims: Dims, input: Input, training: blob::Training<'_>) -> Vec<u8> {
    trained_blob_from(dims, input, training, &random_tensors(dims, 42, true)).unwrap()
}

const TRAINING: blob::Training<'static> =
    blob::Training { train_ratio: 128.0, batch: 16, seq_len: 64, actor_grad: "backprop" };

#[test]
fn trained_blobs_are_version_3_and_record_the_training_settings() {
    let dims = Dims::of::<Tiny>();
    let b = trained_blob(dims, Input::Frames, TRAINING);
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), 3);
    assert_eq!(FORMAT_VERSION, 5);
    let w = Weights::parse(&b).unwrap();
    assert_eq!(w.training, Some(TRAINING));
    assert_eq!((w.dims, w.provenance, w.input), (dims, test_provenance(), Input::Frames));
    // The same tensors as the version-1 blob of the same weights, value for value.
    let v1 = blob_from(dims, &random_tensors(dims, 42, true));
    let w1 = Weights::parse(&v1).unwrap();
    assert_eq!(w1.training, None);
    for name in blob::TENSOR_NAMES {
        let (a, b): (Vec<f32>, Vec<f32>) =
            (w.tensor_by_name(name).iter().collect(), w1.tensor_by_name(name).iter().collect());
        assert_eq!(a, b, "{name}");
    }
    Model::<Tiny>::from_blob(&b).unwrap();
    // A stacked input keeps its window in version 3.
    let s = trained_blob(
        Dims { obs: 9, ..Dims::of::<Stacked3>() },
        Input::Stack { window: 3 },
        blob::Training { actor_grad: "reinforce", ..TRAINING },
    );
    let ws = Weights::parse(&s).unwrap();
    assert_eq!(ws.input, Input::Stack { window: 3 });
    assert_eq!(ws.training.unwrap().actor_grad, "reinforce");
    // Relabelled versions: a version-3 body read as version 2 has trailing header bytes, a
    // version-1 body read as version 3 lacks the input and training fields.
    assert_eq!(Weights::parse(&relabelled(&b, 2)).unwrap_err(), LoadError::BadHeader);
    assert_eq!(Weights::parse(&relabelled(&v1, 3)).unwrap_err(), LoadError::BadHeader);
}

/// Version 4: a trained blob that also describes its learner; the same tensors, the same
/// training fields, and headers relabelled across versions 3 and 4 refused.
#[test]
fn learned_blobs_are_version_4_and_record_the_learner() {
    let dims = Dims::of::<Tiny>();
    let learner = "dv3: training-only heads 2 x 128 units; critic targets fast";
    let tensors = random_tensors(dims, 42, true);
    let b = learned_blob_from(dims, TRAINING, learner, &tensors).unwrap();
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), 4);
    let w = Weights::parse(&b).unwrap();
    assert_eq!((w.training, w.learner), (Some(TRAINING), Some(learner)));
    let v3 = trained_blob(dims, Input::Frames, TRAINING);
    let w3 = Weights::parse(&v3).unwrap();
    assert_eq!(w3.learner, None);
    for name in blob::TENSOR_NAMES {
        let (a, c): (Vec<f32>, Vec<f32>) =
            (w.tensor_by_name(name).iter().collect(), w3.tensor_by_name(name).iter().collect());
        assert_eq!(a, c, "{name}");
    }
    Model::<Tiny>::from_blob(&b).unwrap();
    // Read as version 3, the learner is trailing header bytes; a version-3 body read as
    // version 4 lacks it.
    assert_eq!(Weights::parse(&relabelled(&b, 3)).unwrap_err(), LoadError::BadHeader);
    assert_eq!(Weights::parse(&relabelled(&v3, 4)).unwrap_err(), LoadError::BadHeader);
    // The learner must not excuse a bad train ratio.
    let bad = blob::Training { train_ratio: f32::NAN, ..TRAINING };
    assert_eq!(
        learned_blob_from(dims, bad, learner, &tensors),
        Err(writer::WriteError::BadTrainRatio)
    );
    // Every single-byte corruption of the version-4 header is refused or parses to a valid
    // blob, never a panic.
    let header_len = u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize;
    for at in PREAMBLE_LEN..PREAMBLE_LEN + header_len {
        for flip in [0x01u8, 0x80, 0xff] {
            let mut c = b.clone();
            c[at] ^= flip;
            fix_crc(&mut c);
            let _ = Weights::parse(&c);
        }
    }
}

#[test]
fn a_train_ratio_that_is_not_finite_and_positive_is_refused_on_write_and_on_read() {
    let dims = Dims::of::<Tiny>();
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        let training = blob::Training { train_ratio: bad, ..TRAINING };
        assert_eq!(
            trained_blob_from(dims, Input::Frames, training, &random_tensors(dims, 1, false)),
            Err(writer::WriteError::BadTrainRatio),
            "{bad}"
        );
        // A reader refuses it too: write a good blob, then patch the ratio's four bytes
        // (postcard stores an f32 as its little-endian bits) and fix the CRC.
        let mut b = trained_blob(dims, Input::Frames, TRAINING);
        let good = 128f32.to_le_bytes();
        let header_len = u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize;
        let at = (PREAMBLE_LEN..PREAMBLE_LEN + header_len - 3)
            .rev()
            .find(|&i| b[i..i + 4] == good)
            .expect("the ratio is in the header");
        b[at..at + 4].copy_from_slice(&bad.to_le_bytes());
        fix_crc(&mut b);
        assert_eq!(Weights::parse(&b).unwrap_err(), LoadError::BadHeader, "{bad}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    /// Version-3 headers with arbitrary training fields (any ratio bits, any strings and
    /// integers) never panic, and load exactly when the ratio is finite and positive.
    #[test]
    fn version_3_headers_with_arbitrary_training_fields_never_panic(
        ratio_bits in any::<u32>(),
        batch in any::<u32>(),
        seq_len in any::<u32>(),
        grad in "\\PC{0,12}",
    ) {
        let train_ratio = f32::from_bits(ratio_bits);
        let dims = Dims::of::<Tiny>();
        // Written with a valid ratio, then the ratio's four bytes (postcard stores an f32 as
        // its little-endian bits, just before the fields that follow it) replaced.
        let written = blob::Training { train_ratio: 1.0, batch, seq_len, actor_grad: &grad };
        let mut b = trained_blob(dims, Input::Frames, written);
        let header_len = u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize;
        let tail = postcard::to_allocvec(&(batch, seq_len, grad.as_str())).unwrap().len();
        let at = PREAMBLE_LEN + header_len - tail - 4;
        prop_assert_eq!(&b[at..at + 4], &1f32.to_le_bytes()[..]);
        b[at..at + 4].copy_from_slice(&ratio_bits.to_le_bytes());
        fix_crc(&mut b);
        let training = blob::Training { train_ratio, ..written };
        let ok = train_ratio.is_finite() && train_ratio > 0.0;
        match Weights::parse(&b) {
            Ok(w) => {
                prop_assert!(ok);
                let t = w.training.unwrap();
                prop_assert_eq!((t.train_ratio.to_bits(), t.batch, t.seq_len, t.actor_grad),
                    (training.train_ratio.to_bits(), batch, seq_len, grad.as_str()));
            }
            Err(e) => {
                prop_assert!(!ok, "{e}");
                prop_assert_eq!(e, LoadError::BadHeader);
            }
        }
    }
}

#[test]
fn first_changed_device_tensor_finds_one_changed_bit_and_ignores_the_decoder() {
    let dims = Dims::of::<Tiny>();
    let tensors = random_tensors(dims, 42, true);
    let b = blob_from(dims, &tensors);
    let w = Weights::parse(&b).unwrap();
    assert_eq!(w.first_changed_device_tensor(&w), None);
    // Read in place or decoded word by word: the same bits.
    assert_eq!(w.first_changed_device_tensor(&Weights::parse_decoded(&b).unwrap()), None);
    let index = |name: &str| blob::TENSOR_NAMES.iter().position(|n| *n == name).unwrap();
    let mut device_changed = 0;
    for (k, (name, ..)) in tensors.iter().enumerate() {
        // One element's lowest bit, in this tensor only.
        let mut changed = tensors.clone();
        let v = &mut changed[k].3[0];
        *v = f32::from_bits(v.to_bits() ^ 1);
        let c = blob_from(dims, &changed);
        let got = w.first_changed_device_tensor(&Weights::parse(&c).unwrap());
        if index(name) < blob::REQUIRED_TENSORS {
            assert_eq!(got, Some(index(name)), "{name}");
            device_changed += 1;
        } else {
            assert_eq!(got, None, "{name} is the decoder's");
        }
    }
    assert_eq!(device_changed, blob::REQUIRED_TENSORS);
}
