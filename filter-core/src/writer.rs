//! Writing a weight blob (`FORMAT.md`) into a caller's buffer, without allocation: each
//! tensor's values come from a callback. Also the deterministic random initial weights that
//! firmware tests and tools use when no trained blob is at hand.

use crate::blob::{
    DECODER_TENSORS, Header, HeaderV2, HeaderV3, HeaderV4, Input, MAGIC, MAX_TENSORS, PREAMBLE_LEN,
    Provenance, REQUIRED_TENSORS, TENSOR_NAMES, TableEntry, Training, tensor_shape,
};
use crate::crc32::crc32;
use crate::dims::Dims;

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

fn build_header<'s>(
    dims: Dims,
    provenance: Provenance<'s>,
    tensors: &[TensorSource<'s>],
    data_start: usize,
) -> Result<(Header<'s>, usize), WriteError> {
    let mut table = heapless::Vec::new();
    let mut at = data_start;
    for t in tensors {
        let offset = u32::try_from(at).map_err(|_| WriteError::TooLarge)?;
        table
            .push(TableEntry { name: t.name, rows: t.rows, cols: t.cols, offset })
            .map_err(|_| WriteError::TooManyTensors)?;
        let bytes = (t.rows as usize)
            .checked_mul(t.cols as usize)
            .and_then(|n| n.checked_mul(4))
            .ok_or(WriteError::TooLarge)?;
        at = at.checked_add(bytes).ok_or(WriteError::TooLarge)?;
    }
    Ok((Header { dims, provenance, tensors: table }, at))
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
    if training.is_some_and(|t| !t.ratio_is_valid()) {
        return Err(WriteError::BadTrainRatio);
    }
    let version: u16 = match (training, learner, input) {
        (Some(_), Some(_), _) => 4,
        (Some(_), None, _) => 3,
        (None, _, Input::Frames) => 1,
        (None, _, _) => 2,
    };
    // Offsets are varints in the header, so the header length depends on them: iterate to a
    // fixed point on the data start (padding to 4 bytes absorbs most changes).
    let mut data_start = PREAMBLE_LEN;
    let mut scratch = [0u8; 4096];
    let mut rounds = 0;
    let (header_len, end) = loop {
        let (header, data_end) = build_header(dims, provenance, tensors, data_start)?;
        let encoded_len = match (training, learner) {
            (Some(training), Some(learner)) => postcard::to_slice(
                &HeaderV4 {
                    base: HeaderV3 { base: HeaderV2 { base: header, input }, training },
                    learner,
                },
                &mut scratch,
            ),
            (Some(training), None) => postcard::to_slice(
                &HeaderV3 { base: HeaderV2 { base: header, input }, training },
                &mut scratch,
            ),
            (None, _) if version == 1 => postcard::to_slice(&header, &mut scratch),
            (None, _) => postcard::to_slice(&HeaderV2 { base: header, input }, &mut scratch),
        }
        .map(|e| e.len())
        .map_err(|_| WriteError::Encode)?;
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
        for i in 0..t.rows as usize * t.cols as usize {
            put(out, at, &(t.values)(i).to_le_bytes());
            at += 4;
        }
    }
    let crc = crc32(out.get(..total - 4).unwrap_or(&[]));
    put(out, total - 4, &crc.to_le_bytes());
    Ok(total)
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
    let count = REQUIRED_TENSORS + if with_decoder { DECODER_TENSORS } else { 0 };
    let fills: [_; REQUIRED_TENSORS + DECODER_TENSORS] =
        core::array::from_fn(|idx| move |i: usize| random_init_value(idx, &dims, seed, i));
    let mut sources: heapless::Vec<TensorSource<'_>, MAX_TENSORS> = heapless::Vec::new();
    for (idx, fill) in fills.iter().enumerate().take(count) {
        let (rows, cols) = tensor_shape(idx, &dims);
        let name = TENSOR_NAMES.get(idx).copied().unwrap_or("");
        sources
            .push(TensorSource { name, rows, cols, values: fill })
            .map_err(|_| WriteError::TooManyTensors)?;
    }
    let provenance = Provenance {
        task: "none",
        delay: "none",
        method: "random-init",
        seed,
        commit,
        env_steps: 0,
        random_init: true,
    };
    write_blob_with_input(out, dims, input, provenance, &sources)
}
