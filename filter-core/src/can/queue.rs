//! The frames received between two control ticks: the CAN receive interrupt pushes, the
//! tick drains. Fixed capacity (no allocation); when it is full the newest frame is dropped
//! and counted, so a burst beyond what one tick can hold shows up in the node's health
//! instead of stalling the interrupt.

/// A received frame as the receive interrupt queues it: identifier, format and up to 8
/// payload bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    /// Identifier.
    pub id: u32,
    /// A 29-bit identifier.
    pub extended: bool,
    /// Payload length (at most 8).
    pub len: u8,
    /// Payload (the first `len` bytes).
    pub data: [u8; 8],
}

impl Received {
    /// A frame with `payload` (its first 8 bytes; a classic frame carries no more).
    pub fn new(id: u32, extended: bool, payload: &[u8]) -> Self {
        let mut data = [0u8; 8];
        let len = payload.len().min(8);
        if let (Some(d), Some(p)) = (data.get_mut(..len), payload.get(..len)) {
            d.copy_from_slice(p);
        }
        Received { id, extended, len: len as u8, data }
    }

    /// The payload bytes.
    pub fn payload(&self) -> &[u8] {
        self.data.get(..usize::from(self.len)).unwrap_or(&self.data)
    }
}

/// A queue of at most `N` received frames, oldest first.
///
/// ```
/// use filter_core::can::{Received, RxQueue};
/// let mut q = RxQueue::<2>::new();
/// assert!(q.push(Received::new(0x130, false, &[1, 2])));
/// assert!(q.push(Received::new(0x131, false, &[3])));
/// assert!(!q.push(Received::new(0x132, false, &[4])), "full: dropped");
/// assert_eq!((q.len(), q.dropped()), (2, 1));
/// assert_eq!(q.pop().map(|f| f.id), Some(0x130));
/// ```
#[derive(Clone, Debug)]
pub struct RxQueue<const N: usize> {
    frames: heapless::Deque<Received, N>,
    dropped: u32,
}

impl<const N: usize> Default for RxQueue<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> RxQueue<N> {
    /// An empty queue.
    pub const fn new() -> Self {
        const { assert!(N > 0, "a receive queue holds at least one frame") };
        RxQueue { frames: heapless::Deque::new(), dropped: 0 }
    }

    /// Queues `frame`; `false` (and counted as dropped) when the queue is full.
    pub fn push(&mut self, frame: Received) -> bool {
        let queued = self.frames.push_back(frame).is_ok();
        if !queued {
            self.dropped = self.dropped.saturating_add(1);
        }
        queued
    }

    /// Counts a frame lost before it reached the queue (a receive FIFO overrun).
    pub fn count_dropped(&mut self) {
        self.dropped = self.dropped.saturating_add(1);
    }

    /// The oldest queued frame.
    pub fn pop(&mut self) -> Option<Received> {
        self.frames.pop_front()
    }

    /// Frames queued.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True when nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frames dropped so far (queue full, or counted overruns).
    pub fn dropped(&self) -> u32 {
        self.dropped
    }
}
