//! Recorded episodes (host-train's replay data): complete, time-ordered, with the delay of
//! every observation as the filter saw it.

use firmware_sim::closed_loop::{RunConfig, run_recorded};
use firmware_sim::models::default_blob;

#[test]
fn recorded_episodes_carry_the_delays_the_filter_saw() {
    // Delays up to 12 against a window of 10: some frames arrive too late.
    let cfg = RunConfig {
        max_delay: 10,
        episodes: 3,
        seed: 4,
        explore: true,
        ..RunConfig::new("hopper", "uniform:0:12", 12).unwrap()
    };
    let (summary, rows, episodes) = run_recorded(&default_blob(11, 3), &cfg).unwrap();
    assert_eq!(episodes.len(), 3);
    let mut hist = std::collections::BTreeMap::<u64, u64>::new();
    for (e, s) in episodes.iter().zip(&summary.episodes) {
        let t = s.steps as usize;
        assert_eq!(
            (e.obs.len(), e.actions.len(), e.rewards.len(), e.delays.len()),
            (t + 1, t, t, t + 1)
        );
        assert_eq!(e.terminated, s.terminated);
        assert!((e.rewards.iter().sum::<f64>() - s.ret).abs() < 1e-9);
        assert!(e.delays.iter().flatten().all(|d| *d <= 10), "nothing beyond D");
        assert_eq!(e.delays[t], None, "the final observation is never sent");
        for (tau, d) in e.delays.iter().enumerate() {
            if let Some(d) = d
                && tau + (*d as usize) < t
            {
                *hist.entry(*d as u64).or_default() += 1;
            }
        }
    }
    // Inside the episodes the recorded delays are exactly the accepted frames' delays.
    assert_eq!(hist, summary.delay_histogram);
    assert!(episodes.iter().any(|e| e.delays.contains(&None)), "delays 11 and 12 are lost");
    assert_eq!(rows.len() as u64, summary.episodes.iter().map(|e| e.steps).sum::<u64>());
}

/// The summary's newest-frame age: a fixed delay gives that age on every tick after the
/// first frames; i.i.d. U{0,10} gives the law `P(age <= a) = 1 - prod_{i<=a} (1 - (i+1)/11)`
/// (mean about 2.85), and each tick's age is rebuilt from the recorded delays.
#[test]
fn the_newest_frames_age_follows_its_law() {
    let run = |delay: &str, episodes: usize| {
        let cfg = RunConfig {
            episodes,
            seed: 9,
            time_limit: Some(400),
            ..RunConfig::new("half-cheetah", delay, 10).unwrap()
        };
        run_recorded(&default_blob(17, 6), &cfg).unwrap()
    };
    let (fixed, _, _) = run("fixed:3", 2);
    let a = &fixed.newest_age;
    assert_eq!(a.none, 2 * 3, "three ticks per episode before the first frame");
    assert_eq!(a.histogram.keys().copied().collect::<Vec<_>>(), [3]);
    assert_eq!((a.mean, a.max), (3.0, 3));

    let (summary, _, episodes) = run("uniform:0:10", 10);
    // Each tick's age from the recorded delays: the newest tick whose frame has arrived.
    let mut hist = std::collections::BTreeMap::<u64, u64>::new();
    let mut none = 0;
    for e in &episodes {
        for t in 0..e.actions.len() {
            let newest = (0..=t).rev().find(|&j| e.delays[j].is_some_and(|d| j + d as usize <= t));
            match newest {
                Some(j) => *hist.entry((t - j) as u64).or_default() += 1,
                None => none += 1,
            }
        }
    }
    let a = &summary.newest_age;
    assert_eq!((&a.histogram, a.none), (&hist, none));
    let ticks: u64 = a.histogram.values().sum();
    let mut below = 0;
    let mut missing = 1.0;
    for age in 0..=6u64 {
        below += a.histogram.get(&age).copied().unwrap_or(0);
        missing *= 1.0 - (age as f64 + 1.0) / 11.0;
        let (got, want) = (below as f64 / ticks as f64, 1.0 - missing);
        assert!((got - want).abs() < 0.03, "P(age <= {age}) = {got:.3}, the law says {want:.3}");
    }
    assert!((a.mean - 2.85).abs() < 0.2, "mean age {}", a.mean);
}

/// Under a step budget the summary also gives the age of the newest frame the belief has
/// fused (received by `t - lag`): a budget that cannot bind gives the newest accepted frame's
/// age exactly; every frame D late at the smallest budget makes the filter lag, so the fused
/// frame is older; without a budget there is no such figure.
#[test]
fn the_newest_fused_frames_age_follows_the_budgets_lag() {
    let run = |budget: Option<u32>| {
        let cfg = RunConfig {
            episodes: 1,
            seed: 9,
            time_limit: Some(300),
            step_budget: budget,
            ..RunConfig::new("half-cheetah", "fixed:10", 10).unwrap()
        };
        run_recorded(&default_blob(17, 6), &cfg).unwrap().0
    };
    assert_eq!(run(None).newest_fused_age, None);
    let loose = run(Some(11));
    let f = loose.newest_fused_age.as_ref().expect("a budget reports it");
    assert_eq!((&f.histogram, f.none), (&loose.newest_age.histogram, loose.newest_age.none));
    let tight = run(Some(3));
    let f = tight.newest_fused_age.as_ref().unwrap();
    assert!(tight.health.as_ref().unwrap().max_lag > 0, "the budget binds");
    assert_eq!(tight.newest_age.mean, 10.0, "every accepted frame is 10 ticks old");
    assert!(f.mean > 10.0 && f.max > 10, "the fused frame lags: {f:?}");
    assert!(firmware_sim::summary::summary_text(&tight).contains("newest fused frame's age"));
}

/// Action noise (the paper's stochastic tasks): the plant gets the agent's action plus
/// Gaussian noise of variance alpha, clipped to the action range; the agent and the recorded
/// episode keep the action it chose. Same seed, same numbers; a bad variance is refused.
#[test]
fn action_noise_reaches_the_plant_only() {
    let run = |noise: Option<f64>| {
        let cfg = RunConfig {
            episodes: 1,
            seed: 4,
            explore: true,
            time_limit: Some(200),
            action_noise: noise,
            ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
        };
        run_recorded(&default_blob(17, 6), &cfg).unwrap()
    };
    let (plain, rows0, eps0) = run(None);
    let (noisy, rows1, eps1) = run(Some(0.6));
    let (again, _, _) = run(Some(0.6));
    assert_eq!(noisy.mean_return, again.mean_return, "same seed, same numbers");
    assert_ne!(plain.mean_return, noisy.mean_return);
    assert_eq!((plain.action_noise, noisy.action_noise), (None, Some(0.6)));
    // The first tick's observation is the reset's (same seed); the agent's first action is
    // the same (it has seen the same frames), the plant's differs.
    assert_eq!(eps0[0].actions[0], eps1[0].actions[0]);
    assert_ne!(rows0[0].action_0, rows1[0].action_0);
    // Applied actions stay in HalfCheetah's control range [-1, 1].
    assert!(rows1.iter().all(|r| (-1.0..=1.0).contains(&r.action_0)));
    for bad in [0.0, -0.5, f64::NAN, f64::INFINITY, 1e9] {
        let cfg = RunConfig {
            action_noise: Some(bad),
            ..RunConfig::new("half-cheetah", "fixed:0", 10).unwrap()
        };
        let e = run_recorded(&default_blob(17, 6), &cfg).unwrap_err().to_string();
        assert!(e.contains("--action-noise"), "{e}");
    }
}
