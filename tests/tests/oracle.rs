//! The delay filter equals the brute-force reference on random delay patterns, bit for bit:
//! delays inside and beyond the window, loss, duplicates, bursts, future and NaN frames,
//! random arrival order, several window sizes, particle counts, sampling modes and both
//! recompute policies, and the step-budgeted filter's guarantee. 12,500 cases in all.

use da_tests::oracle::Oracle;
use da_tests::{Tiny, posterior_filter, random_blob, random_blob_as};
use filter_core::{DelayFilter, FilterConfig, Model, Recompute, Sampling, Vector};
use proptest::prelude::*;

/// One emitted frame: its delay (None = lost), whether a copy follows, and its values.
#[derive(Clone, Debug)]
struct Emission {
    delay: Option<u8>,
    dup_after: Option<u8>,
    obs: [f32; 3],
}

#[derive(Clone, Debug)]
struct Pattern {
    emissions: Vec<Emission>,
    actions: Vec<[f32; 2]>,
    /// Ticks with no deliveries at all (bus-off).
    burst: Option<(u8, u8)>,
    /// Per-tick arrival-order seeds.
    order: Vec<u32>,
    /// Ticks at which a junk frame (future / NaN / wrong length) is also handed in.
    junk: Vec<(u8, u8)>,
}

fn pattern(max_delay: u8) -> impl Strategy<Value = Pattern> {
    (1usize..36).prop_flat_map(move |ticks| {
        let emission = (
            prop_oneof![1 => Just(None), 8 => (0..=max_delay + 2).prop_map(Some)],
            prop_oneof![5 => Just(None), 1 => (0u8..4).prop_map(Some)],
            prop::array::uniform3(-3.0f32..3.0),
        )
            .prop_map(|(delay, dup_after, obs)| Emission { delay, dup_after, obs });
        (
            prop::collection::vec(emission, ticks),
            prop::collection::vec(prop::array::uniform2(-1.0f32..1.0), ticks),
            prop::option::of((0u8..36, 1u8..8)),
            prop::collection::vec(any::<u32>(), ticks),
            prop::collection::vec((0u8..36, 0u8..3), 0..4),
        )
            .prop_map(|(emissions, actions, burst, order, junk)| Pattern {
                emissions,
                actions,
                burst,
                order,
                junk,
            })
    })
}

/// Frames handed in during tick `t`, in the pattern's arrival order.
fn deliveries(p: &Pattern, t: usize) -> Vec<(u64, [f32; 3])> {
    if let Some((start, len)) = p.burst
        && (start as usize..start as usize + len as usize).contains(&t)
    {
        return Vec::new();
    }
    let mut out = Vec::new();
    for (tau, e) in p.emissions.iter().enumerate() {
        let Some(d) = e.delay else { continue };
        let first = tau + d as usize;
        let copy = e.dup_after.map(|g| first + g as usize);
        if first == t {
            out.push((tau as u64, e.obs));
        }
        if copy == Some(t) {
            out.push((tau as u64, e.obs));
        }
    }
    let seed = p.order[t] as usize;
    if !out.is_empty() {
        let n = out.len();
        out.rotate_left(seed % n);
        if seed & 1 == 1 {
            out.reverse();
        }
    }
    out
}

fn check<const D: usize, const K: usize>(
    p: &Pattern,
    sampling: Sampling,
    recompute: Recompute,
) -> Result<(), TestCaseError> {
    check_with::<D, K>(p, sampling, recompute, &random_blob::<Tiny>(11, false))
}

fn check_with<const D: usize, const K: usize>(
    p: &Pattern,
    sampling: Sampling,
    recompute: Recompute,
    blob: &[u8],
) -> Result<(), TestCaseError> {
    let model = Model::<Tiny>::from_blob(blob).expect("blob loads");
    let seed = 5;
    let mut filter = DelayFilter::<Tiny, D, K>::new(
        &model,
        FilterConfig { seed, sampling, recompute, ..FilterConfig::default() },
    );
    let mut oracle = Oracle::new(&model, D, seed, sampling);
    for t in 0..p.emissions.len() {
        for (tau, obs) in deliveries(p, t) {
            let _ = filter.receive(tau, &obs);
            oracle.receive(tau, &obs);
        }
        for (at, kind) in &p.junk {
            if *at as usize == t {
                let (tick, obs): (u64, Vec<f32>) = match kind {
                    0 => (t as u64 + 1, vec![0.5; 3]),
                    1 => (t as u64, vec![f32::NAN, 0.0, 0.0]),
                    _ => (t as u64, vec![0.0; 4]),
                };
                assert!(filter.receive(tick, &obs).is_err());
                oracle.receive(tick, &obs);
            }
        }
        let got = *filter.belief();
        let want = oracle.belief::<K>();
        prop_assert_eq!(got, want, "belief differs at tick {}", t);
        prop_assert_eq!(filter.kappa(), oracle.kappa(), "kappa differs at tick {}", t);
        filter.advance(&p.actions[t]).expect("valid action");
        oracle.advance(&p.actions[t]);
    }
    let c = filter.counters();
    prop_assert_eq!(c.received as usize, oracle.accepted().len());
    prop_assert_eq!(c.duplicate, oracle.duplicates());
    prop_assert_eq!(c.lost, oracle.lost());
    Ok(())
}

/// The budgeted filter (`max_steps_per_tick`): at every tick its belief equals the
/// brute-force belief given the frames handed in by tick `now - lag`, minus the frames the
/// budget dropped; no tick computes more than the budget; after a quiet spell the lag is 0;
/// and a budget that never binds gives the unbudgeted filter's beliefs bit for bit.
fn check_budgeted<const D: usize, const K: usize>(
    p: &Pattern,
    sampling: Sampling,
    budget: u32,
) -> Result<(), TestCaseError> {
    let blob = random_blob::<Tiny>(11, false);
    let model = Model::<Tiny>::from_blob(&blob).expect("blob loads");
    let seed = 5;
    let config = FilterConfig { seed, sampling, ..FilterConfig::default() };
    let budgeted = FilterConfig { max_steps_per_tick: Some(budget), surprise: true, ..config };
    let mut filter = DelayFilter::<Tiny, D, K>::new(&model, budgeted);
    let mut exact = DelayFilter::<Tiny, D, K>::new(&model, config);
    let mut oracle = Oracle::new(&model, D, seed, sampling);
    let mut seen = Vec::new(); // (tick, belief, lag)
    let mut dropped = std::collections::BTreeSet::new();
    let quiet = 2 * D + 4;
    let ticks = p.emissions.len();
    let mut max_lag = 0;
    for t in 0..ticks + quiet {
        let frames = if t < ticks { deliveries(p, t) } else { Vec::new() };
        for (tau, obs) in frames {
            let _ = filter.receive(tau, &obs);
            let _ = exact.receive(tau, &obs);
            oracle.receive(tau, &obs);
        }
        let before = filter.counters();
        let got = *filter.belief();
        let health = filter.health();
        let lag = health.lag;
        max_lag = max_lag.max(lag);
        seen.push((t as u64, got, lag));
        if budget as usize > D + 1 {
            // The budget never binds: the unbudgeted filter, bit for bit.
            prop_assert_eq!(lag, 0);
            prop_assert_eq!(got, *exact.belief(), "tick {}", t);
        }
        let action = if t < ticks { p.actions[t] } else { [0.25, -0.5] };
        filter.advance(&action).expect("valid action");
        exact.advance(&action).expect("valid action");
        oracle.advance(&action);
        let after = filter.counters();
        let steps = (after.ticks_recomputed - before.ticks_recomputed) as usize / K;
        prop_assert!(
            steps <= budget.max(filter_core::MIN_STEP_BUDGET) as usize,
            "tick {}: {} steps",
            t,
            steps
        );
        if after.budget_dropped > before.budget_dropped {
            // At most one tick leaves the window per advance: tick t - D.
            prop_assert_eq!(after.budget_dropped, before.budget_dropped + 1);
            dropped.insert(t as u64 - D as u64);
        }
    }
    for (t, got, lag) in &seen {
        let want = oracle.belief_given::<K>(*t, t - lag, &dropped);
        prop_assert_eq!(*got, want, "tick {} (lag {})", t, lag);
    }
    prop_assert_eq!(seen.last().map(|s| s.2), Some(0), "lag after the quiet spell");
    prop_assert!(max_lag as usize <= ticks + quiet);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1500, ..ProptestConfig::default() })]
    #[test]
    fn budgeted_d5_exact_given_lag(p in pattern(5), budget in 1u32..9) {
        check_budgeted::<5, 1>(&p, Sampling::Sample, budget)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 500, ..ProptestConfig::default() })]
    #[test]
    fn budgeted_d8_two_particles(p in pattern(8), budget in 1u32..12) {
        check_budgeted::<8, 2>(&p, Sampling::Sample, budget)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 500, ..ProptestConfig::default() })]
    #[test]
    fn budgeted_d3_probs(p in pattern(3), budget in 1u32..6) {
        check_budgeted::<3, 1>(&p, Sampling::Probs, budget)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
    #[test]
    fn d3_one_particle_sampled(p in pattern(3)) {
        check::<3, 1>(&p, Sampling::Sample, Recompute::Incremental)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
    #[test]
    fn d8_two_particles_sampled(p in pattern(8)) {
        check::<8, 2>(&p, Sampling::Sample, Recompute::Incremental)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    #[test]
    fn d1_mode_and_probs(p in pattern(1), probs in any::<bool>()) {
        let s = if probs { Sampling::Probs } else { Sampling::Mode };
        check::<1, 1>(&p, s, Recompute::Incremental)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]
    #[test]
    fn d0_no_window(p in pattern(0)) {
        check::<0, 1>(&p, Sampling::Sample, Recompute::Incremental)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1500, ..ProptestConfig::default() })]
    /// The same oracle with int8 weight matrices (the model is whatever the blob holds).
    #[test]
    fn d5_int8_weights_two_particles(p in pattern(5)) {
        let blob = random_blob_as::<Tiny>(11, false, filter_core::blob::Encoding::Int8Rows);
        check_with::<5, 2>(&p, Sampling::Sample, Recompute::Incremental, &blob)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]
    #[test]
    fn d5_paper_recompute_from_checkpoint(p in pattern(5)) {
        check::<5, 1>(&p, Sampling::Sample, Recompute::FromCheckpoint)?;
    }
}

/// With every frame on time the delay filter is the plain posterior filter.
#[test]
fn zero_delay_equals_posterior_filter() {
    let blob = random_blob::<Tiny>(3, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let obs: Vec<[f32; 3]> =
        (0..200).map(|t| [(t as f32 * 0.1).sin(), (t as f32 * 0.05).cos(), 0.3]).collect();
    let actions: Vec<[f32; 2]> = (0..200).map(|t| [(t as f32 * 0.2).sin(), 0.1]).collect();
    for sampling in [Sampling::Sample, Sampling::Mode, Sampling::Probs] {
        let want = posterior_filter::<Tiny, 2>(&model, &obs, &actions, sampling, 9);
        let mut f = DelayFilter::<Tiny, 10, 2>::new(
            &model,
            FilterConfig { seed: 9, sampling, ..FilterConfig::default() },
        );
        for t in 0..obs.len() {
            f.receive(t as u64, &obs[t]).unwrap();
            assert_eq!(*f.belief(), want[t], "tick {t}");
            assert_eq!(f.kappa(), t as u64 + 1);
            f.advance(&actions[t]).unwrap();
        }
        let c = f.counters();
        assert_eq!(
            (c.received, c.lost, c.ticks_recomputed),
            (200, 0, 400),
            "one step per tick per particle"
        );
    }
}

/// Incremental recompute does less work than the paper's recompute-from-checkpoint.
#[test]
fn incremental_recomputes_fewer_ticks() {
    let blob = random_blob::<Tiny>(3, false);
    let model = Model::<Tiny>::from_blob(&blob).unwrap();
    let mut inc = DelayFilter::<Tiny, 10, 1>::new(&model, FilterConfig::default());
    let mut full = DelayFilter::<Tiny, 10, 1>::new(
        &model,
        FilterConfig { recompute: Recompute::FromCheckpoint, ..FilterConfig::default() },
    );
    // Frames arrive on time, but every 7th is lost: kappa sticks at the lost tick until it
    // leaves the window, so the paper's filter recomputes up to 11 ticks each tick while the
    // incremental one recomputes only the new tick.
    for t in 0..100u64 {
        for f in [&mut inc, &mut full] {
            if t % 7 != 3 {
                f.receive(t, &[0.1; 3]).unwrap();
            }
            let _ = f.belief();
            f.advance(&[0.0; 2]).unwrap();
        }
    }
    assert_eq!(inc.features(), full.features());
    let (a, b) = (inc.counters().ticks_recomputed, full.counters().ticks_recomputed);
    assert!(a * 3 < b, "incremental {a} vs from-checkpoint {b}");
    assert_eq!(<[f32; 3] as Vector>::LEN, 3);
}
