//! The CAN node's logic run off the board (`filter-core/can-node`): its own signal table and
//! settings, included from its sources, and the shipped model as it flashes it.

/// The CAN node's signal table (`filter-core/can-node/src/signals.rs`).
#[path = "../../filter-core/can-node/src/signals.rs"]
#[rustfmt::skip]
#[allow(dead_code, missing_docs)]
pub mod signals;

/// The CAN node's settings (`filter-core/can-node/src/node_config.rs`).
#[path = "../../filter-core/can-node/src/node_config.rs"]
#[allow(dead_code)]
pub mod node_config;

use filter_core::selftest::{NodeRunSummary, run_node_script};
use filter_core::{FilterConfig, LargeModel, Model, Weights};

/// The shipped model as the node flashes it (no decoder). Panics if it cannot be read.
pub fn node_blob() -> Vec<u8> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let shipped = std::fs::read(root.join(filter_core::selftest::SHIPPED_LARGE_BLOB)).unwrap();
    let mut buf = vec![0u8; 1 << 20];
    let n = filter_core::selftest::write_large_firmware_blob(&shipped, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

/// The node's run of the script with `seed` over `ticks` ticks, as the firmware runs it.
/// Panics if the blob or the table is refused.
pub fn node_run(blob: &[u8], ticks: u64, seed: u64) -> NodeRunSummary {
    use node_config::{PENDING, QUEUE, STATUS_ID, STEP_BUDGET, WINDOW};
    let model = Model::<LargeModel>::from_weights(Weights::parse(blob).unwrap()).unwrap();
    let config = FilterConfig { max_steps_per_tick: Some(STEP_BUDGET), ..FilterConfig::default() };
    run_node_script::<LargeModel, WINDOW, { signals::OBS_LEN }, PENDING, QUEUE>(
        &model,
        config,
        &signals::SENSORS,
        &signals::ACTUATORS,
        (STATUS_ID, false),
        ticks,
        seed,
    )
    .unwrap()
}
