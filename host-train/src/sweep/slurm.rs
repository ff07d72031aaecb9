//! The Slurm path: a job-array script with one array task per run of the grid.
//!
//! Each array task runs `host-train sweep PLAN --index $SLURM_ARRAY_TASK_ID`, the same code
//! as a local pool's worker: it resumes from the run folder's latest checkpoint, so a
//! requeued task (`--requeue`, node failure, preemption) or a resubmitted script continues
//! each run where it stopped, and finished runs return at once.

use super::plan::Grid;
use std::path::Path;

/// Quotes `s` for a POSIX shell.
fn sh(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// Refuses a sweep folder whose path cannot stand in the script's `#SBATCH --output=` line as
/// it is: Slurm reads that line itself (no shell quoting applies), so whitespace would end the
/// value, a quote or `#` would be read as such, `%` is Slurm's filename pattern (`%A`, `%j`),
/// and a newline would add a line of its own to the script.
pub fn check_output_dir(out: &Path) -> crate::error::Result<()> {
    let text = out.to_string_lossy();
    let bad = text.chars().find(|c| {
        c.is_whitespace()
            || c.is_control()
            || matches!(c, '\'' | '"' | '#' | '%' | '\\' | '$' | '`')
    });
    match bad {
        None => Ok(()),
        Some(c) => Err(crate::error::TrainError::BadSetting(format!(
            "--out {:?}: the sweep folder's path goes into the script's #SBATCH --output line, which Slurm reads without shell quoting; it may not hold {} (whitespace, quotes, `#`, `%`, `\\`, `$`, backquotes and control characters are refused); pick a plain path",
            text.chars().take(200).collect::<String>(),
            c.escape_debug()
        ))),
    }
}

/// The job-array script for `grid`, run by `exe` on `plan` into the sweep folder `out`
/// (all three absolute: the tasks start in Slurm's working directory).
pub fn script(grid: &Grid, exe: &Path, plan: &Path, out: &Path, quick: bool) -> String {
    let s = &grid.plan.slurm;
    let n = grid.runs.len();
    let array = match s.max_parallel {
        Some(m) => format!("0-{}%{m}", n.saturating_sub(1)),
        None => format!("0-{}", n.saturating_sub(1)),
    };
    let mut text = String::from("#!/bin/bash\n");
    text.push_str(&format!(
        "# host-train sweep `{}`: {n} runs, one array task each.\n",
        grid.plan.name
    ));
    text.push_str(
        "# Submit with `sbatch` on this file; submitting it again continues unfinished runs.\n",
    );
    text.push_str(&format!("#SBATCH --job-name=da-sweep-{}\n", grid.plan.name));
    text.push_str(&format!("#SBATCH --array={array}\n"));
    text.push_str(&format!("#SBATCH --cpus-per-task={}\n", s.cpus_per_task));
    text.push_str("#SBATCH --ntasks=1\n");
    text.push_str(&format!("#SBATCH --time={}\n", s.time));
    if let Some(p) = &s.partition {
        text.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    if let Some(m) = &s.mem {
        text.push_str(&format!("#SBATCH --mem={m}\n"));
    }
    // Requeued tasks resume from their checkpoints (the worker always resumes).
    text.push_str("#SBATCH --requeue\n");
    text.push_str("#SBATCH --open-mode=append\n");
    text.push_str(&format!("#SBATCH --output={}/slurm/%A_%a.out\n", out.display()));
    text.push_str("set -euo pipefail\n");
    text.push_str(&format!(
        "exec {} sweep {} --out {} --index \"$SLURM_ARRAY_TASK_ID\" --threads \"${{SLURM_CPUS_PER_TASK:-{}}}\"{}\n",
        sh(&exe.to_string_lossy()),
        sh(&plan.to_string_lossy()),
        sh(&out.to_string_lossy()),
        s.cpus_per_task,
        if quick { " --quick" } else { "" }
    ));
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_array_task_per_run_with_the_plan_settings() {
        let g = Grid::parse(
            r#"
name = "t"
seeds = [0, 1, 2]
[slurm]
cpus_per_task = 4
time = "03:00:00"
partition = "cpu"
max_parallel = 5
[[part]]
name = "p"
task = "hopper"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da", "wait"]
"#,
        )
        .unwrap();
        let s = script(
            &g,
            Path::new("/b/host-train"),
            Path::new("/p/it's.toml"),
            Path::new("/o"),
            false,
        );
        for line in [
            "#SBATCH --array=0-5%5",
            "#SBATCH --cpus-per-task=4",
            "#SBATCH --time=03:00:00",
            "#SBATCH --partition=cpu",
            "#SBATCH --requeue",
            "#SBATCH --output=/o/slurm/%A_%a.out",
        ] {
            assert!(s.lines().any(|l| l == line), "{line} missing in\n{s}");
        }
        assert!(s.contains("exec '/b/host-train' sweep '/p/it'\\''s.toml' --out '/o' --index \"$SLURM_ARRAY_TASK_ID\""), "{s}");
        assert!(!s.contains("--quick"));
    }
}
