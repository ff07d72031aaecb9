//! The Cortex-M4F firmware under QEMU computes bit-identical beliefs and actions to the host.

use da_tests::qemu::{build_firmware, lines_with, run_firmware};
use filter_core::selftest::{FIRMWARE_RUN_SEED, FIRMWARE_TICKS, Pattern, ScriptedRun};
use filter_core::{FilterConfig, Model, RefModel, Weights};
use std::time::Duration;

#[test]
fn firmware_checksum_equals_host_checksum() {
    let elf = build_firmware(false).unwrap_or_else(|e| panic!("{e}"));
    let out = run_firmware(&elf, Duration::from_secs(300)).unwrap_or_else(|e| panic!("{e}"));
    assert!(out.contains("DONE"), "firmware output:\n{out}");

    // The same blob as build.rs embeds.
    let mut buf = vec![0u8; 1 << 20];
    let n = filter_core::selftest::write_firmware_blob(&mut buf).unwrap();
    let weights = Weights::parse(&buf[..n]).unwrap();
    let info = &lines_with(&out, "DAFW")[0];
    assert_eq!(info["blob_bytes"], n.to_string());
    assert_eq!(info["blob_crc"], format!("{:08x}", weights.crc));
    assert_eq!(info["in_place"], "true", "the firmware reads its aligned blob in place");
    // The state-size formula holds on the 32-bit target too.
    assert_eq!(info["filter_bytes_d10"], info["formula_d10"]);
    assert_eq!(info["filter_bytes_d20"], info["formula_d20"]);

    let model = Model::<RefModel>::from_weights(weights).unwrap();
    let config = FilterConfig { seed: FIRMWARE_RUN_SEED, ..FilterConfig::default() };
    let mut run = ScriptedRun::<RefModel, 10, 1>::new(&model, config, Pattern::Scripted);
    let mut steps = 0u64;
    for _ in 0..FIRMWARE_TICKS {
        steps += run.step().steps as u64;
    }
    let runs = lines_with(&out, "RUN");
    let device = runs.iter().find(|r| r["pattern"] == "scripted").expect("scripted run line");
    assert_eq!(device["ticks"], FIRMWARE_TICKS.to_string());
    assert_eq!(device["steps"], steps.to_string(), "same recompute work");
    assert_eq!(
        device["checksum"],
        format!("{:08x}", run.checksum()),
        "device and host beliefs differ"
    );
    // The script exercised every path.
    let c = run.filter().counters();
    assert!(
        c.lost > 0
            && c.duplicate > 0
            && c.rejected_late > 0
            && c.rejected_future > 0
            && c.rejected_non_finite > 0,
        "{c:?}"
    );
}
