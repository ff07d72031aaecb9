//! The CAN-like bus: its configuration ([`config`]), exact frame timing ([`frame`]), the
//! discrete-event bus ([`bus`]), and the classic worst-case response-time analysis it is
//! checked against ([`rta`]), signals as DBC files encode them ([`signal`]), DBC networks
//! imported as bus configurations ([`dbc`]), and the `can:...` spec grammar that names a bus
//! ([`preset`]); a CAN node's signal table generated from a DBC ([`table`]).
pub mod bus;
pub mod config;
pub mod dbc;
pub mod frame;
pub mod preset;
pub mod rta;
pub mod signal;
pub mod table;

pub use bus::{BusConfig, CanBus, CanId, Delivery, LoggedFrame, NodeConfig, SkippedMessage};
pub use config::default_sensor_nodes;
