//! The `stack` baseline: the stacked inputs host-train rebuilds from stored delays equal what
//! filter-core's `FrameStack` held on the device at every tick.

use filter_core::FrameStack;
use filter_core::Input;
use firmware_sim::closed_loop::{Agent, RunConfig, run_recorded};
use firmware_sim::models::{Stack17x6W11, default_stack_blob};
use firmware_sim::rng::SimRng;
use host_train::replay::{Replay, stacked_at};

#[test]
fn rebuilt_stacks_equal_the_device_frame_stack() {
    // Delays up to 12 against a window of 10: some frames arrive too late and never count.
    let cfg = RunConfig {
        max_delay: 10,
        episodes: 2,
        seed: 5,
        explore: true,
        agent: Agent::Stack,
        time_limit: Some(300),
        ..RunConfig::new("half-cheetah", "uniform:0:12", 12).unwrap()
    };
    let (summary, _, episodes) = run_recorded(&default_stack_blob(17, 6, 11), &cfg).unwrap();
    assert!(summary.frames.lost > 0, "some frames beyond the window");
    let mut r = Replay::default();
    for e in &episodes {
        r.push(e);
    }
    let mut offset = 0;
    for e in &episodes {
        // Replay the arrivals the delays record into the device's stack.
        let mut stack = FrameStack::<Stack17x6W11, 11>::new();
        for t in 0..e.obs.len() {
            for (tau, d) in e.delays.iter().enumerate() {
                if d.is_some_and(|d| tau + d as usize == t) {
                    stack.receive(tau as u64, &e.obs[tau]).unwrap();
                }
            }
            let host = stacked_at(&r.steps, offset + t, 11);
            assert_eq!(
                host.as_slice(),
                stack.stacked().as_slice(),
                "episode at {offset}, tick {t}"
            );
            stack.advance().unwrap();
        }
        offset += e.obs.len();
    }
    // Sampled windows carry the same stacks, on time.
    let batch = r.sample_as(&mut SimRng::new(1, 2), 4, 16, Input::Stack { window: 11 }).unwrap();
    for s in &batch.steps {
        assert_eq!(s.obs.len(), 11 * 18);
        assert_eq!(s.delay, Some(0));
    }
    let flags = |v: &[f32]| v.chunks(18).filter(|c| c[17] == 1.0).count();
    assert!(batch.steps.iter().any(|s| flags(&s.obs) > 5), "older slots are filled");
}
