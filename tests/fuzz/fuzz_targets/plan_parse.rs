//! Arbitrary text as a sweep plan (`host-train sweep PLAN.toml`): parsed, expanded and
//! checked; a plan that passes has its run ids listed and its Slurm script written, as
//! `--list` and `--slurm` do. It must refuse or expand, never panic, and an accepted plan's
//! script must not contain a line the plan injected.
#![no_main]
use host_train::sweep::plan::Grid;
use host_train::sweep::slurm;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(grid) = Grid::parse(text) else { return };
    for run in &grid.runs {
        assert!(grid.run(&run.id).is_some());
    }
    let script = slurm::script(
        &grid,
        Path::new("/opt/host-train"),
        Path::new("plan.toml"),
        Path::new("out"),
        false,
    );
    for line in script.lines().filter(|l| l.starts_with("#SBATCH")) {
        // One option per #SBATCH line, as the script writes them.
        assert!(!line.contains("--wrap"), "an injected option: {line}");
    }
});
