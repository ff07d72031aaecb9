//! Closed-loop regression: fixed seeds on committed fixture blobs against committed golden
//! summaries. Everything but host timing is deterministic, so the comparison is exact.
//! Regenerate on purpose with `scripts/regen-goldens.sh` (sets DA_UPDATE_GOLDENS=1).

use firmware_sim::closed_loop::{Agent, RunConfig, run};
use firmware_sim::models::default_blob;
use std::path::PathBuf;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests")
}

fn update() -> bool {
    std::env::var_os("DA_UPDATE_GOLDENS").is_some()
}

/// The fixture blob `name` (obs x act): committed, and equal to the generator's output.
fn fixture(name: &str, obs: usize, act: usize) -> Vec<u8> {
    let path = dir().join("fixtures").join(name);
    let generated = default_blob(obs, act);
    if update() {
        firmware_sim::atomic::write_atomic(&path, &generated).unwrap();
    }
    let committed = std::fs::read(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (run scripts/regen-goldens.sh)", path.display()));
    assert_eq!(
        committed, generated,
        "the random-init generator changed; regenerate the fixtures on purpose"
    );
    committed
}

/// Two episodes of `task` under `delay` (window `max_delay`) with `agent` and `seed`.
fn config(task: &str, delay: &str, max_delay: u32, agent: Agent, seed: u64) -> RunConfig {
    RunConfig { episodes: 2, seed, agent, ..RunConfig::new(task, delay, max_delay).unwrap() }
}

fn golden(name: &str, blob: &[u8], cfg: RunConfig) {
    let (summary, rows) = run(blob, &cfg).unwrap();
    let mut value = serde_json::to_value(&summary).unwrap();
    value["compute"].as_object_mut().unwrap().remove("host_ns_per_tick");
    // A digest of every tick's row pins the whole trajectory, not only the totals.
    let csv = firmware_sim::closed_loop::steps_csv(&rows);
    value["steps_crc32"] = format!("{:08x}", filter_core::crc32::crc32(csv.as_bytes())).into();
    let path = dir().join("golden").join(format!("{name}.json"));
    if update() {
        firmware_sim::atomic::write_atomic(
            &path,
            (serde_json::to_string_pretty(&value).unwrap() + "\n").as_bytes(),
        )
        .unwrap();
    }
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap();
    assert_eq!(
        value, want,
        "{name}: the closed loop changed (regenerate with scripts/regen-goldens.sh if on purpose)"
    );
    // Same seed, same numbers.
    let (again, rows2) = run(blob, &cfg).unwrap();
    assert_eq!(rows, rows2);
    assert_eq!(summary.episodes, again.episodes);
}

#[test]
fn half_cheetah_belief_uniform() {
    let blob = fixture("half-cheetah-17x6-random.blob", 17, 6);
    let cfg = config("half-cheetah", "uniform:0:10", 10, Agent::Belief, 1);
    golden("half-cheetah-belief-uniform-0-10", &blob, cfg);
}

/// The step budget binds under U{0..10} (up to 11 steps a tick at budget 4).
#[test]
fn half_cheetah_belief_uniform_budget_4() {
    let blob = fixture("half-cheetah-17x6-random.blob", 17, 6);
    let cfg = config("half-cheetah", "uniform:0:10", 10, Agent::Belief, 1);
    golden(
        "half-cheetah-belief-uniform-0-10-budget-4",
        &blob,
        RunConfig { step_budget: Some(4), ..cfg },
    );
}

#[test]
fn half_cheetah_memoryless_can() {
    let blob = fixture("half-cheetah-17x6-random.blob", 17, 6);
    let can = "can:125k:load=0.8:offset=0.25:ber=2e-5";
    golden(
        "half-cheetah-memoryless-can",
        &blob,
        config("half-cheetah", can, 10, Agent::Memoryless, 2),
    );
}

#[test]
fn hopper_wait_gauss() {
    let blob = fixture("hopper-11x3-random.blob", 11, 3);
    golden("hopper-wait-gauss-3-2", &blob, config("hopper", "gauss:3:2", 5, Agent::Wait, 3));
}

/// The published blob of the larger model's seed 1 or 2 (`results/large-seeds/`).
fn published_large_seed(seed: u64) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!(
        "../results/large-seeds/runs/half-cheetah.da.uniform-0-10.large.s{seed}/model.blob"
    ));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The posture measure on trained policies: the larger model's seed 1 runs upright and its
/// seed 2 on its back (published in `results/large-seeds/`, docs/results.md), from the first
/// tenth of an episode on.
#[test]
fn a_trained_policy_that_runs_on_its_back_is_measured_upside_down() {
    for (seed, on_its_back) in [(1, false), (2, true)] {
        let blob = published_large_seed(seed);
        let cfg = RunConfig {
            episodes: 1,
            seed: 100,
            time_limit: Some(100),
            ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
        };
        let (summary, _) = run(&blob, &cfg).unwrap();
        let share = summary.episodes[0].upside_down.expect("HalfCheetah measures its posture");
        if on_its_back {
            assert!(share > 0.5, "seed {seed}: upside down in {share} of 100 ticks");
        } else {
            assert_eq!(share, 0.0, "seed {seed}");
        }
    }
}

/// The episode the posture measure is tested on: one of 150 ticks of HalfCheetah under
/// U{0,10}, seed 100 (the published seed-2 policy is on its back within 20-50 ticks of it).
fn posture_episode() -> RunConfig {
    RunConfig {
        episodes: 1,
        seed: 100,
        time_limit: Some(150),
        ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
    }
}

/// The posture measure counts exactly the ticks whose next observation has the torso past a
/// quarter turn (HalfCheetah's observation 1, qpos 2): the published seed-2 policy is on its
/// back within 20-50 ticks, seed 1's runs upright.
#[test]
fn the_posture_measure_counts_the_ticks_past_a_quarter_turn() {
    use firmware_sim::closed_loop::run_recorded;
    for (seed, on_its_back) in [(1, false), (2, true)] {
        let blob = published_large_seed(seed);
        let (summary, _, recorded) = run_recorded(&blob, &posture_episode()).unwrap();
        let rec = &recorded[0];
        let upside_down =
            (1..rec.obs.len()).filter(|&t| (rec.obs[t][1] as f64).cos() < 0.0).count();
        let share = summary.episodes[0].upside_down.unwrap();
        assert_eq!(upside_down, (share * 150.0).round() as usize, "seed {seed}");
        assert_eq!(upside_down > 50, on_its_back, "seed {seed}: {upside_down} ticks");
    }
}
