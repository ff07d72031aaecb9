//! A read-only view of one weight tensor in the blob, and the matrix-vector kernels that run
//! on it: `f32` tensors, and `int8` matrices with one `f32` scale per row ([`Encoding`]).
//!
//! # Two ways to read the words, chosen once at load
//! The blob stores `f32` tensors as 4-byte aligned little-endian words (`FORMAT.md`). When the
//! blob itself starts on a 4-byte boundary and the target is little-endian (every Cortex-M and
//! x86-64), [`bytemuck::try_cast_slice`] views the bytes as `&[f32]` in place: one load per
//! weight, no copy, no `unsafe` here. Otherwise (a misaligned buffer, a big-endian host) the
//! tensor keeps a view of 4-byte words and decodes each with `f32::from_le_bytes`. The kernels
//! are written once, generic over [`Word`], so both paths run the same sums in the same order
//! and give bit-identical results (the tests run both on the same blob).
//!
//! # Kernel shape
//! `y_i += sum_j W[i, j] x_j` with each row's sum strictly in `j` order (the order every
//! result in this crate, the QEMU checksum and the goldens depend on). Rows are taken four at
//! a time so each loaded `x_j` feeds four accumulators held in registers; columns four at a
//! time through `as_chunks`, so the inner loop has no bounds checks. An input made of several
//! vectors laid side by side in the row (the GRU's `[x, h]`, the posterior's `[h, e]`) runs in
//! one pass over the rows, the accumulators staying in registers across the parts.
//!
//! # int8 matrices
//! An [`Encoding::Int8Rows`] matrix stores `w[i, j] = scale[i] * q[i, j]`, `q` in
//! `-127..=127`. Its kernels quantise each input vector once per product, in blocks of at most
//! [`INT8_BLOCK`] elements, to `int16` with one scale per block (`x_j ~ s * p_j`, `|p_j| <=
//! 32767`, `s = max|x| / 32767`), sum `q[i, j] * p_j` in `i32` and finish each row with one
//! float multiply-add: `y_i += (scale[i] * s) * sum`. Why `int16` inputs and not `f32` ones:
//! `f32` inputs would need a conversion and a float multiply-add per weight (more work than
//! the `f32` kernel, which is what int8 is meant to cut), while `int16` inputs keep the
//! input's error (below `max|x| / 65534` per element) far under the weights' own (up to
//! `scale[i] / 2`), and integer sums are exact, so any order gives the same result: host
//! and device agree bit for bit and the sparse kernel equals the dense one exactly. `int8`
//! inputs (CMSIS-NN's `s8 x s8`) would put the inputs' error on a par with the weights'.
//! `127 * 32767 * 512 < 2^31`, so no block's sum can overflow.

/// A stored weight word: `f32` read in place, or 4 little-endian bytes decoded on use.
pub trait Word: Copy + sealed::Sealed {
    /// The value.
    fn value(self) -> f32;
}

impl Word for f32 {
    #[inline(always)]
    fn value(self) -> f32 {
        self
    }
}

impl Word for [u8; 4] {
    #[inline(always)]
    fn value(self) -> f32 {
        f32::from_le_bytes(self)
    }
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for [u8; 4] {}
}

/// How a tensor's elements are stored in the blob (`FORMAT.md`, format version 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Encoding {
    /// Little-endian `f32`, row-major.
    F32,
    /// A weight matrix as `int8` codes with one `f32` scale per row: `rows` little-endian
    /// `f32` scales (finite, > 0), then `rows * cols` codes in `-127..=127`, row-major;
    /// `w[i, j] = scale[i] * q[i, j]`.
    Int8Rows,
}

impl Encoding {
    /// Bytes of a `rows x cols` tensor in this encoding (`None` on overflow).
    pub const fn bytes(self, rows: usize, cols: usize) -> Option<usize> {
        let Some(n) = rows.checked_mul(cols) else {
            return None;
        };
        match self {
            Encoding::F32 => n.checked_mul(4),
            Encoding::Int8Rows => match rows.checked_mul(4) {
                Some(s) => s.checked_add(n),
                None => None,
            },
        }
    }

    /// The name tools print (`f32`, `int8`).
    pub const fn name(self) -> &'static str {
        match self {
            Encoding::F32 => "f32",
            Encoding::Int8Rows => "int8",
        }
    }
}

/// Most input elements an int8 kernel quantises with one scale (see the module docs): the
/// bound that keeps every `i32` row sum exact.
pub const INT8_BLOCK: usize = 512;
/// Largest `int8` code magnitude (`-128` is not a valid code: the range is symmetric).
pub const INT8_MAX: i8 = 127;
/// Largest magnitude of a quantised input element.
const INPUT_MAX: f32 = 32767.0;

#[derive(Clone, Copy, Debug)]
enum Words<'a> {
    /// Aligned little-endian data viewed as `f32` in place.
    Native(&'a [f32]),
    /// Any other buffer: 4-byte words decoded one at a time.
    Bytes(&'a [[u8; 4]]),
    /// int8 codes (read in place: any alignment) and their per-row scales (decoded on use,
    /// one per row).
    Int8 { scales: &'a [[u8; 4]], codes: &'a [i8] },
}

/// A read-only view of one tensor in the blob: `rows x cols`, row-major, `f32` or (for
/// weight matrices) `int8` with per-row scales.
#[derive(Clone, Copy, Debug)]
pub struct Tensor<'a> {
    words: Words<'a>,
    rows: usize,
    cols: usize,
}

impl Default for Tensor<'_> {
    fn default() -> Self {
        Tensor { words: Words::Native(&[]), rows: 0, cols: 0 }
    }
}

/// Iterator over a tensor's elements (row-major; int8 elements as `scale[row] * q`).
#[derive(Clone, Debug)]
pub struct Elements<'a> {
    tensor: Tensor<'a>,
    at: usize,
}

impl Iterator for Elements<'_> {
    type Item = f32;
    fn next(&mut self) -> Option<f32> {
        let v = self.tensor.element(self.at)?;
        self.at += 1;
        Some(v)
    }
}

impl<'a> Tensor<'a> {
    /// A view of `bytes` (`rows * cols * 4` of them) as a `rows x cols` tensor; in place as
    /// `f32` when `in_place` and the bytes allow it, decoded word by word otherwise.
    pub(crate) fn new(bytes: &'a [u8], rows: usize, cols: usize, in_place: bool) -> Self {
        let words = match bytemuck::try_cast_slice::<u8, f32>(bytes) {
            Ok(f) if in_place && cfg!(target_endian = "little") => Words::Native(f),
            _ => Words::Bytes(bytes.as_chunks::<4>().0),
        };
        Tensor { words, rows, cols }
    }

    /// A view of an [`Encoding::Int8Rows`] tensor: `bytes` holds `rows` scales then
    /// `rows * cols` codes ([`Encoding::bytes`]); a shorter slice gives a shorter tensor.
    pub(crate) fn new_int8(bytes: &'a [u8], rows: usize, cols: usize) -> Self {
        let (scales, codes) = bytes.split_at(rows.saturating_mul(4).min(bytes.len()));
        let scales = scales.as_chunks::<4>().0;
        let codes: &[i8] = bytemuck::cast_slice(codes);
        let codes = codes.get(..rows.saturating_mul(cols)).unwrap_or(codes);
        Tensor { words: Words::Int8 { scales, codes }, rows, cols }
    }

    /// How the elements are stored.
    pub fn encoding(&self) -> Encoding {
        match self.words {
            Words::Int8 { .. } => Encoding::Int8Rows,
            _ => Encoding::F32,
        }
    }

    /// Row `i`'s scale of an int8 tensor (`None` for `f32` tensors or past the rows).
    pub fn row_scale(&self, i: usize) -> Option<f32> {
        match self.words {
            Words::Int8 { scales, .. } => scales.get(i).map(|b| b.value()),
            _ => None,
        }
    }

    /// Code `i` (row-major) of an int8 tensor (`None` for `f32` tensors or past the end).
    pub fn code(&self, i: usize) -> Option<i8> {
        match self.words {
            Words::Int8 { codes, .. } => codes.get(i).copied(),
            _ => None,
        }
    }

    /// Element `i` (row-major), `None` past the end.
    fn element(&self, i: usize) -> Option<f32> {
        match self.words {
            Words::Native(w) => w.get(i).copied(),
            Words::Bytes(w) => w.get(i).map(|b| b.value()),
            Words::Int8 { scales, codes } => {
                let q = *codes.get(i)?;
                let scale = scales.get(i.checked_div(self.cols)?)?.value();
                Some(scale * f32::from(q))
            }
        }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self.words {
            Words::Native(w) => w.len(),
            Words::Bytes(w) => w.len(),
            Words::Int8 { codes, .. } => codes.len(),
        }
    }
    /// True for an absent (empty) tensor.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// True when the elements are read in place (as `f32`, or as int8 codes), false when
    /// decoded from bytes.
    pub fn is_in_place(&self) -> bool {
        matches!(self.words, Words::Native(_) | Words::Int8 { .. })
    }
    /// Element `i` (row-major; an int8 element as `scale[row] * q`), or 0.0 past the end.
    pub fn get(&self, i: usize) -> f32 {
        self.element(i).unwrap_or(0.0)
    }
    /// Iterates the elements.
    pub fn iter(&self) -> Elements<'a> {
        Elements { tensor: *self, at: 0 }
    }
    /// True when `other` has this shape and every element's bits (so `-0.0` differs from
    /// `0.0`, and a NaN equals itself): what a re-written blob must keep.
    pub fn bit_equal(&self, other: &Tensor<'_>) -> bool {
        (self.rows, self.cols, self.len()) == (other.rows, other.cols, other.len())
            && self.iter().zip(other.iter()).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// `out[i] += sum_j W[i, col + j] * x[j]`, `j` ascending, for every row `i` (nothing if
    /// `col + x.len()` exceeds the columns).
    #[inline]
    pub fn matvec_acc(&self, col: usize, x: &[f32], out: &mut [f32]) {
        self.matvec_acc_parts(col, &[x], out);
    }

    /// Like [`matvec_acc`](Self::matvec_acc) for an input made of `parts` laid side by side
    /// from column `col`: one pass over the rows, each row summed part after part, `j`
    /// ascending within each (the same sums as one call per part).
    #[inline]
    pub fn matvec_acc_parts(&self, col: usize, parts: &[&[f32]], out: &mut [f32]) {
        match self.words {
            Words::Native(w) => matvec_rows(w, self.cols, col, parts, out),
            Words::Bytes(w) => matvec_rows(w, self.cols, col, parts, out),
            Words::Int8 { scales, codes } => {
                let m = Int8Matrix { scales, codes, cols: self.cols };
                for (x, at) in parts_at(col, parts) {
                    m.matvec_acc(at, x, out, false);
                }
            }
        }
    }

    /// Like [`matvec_acc`](Self::matvec_acc) but skips exact zeros in `x` (one-hot latents).
    ///
    /// Bit-identical to the dense version: for `f32` the per-row sums still run in `j` order,
    /// and adding `w * 0.0` to an accumulator that started at `+0.0` never changes it; for
    /// int8 the quantised input is the same and integer sums are exact.
    #[inline]
    pub fn matvec_acc_sparse(&self, col: usize, x: &[f32], out: &mut [f32]) {
        match self.words {
            Words::Native(w) => matvec_sparse(w, self.cols, col, x, out),
            Words::Bytes(w) => matvec_sparse(w, self.cols, col, x, out),
            Words::Int8 { scales, codes } => {
                Int8Matrix { scales, codes, cols: self.cols }.matvec_acc(col, x, out, true)
            }
        }
    }

    /// `out[i] += v[i]` (bias add).
    #[inline]
    pub fn add_to(&self, out: &mut [f32]) {
        match self.words {
            Words::Native(w) => out.iter_mut().zip(w).for_each(|(y, w)| *y += *w),
            Words::Bytes(w) => out.iter_mut().zip(w).for_each(|(y, w)| *y += w.value()),
            Words::Int8 { .. } => out.iter_mut().zip(self.iter()).for_each(|(y, v)| *y += v),
        }
    }

    /// In-place LayerNorm of `x` with this tensor as the gain and `bias` as the bias
    /// ([`math::layer_norm`](crate::math::layer_norm)).
    #[inline]
    pub fn layer_norm(&self, bias: &Tensor<'_>, x: &mut [f32]) {
        use crate::math::layer_norm;
        // Gains and biases are f32 vectors of one blob; slices keep the loop tight (the
        // element iterator dispatches per element).
        match (self.words, bias.words) {
            (Words::Native(g), Words::Native(b)) => {
                layer_norm(x, g.iter().copied(), b.iter().copied())
            }
            (Words::Bytes(g), Words::Bytes(b)) => {
                layer_norm(x, g.iter().map(|w| w.value()), b.iter().map(|w| w.value()))
            }
            _ => layer_norm(x, self.iter(), bias.iter()),
        }
    }
}

/// Each part of a side-by-side input with the column it starts at.
fn parts_at<'p>(
    col: usize,
    parts: &'p [&'p [f32]],
) -> impl Iterator<Item = (&'p [f32], usize)> + 'p {
    parts.iter().scan(col, |at, x| {
        let start = *at;
        *at = at.saturating_add(x.len());
        Some((*x, start))
    })
}

/// The row segment `[col, col + n)` of `row`, or empty if it does not fit.
#[inline(always)]
fn segment<W>(row: &[W], col: usize, n: usize) -> &[W] {
    row.get(col..col.saturating_add(n)).unwrap_or(&[])
}

/// `acc + w[0] x[0] + w[1] x[1] + ...`, strictly left to right, four at a time.
#[inline(always)]
fn dot_acc<W: Word>(mut acc: f32, w: &[W], x: &[f32]) -> f32 {
    let (w4, w_rest) = w.as_chunks::<4>();
    let (x4, x_rest) = x.as_chunks::<4>();
    for (w, x) in w4.iter().zip(x4) {
        let [w0, w1, w2, w3] = *w;
        let [x0, x1, x2, x3] = *x;
        acc += w0.value() * x0;
        acc += w1.value() * x1;
        acc += w2.value() * x2;
        acc += w3.value() * x3;
    }
    for (w, x) in w_rest.iter().zip(x_rest) {
        acc += w.value() * *x;
    }
    acc
}

/// Four rows' dot products with one input, each sum left to right; every `x_j` is loaded
/// once for the four accumulators.
#[inline(always)]
fn dot4_acc<W: Word>(acc: [f32; 4], rows: [&[W]; 4], x: &[f32]) -> [f32; 4] {
    let [mut a0, mut a1, mut a2, mut a3] = acc;
    let [r0, r1, r2, r3] = rows;
    let (x4, x_rest) = x.as_chunks::<4>();
    let (w0, w0_rest) = r0.as_chunks::<4>();
    let (w1, w1_rest) = r1.as_chunks::<4>();
    let (w2, w2_rest) = r2.as_chunks::<4>();
    let (w3, w3_rest) = r3.as_chunks::<4>();
    for ((((x, p0), p1), p2), p3) in x4.iter().zip(w0).zip(w1).zip(w2).zip(w3) {
        let [x0, x1, x2, x3] = *x;
        let [b0, b1, b2, b3] = *p0;
        a0 += b0.value() * x0;
        a0 += b1.value() * x1;
        a0 += b2.value() * x2;
        a0 += b3.value() * x3;
        let [b0, b1, b2, b3] = *p1;
        a1 += b0.value() * x0;
        a1 += b1.value() * x1;
        a1 += b2.value() * x2;
        a1 += b3.value() * x3;
        let [b0, b1, b2, b3] = *p2;
        a2 += b0.value() * x0;
        a2 += b1.value() * x1;
        a2 += b2.value() * x2;
        a2 += b3.value() * x3;
        let [b0, b1, b2, b3] = *p3;
        a3 += b0.value() * x0;
        a3 += b1.value() * x1;
        a3 += b2.value() * x2;
        a3 += b3.value() * x3;
    }
    for ((((x, b0), b1), b2), b3) in
        x_rest.iter().zip(w0_rest).zip(w1_rest).zip(w2_rest).zip(w3_rest)
    {
        a0 += b0.value() * *x;
        a1 += b1.value() * *x;
        a2 += b2.value() * *x;
        a3 += b3.value() * *x;
    }
    [a0, a1, a2, a3]
}

/// The dense kernel: `out[i] += W[i, col..] · [parts...]` for `i < out.len()`.
fn matvec_rows<W: Word>(w: &[W], cols: usize, col: usize, parts: &[&[f32]], out: &mut [f32]) {
    let n: usize = parts.iter().map(|p| p.len()).sum();
    if cols == 0 || col.checked_add(n).is_none_or(|end| end > cols) {
        return;
    }
    let (out4, out_rest) = out.as_chunks_mut::<4>();
    let mut blocks = w.chunks_exact(4 * cols);
    for y in out4.iter_mut() {
        let Some(block) = blocks.next() else {
            return;
        };
        let (r0, rest) = block.split_at(cols);
        let (r1, rest) = rest.split_at(cols);
        let (r2, r3) = rest.split_at(cols);
        let mut acc = *y;
        let mut at = col;
        for x in parts {
            let rows = [
                segment(r0, at, x.len()),
                segment(r1, at, x.len()),
                segment(r2, at, x.len()),
                segment(r3, at, x.len()),
            ];
            acc = dot4_acc(acc, rows, x);
            at += x.len();
        }
        *y = acc;
    }
    let done = out4.len() * 4 * cols;
    let rows = w.get(done..).unwrap_or(&[]).chunks_exact(cols);
    for (row, y) in rows.zip(out_rest.iter_mut()) {
        let mut acc = *y;
        let mut at = col;
        for x in parts {
            acc = dot_acc(acc, segment(row, at, x.len()), x);
            at += x.len();
        }
        *y = acc;
    }
}

/// The sparse kernel: for each nonzero `x_j` in ascending `j`, every row's accumulator.
fn matvec_sparse<W: Word>(w: &[W], cols: usize, col: usize, x: &[f32], out: &mut [f32]) {
    if cols == 0 || col.checked_add(x.len()).is_none_or(|end| end > cols) {
        return;
    }
    for (j, xv) in x.iter().enumerate() {
        if *xv == 0.0 {
            continue;
        }
        // Column `col + j`: every `cols`-th word from there.
        let column = w.get(col + j..).unwrap_or(&[]).iter().step_by(cols);
        for (y, wv) in out.iter_mut().zip(column) {
            *y += wv.value() * *xv;
        }
    }
}

/// One input block quantised to `int16` with its scale: `x_j ~ scale * q_j`, the codes
/// stored two to a word in the order the DSP kernel's `SMLAD` reads them.
///
/// Each group of four codes `q_{4g}..q_{4g+3}` takes two words: word `2g` holds `q_{4g}`
/// (low half) and `q_{4g+2}` (high half), word `2g + 1` holds `q_{4g+1}` and `q_{4g+3}`.
/// Four weight codes read as one little-endian word split the same way (`SXTB16` gives bytes
/// 0 and 2, `SXTB16 ROR #8` bytes 1 and 3), so one `SMLAD` per word pair does two
/// multiply-accumulates without reordering the blob's rows. The portable kernel reads the
/// same words with one 32-bit load per two columns.
struct QuantisedBlock {
    /// Two words per group of four codes (0 past the end).
    pairs: [u32; INT8_BLOCK / 2],
    /// Elements in use.
    len: usize,
    /// `max|x| / 32767`; 0.0 when the block is all zeros.
    scale: f32,
}

/// The code in the low half of a word of [`QuantisedBlock::pairs`].
#[inline(always)]
fn low(word: u32) -> i32 {
    ((word << 16) as i32) >> 16
}

/// The code in the high half of a word of [`QuantisedBlock::pairs`].
#[inline(always)]
fn high(word: u32) -> i32 {
    (word as i32) >> 16
}

impl QuantisedBlock {
    /// Quantises `x` (at most [`INT8_BLOCK`] elements; more are ignored). `None` if an
    /// element is not finite.
    fn new(x: &[f32]) -> Option<Self> {
        let x = x.get(..INT8_BLOCK).unwrap_or(x);
        let mut max = 0.0f32;
        for v in x {
            if !v.is_finite() {
                return None;
            }
            max = max.max(libm::fabsf(*v));
        }
        if max == 0.0 {
            return Some(QuantisedBlock::packed(x.len(), 0.0, |_| 0));
        }
        let inv = INPUT_MAX / max;
        // |v * inv| <= 32767 up to rounding; the clamp keeps the code in range.
        let code = |j: usize| {
            x.get(j).map_or(0, |v| libm::roundf(*v * inv).clamp(-INPUT_MAX, INPUT_MAX) as i16)
        };
        Some(QuantisedBlock::packed(x.len(), max / INPUT_MAX, code))
    }

    /// Packs the codes `code(0..len)` two to a word in the kernels' order.
    #[inline(always)]
    fn packed(len: usize, scale: f32, code: impl Fn(usize) -> i16) -> Self {
        let len = len.min(INT8_BLOCK);
        let mut block = QuantisedBlock { pairs: [0; INT8_BLOCK / 2], len, scale };
        if scale == 0.0 {
            return block;
        }
        let word = |lo: i16, hi: i16| u32::from(lo as u16) | (u32::from(hi as u16) << 16);
        let (words, _) = block.pairs.as_chunks_mut::<2>();
        for (g, w) in words.iter_mut().enumerate().take(len.div_ceil(4)) {
            let j = 4 * g;
            *w = [word(code(j), code(j + 2)), word(code(j + 1), code(j + 3))];
        }
        block
    }

    /// A block of given codes (scale 1), for the kernel check.
    #[cfg(feature = "selftest")]
    fn from_codes(codes: &[i16]) -> Self {
        QuantisedBlock::packed(codes.len(), 1.0, |j| codes.get(j).copied().unwrap_or(0))
    }

    /// The words holding the block's codes (two per group of four, the last group padded
    /// with zeros).
    fn words(&self) -> &[u32] {
        self.pairs.get(..2 * self.len.div_ceil(4)).unwrap_or(&self.pairs)
    }

    /// Code `j` (0 past the end).
    fn code(&self, j: usize) -> i32 {
        let word = self.pairs.get(j / 4 * 2 + j % 2).copied().unwrap_or(0);
        if j % 4 < 2 { low(word) } else { high(word) }
    }
}

/// An int8 matrix's codes and per-row scales.
#[derive(Clone, Copy)]
struct Int8Matrix<'a> {
    scales: &'a [[u8; 4]],
    codes: &'a [i8],
    cols: usize,
}

/// Most nonzero inputs the sparse int8 kernel lists; a block with more runs dense (the
/// same result: integer sums are exact).
const SPARSE_MAX: usize = 64;

impl Int8Matrix<'_> {
    /// `out[i] += sum_j w[i, col + j] x[j]` block by block; nothing if the columns do not fit.
    /// A non-finite input makes every output NaN (as it would poison every `f32` sum).
    fn matvec_acc(&self, col: usize, x: &[f32], out: &mut [f32], sparse: bool) {
        let cols = self.cols;
        if cols == 0 || col.checked_add(x.len()).is_none_or(|end| end > cols) {
            return;
        }
        for (b, xb) in x.chunks(INT8_BLOCK).enumerate() {
            let at = col + b * INT8_BLOCK;
            let Some(block) = QuantisedBlock::new(xb) else {
                out.iter_mut().for_each(|y| *y = f32::NAN);
                return;
            };
            if block.scale == 0.0 {
                continue;
            }
            if sparse {
                self.block_sparse(at, &block, out);
            } else {
                self.block_dense(at, &block, out);
            }
        }
    }

    /// `y_i += (scale[i] * s) * sum`: the one float multiply-add per row and block.
    #[inline(always)]
    fn finish(scale: &[u8; 4], block_scale: f32, sum: i32, y: &mut f32) {
        *y += (scale.value() * block_scale) * sum as f32;
    }

    fn block_dense(&self, at: usize, block: &QuantisedBlock, out: &mut [f32]) {
        let (cols, n, words) = (self.cols, block.len, block.words());
        let (out2, out_rest) = out.as_chunks_mut::<2>();
        let (scales2, _) = self.scales.as_chunks::<2>();
        let mut blocks = self.codes.chunks_exact(2 * cols);
        for (y, s) in out2.iter_mut().zip(scales2) {
            let Some(rows) = blocks.next() else {
                return;
            };
            let (r0, r1) = rows.split_at(cols);
            let sums = dot2_i8([segment(r0, at, n), segment(r1, at, n)], words);
            for ((y, s), sum) in y.iter_mut().zip(s).zip(sums) {
                Self::finish(s, block.scale, sum, y);
            }
        }
        // The rows after the pairs: their scales follow the pairs' (`out` may be shorter
        // than the matrix, so the scales' own remainder is not theirs).
        let done = out2.len() * 2;
        let rows = self.codes.get(done * cols..).unwrap_or(&[]).chunks_exact(cols);
        let scales_rest = self.scales.get(done..).unwrap_or(&[]);
        for ((row, y), s) in rows.zip(out_rest.iter_mut()).zip(scales_rest) {
            Self::finish(s, block.scale, dot_i8(segment(row, at, n), words), y);
        }
    }

    fn block_sparse(&self, at: usize, block: &QuantisedBlock, out: &mut [f32]) {
        let mut nonzero = [(0usize, 0i32); SPARSE_MAX];
        let mut n = 0;
        for j in 0..block.len {
            let q = block.code(j);
            if q != 0 {
                let Some(slot) = nonzero.get_mut(n) else {
                    return self.block_dense(at, block, out);
                };
                *slot = (at + j, q);
                n += 1;
            }
        }
        let nonzero = nonzero.get(..n).unwrap_or(&[]);
        let rows = self.codes.chunks_exact(self.cols);
        for ((row, y), s) in rows.zip(out.iter_mut()).zip(self.scales) {
            let mut sum = 0i32;
            for (j, q) in nonzero {
                sum += i32::from(row.get(*j).copied().unwrap_or(0)) * *q;
            }
            Self::finish(s, block.scale, sum, y);
        }
    }
}

/// `sum_j w[j] * q_j` in `i32` (exact: see [`INT8_BLOCK`]), the codes `q` as
/// [`QuantisedBlock::words`] holds them; `w` at most as long as the block.
#[inline(always)]
fn dot_i8(w: &[i8], words: &[u32]) -> i32 {
    #[cfg(filter_core_dsp)]
    return dsp_kernel::dot(w, words);
    #[cfg(not(filter_core_dsp))]
    return portable::dot(w, words);
}

/// Two rows' [`dot_i8`] with one quantised input.
#[inline(always)]
fn dot2_i8(rows: [&[i8]; 2], words: &[u32]) -> [i32; 2] {
    #[cfg(filter_core_dsp)]
    return dsp_kernel::dot2(rows, words);
    #[cfg(not(filter_core_dsp))]
    return portable::dot2(rows, words);
}

/// The columns past the last full group of four: `sum w[j] * q_{at + j}`.
#[inline(always)]
fn tail_i8(w: &[i8], at: usize, words: &[u32]) -> i32 {
    let group = words.get(at / 2..).unwrap_or(&[]);
    let (a, b) = (group.first().copied().unwrap_or(0), group.get(1).copied().unwrap_or(0));
    let q = [low(a), low(b), high(a)];
    w.iter().zip(q).map(|(w, q)| i32::from(*w) * q).sum()
}

/// The int8 kernel every target can run, and the reference the DSP kernel is tested against.
///
/// On the Cortex-M4 each MAC compiles to `LDRSB` (load and sign-extend a code) plus
/// `SMLABB`/`SMLATB` (16 x 16 + 32, reading the bottom or top half of an input word), and
/// one 32-bit load serves two columns of both rows. Why two rows and not four as in the
/// `f32` kernel: four rows' sums, pointers and codes exceed the registers, so LLVM spilled
/// to the stack (measured under QEMU on the GRU product: 3.68 instructions per MAC with four
/// rows, 3.24 with two).
#[cfg_attr(all(filter_core_dsp, not(feature = "selftest")), allow(dead_code))]
pub(crate) mod portable {
    use super::{high, low, tail_i8};

    /// One group of four columns: `w0 q0 + w1 q1 + w2 q2 + w3 q3`, the codes in the words
    /// `a = (q0, q2)` and `b = (q1, q3)`.
    #[inline(always)]
    fn group(w: &[i8; 4], a: u32, b: u32) -> i32 {
        i32::from(w[0]) * low(a)
            + i32::from(w[1]) * low(b)
            + i32::from(w[2]) * high(a)
            + i32::from(w[3]) * high(b)
    }

    /// [`super::dot_i8`], portably.
    #[inline(always)]
    pub(crate) fn dot(w: &[i8], words: &[u32]) -> i32 {
        let (w4, w_rest) = w.as_chunks::<4>();
        let (pairs, _) = words.as_chunks::<2>();
        let mut sum = 0i32;
        for (w, [a, b]) in w4.iter().zip(pairs) {
            sum += group(w, *a, *b);
        }
        sum + tail_i8(w_rest, 4 * w4.len(), words)
    }

    /// [`super::dot2_i8`], portably.
    #[inline(always)]
    pub(crate) fn dot2(rows: [&[i8]; 2], words: &[u32]) -> [i32; 2] {
        let [r0, r1] = rows;
        let (mut s0, mut s1) = (0i32, 0i32);
        let (w0, w0_rest) = r0.as_chunks::<4>();
        let (w1, w1_rest) = r1.as_chunks::<4>();
        let (pairs, _) = words.as_chunks::<2>();
        for ((c0, c1), [a, b]) in w0.iter().zip(w1).zip(pairs) {
            s0 += group(c0, *a, *b);
            s1 += group(c1, *a, *b);
        }
        let at = 4 * w0.len();
        [s0 + tail_i8(w0_rest, at, words), s1 + tail_i8(w1_rest, at, words)]
    }
}

/// The int8 kernel on Armv7E-M: four weight codes per 32-bit load, split by `SXTB16` and
/// summed by `SMLAD` against the matching input words ([`crate::dsp`] has the instructions
/// and why they are sound; the results equal [`portable`]'s bit for bit).
#[cfg(filter_core_dsp)]
pub(crate) mod dsp_kernel {
    use super::tail_i8;
    use crate::dsp::{smlad, sxtb16, sxtb16_ror8};

    /// Four codes as one little-endian word (one unaligned `LDR`: Armv7-M allows it).
    #[inline(always)]
    fn word(w: &[i8; 4]) -> u32 {
        u32::from_le_bytes([w[0] as u8, w[1] as u8, w[2] as u8, w[3] as u8])
    }

    /// One group of four columns added to `acc`.
    #[inline(always)]
    fn group(acc: i32, w: u32, a: u32, b: u32) -> i32 {
        smlad(sxtb16_ror8(w), b, smlad(sxtb16(w), a, acc))
    }

    /// [`super::dot_i8`] with `SMLAD`.
    #[inline(always)]
    pub(crate) fn dot(w: &[i8], words: &[u32]) -> i32 {
        let (w4, w_rest) = w.as_chunks::<4>();
        let (pairs, _) = words.as_chunks::<2>();
        let mut sum = 0i32;
        for (w, [a, b]) in w4.iter().zip(pairs) {
            sum = group(sum, word(w), *a, *b);
        }
        sum + tail_i8(w_rest, 4 * w4.len(), words)
    }

    /// Columns per iteration of [`dot2`]'s main loop.
    const UNROLL: usize = 16;

    /// [`super::dot2_i8`] with `SMLAD`: each input word pair loaded once for both rows,
    /// sixteen columns per iteration (four groups unrolled, so the loop's pointer updates
    /// and branch are spread over 32 multiply-accumulates), then four at a time.
    #[inline(always)]
    pub(crate) fn dot2(rows: [&[i8]; 2], words: &[u32]) -> [i32; 2] {
        let [r0, r1] = rows;
        let (mut s0, mut s1) = (0i32, 0i32);
        let (w0, _) = r0.as_chunks::<UNROLL>();
        let (w1, _) = r1.as_chunks::<UNROLL>();
        let (x8, _) = words.as_chunks::<{ UNROLL / 2 }>();
        for ((c0, c1), x) in w0.iter().zip(w1).zip(x8) {
            let (g0, _) = c0.as_chunks::<4>();
            let (g1, _) = c1.as_chunks::<4>();
            let (xg, _) = x.as_chunks::<2>();
            for ((g0, g1), [a, b]) in g0.iter().zip(g1).zip(xg) {
                s0 = group(s0, word(g0), *a, *b);
                s1 = group(s1, word(g1), *a, *b);
            }
        }
        let done = UNROLL * w0.len();
        if done == r0.len() && done == r1.len() {
            // Every column in full chunks (the GRU's and the heads' parts): no tail work.
            return [s0, s1];
        }
        let (r0, r1) = (r0.get(done..).unwrap_or(&[]), r1.get(done..).unwrap_or(&[]));
        let words = words.get(done / 2..).unwrap_or(&[]);
        let (w0, w0_rest) = r0.as_chunks::<4>();
        let (w1, w1_rest) = r1.as_chunks::<4>();
        let (pairs, _) = words.as_chunks::<2>();
        for ((c0, c1), [a, b]) in w0.iter().zip(w1).zip(pairs) {
            s0 = group(s0, word(c0), *a, *b);
            s1 = group(s1, word(c1), *a, *b);
        }
        let at = 4 * w0.len();
        [s0 + tail_i8(w0_rest, at, words), s1 + tail_i8(w1_rest, at, words)]
    }
}

/// A disagreement found by [`int8_kernel_check`].
#[cfg(feature = "selftest")]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelMismatch {
    /// The case that disagreed (0-based).
    pub case: u32,
    /// Its block length.
    pub len: usize,
    /// The exact sum (`i64`, in `j` order).
    pub expected: i64,
    /// What the kernel under test gave.
    pub got: i64,
}

/// What [`int8_kernel_check`] ran.
#[cfg(feature = "selftest")]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelCheck {
    /// Cases checked (each: a one-row and a two-row product).
    pub cases: u32,
    /// Multiply-accumulates checked, over every kernel.
    pub macs: u64,
    /// Whether the DSP kernel ran beside the portable one (Armv7E-M targets).
    pub dsp: bool,
}

/// Checks the int8 dot products on `cases` random shapes against an exact `i64` sum: the
/// portable kernel everywhere, and on Armv7E-M the `SMLAD` kernel too, bit for bit.
///
/// The shapes cover every tail (lengths 1 to 9 and random ones up to [`INT8_BLOCK`]),
/// weight rows at every byte offset (so the DSP kernel's word loads are unaligned), and the
/// largest block the accumulator allows at full magnitude (`512 x 127 x 32767`, both signs).
/// The QEMU firmware runs it at start and the host's tests run it too.
#[cfg(feature = "selftest")]
pub fn int8_kernel_check(cases: u32, seed: u64) -> Result<KernelCheck, KernelMismatch> {
    let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        // xorshift64*: the shapes and values only need to be varied and repeatable.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 32) as u32
    };
    let mut weights = [0i8; INT8_BLOCK + 8];
    let mut weights2 = [0i8; INT8_BLOCK + 8];
    let mut codes = [0i16; INT8_BLOCK];
    let mut macs = 0u64;
    for case in 0..cases {
        let len = match case % 4 {
            0 => 1 + (case as usize / 4) % 9,
            1 => INT8_BLOCK,
            _ => 1 + next() as usize % INT8_BLOCK,
        };
        // Every fourth full-length case at the accumulator's bound: all products at +-max.
        let extreme = case % 8 == 1;
        let sign = if case % 16 == 1 { 1 } else { -1 };
        for j in 0..INT8_BLOCK {
            let (w, w2, q) = if extreme {
                (127 * sign, -127 * sign, 32767)
            } else {
                let r = next();
                (
                    (r % 255) as i32 - 127,
                    ((r >> 8) % 255) as i32 - 127,
                    ((r >> 12) % 65535) as i32 - 32767,
                )
            };
            if let Some(c) = codes.get_mut(j) {
                *c = q as i16;
            }
            if let (Some(a), Some(b)) = (weights.get_mut(j), weights2.get_mut(j)) {
                (*a, *b) = (w as i8, w2 as i8);
            }
        }
        let off = (case as usize) % 4;
        weights.copy_within(0..INT8_BLOCK, off);
        weights2.copy_within(0..INT8_BLOCK, (off + 1) % 4);
        let r0 = weights.get(off..off + len).unwrap_or(&[]);
        let r1 = weights2.get((off + 1) % 4..(off + 1) % 4 + len).unwrap_or(&[]);
        let block = QuantisedBlock::from_codes(codes.get(..len).unwrap_or(&[]));
        let words = block.words();
        let exact = |w: &[i8]| -> i64 {
            w.iter().zip(&codes).map(|(w, q)| i64::from(*w) * i64::from(*q)).sum()
        };
        let (e0, e1) = (exact(r0), exact(r1));
        let mismatch =
            |expected: i64, got: i32| KernelMismatch { case, len, expected, got: got.into() };
        let mut check = |got: [i32; 2]| {
            for (e, g) in [e0, e1].into_iter().zip(got) {
                if e != i64::from(g) {
                    return Err(mismatch(e, g));
                }
            }
            macs += 2 * len as u64;
            Ok(())
        };
        check(portable::dot2([r0, r1], words))?;
        check([portable::dot(r0, words), portable::dot(r1, words)])?;
        #[cfg(filter_core_dsp)]
        {
            check(dsp_kernel::dot2([r0, r1], words))?;
            check([dsp_kernel::dot(r0, words), dsp_kernel::dot(r1, words)])?;
        }
    }
    Ok(KernelCheck { cases, macs, dsp: cfg!(filter_core_dsp) })
}

#[cfg(test)]
mod tests {
    use super::Tensor;

    /// The int8 test vector of `FORMAT.md` ("int8 arithmetic, exactly"): a 3 x 6 matrix on
    /// an input of two parts (4 and 2 elements, each quantised with its own scale), added to
    /// `y = [0.5, 0, -0.25]`. The bits below were checked against the file's rules by an
    /// independent float32 implementation of them.
    #[test]
    fn int8_test_vector_of_format_md() {
        let scales = [0.012_f32, 0.02, 0.0031];
        let codes: [i8; 18] = [
            1, -2, 3, -4, 5, 6, //
            127, -127, 0, 64, -1, 2, //
            -50, 25, 77, -3, 0, 100,
        ];
        let mut bytes = [0u8; 3 * 4 + 18];
        for (chunk, s) in bytes.chunks_exact_mut(4).zip(scales) {
            chunk.copy_from_slice(&s.to_le_bytes());
        }
        for (b, q) in bytes[12..].iter_mut().zip(codes) {
            *b = q as u8;
        }
        let w = Tensor::new_int8(&bytes, 3, 6);
        let x = [0.1_f32, -0.7, 0.33, 1.5];
        let h = [-0.2_f32, 0.05];
        let mut y = [0.5_f32, 0.0, -0.25];
        w.matvec_acc_parts(0, &[&x, &h], &mut y);
        assert_eq!(y.map(f32::to_bits), [0x3ee6_223d, 0x407d_4e7a, 0xbe75_2ae5], "{y:?}");
    }
}
