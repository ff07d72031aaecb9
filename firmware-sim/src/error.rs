//! The simulator's errors: each names the problem and, where there is one, the fix. The CLI
//! prints them on one line and exits with code 2.

use std::path::PathBuf;

/// What went wrong.
#[derive(Debug)]
#[non_exhaustive]
pub enum SimError {
    /// The task name is not known: the name, and the known names.
    UnknownTask(String, String),
    /// The delay spec does not parse.
    BadDelaySpec(String),
    /// The MuJoCo task XML files are not where they should be.
    MissingAssets(PathBuf),
    /// MuJoCo refused a model or call.
    Mujoco(String),
    /// A file could not be read or written.
    Io(PathBuf, std::io::Error),
    /// A value handed to the library is malformed (a state or action of the wrong length, or
    /// not finite).
    BadInput(String),
    /// A command-line option's value is refused (out of range, or not compiled in).
    BadOption(String),
    /// A tool or file the command needs is not installed (the message names the Debian
    /// package).
    MissingTool(String),
    /// A bus configuration (a preset's options or a bus TOML file) is refused.
    BadBusConfig(String),
    /// A DBC network or its observation mapping is refused.
    BadNetwork(String),
    /// A candump log is refused, or decodes to nothing usable.
    BadLog(String),
    /// An input file (a state, actions, a replay log, a blob file's size) is malformed.
    BadFile(String),
    /// An output path is refused: it is a command's own input, or not a regular file or
    /// folder the command may replace.
    OutputRefused(String),
    /// An output (plot, video, JSON) could not be made.
    OutputFailed(String),
    /// The run delivered no observation at all (the outputs are written first).
    NothingDelivered(String),
    /// The weight blob was refused.
    Blob(PathBuf, filter_core::LoadError),
    /// The blob's model does not fit the task.
    BlobMismatch(String),
}

impl std::fmt::Display for SimError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SimError::UnknownTask(t, known) => write!(
                f,
                "unknown task `{t}`; use one of {known} (or gymnasium's id, e.g. HalfCheetah-v5)"
            ),
            SimError::BadDelaySpec(s) => write!(f, "bad delay spec: {s}"),
            SimError::MissingAssets(p) => write!(
                f,
                "MuJoCo task files not found in {}; run scripts/setup.sh (or set DA_MUJOCO_ASSETS to gymnasium's envs/mujoco/assets folder)",
                p.display()
            ),
            SimError::Mujoco(m) => write!(f, "MuJoCo: {m}"),
            SimError::Io(p, e) => write!(f, "{}: {e}", p.display()),
            SimError::BadInput(m)
            | SimError::BadOption(m)
            | SimError::MissingTool(m)
            | SimError::BadBusConfig(m)
            | SimError::BadNetwork(m)
            | SimError::BadLog(m)
            | SimError::BadFile(m)
            | SimError::OutputRefused(m)
            | SimError::OutputFailed(m)
            | SimError::NothingDelivered(m) => write!(f, "{m}"),
            SimError::Blob(p, e) => write!(f, "{}: {e}", p.display()),
            SimError::BlobMismatch(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for SimError {}

/// Makes a panic (a bug, or an exhausted resource such as a thread that cannot start) one
/// line on stderr, prefixed with the tool's name, and exit code 101, which marks it as the
/// tool's fault rather than the input's; no backtrace.
pub fn install_panic_hook(tool: &'static str) {
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown".into());
        let at =
            info.location().map_or(String::new(), |l| format!(" at {}:{}", l.file(), l.line()));
        eprintln!("{tool}: internal error: {msg}{at} (please report it)");
        std::process::exit(101);
    }));
}

/// Prints the `log` crate's error records (where MuJoCo's own errors go) to stderr as one
/// line each, prefixed with the tool's name. MuJoCo ends the process (exit code 1) after an
/// error such as running out of memory; this makes sure it says why first.
pub fn install_error_logger(tool: &'static str) {
    struct ErrorsToStderr(&'static str);
    impl log::Log for ErrorsToStderr {
        fn enabled(&self, m: &log::Metadata<'_>) -> bool {
            m.level() == log::Level::Error
        }
        fn log(&self, r: &log::Record<'_>) {
            if self.enabled(r.metadata()) {
                eprintln!("{}: error: MuJoCo: {}", self.0, r.args());
            }
        }
        fn flush(&self) {}
    }
    if log::set_logger(Box::leak(Box::new(ErrorsToStderr(tool)))).is_ok() {
        log::set_max_level(log::LevelFilter::Error);
    }
}
