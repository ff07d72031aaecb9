//! The compile-time model shapes the simulator can run, and dispatch from a blob's dims to
//! them. filter-core fixes every dimension at compile time, as a device build would; the
//! simulator carries one instantiation per task observation/action size, all with the
//! reference core (deter 128, 8 x 8 latents, hidden 96), and windows D in [`SUPPORTED_D`].

use crate::error::SimError;
use filter_core::{Dims, Input, ModelDims};

macro_rules! shapes {
    ($($name:ident: $obs:literal x $act:literal),* $(,)?) => {
        $(filter_core::model_dims! {
            /// A reference-core model with this observation and action size.
            pub struct $name { obs: $obs, act: $act, deter: filter_core::dims::reference::DETER, groups: filter_core::dims::reference::GROUPS, classes: filter_core::dims::reference::CLASSES, hidden: filter_core::dims::reference::HIDDEN }
        })*

        /// Calls `v` with the compile-time model matching `dims`.
        pub fn with_model<V: ModelVisitor>(dims: Dims, v: V) -> Result<V::Out, SimError> {
            if dims == LARGE_HALF_CHEETAH {
                return Ok(v.visit::<filter_core::LargeModel>());
            }
            if dims == LARGE_HALF_CHEETAH_POS {
                return Ok(v.visit::<LargePos8x6>());
            }
            if !filter_core::dims::reference::is_core(&dims) {
                return Err(unsupported(dims));
            }
            match (dims.obs, dims.act) {
                $(($obs, $act) => Ok(v.visit::<$name>()),)*
                _ => Err(unsupported(dims)),
            }
        }

        /// (obs, act) pairs with a compiled model.
        pub const SHAPES: &[(u32, u32)] = &[$(($obs, $act)),*];
    };
}

shapes! {
    Obs17Act6: 17 x 6,  // half-cheetah, walker2d
    Obs11Act3: 11 x 3,  // hopper
    Obs10Act2: 10 x 2,  // reacher
    Obs8Act2: 8 x 2,    // swimmer, reacher-pos
    Obs9Act1: 9 x 1,    // inverted-double-pendulum
    Obs8Act6: 8 x 6,    // half-cheetah-pos, walker2d-pos
    Obs5Act3: 5 x 3,    // hopper-pos
    Obs3Act2: 3 x 2,    // swimmer-pos
    Obs6Act1: 6 x 1,    // inverted-double-pendulum-pos
}

filter_core::model_dims! {
    /// The larger device model's core ([`filter_core::LargeModel`]) for 8 observations and 6
    /// actions: HalfCheetah with its velocities hidden (`half-cheetah-pos`; walker2d-pos), so
    /// that the hidden-velocities comparison runs at the size that ships (host-train
    /// `--model large` on those tasks). It took the place of a 256-hidden-unit model too large
    /// for the device (each compiled model costs the test build about 12 s on 2 cores).
    pub struct LargePos8x6 { obs: 8, act: 6, deter: 256, groups: 16, classes: 16, hidden: 192 }
}

/// The dims of [`filter_core::LargeModel`], the larger device model for int8 weights
/// (host-train `--model large`): a 256-unit GRU, 16 x 16 latents, 192 hidden units.
pub const LARGE_HALF_CHEETAH: Dims = Dims::of::<filter_core::LargeModel>();

/// The dims of [`LargePos8x6`].
pub const LARGE_HALF_CHEETAH_POS: Dims = Dims::of::<LargePos8x6>();

macro_rules! stack_shapes {
    ($($name:ident: $frame:literal x $act:literal, window $w:literal),* $(,)?) => {
        $(filter_core::model_dims! {
            /// A reference-core model on `window` stacked frames (`window * (frame + 1)`).
            pub struct $name { obs: $w * ($frame + 1), act: $act, deter: filter_core::dims::reference::DETER, groups: filter_core::dims::reference::GROUPS, classes: filter_core::dims::reference::CLASSES, hidden: filter_core::dims::reference::HIDDEN }
        })*

        /// Calls `v` with the compile-time stacked-input model for frames of `frame`
        /// values, `dims.act` actions and `window` slots.
        pub fn with_stack_model<V: StackVisitor>(
            dims: Dims,
            frame: u32,
            window: u32,
            v: V,
        ) -> Result<V::Out, SimError> {
            if dims == Dims::of::<LargeStack17x6W11>() && (frame, window) == (17, 11) {
                return Ok(v.visit::<LargeStack17x6W11, 11>());
            }
            if !filter_core::dims::reference::is_core(&dims)
                || dims.obs != window * (frame + 1)
            {
                return Err(unsupported_stack(dims, frame, window));
            }
            match (frame, dims.act, window) {
                $(($frame, $act, $w) => Ok(v.visit::<$name, $w>()),)*
                _ => Err(unsupported_stack(dims, frame, window)),
            }
        }

        /// (frame, act, window) triples with a compiled stacked-input model.
        pub const STACK_SHAPES: &[(u32, u32, u32)] = &[$(($frame, $act, $w)),*];
    };
}

// The `stack` baseline for the full-observation tasks at D = 5, 10, 20 (window D + 1).
stack_shapes! {
    Stack17x6W6: 17 x 6, window 6,
    Stack17x6W11: 17 x 6, window 11,
    Stack17x6W21: 17 x 6, window 21,
    Stack11x3W6: 11 x 3, window 6,
    Stack11x3W11: 11 x 3, window 11,
    Stack11x3W21: 11 x 3, window 21,
    Stack10x2W6: 10 x 2, window 6,
    Stack10x2W11: 10 x 2, window 11,
    Stack10x2W21: 10 x 2, window 21,
    Stack8x2W6: 8 x 2, window 6,
    Stack8x2W11: 8 x 2, window 11,
    Stack8x2W21: 8 x 2, window 21,
    Stack9x1W6: 9 x 1, window 6,
    Stack9x1W11: 9 x 1, window 11,
    Stack9x1W21: 9 x 1, window 21,
}

filter_core::model_dims! {
    /// The larger device model ([`filter_core::LargeModel`]'s core) on 11 stacked
    /// HalfCheetah frames: the `stack` baseline at D = 10 at the size that ships (host-train
    /// `--model large --method stack`).
    pub struct LargeStack17x6W11 { obs: 11 * (17 + 1), act: 6, deter: 256, groups: 16, classes: 16, hidden: 192 }
}

/// (frame, act, window) triples with a compiled stacked-input model of the larger core.
pub const LARGE_STACK_SHAPES: &[(u32, u32, u32)] = &[(17, 6, 11)];

fn unsupported_stack(d: Dims, frame: u32, window: u32) -> SimError {
    SimError::BlobMismatch(format!(
        "the stack agent is not compiled for frames of {frame} with {} actions at max delay {} (blob obs {}); it runs the full-observation tasks at --max-delay 5, 10 or 20 with the reference core: (frame, actions, window D + 1) in {:?}, and the larger core (deter 256, 16x16 latents, hidden 192) in {:?}",
        d.act,
        window.saturating_sub(1),
        d.obs,
        STACK_SHAPES,
        LARGE_STACK_SHAPES
    ))
}

/// Something generic over a stacked-input model type and its window.
pub trait StackVisitor {
    /// Result.
    type Out;
    /// Runs with model `M` over `W` stacked slots.
    fn visit<M: ModelDims, const W: usize>(self) -> Self::Out;
}

/// Windows (max delay D, ticks) with a compiled filter.
pub const SUPPORTED_D: &[u32] = &[0, 1, 2, 3, 5, 10, 15, 20, 30, 40];

fn unsupported(d: Dims) -> SimError {
    SimError::BlobMismatch(format!(
        "the blob's model (obs {}, act {}, deter {}, {}x{} latents, hidden {}) is not compiled into firmware-sim; it runs deter 128, 8x8, hidden 96 with (obs, act) in {:?}, and deter 256, 16x16 with hidden 192 or 256 with (17, 6)",
        d.obs, d.act, d.deter, d.groups, d.classes, d.hidden, SHAPES
    ))
}

/// Something generic over the model type.
pub trait ModelVisitor {
    /// Result.
    type Out;
    /// Runs with model `M`.
    fn visit<M: ModelDims>(self) -> Self::Out;
}

/// Something generic over the model type and the window D.
pub trait WindowVisitor {
    /// Result.
    type Out;
    /// Runs with model `M` and window `D`.
    fn visit<M: ModelDims, const D: usize>(self) -> Self::Out;
}

/// Calls `v` with window `d` (one of [`SUPPORTED_D`]).
pub fn with_window<M: ModelDims, V: WindowVisitor>(d: u32, v: V) -> Result<V::Out, SimError> {
    Ok(match d {
        0 => v.visit::<M, 0>(),
        1 => v.visit::<M, 1>(),
        2 => v.visit::<M, 2>(),
        3 => v.visit::<M, 3>(),
        5 => v.visit::<M, 5>(),
        10 => v.visit::<M, 10>(),
        15 => v.visit::<M, 15>(),
        20 => v.visit::<M, 20>(),
        30 => v.visit::<M, 30>(),
        40 => v.visit::<M, 40>(),
        _ => {
            return Err(SimError::BadOption(format!(
                "max delay {d} is not compiled in; use one of {SUPPORTED_D:?}"
            )));
        }
    })
}

/// The deterministic random-weight blob the simulator uses when no model is given (labelled
/// `random_init` in its provenance), for a task's observation and action sizes.
pub fn default_blob(obs: usize, act: usize) -> Vec<u8> {
    default_blob_for(obs, act, Input::Frames)
}

/// [`default_blob`] for a stacked input of `window` slots of `frame` values (the `stack`
/// agent without a trained model).
pub fn default_stack_blob(frame: usize, act: usize, window: u32) -> Vec<u8> {
    let obs = window as usize * (frame + 1);
    default_blob_for(obs, act, Input::Stack { window })
}

/// Runs a filter-core blob writer (which writes into a slice and reports the size it needs
/// when the slice is too small) twice, first on an empty slice to size the buffer, and
/// returns the blob.
pub fn write_to_vec(
    write: impl Fn(&mut [u8]) -> Result<usize, filter_core::writer::WriteError>,
) -> Result<Vec<u8>, filter_core::writer::WriteError> {
    let needed = match write(&mut []) {
        Err(filter_core::writer::WriteError::BufferTooSmall { needed }) => needed,
        Err(e) => return Err(e),
        Ok(n) => n,
    };
    let mut out = vec![0u8; needed];
    let n = write(&mut out)?;
    out.truncate(n);
    Ok(out)
}

fn default_blob_for(obs: usize, act: usize, input: Input) -> Vec<u8> {
    let dims = filter_core::dims::reference::dims(obs as u32, act as u32);
    let write = |buf: &mut [u8]| {
        filter_core::writer::write_random_blob_with_input(
            buf,
            dims,
            input,
            0,
            true,
            "firmware-sim-default",
        )
    };
    // Sized by the writer itself, so any observation size gets its blob.
    write_to_vec(write).unwrap_or_default()
}

/// The trained HalfCheetah model shipped in `models/`: the larger device model
/// ([`filter_core::LargeModel`]) with int8 weight matrices, as it would be flashed (see
/// `models/README.md` for the commands, seed and commit that made it, and for the reference
/// model's blob it replaced).
pub const SHIPPED_HALF_CHEETAH: &[u8] =
    include_bytes!("../../models/half-cheetah-da-uniform-0-10.large-int8.blob");

/// The shipped trained model for a task, if there is one (HalfCheetah with velocities).
pub fn shipped_blob(task: crate::plant::Task) -> Option<&'static [u8]> {
    (task.family == crate::plant::Family::HalfCheetah && !task.pos_only)
        .then_some(SHIPPED_HALF_CHEETAH)
}

/// Largest blob file read (a device blob is about 1 MB; filter-core's format allows 4 GiB,
/// but nothing that large fits a microcontroller).
pub const MAX_BLOB_BYTES: u64 = 64 << 20;

/// Reads a blob file, refusing anything over [`MAX_BLOB_BYTES`] before reading it whole (a
/// device or pipe such as /dev/zero included). Both CLIs read blobs through this.
pub fn read_blob_file(path: &std::path::Path) -> Result<Vec<u8>, SimError> {
    use std::io::Read;
    let io = |e| SimError::Io(path.to_path_buf(), e);
    let file = crate::inputs::open(path)?;
    let too_big = || {
        SimError::BadFile(format!(
            "{}: larger than {} MiB, not a weight blob",
            path.display(),
            MAX_BLOB_BYTES >> 20
        ))
    };
    if file.metadata().map_err(io)?.len() > MAX_BLOB_BYTES {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    file.take(MAX_BLOB_BYTES + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > MAX_BLOB_BYTES {
        return Err(too_big());
    }
    Ok(bytes)
}

/// Refuses a trained blob whose provenance names another task than `task` (same sizes, other
/// dynamics), or no task firmware-sim knows (`none`, or a name that does not parse), unless
/// `force`; random-weight blobs run anywhere. Task names compare as tasks, so a blob trained
/// with `--task HalfCheetah-v5` is a `half-cheetah` blob.
pub fn check_blob_task(
    w: &filter_core::Weights<'_>,
    task: crate::plant::Task,
    force: bool,
) -> Result<(), SimError> {
    if w.provenance.random_init || force {
        return Ok(());
    }
    let trained = w.provenance.task;
    match crate::plant::Task::parse(trained) {
        Ok(t) if t == task => Ok(()),
        Ok(_) => Err(SimError::BlobMismatch(format!(
            "the blob was trained on {trained}, this run is {} (same sizes, other dynamics); pass --force to run it anyway",
            task.name()
        ))),
        Err(_) => Err(SimError::BlobMismatch(format!(
            "the blob's provenance names no task firmware-sim knows (`{trained}`), this run is {}; pass --force to run it anyway",
            task.name()
        ))),
    }
}

/// Refuses a blob whose model's frame and action sizes are not the plant's.
pub fn check_blob_fits(
    w: &filter_core::Weights<'_>,
    plant: &crate::plant::Plant,
    task: crate::plant::Task,
) -> Result<(), SimError> {
    let frame = w.input.frame_len(w.dims.obs).unwrap_or(0);
    if frame as usize != plant.obs_dim() || w.dims.act as usize != plant.act_dim() {
        return Err(SimError::BlobMismatch(format!(
            "the blob's model takes {} observations{} and {} actions; {} has {} and {} (train or pick a blob for this task)",
            frame,
            if w.input == Input::Frames { "" } else { " per stacked frame" },
            w.dims.act,
            task.name(),
            plant.obs_dim(),
            plant.act_dim()
        )));
    }
    Ok(())
}
