//! Compile-time model dimensions.
//!
//! Stable Rust cannot size an array by an expression of a generic parameter
//! (`[f32; M::DETER * 3]`), so every buffer the model needs is named as an associated array
//! type, and [`model_dims!`](crate::model_dims) derives them all from six numbers. The
//! derived sizes are checked again at compile time by [`check_dims`] whenever a model or a
//! filter is built, so a hand-written [`ModelDims`] impl with inconsistent types fails to
//! compile instead of misbehaving.

/// A fixed-size `f32` vector: implemented for `[f32; N]`.
pub trait Vector: Copy + core::fmt::Debug + PartialEq + Send + Sync + 'static {
    /// Number of elements.
    const LEN: usize;
    /// The all-zero vector.
    const ZERO: Self;
    /// The elements.
    fn as_slice(&self) -> &[f32];
    /// The elements, mutably.
    fn as_mut_slice(&mut self) -> &mut [f32];
}

impl<const N: usize> Vector for [f32; N] {
    const LEN: usize = N;
    const ZERO: Self = [0.0; N];
    fn as_slice(&self) -> &[f32] {
        self
    }
    fn as_mut_slice(&mut self) -> &mut [f32] {
        self
    }
}

/// The dimensions of one RSSM + actor, as associated buffer types.
///
/// Use [`model_dims!`](crate::model_dims) to define one; see [`check_dims`] for the rules.
pub trait ModelDims: Send + Sync + 'static {
    /// Observation vector, `OBS` elements.
    type Obs: Vector;
    /// Action vector, `ACT` elements.
    type Act: Vector;
    /// Deterministic (GRU) state, `DETER` elements.
    type Deter: Vector;
    /// Stochastic state, `GROUPS * CLASSES` elements (one-hot or probabilities per group).
    type Stoch: Vector;
    /// Hidden layer width, `HIDDEN` elements (also the encoder's embedding size).
    type Hidden: Vector;
    /// GRU gate pre-activations, `3 * DETER` elements.
    type Gates: Vector;
    /// Belief features `[deter, stoch]`, `DETER + GROUPS * CLASSES` elements.
    type Feat: Vector;
    /// Actor head output `[mean, std]` before squashing, `2 * ACT` elements.
    type ActorOut: Vector;
    /// Number of categorical groups `S`.
    const GROUPS: usize;
    /// Number of classes per group `C`.
    const CLASSES: usize;
}

/// The six numbers that define a model; also what the blob header stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Dims {
    /// Observation size.
    pub obs: u32,
    /// Action size.
    pub act: u32,
    /// Deterministic state size.
    pub deter: u32,
    /// Categorical groups.
    pub groups: u32,
    /// Classes per group.
    pub classes: u32,
    /// Hidden width.
    pub hidden: u32,
}

impl Dims {
    /// The dimensions of a compile-time model.
    pub const fn of<M: ModelDims>() -> Self {
        Dims {
            obs: <M::Obs as Vector>::LEN as u32,
            act: <M::Act as Vector>::LEN as u32,
            deter: <M::Deter as Vector>::LEN as u32,
            groups: M::GROUPS as u32,
            classes: M::CLASSES as u32,
            hidden: <M::Hidden as Vector>::LEN as u32,
        }
    }

    /// Stochastic state size `groups * classes`.
    pub const fn stoch(&self) -> u32 {
        // Saturating: a corrupt header's dims must not overflow (the parser refuses them).
        self.groups.saturating_mul(self.classes)
    }

    /// Belief feature size `deter + groups * classes`.
    pub const fn feat(&self) -> u32 {
        self.deter.saturating_add(self.stoch())
    }
}

/// Compile-time consistency check of a [`ModelDims`] impl; panics (at compile time when used
/// in a `const` block) if the associated types disagree.
pub const fn check_dims<M: ModelDims>() {
    let obs = <M::Obs as Vector>::LEN;
    let act = <M::Act as Vector>::LEN;
    let deter = <M::Deter as Vector>::LEN;
    let stoch = <M::Stoch as Vector>::LEN;
    let hidden = <M::Hidden as Vector>::LEN;
    assert!(obs > 0 && act > 0 && deter > 0 && hidden > 0, "dims must be non-zero");
    assert!(M::GROUPS > 0 && M::CLASSES > 1, "need >= 1 group of >= 2 classes");
    assert!(stoch == M::GROUPS * M::CLASSES, "Stoch must have GROUPS * CLASSES elements");
    assert!(<M::Gates as Vector>::LEN == 3 * deter, "Gates must have 3 * DETER elements");
    assert!(<M::Feat as Vector>::LEN == deter + stoch, "Feat must have DETER + STOCH elements");
    assert!(<M::ActorOut as Vector>::LEN == 2 * act, "ActorOut must have 2 * ACT elements");
    // Tensor sizes are stored as u32 in the blob.
    assert!(3 * deter * (hidden + deter) < u32::MAX as usize / 4, "model too large");
}

/// Defines a model type from its six dimensions.
///
/// ```
/// filter_core::model_dims! {
///     /// A tiny model.
///     pub struct Tiny { obs: 3, act: 1, deter: 8, groups: 2, classes: 4, hidden: 8 }
/// }
/// use filter_core::{Dims, ModelDims};
/// assert_eq!(Dims::of::<Tiny>().feat(), 8 + 2 * 4);
/// ```
#[macro_export]
macro_rules! model_dims {
    ($(#[$meta:meta])* $vis:vis struct $name:ident {
        obs: $obs:expr, act: $act:expr, deter: $deter:expr,
        groups: $groups:expr, classes: $classes:expr, hidden: $hidden:expr $(,)?
    }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        $vis struct $name;
        impl $crate::dims::ModelDims for $name {
            type Obs = [f32; $obs];
            type Act = [f32; $act];
            type Deter = [f32; $deter];
            type Stoch = [f32; $groups * $classes];
            type Hidden = [f32; $hidden];
            type Gates = [f32; 3 * $deter];
            type Feat = [f32; $deter + $groups * $classes];
            type ActorOut = [f32; 2 * $act];
            const GROUPS: usize = $groups;
            const CLASSES: usize = $classes;
        }
    };
}

/// The reference core's dimensions (everything but the task's observation and action
/// sizes): the one place the numbers 128, 8, 8 and 96 are written. Every crate that builds
/// a reference-core model type or checks a blob against the reference core uses these.
pub mod reference {
    use super::Dims;
    /// GRU units.
    pub const DETER: usize = 128;
    /// Categorical groups.
    pub const GROUPS: usize = 8;
    /// Classes per group.
    pub const CLASSES: usize = 8;
    /// Hidden units of every MLP layer.
    pub const HIDDEN: usize = 96;

    /// The reference core for a task with `obs` observations and `act` actions.
    pub const fn dims(obs: u32, act: u32) -> Dims {
        Dims {
            obs,
            act,
            deter: DETER as u32,
            groups: GROUPS as u32,
            classes: CLASSES as u32,
            hidden: HIDDEN as u32,
        }
    }

    /// Whether `d` has the reference core (any observation and action sizes).
    pub const fn is_core(d: &Dims) -> bool {
        d.deter == DETER as u32
            && d.groups == GROUPS as u32
            && d.classes == CLASSES as u32
            && d.hidden == HIDDEN as u32
    }
}

model_dims! {
    /// The reference device model: HalfCheetah's 17 observations and 6 actions, a 128-unit
    /// GRU, 8 groups x 8 classes, 96 hidden units. About 180k parameters (720 KB of f32),
    /// which fits an STM32F405's 1 MB of flash with the firmware.
    pub struct RefModel {
        obs: 17,
        act: 6,
        deter: reference::DETER,
        groups: reference::GROUPS,
        classes: reference::CLASSES,
        hidden: reference::HIDDEN,
    }
}

model_dims! {
    /// The larger device model for int8 weights: a 256-unit GRU, 16 groups x 16 classes, 192
    /// hidden units; 732k matrix weights (4.6x the reference's), 2.9 MB as `f32` but about
    /// 750 KB as int8, which fits an STM32F405's 1 MB of flash with the firmware.
    pub struct LargeModel { obs: 17, act: 6, deter: 256, groups: 16, classes: 16, hidden: 192 }
}
