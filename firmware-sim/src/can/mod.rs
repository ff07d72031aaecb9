//! The CAN-like bus: its configuration ([`config`]), exact frame timing ([`frame`]), the
//! discrete-event bus ([`bus`]), and the classic worst-case response-time analysis it is
//! checked against ([`rta`]).
pub mod bus;
pub mod config;
pub mod frame;
pub mod rta;

pub use bus::{BusConfig, CanBus, Delivery, NodeConfig};
