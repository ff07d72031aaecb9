//! Reset noise has gymnasium's distribution: 5,000 of our resets against 5,000 of gymnasium's
//! own (`env.reset(seed=i)`, run through the venv's Python), coordinate by coordinate, with a
//! two-sample Kolmogorov-Smirnov test at a 0.1% level. (The streams differ, numpy's and ours,
//! so the comparison is of distributions, not values.)

use firmware_sim::plant::{Plant, Task, assets_dir};
use firmware_sim::rng::SimRng;
use std::path::{Path, PathBuf};
use std::process::Command;

const N: usize = 5000;

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python")
}

/// gymnasium's reset states (qpos ++ qvel) for `gym_id`, seeds 0..N.
fn gymnasium_resets(gym_id: &str) -> Vec<Vec<f64>> {
    let script = format!(
        "import json, gymnasium as gym, numpy as np\n\
         env = gym.make('{gym_id}')\n\
         out = []\n\
         for i in range({N}):\n\
         \x20   env.reset(seed=i)\n\
         \x20   d = env.unwrapped.data\n\
         \x20   out.append(list(np.concatenate([d.qpos, d.qvel])))\n\
         print(json.dumps(out))\n"
    );
    let out = Command::new(python()).arg("-c").arg(script).output().expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("json")
}

/// Two-sample KS statistic.
fn ks(a: &mut [f64], b: &mut [f64]) -> f64 {
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (mut i, mut j, mut d) = (0, 0, 0.0f64);
    while i < a.len() && j < b.len() {
        if a[i] <= b[j] {
            i += 1;
        } else {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

fn same_distribution(task_name: &str) {
    let task = Task::parse(task_name).unwrap();
    let mut plant = Plant::new(task, &assets_dir().unwrap()).unwrap();
    let mut rng = SimRng::new(99, 1);
    let ours: Vec<Vec<f64>> = (0..N)
        .map(|_| {
            plant.reset(&mut rng);
            let (q, v) = plant.state();
            q.into_iter().chain(v).collect()
        })
        .collect();
    let theirs = gymnasium_resets(task.gym_id());
    assert_eq!(ours[0].len(), theirs[0].len(), "state sizes");
    // Critical value of the two-sample KS statistic at alpha = 0.001: 1.95 * sqrt(2 / N).
    let critical = 1.95 * (2.0 / N as f64).sqrt();
    for k in 0..ours[0].len() {
        let mut a: Vec<f64> = ours.iter().map(|s| s[k]).collect();
        let mut b: Vec<f64> = theirs.iter().map(|s| s[k]).collect();
        let d = ks(&mut a, &mut b);
        assert!(d < critical, "{task_name} state[{k}]: KS {d:.4} >= {critical:.4}");
    }
}

#[test]
fn half_cheetah_resets_match_gymnasium() {
    same_distribution("half-cheetah");
}

#[test]
fn hopper_resets_match_gymnasium() {
    same_distribution("hopper");
}
