//! A read-only view of one weight tensor in the blob, and the matrix-vector kernels that run
//! on it.
//!
//! # Two ways to read the words, chosen once at load
//! The blob stores every tensor as 4-byte aligned little-endian `f32` (`FORMAT.md`). When the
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

#[derive(Clone, Copy, Debug)]
enum Words<'a> {
    /// Aligned little-endian data viewed as `f32` in place.
    Native(&'a [f32]),
    /// Any other buffer: 4-byte words decoded one at a time.
    Bytes(&'a [[u8; 4]]),
}

/// A read-only view of one tensor in the blob: row-major `f32`, `rows x cols`.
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

/// Iterator over a tensor's elements (row-major).
#[derive(Clone, Debug)]
pub struct Elements<'a> {
    words: Words<'a>,
    at: usize,
}

impl Iterator for Elements<'_> {
    type Item = f32;
    fn next(&mut self) -> Option<f32> {
        let v = match self.words {
            Words::Native(w) => w.get(self.at).copied(),
            Words::Bytes(w) => w.get(self.at).map(|b| b.value()),
        }?;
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
        }
    }
    /// True for an absent (empty) tensor.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// True when the elements are read in place as `f32`, false when decoded from bytes.
    pub fn is_in_place(&self) -> bool {
        matches!(self.words, Words::Native(_))
    }
    /// Element `i` (row-major), or 0.0 past the end.
    pub fn get(&self, i: usize) -> f32 {
        match self.words {
            Words::Native(w) => w.get(i).copied().unwrap_or(0.0),
            Words::Bytes(w) => w.get(i).map_or(0.0, |b| b.value()),
        }
    }
    /// Iterates the elements.
    pub fn iter(&self) -> Elements<'a> {
        Elements { words: self.words, at: 0 }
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
        }
    }

    /// Like [`matvec_acc`](Self::matvec_acc) but skips exact zeros in `x` (one-hot latents).
    ///
    /// Bit-identical to the dense version: the per-row sums still run in `j` order, and
    /// adding `w * 0.0` to an accumulator that started at `+0.0` never changes it.
    #[inline]
    pub fn matvec_acc_sparse(&self, col: usize, x: &[f32], out: &mut [f32]) {
        match self.words {
            Words::Native(w) => matvec_sparse(w, self.cols, col, x, out),
            Words::Bytes(w) => matvec_sparse(w, self.cols, col, x, out),
        }
    }

    /// `out[i] += v[i]` (bias add).
    #[inline]
    pub fn add_to(&self, out: &mut [f32]) {
        match self.words {
            Words::Native(w) => add_words(w, out),
            Words::Bytes(w) => add_words(w, out),
        }
    }

    /// In-place LayerNorm of `x` with this tensor as the gain and `bias` as the bias
    /// ([`math::layer_norm`](crate::math::layer_norm)).
    #[inline]
    pub fn layer_norm(&self, bias: &Tensor<'_>, x: &mut [f32]) {
        use crate::math::layer_norm;
        match (self.words, bias.words) {
            (Words::Native(g), Words::Native(b)) => layer_norm(x, g, b),
            (Words::Bytes(g), Words::Bytes(b)) => layer_norm(x, g, b),
            // Both views come from one blob, so they are of one kind; stay correct anyway.
            (Words::Native(g), Words::Bytes(b)) => layer_norm(x, g, b),
            (Words::Bytes(g), Words::Native(b)) => layer_norm(x, g, b),
        }
    }
}

fn add_words<W: Word>(w: &[W], out: &mut [f32]) {
    for (y, w) in out.iter_mut().zip(w) {
        *y += w.value();
    }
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
