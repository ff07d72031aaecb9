//! Crash-safe replacement of files and folders, shared by firmware-sim and host-train.
//!
//! Everything a run writes goes to a temporary beside its target and is renamed into place,
//! so a process killed at any moment leaves either the old file or the new one, never half of
//! one. Temporaries are named `.<name>.<pid>.<n>.tmp`; [`clean_stale_temporaries`] removes the
//! ones a killed process left behind.
//!
//! Every rename passes through [`rename`], which also serves the crash tests: with the
//! environment variable `DA_KILL_AT_RENAME=N` the process aborts just before its N-th rename
//! (as a kill would stop it), so a test can stop a run at every point where state changes.

use crate::error::SimError;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static RENAMES: AtomicU64 = AtomicU64::new(0);
static NEXT_TMP: AtomicU64 = AtomicU64::new(0);

/// Renames `from` to `to` (atomic on one file system), honouring `DA_KILL_AT_RENAME`.
pub fn rename(from: &Path, to: &Path) -> std::io::Result<()> {
    let n = RENAMES.fetch_add(1, Ordering::SeqCst) + 1;
    if std::env::var("DA_KILL_AT_RENAME").ok().and_then(|v| v.parse::<u64>().ok()) == Some(n) {
        // A crash test: stop as abruptly as a kill would (no destructors, no clean-up).
        std::process::abort();
    }
    // A rename replaces whatever has the name: a device node, a symlink or a socket would
    // be destroyed (as root, a system file). Only regular files and directories we staged
    // ourselves (replaced through `replace_dir`, which checks them) are replaced.
    if let Ok(m) = std::fs::symlink_metadata(to)
        && !(m.is_file()
            || (m.is_dir() && std::fs::symlink_metadata(from).is_ok_and(|f| f.is_dir())))
    {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "exists and is not a regular file: refusing to replace it",
        ));
    }
    // No output replaces a file this process read ([`crate::inputs`]).
    if crate::inputs::is_input(to) {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            crate::inputs::OVER_AN_INPUT,
        ));
    }
    std::fs::rename(from, to)
}

/// Refuses an output path that exists and is not a regular file (a directory, a device such
/// as `/dev/full`, a symlink): atomic replacement would destroy it. Checked before any work.
pub fn check_replaceable(path: &Path) -> Result<(), SimError> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if !m.is_file() => Err(SimError::OutputRefused(format!(
            "{}: exists and is not a regular file (a directory, device or link); outputs replace regular files only",
            path.display()
        ))),
        _ => Ok(()),
    }
}

/// `path` made absolute with its folder resolved (symlinks, `..`), so that two spellings of
/// one file compare equal; the file itself need not exist.
pub fn resolved(path: &Path) -> PathBuf {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    match std::fs::canonicalize(dir) {
        Ok(d) => d.join(name),
        Err(_) => path.to_path_buf(),
    }
}

/// Refuses `output` when it names one of `inputs` (also through another spelling or a
/// symlink to it): a command must not overwrite what it reads.
pub fn check_not_an_input(
    output: &Path,
    what: &str,
    inputs: &[(&str, &Path)],
) -> Result<(), SimError> {
    let out = resolved(output);
    let out_real = std::fs::canonicalize(output).ok();
    for (name, input) in inputs {
        let same = resolved(input) == out
            || (out_real.is_some() && std::fs::canonicalize(input).ok() == out_real);
        if same {
            return Err(SimError::OutputRefused(format!(
                "{what} {} is also the {name}: a command does not overwrite its own input",
                output.display()
            )));
        }
    }
    Ok(())
}

/// A fresh temporary path beside `path` (unique per process and call).
pub fn temporary_for(path: &Path) -> PathBuf {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let n = NEXT_TMP.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()))
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename, so a crash
/// never leaves a half-written output. Refused when `path` is a file the process read as an
/// input ([`crate::inputs`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    crate::inputs::check_output(path)?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(dir.to_path_buf(), e))?;
    let tmp = temporary_for(path);
    std::fs::write(&tmp, bytes).map_err(|e| SimError::Io(tmp.clone(), e))?;
    rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        SimError::Io(path.to_path_buf(), e)
    })
}

/// Removes the temporaries (`.*.tmp` files and folders) a killed process left in `dir`, a
/// folder this crate owns (a run folder). Returns how many it removed; a missing `dir` has
/// none.
pub fn clean_stale_temporaries(dir: &Path) -> usize {
    clean_matching(dir, "")
}

/// Removes only the temporaries [`temporary_for`] made for `path` (in `path`'s folder, which
/// may hold other people's files).
pub fn clean_stale_temporaries_for(path: &Path) -> usize {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if name.is_empty() {
        return 0;
    }
    clean_matching(dir, &format!("{name}."))
}

fn clean_matching(dir: &Path, stem: &str) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name[1..].starts_with(stem) && name.ends_with(".tmp") {
            let p = e.path();
            let ok = if p.is_dir() {
                std::fs::remove_dir_all(&p).is_ok()
            } else {
                std::fs::remove_file(&p).is_ok()
            };
            removed += usize::from(ok);
        }
    }
    removed
}

/// Replaces the folder `target` by `staged` as a unit: the old folder is moved aside, the new
/// one renamed in, the old one deleted, so readers see the old set or the new set of files,
/// never a mix. `target` may not exist yet. Only folders holding nothing but `owned` files
/// are replaced (a run's output folder), so a mistaken `--out` never deletes other files.
pub fn replace_dir(staged: &Path, target: &Path, owned: &[&str]) -> Result<(), SimError> {
    if target.exists() {
        check_owned(target, owned)?;
        let aside = temporary_for(target);
        rename(target, &aside).map_err(|e| SimError::Io(target.to_path_buf(), e))?;
        rename(staged, target).map_err(|e| SimError::Io(target.to_path_buf(), e))?;
        let _ = std::fs::remove_dir_all(&aside);
    } else {
        rename(staged, target).map_err(|e| SimError::Io(target.to_path_buf(), e))?;
    }
    Ok(())
}

/// Refuses a folder that holds anything but `owned` files (or stale temporaries).
pub fn check_owned(target: &Path, owned: &[&str]) -> Result<(), SimError> {
    if !target.exists() {
        return Ok(());
    }
    if !target.is_dir() {
        return Err(SimError::OutputRefused(format!(
            "{}: exists and is not a folder; pick another --out",
            target.display()
        )));
    }
    let entries = std::fs::read_dir(target).map_err(|e| SimError::Io(target.to_path_buf(), e))?;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let ours =
            owned.contains(&name.as_str()) || name.starts_with('.') && name.ends_with(".tmp");
        if ours && crate::inputs::is_input(&e.path()) {
            return Err(SimError::OutputRefused(format!(
                "{}: {}",
                e.path().display(),
                crate::inputs::OVER_AN_INPUT
            )));
        }
        if !ours {
            return Err(SimError::OutputRefused(format!(
                "{}: holds `{name}`, which this command did not write; the output folder is replaced as a whole, so pick an empty or new --out",
                target.display()
            )));
        }
    }
    Ok(())
}
