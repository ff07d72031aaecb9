//! The shipped HalfCheetah model as it is flashed (int8, without the decoder the device never
//! runs), and the STM32F405's memory map on the linker path as `memory.x`.
use filter_core::selftest::{SHIPPED_LARGE_BLOB, write_large_firmware_blob};
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let root = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let path = root.join("../..").join(SHIPPED_LARGE_BLOB);
    let shipped = fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut buf = vec![0u8; 1 << 20];
    let n = write_large_firmware_blob(&shipped, &mut buf)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
    fs::copy("memory-f405.x", out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed={}", path.display());
    println!("cargo:rerun-if-changed=memory-f405.x");
    println!("cargo:rerun-if-changed=build.rs");
}
