//! The closed loop stepped from outside (`firmware_sim::env`, the Python package's core):
//! the blob's actor stepped on the belief reproduces `firmware-sim run` bit for bit, frames
//! come from the bus and never from the future, the same seed gives the same episode, and bad
//! input is refused.

use firmware_sim::closed_loop::{RunConfig, run};
use firmware_sim::delay::DelaySpec;
use firmware_sim::env::{Env, EnvConfig, ObservationKind, Policy};
use firmware_sim::models::SHIPPED_HALF_CHEETAH;
use firmware_sim::plant::Task;

fn env(observation: ObservationKind, delay: &str, blob: Option<&[u8]>) -> Env {
    noisy_env(observation, delay, blob, None)
}

fn noisy_env(
    observation: ObservationKind,
    delay: &str,
    blob: Option<&[u8]>,
    action_noise: Option<f64>,
) -> Env {
    Env::new(EnvConfig {
        task: Task::parse("half-cheetah").unwrap(),
        delay: DelaySpec::parse(delay, 10).unwrap(),
        max_delay: 10,
        observation,
        blob: blob.map(<[u8]>::to_vec),
        force: false,
        action_noise,
        step_budget: None,
        time_limit: Some(150),
    })
    .unwrap()
}

/// Steps the shipped blob's actor on the belief for `ticks` ticks of the current episode:
/// every tick's actuator command and the return.
fn policy_episode(
    e: &mut Env,
    policy: &Policy,
    seed: Option<u64>,
    ticks: usize,
) -> (Vec<f64>, f64) {
    let mut obs = e.reset(seed).unwrap();
    let (mut commands, mut ret) = (Vec::new(), 0.0);
    for t in 1..=ticks {
        let action = policy.act(obs.features.as_deref().unwrap()).unwrap();
        let a: Vec<f64> = action.iter().map(|v| f64::from(*v)).collect();
        let step = e.step(&a).unwrap();
        commands.push(step.command[0]);
        ret += step.reward;
        assert_eq!(step.truncated, t == ticks, "the time limit ends the episode");
        obs = step.obs;
    }
    (commands, ret)
}

#[test]
fn the_actor_stepped_on_the_belief_is_firmware_sim_run_bit_for_bit() {
    let ticks = 150;
    for delay in ["uniform:0:10", "can:125k:load=0.8:offset=0.25:ber=2e-5"] {
        let cfg = RunConfig {
            seed: 5,
            episodes: 2,
            time_limit: Some(ticks),
            ..RunConfig::new("half-cheetah", delay, 10).unwrap()
        };
        let (summary, rows) = run(SHIPPED_HALF_CHEETAH, &cfg).unwrap();
        let mut e = env(ObservationKind::Belief, delay, None);
        let policy = Policy::new(SHIPPED_HALF_CHEETAH).unwrap();
        for episode in 0..2 {
            let (commands, ret) =
                policy_episode(&mut e, &policy, (episode == 0).then_some(5), ticks);
            let expected: Vec<f64> =
                rows.iter().filter(|r| r.episode == episode).map(|r| r.action_0).collect();
            assert_eq!(commands, expected, "{delay}, episode {episode}: per-tick actions");
            assert_eq!(ret.to_bits(), summary.episodes[episode].ret.to_bits(), "{delay}: return");
        }
    }
    // With the task's action noise the plant sees the same draws as in `run` (one shared
    // function), so the returns are the same to the bit.
    let noise = Some(0.6);
    let cfg = RunConfig {
        seed: 5,
        episodes: 2,
        time_limit: Some(ticks),
        action_noise: noise,
        ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
    };
    let (summary, _) = run(SHIPPED_HALF_CHEETAH, &cfg).unwrap();
    let mut e = noisy_env(ObservationKind::Belief, "uniform:0:10", None, noise);
    let policy = Policy::new(SHIPPED_HALF_CHEETAH).unwrap();
    for episode in 0..2 {
        let (_, ret) = policy_episode(&mut e, &policy, (episode == 0).then_some(5), ticks);
        assert_eq!(ret.to_bits(), summary.episodes[episode].ret.to_bits(), "noise: return");
    }
    let (plain, _) = run(SHIPPED_HALF_CHEETAH, &RunConfig { action_noise: None, ..cfg }).unwrap();
    assert_ne!(plain.episodes[0].ret, summary.episodes[0].ret, "the noise changed nothing");
}

#[test]
fn frames_are_what_the_bus_delivered_and_never_from_the_future() {
    for delay in ["uniform:0:10", "can:125k:load=0.8:offset=0.25:ber=2e-5", "fixed:0"] {
        let mut e = env(ObservationKind::Frames, delay, None);
        let mut obs = e.reset(Some(2)).unwrap();
        let mut emitted = vec![obs.emitted.clone()];
        let (mut arrived, mut late_max) = (0usize, 0u64);
        for t in 1..150u64 {
            let a = vec![((t as f64) * 0.37).sin(); e.act_len()];
            obs = e.step(&a).unwrap().obs;
            assert_eq!(obs.tick, t);
            emitted.push(obs.emitted.clone());
            for f in &obs.frames {
                assert!(f.tick <= t, "{delay}: a frame from the future");
                assert_eq!(f.obs, emitted[f.tick as usize], "{delay}: the frame is what was sent");
                late_max = late_max.max(t - f.tick);
                arrived += 1;
            }
            if let Some(newest) = &obs.newest {
                assert!(obs.frames.iter().all(|f| f.tick <= newest.tick));
            }
        }
        assert!(arrived > 100, "{delay}: {arrived} frames");
        if delay == "fixed:0" {
            assert_eq!(late_max, 0);
        } else {
            // The CAN preset delivers within a tick or so; uniform spreads over the window.
            let least = if delay.starts_with("uniform") { 5 } else { 1 };
            assert!(late_max >= least, "{delay}: the bus delays frames ({late_max})");
        }
    }
}

#[test]
fn the_same_seed_gives_the_same_episode_and_another_seed_another() {
    let episode = |seed: u64| {
        let mut e = env(ObservationKind::Belief, "uniform:0:10", None);
        let mut obs = e.reset(Some(seed)).unwrap();
        let mut trace = Vec::new();
        for t in 0..60 {
            let a = vec![((t as f64) * 0.21).cos() * 0.8; e.act_len()];
            let step = e.step(&a).unwrap();
            trace.push((step.reward.to_bits(), obs.features.clone().unwrap()));
            obs = step.obs;
        }
        trace
    };
    assert_eq!(episode(4), episode(4));
    assert_ne!(episode(4), episode(5));
}

#[test]
fn bad_actions_and_blobs_are_refused_with_the_reason() {
    let mut e = env(ObservationKind::Newest, "uniform:0:3", None);
    let err = e.step(&[0.0; 6]).unwrap_err().to_string();
    assert!(err.contains("before reset"), "{err}");
    e.reset(Some(0)).unwrap();
    let err = e.step(&[0.0; 5]).unwrap_err().to_string();
    assert!(err.contains("5 values") && err.contains("takes 6"), "{err}");
    let err = e.step(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).unwrap_err().to_string();
    assert!(err.contains("action 2 is not finite"), "{err}");
    assert!(e.step(&[0.5; 6]).is_ok(), "the episode goes on after a refused action");

    let config = |task: &str, blob: Vec<u8>, observation| EnvConfig {
        task: Task::parse(task).unwrap(),
        delay: DelaySpec::parse("fixed:1", 10).unwrap(),
        max_delay: 10,
        observation,
        blob: Some(blob),
        force: false,
        action_noise: None,
        step_budget: None,
        time_limit: None,
    };
    let mut corrupt = SHIPPED_HALF_CHEETAH.to_vec();
    corrupt[100] ^= 0x40;
    let err = Env::new(config("half-cheetah", corrupt, ObservationKind::Belief)).err().unwrap();
    assert!(err.to_string().contains("CRC"), "{err}");
    let err = Env::new(config("hopper", SHIPPED_HALF_CHEETAH.to_vec(), ObservationKind::Belief))
        .err()
        .unwrap();
    assert!(err.to_string().contains("trained on half-cheetah, this run is hopper"), "{err}");
    let forced = EnvConfig {
        force: true,
        ..config("hopper", SHIPPED_HALF_CHEETAH.to_vec(), ObservationKind::Belief)
    };
    let err = Env::new(forced).err().unwrap();
    assert!(err.to_string().contains("hopper has 11 and 3"), "{err}");
    // Without a model the belief is firmware-sim's random-weight blob's (as `run`'s), and
    // the other kinds run no filter.
    let e = Env::new(EnvConfig { blob: None, ..config("hopper", vec![], ObservationKind::Belief) });
    assert!(e.unwrap().features_len() > 0);
    let e = Env::new(EnvConfig { blob: None, ..config("hopper", vec![], ObservationKind::Frames) });
    assert_eq!(e.unwrap().features_len(), 0);
    let policy = Policy::new(SHIPPED_HALF_CHEETAH).unwrap();
    let err = policy.act(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("length 3"), "{err}");
}
