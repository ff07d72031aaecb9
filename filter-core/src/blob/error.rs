//! Why a blob was refused: one variant per check of the parser, each naming what failed.

use super::preamble::{FORMAT_VERSION, MIN_FORMAT_VERSION};

/// Why a blob was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum LoadError {
    /// The blob is shorter than its preamble or its declared length.
    Truncated {
        /// Bytes needed.
        needed: usize,
        /// Bytes present.
        len: usize,
    },
    /// The blob does not start with [`MAGIC`](super::preamble::MAGIC).
    BadMagic,
    /// The format version is not in [`MIN_FORMAT_VERSION`]`..=`[`FORMAT_VERSION`].
    UnsupportedVersion {
        /// Version in the blob.
        found: u16,
    },
    /// The preamble's reserved flags are not zero.
    UnsupportedFlags(u16),
    /// More bytes than the declared length.
    TrailingBytes {
        /// Declared total length.
        declared: usize,
        /// Bytes present.
        len: usize,
    },
    /// The CRC-32 over the blob does not match the stored one.
    BadCrc {
        /// CRC stored in the last 4 bytes.
        stored: u32,
        /// CRC computed over the rest.
        computed: u32,
    },
    /// The header does not decode.
    BadHeader,
    /// A stacked input whose window does not divide the observation size into slots of a
    /// frame plus a flag.
    BadInput {
        /// The stack's window.
        window: u32,
        /// The model's observation size.
        obs: u32,
    },
    /// A model dimension differs from the compile-time model.
    DimMismatch {
        /// Which dimension.
        field: &'static str,
        /// The compile-time value.
        expected: u32,
        /// The blob's value.
        found: u32,
    },
    /// A required tensor is missing from the table.
    MissingTensor(&'static str),
    /// A tensor appears twice in the table.
    DuplicateTensor(&'static str),
    /// A tensor has the wrong shape for the header's dims.
    TensorShape {
        /// Tensor name.
        name: &'static str,
        /// Expected (rows, cols).
        expected: (u32, u32),
        /// Found (rows, cols).
        found: (u32, u32),
    },
    /// A tensor's bytes are unaligned, overlap the header or run past the data.
    TensorRange(&'static str),
    /// A weight is NaN or infinite.
    NonFinite {
        /// Tensor name.
        name: &'static str,
        /// Element index.
        index: u32,
    },
    /// An observation scale is not positive, or an action bound has low >= high.
    BadScaling {
        /// Tensor name.
        name: &'static str,
        /// Element index.
        index: u32,
    },
    /// A tensor that is not a weight matrix (a vector: normalisation, LayerNorm, bias,
    /// action bounds) is stored as int8.
    Int8NotAllowed(&'static str),
    /// The weight matrices are not all of one encoding (the model runs all of them as
    /// `f32` or all as int8); names the first that differs from the encoder's.
    MixedEncodings(&'static str),
    /// An int8 row scale is not finite, not positive, or so large that `127 * scale`
    /// overflows.
    BadRowScale {
        /// Tensor name.
        name: &'static str,
        /// Row.
        row: u32,
    },
    /// An int8 code is -128 (the codes are symmetric, `-127..=127`).
    BadCode {
        /// Tensor name.
        name: &'static str,
        /// Element index (row-major).
        index: u32,
    },
}

impl core::fmt::Display for LoadError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            LoadError::Truncated { needed, len } => {
                write!(f, "blob truncated: {len} bytes, need {needed}")
            }
            LoadError::BadMagic => write!(f, "not a DA-Filter blob (bad magic)"),
            LoadError::UnsupportedVersion { found } => write!(
                f,
                "blob format version {found} is not supported (this build reads {MIN_FORMAT_VERSION} to {FORMAT_VERSION})"
            ),
            LoadError::UnsupportedFlags(v) => write!(f, "unsupported blob flags {v:#06x}"),
            LoadError::TrailingBytes { declared, len } => {
                write!(f, "blob has {len} bytes but declares {declared}")
            }
            LoadError::BadCrc { stored, computed } => write!(
                f,
                "blob CRC mismatch (stored {stored:#010x}, computed {computed:#010x}): corrupt"
            ),
            LoadError::BadHeader => write!(f, "blob header does not decode"),
            LoadError::BadInput { window, obs } => write!(
                f,
                "blob declares {window} stacked frames, which do not split its {obs} observations into frames plus flags"
            ),
            LoadError::DimMismatch { field, expected, found } => write!(
                f,
                "blob model dimension `{field}` is {found}, this build expects {expected}"
            ),
            LoadError::MissingTensor(n) => write!(f, "blob lacks tensor `{n}`"),
            LoadError::DuplicateTensor(n) => write!(f, "blob has tensor `{n}` twice"),
            LoadError::TensorShape { name, expected, found } => write!(
                f,
                "tensor `{name}` is {}x{}, expected {}x{}",
                found.0, found.1, expected.0, expected.1
            ),
            LoadError::TensorRange(n) => write!(f, "tensor `{n}` lies outside the data area"),
            LoadError::NonFinite { name, index } => {
                write!(f, "tensor `{name}` element {index} is not finite")
            }
            LoadError::BadScaling { name, index } => {
                write!(f, "scaling tensor `{name}` element {index} is invalid")
            }
            LoadError::Int8NotAllowed(n) => {
                write!(f, "tensor `{n}` is stored as int8, but only weight matrices may be")
            }
            LoadError::MixedEncodings(n) => write!(
                f,
                "weight matrix `{n}` is not stored like `enc.w`: a blob's matrices are all f32 or all int8"
            ),
            LoadError::BadRowScale { name, row } => write!(
                f,
                "tensor `{name}` row {row} has an int8 scale that is not finite and positive"
            ),
            LoadError::BadCode { name, index } => {
                write!(
                    f,
                    "tensor `{name}` element {index} is the int8 code -128 (codes are -127..=127)"
                )
            }
        }
    }
}

impl core::error::Error for LoadError {}
