//! The CAN node's logic off the board, on the host: the scripted frames
//! (`filter_core::selftest::run_node_script`) through the node's receive queue, counter
//! unwrap, assembly, filter, actor and encode, on the node's own signal table and settings.
//! The QEMU test (`qemu.rs`) checks that the Cortex-M firmware computes the same run.

use da_tests::node::{node_blob, node_run, signals};
use filter_core::selftest::{NODE_SCRIPT_SEED, NODE_SCRIPT_TICKS};

#[test]
fn the_node_script_exercises_every_path_of_the_node_and_repeats() {
    let blob = node_blob();
    let r = node_run(&blob, NODE_SCRIPT_TICKS, NODE_SCRIPT_SEED);
    assert_eq!(r.ticks, NODE_SCRIPT_TICKS);
    // Every tick sends the actuator messages and the status frame.
    assert_eq!(r.sent as u64, NODE_SCRIPT_TICKS * (signals::ACTUATORS.len() as u64 + 1));
    // Observations fused, and refused (too late, duplicates); the counters wrapped (8 bits).
    assert!(r.fused > 100 && r.refused > 0, "{r:?}");
    assert!(r.last_fused > 255, "the counters never wrapped: {r:?}");
    // The flood at tick 150 overflowed the receive queue.
    assert!(r.dropped > 0 && r.offered > r.fused, "{r:?}");
    // The status frame: frames lost so far (bytes 2-3), refused (5) and short frames that
    // did not decode (6); byte 7 is the tick's low byte.
    let lost = u16::from_le_bytes([r.status[2], r.status[3]]);
    assert!(lost > 0 && r.status[5] > 0 && r.status[6] > 0, "{r:?}");
    assert_eq!(u64::from(r.status[7]), (NODE_SCRIPT_TICKS) & 0xFF);
    // Same seed, same run; another seed, another.
    assert_eq!(node_run(&blob, NODE_SCRIPT_TICKS, NODE_SCRIPT_SEED), r);
    assert_ne!(
        node_run(&blob, 60, NODE_SCRIPT_SEED + 1).checksum,
        node_run(&blob, 60, NODE_SCRIPT_SEED).checksum
    );
}
