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

/// The episode the posture options are tested on: one of 150 ticks of HalfCheetah under
/// U{0,10}, seed 100 (the published seed-2 policy is on its back within 20-50 ticks of it).
fn posture_episode() -> RunConfig {
    RunConfig {
        episodes: 1,
        seed: 100,
        time_limit: Some(150),
        ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
    }
}

/// `end_upside_down` ends an episode once the torso has been upside down that many ticks in a
/// row, as a truncation or (`terminate`) a termination, and never ends an upright one: the
/// published seed-2 policy (on its back) is cut short, seed 1's (upright) runs to the time
/// limit, and the recorded episode is the uncut one's tick for tick up to the cut.
#[test]
fn end_upside_down_ends_only_episodes_that_stay_turned_over() {
    use firmware_sim::closed_loop::{UpsideDownEnd, run_recorded};
    for (seed, on_its_back) in [(1, false), (2, true)] {
        let blob = published_large_seed(seed);
        let base = posture_episode();
        let (whole, _, whole_rec) = run_recorded(&blob, &base).unwrap();
        for terminate in [false, true] {
            let end = UpsideDownEnd { ticks: 20, terminate };
            let cut = RunConfig { end_upside_down: Some(end), ..base.clone() };
            let (summary, _, recorded) = run_recorded(&blob, &cut).unwrap();
            let (ep, rec) = (&summary.episodes[0], &recorded[0]);
            assert_eq!(rec.actions.len() as u64, ep.steps, "seed {seed}");
            if on_its_back {
                assert!(ep.steps < 150, "seed {seed}: ran {} ticks on its back uncut", ep.steps);
                assert_eq!((ep.terminated, rec.terminated), (terminate, terminate), "{end:?}");
                // The last 20 ticks were upside down, so at least 20 of them were.
                let upside = ep.upside_down.unwrap() * ep.steps as f64;
                assert!(upside >= 19.5, "seed {seed}: {upside} ticks upside down before the cut");
                let n = ep.steps as usize;
                assert_eq!(rec.rewards[..], whole_rec[0].rewards[..n], "seed {seed}");
                assert_eq!(rec.obs[..], whole_rec[0].obs[..=n], "seed {seed}");
            } else {
                assert_eq!(ep.steps, 150, "seed {seed}: an upright episode was cut");
                assert!(!ep.terminated && !rec.terminated, "seed {seed}");
                assert_eq!(ep.ret, whole.episodes[0].ret, "seed {seed}");
            }
        }
    }
}

/// Runs `cfg` (the plain episode `plain` with some reward shaping) on `blob` and checks that
/// only its recorded rewards differ: the same actions, observations and return. Returns its
/// run summary and recording.
fn shaped_run(
    blob: &[u8],
    cfg: &RunConfig,
    plain: &firmware_sim::closed_loop::Outcome,
    seed: u64,
) -> (firmware_sim::summary::RunSummary, firmware_sim::closed_loop::Episode) {
    let (summary, _, mut recorded) = firmware_sim::closed_loop::run_recorded(blob, cfg).unwrap();
    let (rec, base) = (recorded.remove(0), &plain.2[0]);
    assert_eq!(summary.episodes[0].ret, plain.0.episodes[0].ret, "seed {seed}: the return");
    assert_eq!((&rec.actions, &rec.obs), (&base.actions, &base.obs), "seed {seed}");
    (summary, rec)
}

/// `upside_down_penalty` lowers the recorded reward of exactly the ticks that end upside down,
/// `upright_reward` raises that of the others, and neither changes anything else: the
/// published seed-2 policy (on its back within 20-50 ticks) and seed 1's (upright) run the
/// same episode with and without them, action for action, with the task's return, and each
/// recorded reward differs by the penalty where the next observation's pitch (HalfCheetah's
/// observation 1, qpos 2) is past a quarter turn, by the upright reward elsewhere.
#[test]
fn the_posture_rewards_shape_only_the_recorded_rewards_of_their_ticks() {
    use firmware_sim::closed_loop::run_recorded;
    const PENALTY: f64 = 5.0;
    const UPRIGHT: f64 = 0.75;
    for (seed, on_its_back) in [(1, false), (2, true)] {
        let blob = published_large_seed(seed);
        let base = posture_episode();
        let whole = run_recorded(&blob, &base).unwrap();
        let penalised = RunConfig { upside_down_penalty: Some(PENALTY), ..base.clone() };
        let (summary, rec) = shaped_run(&blob, &penalised, &whole, seed);
        let plain = &whole.2[0];
        let shaped = RunConfig { upright_reward: Some(UPRIGHT), ..penalised.clone() };
        let (_, both) = shaped_run(&blob, &shaped, &whole, seed);
        let mut penalised_ticks = 0;
        for (t, (got, want)) in rec.rewards.iter().zip(&plain.rewards).enumerate() {
            let upside_down = (rec.obs[t + 1][1] as f64).cos() < 0.0;
            let expected = if upside_down { want - PENALTY } else { *want };
            assert_eq!(*got, expected, "seed {seed} tick {t}");
            let expected = if upside_down { want - PENALTY } else { want + UPRIGHT };
            assert_eq!(both.rewards[t], expected, "seed {seed} tick {t}: with the upright reward");
            penalised_ticks += upside_down as usize;
        }
        let share = summary.episodes[0].upside_down.unwrap();
        assert_eq!(penalised_ticks, (share * 150.0).round() as usize, "seed {seed}");
        assert_eq!(penalised_ticks > 50, on_its_back, "seed {seed}: {penalised_ticks} ticks");
    }
}

/// `turn_over_cost` prices the turning over, not the posture kept: each recorded reward
/// differs from the task's by `-cost` on a tick whose observation turns upside down after an
/// upright one (or the start), by `+cost` on one that turns upright again, by nothing
/// elsewhere, so an episode's shaping sums to `-cost` if it ends upside down and to 0 if it
/// ends upright; the actions, observations and return are the task's. The published seed-2
/// policy turns over within 20-50 ticks; seed 1's runs upright and is not priced at all.
#[test]
fn the_turn_over_cost_prices_only_the_ticks_that_change_the_posture() {
    use firmware_sim::closed_loop::run_recorded;
    const COST: f64 = 20.0;
    for (seed, on_its_back) in [(1, false), (2, true)] {
        let blob = published_large_seed(seed);
        let base = posture_episode();
        let whole = run_recorded(&blob, &base).unwrap();
        let cfg = RunConfig { turn_over_cost: Some(COST), ..base.clone() };
        let (_, rec) = shaped_run(&blob, &cfg, &whole, seed);
        let plain = &whole.2[0];
        let (mut was, mut turns, mut sum) = (false, 0, 0.0);
        for (t, (got, want)) in rec.rewards.iter().zip(&plain.rewards).enumerate() {
            let upside_down = (rec.obs[t + 1][1] as f64).cos() < 0.0;
            let expected = match (was, upside_down) {
                (false, true) => want - COST,
                (true, false) => want + COST,
                _ => *want,
            };
            assert_eq!(*got, expected, "seed {seed} tick {t}");
            turns += (was != upside_down) as usize;
            sum += got - want;
            was = upside_down;
        }
        let ends_upside_down = was;
        assert!((sum + if ends_upside_down { COST } else { 0.0 }).abs() < 1e-9, "{sum}");
        assert_eq!(turns > 0, on_its_back, "seed {seed}: {turns} turns");
        assert_eq!(ends_upside_down, on_its_back, "seed {seed}");
    }
}
