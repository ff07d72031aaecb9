//! A scripted, seeded delay scenario with a checksum of every belief and action.
//!
//! The same code runs on the host and on the Cortex-M firmware under QEMU; equal checksums
//! show that the device computes bit-identical beliefs. The script is stateless per tick:
//! each frame's delay, loss, duplication and values are hashes of (seed, tick), so no queue
//! of pending frames is needed. It exercises every filter path: delays `0..=D`, frames
//! 1-2 ticks past the window (refused as too late), lost frames, duplicates, a frame from
//! the future, NaN frames, random arrival order, and a bus-off burst with no frames at all.

pub use crate::tensor::{KernelCheck, KernelMismatch, int8_kernel_check};
pub use node::{NODE_SCRIPT_SEED, NODE_SCRIPT_TICKS, NodeRunSummary, run_node_script};

mod node;

use crate::crc32::Crc32;
use crate::dims::{ModelDims, Vector};
use crate::filter::{Counters, DelayFilter, FilterConfig, FrameError, Receipt};
use crate::model::{ActionMode, Model};
use crate::rng::{Stream, hash, normal};

/// Largest window the script supports (it lists candidate frames in a fixed array).
pub const MAX_SCRIPT_D: usize = 48;

/// Seed of the random-weight blob the QEMU firmware embeds (the host test rebuilds it).
pub const FIRMWARE_BLOB_SEED: u64 = 2026;
/// Writes the blob the QEMU firmware embeds (deterministic random weights for
/// [`RefModel`](crate::RefModel), labelled `random_init`); returns its length.
pub fn write_firmware_blob(out: &mut [u8]) -> Result<usize, crate::writer::WriteError> {
    firmware_blob(out, crate::Dims::of::<crate::RefModel>(), crate::blob::Encoding::F32)
}

/// The same weights as [`write_firmware_blob`] with int8 matrices (format version 5): the
/// firmware runs the scripted scenario on both.
pub fn write_firmware_blob_int8(out: &mut [u8]) -> Result<usize, crate::writer::WriteError> {
    firmware_blob(out, crate::Dims::of::<crate::RefModel>(), crate::blob::Encoding::Int8Rows)
}

/// The shipped HalfCheetah blob of [`LargeModel`](crate::LargeModel) (int8, trained by
/// host-train, with its decoder), relative to the workspace root: the `large` firmware build
/// flashes its device tensors ([`write_large_firmware_blob`]).
pub const SHIPPED_LARGE_BLOB: &str = "models/half-cheetah-da-uniform-0-10.large-int8.blob";

/// Why the shipped blob cannot become the large firmware's blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum FirmwareBlobError {
    /// The shipped blob does not load.
    Load(crate::LoadError),
    /// It is not a [`LargeModel`](crate::LargeModel) blob with int8 matrices.
    NotLargeInt8,
    /// The device blob does not fit `out`, or cannot be written.
    Write(crate::writer::WriteError),
    /// The written blob does not load (a writer bug).
    Refused(crate::LoadError),
    /// Re-writing changed a device tensor's values (this index in the tensor table).
    TensorChanged(usize),
}

impl core::fmt::Display for FirmwareBlobError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Load(e) => write!(f, "the shipped blob does not load: {e}"),
            Self::NotLargeInt8 => f.write_str("the shipped blob is not the larger model as int8"),
            Self::Write(e) => write!(f, "cannot write the firmware blob: {e}"),
            Self::Refused(e) => write!(f, "the written firmware blob is refused: {e}"),
            Self::TensorChanged(i) => write!(f, "re-writing changed device tensor {i}"),
        }
    }
}

impl core::error::Error for FirmwareBlobError {}

/// Writes the `large` firmware's blob into `out` and returns its length: the trained
/// `shipped` blob ([`SHIPPED_LARGE_BLOB`]) as it would be flashed, its decoder left out (the
/// device never runs it; 105 KB), every device tensor bit-equal to `shipped`'s (checked).
pub fn write_large_firmware_blob(
    shipped: &[u8],
    out: &mut [u8],
) -> Result<usize, FirmwareBlobError> {
    let weights = crate::Weights::parse(shipped).map_err(FirmwareBlobError::Load)?;
    let int8 = crate::blob::Encoding::Int8Rows;
    if weights.dims != crate::Dims::of::<crate::LargeModel>() || weights.encoding != int8 {
        return Err(FirmwareBlobError::NotLargeInt8);
    }
    let n = crate::writer::write_reencoded(out, &weights, int8, false)
        .map_err(FirmwareBlobError::Write)?;
    let written =
        crate::Weights::parse(out.get(..n).unwrap_or(&[])).map_err(FirmwareBlobError::Refused)?;
    match weights.first_changed_device_tensor(&written) {
        Some(i) => Err(FirmwareBlobError::TensorChanged(i)),
        None => Ok(n),
    }
}

/// A firmware blob: random weights of `dims` from [`FIRMWARE_BLOB_SEED`], frame input, no
/// decoder, matrices stored as `weights`.
fn firmware_blob(
    out: &mut [u8],
    dims: crate::Dims,
    weights: crate::blob::Encoding,
) -> Result<usize, crate::writer::WriteError> {
    let input = crate::Input::Frames;
    crate::writer::write_random_blob_as(
        out,
        dims,
        input,
        FIRMWARE_BLOB_SEED,
        false,
        "qemu-firmware",
        weights,
    )
}

/// Seed of the firmware's scripted run.
pub const FIRMWARE_RUN_SEED: u64 = 7;
/// Ticks of the firmware's checksum run.
pub const FIRMWARE_TICKS: u64 = 300;

/// Which delays the run's frames see.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// Everything: delays `0..=D+2`, 8% lost, 10% duplicated, future and NaN frames,
    /// shuffled order, bus-off bursts (the checksum run).
    Scripted,
    /// Every frame on time.
    ZeroDelay,
    /// Delays i.i.d. uniform on `0..=D`, nothing lost.
    Uniform,
    /// Every frame exactly `D` ticks late: the most recomputation per tick.
    WorstCase,
}

impl Pattern {
    /// Short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Pattern::Scripted => "scripted",
            Pattern::ZeroDelay => "zero-delay",
            Pattern::Uniform => "uniform",
            Pattern::WorstCase => "worst-case",
        }
    }
}

/// Bus-off bursts: no frame is delivered during ticks `[40, 52)` of every 100.
pub fn in_burst(tick: u64) -> bool {
    (40..52).contains(&(tick % 100))
}

/// The scripted observation emitted at `tick` (element `i`): smooth signals plus noise.
pub fn script_obs<M: ModelDims>(seed: u64, tick: u64) -> M::Obs {
    let mut o = M::Obs::ZERO;
    for (i, v) in o.as_mut_slice().iter_mut().enumerate() {
        let phase = 0.07 * tick as f32 * (1.0 + i as f32 * 0.3) + i as f32;
        *v = libm::sinf(phase) * (1.0 + i as f32 * 0.5)
            + 0.05 * normal(seed, Stream::User, tick, 1, i as u32);
    }
    o
}

/// Delivery tick of the frame emitted at `tau`, or `None` if it is never sent.
/// Delays are uniform on `0..=D+2`: the top two values arrive past the window.
pub fn script_arrival(seed: u64, tau: u64, d: usize) -> Option<u64> {
    let h = hash(seed, Stream::User, tau, 2, 0);
    if h % 100 < 8 {
        return None; // lost on the bus
    }
    Some(tau + (h >> 8) % (d as u64 + 3))
}

/// Whether the frame emitted at `tau` is sent a second time, one tick after the first.
pub fn script_duplicated(seed: u64, tau: u64) -> bool {
    hash(seed, Stream::User, tau, 3, 0) % 100 < 10
}

/// One tick's frames as the scenario delivers them: (emission tick, values), in arrival
/// order (at most the window plus the late, future and NaN extras).
pub struct TickFrames<M: ModelDims> {
    frames: heapless::Vec<(u64, M::Obs), { MAX_SCRIPT_D + 6 }>,
}

/// One tick's outcome.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickReport {
    /// Frames handed to the filter this tick (including refused ones).
    pub frames: u32,
    /// Model steps evaluated this tick.
    pub steps: u32,
    /// Of those, posterior steps.
    pub posterior_steps: u32,
    /// The filter's catch-up lag when the belief was read ([`crate::Health::lag`]).
    pub lag: u64,
}

/// A scripted run of the filter and actor.
pub struct ScriptedRun<'m, M: ModelDims, const D: usize, const K: usize> {
    model: &'m Model<'m, M>,
    filter: DelayFilter<'m, M, D, K>,
    seed: u64,
    pattern: Pattern,
    crc: Crc32,
}

impl<'m, M: ModelDims, const D: usize, const K: usize> ScriptedRun<'m, M, D, K> {
    /// A run of `pattern` with the filter configured by `config` (its seed also seeds the
    /// script).
    pub fn new(model: &'m Model<'m, M>, config: FilterConfig, pattern: Pattern) -> Self {
        const { assert!(D <= MAX_SCRIPT_D, "script supports D <= 48") };
        ScriptedRun {
            model,
            filter: DelayFilter::new(model, config),
            seed: config.seed,
            pattern,
            crc: Crc32::new(),
        }
    }

    fn arrival(&self, tau: u64) -> Option<u64> {
        match self.pattern {
            Pattern::Scripted => script_arrival(self.seed, tau, D),
            Pattern::ZeroDelay => Some(tau),
            Pattern::Uniform => {
                Some(tau + (hash(self.seed, Stream::User, tau, 5, 0) >> 8) % (D as u64 + 1))
            }
            Pattern::WorstCase => Some(tau + D as u64),
        }
    }

    /// The filter (for inspection).
    pub fn filter(&self) -> &DelayFilter<'m, M, D, K> {
        &self.filter
    }

    fn deliver(&mut self, tau: u64, obs: &[f32]) {
        let code: u8 = match self.filter.receive(tau, obs) {
            Ok(Receipt::Accepted) => 1,
            Ok(Receipt::Duplicate) => 2,
            Err(FrameError::TooLate { .. }) => 3,
            Err(FrameError::Future { .. }) => 4,
            Err(FrameError::NonFinite { .. }) => 5,
            Err(_) => 6,
        };
        self.crc.update(&[code]);
    }

    /// Runs one tick: deliver this tick's frames, compute the belief, act, advance.
    pub fn step(&mut self) -> TickReport {
        let frames = self.frames();
        self.run_tick(&frames)
    }

    /// The frames handed in during the current tick, in arrival order, with their values
    /// (the scenario's work, kept apart so a benchmark can time the filter alone).
    pub fn frames(&self) -> TickFrames<M> {
        let t = self.filter.now();
        let mut ticks: heapless::Vec<u64, { MAX_SCRIPT_D + 4 }> = heapless::Vec::new();
        let scripted = self.pattern == Pattern::Scripted;
        if !(scripted && in_burst(t)) {
            for tau in t.saturating_sub(D as u64 + 3)..=t {
                let Some(at) = self.arrival(tau) else {
                    continue;
                };
                let dup = scripted && script_duplicated(self.seed, tau) && at + 1 == t;
                if at == t || dup {
                    let _ = ticks.push(tau);
                }
            }
        }
        // Arrival order: rotate the list by a per-tick hash, sometimes reversed.
        let h = hash(self.seed, Stream::User, t, 4, 0);
        if !ticks.is_empty() {
            let n = ticks.len();
            ticks.rotate_left((h % n as u64) as usize);
            if h & (1 << 20) != 0 {
                ticks.reverse();
            }
        }
        let mut out = TickFrames { frames: heapless::Vec::new() };
        for tau in ticks.iter().copied() {
            let _ = out.frames.push((tau, script_obs::<M>(self.seed, tau)));
        }
        if scripted && h % 50 == 7 {
            // A frame stamped one tick in the future, then a NaN frame for this tick.
            let _ = out.frames.push((t + 1, script_obs::<M>(self.seed, t + 1)));
            let mut bad = script_obs::<M>(self.seed, t);
            if let Some(v) = bad.as_mut_slice().first_mut() {
                *v = f32::NAN;
            }
            let _ = out.frames.push((t, bad));
        }
        out
    }

    /// The filter's part of a tick: hand in `frames` (from [`frames`](Self::frames)),
    /// compute the belief, act, advance.
    pub fn run_tick(&mut self, frames: &TickFrames<M>) -> TickReport {
        let t = self.filter.now();
        let before = self.filter.counters();
        let mut report = TickReport { frames: frames.frames.len() as u32, ..TickReport::default() };
        for (tau, obs) in frames.frames.iter() {
            self.deliver(*tau, obs.as_slice());
        }
        let feat = self.filter.features();
        report.lag = self.filter.health().lag;
        let action = self.model.act(&feat, ActionMode::Sample { seed: self.seed }, t);
        self.crc.update_f32(feat.as_slice());
        self.crc.update_f32(action.as_slice());
        let _ = self.filter.advance(action.as_slice());
        let after = self.filter.counters();
        report.steps = after.ticks_recomputed.saturating_sub(before.ticks_recomputed);
        report.posterior_steps = after.posterior_steps.saturating_sub(before.posterior_steps);
        report
    }

    /// The checksum of everything so far (beliefs, actions, receipts, counters).
    pub fn checksum(&self) -> u32 {
        let mut crc = self.crc;
        let c: Counters = self.filter.counters();
        for v in [
            c.received,
            c.duplicate,
            c.rejected_late,
            c.rejected_future,
            c.rejected_non_finite,
            c.lost,
            c.ticks_recomputed,
            c.posterior_steps,
        ] {
            crc.update(&v.to_le_bytes());
        }
        crc.finish()
    }
}
