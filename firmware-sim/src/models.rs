//! The compile-time model shapes the simulator can run, and dispatch from a blob's dims to
//! them. filter-core fixes every dimension at compile time, as a device build would; the
//! simulator carries one instantiation per task observation/action size, all with the
//! reference core (deter 128, 8 x 8 latents, hidden 96), and windows D in [`SUPPORTED_D`].

use crate::error::SimError;
use filter_core::{Dims, ModelDims};

macro_rules! shapes {
    ($($name:ident: $obs:literal x $act:literal),* $(,)?) => {
        $(filter_core::model_dims! {
            /// A reference-core model with this observation and action size.
            pub struct $name { obs: $obs, act: $act, deter: 128, groups: 8, classes: 8, hidden: 96 }
        })*

        /// Calls `v` with the compile-time model matching `dims`.
        pub fn with_model<V: ModelVisitor>(dims: Dims, v: V) -> Result<V::Out, SimError> {
            if (dims.deter, dims.groups, dims.classes, dims.hidden) != (128, 8, 8, 96) {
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

/// Windows (max delay D, ticks) with a compiled filter.
pub const SUPPORTED_D: &[u32] = &[0, 1, 2, 3, 5, 10, 15, 20, 30, 40];

fn unsupported(d: Dims) -> SimError {
    SimError::BlobMismatch(format!(
        "the blob's model (obs {}, act {}, deter {}, {}x{} latents, hidden {}) is not compiled into firmware-sim; it runs deter 128, 8x8, hidden 96 with (obs, act) in {:?}",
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
            return Err(SimError::BadInput(format!(
                "max delay {d} is not compiled in; use one of {SUPPORTED_D:?}"
            )));
        }
    })
}

/// The deterministic random-weight blob the simulator uses when no model is given (labelled
/// `random_init` in its provenance), for a task's observation and action sizes.
pub fn default_blob(obs: usize, act: usize) -> Vec<u8> {
    let dims =
        Dims { obs: obs as u32, act: act as u32, deter: 128, groups: 8, classes: 8, hidden: 96 };
    let mut buf = vec![0u8; 1 << 20];
    let n = filter_core::blob::write_random_blob(&mut buf, dims, 0, true, "firmware-sim-default")
        .expect("a reference-core blob fits in 1 MiB");
    buf.truncate(n);
    buf
}

/// The trained HalfCheetah model shipped in `models/` (see `models/README.md` for the command,
/// seed and commit that made it).
pub const SHIPPED_HALF_CHEETAH: &[u8] =
    include_bytes!("../../models/half-cheetah-da-uniform-0-10.blob");

/// The shipped trained model for a task, if there is one (HalfCheetah with velocities).
pub fn shipped_blob(task: crate::plant::Task) -> Option<&'static [u8]> {
    (task.family == crate::plant::Family::HalfCheetah && !task.pos_only)
        .then_some(SHIPPED_HALF_CHEETAH)
}
