//! host-train's errors. The kind says what went wrong; the message says where and, where there
//! is one, the fix. The CLI prints the message on one line and exits with code 2.

use firmware_sim::error::SimError;

/// What went wrong.
#[derive(Debug)]
#[non_exhaustive]
pub enum TrainError {
    /// A training setting or command-line option is refused: out of its range, or in
    /// conflict with another.
    BadSetting(String),
    /// A sweep plan does not parse, or does not expand into runs.
    BadPlan(String),
    /// A run folder cannot be resumed, collected or compared: no checkpoint, an incomplete
    /// one or another run's, a malformed result or metrics file.
    BadRun(String),
    /// Runs of a sweep failed (each run's worker log says why).
    RunFailed(String),
    /// A weight blob is refused, or does not fit the model it is read into.
    BadBlob(String),
    /// A file or folder could not be read, written or created, or a process not started.
    Io(String),
    /// The simulator refused a task or delay spec, or an episode failed.
    Sim(String),
    /// The tensor code failed (candle or the tape engine): a bug or an exhausted resource,
    /// not the input's fault.
    Engine(String),
}

impl TrainError {
    /// The [`TrainError::Io`] for an error with no more context than its own message.
    pub fn io(e: impl std::fmt::Display) -> TrainError {
        TrainError::Io(e.to_string())
    }

    /// The [`TrainError::Io`] naming the path it concerns.
    pub fn io_at(path: &std::path::Path, e: impl std::fmt::Display) -> TrainError {
        TrainError::Io(format!("{}: {e}", path.display()))
    }

    /// The [`TrainError::BadRun`] for a checkpoint or result file that does not decode.
    pub fn bad_run(e: impl std::fmt::Display) -> TrainError {
        TrainError::BadRun(e.to_string())
    }

    /// The [`TrainError::BadBlob`] for a blob that filter-core or the model refuses.
    pub fn bad_blob(e: impl std::fmt::Display) -> TrainError {
        TrainError::BadBlob(e.to_string())
    }

    /// The same kind with `context: ` in front of the message.
    pub fn context(self, context: impl std::fmt::Display) -> TrainError {
        let with = |m: String| format!("{context}: {m}");
        match self {
            TrainError::BadSetting(m) => TrainError::BadSetting(with(m)),
            TrainError::BadPlan(m) => TrainError::BadPlan(with(m)),
            TrainError::BadRun(m) => TrainError::BadRun(with(m)),
            TrainError::RunFailed(m) => TrainError::RunFailed(with(m)),
            TrainError::BadBlob(m) => TrainError::BadBlob(with(m)),
            TrainError::Io(m) => TrainError::Io(with(m)),
            TrainError::Sim(m) => TrainError::Sim(with(m)),
            TrainError::Engine(m) => TrainError::Engine(with(m)),
        }
    }

    /// The message, without the kind.
    pub fn message(&self) -> &str {
        match self {
            TrainError::BadSetting(m)
            | TrainError::BadPlan(m)
            | TrainError::BadRun(m)
            | TrainError::RunFailed(m)
            | TrainError::BadBlob(m)
            | TrainError::Io(m)
            | TrainError::Sim(m)
            | TrainError::Engine(m) => m,
        }
    }
}

impl std::fmt::Display for TrainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

impl std::error::Error for TrainError {}

impl From<SimError> for TrainError {
    /// Keeps the kind where host-train has the same one (a file, a blob, an option), so that
    /// a file firmware-sim's helpers could not write is an [`TrainError::Io`] here too.
    fn from(e: SimError) -> TrainError {
        let m = e.to_string();
        match e {
            SimError::Io(..) | SimError::OutputFailed(_) => TrainError::Io(m),
            SimError::Blob(..) | SimError::BlobMismatch(_) => TrainError::BadBlob(m),
            SimError::BadOption(_) | SimError::OutputRefused(_) => TrainError::BadSetting(m),
            _ => TrainError::Sim(m),
        }
    }
}

impl From<filter_core::LoadError> for TrainError {
    fn from(e: filter_core::LoadError) -> TrainError {
        TrainError::BadBlob(e.to_string())
    }
}

impl From<filter_core::writer::WriteError> for TrainError {
    fn from(e: filter_core::writer::WriteError) -> TrainError {
        TrainError::BadBlob(e.to_string())
    }
}

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> TrainError {
        TrainError::Engine(e.to_string())
    }
}

/// host-train's result type.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_keeps_the_kind_and_display_is_the_message() {
        let e = TrainError::BadRun("no checkpoint".into()).context("runs/a");
        assert!(matches!(e, TrainError::BadRun(_)));
        assert_eq!(e.to_string(), "runs/a: no checkpoint");
        let e: TrainError = SimError::BadDelaySpec("x".into()).into();
        assert!(matches!(e, TrainError::Sim(_)));
        assert_eq!(e.to_string(), "bad delay spec: x");
        let io = std::io::Error::new(std::io::ErrorKind::PermissionDenied, "denied");
        let e: TrainError = SimError::Io("out/a.csv".into(), io).into();
        assert!(matches!(e, TrainError::Io(_)), "{e:?}");
        assert_eq!(e.to_string(), "out/a.csv: denied");
    }
}
