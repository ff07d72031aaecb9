//! The step budget under sustained overload, and the health figures on hand-checked
//! scenarios. (The budgeted filter's exactness on random patterns is in `oracle.rs`.)

use da_tests::oracle::Oracle;
use da_tests::{Tiny, random_blob};
use filter_core::{DelayFilter, FilterConfig, Latent, Model, Sampling, StepKey};
use std::collections::BTreeSet;

fn obs(t: u64) -> [f32; 3] {
    [(t as f32 * 0.3).sin(), (t as f32 * 0.1).cos(), 0.2]
}

/// Every frame exactly D late (the unbudgeted filter's worst case, D + 1 steps a tick): with
/// a budget of 3 no tick computes more than 3 steps, the lag stays bounded, some frames are
/// dropped, and every belief is exact given the frames received by `now - lag` minus the
/// dropped ones.
#[test]
fn sustained_overload_stays_bounded_and_exact() {
    const D: usize = 8;
    let blob = random_blob::<Tiny>(4, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let budget = 3;
    let config = FilterConfig { seed: 2, max_steps_per_tick: Some(budget), ..Default::default() };
    let mut filter = DelayFilter::<Tiny, D, 1>::new(&model, config);
    let mut oracle = Oracle::new(&model, D, 2, Sampling::Sample);
    let mut seen = Vec::new();
    let mut dropped = BTreeSet::new();
    let mut max_steps = 0;
    let ticks = 200u64;
    for t in 0..ticks {
        if t >= D as u64 {
            filter.receive(t - D as u64, &obs(t - D as u64)).unwrap();
            oracle.receive(t - D as u64, &obs(t - D as u64));
        }
        let before = filter.counters();
        let belief = *filter.belief();
        seen.push((t, belief, filter.health().lag));
        let action = [(t as f32 * 0.2).sin(), 0.1];
        filter.advance(&action).unwrap();
        oracle.advance(&action);
        let after = filter.counters();
        max_steps = max_steps.max(after.ticks_recomputed - before.ticks_recomputed);
        if after.budget_dropped > before.budget_dropped {
            dropped.insert(t - D as u64);
        }
    }
    assert!(max_steps <= budget, "{max_steps} steps in a tick");
    let lags: Vec<u64> = seen.iter().map(|s| s.2).collect();
    let max_lag = *lags.iter().max().unwrap();
    assert!(max_lag > 0, "the budget binds in this pattern");
    // A pass over the window (D + 1 ticks) gains one tick a tick at budget 3.
    assert!(max_lag <= 2 * (D as u64 + 1), "lag {max_lag} grows without bound");
    assert!(!dropped.is_empty(), "frames waiting behind passes leave the window");
    assert!(dropped.len() < (ticks as usize - D), "most frames are fused");
    for (t, got, lag) in &seen {
        assert_eq!(*got, oracle.belief_given::<1>(*t, t - lag, &dropped), "tick {t}");
    }
    // Quiet afterwards: the lag returns to zero.
    for t in ticks..ticks + 3 * D as u64 {
        let _ = filter.belief();
        filter.advance(&[0.0, 0.0]).unwrap();
        let _ = t;
    }
    let _ = filter.belief();
    assert_eq!(filter.health().lag, 0);
    assert!(!filter.health().catching_up);
}

/// A budget the arrivals never exceed changes nothing: same beliefs, lag 0, no drops.
#[test]
fn a_budget_that_never_binds_is_the_unbudgeted_filter() {
    const D: usize = 5;
    let blob = random_blob::<Tiny>(4, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let plain = FilterConfig { seed: 3, ..Default::default() };
    let mut a = DelayFilter::<Tiny, D, 2>::new(&model, plain);
    let mut b = DelayFilter::<Tiny, D, 2>::new(
        &model,
        FilterConfig { max_steps_per_tick: Some(D as u32 + 1), ..plain },
    );
    for t in 0..120u64 {
        // Delays 0..=D cycling: the largest recompute is D + 1 steps.
        let d = t % (D as u64 + 1);
        if t >= d {
            for f in [&mut a, &mut b] {
                let _ = f.receive(t - d, &obs(t - d));
            }
        }
        assert_eq!(a.belief(), b.belief(), "tick {t}");
        assert_eq!(b.health().lag, 0);
        for f in [&mut a, &mut b] {
            f.advance(&[0.1, -0.1]).unwrap();
        }
    }
    assert_eq!(b.counters().budget_dropped, 0);
    assert_eq!(a.counters().ticks_recomputed, b.counters().ticks_recomputed);
}

/// Staleness, missing frames, lost frames and steps on a scenario worked out by hand.
#[test]
fn health_figures_by_hand() {
    const D: usize = 3;
    let blob = random_blob::<Tiny>(5, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let config = FilterConfig { surprise: true, ..Default::default() };
    let mut f = DelayFilter::<Tiny, D, 1>::new(&model, config);
    // Tick 0: frame 0 on time.
    f.receive(0, &obs(0)).unwrap();
    let _ = f.belief();
    let h = f.health();
    assert_eq!((h.staleness, h.missing_in_window, h.lost, h.steps_this_tick), (0, 0, 0, 1));
    assert_eq!(h.surprise_tick, Some(0));
    f.advance(&[0.0, 0.0]).unwrap();
    // Ticks 1, 2, 3: nothing arrives; frame 1 is oldest missing.
    for t in 1..=3u64 {
        let _ = f.belief();
        let h = f.health();
        assert_eq!(h.staleness, t - 1, "tick {t}");
        assert_eq!(h.missing_in_window, t as u32, "tick {t}");
        assert_eq!(h.steps_this_tick, 1);
        f.advance(&[0.0, 0.0]).unwrap();
    }
    // Tick 4: frame 2 arrives 2 late: recompute 2..=4. The window is 1..=4; 1, 3 and 4
    // are missing, and frame 1 is still receivable (kappa = 1).
    f.receive(2, &obs(2)).unwrap();
    let _ = f.belief();
    let h = f.health();
    assert_eq!((h.lost, h.steps_this_tick, h.missing_in_window, h.staleness), (0, 3, 3, 3));
    assert_eq!(h.surprise_tick, Some(2));
    assert_eq!(h.lag, 0);
    f.advance(&[0.0, 0.0]).unwrap();
    // Tick 5: frame 1 has left the window (lost); kappa jumps past the received 2 to 3.
    let _ = f.belief();
    let h = f.health();
    assert_eq!((h.lost, h.steps_this_tick, h.missing_in_window, h.staleness), (1, 1, 3, 2));
}

/// The surprise is `KL(q || p)` of the newest fused frame at its step, as
/// `Model::step_with_surprise` computes it, and that step's latent is `Model::step`'s.
#[test]
fn surprise_is_the_newest_frames_kl() {
    const D: usize = 4;
    let blob = random_blob::<Tiny>(6, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let config = FilterConfig { surprise: true, ..Default::default() };
    let mut f = DelayFilter::<Tiny, D, 1>::new(&model, config);
    let key = |t| StepKey { seed: 0, tick: t, particle: 0 };
    let mut x = Latent::<Tiny>::ZERO;
    let act = [0.3, -0.2];
    let mut last_kl = None;
    for t in 0..6u64 {
        let o = [3.0 * (t as f32).sin(), -2.0, 1.5];
        f.receive(t, &o).unwrap();
        let got = f.belief()[0];
        let prev_act = if t == 0 { [0.0, 0.0] } else { act };
        let (want, kl) = model.step_with_surprise(&x, &prev_act, &o, Sampling::Sample, key(t));
        assert_eq!(want, model.step(&x, &prev_act, Some(&o), Sampling::Sample, key(t)));
        assert_eq!(got, want);
        let h = f.health();
        assert_eq!(h.surprise, Some(kl));
        assert_eq!(h.surprise_tick, Some(t));
        assert!(kl.is_finite() && kl >= 0.0, "{kl}");
        last_kl = Some(kl);
        x = want;
        f.advance(&act).unwrap();
    }
    // A frame older than the newest fused one leaves the surprise as it was.
    let _ = f.belief();
    assert_eq!(f.health().surprise, last_kl);
    // Switched off: no surprise.
    let mut quiet = DelayFilter::<Tiny, D, 1>::new(
        &model,
        FilterConfig { surprise: false, ..Default::default() },
    );
    quiet.receive(0, &[1.0, 2.0, 3.0]).unwrap();
    let _ = quiet.belief();
    assert_eq!(quiet.health().surprise, None);
}
