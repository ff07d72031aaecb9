//! The parser, in the order its checks run (the first failure is returned): the preamble
//! (length, magic, version, flags, declared length, CRC), the header (postcard decoding of
//! the version's layout, zero padding, dimensions, input), the tensor table (names, shapes,
//! encodings, ranges, int8 scales and codes, required and decoder tensors), and the values
//! (finite, scaling).

use super::{
    DECODER_TENSORS, FORMAT_VERSION, Header, HeaderV2, HeaderV3, HeaderV4, HeaderV5, Input,
    LoadError, MAGIC, MAX_TENSORS, MIN_FORMAT_VERSION, PREAMBLE_LEN, Provenance, REQUIRED_TENSORS,
    TENSOR_NAMES, TableEntryV5, TensorId, Training, Weights, is_weight_matrix, tensor_shape,
};
use crate::crc32::crc32;
use crate::dims::Dims;
use crate::tensor::{Encoding, Tensor};

/// The header fields every version has, its table in the version-5 form (older entries are
/// `f32`).
struct HeaderTable<'a> {
    dims: Dims,
    provenance: Provenance<'a>,
    tensors: heapless::Vec<TableEntryV5<'a>, MAX_TENSORS>,
}

impl<'a> From<Header<'a>> for HeaderTable<'a> {
    fn from(h: Header<'a>) -> Self {
        let tensors = h
            .tensors
            .iter()
            .map(|e| TableEntryV5 {
                name: e.name,
                rows: e.rows,
                cols: e.cols,
                offset: e.offset,
                encoding: Encoding::F32,
            })
            .collect();
        HeaderTable { dims: h.dims, provenance: h.provenance, tensors }
    }
}

/// The int8 checks: every row scale finite and positive with `127 * scale` finite, no code
/// -128.
fn check_int8(t: &Tensor<'_>, name: &'static str) -> Result<(), LoadError> {
    for row in 0..t.rows() {
        let scale = t.row_scale(row).unwrap_or(f32::NAN);
        if !(scale > 0.0 && (scale * f32::from(crate::tensor::INT8_MAX)).is_finite()) {
            return Err(LoadError::BadRowScale { name, row: row as u32 });
        }
    }
    if let Some(index) = (0..t.len()).position(|i| t.code(i) == Some(i8::MIN)) {
        return Err(LoadError::BadCode { name, index: index as u32 });
    }
    Ok(())
}

fn read_u16(b: &[u8], at: usize) -> u16 {
    let mut w = [0u8; 2];
    if let Some(s) = b.get(at..at + 2) {
        w.copy_from_slice(s);
    }
    u16::from_le_bytes(w)
}

fn read_u32(b: &[u8], at: usize) -> u32 {
    let mut w = [0u8; 4];
    if let Some(s) = b.get(at..at + 4) {
        w.copy_from_slice(s);
    }
    u32::from_le_bytes(w)
}

/// What the preamble says, checked against the blob.
struct Preamble {
    version: u16,
    header_len: usize,
    /// Declared total length, CRC included (equals the blob's length).
    total: usize,
    crc: u32,
}

/// Length, magic, version, flags, declared length and CRC.
fn check_preamble(blob: &[u8]) -> Result<Preamble, LoadError> {
    let len = blob.len();
    if len < PREAMBLE_LEN + 4 {
        return Err(LoadError::Truncated { needed: PREAMBLE_LEN + 4, len });
    }
    if blob.get(0..4) != Some(&MAGIC[..]) {
        return Err(LoadError::BadMagic);
    }
    let version = read_u16(blob, 4);
    if !(MIN_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(LoadError::UnsupportedVersion { found: version });
    }
    let flags = read_u16(blob, 6);
    if flags != 0 {
        return Err(LoadError::UnsupportedFlags(flags));
    }
    let header_len = read_u32(blob, 8) as usize;
    let total = read_u32(blob, 12) as usize;
    if total < PREAMBLE_LEN + 4 || len < total {
        return Err(LoadError::Truncated { needed: total.max(PREAMBLE_LEN + 4), len });
    }
    if len > total {
        return Err(LoadError::TrailingBytes { declared: total, len });
    }
    let body = blob.get(..total - 4).unwrap_or(&[]);
    let stored = read_u32(blob, total - 4);
    let computed = crc32(body);
    if stored != computed {
        return Err(LoadError::BadCrc { stored, computed });
    }
    Ok(Preamble { version, header_len, total, crc: stored })
}

/// A decoded header, whatever its version.
struct DecodedHeader<'a> {
    table: HeaderTable<'a>,
    input: Input,
    training: Option<Training<'a>>,
    learner: Option<&'a str>,
}

/// Decodes the header in the layout of `version`: the whole of `bytes`, no more, no less.
fn decode_header<'a>(bytes: &'a [u8], version: u16) -> Result<DecodedHeader<'a>, LoadError> {
    let bad = |_| LoadError::BadHeader;
    let (header, rest) = match version {
        1 => {
            let (h, rest): (Header<'a>, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
            let table = HeaderTable::from(h);
            (DecodedHeader { table, input: Input::Frames, training: None, learner: None }, rest)
        }
        2 => {
            let (h, rest): (HeaderV2<'a>, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
            let table = HeaderTable::from(h.base);
            (DecodedHeader { table, input: h.input, training: None, learner: None }, rest)
        }
        3 => {
            let (h, rest): (HeaderV3<'a>, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
            let (table, input) = (HeaderTable::from(h.base.base), h.base.input);
            (DecodedHeader { table, input, training: Some(h.training), learner: None }, rest)
        }
        4 => {
            let (h, rest): (HeaderV4<'a>, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
            let (table, input) = (HeaderTable::from(h.base.base.base), h.base.base.input);
            let training = Some(h.base.training);
            (DecodedHeader { table, input, training, learner: Some(h.learner) }, rest)
        }
        _ => {
            let (h, rest): (HeaderV5<'a>, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
            let table = HeaderTable { dims: h.dims, provenance: h.provenance, tensors: h.tensors };
            (
                DecodedHeader { table, input: h.input, training: h.training, learner: h.learner },
                rest,
            )
        }
    };
    if !rest.is_empty() {
        return Err(LoadError::BadHeader);
    }
    if header.training.is_some_and(|t| !t.ratio_is_valid()) {
        return Err(LoadError::BadHeader);
    }
    Ok(header)
}

/// Dimensions a model can have, and an input whose frame length they allow.
fn check_dims_and_input(dims: &Dims, input: Input) -> Result<(), LoadError> {
    if dims.obs == 0 || dims.act == 0 || dims.deter == 0 || dims.groups == 0 {
        return Err(LoadError::BadHeader);
    }
    if dims.classes < 2 || dims.hidden == 0 {
        return Err(LoadError::BadHeader);
    }
    if let Input::Stack { window } = input
        && input.frame_len(dims.obs).is_none()
    {
        return Err(LoadError::BadInput { window, obs: dims.obs });
    }
    Ok(())
}

/// The tensors the table names, viewed in the blob, and how the matrices are stored.
struct Table<'a> {
    tensors: [Tensor<'a>; REQUIRED_TENSORS + DECODER_TENSORS],
    has_decoder: bool,
    encoding: Encoding,
}

/// Walks the tensor table: every known tensor once, of its shape, of an encoding the model
/// allows, inside the data `data` (`data_start..data_end` of `blob`); all required tensors
/// and the decoder whole or not at all. Unknown names are skipped.
fn read_table<'a>(
    blob: &'a [u8],
    header: &HeaderTable<'a>,
    data: core::ops::Range<usize>,
    in_place: bool,
) -> Result<Table<'a>, LoadError> {
    let dims = header.dims;
    let mut tensors = [Tensor::default(); REQUIRED_TENSORS + DECODER_TENSORS];
    let mut found = [false; REQUIRED_TENSORS + DECODER_TENSORS];
    // The encoder's encoding is the model's: every other matrix must match it.
    let encoding = header
        .tensors
        .iter()
        .find(|e| e.name == TensorId::EncW.name())
        .map_or(Encoding::F32, |e| e.encoding);
    for entry in header.tensors.iter() {
        // Unknown names are skipped: a newer exporter may add tensors (e.g. reward
        // heads) that a device does not need.
        let Some(idx) = TENSOR_NAMES
            .iter()
            .take(REQUIRED_TENSORS + DECODER_TENSORS)
            .position(|n| *n == entry.name)
        else {
            continue;
        };
        let name = TENSOR_NAMES.get(idx).copied().unwrap_or("?");
        let (Some(slot), Some(seen)) = (tensors.get_mut(idx), found.get_mut(idx)) else {
            continue;
        };
        if *seen {
            return Err(LoadError::DuplicateTensor(name));
        }
        *seen = true;
        let expected = tensor_shape(idx, &dims);
        if (entry.rows, entry.cols) != expected {
            return Err(LoadError::TensorShape { name, expected, found: (entry.rows, entry.cols) });
        }
        if entry.encoding != Encoding::F32 && !is_weight_matrix(idx) {
            return Err(LoadError::Int8NotAllowed(name));
        }
        if is_weight_matrix(idx) && entry.encoding != encoding {
            return Err(LoadError::MixedEncodings(name));
        }
        let (rows, cols) = (entry.rows as usize, entry.cols as usize);
        let n = entry.encoding.bytes(rows, cols).ok_or(LoadError::TensorRange(name))?;
        let start = entry.offset as usize;
        let end = start.checked_add(n).ok_or(LoadError::TensorRange(name))?;
        if !start.is_multiple_of(4) || start < data.start || end > data.end {
            return Err(LoadError::TensorRange(name));
        }
        let bytes = blob.get(start..end).ok_or(LoadError::TensorRange(name))?;
        *slot = match entry.encoding {
            Encoding::F32 => Tensor::new(bytes, rows, cols, in_place),
            Encoding::Int8Rows => {
                let t = Tensor::new_int8(bytes, rows, cols);
                check_int8(&t, name)?;
                t
            }
        };
    }
    for (i, seen) in found.iter().enumerate().take(REQUIRED_TENSORS) {
        if !seen {
            return Err(LoadError::MissingTensor(TENSOR_NAMES.get(i).copied().unwrap_or("?")));
        }
    }
    let decoder = found.get(REQUIRED_TENSORS..).unwrap_or(&[]);
    let has_decoder = decoder.iter().all(|s| *s);
    // A partial decoder is a broken export, not an absent decoder.
    if !has_decoder && decoder.iter().any(|s| *s) {
        let missing = decoder.iter().position(|s| !*s).unwrap_or(0);
        let name = TENSOR_NAMES.get(REQUIRED_TENSORS + missing).copied();
        return Err(LoadError::MissingTensor(name.unwrap_or("?")));
    }
    Ok(Table { tensors, has_decoder, encoding })
}

/// Every `f32` value finite (int8 tensors are finite by their checked scales), observation
/// scales positive, action bounds ordered.
fn check_values(w: &Weights<'_>) -> Result<(), LoadError> {
    for (i, t) in w.tensors.iter().enumerate().filter(|(_, t)| t.encoding() == Encoding::F32) {
        let name = TENSOR_NAMES.get(i).copied().unwrap_or("?");
        if let Some(index) = t.iter().position(|v| !v.is_finite()) {
            return Err(LoadError::NonFinite { name, index: index as u32 });
        }
    }
    if let Some(index) = w.get(TensorId::ObsScale).iter().position(|s| s <= 0.0) {
        return Err(LoadError::BadScaling { name: "obs.scale", index: index as u32 });
    }
    let (low, high) = (w.get(TensorId::ActLow), w.get(TensorId::ActHigh));
    if let Some(index) = low.iter().zip(high.iter()).position(|(l, h)| l >= h) {
        return Err(LoadError::BadScaling { name: "act.high", index: index as u32 });
    }
    Ok(())
}

impl<'a> Weights<'a> {
    /// [`Weights::parse`], with the tensors read in place (`in_place`) or decoded.
    pub(super) fn parse_with(blob: &'a [u8], in_place: bool) -> Result<Self, LoadError> {
        let pre = check_preamble(blob)?;
        let header_end = PREAMBLE_LEN.checked_add(pre.header_len).ok_or(LoadError::BadHeader)?;
        let header_bytes = blob.get(PREAMBLE_LEN..header_end).ok_or(LoadError::BadHeader)?;
        let header = decode_header(header_bytes, pre.version)?;
        // Data starts at the next multiple of 4; the padding must be zero.
        let data_start = header_end.checked_next_multiple_of(4).ok_or(LoadError::BadHeader)?;
        match blob.get(header_end..data_start) {
            Some(pad) if pad.iter().all(|b| *b == 0) => {}
            _ => return Err(LoadError::BadHeader),
        }
        let dims = header.table.dims;
        check_dims_and_input(&dims, header.input)?;
        let table = read_table(blob, &header.table, data_start..pre.total - 4, in_place)?;
        let w = Weights {
            dims,
            provenance: header.table.provenance,
            training: header.training,
            learner: header.learner,
            input: header.input,
            has_decoder: table.has_decoder,
            crc: pre.crc,
            encoding: table.encoding,
            version: pre.version,
            in_place,
            tensors: table.tensors,
        };
        check_values(&w)?;
        Ok(w)
    }
}
