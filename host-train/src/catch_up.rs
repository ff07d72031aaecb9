//! The delay filter's catch-up under a step budget, replayed on a belief branch's arrivals.
//!
//! With `FilterConfig::max_steps_per_tick` set, filter-core's filter publishes at tick `t` the
//! unbudgeted belief given the frames received by `t - lag` minus the frames the budget
//! dropped (filter-core's *Step budget* guarantee). Which ticks lag and which frames drop
//! depends on the arrivals alone, not on the weights, so [`trace`] runs filter-core's own
//! filter on a placeholder model of the smallest dims ([`Probe`]) over the arrivals and reads
//! its health figures: the rule a deployed filter follows, not a restatement of it.

use filter_core::{DelayFilter, FilterConfig, MIN_STEP_BUDGET, Model, Sampling};
use std::sync::OnceLock;

filter_core::model_dims! {
    /// The smallest model filter-core runs: the catch-up schedule depends on the arrivals
    /// only, so the probe's weights (random) never matter.
    pub struct Probe { obs: 1, act: 1, deter: 1, groups: 1, classes: 2, hidden: 1 }
}

/// The catch-up lag and the dropped frames of a budgeted filter on one set of arrivals.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CatchUp {
    /// `lag[t]`: the filter's belief at tick `t` is exact given the frames received by
    /// `t - lag[t]` (filter-core's `Health::lag`).
    pub lag: Vec<u64>,
    /// `dropped[j]`: the frame of tick `j` was accepted and never fused (it left the window
    /// behind a catch-up pass); such a frame is in no belief.
    pub dropped: Vec<bool>,
}

/// Whether a budget can bind in window `d`: the unbudgeted filter computes at most `d + 1`
/// steps a tick, so a budget of at least that never does (budgets below
/// [`MIN_STEP_BUDGET`] are raised to it, as the filter does).
pub fn binds(budget: u32, d: u32) -> bool {
    budget.max(MIN_STEP_BUDGET) <= d
}

/// The probe model, loaded once (a trace runs per imagination start, many times an update).
fn probe() -> &'static Model<'static, Probe> {
    static BLOB: OnceLock<Vec<u8>> = OnceLock::new();
    static MODEL: OnceLock<Model<'static, Probe>> = OnceLock::new();
    MODEL.get_or_init(|| {
        let blob = BLOB.get_or_init(|| {
            let dims = filter_core::Dims::of::<Probe>();
            firmware_sim::models::write_to_vec(|out| {
                filter_core::writer::write_random_blob(out, dims, 1, false, "catch-up probe")
            })
            .expect("the probe blob is written")
        });
        Model::from_blob(blob).expect("the probe blob loads")
    })
}

/// Runs filter-core's filter with window `d` and step budget `budget` over ticks
/// `0..arrival.len()`, the frame of tick `j` handed in during tick `arrival[j]` (`None`:
/// never), in the closed loop's order (a tick's frames, then its belief, then the action).
/// A frame the filter refuses (beyond the window) counts as never arrived, as it does there.
///
/// # Panics
/// If `d` is not a window firmware-sim compiles (`firmware_sim::models::SUPPORTED_D`).
pub fn trace(arrival: &[Option<u64>], d: u32, budget: u32) -> CatchUp {
    let model = probe();
    macro_rules! windows {
        ($($w:literal)*) => {
            match d {
                $($w => run::<$w>(model, arrival, budget),)*
                _ => panic!("window D = {d} is not one firmware-sim compiles"),
            }
        };
    }
    windows!(0 1 2 3 5 10 15 20 30 40)
}

fn run<const D: usize>(model: &Model<'_, Probe>, arrival: &[Option<u64>], budget: u32) -> CatchUp {
    let n = arrival.len();
    let config = FilterConfig {
        max_steps_per_tick: Some(budget),
        sampling: Sampling::Mode,
        ..FilterConfig::default()
    };
    let mut filter = DelayFilter::<Probe, D, 1>::new(model, config);
    let mut landing: Vec<Vec<u64>> = vec![Vec::new(); n];
    for (j, a) in arrival.iter().enumerate() {
        if let Some(a) = a.filter(|&a| (a as usize) < n) {
            landing[a as usize].push(j as u64);
        }
    }
    let mut lag = vec![0u64; n];
    let mut dropped = vec![false; n];
    for (t, frames) in landing.iter().enumerate() {
        for &j in frames {
            // Refused (too late, duplicate): not in any belief, as on the device.
            let _ = filter.receive(j, &[0.0]);
        }
        let _ = filter.belief();
        lag[t] = filter.health().lag;
        let before = filter.counters().budget_dropped;
        filter.advance(&[0.0]).expect("a replayed window stays far below the tick limit");
        // At the end of tick t only tick t - D leaves the window, so at most one frame drops.
        if filter.counters().budget_dropped > before
            && let Some(j) = t.checked_sub(D)
        {
            dropped[j] = true;
        }
    }
    CatchUp { lag, dropped }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_that_cannot_bind_never_lags() {
        // Delays cycling 0..=D: the unbudgeted filter's largest tick is D + 1 steps.
        let d = 5u32;
        let arrival: Vec<Option<u64>> = (0..60u64).map(|j| Some(j + j % 6)).collect();
        assert!(!binds(d + 1, d));
        let c = trace(&arrival, d, d + 1);
        assert!(c.lag.iter().all(|&l| l == 0));
        assert!(c.dropped.iter().all(|&x| !x));
    }

    #[test]
    fn every_frame_d_late_at_budget_three_lags_and_drops() {
        // The unbudgeted filter's worst case (D + 1 steps every tick) at the smallest budget:
        // the lag binds, stays bounded, and frames waiting behind passes are dropped.
        let d = 10u32;
        let arrival: Vec<Option<u64>> = (0..200u64).map(|j| Some(j + d as u64)).collect();
        assert!(binds(3, d));
        let c = trace(&arrival, d, 3);
        let max = *c.lag.iter().max().unwrap();
        assert!(max > 0, "the budget binds");
        assert!(max <= 2 * (d as u64 + 1), "lag {max} bounded");
        let drops = c.dropped.iter().filter(|&&x| x).count();
        assert!(drops > 0 && drops < 190, "{drops} dropped");
        // Only frames that arrived can drop; the last D never left the window.
        assert!(c.dropped[190..].iter().all(|&x| !x));
        // A budget below the minimum is the minimum.
        assert_eq!(trace(&arrival, d, 1), c);
    }

    #[test]
    fn never_arrived_and_beyond_the_run_are_not_received() {
        let d = 10u32;
        // Frame 3 never arrives; frame 4 lands after the run's end.
        let mut arrival: Vec<Option<u64>> = (0..12u64).map(Some).collect();
        arrival[3] = None;
        arrival[4] = Some(40);
        let c = trace(&arrival, d, 3);
        assert!(c.lag.iter().all(|&l| l == 0), "fresh frames: at most 1 step a tick");
        assert!(c.dropped.iter().all(|&x| !x));
    }
}
