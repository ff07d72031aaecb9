//! A small reverse-mode autodiff over row-major `f32` matrices: the trainer's hot path.
//!
//! Why not candle's autograd: the reference model is small (16 rows per world-model step,
//! 128-unit GRU), so a candle update spends most of its time in per-op overhead (shape and
//! dtype dispatch, `Arc`ed storage, a thread pool per elementwise op) and in many tiny
//! kernels. Here an op is a plain loop over contiguous `f32`s, the layers are fused where the
//! backward pass is simple to write by hand (LayerNorm, the GRU gates, grouped softmax with
//! unimix, the two-hot heads' cross-entropy and expectation), and every matrix product is one
//! call to the `gemm` crate (the kernel candle itself uses on CPU), with transposes expressed
//! as strides instead of copies. The candle implementation (`learn`, `belief`) stays as the
//! oracle: tests check that losses and every gradient agree.
//!
//! A [`Tape`] records ops eagerly (values are computed at once, so sampling can read them) and
//! [`Tape::backward`] walks it in reverse. Only parameters marked trainable get gradients;
//! nodes that depend on none are not visited, and a matrix product whose weight is frozen
//! skips its weight-gradient product.

static THREADS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(1);

/// Threads for the large matrix products of the trainer's tapes (`--threads`; default 1).
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), std::sync::atomic::Ordering::Relaxed);
}

/// Floating-point operations of every matrix product run so far (`2 m n k` each, all
/// threads): the bench's FLOP count.
static FLOPS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// The matrix products' floating-point operations counted so far: `2 m n k` each, all
/// threads (the bench's FLOP count).
pub fn flops() -> u64 {
    FLOPS.load(std::sync::atomic::Ordering::Relaxed)
}

/// The thread count set by [`set_threads`].
pub fn threads() -> usize {
    THREADS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Rows `rows` of the row-major `src` (`width` values each), one after another: a copy per
/// row, not per element.
pub fn gather(src: &[f32], width: usize, rows: impl IntoIterator<Item = usize>) -> Vec<f32> {
    let rows = rows.into_iter();
    let mut out = Vec::with_capacity(rows.size_hint().0 * width);
    for k in rows {
        out.extend_from_slice(&src[k * width..(k + 1) * width]);
    }
    out
}

/// A handle to a value recorded on a [`Tape`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Node(usize);

/// A row-major matrix.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mat {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// `rows * cols` values, row after row.
    pub data: Vec<f32>,
}

impl Mat {
    /// A matrix from its values.
    pub fn new(rows: usize, cols: usize, data: Vec<f32>) -> Mat {
        assert_eq!(rows * cols, data.len(), "matrix shape");
        Mat { rows, cols, data }
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

enum Op {
    Leaf,
    Param(usize),
    MatMulT { x: Node, w: Node, col0: usize },
    AddBias { x: Node, b: Node },
    Add(Node, Node),
    Sub(Node, Node),
    Mul(Node, Node),
    Scale(Node, f32),
    MulConst { x: Node, c: Vec<f32> },
    ScaleRows { x: Node, s: Vec<f32> },
    LayerNorm { x: Node, g: Node, b: Node, inv: Vec<f32> },
    Silu(Node),
    Sigmoid(Node),
    Tanh(Node),
    Log(Node),
    Clamp { x: Node, lo: f32, hi: f32 },
    StdHead(Node),
    CatCols(Vec<Node>),
    NarrowCols { x: Node, start: usize },
    CatRows(Vec<Node>),
    NarrowRows { x: Node, start: usize },
    GatherRows { x: Node, rows: Vec<usize> },
    Gru { g: Node, h: Node },
    Probs { x: Node, classes: usize, unimix: f32 },
    StraightThrough(Node),
    Kl { p: Node, q: Node },
    SumCols(Node),
    Mean(Node),
    WeightedMean { x: Node, c: Vec<f32> },
    AtLeast { x: Node, c: f32 },
    SoftmaxXent { x: Node, target: Vec<f32> },
    SqErr { x: Node, target: Vec<f32> },
    BceLogits { x: Node, y: Vec<f32> },
    TwoHotMean { x: Node, bins: Vec<f32> },
    GaussLogp { mean: Node, std: Node, raw: Vec<f32> },
}

struct Entry {
    rows: usize,
    cols: usize,
    value: Vec<f32>,
    op: Op,
    grad: bool,
}

/// The recorded computation.
pub struct Tape<'p> {
    params: &'p [Mat],
    trainable: Vec<bool>,
    nodes: Vec<Entry>,
    threads: usize,
    /// Parameter `i` transposed (`[cols, rows]`, row-major), made the first time a product
    /// of this tape of at most [`TRANSPOSED_ROWS`] rows reads it. `gemm` copies a weight
    /// read by columns into its own layout on every call (at the recurrence's 16 rows that
    /// copy costs about what the multiply does: 45 GFLOP/s for `16 x 768 x 448` against 87
    /// with the weight read by rows), so each weight is transposed once per tape instead of
    /// once per step. The tape borrows the parameters, so the copies cannot go stale.
    transposed: Vec<Option<Vec<f32>>>,
}

/// Products of at most this many rows read a parameter weight through the tape's transposed
/// copy: the world model's and the beliefs' recurrences (16 rows and fewer). Measured one
/// thread, `bench --products`: by rows `16 x 768 x 448` ran at 87 GFLOP/s against 45 by
/// columns. At the imagination's 128 rows the copy gained nothing over the whole rollout
/// (`128 x 768 x 448` at 83 either way; two threads, the actor-critic step was no faster),
/// and from about 1,000 rows on, where gemm's copy of the weight is shared by many rows,
/// reading it by columns was the faster one (`1920 x 192 x 512` 98 against 90,
/// `1920 x 255 x 192` 99 against 85). Both give the same bits.
const TRANSPOSED_ROWS: usize = 64;

/// `src` (`rows x cols`, row-major) transposed, in square blocks so that both sides stay
/// in cache.
fn transpose(src: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const BLOCK: usize = 32;
    let mut out = vec![0f32; rows * cols];
    for i0 in (0..rows).step_by(BLOCK) {
        for j0 in (0..cols).step_by(BLOCK) {
            for i in i0..(i0 + BLOCK).min(rows) {
                let row = &src[i * cols..(i + 1) * cols];
                for j in j0..(j0 + BLOCK).min(cols) {
                    out[j * rows + i] = row[j];
                }
            }
        }
    }
    out
}

/// `dst[m x n] (+)= lhs[m x k] * rhs[k x n]`, each operand given as (values, offset, row
/// stride, column stride). The one `unsafe` block of the trainer: `gemm` takes raw pointers,
/// so every index it can reach is bounds-checked here first.
#[allow(clippy::too_many_arguments)]
fn gemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: (&[f32], usize, usize, usize),
    rhs: (&[f32], usize, usize, usize),
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    let reach = |off: usize, rows: usize, cols: usize, rs: usize, cs: usize| {
        off + (rows - 1) * rs + (cols - 1) * cs
    };
    assert!(reach(0, m, n, dst_rs, 1) < dst.len(), "gemm destination out of bounds");
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    let (l, l_off, l_rs, l_cs) = lhs;
    let (r, r_off, r_rs, r_cs) = rhs;
    FLOPS.fetch_add(2 * (m * n * k) as u64, std::sync::atomic::Ordering::Relaxed);
    assert!(reach(l_off, m, k, l_rs, l_cs) < l.len(), "gemm lhs out of bounds");
    assert!(reach(r_off, k, n, r_rs, r_cs) < r.len(), "gemm rhs out of bounds");
    // Two threads only pay for themselves on large products (and collapse when another
    // process holds the second core), so small ones always run on the calling thread.
    let parallelism = if threads > 1 && m * n * k >= 1 << 21 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let clock = products::recording().then(std::time::Instant::now);
    // SAFETY: the asserts above bound every element gemm reads or writes (offsets plus
    // (extent - 1) * stride for both dimensions, strides non-negative) inside the slices,
    // `dst` is borrowed mutably and so does not alias `lhs` or `rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            l.as_ptr().add(l_off),
            l_cs as isize,
            l_rs as isize,
            r.as_ptr().add(r_off),
            r_cs as isize,
            r_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
    if let Some(clock) = clock {
        products::record(m, n, k, l_cs == 1, r_cs == 1, clock.elapsed().as_secs_f64());
    }
}

/// Time spent in the matrix products, by shape (`host-train bench --products`): off unless
/// [`products::set_recording`] turned it on, so a training pays one relaxed load per product.
pub mod products {
    use std::collections::HashMap;
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, Ordering};

    static ON: AtomicBool = AtomicBool::new(false);
    static TABLE: Mutex<Option<HashMap<Shape, Totals>>> = Mutex::new(None);

    /// A product's shape: `[m x k] * [k x n]`, and whether each operand is read by rows
    /// (its `k` or `n` values contiguous) or by columns.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
    pub struct Shape {
        /// Rows of the result.
        pub m: usize,
        /// Columns of the result.
        pub n: usize,
        /// The summed dimension.
        pub k: usize,
        /// The left operand's rows are contiguous.
        pub lhs_by_rows: bool,
        /// The right operand's rows are contiguous.
        pub rhs_by_rows: bool,
    }

    /// What the products of one shape cost so far.
    #[derive(Clone, Copy, Debug, Default, PartialEq)]
    pub struct Totals {
        /// Calls.
        pub calls: u64,
        /// Seconds inside `gemm`, summed over threads.
        pub seconds: f64,
        /// Floating-point operations (`2 m n k` per call).
        pub flop: f64,
    }

    /// Starts (`true`) or pauses (`false`) recording.
    pub fn set_recording(on: bool) {
        ON.store(on, Ordering::Relaxed);
    }

    pub(super) fn recording() -> bool {
        ON.load(Ordering::Relaxed)
    }

    pub(super) fn record(m: usize, n: usize, k: usize, lhs: bool, rhs: bool, seconds: f64) {
        let shape = Shape { m, n, k, lhs_by_rows: lhs, rhs_by_rows: rhs };
        let mut table = TABLE.lock().unwrap_or_else(|e| e.into_inner());
        let t = table.get_or_insert_with(HashMap::new).entry(shape).or_default();
        t.calls += 1;
        t.seconds += seconds;
        t.flop += 2.0 * (m * n * k) as f64;
    }

    /// Everything recorded, the costliest shape first; the table starts again empty.
    pub fn take() -> Vec<(Shape, Totals)> {
        let mut table = TABLE.lock().unwrap_or_else(|e| e.into_inner());
        let mut rows: Vec<_> = table.take().unwrap_or_default().into_iter().collect();
        rows.sort_by(|a, b| b.1.seconds.total_cmp(&a.1.seconds));
        rows
    }
}

use crate::engine::fastmath::{exp, sigmoid, tanh};

fn add_into(dst: &mut Vec<f32>, len: usize, f: impl Fn(usize) -> f32) {
    if dst.is_empty() {
        *dst = (0..len).map(f).collect();
        return;
    }
    for (i, d) in dst[..len].iter_mut().enumerate() {
        *d += f(i);
    }
}

/// `dst += f(a)` elementwise (`dst` empty: `dst = f(a)`). Kept out of line: inside the large
/// `backward_node` match LLVM leaves these loops scalar; on their own they vectorise.
#[inline(never)]
fn acc_map(dst: &mut Vec<f32>, a: &[f32], f: impl Fn(f32) -> f32) {
    if dst.is_empty() {
        *dst = a.iter().map(|a| f(*a)).collect();
    } else {
        for (d, a) in dst.iter_mut().zip(a) {
            *d += f(*a);
        }
    }
}

/// `dst += f(a, b)` elementwise (as [`acc_map`]).
#[inline(never)]
fn acc_zip(dst: &mut Vec<f32>, a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    if dst.is_empty() {
        *dst = a.iter().zip(b).map(|(a, b)| f(*a, *b)).collect();
    } else {
        for (d, (a, b)) in dst.iter_mut().zip(a.iter().zip(b)) {
            *d += f(*a, *b);
        }
    }
}

/// `dst += f(a, b, c)` elementwise (as [`acc_map`]).
#[inline(never)]
fn acc_zip3(dst: &mut Vec<f32>, a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) {
    if dst.is_empty() {
        *dst = a.iter().zip(b).zip(c).map(|((a, b), c)| f(*a, *b, *c)).collect();
    } else {
        for (d, ((a, b), c)) in dst.iter_mut().zip(a.iter().zip(b).zip(c)) {
            *d += f(*a, *b, *c);
        }
    }
}

/// The GRU update for rows of `t` units (see [`Tape::gru`]).
#[inline(never)]
fn gru_forward(gv: &[f32], hv: &[f32], out: &mut [f32], t: usize) {
    for ((o, row), h) in out.chunks_exact_mut(t).zip(gv.chunks_exact(3 * t)).zip(hv.chunks_exact(t))
    {
        let (gr, gc, gu) = (&row[..t], &row[t..2 * t], &row[2 * t..3 * t]);
        let (o, h) = (&mut o[..t], &h[..t]);
        for j in 0..t {
            let reset = sigmoid(gr[j]);
            let cand = tanh(reset * gc[j]);
            let update = sigmoid(gu[j] - 1.0);
            o[j] = update * cand + (1.0 - update) * h[j];
        }
    }
}

/// The GRU update's gradients: `dg` (gate pre-activations) and `dh` (previous state).
#[inline(never)]
fn gru_backward(gv: &[f32], hv: &[f32], dy: &[f32], dg: &mut [f32], dh: &mut [f32], t: usize) {
    let rows = dg
        .chunks_exact_mut(3 * t)
        .zip(dh.chunks_exact_mut(t))
        .zip(gv.chunks_exact(3 * t))
        .zip(hv.chunks_exact(t).zip(dy.chunks_exact(t)));
    for (((dgr, dhr), row), (h, d)) in rows {
        let (gr, gc, gu) = (&row[..t], &row[t..2 * t], &row[2 * t..3 * t]);
        let (dr, rest) = dgr.split_at_mut(t);
        let (dc, du_out) = rest.split_at_mut(t);
        let (dr, dc, du_out, dhr) = (&mut dr[..t], &mut dc[..t], &mut du_out[..t], &mut dhr[..t]);
        let (h, d) = (&h[..t], &d[..t]);
        for j in 0..t {
            let reset = sigmoid(gr[j]);
            let cand = tanh(reset * gc[j]);
            let update = sigmoid(gu[j] - 1.0);
            let du = d[j] * (cand - h[j]);
            let dpre = d[j] * update * (1.0 - cand * cand);
            du_out[j] = du * update * (1.0 - update);
            dc[j] = dpre * reset;
            dr[j] = dpre * gc[j] * reset * (1.0 - reset);
            dhr[j] = d[j] * (1.0 - update);
        }
    }
}

/// A sum in eight interleaved lanes (vectorisable, unlike a strict left-to-right sum).
fn lane_sum(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = xs.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for k in 0..8 {
            acc[k] += c[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

impl<'p> Tape<'p> {
    /// A tape over `params`; `trainable[i]` says whether parameter `i` gets a gradient.
    pub fn new(params: &'p [Mat], trainable: Vec<bool>, threads: usize) -> Tape<'p> {
        assert_eq!(params.len(), trainable.len());
        let transposed = vec![None; params.len()];
        Tape { params, trainable, nodes: Vec::with_capacity(4096), threads, transposed }
    }

    /// The values of `n`.
    pub fn value(&self, n: Node) -> &[f32] {
        match self.nodes[n.0].op {
            Op::Param(i) => &self.params[i].data,
            _ => &self.nodes[n.0].value,
        }
    }

    /// `(rows, cols)` of `n`.
    pub fn shape(&self, n: Node) -> (usize, usize) {
        (self.nodes[n.0].rows, self.nodes[n.0].cols)
    }

    /// The single value of a `[1, 1]` node.
    pub fn scalar(&self, n: Node) -> f32 {
        self.value(n)[0]
    }

    fn push(&mut self, rows: usize, cols: usize, value: Vec<f32>, op: Op, inputs: &[Node]) -> Node {
        debug_assert!(matches!(op, Op::Param(_)) || value.len() == rows * cols);
        let grad = match op {
            Op::Param(i) => self.trainable[i],
            _ => inputs.iter().any(|i| self.nodes[i.0].grad),
        };
        self.nodes.push(Entry { rows, cols, value, op, grad });
        Node(self.nodes.len() - 1)
    }

    /// A constant (no gradient).
    pub fn leaf(&mut self, rows: usize, cols: usize, value: Vec<f32>) -> Node {
        assert_eq!(rows * cols, value.len(), "leaf shape");
        self.push(rows, cols, value, Op::Leaf, &[])
    }

    /// Parameter `i`.
    pub fn param(&mut self, i: usize) -> Node {
        let (r, c) = (self.params[i].rows, self.params[i].cols);
        self.push(r, c, Vec::new(), Op::Param(i), &[])
    }

    /// A constant copy of `x` (gradients stop here).
    pub fn detach(&mut self, x: Node) -> Node {
        let (r, c) = self.shape(x);
        let v = self.value(x).to_vec();
        self.leaf(r, c, v)
    }

    /// `x[r, k] * w[:, col0 .. col0 + k]^T` with `w` stored `[out, in]` (as in the blob).
    pub fn matmul_t(&mut self, x: Node, w: Node, col0: usize) -> Node {
        let (r, k) = self.shape(x);
        let (n, wc) = self.shape(w);
        assert!(col0 + k <= wc, "matmul_t: weight has {wc} columns, needs {}", col0 + k);
        let mut out = vec![0f32; r * n];
        // A parameter in a product of few rows is read through its transposed copy (by
        // rows: no per-call copy in gemm); any other weight node, and any product of many
        // rows, as it is.
        let (nodes, params) = (&self.nodes, self.params);
        let rhs = match nodes[w.0].op {
            Op::Param(i) if r <= TRANSPOSED_ROWS => {
                let t = self.transposed[i].get_or_insert_with(|| transpose(&params[i].data, n, wc));
                (t.as_slice(), col0 * n, n, 1)
            }
            Op::Param(i) => (params[i].data.as_slice(), col0, 1, wc),
            _ => (nodes[w.0].value.as_slice(), col0, 1, wc),
        };
        let lhs = match nodes[x.0].op {
            Op::Param(i) => &params[i].data,
            _ => &nodes[x.0].value,
        };
        gemm_strided(r, n, k, &mut out, n, false, (lhs, 0, k, 1), rhs, self.threads);
        self.push(r, n, out, Op::MatMulT { x, w, col0 }, &[x, w])
    }

    /// `x + b^T` per row (`b` holds one value per column).
    pub fn add_bias(&mut self, x: Node, b: Node) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(self.value(b).len(), c, "bias length");
        let (xv, bv) = (self.value(x), self.value(b));
        let mut out = xv.to_vec();
        for row in out.chunks_exact_mut(c.max(1)) {
            for (o, b) in row.iter_mut().zip(bv) {
                *o += b;
            }
        }
        self.push(r, c, out, Op::AddBias { x, b }, &[x, b])
    }

    fn zip(&mut self, a: Node, b: Node, f: impl Fn(f32, f32) -> f32, op: Op) -> Node {
        let (r, c) = self.shape(a);
        assert_eq!(self.shape(b), (r, c), "elementwise shapes");
        let mut out = Vec::new();
        acc_zip(&mut out, self.value(a), self.value(b), f);
        self.push(r, c, out, op, &[a, b])
    }

    /// `a + b`.
    pub fn add(&mut self, a: Node, b: Node) -> Node {
        self.zip(a, b, |x, y| x + y, Op::Add(a, b))
    }

    /// `a - b`.
    pub fn sub(&mut self, a: Node, b: Node) -> Node {
        self.zip(a, b, |x, y| x - y, Op::Sub(a, b))
    }

    /// `a * b` elementwise.
    pub fn mul(&mut self, a: Node, b: Node) -> Node {
        self.zip(a, b, |x, y| x * y, Op::Mul(a, b))
    }

    fn map(&mut self, x: Node, f: impl Fn(f32) -> f32, op: Op) -> Node {
        let (r, c) = self.shape(x);
        let mut out = Vec::new();
        acc_map(&mut out, self.value(x), f);
        self.push(r, c, out, op, &[x])
    }

    /// `a * x`.
    pub fn scale(&mut self, x: Node, a: f32) -> Node {
        self.map(x, |v| a * v, Op::Scale(x, a))
    }

    /// `x * c` elementwise with constants `c`.
    pub fn mul_const(&mut self, x: Node, c: Vec<f32>) -> Node {
        let (r, cols) = self.shape(x);
        assert_eq!(c.len(), r * cols, "mul_const length");
        let out = self.value(x).iter().zip(&c).map(|(v, k)| v * k).collect();
        self.push(r, cols, out, Op::MulConst { x, c }, &[x])
    }

    /// Row `i` of `x` times `s[i]`.
    pub fn scale_rows(&mut self, x: Node, s: Vec<f32>) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(s.len(), r, "scale_rows length");
        let mut out = self.value(x).to_vec();
        for (row, k) in out.chunks_exact_mut(c.max(1)).zip(&s) {
            row.iter_mut().for_each(|v| *v *= k);
        }
        self.push(r, c, out, Op::ScaleRows { x, s }, &[x])
    }

    /// LayerNorm over each row with gain `g` and bias `b` (one value per column).
    pub fn layer_norm(&mut self, x: Node, g: Node, b: Node, eps: f32) -> Node {
        let (r, c) = self.shape(x);
        let (xv, gv, bv) = (self.value(x), self.value(g), self.value(b));
        assert!(gv.len() == c && bv.len() == c, "layer_norm gain/bias length");
        let mut out = vec![0f32; r * c];
        let mut inv = vec![0f32; r];
        for i in 0..r {
            let row = &xv[i * c..(i + 1) * c];
            let mean = lane_sum(row) / c as f32;
            let o = &mut out[i * c..(i + 1) * c];
            for (o, v) in o.iter_mut().zip(row) {
                *o = (v - mean) * (v - mean);
            }
            let var = lane_sum(o) / c as f32;
            let s = 1.0 / (var + eps).sqrt();
            inv[i] = s;
            let o = &mut out[i * c..(i + 1) * c];
            for j in 0..c {
                o[j] = (row[j] - mean) * s * gv[j] + bv[j];
            }
        }
        self.push(r, c, out, Op::LayerNorm { x, g, b, inv }, &[x, g, b])
    }

    /// `x * sigmoid(x)`.
    pub fn silu(&mut self, x: Node) -> Node {
        self.map(x, |v| v * sigmoid(v), Op::Silu(x))
    }

    /// `1 / (1 + exp(-x))`.
    pub fn sigmoid(&mut self, x: Node) -> Node {
        self.map(x, sigmoid, Op::Sigmoid(x))
    }

    /// `tanh(x)`.
    pub fn tanh(&mut self, x: Node) -> Node {
        self.map(x, tanh, Op::Tanh(x))
    }

    /// `ln(x)`.
    pub fn log(&mut self, x: Node) -> Node {
        self.map(x, f32::ln, Op::Log(x))
    }

    /// `x` clamped to `[lo, hi]` (gradient where `lo <= x <= hi`, as candle's).
    pub fn clamp(&mut self, x: Node, lo: f32, hi: f32) -> Node {
        self.map(x, |v| v.clamp(lo, hi), Op::Clamp { x, lo, hi })
    }

    /// The actor's standard deviation head `0.9 sigmoid(x + 2) + 0.1`.
    pub fn std_head(&mut self, x: Node) -> Node {
        self.map(x, |v| 0.9 * sigmoid(v + 2.0) + 0.1, Op::StdHead(x))
    }

    /// Columns of `parts` side by side.
    pub fn cat_cols(&mut self, parts: &[Node]) -> Node {
        let r = self.shape(parts[0]).0;
        let c: usize = parts.iter().map(|p| self.shape(*p).1).sum();
        let mut out = Vec::with_capacity(r * c);
        for i in 0..r {
            for p in parts {
                let (pr, pc) = self.shape(*p);
                assert_eq!(pr, r, "cat_cols rows");
                out.extend_from_slice(&self.value(*p)[i * pc..(i + 1) * pc]);
            }
        }
        self.push(r, c, out, Op::CatCols(parts.to_vec()), parts)
    }

    /// Columns `start .. start + len` of `x`.
    pub fn narrow_cols(&mut self, x: Node, start: usize, len: usize) -> Node {
        let (r, c) = self.shape(x);
        assert!(start + len <= c, "narrow_cols range");
        let v = self.value(x);
        let mut out = Vec::with_capacity(r * len);
        for row in v.chunks_exact(c.max(1)).take(r) {
            out.extend_from_slice(&row[start..start + len]);
        }
        self.push(r, len, out, Op::NarrowCols { x, start }, &[x])
    }

    /// Rows of `parts` one after another.
    pub fn cat_rows(&mut self, parts: &[Node]) -> Node {
        let c = self.shape(parts[0]).1;
        let mut out = Vec::new();
        let mut r = 0;
        for p in parts {
            assert_eq!(self.shape(*p).1, c, "cat_rows columns");
            out.extend_from_slice(self.value(*p));
            r += self.shape(*p).0;
        }
        self.push(r, c, out, Op::CatRows(parts.to_vec()), parts)
    }

    /// Rows `start .. start + len` of `x`.
    pub fn narrow_rows(&mut self, x: Node, start: usize, len: usize) -> Node {
        let (r, c) = self.shape(x);
        assert!(start + len <= r, "narrow_rows range");
        let out = self.value(x)[start * c..(start + len) * c].to_vec();
        self.push(len, c, out, Op::NarrowRows { x, start }, &[x])
    }

    /// Rows `rows` of `x`, in that order, repeats allowed (the backward pass adds each
    /// row's gradient into the row it was taken from).
    pub fn gather_rows(&mut self, x: Node, rows: &[usize]) -> Node {
        let (r, c) = self.shape(x);
        assert!(rows.iter().all(|k| *k < r), "gather_rows index");
        let out = gather(self.value(x), c, rows.iter().copied());
        self.push(rows.len(), c, out, Op::GatherRows { x, rows: rows.to_vec() }, &[x])
    }

    /// The GRU update from the LayerNormed gate pre-activations `g = [reset, cand, update]`
    /// and the previous state `h`: `u * tanh(sigmoid(g_r) * g_c) + (1 - u) * h` with
    /// `u = sigmoid(g_u - 1)` (filter-core's equations).
    pub fn gru(&mut self, g: Node, h: Node) -> Node {
        let (r, t) = self.shape(h);
        assert_eq!(self.shape(g), (r, 3 * t), "gru gate shape");
        let (gv, hv) = (self.value(g), self.value(h));
        let mut out = vec![0f32; r * t];
        gru_forward(gv, hv, &mut out, t);
        self.push(r, t, out, Op::Gru { g, h }, &[g, h])
    }

    /// Softmax over each group of `classes` columns, mixed with `unimix` of the uniform.
    pub fn probs(&mut self, x: Node, classes: usize, unimix: f32) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(c % classes, 0, "probs groups");
        let mut out = self.value(x).to_vec();
        for group in out.chunks_exact_mut(classes) {
            let max = group.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            // The exponentials first (a loop LLVM vectorises), then their sum in the same
            // order as before (a serial chain it must not reorder).
            for v in group.iter_mut() {
                *v = exp(*v - max);
            }
            let mut sum = 0.0;
            for v in group.iter() {
                sum += *v;
            }
            for v in group.iter_mut() {
                *v = (1.0 - unimix) * (*v / sum) + unimix / classes as f32;
            }
        }
        self.push(r, c, out, Op::Probs { x, classes, unimix }, &[x])
    }

    /// The value `hard`, the gradient of `probs` (straight-through samples).
    pub fn straight_through(&mut self, probs: Node, hard: Vec<f32>) -> Node {
        let (r, c) = self.shape(probs);
        assert_eq!(hard.len(), r * c, "straight_through shape");
        self.push(r, c, hard, Op::StraightThrough(probs), &[probs])
    }

    /// Per row `sum_j p_j (ln p_j - ln q_j)` -> `[rows, 1]`.
    pub fn kl(&mut self, p: Node, q: Node) -> Node {
        let (r, c) = self.shape(p);
        assert_eq!(self.shape(q), (r, c), "kl shapes");
        let (pv, qv) = (self.value(p), self.value(q));
        let out = (0..r)
            .map(|i| (i * c..(i + 1) * c).map(|j| pv[j] * (pv[j].ln() - qv[j].ln())).sum())
            .collect();
        self.push(r, 1, out, Op::Kl { p, q }, &[p, q])
    }

    /// Row sums -> `[rows, 1]`.
    pub fn sum_cols(&mut self, x: Node) -> Node {
        let (r, c) = self.shape(x);
        let v = self.value(x);
        let out = (0..r).map(|i| v[i * c..(i + 1) * c].iter().sum()).collect();
        self.push(r, 1, out, Op::SumCols(x), &[x])
    }

    /// The mean of every value -> `[1, 1]`.
    pub fn mean(&mut self, x: Node) -> Node {
        let v = self.value(x);
        let m = v.iter().sum::<f32>() / v.len() as f32;
        self.push(1, 1, vec![m], Op::Mean(x), &[x])
    }

    /// `mean(x * c)` with constants `c` -> `[1, 1]`.
    pub fn weighted_mean(&mut self, x: Node, c: Vec<f32>) -> Node {
        let v = self.value(x);
        assert_eq!(v.len(), c.len(), "weighted_mean length");
        let m = v.iter().zip(&c).map(|(a, b)| a * b).sum::<f32>() / v.len() as f32;
        self.push(1, 1, vec![m], Op::WeightedMean { x, c }, &[x])
    }

    /// `max(x, c)` (gradient where `x >= c`, as candle's `maximum`).
    pub fn at_least(&mut self, x: Node, c: f32) -> Node {
        self.map(x, |v| v.max(c), Op::AtLeast { x, c })
    }

    /// Per row `-sum_j target_j log_softmax(x)_j` -> `[rows, 1]`.
    pub fn softmax_xent(&mut self, x: Node, target: Vec<f32>) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(target.len(), r * c, "softmax_xent target");
        let v = self.value(x);
        let out = (0..r)
            .map(|i| {
                let row = &v[i * c..(i + 1) * c];
                let lse = log_sum_exp(row);
                -row.iter()
                    .zip(&target[i * c..(i + 1) * c])
                    .map(|(l, t)| t * (l - lse))
                    .sum::<f32>()
            })
            .collect();
        self.push(r, 1, out, Op::SoftmaxXent { x, target }, &[x])
    }

    /// Per row `sum_j (x_j - target_j)^2` -> `[rows, 1]`.
    pub fn sq_err(&mut self, x: Node, target: Vec<f32>) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(target.len(), r * c, "sq_err target");
        let v = self.value(x);
        let out = (0..r)
            .map(|i| (i * c..(i + 1) * c).map(|j| (v[j] - target[j]) * (v[j] - target[j])).sum())
            .collect();
        self.push(r, 1, out, Op::SqErr { x, target }, &[x])
    }

    /// Binary cross-entropy of logits `x` `[rows, 1]` against labels `y`.
    pub fn bce_logits(&mut self, x: Node, y: Vec<f32>) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(y.len(), r * c, "bce labels");
        let v = self.value(x);
        let out = v
            .iter()
            .zip(&y)
            .map(|(l, y)| l.max(0.0) + (1.0 + exp(-l.abs())).ln() - y * l)
            .collect();
        self.push(r, c, out, Op::BceLogits { x, y }, &[x])
    }

    /// `symexp(sum_j softmax(x)_j bins_j)` per row -> `[rows, 1]` (the two-hot heads'
    /// expected value).
    pub fn two_hot_mean(&mut self, x: Node, bins: Vec<f32>) -> Node {
        let (r, c) = self.shape(x);
        assert_eq!(bins.len(), c, "two_hot_mean bins");
        let v = self.value(x);
        let mut soft = vec![0f32; c];
        let out = (0..r)
            .map(|i| {
                let e = softmax_dot(&v[i * c..(i + 1) * c], &bins, &mut soft);
                e.signum() * e.abs().exp_m1()
            })
            .collect();
        self.push(r, 1, out, Op::TwoHotMean { x, bins }, &[x])
    }

    /// Per row the log density of `raw` under `N(mean, std^2)` (diagonal) -> `[rows, 1]`.
    pub fn gauss_logp(&mut self, mean: Node, std: Node, raw: Vec<f32>) -> Node {
        let (r, c) = self.shape(mean);
        assert!(self.shape(std) == (r, c) && raw.len() == r * c, "gauss_logp shapes");
        let (m, s) = (self.value(mean), self.value(std));
        let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        let out = (0..r)
            .map(|i| {
                (i * c..(i + 1) * c)
                    .map(|j| {
                        let z = (raw[j] - m[j]) / s[j];
                        -0.5 * z * z - s[j].ln() - half_log_2pi
                    })
                    .sum()
            })
            .collect();
        self.push(r, 1, out, Op::GaussLogp { mean, std, raw }, &[mean, std])
    }

    /// Gradients of the scalar `loss` for every trainable parameter (`None` where a
    /// parameter is frozen or does not reach the loss).
    pub fn backward(&self, loss: Node) -> Vec<Option<Vec<f32>>> {
        assert_eq!(self.shape(loss), (1, 1), "backward needs a scalar");
        let mut grads: Vec<Vec<f32>> = (0..self.nodes.len()).map(|_| Vec::new()).collect();
        let mut param_grads: Vec<Option<Vec<f32>>> = vec![None; self.params.len()];
        grads[loss.0] = vec![1.0];
        for id in (0..=loss.0).rev() {
            if !self.nodes[id].grad || grads[id].is_empty() {
                continue;
            }
            let dy = std::mem::take(&mut grads[id]);
            self.backward_node(id, &dy, &mut grads, &mut param_grads);
        }
        param_grads
    }

    fn needs(&self, n: Node) -> bool {
        self.nodes[n.0].grad
    }

    fn backward_node(
        &self,
        id: usize,
        dy: &[f32],
        grads: &mut [Vec<f32>],
        param_grads: &mut [Option<Vec<f32>>],
    ) {
        let e = &self.nodes[id];
        let (r, c) = (e.rows, e.cols);
        let n = r * c;
        // Slices of exactly `n` values, so that the elementwise loops below index without
        // bounds checks (LLVM sees `i < n`) and vectorise.
        let dy = &dy[..n];
        let y = &e.value;
        // Elementwise gradient into `x` (a macro, not a closure over `&dyn Fn`, so that the
        // loop is monomorphised and vectorised).
        macro_rules! unary {
            ($x:expr, $f:expr) => {{
                let x: Node = $x;
                if self.needs(x) {
                    add_into(&mut grads[x.0], r * c, $f);
                }
            }};
        }
        match &e.op {
            Op::Leaf => {}
            Op::Param(i) => {
                let g = param_grads[*i].get_or_insert_with(|| vec![0.0; dy.len()]);
                for (a, b) in g.iter_mut().zip(dy) {
                    *a += b;
                }
            }
            Op::MatMulT { x, w, col0 } => {
                let (_, k) = self.shape(*x);
                let (n, wc) = self.shape(*w);
                if self.needs(*x) {
                    let gx = &mut grads[x.0];
                    let acc = !gx.is_empty();
                    if !acc {
                        gx.resize(r * k, 0.0);
                    }
                    // dx = dy * w[:, col0..]
                    gemm_strided(
                        r,
                        k,
                        n,
                        gx,
                        k,
                        acc,
                        (dy, 0, n, 1),
                        (self.value(*w), *col0, wc, 1),
                        self.threads,
                    );
                }
                if self.needs(*w) {
                    let gw = &mut grads[w.0];
                    let acc = !gw.is_empty();
                    if !acc {
                        gw.resize(n * wc, 0.0);
                    }
                    // dw[:, col0..] += dy^T * x
                    let mut window = std::mem::take(gw);
                    let len = window.len();
                    gemm_strided(
                        n,
                        k,
                        r,
                        &mut window[*col0..len],
                        wc,
                        true,
                        (dy, 0, 1, n),
                        (self.value(*x), 0, k, 1),
                        self.threads,
                    );
                    grads[w.0] = window;
                }
            }
            Op::AddBias { x, b } => {
                if self.needs(*x) {
                    acc_map(&mut grads[x.0], dy, |d| d);
                }
                if self.needs(*b) {
                    let mut gb = vec![0f32; c];
                    for i in 0..r {
                        for j in 0..c {
                            gb[j] += dy[i * c + j];
                        }
                    }
                    add_into(&mut grads[b.0], c, |j| gb[j]);
                }
            }
            Op::Add(a, b) => {
                for p in [a, b] {
                    if self.needs(*p) {
                        acc_map(&mut grads[p.0], dy, |d| d);
                    }
                }
            }
            Op::Sub(a, b) => {
                if self.needs(*a) {
                    acc_map(&mut grads[a.0], dy, |d| d);
                }
                if self.needs(*b) {
                    acc_map(&mut grads[b.0], dy, |d| -d);
                }
            }
            Op::Mul(a, b) => {
                let (av, bv) = (&self.value(*a)[..n], &self.value(*b)[..n]);
                if self.needs(*a) {
                    acc_zip(&mut grads[a.0], dy, bv, |d, b| d * b);
                }
                if self.needs(*b) {
                    acc_zip(&mut grads[b.0], dy, av, |d, a| d * a);
                }
            }
            Op::Scale(x, a) => unary!(*x, |i| a * dy[i]),
            Op::MulConst { x, c: k } => {
                let k = &k[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, k, |d, k| d * k);
                }
            }
            Op::ScaleRows { x, s } => unary!(*x, |i| s[i / c] * dy[i]),
            Op::LayerNorm { x, g, b, inv } => {
                let (xv, gv) = (self.value(*x), self.value(*g));
                let mut dx = vec![0f32; r * c];
                let (mut dg, mut db) = (vec![0f32; c], vec![0f32; c]);
                let (mut xhat, mut dxhat) = (vec![0f32; c], vec![0f32; c]);
                for i in 0..r {
                    let row = &xv[i * c..(i + 1) * c];
                    let d = &dy[i * c..(i + 1) * c];
                    let mean = lane_sum(row) / c as f32;
                    let s = inv[i];
                    for j in 0..c {
                        xhat[j] = (row[j] - mean) * s;
                        dg[j] += d[j] * xhat[j];
                        db[j] += d[j];
                        dxhat[j] = d[j] * gv[j];
                    }
                    let m1 = lane_sum(&dxhat) / c as f32;
                    for j in 0..c {
                        xhat[j] *= dxhat[j];
                    }
                    let m2 = lane_sum(&xhat) / c as f32;
                    let o = &mut dx[i * c..(i + 1) * c];
                    for j in 0..c {
                        let xh = (row[j] - mean) * s;
                        o[j] = s * (dxhat[j] - m1 - xh * m2);
                    }
                }
                if self.needs(*x) {
                    acc_map(&mut grads[x.0], &dx, |v| v);
                }
                if self.needs(*g) {
                    add_into(&mut grads[g.0], c, |j| dg[j]);
                }
                if self.needs(*b) {
                    add_into(&mut grads[b.0], c, |j| db[j]);
                }
            }
            Op::Silu(x) => {
                let xv = &self.value(*x)[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, xv, |d, x| {
                        let s = sigmoid(x);
                        d * s * (1.0 + x * (1.0 - s))
                    });
                }
            }
            Op::Sigmoid(x) => {
                let y = &y[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, y, |d, y| d * y * (1.0 - y));
                }
            }
            Op::Tanh(x) => {
                let y = &y[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, y, |d, y| d * (1.0 - y * y));
                }
            }
            Op::Log(x) => {
                let xv = &self.value(*x)[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, xv, |d, x| d / x);
                }
            }
            Op::Clamp { x, lo, hi } => {
                let xv = &self.value(*x)[..n];
                let (lo, hi) = (*lo, *hi);
                if self.needs(*x) {
                    acc_zip(
                        &mut grads[x.0],
                        dy,
                        xv,
                        |d, x| if x >= lo && x <= hi { d } else { 0.0 },
                    );
                }
            }
            Op::StdHead(x) => {
                let y = &y[..n];
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, y, |d, y| {
                        let s = (y - 0.1) / 0.9;
                        d * 0.9 * s * (1.0 - s)
                    });
                }
            }
            Op::CatCols(parts) => {
                let mut off = 0;
                for p in parts {
                    let pc = self.shape(*p).1;
                    if self.needs(*p) {
                        add_into(&mut grads[p.0], r * pc, |i| dy[(i / pc) * c + off + i % pc]);
                    }
                    off += pc;
                }
            }
            Op::NarrowCols { x, start } => {
                if self.needs(*x) {
                    let xc = self.shape(*x).1;
                    let g = &mut grads[x.0];
                    if g.is_empty() {
                        g.resize(r * xc, 0.0);
                    }
                    for i in 0..r {
                        for j in 0..c {
                            g[i * xc + start + j] += dy[i * c + j];
                        }
                    }
                }
            }
            Op::CatRows(parts) => {
                let mut off = 0;
                for p in parts {
                    let n = self.value(*p).len();
                    if self.needs(*p) {
                        add_into(&mut grads[p.0], n, |i| dy[off + i]);
                    }
                    off += n;
                }
            }
            Op::NarrowRows { x, start } => {
                if self.needs(*x) {
                    let xr = self.shape(*x).0;
                    let g = &mut grads[x.0];
                    if g.is_empty() {
                        g.resize(xr * c, 0.0);
                    }
                    for (a, b) in g[start * c..(start + r) * c].iter_mut().zip(dy) {
                        *a += b;
                    }
                }
            }
            Op::GatherRows { x, rows } => {
                if self.needs(*x) {
                    let xr = self.shape(*x).0;
                    let g = &mut grads[x.0];
                    if g.is_empty() {
                        g.resize(xr * c, 0.0);
                    }
                    for (i, k) in rows.iter().enumerate() {
                        for (a, b) in g[k * c..(k + 1) * c].iter_mut().zip(&dy[i * c..(i + 1) * c])
                        {
                            *a += b;
                        }
                    }
                }
            }
            Op::Gru { g, h } => {
                let t = c;
                let (gv, hv) = (self.value(*g), self.value(*h));
                let mut dg = vec![0f32; r * 3 * t];
                let mut dh = vec![0f32; r * t];
                gru_backward(gv, hv, dy, &mut dg, &mut dh, t);
                if self.needs(*g) {
                    acc_map(&mut grads[g.0], &dg, |v| v);
                }
                if self.needs(*h) {
                    acc_map(&mut grads[h.0], &dh, |v| v);
                }
            }
            Op::Probs { x, classes, unimix } => {
                if self.needs(*x) {
                    let mut dx = vec![0f32; r * c];
                    for (k, (ys, ds)) in
                        y.chunks_exact(*classes).zip(dy.chunks_exact(*classes)).enumerate()
                    {
                        // y = (1 - u) s + u / C, so s = (y - u / C) / (1 - u).
                        let soft = |j: usize| (ys[j] - unimix / *classes as f32) / (1.0 - unimix);
                        let dot: f32 = (0..*classes).map(|j| ds[j] * soft(j)).sum();
                        for j in 0..*classes {
                            dx[k * classes + j] = (1.0 - unimix) * soft(j) * (ds[j] - dot);
                        }
                    }
                    add_into(&mut grads[x.0], r * c, |i| dx[i]);
                }
            }
            Op::StraightThrough(p) => {
                if self.needs(*p) {
                    acc_map(&mut grads[p.0], dy, |d| d);
                }
            }
            Op::Kl { p, q } => {
                let cols = self.shape(*p).1;
                let (pv, qv) = (self.value(*p), self.value(*q));
                if self.needs(*p) {
                    add_into(&mut grads[p.0], r * cols, |i| {
                        dy[i / cols] * (pv[i].ln() - qv[i].ln() + 1.0)
                    });
                }
                if self.needs(*q) {
                    add_into(&mut grads[q.0], r * cols, |i| -dy[i / cols] * pv[i] / qv[i]);
                }
            }
            Op::SumCols(x) => {
                let xc = self.shape(*x).1;
                if self.needs(*x) {
                    add_into(&mut grads[x.0], r * xc, |i| dy[i / xc]);
                }
            }
            Op::Mean(x) => {
                let n = self.value(*x).len();
                if self.needs(*x) {
                    add_into(&mut grads[x.0], n, |_| dy[0] / n as f32);
                }
            }
            Op::WeightedMean { x, c: k } => {
                let n = k.len();
                if self.needs(*x) {
                    add_into(&mut grads[x.0], n, |i| dy[0] * k[i] / n as f32);
                }
            }
            Op::AtLeast { x, c: k } => {
                let xv = &self.value(*x)[..n];
                let k = *k;
                if self.needs(*x) {
                    acc_zip(&mut grads[x.0], dy, xv, |d, x| if x >= k { d } else { 0.0 });
                }
            }
            Op::SoftmaxXent { x, target } => {
                let xc = self.shape(*x).1;
                if self.needs(*x) {
                    let v = self.value(*x);
                    let g = &mut grads[x.0];
                    let fresh = g.is_empty();
                    if fresh {
                        g.resize(r * xc, 0.0);
                    }
                    let rows = g.chunks_exact_mut(xc).zip(v.chunks_exact(xc));
                    for ((g, row), (t, d)) in rows.zip(target.chunks_exact(xc).zip(dy)) {
                        let lse = log_sum_exp(row);
                        let tsum = lane_sum(t);
                        for ((g, l), t) in g.iter_mut().zip(row).zip(t) {
                            *g += d * (exp(l - lse) * tsum - t);
                        }
                    }
                }
            }
            Op::SqErr { x, target } => {
                let xc = self.shape(*x).1;
                if self.needs(*x) {
                    let v = self.value(*x);
                    add_into(&mut grads[x.0], r * xc, |i| 2.0 * dy[i / xc] * (v[i] - target[i]));
                }
            }
            Op::BceLogits { x, y: labels } => {
                let (v, labels) = (&self.value(*x)[..n], &labels[..n]);
                if self.needs(*x) {
                    acc_zip3(&mut grads[x.0], dy, v, labels, |d, v, l| d * (sigmoid(v) - l));
                }
            }
            Op::TwoHotMean { x, bins } => {
                let xc = self.shape(*x).1;
                if self.needs(*x) {
                    let v = self.value(*x);
                    let mut dx = vec![0f32; r * xc];
                    let mut soft = vec![0f32; xc];
                    for i in 0..r {
                        let e = softmax_dot(&v[i * xc..(i + 1) * xc], bins, &mut soft);
                        let de = dy[i] * e.abs().exp();
                        for j in 0..xc {
                            dx[i * xc + j] = de * soft[j] * (bins[j] - e);
                        }
                    }
                    add_into(&mut grads[x.0], r * xc, |i| dx[i]);
                }
            }
            Op::GaussLogp { mean, std, raw } => {
                let cols = self.shape(*mean).1;
                let (m, s) = (self.value(*mean), self.value(*std));
                if self.needs(*mean) {
                    add_into(&mut grads[mean.0], r * cols, |i| {
                        dy[i / cols] * (raw[i] - m[i]) / (s[i] * s[i])
                    });
                }
                if self.needs(*std) {
                    add_into(&mut grads[std.0], r * cols, |i| {
                        let d = raw[i] - m[i];
                        dy[i / cols] * (d * d / (s[i] * s[i] * s[i]) - 1.0 / s[i])
                    });
                }
            }
        }
    }
}

fn log_sum_exp(row: &[f32]) -> f32 {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut acc = [0f32; 8];
    let chunks = row.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|v| exp(v - max)).sum();
    for c in chunks {
        for k in 0..8 {
            acc[k] += exp(c[k] - max);
        }
    }
    max + (acc.iter().sum::<f32>() + tail).ln()
}

/// The expectation over `bins` of the softmax of `row`; `soft` receives the softmax.
fn softmax_dot(row: &[f32], bins: &[f32], soft: &mut [f32]) -> f32 {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for (s, v) in soft.iter_mut().zip(row) {
        *s = exp(v - max);
    }
    let inv = 1.0 / lane_sum(soft);
    let mut e = [0f32; 8];
    let (chunks, bchunks) = (soft.chunks_exact_mut(8), bins.chunks_exact(8));
    let tail: f32 =
        chunks.into_remainder().iter().zip(bchunks.remainder()).map(|(s, b)| *s * b).sum();
    for (c, b) in soft.chunks_exact_mut(8).zip(bins.chunks_exact(8)) {
        for k in 0..8 {
            e[k] += c[k] * b[k];
        }
    }
    for s in soft.iter_mut() {
        *s *= inv;
    }
    (e.iter().sum::<f32>() + tail) * inv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_is_the_transpose_across_block_edges() {
        for (rows, cols) in [(1, 1), (3, 70), (37, 33), (64, 32), (65, 97)] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let t = transpose(&src, rows, cols);
            for i in 0..rows {
                for j in 0..cols {
                    assert_eq!(t[j * rows + i], src[i * cols + j], "{rows} x {cols} at {i}, {j}");
                }
            }
        }
    }

    /// A parameter weight in a product of few rows is read through the tape's transposed
    /// copy, any other node (and any product of many rows) in place: both give the same
    /// product bit for bit (gemm sums along `k` in the same
    /// order either way), with and without a column offset, at the recurrence's and the
    /// heads' row counts; and the gradients through both agree.
    #[test]
    fn products_read_a_transposed_parameter_as_the_weight_in_place() {
        let (n, wc) = (67, 90);
        let w: Vec<f32> = (0..n * wc).map(|i| ((i * 7919) % 1013) as f32 / 500.0 - 1.0).collect();
        let params = vec![Mat::new(n, wc, w.clone())];
        for (r, k, col0) in
            [(16, 90, 0), (16, 41, 49), (64, 90, 0), (65, 90, 0), (300, 90, 0), (5, 30, 17)]
        {
            let x: Vec<f32> =
                (0..r * k).map(|i| ((i * 104729) % 997) as f32 / 400.0 - 1.2).collect();
            let mut tape = Tape::new(&params, vec![true], 1);
            let xp = tape.leaf(r, k, x.clone());
            let wp = tape.param(0);
            let by_copy = tape.matmul_t(xp, wp, col0);
            // Only products of few rows go through the copy.
            assert_eq!(tape.transposed[0].is_some(), r <= TRANSPOSED_ROWS, "{r} rows");
            let xl = tape.leaf(r, k, x);
            let wl = tape.leaf(n, wc, w.clone());
            let in_place = tape.matmul_t(xl, wl, col0);
            assert_eq!(tape.value(by_copy), tape.value(in_place), "{r} x {k} at column {col0}");
            let sum = tape.sum_cols(by_copy);
            let loss = tape.weighted_mean(sum, vec![1.0; r]);
            let grads = tape.backward(loss);
            let g = grads[0].as_ref().expect("the weight's gradient");
            // d loss / d w[j, col0 + c] = mean over rows of x[i, c].
            for c in 0..k {
                let want: f32 = (0..r).map(|i| tape.value(xp)[i * k + c]).sum::<f32>() / r as f32;
                let got = g[col0 + c];
                assert!((got - want).abs() <= 1e-5 * want.abs().max(1.0), "{got} vs {want}");
            }
        }
    }

    /// Every op's gradient against central differences of the same tape, at small widths.
    #[test]
    fn ops_match_finite_differences() {
        ops_against_finite_differences(3, 4, 2, None, 1e-3);
    }

    /// The same at widths of 8 and more, so that the 8-lane loops and their remainders run
    /// (inner products of 11, rows of 18 and 54, groups of 9 classes in `probs`, 27-column
    /// heads), with the free-bits clip (`at_least`) active on some rows and not on others.
    /// Every row of every op's output reaches the loss (`gather_rows` takes them all, some
    /// twice).
    #[test]
    fn ops_match_finite_differences_at_lane_widths() {
        // A wider step: this loss sums more terms, and the f32 rounding of the loss over a
        // step of 1e-3 is a few percent of its smaller gradients (at 2e-3 some differences
        // round to exactly 0); at 8e-3 the worst relative error is about 0.017.
        ops_against_finite_differences(5, 11, 18, Some(()), 8e-3);
    }

    /// `r` rows, inner size `k`, GRU width `hd` (so `3 hd` gate columns). With `clip_mid`,
    /// the `at_least` threshold sits between the middle two KL values of the first pass
    /// (half the rows clipped); otherwise below all of them.
    #[allow(clippy::needless_range_loop)]
    fn ops_against_finite_differences(
        r: usize,
        k: usize,
        hd: usize,
        clip_mid: Option<()>,
        eps: f32,
    ) {
        let mut seed = 1u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let n = 3 * hd;
        // Classes per group of `probs` over the 3 hd concatenated columns: 9 at lane widths.
        let classes = if hd >= 8 { 9 } else { 3 };
        assert_eq!((3 * hd) % classes, 0);
        // Columns of the Gaussian and two-hot heads: half of the 3 hd concatenated columns.
        let c = 3 * hd / 2;
        let params = vec![
            Mat::new(r, k, (0..r * k).map(|_| rnd()).collect()),
            Mat::new(n, k + 2, (0..n * (k + 2)).map(|_| rnd()).collect()),
            Mat::new(n, 1, (0..n).map(|_| 1.0 + 0.3 * rnd()).collect()),
            Mat::new(n, 1, (0..n).map(|_| 0.3 * rnd()).collect()),
            Mat::new(r, hd, (0..r * hd).map(|_| rnd()).collect()),
        ];
        let noise: Vec<f32> = (0..r * c).map(|_| rnd()).collect();
        let target: Vec<f32> = (0..r * c).map(|_| rnd().abs()).collect();
        // Cross-entropy targets that sum to one per row (as two-hot targets do), and bins in
        // [-1, 1]: losses of order one, so that f32 central differences stay accurate.
        let xent_target: Vec<f32> = target
            .chunks(c)
            .flat_map(|row| {
                let s: f32 = row.iter().sum();
                row.iter().map(move |v| v / s)
            })
            .collect();
        let bins: Vec<f32> = (0..c).map(|j| 2.0 * j as f32 / (c - 1).max(1) as f32 - 1.0).collect();
        let mut threshold = -10.0f32;
        let kls = |params: &[Mat], threshold: f32| -> (f32, Vec<Option<Vec<f32>>>, Vec<f32>) {
            let mut t = Tape::new(params, vec![true; params.len()], 1);
            let (x, w, g, b, h) = (t.param(0), t.param(1), t.param(2), t.param(3), t.param(4));
            let y = t.matmul_t(x, w, 1);
            let y = t.layer_norm(y, g, b, 1e-3);
            let y = t.add_bias(y, b);
            let y2 = t.silu(y);
            let y3 = t.tanh(y);
            let y = t.mul(y2, y3);
            let gated = t.gru(y, h);
            let gated = t.cat_cols(&[gated, gated, h]);
            let p = t.probs(gated, classes, 0.01);
            let p = t.straight_through(p, t.value(p).to_vec());
            let q = t.sigmoid(gated);
            let q = t.probs(q, classes, 0.01);
            let k1 = t.kl(p, q);
            let kl_values = t.value(k1).to_vec();
            let k1 = t.at_least(k1, threshold);
            let m = t.narrow_cols(gated, 0, c);
            let s = t.narrow_cols(gated, c, c);
            let s = t.std_head(s);
            let lp = t.gauss_logp(m, s, noise.clone());
            let xe = t.softmax_xent(m, xent_target.clone());
            let th = t.two_hot_mean(s, bins.clone());
            let sq = t.sq_err(s, target.clone());
            let bce = t.bce_logits(th, (0..r).map(|i| (i % 2) as f32).collect());
            let cl = t.clamp(m, -0.3, 0.3);
            let cl = t.sum_cols(cl);
            let ls = t.log(s);
            let ls = t.sum_cols(ls);
            let rows = t.cat_rows(&[k1, lp, xe, th, sq, bce, cl, ls]);
            // Every row (8 r of them), three of them twice, in another order.
            let picks: Vec<usize> = (0..8 * r).rev().chain([1, 8 * r - 1, 1]).collect();
            let np = picks.len();
            let all = t.gather_rows(rows, &picks);
            let part = t.narrow_rows(rows, 2, 8 * r - 4);
            let sc = t.scale_rows(all, (0..np).map(|i| 0.5 + i as f32 * 0.1).collect());
            let sc = t.mul_const(sc, (0..np).map(|i| 1.0 - i as f32 * 0.03).collect());
            let d = t.sub(sc, all);
            let d = t.scale(d, 0.7);
            let a = t.add(d, all);
            let l1 = t.mean(a);
            let l2 = t.weighted_mean(part, (0..8 * r - 4).map(|i| i as f32 * 0.1).collect());
            let loss = t.add(l1, l2);
            (t.scalar(loss), t.backward(loss), kl_values)
        };
        if clip_mid.is_some() {
            let mut v = kls(&params, threshold).2;
            v.sort_by(f32::total_cmp);
            let mid = v.len() / 2;
            threshold = 0.5 * (v[mid - 1] + v[mid]);
            assert!(v[mid] - v[mid - 1] > 1e-2, "the KL values are far from the kink");
            assert!(v[0] < threshold && threshold < v[v.len() - 1], "some rows clip, some do not");
        }
        let f = |params: &[Mat]| {
            let (l, g, _) = kls(params, threshold);
            (l, g)
        };
        let (_, grads) = f(&params);
        let mut worst = 0f32;
        for p in 0..params.len() {
            let g = grads[p].as_ref().expect("every parameter reaches the loss");
            for i in 0..params[p].data.len() {
                let mut plus = params.clone();
                plus[p].data[i] += eps;
                let mut minus = params.clone();
                minus[p].data[i] -= eps;
                let fd = (f(&plus).0 - f(&minus).0) / (2.0 * eps);
                let err = (fd - g[i]).abs() / (1e-2 + fd.abs().max(g[i].abs()));
                worst = worst.max(err);
                assert!(err < 2e-2, "param {p}[{i}]: finite difference {fd}, tape {}", g[i]);
            }
        }
        eprintln!("worst relative error {worst}");
    }

    #[test]
    fn frozen_parameters_get_no_gradient() {
        let params = vec![Mat::new(2, 2, vec![1.0, 2.0, 3.0, 4.0]), Mat::new(2, 2, vec![0.5; 4])];
        let mut t = Tape::new(&params, vec![true, false], 1);
        let (x, w) = (t.param(0), t.param(1));
        let y = t.matmul_t(x, w, 0);
        let loss = t.mean(y);
        let g = t.backward(loss);
        assert!(g[0].is_some() && g[1].is_none());
    }
}
