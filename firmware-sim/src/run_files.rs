//! The files of a host-train run folder, and the rule that no other command's output (of
//! host-train or of firmware-sim) replaces them.
//!
//! A run folder (`host-train train --out`, a sweep's `runs/<id>/`, a published run) holds files that
//! other tools read: `compare` reads `metrics.jsonl` and `metrics.csv`, `sweep --collect`
//! reads `result.json` and `metrics.csv`, `export` and `--resume` read `latest` and the
//! checkpoints, firmware-sim runs `model.blob`. An output of another command written over one
//! of them (`compare --out RUN/metrics.png` writes `RUN/metrics.csv` beside the PNG; a plan
//! kept as a run's `worker.log` is appended to by its own sweep) silently changes what those
//! tools read, so [`check_not_a_run_file`] refuses it before any work.

use crate::error::SimError;
use std::path::Path;

/// The files a run folder holds besides its `ckpt-*` checkpoints.
pub const RUN_FILES: &[&str] = &[
    "latest",
    "metrics.jsonl",
    "metrics.csv",
    "result.json",
    "model.blob",
    "progress",
    "evaluated",
    "train-seconds",
    "learning-curve.png",
    "worker.log",
];

/// Whether `dir` holds a run: its checkpoint pointer, metrics or result.
pub fn is_run_folder(dir: &Path) -> bool {
    ["latest", "metrics.jsonl", "metrics.csv", "result.json", "progress"]
        .iter()
        .any(|f| dir.join(f).is_file())
}

/// Whether `name` is one of a run folder's own files.
pub fn is_run_file_name(name: &str) -> bool {
    RUN_FILES.contains(&name) || name.starts_with("ckpt-")
}

/// Refuses `path` as the output `what` when it names one of a run folder's own files (in a
/// folder that holds a run, under any spelling of the folder): the run's readers would read
/// this command's output instead.
pub fn check_not_a_run_file(path: &Path, what: &str) -> Result<(), SimError> {
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Ok(());
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if is_run_file_name(&name) && is_run_folder(dir) {
        return Err(SimError::OutputRefused(format!(
            "{what} {}: `{name}` is a file of the run in {}, which compare, sweep --collect, export and --resume read; write the output elsewhere",
            crate::printable::path(path),
            crate::printable::path(dir)
        )));
    }
    Ok(())
}

/// Checks an output path before the command's work: not a run folder's own file
/// ([`check_not_a_run_file`]; `what` names the option), not a file the process read
/// ([`crate::inputs::check_output`]), a regular file if it exists
/// ([`crate::atomic::check_replaceable`]).
pub fn check_output(path: &Path, what: &str) -> Result<(), SimError> {
    check_not_a_run_file(path, what)?;
    crate::inputs::check_output(path)?;
    crate::atomic::check_replaceable(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_folders_own_files_are_refused_and_other_names_are_not() {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run");
        std::fs::create_dir(&run).unwrap();
        // Not a run yet: any name is free.
        assert!(check_not_a_run_file(&run.join("metrics.csv"), "--out").is_ok());
        std::fs::write(run.join("metrics.jsonl"), "").unwrap();
        for name in ["metrics.csv", "result.json", "model.blob", "worker.log", "ckpt-000010"] {
            let e = check_not_a_run_file(&run.join(name), "--out").unwrap_err().to_string();
            assert!(e.contains(&format!("`{name}` is a file of the run")), "{e}");
        }
        // Another spelling of the folder is the same folder.
        let other = tmp.path().join("x/../run/result.json");
        std::fs::create_dir(tmp.path().join("x")).unwrap();
        assert!(check_not_a_run_file(&other, "--out").is_err());
        // New names beside a run's files are the user's.
        assert!(check_not_a_run_file(&run.join("compare.png"), "--out").is_ok());
    }
}
