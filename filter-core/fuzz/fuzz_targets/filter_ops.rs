//! Arbitrary call sequences into the delay filter (receive with any tick and values, advance
//! with any action, belief, reset, with or without a step budget), and the same frames into a
//! frame stack: never panics, beliefs stay finite, no tick exceeds its budget.
#![no_main]
use filter_core::writer;
use filter_core::{DelayFilter, Dims, FilterConfig, FrameStack, Model, Sampling};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

filter_core::model_dims! {
    /// Small fuzz model.
    pub struct Small { obs: 3, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

filter_core::model_dims! {
    /// Five stacked slots of Small's frames.
    pub struct Stacked { obs: 20, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

fn blob() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let mut buf = vec![0u8; 1 << 16];
        let n = writer::write_random_blob(&mut buf, Dims::of::<Small>(), 3, false, "fuzz").unwrap();
        buf.truncate(n);
        buf
    })
}

fuzz_target!(|data: &[u8]| {
    let model = Model::<Small>::from_blob(blob()).unwrap();
    let sampling = match data.first().copied().unwrap_or(0) % 3 {
        0 => Sampling::Sample,
        1 => Sampling::Mode,
        _ => Sampling::Probs,
    };
    // Bits 2-4 of the first byte: a step budget (0: none), bit 5: the surprise signal.
    let first = data.first().copied().unwrap_or(0);
    let max_steps_per_tick = match (first >> 2) & 7 {
        0 => None,
        b => Some(b as u32),
    };
    let surprise = first & 0x20 != 0;
    let config = FilterConfig { sampling, max_steps_per_tick, surprise, ..FilterConfig::default() };
    let mut f = DelayFilter::<Small, 4, 2>::new(&model, config);
    let budget = max_steps_per_tick.map_or(u32::MAX, |b| b.max(filter_core::MIN_STEP_BUDGET));
    let mut stack = FrameStack::<Stacked, 5>::new();
    let mut it = data.iter().skip(1);
    let val = |it: &mut std::iter::Skip<std::slice::Iter<u8>>| -> f32 {
        let b = [
            *it.next().unwrap_or(&0),
            *it.next().unwrap_or(&0),
            *it.next().unwrap_or(&0),
            *it.next().unwrap_or(&0),
        ];
        f32::from_le_bytes(b)
    };
    while let Some(op) = it.next() {
        match op % 5 {
            0 | 1 => {
                let rel = (*it.next().unwrap_or(&0) as i64) - 8;
                let tick = if op % 5 == 0 {
                    (f.now() as i64 + rel).max(0) as u64
                } else {
                    u64::MAX - rel.unsigned_abs()
                };
                let len = (*it.next().unwrap_or(&3) % 5) as usize;
                let v: Vec<f32> = (0..len).map(|_| val(&mut it)).collect();
                let _ = f.receive(tick, &v);
                let _ = stack.receive(tick, &v);
            }
            2 => {
                let len = (*it.next().unwrap_or(&2) % 4) as usize;
                let v: Vec<f32> = (0..len).map(|_| val(&mut it)).collect();
                if f.advance(&v).is_ok() {
                    assert!(stack.advance().is_ok());
                }
            }
            3 => {
                for p in f.belief() {
                    assert!(p.deter.iter().chain(p.stoch.iter()).all(|x| x.is_finite()));
                }
            }
            _ => {
                f.reset();
                stack.reset();
            }
        }
        assert_eq!(stack.now(), f.now());
        assert!(stack.stacked().iter().all(|v| v.is_finite()));
        assert!(f.kappa() <= f.now() + 1);
        let h = f.health();
        assert!(h.steps_this_tick <= budget, "{h:?}");
        assert!(h.lag <= f.now());
        assert!(h.surprise.is_none_or(|s| s.is_finite()));
    }
});
