//! # firmware-sim (not built yet)
//!
//! Will hold the MuJoCo plants, the CAN-like bus that creates the delays, and the closed loop
//! plant -> bus -> filter-core -> actuators. Tracked in issue 3; nothing here is functional
//! yet.
#![deny(missing_docs)]
