//! Generates the embedded blobs (deterministic random weights for the reference model, as
//! f32 and as int8; with the `large` feature the shipped, trained larger int8 model without
//! its decoder) and puts the board's memory map on the linker path as `memory.x`
//! (`memory-f405.x`, or with the `m7` feature `memory-m7.x`).
use filter_core::selftest::{
    SHIPPED_LARGE_BLOB, write_firmware_blob, write_firmware_blob_int8, write_large_firmware_blob,
};
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let mut buf = vec![0u8; 1 << 20];
    if env::var_os("CARGO_FEATURE_LARGE").is_some() {
        // The larger model exists only as int8 on the device: the shipped HalfCheetah blob,
        // as it would be flashed (no decoder).
        let root = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
        let path = root.join("../..").join(SHIPPED_LARGE_BLOB);
        let shipped = fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let n = write_large_firmware_blob(&shipped, &mut buf)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
        println!("cargo:rerun-if-changed={}", path.display());
    } else {
        let n = write_firmware_blob(&mut buf).expect("reference blob fits in 1 MiB");
        fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
        let n = write_firmware_blob_int8(&mut buf).expect("int8 reference blob fits in 1 MiB");
        fs::write(out.join("model-int8.blob"), &buf[..n]).expect("write int8 blob");
    }
    // The Cortex-M7 profile (QEMU mps2-an500, limited to an STM32H7's 2 MiB / 1 MiB) or
    // the STM32F405 (netduinoplus2).
    // (Neither file is named memory.x: the linker would find one in the package folder
    // before the search path.)
    let memory =
        if env::var_os("CARGO_FEATURE_M7").is_some() { "memory-m7.x" } else { "memory-f405.x" };
    fs::copy(memory, out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory-f405.x");
    println!("cargo:rerun-if-changed=memory-m7.x");
    println!("cargo:rerun-if-changed=build.rs");
}
