//! Generates the embedded blobs (deterministic random weights for the reference model, as
//! f32 and as int8) and puts `memory.x` on the linker path.
use filter_core::selftest::{
    write_firmware_blob, write_firmware_blob_int8, write_large_firmware_blob,
};
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let mut buf = vec![0u8; 1 << 20];
    if env::var_os("CARGO_FEATURE_LARGE").is_some() {
        // The larger model exists only as int8 on the device.
        let n = write_large_firmware_blob(&mut buf).expect("large int8 blob fits in 1 MiB");
        fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
    } else {
        let n = write_firmware_blob(&mut buf).expect("reference blob fits in 1 MiB");
        fs::write(out.join("model.blob"), &buf[..n]).expect("write blob");
        let n = write_firmware_blob_int8(&mut buf).expect("int8 reference blob fits in 1 MiB");
        fs::write(out.join("model-int8.blob"), &buf[..n]).expect("write int8 blob");
    }
    fs::copy("memory.x", out.join("memory.x")).expect("copy memory.x");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=build.rs");
}
