//! Generates the embedded blob (deterministic random weights for the reference model) and
//! puts `memory.x` on the linker path.
use filter_core::selftest::write_firmware_blob;
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let mut buf = vec![0u8; 1 << 20];
    let n = write_firmware_blob(&mut buf).expect("reference blob fits in 1 MiB");
    fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
    fs::copy("memory.x", out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=build.rs");
}
