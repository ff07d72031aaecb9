//! Bad input to the filter: typed errors, state unchanged, counters, no panics.

use da_tests::{Tiny, random_blob};
use filter_core::{
    DelayFilter, FilterConfig, FrameError, FrameStack, Model, Receipt, RefModel, state_bytes,
};
use proptest::prelude::*;
use std::mem::size_of;

fn model(blob: &[u8]) -> Model<'_, Tiny> {
    Model::<Tiny>::from_blob(blob).unwrap()
}

/// Runs `ticks` ticks with the frame of each tick arriving on time, except `skip`.
fn run(f: &mut DelayFilter<'_, Tiny, 3, 1>, ticks: u64, skip: &[u64]) {
    for t in 0..ticks {
        if !skip.contains(&t) {
            f.receive(t, &[t as f32 * 0.1, 0.2, -0.3]).unwrap();
        }
        let _ = f.belief();
        f.advance(&[0.1, -0.1]).unwrap();
    }
}

#[test]
fn rejected_frames_leave_the_belief_unchanged() {
    let b = random_blob::<Tiny>(1, false);
    let m = model(&b);
    let mut clean = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    let mut noisy = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    run(&mut clean, 6, &[4]);
    run(&mut noisy, 6, &[4]);
    // now = 6; tick 4 is pending, ticks 0..=2 out of window.
    assert_eq!(noisy.receive(7, &[0.0; 3]), Err(FrameError::Future { tick: 7, now: 6 }));
    assert_eq!(noisy.receive(2, &[0.0; 3]), Err(FrameError::TooLate { tick: 2, oldest: 3 }));
    assert_eq!(noisy.receive(4, &[0.0; 2]), Err(FrameError::WrongLength { expected: 3, found: 2 }));
    assert_eq!(
        noisy.receive(4, &[0.0, f32::INFINITY, 0.0]),
        Err(FrameError::NonFinite { index: 1 })
    );
    assert_eq!(noisy.receive(4, &[f32::NAN; 3]), Err(FrameError::NonFinite { index: 0 }));
    assert_eq!(noisy.receive(5, &[9.0; 3]), Ok(Receipt::Duplicate));
    assert_eq!(noisy.receive(3, &[9.0; 3]), Ok(Receipt::Duplicate));
    assert_eq!(noisy.advance(&[0.0]), Err(FrameError::WrongLength { expected: 2, found: 1 }));
    assert_eq!(noisy.advance(&[f32::NAN, 0.0]), Err(FrameError::NonFinite { index: 0 }));
    assert_eq!(noisy.now(), 6);
    assert_eq!(noisy.belief(), clean.belief());
    assert_eq!(noisy.kappa(), clean.kappa());
    let c = noisy.counters();
    assert_eq!(
        (c.rejected_future, c.rejected_late, c.rejected_length, c.rejected_non_finite, c.duplicate),
        (1, 1, 2, 3, 2)
    );
    // The late frame of tick 4 still counts when it comes.
    assert_eq!(noisy.receive(4, &[0.4, 0.2, -0.3]), Ok(Receipt::Accepted));
    assert_ne!(noisy.belief(), clean.belief());
    assert_eq!(noisy.kappa(), 6, "ticks 0..=5 are all in; 6 is not yet");
}

#[test]
fn a_lost_tick_is_declared_once_and_its_frame_is_then_too_late() {
    let b = random_blob::<Tiny>(1, false);
    let m = model(&b);
    let mut f = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    run(&mut f, 4, &[0]);
    // Tick 0 could arrive up to tick 3; after advancing past 3 it is lost.
    assert_eq!(f.counters().lost, 1);
    assert_eq!(f.kappa(), 4);
    assert!(matches!(f.receive(0, &[0.0; 3]), Err(FrameError::TooLate { tick: 0, .. })));
    // During tick 3 it was still accepted.
    let mut g = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    run(&mut g, 3, &[0]);
    assert_eq!(g.receive(0, &[0.0; 3]), Ok(Receipt::Accepted));
    assert_eq!(g.counters().lost, 0);
}

#[test]
fn bus_off_burst_loses_the_window_and_recovers() {
    let b = random_blob::<Tiny>(1, false);
    let m = model(&b);
    let mut f = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    // 50 ticks with nothing at all, then frames again.
    for _ in 0..50 {
        let _ = f.belief();
        f.advance(&[0.0, 0.0]).unwrap();
    }
    assert_eq!(f.counters().lost, 47);
    assert_eq!(f.kappa(), 47);
    for t in 47..=50 {
        assert_eq!(f.receive(t, &[0.0; 3]), Ok(Receipt::Accepted));
    }
    assert_eq!(f.kappa(), 51);
    assert!(f.belief().iter().all(|p| p.deter.iter().all(|v| v.is_finite())));
}

#[test]
fn reset_clears_everything() {
    let b = random_blob::<Tiny>(1, false);
    let m = model(&b);
    let mut f = DelayFilter::<Tiny, 3, 1>::new(&m, FilterConfig::default());
    let fresh = *f.belief();
    run(&mut f, 10, &[5]);
    f.reset();
    assert_eq!((f.now(), f.kappa()), (0, 0));
    assert_eq!(f.counters(), Default::default());
    assert_eq!(*f.belief(), fresh);
}

#[test]
fn state_size_matches_the_documented_formula() {
    assert_eq!(size_of::<DelayFilter<'static, Tiny, 0, 1>>(), state_bytes::<Tiny, 0, 1>());
    assert_eq!(size_of::<DelayFilter<'static, Tiny, 3, 1>>(), state_bytes::<Tiny, 3, 1>());
    assert_eq!(size_of::<DelayFilter<'static, Tiny, 8, 2>>(), state_bytes::<Tiny, 8, 2>());
    assert_eq!(size_of::<DelayFilter<'static, Tiny, 5, 4>>(), state_bytes::<Tiny, 5, 4>());
    assert_eq!(
        size_of::<DelayFilter<'static, RefModel, 10, 1>>(),
        state_bytes::<RefModel, 10, 1>()
    );
    assert_eq!(
        size_of::<DelayFilter<'static, RefModel, 20, 1>>(),
        state_bytes::<RefModel, 20, 1>()
    );
    assert_eq!(
        size_of::<DelayFilter<'static, RefModel, 20, 4>>(),
        state_bytes::<RefModel, 20, 4>()
    );
}

#[derive(Clone, Debug)]
enum Op {
    Receive(u64, Vec<f32>),
    ReceiveRel(i8, Vec<f32>),
    Advance(Vec<f32>),
    Belief,
    Reset,
}

fn value() -> BoxedStrategy<f32> {
    prop_oneof![8 => -1e3f32..1e3, 1 => Just(f32::NAN), 1 => Just(f32::INFINITY), 1 => Just(f32::MAX), 1 => Just(-0.0)].boxed()
}

fn op() -> impl Strategy<Value = Op> {
    let vec = prop::collection::vec(value(), 0..5);
    prop_oneof![
        1 => (any::<u64>(), vec.clone()).prop_map(|(t, v)| Op::Receive(t, v)),
        6 => (-6i8..3, prop::collection::vec(value(), 3)).prop_map(|(t, v)| Op::ReceiveRel(t, v)),
        4 => prop::collection::vec(value(), 1..4).prop_map(Op::Advance),
        2 => Just(Op::Belief),
        1 => Just(Op::Reset),
    ]
}

filter_core::model_dims! {
    /// Four stacked slots of Tiny's 3-element frames.
    struct Stacked4 { obs: 16, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

filter_core::model_dims! {
    /// Three stacked slots of 2-element frames.
    struct Stacked3 { obs: 9, act: 1, deter: 4, groups: 2, classes: 3, hidden: 4 }
}

#[test]
fn stack_refusals_leave_it_unchanged() {
    let mut s = FrameStack::<Stacked3, 3>::new();
    s.receive(0, &[1.0, 1.0]).unwrap();
    let before = *s.stacked();
    assert_eq!(s.receive(1, &[0.0, 0.0]), Err(FrameError::Future { tick: 1, now: 0 }));
    assert_eq!(s.receive(0, &[0.0]), Err(FrameError::WrongLength { expected: 2, found: 1 }));
    assert_eq!(s.receive(0, &[f32::NAN, 0.0]), Err(FrameError::NonFinite { index: 0 }));
    assert_eq!(s.receive(0, &[5.0, 5.0]), Ok(Receipt::Duplicate));
    assert_eq!(s.stacked(), &before);
    assert_eq!(s.oldest_missing_age(), None);
    s.advance().unwrap();
    assert_eq!(s.oldest_missing_age(), Some(0));
    assert!(s.received(1) && !s.received(0) && !s.received(3) && !s.received(usize::MAX));
    s.receive(1, &[2.0, 2.0]).unwrap();
    assert_eq!(s.oldest_missing_age(), None);
    s.reset();
    s.receive(0, &[1.0, 1.0]).unwrap();
    for _ in 0..3 {
        s.advance().unwrap();
    }
    // Frame 0 has aged out: slots are empty again, and tick 0 is now too old.
    assert_eq!(s.stacked(), &[0.0; 9]);
    assert_eq!(s.receive(0, &[1.0, 1.0]), Err(FrameError::TooLate { tick: 0, oldest: 1 }));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1500, ..ProptestConfig::default() })]
    /// Any sequence of calls with any arguments: no panic, finite beliefs, tick invariants.
    #[test]
    fn arbitrary_call_sequences_never_panic(ops in prop::collection::vec(op(), 0..80)) {
        let b = random_blob::<Tiny>(1, false);
        let m = model(&b);
        let mut f0 = DelayFilter::<Tiny, 0, 1>::new(&m, FilterConfig::default());
        let mut f3 = DelayFilter::<Tiny, 3, 2>::new(&m, FilterConfig::default());
        let mut stack = FrameStack::<Stacked4, 4>::new();
        for op in &ops {
            match op {
                Op::Receive(t, v) => {
                    let _ = f0.receive(*t, v);
                    let _ = f3.receive(*t, v);
                    let _ = stack.receive(*t, v);
                }
                Op::ReceiveRel(d, v) => {
                    let t = (f3.now() as i64 + *d as i64).max(0) as u64;
                    let _ = f3.receive(t, v);
                    let _ = stack.receive(t, v);
                    let t = (f0.now() as i64 + *d as i64).max(0) as u64;
                    let _ = f0.receive(t, v);
                }
                Op::Advance(a) => {
                    let a2 = [a[0], *a.get(1).unwrap_or(&0.0)];
                    let _ = f0.advance(&a2);
                    for a in [&a2[..], a] {
                        if f3.advance(a).is_ok() {
                            stack.advance().unwrap();
                        }
                    }
                }
                Op::Belief => {
                    prop_assert!(f3.belief().iter().all(|p| p.deter.iter().chain(p.stoch.iter()).all(|v| v.is_finite())));
                    let _ = f0.belief();
                }
                Op::Reset => { f0.reset(); f3.reset(); stack.reset(); }
            }
            // The stack holds finite values, 0/1 flags, and zeros in every empty slot.
            prop_assert_eq!(stack.now(), f3.now());
            for slot in stack.stacked().chunks(4) {
                prop_assert!(slot.iter().all(|v| v.is_finite()));
                prop_assert!(slot[3] == 1.0 || (slot[3] == 0.0 && slot[..3] == [0.0; 3]));
            }
            prop_assert!(f3.kappa() <= f3.now() + 1 && f3.kappa() + 3 >= f3.now());
            prop_assert!(f0.kappa() <= f0.now() + 1 && f0.kappa() >= f0.now());
        }
    }
}
