//! Which controller a closed-loop run or a replay uses: the delay-aware belief filter or one
//! of the paper's baselines. Its own room because the loop, the controllers and the run
//! summary all name it (and none of them should import the others for it).

use serde::Serialize;

/// Which controller runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Agent {
    /// The delay-aware belief filter (the blob's policy).
    Belief,
    /// The newest frame as if it were current.
    Memoryless,
    /// The zero action until a newer frame arrives.
    Wait,
    /// The last D + 1 frames, zero-filled, with received flags (a `--method stack` blob).
    Stack,
}

impl Agent {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Agent::Belief => "belief",
            Agent::Memoryless => "memoryless",
            Agent::Wait => "wait",
            Agent::Stack => "stack",
        }
    }
}
