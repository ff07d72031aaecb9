//! `host-train diagnose`: what a trained run's actor-critic sees in imagination, on batches
//! of its own replay at its last checkpoint. Two figures the delay-aware imagination is
//! judged by when it misses its targets:
//! - **the critic's error by the belief's age**: the trained critic's value against the
//!   lambda-return it learns, `(V - R) / S` in units of the return scale, weighted as its loss
//!   weighs them, grouped by the age of the newest frame the actor's belief is anchored at
//!   (a plain run has no branch: one row);
//! - **the actor's gradient by path** (backprop actor with the belief branch): the gradient's
//!   norm with the branch (`full`), with the branch detached (`world`: the return reaches the
//!   actor through the world's dynamics only), and their difference (`belief`: what the
//!   branch adds), with the cosine between the two paths;
//! - **how consistent each path is from batch to batch**: the norm of the mean gradient over
//!   the batches over the mean of their norms (1: every batch points the same way; about
//!   `1 / sqrt(batches)` for directions that are noise), for every run's actor gradient and,
//!   with the branch, for each path.
//!
//! Nothing of the run changes ([`Trainer::probe_steps`]); one seed gives one table.

use crate::engine::{AcStep, AgeBucket, AgeError};
use crate::error::{Result, TrainError};
use crate::imagination::ImagMode;
use crate::train::Trainer;
use firmware_sim::rng::SimRng;
use serde::Serialize;
use std::path::Path;

/// Most batches of one diagnosis.
pub const MAX_BATCHES: usize = 10_000;

/// One age's figures.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct AgeRow {
    /// The belief's age (`age-N`, `no-frame`: the filter's belief while nothing arrived,
    /// `no-branch`: the actor acts on the world).
    pub bucket: String,
    /// Imagined steps of this age.
    pub steps: usize,
    /// Their share of the critic loss's weight.
    pub weight_share: f64,
    /// Weighted mean of `(V - R) / S`.
    pub mean_error: f64,
    /// Weighted mean of `|V - R| / S`.
    pub mean_abs_error: f64,
}

/// The actor's gradient norms by path, means over the batches.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PathNorms {
    /// Both paths.
    pub full: f64,
    /// Through the world's dynamics only (branch detached).
    pub world: f64,
    /// What the belief branch adds (`full - world`).
    pub belief: f64,
    /// Cosine between the world and the belief paths.
    pub cosine: f64,
}

/// How consistent the actor's gradient is from batch to batch: `|mean g| / mean |g|` over
/// the batches ([module docs](self)).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Consistency {
    /// The actor's gradient (both paths where there are two).
    pub full: f64,
    /// Through the world's dynamics only (with the belief branch).
    pub world: Option<f64>,
    /// What the belief branch adds (with the belief branch).
    pub belief: Option<f64>,
    /// The figure's value for directions that are noise, `1 / sqrt(batches)`.
    pub noise_level: f64,
}

/// Sums one path's gradients over batches: their sum and the sum of their norms (the mean
/// norm of [`PathNorms`] and the consistency of [`Consistency`] both come from it).
#[derive(Default)]
struct PathSum {
    sum: Vec<f64>,
    norms: f64,
}

impl PathSum {
    /// Adds one batch's gradient; returns its norm.
    fn add(&mut self, g: &[f64]) -> f64 {
        if self.sum.is_empty() {
            self.sum = vec![0.0; g.len()];
        }
        for (s, g) in self.sum.iter_mut().zip(g) {
            *s += g;
        }
        let n = norm(g);
        self.norms += n;
        n
    }

    /// `|sum g| / sum |g|` (= `|mean g| / mean |g|`); 0 for gradients that are all zero.
    fn consistency(&self) -> f64 {
        if self.norms > 0.0 { norm(&self.sum) / self.norms } else { 0.0 }
    }
}

/// The diagnosis of one run.
#[derive(Clone, Debug, Serialize)]
pub struct Diagnosis {
    /// The run folder.
    pub run: String,
    /// Its imagination.
    pub imagination: String,
    /// Environment steps at its last checkpoint.
    pub env_steps: u64,
    /// Batches replayed.
    pub batches: usize,
    /// Seed of the batches and draws.
    pub seed: u64,
    /// The critic's error by the belief's age.
    pub critic_by_age: Vec<AgeRow>,
    /// The actor's gradient by path (backprop actor with the belief branch only).
    pub actor_gradient: Option<PathNorms>,
    /// Why there is no gradient by path, if there is none.
    pub no_paths: Option<String>,
    /// How consistent the actor's gradient is from batch to batch, by path.
    pub actor_consistency: Consistency,
}

fn bucket_name(b: AgeBucket) -> String {
    match b {
        AgeBucket::Age(a) => format!("age-{a}"),
        AgeBucket::NoFrame => "no-frame".into(),
        AgeBucket::NoBranch => "no-branch".into(),
    }
}

/// The actor's gradient as one flat vector (every `actor.` parameter in order).
fn actor_gradient(t: &Trainer, step: &AcStep) -> Vec<f64> {
    t.model
        .names
        .iter()
        .zip(&step.grads)
        .filter(|(n, _)| n.starts_with("actor."))
        .flat_map(|(_, g)| g.iter().flatten().map(|v| *v as f64))
        .collect()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Loads the run's last checkpoint and measures ([module docs](self)).
pub fn run(dir: &Path, batches: usize, seed: u64) -> Result<Diagnosis> {
    if !(1..=MAX_BATCHES).contains(&batches) {
        return Err(TrainError::BadSetting(format!(
            "--batches {batches}: takes 1 to {MAX_BATCHES}"
        )));
    }
    let t = Trainer::load(dir, None)?;
    let mut imag = t.cfg.imagination();
    imag.critic_by_age = true;
    let paths = imag.mode == ImagMode::Belief && imag.backprop && !imag.detach_belief;
    let no_paths = (!paths).then(|| {
        if imag.mode != ImagMode::Belief {
            "no belief branch: the actor acts on the imagined world".to_string()
        } else if !imag.backprop {
            "REINFORCE: the branch is off the tape, the gradient has one path".to_string()
        } else {
            "the run's branch is detached: the gradient has one path".to_string()
        }
    });
    let mut rng = SimRng::new(seed, 0xD1A6_0515);
    let mut by_age = std::collections::BTreeMap::<AgeBucket, AgeError>::new();
    let mut cosines = 0f64;
    // With paths, the detached twin on the same world step, starts and draws.
    let detached = crate::imagination::ImagConfig { detach_belief: true, ..imag };
    let imags = if paths { vec![imag, detached] } else { vec![imag] };
    let (mut full_sum, mut world_sum, mut belief_sum) =
        (PathSum::default(), PathSum::default(), PathSum::default());
    for _ in 0..batches {
        let batch = t
            .replay
            .sample_as(&mut rng, t.cfg.batch, t.cfg.seq_len, t.model.input)
            .ok_or_else(|| {
                TrainError::BadRun(format!(
                    "{}: its replay holds {} steps, fewer than one sequence of {}",
                    dir.display(),
                    t.replay.len(),
                    t.cfg.seq_len
                ))
            })?;
        let steps = t.probe_steps(&batch, &imags, &mut rng)?;
        let full = &steps[0];
        for e in &full.critic_by_age {
            by_age.entry(e.bucket).and_modify(|s| s.add(e)).or_insert(*e);
        }
        let g = actor_gradient(&t, full);
        full_sum.add(&g);
        if let Some(world) = steps.get(1) {
            let w = actor_gradient(&t, world);
            let b: Vec<f64> = g.iter().zip(&w).map(|(g, w)| g - w).collect();
            let (nw, nb) = (world_sum.add(&w), belief_sum.add(&b));
            let dot: f64 = w.iter().zip(&b).map(|(w, b)| w * b).sum();
            cosines += if nw > 0.0 && nb > 0.0 { dot / (nw * nb) } else { 0.0 };
        }
    }
    let total: f64 = by_age.values().map(|e| e.weight).sum();
    let critic_by_age = by_age
        .values()
        .map(|e| {
            let (mean_error, mean_abs_error) = e.means();
            AgeRow {
                bucket: bucket_name(e.bucket),
                steps: e.steps,
                weight_share: e.weight / total,
                mean_error,
                mean_abs_error,
            }
        })
        .collect();
    let n = batches as f64;
    Ok(Diagnosis {
        run: dir.display().to_string(),
        imagination: t.cfg.imagination.name().into(),
        env_steps: t.env_steps,
        batches,
        seed,
        critic_by_age,
        actor_gradient: paths.then(|| PathNorms {
            full: full_sum.norms / n,
            world: world_sum.norms / n,
            belief: belief_sum.norms / n,
            cosine: cosines / n,
        }),
        no_paths,
        actor_consistency: Consistency {
            full: full_sum.consistency(),
            world: paths.then(|| world_sum.consistency()),
            belief: paths.then(|| belief_sum.consistency()),
            noise_level: 1.0 / n.sqrt(),
        },
    })
}

/// The diagnosis as tables.
pub fn text(d: &Diagnosis) -> String {
    let mut s = format!(
        "diagnosis of {} (imagination {}, {} env steps; {} batches, seed {})\n\
         the trained critic against its lambda-return, (V - R) / S, by the belief's age\n\
         age        steps  weight  mean error  mean |error|\n",
        firmware_sim::printable::escaped(&d.run),
        d.imagination,
        d.env_steps,
        d.batches,
        d.seed
    );
    for r in &d.critic_by_age {
        s += &format!(
            "{:<9} {:>6}  {:>6.3}  {:>10.4}  {:>12.4}\n",
            r.bucket, r.steps, r.weight_share, r.mean_error, r.mean_abs_error
        );
    }
    match (&d.actor_gradient, &d.no_paths) {
        (Some(g), _) => {
            s += &format!(
                "actor gradient norm by path (mean over batches): full {:.4e}, world {:.4e}, belief {:.4e} (belief / world {:.2}), cosine(world, belief) {:.3}\n",
                g.full,
                g.world,
                g.belief,
                g.belief / g.world,
                g.cosine
            );
        }
        (None, Some(why)) => s += &format!("actor gradient by path: none ({why})\n"),
        (None, None) => {}
    }
    let c = &d.actor_consistency;
    s += &format!(
        "actor gradient consistency |mean g| / mean |g| over the batches (noise: {:.3}): full {:.3}",
        c.noise_level, c.full
    );
    if let (Some(w), Some(b)) = (c.world, c.belief) {
        s += &format!(", world {w:.3}, belief {b:.3}");
    }
    s += "\n";
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_named_for_the_table() {
        assert_eq!(bucket_name(AgeBucket::Age(3)), "age-3");
        assert_eq!(bucket_name(AgeBucket::NoFrame), "no-frame");
        assert_eq!(bucket_name(AgeBucket::NoBranch), "no-branch");
        assert!(AgeBucket::Age(10) < AgeBucket::NoFrame, "ages first in the table");
    }

    #[test]
    fn consistency_is_one_for_one_direction_and_falls_for_opposed_ones() {
        let mut same = PathSum::default();
        same.add(&[3.0, 4.0]);
        same.add(&[0.6, 0.8]);
        assert!((same.consistency() - 1.0).abs() < 1e-12);
        let mut opposed = PathSum::default();
        opposed.add(&[1.0, 0.0]);
        opposed.add(&[-1.0, 0.0]);
        assert_eq!(opposed.consistency(), 0.0);
        let mut orthogonal = PathSum::default();
        orthogonal.add(&[1.0, 0.0]);
        orthogonal.add(&[0.0, 1.0]);
        assert!((orthogonal.consistency() - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(PathSum::default().consistency(), 0.0, "no gradient: 0, not NaN");
    }
}
