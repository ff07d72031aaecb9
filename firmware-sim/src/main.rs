//! The `firmware-sim` command line.
use clap::{Parser, Subcommand};
use firmware_sim::SimError;
use std::path::PathBuf;

/// MuJoCo plant -> CAN-like bus -> filter-core -> actuators, before you flash.
#[derive(Parser)]
#[command(name = "firmware-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Replay logged actuator commands through the plant from a given state (no reset noise).
    Rollout {
        /// Task: half-cheetah, hopper, walker2d, reacher, swimmer, inverted-double-pendulum
        /// (or gymnasium's id, e.g. HalfCheetah-v5); add -pos for positions only.
        #[arg(long)]
        task: String,
        /// State file {"qpos": [...], "qvel": [...]}, applied as gymnasium's set_state.
        #[arg(long)]
        state: PathBuf,
        /// Actions CSV: one row per step, comma-separated, no header.
        #[arg(long)]
        actions: PathBuf,
        /// Output CSV: step,obs_0..obs_{n-1},reward,terminated,truncated (17 digits).
        #[arg(long, default_value = "obs.csv")]
        out: PathBuf,
    },
}

fn run(cli: Cli) -> Result<(), SimError> {
    match cli.command {
        Command::Rollout { task, state, actions, out } => {
            let n = firmware_sim::rollout::run(&task, &state, &actions, &out)?;
            eprintln!("wrote {} ({n} steps)", out.display());
        }
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("firmware-sim: error: {e}");
        std::process::exit(2);
    }
}
