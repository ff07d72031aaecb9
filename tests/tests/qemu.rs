//! The Cortex-M4F firmware under QEMU computes bit-identical beliefs and actions to the host.

use da_tests::qemu::{build_firmware, lines_with, run_firmware};
use filter_core::selftest::{FIRMWARE_RUN_SEED, FIRMWARE_TICKS, Pattern, ScriptedRun};
use filter_core::{FilterConfig, Model, ModelDims, RefModel, Weights};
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
    check_kernel_line(&out);

    let model = Model::<RefModel>::from_weights(weights).unwrap();
    let f32_checksum = check_scripted_run(&out, "f32", &model);

    // The same weights as int8 matrices (format version 5): integer sums are exact, so the
    // device equals the host bit for bit on this path too; the beliefs differ from f32's.
    let mut buf8 = vec![0u8; 1 << 20];
    let n8 = filter_core::selftest::write_firmware_blob_int8(&mut buf8).unwrap();
    let weights8 = Weights::parse(&buf8[..n8]).unwrap();
    let info8 = &lines_with(&out, "DAFW8")[0];
    assert_eq!(info8["blob_bytes"], n8.to_string());
    assert_eq!(info8["blob_crc"], format!("{:08x}", weights8.crc));
    assert_eq!((info8["version"].as_str(), info8["weights"].as_str()), ("5", "int8"));
    let model8 = Model::<RefModel>::from_weights(weights8).unwrap();
    let int8_checksum = check_scripted_run(&out, "int8", &model8);
    assert_ne!(f32_checksum, int8_checksum);
}

/// The firmware's int8 kernel check ran with the DSP kernel (Armv7E-M) beside the portable
/// one and found them equal to the exact sums on every case; the host's run of the same
/// check (portable only) covers the same shapes.
fn check_kernel_line(out: &str) {
    let k = &lines_with(out, "KERNEL")[0];
    assert_eq!(k["dsp"], "1", "the Cortex-M build runs the SMLAD kernel:\n{out}");
    let host = filter_core::selftest::int8_kernel_check(k["cases"].parse().unwrap(), 7).unwrap();
    assert!(!host.dsp, "the host runs the portable kernel only");
    // Two kernels on the device, one on the host: the device checked twice the MACs.
    assert_eq!(k["macs"], (2 * host.macs).to_string());
}

/// The larger int8 model (`--features large`), the shipped trained blob without its decoder:
/// it fits in the F405's flash and RAM and computes the host's beliefs bit for bit.
#[test]
fn large_int8_firmware_checksum_equals_host_checksum() {
    check_large_firmware("large", 128 * 1024);
}

/// The Cortex-M7 profile (`--features large,m7`, QEMU `mps2-an500`, linked for an STM32H7's
/// 2 MiB of flash and 1 MiB of RAM, scheduled for the M7): the same shipped model, the same
/// beliefs and actions bit for bit, the DSP kernel checked there too.
#[test]
fn m7_large_int8_firmware_checksum_equals_host_checksum() {
    check_large_firmware("large,m7", 1024 * 1024);
}

/// Builds the firmware with `features` (the larger model), runs it on the machine those
/// features select, and checks the kernel line, the flashed blob, RAM under `ram` bytes
/// and the scripted run against the host.
fn check_large_firmware(features: &str, ram: usize) {
    use da_tests::qemu::{build_firmware_with, machine_for, run_firmware_on};
    use filter_core::LargeModel;
    let elf = build_firmware_with(Some(features)).unwrap_or_else(|e| panic!("{e}"));
    let machine = machine_for(Some(features));
    let out =
        run_firmware_on(&elf, machine, Duration::from_secs(600)).unwrap_or_else(|e| panic!("{e}"));
    assert!(out.contains("DONE"), "firmware output ({machine}):\n{out}");
    check_kernel_line(&out);
    let mut buf = vec![0u8; 1 << 20];
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let shipped = std::fs::read(root.join(filter_core::selftest::SHIPPED_LARGE_BLOB)).unwrap();
    let n = filter_core::selftest::write_large_firmware_blob(&shipped, &mut buf).unwrap();
    let weights = Weights::parse(&buf[..n]).unwrap();
    // Trained weights, as flashed: the shipped blob's provenance, no decoder.
    let full = Weights::parse(&shipped).unwrap();
    assert!(!weights.has_decoder && full.has_decoder && n + 100_000 < shipped.len());
    assert_eq!((weights.provenance, full.provenance.method), (full.provenance, "da"));
    let info = &lines_with(&out, "DAFW")[0];
    assert_eq!(info["blob_bytes"], n.to_string());
    assert_eq!(info["blob_crc"], format!("{:08x}", weights.crc));
    assert_eq!(info["filter_bytes_d20"], info["formula_d20"]);
    // RAM: the D = 20 filter and the stack fit the board's RAM (the F405's 128 KB; the
    // M7 profile's 1 MiB).
    let stack = &lines_with(&out, "STACK")[0];
    let used: usize = stack["used"].parse().unwrap();
    let available: usize = stack["available"].parse().unwrap();
    assert!(used < available && available <= ram, "stack high-water {used} B of {available}");
    let model = Model::<LargeModel>::from_weights(weights).unwrap();
    check_scripted_run(&out, "int8", &model);
    check_node_run(&out, &buf[..n]);
}

/// The CAN node's logic (its queue, counter unwrap, assembly, filter, actor and encode, on
/// its own signal table and settings) computes on the device what it computes on the host.
fn check_node_run(out: &str, blob: &[u8]) {
    use filter_core::selftest::{NODE_SCRIPT_SEED, NODE_SCRIPT_TICKS};
    let device = &lines_with(out, "NODE")[0];
    let host = da_tests::node::node_run(blob, NODE_SCRIPT_TICKS, NODE_SCRIPT_SEED);
    let expected = [
        ("ticks", host.ticks.to_string()),
        ("offered", host.offered.to_string()),
        ("dropped", host.dropped.to_string()),
        ("fused", host.fused.to_string()),
        ("refused", host.refused.to_string()),
        ("last_fused", host.last_fused.to_string()),
        ("sent", host.sent.to_string()),
        ("status", format!("{:016x}", u64::from_be_bytes(host.status))),
        ("checksum", format!("{:08x}", host.checksum)),
    ];
    for (key, value) in expected {
        assert_eq!(device[key], value, "CAN node run, {key}: device and host differ\n{out}");
    }
}

/// Runs the scripted scenario on the host with `model` and checks the device's run line of
/// `weights` against it: same work, same checksum. Returns the checksum.
fn check_scripted_run<M: ModelDims>(out: &str, weights: &str, model: &Model<'_, M>) -> String {
    let config = FilterConfig { seed: FIRMWARE_RUN_SEED, ..FilterConfig::default() };
    let mut run = ScriptedRun::<M, 10, 1>::new(model, config, Pattern::Scripted);
    let mut steps = 0u64;
    for _ in 0..FIRMWARE_TICKS {
        steps += run.step().steps as u64;
    }
    let runs = lines_with(out, "RUN");
    let device = runs
        .iter()
        .find(|r| r["pattern"] == "scripted" && r["weights"] == weights)
        .unwrap_or_else(|| panic!("no scripted run line with {weights} weights:\n{out}"));
    assert_eq!(device["ticks"], FIRMWARE_TICKS.to_string());
    assert_eq!(device["steps"], steps.to_string(), "same recompute work ({weights})");
    let checksum = format!("{:08x}", run.checksum());
    assert_eq!(device["checksum"], checksum, "device and host beliefs differ ({weights})");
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
    checksum
}
