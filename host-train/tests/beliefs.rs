//! The batched delay-aware beliefs rebuilt from stored delays equal the host filter (which
//! equals filter-core, see parity.rs) fed the same frames at the same ticks.

use firmware_sim::closed_loop::{RunConfig, run_recorded};
use firmware_sim::models::default_blob;
use firmware_sim::rng::SimRng;
use host_train::model::{HostModel, HostSampling};
use host_train::reference::belief::{HostFilter, beliefs};
use host_train::reference::learn::world_loss;
use host_train::replay::{Batch, BeliefKind, Replay};

#[test]
fn batched_beliefs_equal_the_filter_on_stored_delays() {
    // Delays up to 12 against a window of 10: some frames arrive too late.
    let cfg = RunConfig {
        max_delay: 10,
        episodes: 2,
        seed: 8,
        explore: true,
        ..RunConfig::new("half-cheetah", "uniform:0:12", 12).unwrap()
    };
    let (_, _, episodes) = run_recorded(&default_blob(17, 6), &cfg).unwrap();
    let mut r = Replay::default();
    for e in &episodes {
        r.push(e);
    }
    let m = HostModel::from_blob(&default_blob(17, 6), 0).unwrap();
    // Two windows that start at episode starts (where the batch needs no approximation).
    let len = 40;
    let mut steps = r.steps[..len].to_vec();
    steps.extend(r.steps[1001..1001 + len].to_vec());
    assert!(steps[len].is_first);
    assert!(
        steps.iter().any(|s| s.delay.is_none())
            && steps.iter().any(|s| s.delay.is_some_and(|d| d > 3))
    );
    let batch = Batch { b: 2, len, steps };
    let out = world_loss(&m, &batch, &mut SimRng::new(0, 0)).unwrap();
    let bel = beliefs(
        &m,
        &batch,
        &out.pass(),
        BeliefKind::Delayed(10),
        HostSampling::Probs,
        &(0..2 * len).collect::<Vec<_>>(),
    )
    .unwrap();
    let feats = m.features(&bel).unwrap().to_vec2::<f32>().unwrap();
    let mut worst = 0f32;
    for i in 0..2 {
        let mut f = HostFilter::new(&m, 10, HostSampling::Probs);
        let rows = &batch.steps[i * len..(i + 1) * len];
        for t in 0..len {
            for (tau, s) in rows.iter().enumerate().take(t + 1) {
                if s.delay.is_some_and(|d| tau + d as usize == t) {
                    assert!(f.receive(tau as u64, &s.obs).unwrap());
                }
            }
            let x = f.belief().unwrap();
            let want = m.features(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (a, b) in feats[i * len + t].iter().zip(&want) {
                worst = worst.max((a - b).abs());
            }
            if t + 1 < len {
                f.advance(&rows[t + 1].prev_action).unwrap();
            }
        }
    }
    eprintln!("max |batched - filter| over 80 beliefs: {worst:e}");
    assert!(worst < 1e-4, "{worst}");
}

/// Rebuilding only some rows (the imagination starts, in any order, with repeats) gives
/// exactly those rows of the full rebuild, samples included.
#[test]
fn beliefs_of_chosen_rows_equal_those_rows_of_all() {
    let cfg = RunConfig {
        episodes: 1,
        seed: 3,
        explore: true,
        time_limit: Some(200),
        ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
    };
    let (_, _, episodes) = run_recorded(&default_blob(17, 6), &cfg).unwrap();
    let mut r = Replay::default();
    r.push(&episodes[0]);
    let m = HostModel::from_blob(&default_blob(17, 6), 0).unwrap();
    let batch = r.sample(&mut SimRng::new(4, 0), 4, 32).unwrap();
    let out = world_loss(&m, &batch, &mut SimRng::new(0, 0)).unwrap();
    let rebuild = |rows: &[usize]| {
        let kind = BeliefKind::Delayed(10);
        let x = beliefs(&m, &batch, &out.pass(), kind, HostSampling::Sample, rows).unwrap();
        m.features(&x).unwrap().to_vec2::<f32>().unwrap()
    };
    let all = rebuild(&(0..4 * 32).collect::<Vec<_>>());
    let chosen = [127, 3, 64, 3, 0, 95, 31, 32];
    let some = rebuild(&chosen);
    for (k, row) in chosen.iter().enumerate() {
        assert_eq!(some[k], all[*row], "row {row}");
    }
    // Rows differ from each other (the comparison is not trivially true).
    assert_ne!(all[3], all[64]);
}
