//! The weight blob: one versioned, CRC-checked file that the host exports and the device
//! reads in place from flash. The byte layout is specified in `FORMAT.md`.
//!
//! This module holds the format (header, tensor table, [`TensorId`]) and [`Weights`];
//! `preamble` the fixed first bytes (magic, versions, length); `parse` is the parser, in
//! stages (preamble, header, tensor table, values): [`Weights::parse`] checks everything
//! before any tensor is used and returns a [`LoadError`] (`error`) naming the first problem.
//! Tensors stay in the blob as [`Tensor`] views ([`crate::tensor`]: read in place as `f32`,
//! or decoded word by word when the buffer is misaligned or the host big-endian, chosen once
//! here). Writing lives in [`crate::writer`], which imports this module's format types (not
//! the reverse): it fills a caller's buffer without allocation.

use crate::dims::Dims;
pub use crate::tensor::{Encoding, Tensor};
use serde::{Deserialize, Serialize};

mod error;
mod parse;
mod preamble;

pub use error::LoadError;
pub use preamble::{FORMAT_VERSION, MAGIC, MIN_FORMAT_VERSION, PREAMBLE_LEN};

/// Most tensor-table entries a blob may have.
pub const MAX_TENSORS: usize = 48;

/// Where a blob came from (stored in the header, printed by tools).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance<'a> {
    /// Task the weights were trained on (e.g. `half-cheetah`), or `none`.
    pub task: &'a str,
    /// Delay model used in training (e.g. `uniform:0:10`).
    pub delay: &'a str,
    /// Training method (`da`, `undelayed`, ...), or `random-init`.
    pub method: &'a str,
    /// Training seed.
    pub seed: u64,
    /// Source revision (git commit) that produced the blob.
    pub commit: &'a str,
    /// Environment steps trained for (0 for random weights).
    pub env_steps: u64,
    /// True when the weights are random, not trained.
    pub random_init: bool,
}

/// How the weights were trained, beyond [`Provenance`] (format version 3). Informational:
/// the device does not use it, tools print it so a blob says which settings made it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Training<'a> {
    /// Replayed steps per environment step (DreamerV3's train ratio):
    /// `batch * seq_len` per update over the environment steps between updates. Finite and
    /// positive.
    pub train_ratio: f32,
    /// Sequences per update.
    pub batch: u32,
    /// Steps per sequence.
    pub seq_len: u32,
    /// The actor-gradient estimator (`backprop` through the imagined dynamics, or
    /// `reinforce`).
    pub actor_grad: &'a str,
}

impl Training<'_> {
    /// Whether the train ratio is finite and positive (readers refuse a header whose ratio
    /// is not, and writers will not write one).
    pub fn ratio_is_valid(&self) -> bool {
        self.train_ratio.is_finite() && self.train_ratio > 0.0
    }
}

/// One tensor-table entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableEntry<'a> {
    /// Tensor name (see [`TENSOR_NAMES`]).
    pub name: &'a str,
    /// Rows (output size for a weight matrix).
    pub rows: u32,
    /// Columns (input size; 1 for a vector).
    pub cols: u32,
    /// Byte offset from the start of the blob; a multiple of 4.
    pub offset: u32,
}

/// One tensor-table entry of format version 5: an entry with its [`Encoding`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableEntryV5<'a> {
    /// Tensor name (see [`TENSOR_NAMES`]).
    pub name: &'a str,
    /// Rows (output size for a weight matrix).
    pub rows: u32,
    /// Columns (input size; 1 for a vector).
    pub cols: u32,
    /// Byte offset from the start of the blob; a multiple of 4.
    pub offset: u32,
    /// How the elements are stored (only weight matrices may be int8).
    pub encoding: Encoding,
}

/// What the model's observation vector is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Input {
    /// One sensor frame `o_t` (the delay filter's input). Format version 1 implies this.
    Frames,
    /// `window` frames stacked, newest first, each followed by its received flag (the
    /// `stack` baseline; see [`crate::stack`]). The model's `obs` is `window * (frame + 1)`.
    Stack {
        /// Slots: the window D + 1.
        window: u32,
    },
}

impl Input {
    /// The frame length for a model whose observation vector has `obs` elements, or `None`
    /// if `obs` does not split into this input's slots (each a frame of at least one
    /// element plus a flag).
    pub const fn frame_len(&self, obs: u32) -> Option<u32> {
        match *self {
            Input::Frames => Some(obs),
            Input::Stack { window } => {
                if window == 0 || !obs.is_multiple_of(window) || obs / window < 2 {
                    None
                } else {
                    Some(obs / window - 1)
                }
            }
        }
    }
}

/// The postcard-encoded header that follows the preamble (all of it in version 1; version 2
/// appends an [`Input`]).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header<'a> {
    /// Model dimensions.
    pub dims: Dims,
    /// Training provenance.
    #[serde(borrow)]
    pub provenance: Provenance<'a>,
    /// Tensor table.
    #[serde(borrow)]
    pub tensors: heapless::Vec<TableEntry<'a>, MAX_TENSORS>,
}

/// The version-2 header: the version-1 fields, then the input kind.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct HeaderV2<'a> {
    /// The version-1 fields.
    #[serde(borrow)]
    pub base: Header<'a>,
    /// What the observation vector is.
    pub input: Input,
}

/// The version-3 header: the version-2 fields, then the training settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeaderV3<'a> {
    /// The version-2 fields.
    #[serde(borrow)]
    pub base: HeaderV2<'a>,
    /// How the weights were trained.
    #[serde(borrow)]
    pub training: Training<'a>,
}

/// The version-4 header: the version-3 fields, then what trained beside the device tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeaderV4<'a> {
    /// The version-3 fields.
    #[serde(borrow)]
    pub base: HeaderV3<'a>,
    /// The learner's settings in words (preset, training-only head sizes, critic and actor
    /// options): informational, like [`Training`].
    pub learner: &'a str,
}

/// The version-5 header: every field of version 4, the training settings and the learner
/// optional, and a table whose entries carry their [`Encoding`]. Writers use it only for
/// blobs with int8 weights, so f32 blobs keep the versions older firmware reads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeaderV5<'a> {
    /// Model dimensions.
    pub dims: Dims,
    /// Training provenance.
    #[serde(borrow)]
    pub provenance: Provenance<'a>,
    /// Tensor table.
    #[serde(borrow)]
    pub tensors: heapless::Vec<TableEntryV5<'a>, MAX_TENSORS>,
    /// What the observation vector is.
    pub input: Input,
    /// How the weights were trained (`None` for random weights).
    #[serde(borrow)]
    pub training: Option<Training<'a>>,
    /// The learner's settings in words (`None` if not recorded).
    pub learner: Option<&'a str>,
}

/// Tensor names, in table order. The first [`REQUIRED_TENSORS`] must be present; the rest
/// (the observation decoder) are optional but come as a set.
pub const TENSOR_NAMES: [&str; REQUIRED_TENSORS + DECODER_TENSORS] = [
    "obs.shift",
    "obs.scale",
    "act.low",
    "act.high", // scaling
    "enc.w",
    "enc.ln.g",
    "enc.ln.b", // encoder
    "img.w",
    "img.ln.g",
    "img.ln.b", // transition input
    "gru.w",
    "gru.ln.g",
    "gru.ln.b", // GRU
    "prior.w1",
    "prior.ln.g",
    "prior.ln.b",
    "prior.w2",
    "prior.b2", // prior head
    "post.w1",
    "post.ln.g",
    "post.ln.b",
    "post.w2",
    "post.b2", // posterior head
    "actor.w1",
    "actor.ln.g",
    "actor.ln.b",
    "actor.w2",
    "actor.b2", // actor
    "dec.w1",
    "dec.ln.g",
    "dec.ln.b",
    "dec.w2",
    "dec.b2", // optional decoder
];
/// Number of tensors every blob must have.
pub const REQUIRED_TENSORS: usize = 28;
/// Number of tensors in the optional decoder set.
pub const DECODER_TENSORS: usize = 5;

/// Shape (rows, cols) of tensor `index` of [`TENSOR_NAMES`] for the given dims (`(0, 0)`
/// for an unknown index). Arithmetic saturates, so absurd header dims give a shape no table
/// entry matches instead of an overflow.
pub const fn tensor_shape(index: usize, d: &Dims) -> (u32, u32) {
    let (o, a, h, det, z, f) = (d.obs, d.act, d.hidden, d.deter, d.stoch(), d.feat());
    match index {
        0 | 1 => (o, 1),
        2 | 3 => (a, 1),
        4 => (h, o),
        7 => (h, z.saturating_add(a)),
        10 => (det.saturating_mul(3), h.saturating_add(det)),
        11 | 12 => (det.saturating_mul(3), 1),
        13 => (h, det),
        16 | 21 => (z, h),
        17 | 22 => (z, 1),
        18 => (h, det.saturating_add(h)),
        23 | 28 => (h, f),
        26 => (a.saturating_mul(2), h),
        27 => (a.saturating_mul(2), 1),
        31 => (o, h),
        32 => (o, 1),
        5 | 6 | 8 | 9 | 14 | 15 | 19 | 20 | 24 | 25 | 29 | 30 => (h, 1),
        _ => (0, 0),
    }
}

/// Whether tensor `index` of [`TENSOR_NAMES`] is a weight matrix (`*.w`, `*.w1`, `*.w2`):
/// the tensors that may be stored as int8.
pub const fn is_weight_matrix(index: usize) -> bool {
    matches!(index, 4 | 7 | 10 | 13 | 16 | 18 | 21 | 23 | 26 | 28 | 31)
}

/// The tensors by name, in table order ([`TENSOR_NAMES`]); `id as usize` is the index.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[allow(missing_docs)] // each variant is the tensor of the same name in `TENSOR_NAMES`
pub enum TensorId {
    ObsShift,
    ObsScale,
    ActLow,
    ActHigh,
    EncW,
    EncLnG,
    EncLnB,
    ImgW,
    ImgLnG,
    ImgLnB,
    GruW,
    GruLnG,
    GruLnB,
    PriorW1,
    PriorLnG,
    PriorLnB,
    PriorW2,
    PriorB2,
    PostW1,
    PostLnG,
    PostLnB,
    PostW2,
    PostB2,
    ActorW1,
    ActorLnG,
    ActorLnB,
    ActorW2,
    ActorB2,
    DecW1,
    DecLnG,
    DecLnB,
    DecW2,
    DecB2,
}

impl TensorId {
    /// The name in the tensor table.
    #[allow(clippy::indexing_slicing)] // every variant's index is in the table (checked below)
    pub const fn name(self) -> &'static str {
        TENSOR_NAMES[self as usize]
    }
    /// Shape (rows, cols) for `dims`.
    pub const fn shape(self, dims: &Dims) -> (u32, u32) {
        tensor_shape(self as usize, dims)
    }
    /// The first tensor of each five-tensor MLP head (`w1`, `ln.g`, `ln.b`, `w2`, `b2`).
    pub const PRIOR: TensorId = TensorId::PriorW1;
    /// See [`TensorId::PRIOR`].
    pub const POSTERIOR: TensorId = TensorId::PostW1;
    /// See [`TensorId::PRIOR`].
    pub const ACTOR: TensorId = TensorId::ActorW1;
    /// See [`TensorId::PRIOR`].
    pub const DECODER: TensorId = TensorId::DecW1;
}

// The enum and the name table list the same tensors in the same order.
const _: () = {
    assert!(TensorId::DecB2 as usize + 1 == TENSOR_NAMES.len());
    assert!(TensorId::ActorB2 as usize + 1 == REQUIRED_TENSORS);
};

/// A parsed, fully checked blob: header fields plus a view of every tensor.
#[derive(Clone, Debug)]
pub struct Weights<'a> {
    /// Model dimensions from the header.
    pub dims: Dims,
    /// Training provenance from the header.
    pub provenance: Provenance<'a>,
    /// The training settings (format version 3; `None` in older blobs and random weights).
    pub training: Option<Training<'a>>,
    /// The learner's settings in words (format version 4; `None` in older blobs).
    pub learner: Option<&'a str>,
    /// What the observation vector is (frames unless the header says stacked).
    pub input: Input,
    /// Whether the optional observation decoder is present.
    pub has_decoder: bool,
    /// The blob's CRC-32 (identifies the exact weights).
    pub crc: u32,
    /// How the weight matrices are stored (all alike; vectors are always `f32`).
    pub encoding: Encoding,
    /// The format version the blob was written in.
    pub version: u16,
    in_place: bool,
    tensors: [Tensor<'a>; REQUIRED_TENSORS + DECODER_TENSORS],
}

impl<'a> Weights<'a> {
    /// Parses and checks a blob. Checks run in this order, and the first failure is
    /// returned: length of the preamble, magic, version, flags, declared length, CRC,
    /// header decoding, tensor table (names, shapes, ranges), finite values, scaling.
    ///
    /// The tensors are read in place as `f32` when the blob starts on a 4-byte boundary and
    /// the target is little-endian, and decoded word by word otherwise
    /// ([`reads_in_place`](Self::reads_in_place) says which); the results are identical.
    pub fn parse(blob: &'a [u8]) -> Result<Self, LoadError> {
        let aligned = (blob.as_ptr() as usize).is_multiple_of(4);
        Self::parse_with(blob, aligned && cfg!(target_endian = "little"))
    }

    /// Like [`parse`](Self::parse) but always decodes the tensors word by word (the path a
    /// misaligned buffer or a big-endian host takes; for tests and comparisons).
    pub fn parse_decoded(blob: &'a [u8]) -> Result<Self, LoadError> {
        Self::parse_with(blob, false)
    }

    /// Whether the tensors are read in place as `f32` (else decoded from bytes on use).
    pub fn reads_in_place(&self) -> bool {
        self.in_place
    }

    /// Tensor `id` (empty if absent: only the optional decoder can be).
    pub fn get(&self, id: TensorId) -> Tensor<'a> {
        self.tensor(id as usize)
    }

    /// Tensor `index` of [`TENSOR_NAMES`] (empty if absent).
    pub fn tensor(&self, index: usize) -> Tensor<'a> {
        self.tensors.get(index).copied().unwrap_or_default()
    }

    /// The first device tensor (index below [`REQUIRED_TENSORS`]) that is not
    /// [bit-equal](Tensor::bit_equal) to `other`'s, `None` when every device tensor holds
    /// the same element values bit for bit (an int8 element's value is `scale * code`; the
    /// optional decoder is not compared).
    pub fn first_changed_device_tensor(&self, other: &Weights<'_>) -> Option<usize> {
        (0..REQUIRED_TENSORS).find(|&i| !self.tensor(i).bit_equal(&other.tensor(i)))
    }

    /// Tensor by name (empty if absent or unknown).
    pub fn tensor_by_name(&self, name: &str) -> Tensor<'a> {
        TENSOR_NAMES
            .iter()
            .position(|n| *n == name)
            .map_or_else(Tensor::default, |i| self.tensor(i))
    }

    /// Checks the header dims against `expected`, naming the first difference.
    pub fn check_dims(&self, expected: &Dims) -> Result<(), LoadError> {
        let pairs = [
            ("obs", expected.obs, self.dims.obs),
            ("act", expected.act, self.dims.act),
            ("deter", expected.deter, self.dims.deter),
            ("groups", expected.groups, self.dims.groups),
            ("classes", expected.classes, self.dims.classes),
            ("hidden", expected.hidden, self.dims.hidden),
        ];
        for (field, expected, found) in pairs {
            if expected != found {
                return Err(LoadError::DimMismatch { field, expected, found });
            }
        }
        Ok(())
    }
}
