//! Gives the extension an rpath to the project's MuJoCo folder (as firmware-sim's binaries
//! have), so Python loads it without LD_LIBRARY_PATH (scripts/setup.sh fills the folder;
//! .cargo/config.toml names it).
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
