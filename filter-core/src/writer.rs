//! Writing a weight blob (`FORMAT.md`) into a caller's buffer, without allocation: each
//! tensor's values come from a callback. Also the deterministic random initial weights that
//! firmware tests and tools use when no trained blob is at hand.

use crate::blob::{
    DECODER_TENSORS, Header, HeaderV2, HeaderV3, HeaderV4, HeaderV5, Input, MAGIC, MAX_TENSORS,
    PREAMBLE_LEN, Provenance, REQUIRED_TENSORS, TENSOR_NAMES, TableEntry, TableEntryV5, Training,
    Weights, is_weight_matrix, tensor_shape,
};
use crate::crc32::crc32;
use crate::dims::Dims;
use crate::tensor::{Encoding, INT8_MAX};

/// Why a blob could not be written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum WriteError {
    /// The output buffer is too small; `needed` bytes are required.
    BufferTooSmall {
        /// Bytes required.
        needed: usize,
    },
    /// More than [`MAX_TENSORS`] tensors.
    TooManyTensors,
    /// The header could not be encoded.
    Encode,
    /// The blob would exceed 4 GiB.
    TooLarge,
    /// The training settings' train ratio is not finite and positive (a reader would refuse
    /// the header).
    BadTrainRatio,
    /// A weight to be stored as int8 is not finite (it has no int8 code).
    NonFiniteWeight,
}

impl core::fmt::Display for WriteError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WriteError::BufferTooSmall { needed } => {
                write!(f, "output buffer too small: {needed} bytes needed")
            }
            WriteError::TooManyTensors => write!(f, "more than {MAX_TENSORS} tensors"),
            WriteError::Encode => write!(f, "header encoding failed"),
            WriteError::TooLarge => write!(f, "blob would exceed 4 GiB"),
            WriteError::BadTrainRatio => {
                write!(f, "the train ratio must be finite and positive")
            }
            WriteError::NonFiniteWeight => {
                write!(f, "a weight to be stored as int8 is not finite")
            }
        }
    }
}

impl core::error::Error for WriteError {}

/// One tensor to write: name, shape, and a function giving element `i` (row-major).
pub struct TensorSource<'s> {
    /// Name (see [`TENSOR_NAMES`]).
    pub name: &'s str,
    /// Rows.
    pub rows: u32,
    /// Columns.
    pub cols: u32,
    /// Element `i` of `rows * cols`.
    pub values: &'s dyn Fn(usize) -> f32,
}

/// Everything a blob says besides its tensors.
#[derive(Clone, Copy, Debug)]
pub struct BlobSpec<'s> {
    /// Model dimensions.
    pub dims: Dims,
    /// What the observation vector is.
    pub input: Input,
    /// Where the weights came from.
    pub provenance: Provenance<'s>,
    /// How they were trained (format version 3 and later).
    pub training: Option<Training<'s>>,
    /// The learner's settings in words (format version 4 and later).
    pub learner: Option<&'s str>,
    /// How to store the weight matrices: [`Encoding::Int8Rows`] quantises each row
    /// symmetrically (`scale = max|w| / 127`, `q = round(w / scale)`) and writes format
    /// version 5; vectors stay `f32`.
    pub weights: Encoding,
}

impl BlobSpec<'_> {
    /// The lowest format version that can say this blob.
    pub fn version(&self) -> u16 {
        match (self.weights, self.training, self.learner, self.input) {
            (Encoding::Int8Rows, ..) => 5,
            (_, Some(_), Some(_), _) => 4,
            (_, Some(_), None, _) => 3,
            (_, None, _, Input::Frames) => 1,
            (_, None, _, _) => 2,
        }
    }
}

/// How tensor `t` is stored under `spec`: int8 only for known weight matrices.
fn encoding_of(spec: &BlobSpec<'_>, t: &TensorSource<'_>) -> Encoding {
    let matrix = TENSOR_NAMES.iter().position(|n| *n == t.name).is_some_and(is_weight_matrix);
    if matrix { spec.weights } else { Encoding::F32 }
}

fn build_table<'s>(
    spec: &BlobSpec<'_>,
    tensors: &[TensorSource<'s>],
    data_start: usize,
) -> Result<(heapless::Vec<TableEntryV5<'s>, MAX_TENSORS>, usize), WriteError> {
    let mut table = heapless::Vec::new();
    let mut at = data_start;
    for t in tensors {
        let offset = u32::try_from(at).map_err(|_| WriteError::TooLarge)?;
        let encoding = encoding_of(spec, t);
        table
            .push(TableEntryV5 { name: t.name, rows: t.rows, cols: t.cols, offset, encoding })
            .map_err(|_| WriteError::TooManyTensors)?;
        let bytes = encoding.bytes(t.rows as usize, t.cols as usize).ok_or(WriteError::TooLarge)?;
        // Every tensor starts on a 4-byte boundary (int8 tensors may end anywhere).
        at = at
            .checked_add(bytes)
            .and_then(|e| e.checked_next_multiple_of(4))
            .ok_or(WriteError::TooLarge)?;
    }
    Ok((table, at))
}

/// The header of `spec` with `table`, postcard-encoded into `scratch`; its length.
fn encode_header(
    spec: &BlobSpec<'_>,
    table: heapless::Vec<TableEntryV5<'_>, MAX_TENSORS>,
    scratch: &mut [u8],
) -> Result<usize, WriteError> {
    let (dims, provenance, input) = (spec.dims, spec.provenance, spec.input);
    if spec.version() == 5 {
        let header = HeaderV5 {
            dims,
            provenance,
            tensors: table,
            input,
            training: spec.training,
            learner: spec.learner,
        };
        return postcard::to_slice(&header, scratch)
            .map(|e| e.len())
            .map_err(|_| WriteError::Encode);
    }
    let tensors = table
        .iter()
        .map(|e| TableEntry { name: e.name, rows: e.rows, cols: e.cols, offset: e.offset })
        .collect();
    let header = Header { dims, provenance, tensors };
    match (spec.training, spec.learner) {
        (Some(training), Some(learner)) => postcard::to_slice(
            &HeaderV4 {
                base: HeaderV3 { base: HeaderV2 { base: header, input }, training },
                learner,
            },
            scratch,
        ),
        (Some(training), None) => postcard::to_slice(
            &HeaderV3 { base: HeaderV2 { base: header, input }, training },
            scratch,
        ),
        (None, _) if spec.version() == 1 => postcard::to_slice(&header, scratch),
        (None, _) => postcard::to_slice(&HeaderV2 { base: header, input }, scratch),
    }
    .map(|e| e.len())
    .map_err(|_| WriteError::Encode)
}

/// Row `row`'s int8 scale for the values `values(i)` ([`int8_row_scale`]).
fn row_scale(t: &TensorSource<'_>, row: usize) -> Result<f32, WriteError> {
    let cols = t.cols as usize;
    int8_row_scale((0..cols).map(|j| (t.values)(row * cols + j)))
}

/// The int8 scale of one matrix row: `max|w| / 127` (1.0 for an all-zero row, whose codes
/// are all 0 whatever the scale). With [`int8_code`] this is the whole quantisation rule:
/// the row is stored as `scale * int8_code(w, scale)`, which is also what quantisation-aware
/// training rounds to.
///
/// ```
/// use filter_core::writer::{int8_code, int8_row_scale};
/// let row = [254.0f32, -63.0, 0.4];
/// let scale = int8_row_scale(row).unwrap();
/// assert_eq!(scale, 2.0);
/// assert_eq!(row.map(|w| int8_code(w, scale)), [127, -32, 0]);
/// assert!(int8_row_scale([f32::NAN]).is_err());
/// ```
pub fn int8_row_scale(row: impl IntoIterator<Item = f32>) -> Result<f32, WriteError> {
    let mut max = 0.0f32;
    for v in row {
        if !v.is_finite() {
            return Err(WriteError::NonFiniteWeight);
        }
        max = max.max(libm::fabsf(v));
    }
    Ok(if max > 0.0 { max / f32::from(INT8_MAX) } else { 1.0 })
}

/// The int8 code of `v` under `scale`: `round(v / scale)` in `-127..=127`.
pub fn int8_code(v: f32, scale: f32) -> i8 {
    let limit = f32::from(INT8_MAX);
    libm::roundf(v / scale).clamp(-limit, limit) as i8
}

/// Writes a blob of a frame-input model into `out` and returns its length. Pass an empty
/// `out` to learn the length (the error is then [`WriteError::BufferTooSmall`] with the
/// size).
pub fn write_blob(
    out: &mut [u8],
    dims: Dims,
    provenance: Provenance<'_>,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    write_blob_with_input(out, dims, Input::Frames, provenance, tensors)
}

/// Like [`write_blob`] for any [`Input`]: frames are written as format version 1, a stacked
/// input as version 2 (the oldest version that can say it).
pub fn write_blob_with_input(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    provenance: Provenance<'_>,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    write_any(out, dims, input, provenance, None, None, tensors)
}

/// Like [`write_blob_with_input`], also recording how the weights were trained: always
/// format version 3, the first that can say it (firmware built for versions 1-2 refuses
/// the blob by version).
pub fn write_trained_blob(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    provenance: Provenance<'_>,
    training: Training<'_>,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    write_any(out, dims, input, provenance, Some(training), None, tensors)
}

/// Like [`write_trained_blob`], also describing the learner's settings in words (what
/// trained beside the device tensors: training-only head sizes, critic and actor options):
/// format version 4.
pub fn write_learned_blob(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    provenance: Provenance<'_>,
    training: Training<'_>,
    learner: &str,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    write_any(out, dims, input, provenance, Some(training), Some(learner), tensors)
}

fn write_any(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    provenance: Provenance<'_>,
    training: Option<Training<'_>>,
    learner: Option<&str>,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    let spec = BlobSpec { dims, input, provenance, training, learner, weights: Encoding::F32 };
    write_blob_as(out, &spec, tensors)
}

/// Writes a blob as `spec` says (any format version, f32 or int8 weights) into `out` and
/// returns its length; an empty `out` gives [`WriteError::BufferTooSmall`] with the size.
/// The other writers are this one with `f32` weights.
pub fn write_blob_as(
    out: &mut [u8],
    spec: &BlobSpec<'_>,
    tensors: &[TensorSource<'_>],
) -> Result<usize, WriteError> {
    if spec.training.is_some_and(|t| !t.ratio_is_valid()) {
        return Err(WriteError::BadTrainRatio);
    }
    let version = spec.version();
    // Offsets are varints in the header, so the header length depends on them: iterate to a
    // fixed point on the data start (padding to 4 bytes absorbs most changes).
    let mut data_start = PREAMBLE_LEN;
    let mut scratch = [0u8; 4096];
    let mut rounds = 0;
    let (header_len, end) = loop {
        let (table, data_end) = build_table(spec, tensors, data_start)?;
        let encoded_len = encode_header(spec, table, &mut scratch)?;
        let start = (PREAMBLE_LEN + encoded_len).next_multiple_of(4);
        if start == data_start {
            break (encoded_len, data_end);
        }
        data_start = start;
        rounds += 1;
        if rounds > 8 {
            return Err(WriteError::Encode);
        }
    };
    let total = end + 4;
    let total_u32 = u32::try_from(total).map_err(|_| WriteError::TooLarge)?;
    if out.len() < total {
        return Err(WriteError::BufferTooSmall { needed: total });
    }
    let (out, _) = out.split_at_mut(total);
    out.fill(0);
    let header_bytes = scratch.get(..header_len).ok_or(WriteError::Encode)?;
    let put = |out: &mut [u8], at: usize, bytes: &[u8]| {
        if let Some(dst) = out.get_mut(at..at + bytes.len()) {
            dst.copy_from_slice(bytes);
        }
    };
    put(out, 0, &MAGIC);
    put(out, 4, &version.to_le_bytes());
    put(out, 6, &0u16.to_le_bytes());
    put(out, 8, &(header_len as u32).to_le_bytes());
    put(out, 12, &total_u32.to_le_bytes());
    put(out, PREAMBLE_LEN, header_bytes);
    let mut at = data_start;
    for t in tensors {
        let (rows, cols) = (t.rows as usize, t.cols as usize);
        match encoding_of(spec, t) {
            Encoding::F32 => {
                for i in 0..rows * cols {
                    put(out, at, &(t.values)(i).to_le_bytes());
                    at += 4;
                }
            }
            Encoding::Int8Rows => {
                let codes_at = at + 4 * rows;
                for row in 0..rows {
                    let scale = row_scale(t, row)?;
                    put(out, at + 4 * row, &scale.to_le_bytes());
                    for j in 0..cols {
                        let q = int8_code((t.values)(row * cols + j), scale);
                        put(out, codes_at + row * cols + j, &q.to_le_bytes());
                    }
                }
                at = (codes_at + rows * cols).next_multiple_of(4);
            }
        }
    }
    let crc = crc32(out.get(..total - 4).unwrap_or(&[]));
    put(out, total - 4, &crc.to_le_bytes());
    Ok(total)
}

/// Writes the blob `weights` came from again with its weight matrices stored as `weights`'
/// `encoding` argument: `Int8Rows` quantises the stored values row by row (post-training
/// quantisation), `F32` writes an int8 blob's values `scale * q` back as `f32`. Every header
/// field is kept (the format version follows from what is written); tensors the device does
/// not know are not carried over, and the decoder only if `keep_decoder` (the device never
/// runs it: a blob for flashing can leave it out; firmware-sim's belief ghost needs it).
///
/// Re-encoding an int8 blob as int8 recomputes each row's scale from the stored values
/// `scale * q`; the codes come out the same, and so do the shipped int8 blob's scales
/// (`tests/tests/int8.rs`), but a scale may in general move by a rounding step.
///
/// ```
/// use filter_core::{RefModel, Dims, Input, Weights, blob::Encoding, writer};
/// let mut buf = vec![0u8; 1 << 20];
/// let n = writer::write_random_blob_as(
///     &mut buf, Dims::of::<RefModel>(), Input::Frames, 1, true, "doc", Encoding::F32,
/// )
/// .unwrap();
/// let full = Weights::parse(&buf[..n]).unwrap();
/// let mut device = vec![0u8; n];
/// let m = writer::write_reencoded(&mut device, &full, Encoding::Int8Rows, false).unwrap();
/// let device = Weights::parse(&device[..m]).unwrap();
/// assert!(full.has_decoder && !device.has_decoder);
/// assert!(m < n / 3);
/// ```
pub fn write_reencoded(
    out: &mut [u8],
    weights: &Weights<'_>,
    encoding: Encoding,
    keep_decoder: bool,
) -> Result<usize, WriteError> {
    let spec = BlobSpec {
        dims: weights.dims,
        input: weights.input,
        provenance: weights.provenance,
        training: weights.training,
        learner: weights.learner,
        weights: encoding,
    };
    let tensors: [_; REQUIRED_TENSORS + DECODER_TENSORS] =
        core::array::from_fn(|idx| weights.tensor(idx));
    write_device_tensors(out, &spec, weights.has_decoder && keep_decoder, |idx, i| {
        tensors.get(idx).map_or(0.0, |t| t.get(i))
    })
}

/// Writes a blob as `spec` says with the device's tensors for `spec.dims` in table order
/// (the decoder's too if `with_decoder`), element `i` of tensor `idx` from `value(idx, i)`.
fn write_device_tensors(
    out: &mut [u8],
    spec: &BlobSpec<'_>,
    with_decoder: bool,
    value: impl Fn(usize, usize) -> f32,
) -> Result<usize, WriteError> {
    let count = REQUIRED_TENSORS + if with_decoder { DECODER_TENSORS } else { 0 };
    let value = &value;
    let fills: [_; REQUIRED_TENSORS + DECODER_TENSORS] =
        core::array::from_fn(|idx| move |i: usize| value(idx, i));
    let mut sources: heapless::Vec<TensorSource<'_>, MAX_TENSORS> = heapless::Vec::new();
    for (idx, fill) in fills.iter().enumerate().take(count) {
        let (rows, cols) = tensor_shape(idx, &spec.dims);
        let name = TENSOR_NAMES.get(idx).copied().unwrap_or("");
        sources
            .push(TensorSource { name, rows, cols, values: fill })
            .map_err(|_| WriteError::TooManyTensors)?;
    }
    write_blob_as(out, spec, &sources)
}

/// Deterministic random initial value of element `i` of tensor `index` for `dims`:
/// weights `U(-1/sqrt(cols), 1/sqrt(cols))`, LayerNorm gains 1, biases and shifts 0, scales 1,
/// action bounds -1 and 1.
pub fn random_init_value(index: usize, dims: &Dims, seed: u64, i: usize) -> f32 {
    let name = TENSOR_NAMES.get(index).copied().unwrap_or("");
    let (_, cols) = tensor_shape(index, dims);
    if name == "obs.scale" || name == "act.high" || name.ends_with(".ln.g") {
        1.0
    } else if name == "act.low" {
        -1.0
    } else if name.ends_with(".w") || name.ends_with(".w1") || name.ends_with(".w2") {
        let u = crate::rng::uniform(seed, crate::rng::Stream::User, index as u64, 0, i as u32);
        (2.0 * u - 1.0) / libm::sqrtf(cols as f32)
    } else {
        0.0
    }
}

/// Writes a blob of deterministic random weights (labelled `random_init`) for `dims`.
pub fn write_random_blob(
    out: &mut [u8],
    dims: Dims,
    seed: u64,
    with_decoder: bool,
    commit: &str,
) -> Result<usize, WriteError> {
    write_random_blob_with_input(out, dims, Input::Frames, seed, with_decoder, commit)
}

/// [`write_random_blob`] for any [`Input`].
pub fn write_random_blob_with_input(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    seed: u64,
    with_decoder: bool,
    commit: &str,
) -> Result<usize, WriteError> {
    write_random_blob_as(out, dims, input, seed, with_decoder, commit, Encoding::F32)
}

/// [`write_random_blob_with_input`] with the weight matrices stored as `weights` (int8:
/// the random `f32` weights quantised row by row, format version 5).
pub fn write_random_blob_as(
    out: &mut [u8],
    dims: Dims,
    input: Input,
    seed: u64,
    with_decoder: bool,
    commit: &str,
    weights: Encoding,
) -> Result<usize, WriteError> {
    let provenance = Provenance {
        task: "none",
        delay: "none",
        method: "random-init",
        seed,
        commit,
        env_steps: 0,
        random_init: true,
    };
    let spec = BlobSpec { dims, input, provenance, training: None, learner: None, weights };
    write_device_tensors(out, &spec, with_decoder, |idx, i| random_init_value(idx, &dims, seed, i))
}
