//! Building the Cortex-M firmware (`filter-core/qemu-firmware`) and running it under QEMU.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The workspace root (parent of the `tests` crate).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The firmware project folder.
pub fn firmware_dir() -> PathBuf {
    workspace_root().join("filter-core").join("qemu-firmware")
}

/// Builds the firmware in release mode (with `--features bench` if `bench`) and returns the
/// ELF path. Errors carry cargo's output.
pub fn build_firmware(bench: bool) -> Result<PathBuf, String> {
    build_firmware_with(if bench { Some("bench") } else { None })
}

/// Builds the firmware in release mode with one cargo feature (`bench`, `trace`) or none,
/// each in its own target folder, and returns the ELF path.
pub fn build_firmware_with(feature: Option<&str>) -> Result<PathBuf, String> {
    let dir = firmware_dir();
    let target_dir = dir.join("target").join(feature.unwrap_or("test"));
    let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    cmd.current_dir(&dir)
        .args(["build", "--release", "--quiet"])
        .arg("--target-dir")
        .arg(&target_dir);
    if let Some(f) = feature {
        cmd.args(["--features", f]);
    }
    if is_m7(feature) {
        // The Cortex-M7 profile: the same target, scheduled for the M7 (the firmware's
        // .cargo/config.toml names cortex-m4; these flags replace its list).
        cmd.env("CARGO_ENCODED_RUSTFLAGS", "-Clink-arg=-Tlink.x\x1f-Ctarget-cpu=cortex-m7");
    }
    // The outer cargo's settings must not leak into the firmware build.
    // (scripts/test.sh builds the workspace with clippy's driver as RUSTC_WORKSPACE_WRAPPER; the
    // firmware is compiled by rustc, as the device build is.)
    for var in [
        "RUSTFLAGS",
        "CARGO_BUILD_RUSTFLAGS",
        "CARGO_TARGET_DIR",
        "CARGO_BUILD_TARGET",
        "RUSTC_WORKSPACE_WRAPPER",
        "CLIPPY_ARGS",
    ] {
        cmd.env_remove(var);
    }
    if !is_m7(feature) {
        cmd.env_remove("CARGO_ENCODED_RUSTFLAGS");
    }
    let out = cmd.output().map_err(|e| format!("cannot run cargo: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "firmware build failed (is the thumbv7em-none-eabihf target installed? `rustup target add thumbv7em-none-eabihf`):\n{}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(target_dir.join("thumbv7em-none-eabihf").join("release").join("filter-core-qemu-firmware"))
}

/// Whether a firmware feature list selects the Cortex-M7 profile (`m7`).
pub fn is_m7(features: Option<&str>) -> bool {
    features.is_some_and(|f| f.split(',').any(|f| f.trim() == "m7"))
}

/// The QEMU machine a firmware build runs on: `mps2-an500` (Cortex-M7) for the `m7`
/// profile, `netduinoplus2` (STM32F405, Cortex-M4F) otherwise.
pub fn machine_for(features: Option<&str>) -> &'static str {
    if is_m7(features) { "mps2-an500" } else { "netduinoplus2" }
}

/// Runs the ELF under `qemu-system-arm -M netduinoplus2 -icount shift=0` with semihosting
/// and returns its standard output. Fails on a non-zero exit or after `timeout`.
pub fn run_firmware(elf: &Path, timeout: Duration) -> Result<String, String> {
    run_firmware_logged(elf, None, timeout)
}

/// Like [`run_firmware`] on another QEMU machine ([`machine_for`]).
pub fn run_firmware_on(elf: &Path, machine: &str, timeout: Duration) -> Result<String, String> {
    run_firmware_logged_on(elf, machine, None, timeout)
}

/// Like [`run_firmware`], and with `log` also writes QEMU's translation and execution log
/// there (`-d in_asm,exec,nochain`: every translated block's instructions, and every block
/// executed), for [`crate::cycles::InstructionMix`].
pub fn run_firmware_logged(
    elf: &Path,
    log: Option<&Path>,
    timeout: Duration,
) -> Result<String, String> {
    run_firmware_logged_on(elf, "netduinoplus2", log, timeout)
}

/// [`run_firmware_logged`] on the QEMU machine `machine`.
pub fn run_firmware_logged_on(
    elf: &Path,
    machine: &str,
    log: Option<&Path>,
    timeout: Duration,
) -> Result<String, String> {
    let mut cmd = Command::new("qemu-system-arm");
    if let Some(log) = log {
        cmd.args(["-d", "in_asm,exec,nochain", "-D"]).arg(log);
    }
    let mut child = cmd
        .args(["-M", machine, "-nographic", "-monitor", "none", "-serial", "none"])
        .args(["-semihosting-config", "enable=on,target=native", "-icount", "shift=0", "-kernel"])
        .arg(elf)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            format!(
                "cannot start qemu-system-arm ({e}); install it: apt-get install qemu-system-arm"
            )
        })?;
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().map_err(|e| e.to_string())? {
            let out = child.wait_with_output().map_err(|e| e.to_string())?;
            let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
            if !status.success() {
                return Err(format!(
                    "firmware exited with {status}:\n{stdout}\n{}",
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
            return Ok(stdout);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            return Err(format!("firmware did not finish within {timeout:?}"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The `key=value` fields of the output lines starting with `tag`.
pub fn lines_with(output: &str, tag: &str) -> Vec<BTreeMap<String, String>> {
    output
        .lines()
        .filter(|l| l.split_whitespace().next() == Some(tag))
        .map(|l| {
            l.split_whitespace()
                .skip(1)
                .filter_map(|kv| kv.split_once('='))
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        })
        .collect()
}

/// Flash and RAM section sizes of an ELF from `arm-none-eabi-size -A`.
pub fn section_sizes(elf: &Path) -> Result<BTreeMap<String, u64>, String> {
    let out = Command::new("arm-none-eabi-size").arg("-A").arg(elf).output().map_err(|e| {
        format!("cannot run arm-none-eabi-size ({e}); apt-get install binutils-arm-none-eabi")
    })?;
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let name = it.next()?;
            let size = it.next()?.parse().ok()?;
            name.starts_with('.').then(|| (name.to_string(), size))
        })
        .collect())
}
