//! The simulator's errors: each names the problem and, where there is one, the fix. The CLI
//! prints them on one line and exits with code 2.

use std::path::PathBuf;

/// What went wrong.
#[derive(Debug)]
#[non_exhaustive]
pub enum SimError {
    /// The task name is not known.
    UnknownTask(String),
    /// The delay spec does not parse.
    BadDelaySpec(String),
    /// The MuJoCo task XML files are not where they should be.
    MissingAssets(PathBuf),
    /// MuJoCo refused a model or call.
    Mujoco(String),
    /// A file could not be read or written.
    Io(PathBuf, std::io::Error),
    /// A file or value is malformed.
    BadInput(String),
    /// The weight blob was refused.
    Blob(PathBuf, filter_core::LoadError),
    /// The blob's model does not fit the task.
    BlobMismatch(String),
}

impl std::fmt::Display for SimError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SimError::UnknownTask(t) => write!(
                f,
                "unknown task `{t}`; use one of {} (or gymnasium's id, e.g. HalfCheetah-v5)",
                crate::plant::Task::all_names().join(", ")
            ),
            SimError::BadDelaySpec(s) => write!(f, "bad delay spec: {s}"),
            SimError::MissingAssets(p) => write!(
                f,
                "MuJoCo task files not found in {}; run scripts/setup.sh (or set DA_MUJOCO_ASSETS to gymnasium's envs/mujoco/assets folder)",
                p.display()
            ),
            SimError::Mujoco(m) => write!(f, "MuJoCo: {m}"),
            SimError::Io(p, e) => write!(f, "{}: {e}", p.display()),
            SimError::BadInput(m) => write!(f, "{m}"),
            SimError::Blob(p, e) => write!(f, "{}: {e}", p.display()),
            SimError::BlobMismatch(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for SimError {}

/// Writes `bytes` to `path` atomically: a temporary file beside it, then a rename, so a crash
/// never leaves a half-written output.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), SimError> {
    let dir =
        path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(dir.to_path_buf(), e))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // Unique per process and call, so concurrent writers never share a temporary file.
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.{}.{n}.tmp", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| SimError::Io(tmp.clone(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        SimError::Io(path.to_path_buf(), e)
    })
}
