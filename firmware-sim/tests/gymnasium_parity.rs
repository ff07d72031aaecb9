//! The Rust plants reproduce gymnasium v5 (run here through Python, installed by
//! scripts/setup.sh) from a set state with a fixed float64 action sequence: observations,
//! rewards and flags within 1e-9.

use firmware_sim::plant::{Plant, Task, assets_dir};
use firmware_sim::rng::SimRng;
use std::path::{Path, PathBuf};
use std::process::Command;

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python")
}

fn parity(task_name: &str, steps: usize) {
    let task = Task::parse(task_name).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut plant = Plant::new(task, &assets_dir().unwrap()).unwrap();
    // A state off the reset distribution's centre, and actions that sweep the control range.
    plant.reset(&mut SimRng::new(17, 0));
    let (qpos, qvel) = plant.state();
    std::fs::write(
        dir.path().join("state.json"),
        serde_json::json!({"qpos": qpos, "qvel": qvel}).to_string(),
    )
    .unwrap();
    let mut rng = SimRng::new(5, 1);
    let ranges = plant.ctrl_range();
    let mut csv = String::new();
    for t in 0..steps {
        let row: Vec<String> = ranges
            .iter()
            .enumerate()
            .map(|(i, (lo, hi))| {
                let s = ((t as f64) * 0.13 * (i as f64 + 1.0)).sin() * 0.7 + rng.range(-0.3, 0.3);
                format!("{:.17e}", lo + (s.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo))
            })
            .collect();
        csv.push_str(&row.join(","));
        csv.push('\n');
    }
    std::fs::write(dir.path().join("actions.csv"), csv).unwrap();

    let status = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(["rollout", "--task", task.gym_id()])
        .arg("--state")
        .arg(dir.path().join("state.json"))
        .arg("--actions")
        .arg(dir.path().join("actions.csv"))
        .arg("--out")
        .arg(dir.path().join("obs.csv"))
        .status()
        .unwrap();
    assert!(status.success());
    let out = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gym_reference.py"))
        .arg(task.gym_id())
        .arg(dir.path().join("state.json"))
        .arg(dir.path().join("actions.csv"))
        .arg(dir.path().join("gym.json"))
        .output()
        .expect("python from scripts/setup.sh");
    assert!(out.status.success(), "gymnasium failed: {}", String::from_utf8_lossy(&out.stderr));
    let gym: Vec<Vec<f64>> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("gym.json")).unwrap())
            .unwrap();

    let ours = std::fs::read_to_string(dir.path().join("obs.csv")).unwrap();
    let mut lines = ours.lines();
    let header = lines.next().unwrap();
    let n = plant.obs_dim();
    assert_eq!(header.split(',').count(), n + 4);
    assert!(header.starts_with("step,obs_0,") && header.ends_with(",reward,terminated,truncated"));
    let mut worst = 0.0f64;
    let mut rows = 0;
    for (line, want) in lines.zip(&gym) {
        let vals: Vec<f64> = line.split(',').skip(1).map(|v| v.parse().unwrap()).collect();
        assert_eq!(vals.len(), want.len(), "{task_name}: row width");
        for (i, (a, b)) in vals.iter().zip(want).enumerate() {
            let d = (a - b).abs();
            assert!(d <= 1e-9, "{task_name} row {rows} column {i}: ours {a}, gymnasium {b}");
            worst = worst.max(d);
        }
        rows += 1;
    }
    assert_eq!(rows, steps);
    eprintln!("{task_name}: {steps} steps, max abs difference {worst:e}");
}

#[test]
fn half_cheetah_matches_gymnasium() {
    parity("half-cheetah", 200);
}

#[test]
fn hopper_matches_gymnasium() {
    parity("hopper", 200);
}

#[test]
fn walker2d_matches_gymnasium() {
    parity("walker2d", 200);
}

#[test]
fn reacher_matches_gymnasium() {
    parity("reacher", 60); // past the 50-step time limit
}

#[test]
fn swimmer_matches_gymnasium() {
    parity("swimmer", 200);
}

#[test]
fn inverted_double_pendulum_matches_gymnasium() {
    parity("inverted-double-pendulum", 200);
}
