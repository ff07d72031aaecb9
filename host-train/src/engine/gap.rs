//! The belief gap by age (forward only): how far a belief that has not seen the newest
//! frames is from the state it stands for, measured three ways on one replayed batch, so
//! that imagination's charge for stale frames can be set against the real one.
//!
//! - **filter**: the delay filter's belief at each row (rebuilt from the stored delays, as
//!   the imagination starts are) against the world model's posterior at that row, by the age
//!   of the newest frame the filter had (`t - newest usable tick`);
//! - **open loop**: the posterior at `t` rolled `a` prior steps with the replayed actions
//!   against the posterior at `t + a` (what the filter's prediction costs on real data);
//! - **imagined**: from the same posterior, a world and a belief rolled `a` prior steps with
//!   the same actions (the actor's, on the world) and different draws (what a belief branch
//!   in imagination charges when it is anchored at the imagined world's state).
//!
//! The distance is the mean absolute difference of the two states' decoded observations in
//! the decoder's space (`symlog((o - shift) / scale)`), per row.

use super::layers::{Layout, Net};
use super::tape::{Mat, Node, Tape, gather};
use super::world::{Latents, WorldStep, beliefs};
use crate::imagination::uniforms;
use crate::model::{HostModel, HostSampling};
use crate::replay::{Batch, BeliefKind};
use firmware_sim::rng::SimRng;

/// Sums of the per-row distances and their counts, by age `0..=d`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GapSums {
    /// Sum of the distances at each age.
    pub sum: Vec<f64>,
    /// Rows at each age.
    pub count: Vec<u64>,
}

impl GapSums {
    fn new(d: usize) -> GapSums {
        GapSums { sum: vec![0.0; d + 1], count: vec![0; d + 1] }
    }

    fn add(&mut self, age: usize, v: f64) {
        if age < self.sum.len() {
            self.sum[age] += v;
            self.count[age] += 1;
        }
    }

    /// Adds another batch's sums.
    pub fn merge(&mut self, o: &GapSums) {
        for (a, (s, c)) in o.sum.iter().zip(&o.count).enumerate() {
            self.sum[a] += s;
            self.count[a] += c;
        }
    }

    /// The mean at `age`, if any row had it.
    pub fn mean(&self, age: usize) -> Option<f64> {
        (self.count[age] > 0).then(|| self.sum[age] / self.count[age] as f64)
    }
}

/// The three gaps of one batch ([module docs](self)).
#[derive(Clone, Debug, PartialEq)]
pub struct BeliefGap {
    /// The delay filter's belief against the posterior, by the newest frame's age.
    pub filter: GapSums,
    /// The posterior rolled open-loop against the later posterior.
    pub open_loop: GapSums,
    /// Two imagined rolls from one posterior with the same actions, other draws.
    pub imagined: GapSums,
}

/// Decoded observations of the states `x` (rows of `deter ++ stoch`).
fn decode(n: &mut Net<'_, '_>, deter: &[f32], stoch: &[f32], rows: usize) -> Vec<f32> {
    let (tdim, zdim) = (n.d.deter as usize, n.d.stoch() as usize);
    let dn = n.t.leaf(rows, tdim, deter.to_vec());
    let zn = n.t.leaf(rows, zdim, stoch.to_vec());
    let feat = n.t.cat_cols(&[dn, zn]);
    let dec = n.head(feat, n.l.dec);
    n.t.value(dec).to_vec()
}

fn row_distance(a: &[f32], b: &[f32], width: usize) -> Vec<f64> {
    a.chunks_exact(width)
        .zip(b.chunks_exact(width))
        .map(|(x, y)| {
            x.iter().zip(y).map(|(p, q)| (p - q).abs() as f64).sum::<f64>() / width as f64
        })
        .collect()
}

/// One prior step of the states with `actions` (plain values), sampled with `u`: the
/// imagination's own step (`imagine::prior_step`).
fn step_with(
    n: &mut Net<'_, '_>,
    deter: Node,
    stoch: Node,
    actions: Vec<f32>,
    u: &[Vec<f32>],
) -> (Node, Node) {
    let rows = n.t.shape(deter).0;
    let a = n.t.leaf(rows, n.d.act as usize, actions);
    super::imagine::prior_step(n, deter, stoch, a, u)
}

/// The three gaps of `batch` for window `d`, from the world-model pass `wm` that ran with
/// `params` on it (forward only; draws from `rng`).
pub fn belief_gap(
    m: &HostModel,
    params: &[Mat],
    batch: &Batch,
    wm: &WorldStep,
    d: usize,
    rng: &mut SimRng,
) -> BeliefGap {
    let (b, len) = (batch.b, batch.len);
    let (tdim, zdim, odim, adim, groups) = (
        m.dims.deter as usize,
        m.dims.stoch() as usize,
        m.dims.obs as usize,
        m.dims.act as usize,
        m.dims.groups as usize,
    );
    let step = |i: usize, t: usize| &batch.steps[i * len + t];
    let tm = |i: usize, t: usize| t * b + i;
    let mut tape = Tape::new(params, vec![false; params.len()], 1);
    let mut n = Net { t: &mut tape, l: Layout::new(m), d: m.dims };
    let post_dec = decode(&mut n, &wm.post.deter, &wm.post.stoch, b * len);
    let post_row = |i: usize, t: usize| &post_dec[tm(i, t) * odim..(tm(i, t) + 1) * odim];

    // The filter's beliefs at every row, and each row's newest usable frame.
    let rows: Vec<usize> = (0..b * len).collect();
    let bel =
        beliefs(m, params, batch, wm, BeliefKind::Delayed(d as u32), HostSampling::Sample, &rows);
    let bel_dec = decode(&mut n, &bel.deter, &bel.stoch, b * len);
    let mut filter = GapSums::new(d);
    for i in 0..b {
        let mut start = 0;
        for t in 0..len {
            if step(i, t).is_first {
                start = t;
            }
            let newest = (start..=t).rev().find(|&tau| {
                step(i, tau).delay.is_some_and(|dl| dl as usize <= d && tau + dl as usize <= t)
            });
            let Some(newest) = newest else { continue };
            let row = i * len + t;
            let dist = row_distance(&bel_dec[row * odim..(row + 1) * odim], post_row(i, t), odim);
            filter.add(t - newest, dist[0]);
        }
    }

    // Starts with `d` more steps in the same episode: open-loop and imagined rolls.
    let starts: Vec<(usize, usize)> = (0..b)
        .flat_map(|i| (0..len.saturating_sub(d)).map(move |t| (i, t)))
        .filter(|&(i, t)| (t + 1..=t + d).all(|s| !step(i, s).is_first))
        .collect();
    let mut open_loop = GapSums::new(d);
    let mut imagined = GapSums::new(d);
    if starts.is_empty() {
        return BeliefGap { filter, open_loop, imagined };
    }
    let r = starts.len();
    let pick = |x: &Latents| Latents {
        deter: gather(&x.deter, tdim, starts.iter().map(|&(i, t)| tm(i, t))),
        stoch: gather(&x.stoch, zdim, starts.iter().map(|&(i, t)| tm(i, t))),
        n: r,
    };
    let s0 = pick(&wm.post);
    // Open loop on the replayed actions.
    let mut od = n.t.leaf(r, tdim, s0.deter.clone());
    let mut oz = n.t.leaf(r, zdim, s0.stoch.clone());
    for a in 1..=d {
        let acts: Vec<f32> =
            starts.iter().flat_map(|&(i, t)| step(i, t + a).prev_action.clone()).collect();
        let u = uniforms(rng, r, groups);
        (od, oz) = step_with(&mut n, od, oz, acts, &u);
        let (dv, zv) = (n.t.value(od).to_vec(), n.t.value(oz).to_vec());
        let dec = decode(&mut n, &dv, &zv, r);
        for (k, &(i, t)) in starts.iter().enumerate() {
            let dist = row_distance(&dec[k * odim..(k + 1) * odim], post_row(i, t + a), odim);
            open_loop.add(a, dist[0]);
        }
    }
    // Imagined: the actor acts on the world; world and belief take its actions.
    let (mut wd, mut wz) =
        (n.t.leaf(r, tdim, s0.deter.clone()), n.t.leaf(r, zdim, s0.stoch.clone()));
    let (mut bd, mut bz) = (n.t.leaf(r, tdim, s0.deter), n.t.leaf(r, zdim, s0.stoch));
    for a in 1..=d {
        let feat = n.t.cat_cols(&[wd, wz]);
        let y = n.head(feat, n.l.actor);
        let mean = n.t.narrow_cols(y, 0, adim);
        let mean = n.t.tanh(mean);
        let std = n.t.narrow_cols(y, adim, adim);
        let std = n.t.std_head(std);
        let (mv, sv) = (n.t.value(mean).to_vec(), n.t.value(std).to_vec());
        let acts: Vec<f32> =
            (0..r * adim).map(|k| (mv[k] + sv[k] * rng.normal() as f32).clamp(-1.0, 1.0)).collect();
        let uw = uniforms(rng, r, groups);
        let ub = uniforms(rng, r, groups);
        (wd, wz) = step_with(&mut n, wd, wz, acts.clone(), &uw);
        (bd, bz) = step_with(&mut n, bd, bz, acts, &ub);
        let (wdv, wzv) = (n.t.value(wd).to_vec(), n.t.value(wz).to_vec());
        let (bdv, bzv) = (n.t.value(bd).to_vec(), n.t.value(bz).to_vec());
        let wdec = decode(&mut n, &wdv, &wzv, r);
        let bdec = decode(&mut n, &bdv, &bzv, r);
        for dist in row_distance(&wdec, &bdec, odim) {
            imagined.add(a, dist);
        }
    }
    BeliefGap { filter, open_loop, imagined }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{snapshot, world_forward};
    use crate::replay::Replay;
    use firmware_sim::closed_loop::{RunConfig, run_recorded};
    use firmware_sim::models::default_blob;

    fn gap_under(delay: &str) -> BeliefGap {
        let cfg = RunConfig {
            episodes: 1,
            seed: 5,
            explore: true,
            time_limit: Some(300),
            ..RunConfig::new("half-cheetah", delay, 10).unwrap()
        };
        let blob = default_blob(17, 6);
        let (_, _, eps) = run_recorded(&blob, &cfg).unwrap();
        let mut r = Replay::default();
        r.push(&eps[0]);
        let m = HostModel::from_blob(&blob, 0).unwrap();
        let params = snapshot(&m).unwrap();
        let mut rng = SimRng::new(1, 0);
        let batch = r.sample(&mut rng, 4, 48).unwrap();
        let (_, _, wm) = world_forward(&m, &params, &batch, &mut rng, 1);
        belief_gap(&m, &params, &batch, &wm, 10, &mut rng)
    }

    #[test]
    fn fresh_frames_leave_no_filter_gap_and_rolls_drift() {
        let g = gap_under("fixed:0");
        // Every frame on time: the filter's belief is the posterior chain itself.
        assert_eq!(g.filter.count[0], 4 * 48);
        assert_eq!(g.filter.sum[0], 0.0);
        assert!(g.filter.count[1..].iter().all(|c| *c == 0));
        // Age 0 has no rolled figure; every later age has one, finite and positive.
        for s in [&g.open_loop, &g.imagined] {
            assert_eq!(s.mean(0), None);
            for a in 1..=10 {
                let v = s.mean(a).unwrap();
                assert!(v.is_finite() && v > 0.0, "age {a}: {v}");
            }
        }
    }

    #[test]
    fn stale_frames_spread_the_filter_over_ages() {
        let g = gap_under("uniform:0:10");
        let aged: Vec<usize> = (0..=10).filter(|&a| g.filter.count[a] > 0).collect();
        assert!(aged.len() >= 4 && aged.contains(&0), "{aged:?}");
        // A stale belief is not the posterior.
        assert!((1..=10).filter_map(|a| g.filter.mean(a)).all(|v| v > 0.0));
    }
}
