//! The node's sizes and settings, one file shared with the tests that run its logic off the
//! board: the QEMU firmware's scripted CAN run (`filter-core/qemu-firmware`) and the host's
//! (`tests/tests/can_node.rs`) include it, so they check this node's configuration.

/// The delay filter's window D, ticks.
pub const WINDOW: usize = 10;
/// The status frame's identifier (standard): below the sensor frames' priority on the
/// vehicle network, above its diagnostics.
pub const STATUS_ID: u32 = 0x7E0;
/// Ticks of assembly a frame may arrive late into (the filter's window D = 10, with room).
pub const PENDING: usize = 12;
/// Frames the RX interrupt may queue between two ticks (six sensor frames a tick).
pub const QUEUE: usize = 64;
/// The F405's step budget for the shipped model within the 50 ms period (docs/device.md).
pub const STEP_BUDGET: u32 = 4;
