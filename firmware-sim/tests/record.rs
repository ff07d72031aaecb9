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
