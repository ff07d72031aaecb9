//! Sets `filter_core_dsp` on targets with the Armv7E-M DSP extension (Cortex-M4, M7:
//! `thumbv7em-*`), where the int8 kernel uses `SMLAD` through `src/dsp.rs`. Stable Rust
//! cannot test `target_feature = "dsp"` (an unstable feature name), so the target name
//! decides, as the cortex-m crate's build script does.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(filter_core_dsp)");
    println!("cargo::rerun-if-changed=build.rs");
    let target = std::env::var("TARGET").unwrap_or_default();
    if target.starts_with("thumbv7em-") {
        println!("cargo::rustc-cfg=filter_core_dsp");
    }
}
