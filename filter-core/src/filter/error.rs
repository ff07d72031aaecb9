//! What happens to a frame or an action handed to the filter: refused ([`FrameError`]) or
//! taken ([`Receipt`]).

/// Why a frame or an action was refused. A refused input leaves the belief state unchanged
/// (only the rejection counters move).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum FrameError {
    /// The frame's tick is older than `now - D`, or it was declared lost: it can never be
    /// used.
    TooLate {
        /// The frame's emission tick.
        tick: u64,
        /// The oldest tick still accepted.
        oldest: u64,
    },
    /// The frame's tick is after the current tick.
    Future {
        /// The frame's emission tick.
        tick: u64,
        /// The current tick.
        now: u64,
    },
    /// The vector has the wrong number of elements.
    WrongLength {
        /// Expected elements.
        expected: usize,
        /// Given elements.
        found: usize,
    },
    /// An element is NaN or infinite.
    NonFinite {
        /// Index of the first bad element.
        index: usize,
    },
    /// The tick counter would overflow (after 2^64 ticks).
    TickOverflow,
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            FrameError::TooLate { tick, oldest } => {
                write!(f, "frame of tick {tick} is too late (oldest usable tick is {oldest})")
            }
            FrameError::Future { tick, now } => {
                write!(f, "frame of tick {tick} is from the future (now is tick {now})")
            }
            FrameError::WrongLength { expected, found } => {
                write!(f, "vector has {found} elements, expected {expected}")
            }
            FrameError::NonFinite { index } => write!(f, "element {index} is NaN or infinite"),
            FrameError::TickOverflow => write!(f, "tick counter overflow"),
        }
    }
}

impl core::error::Error for FrameError {}

/// What happened to an accepted frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Receipt {
    /// First copy of this tick's frame: it will be used.
    Accepted,
    /// This tick's frame had already arrived: ignored (the first copy wins).
    Duplicate,
}
