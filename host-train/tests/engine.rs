//! The tape engine (the trainer's update) against the candle implementation it replaces:
//! the same batch, parameters and random state give the same losses, beliefs and gradients
//! (to float rounding) for the world model, the delay-aware beliefs, and both actor
//! gradient estimators.

use candle_core::Tensor;
use firmware_sim::closed_loop::{RunConfig, run_recorded};
use firmware_sim::models::default_blob;
use firmware_sim::rng::SimRng;
use host_train::engine::{self, Latents};
use host_train::imagination::{self, AcState, ImagConfig};
use host_train::model::{HeadShape, HostModel, HostSampling, LatentT};
use host_train::reference::{belief, learn};
use host_train::replay::{Batch, BeliefKind, Replay};

fn replay() -> Replay {
    let cfg =
        RunConfig { explore: true, ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap() };
    let (_, _, episodes) = run_recorded(&default_blob(17, 6), &cfg).unwrap();
    let mut r = Replay::default();
    for e in &episodes {
        r.push(e);
    }
    r
}

fn model() -> HostModel {
    model_with(HeadShape::default())
}

/// Training-only heads of two layers of 40 units (five 8-lane chunks): the layers the
/// reference's one 96-unit layer does not have.
const DEEP_HEADS: HeadShape = HeadShape { units: 40, layers: 2, critic_belief: false };

fn model_with(heads: HeadShape) -> HostModel {
    let m = HostModel::from_blob_with_heads(&default_blob(17, 6), heads, 1).unwrap();
    // Non-zero output layers for the reward and critic heads (DreamerV3 starts them at zero,
    // which would leave their first layers without a gradient to compare).
    for name in ["reward.w2", "critic.w2"] {
        let i = m.names.iter().position(|n| n == name).unwrap();
        let t = m.vars[i].as_tensor();
        let (r, c) = t.dims2().unwrap();
        let v: Vec<f32> =
            (0..r * c).map(|k| ((k * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.2).collect();
        m.vars[i].set(&Tensor::from_vec(v, (r, c), &m.device).unwrap()).unwrap();
    }
    m
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// `|a - b| / max(|b|, floor)` over whole vectors (norms), so single tiny entries do not
/// dominate.
fn rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let diff: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt();
    let norm: f32 = b.iter().map(|y| y * y).sum::<f32>().sqrt();
    diff / norm.max(1e-6)
}

fn candle_posteriors(out: &learn::WorldOut) -> Latents {
    let cat = |f: &dyn Fn(&LatentT) -> &Tensor| -> Vec<f32> {
        out.post.iter().flat_map(|x| flat(f(x))).collect()
    };
    Latents { deter: cat(&|x| &x.deter), stoch: cat(&|x| &x.stoch), n: 0 }
}

fn batch(r: &Replay, seed: u64) -> Batch {
    r.sample(&mut SimRng::new(seed, 0), 8, 32).unwrap()
}

/// The world-model loss with two-layer training-only heads: loss, parts and every gradient
/// as candle's.
#[test]
fn world_model_with_deep_heads_equals_candle() {
    let r = replay();
    let m = model_with(DEEP_HEADS);
    assert!(m.names.iter().any(|n| n == "reward.h2.w"), "the heads have a second layer");
    let params = engine::snapshot(&m).unwrap();
    let batch = batch(&r, 13);
    let mut rng_c = SimRng::new(4, 0);
    let mut rng_t = rng_c.clone();
    let out = learn::world_loss(&m, &batch, &mut rng_c).unwrap();
    let grads = out.loss.backward().unwrap();
    let step = engine::world_step(&m, &params, &batch, &mut rng_t, 1);
    let loss = out.loss.to_scalar::<f32>().unwrap();
    assert!((loss - step.loss).abs() < 1e-4 * loss.abs().max(1.0), "loss {loss} vs {}", step.loss);
    let mut checked = 0;
    for (i, name) in m.names.iter().enumerate() {
        if !HostModel::is_world_model(name) {
            continue;
        }
        let (Some(c), Some(t)) = (grads.get(m.vars[i].as_tensor()), step.grads[i].as_ref()) else {
            panic!("{name}: gradient missing")
        };
        let e = rel(t, &flat(c));
        assert!(e < 2e-3, "{name}: relative gradient error {e}");
        checked += 1;
    }
    // Reward and continuation heads: 8 tensors each, with the device's world model.
    assert!(checked >= 25 + 6, "{checked} world-model gradients compared");
}

#[test]
fn world_model_loss_gradients_and_beliefs_equal_candle() {
    let r = replay();
    let m = model();
    let params = engine::snapshot(&m).unwrap();
    let batch = batch(&r, 11);
    let (b, len) = (batch.b, batch.len);
    let mut rng_c = SimRng::new(4, 0);
    let mut rng_t = rng_c.clone();
    let out = learn::world_loss(&m, &batch, &mut rng_c).unwrap();
    let grads = out.loss.backward().unwrap();
    let step = engine::world_step(&m, &params, &batch, &mut rng_t, 1);
    let loss = out.loss.to_scalar::<f32>().unwrap();
    assert!((loss - step.loss).abs() < 1e-4 * loss.abs().max(1.0), "loss {loss} vs {}", step.loss);
    for k in 0..5 {
        let (a, c) = (step.parts.values()[k], out.parts.values()[k]);
        assert!((a - c).abs() < 1e-4 * c.abs().max(1.0), "part {k}: {a} vs {c}");
    }
    let mut checked = 0;
    for (i, name) in m.names.iter().enumerate() {
        let candle = grads.get(m.vars[i].as_tensor());
        let tape = step.grads[i].as_ref();
        if !HostModel::is_world_model(name) {
            assert!(tape.is_none(), "{name}: the world-model loss trains it");
            continue;
        }
        let (Some(c), Some(t)) = (candle, tape) else { panic!("{name}: gradient missing") };
        let e = rel(t, &flat(c));
        assert!(e < 2e-3, "{name}: relative gradient error {e}");
        checked += 1;
    }
    assert!(checked >= 25, "{checked} world-model gradients compared");
    // Embeddings and posterior states (the beliefs' inputs).
    let emb_c = out.embed.to_vec2::<f32>().unwrap();
    let emb_c: Vec<f32> = (0..len)
        .flat_map(|t| (0..b).flat_map(|i| emb_c[i * len + t].clone()).collect::<Vec<_>>())
        .collect();
    assert!(rel(&step.embed, &emb_c) < 1e-5);
    let post_c = candle_posteriors(&out);
    let differ = step.post.stoch.iter().zip(&post_c.stoch).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "posterior samples differ");
    assert!(rel(&step.post.deter, &post_c.deter) < 1e-5);

    // Beliefs of chosen rows and of every row, for windows with no lost frame (D = 10: the
    // final chain is the world model's), with lost frames (D = 3: sequences are stepped past
    // their first loss), without delays, and with probabilities (every sequence stepped).
    let chosen: Vec<usize> = (0..64).map(|k| (k * 37 + 5) % (b * len)).collect();
    let every: Vec<usize> = (0..b * len).collect();
    let cases = [
        (BeliefKind::Delayed(10), HostSampling::Sample),
        (BeliefKind::Delayed(3), HostSampling::Sample),
        (BeliefKind::Posterior, HostSampling::Sample),
        (BeliefKind::Delayed(3), HostSampling::Probs),
    ];
    for (kind, sampling) in cases {
        for rows in [&chosen, &every] {
            let bc = belief::beliefs(&m, &batch, &out.pass(), kind, sampling, rows).unwrap();
            let bt = engine::beliefs(&m, &params, &batch, &step, kind, sampling, rows);
            if sampling == HostSampling::Sample {
                let differ =
                    bt.stoch.iter().zip(flat(&bc.stoch)).filter(|(a, b)| **a != *b).count();
                assert_eq!(differ, 0, "{kind:?}: belief samples differ");
            } else {
                assert!(rel(&bt.stoch, &flat(&bc.stoch)) < 1e-5, "{kind:?} {sampling:?}");
            }
            let e = rel(&bt.deter, &flat(&bc.deter));
            assert!(e < 1e-5, "{kind:?} {sampling:?}: deterministic states differ by {e}");
        }
    }
    // The trainer's combined step equals the parts in turn, with one thread or two.
    let kind = BeliefKind::Delayed(3);
    let sampling = HostSampling::Sample;
    let mut r1 = SimRng::new(4, 0);
    let (s1, l1, _) =
        engine::world_step_and_starts(&m, &params, &batch, kind, sampling, 64, &mut r1, 1);
    let mut r2 = SimRng::new(4, 0);
    let (s2, l2, _) =
        engine::world_step_and_starts(&m, &params, &batch, kind, sampling, 64, &mut r2, 2);
    assert_eq!((s1.grads, s1.loss), (s2.grads, s2.loss));
    assert_eq!(l1, l2);
    assert_eq!(r1.uniform(), r2.uniform());
    let mut r3 = SimRng::new(4, 0);
    let _ = engine::world_step(&m, &params, &batch, &mut r3, 1);
    let rows3 = host_train::replay::pick_rows(b * len, 64, &mut r3);
    let l3 = engine::beliefs(&m, &params, &batch, &step, kind, sampling, &rows3);
    assert_eq!(l3, l1);
    // The comparison is not trivially true: lost frames change the beliefs.
    let sampling = HostSampling::Sample;
    let delayed =
        engine::beliefs(&m, &params, &batch, &step, BeliefKind::Delayed(3), sampling, &every);
    let post = engine::beliefs(&m, &params, &batch, &step, BeliefKind::Posterior, sampling, &every);
    assert_ne!(delayed.deter, post.deter);
}

fn actor_critic_equal(backprop: bool) {
    actor_critic_equal_with(ImagConfig { backprop, ..ImagConfig::default() }, HeadShape::default());
}

/// Every DreamerV3 option at once (fast targets, the slow regulariser, the baseline, the
/// action rescale, the discounted weights) with two-layer heads.
fn dv3(backprop: bool) -> ImagConfig {
    ImagConfig {
        backprop,
        fast_targets: true,
        slowreg: 1.0,
        actor_baseline: true,
        action_rescale: true,
        discount_weights: true,
        ..ImagConfig::default()
    }
}

fn actor_critic_equal_with(base: ImagConfig, heads: HeadShape) {
    let backprop = base.backprop;
    let r = replay();
    let m = model_with(heads);
    let params = engine::snapshot(&m).unwrap();
    let batch = batch(&r, 12);
    let mut rng = SimRng::new(5, 0);
    let out = learn::world_loss(&m, &batch, &mut rng).unwrap();
    let rows: Vec<usize> = (0..48).map(|k| (k * 53 + 3) % (batch.b * batch.len)).collect();
    let starts = belief::beliefs(
        &m,
        &batch,
        &out.pass(),
        BeliefKind::Delayed(10),
        HostSampling::Sample,
        &rows,
    )
    .unwrap();
    let latents = Latents { deter: flat(&starts.deter), stoch: flat(&starts.stoch), n: rows.len() };
    let cfg = ImagConfig { starts: rows.len(), ..base };
    // A slow critic that differs from the critic, so that fast and slow targets differ and
    // the regulariser pulls somewhere.
    let slow: Vec<Tensor> = m.critic_params().iter().map(|t| (t * 0.7).unwrap()).collect();
    let mut ac_c = AcState { slow: slow.clone(), range_ema: 3.0 };
    let mut ac_t = AcState { slow: slow.clone(), range_ema: 3.0 };
    let mut rc = SimRng::new(6, 0);
    let mut rt = rc.clone();
    let oc = learn::actor_critic(&m, &starts, &mut ac_c, &cfg, &mut rc).unwrap();
    let ot = engine::actor_critic(&m, &params, &latents, &mut ac_t, &cfg, &mut rt, 1).unwrap();
    let (a, c) = (oc.actor.to_scalar::<f32>().unwrap(), oc.critic.to_scalar::<f32>().unwrap());
    assert!((a - ot.actor).abs() < 1e-3 * a.abs().max(1e-2), "actor loss {a} vs {}", ot.actor);
    assert!((c - ot.critic).abs() < 1e-4 * c.abs().max(1.0), "critic loss {c} vs {}", ot.critic);
    assert!((oc.mean_return - ot.mean_return).abs() < 1e-4 * oc.mean_return.abs().max(1.0));
    assert!((ac_c.range_ema - ac_t.range_ema).abs() < 1e-6 * ac_c.range_ema.abs().max(1.0));
    let ga = oc.actor.backward().unwrap();
    let gc = oc.critic.backward().unwrap();
    let mut checked = 0;
    for (i, name) in m.names.iter().enumerate() {
        let candle = if name.starts_with("actor.") {
            ga.get(m.vars[i].as_tensor())
        } else if name.starts_with("critic.") {
            gc.get(m.vars[i].as_tensor())
        } else {
            assert!(ot.grads[i].is_none(), "{name}: the actor-critic step trains it");
            continue;
        };
        let (Some(c), Some(t)) = (candle, ot.grads[i].as_ref()) else {
            panic!("{name}: gradient missing")
        };
        let e = rel(t, &flat(c));
        assert!(e < 5e-3, "{name} (backprop {backprop}): relative gradient error {e}");
        checked += 1;
    }
    let expected =
        m.names.iter().filter(|n| n.starts_with("actor.") || n.starts_with("critic.")).count();
    assert_eq!(checked, expected);
    assert_eq!(rc.uniform(), rt.uniform(), "random streams diverged");
    // Two threads give the same numbers as one (the parts are the same either way).
    let mut ac_2 = AcState { slow, range_ema: 3.0 };
    let o2 =
        engine::actor_critic(&m, &params, &latents, &mut ac_2, &cfg, &mut SimRng::new(6, 0), 2)
            .unwrap();
    assert_eq!((o2.actor, o2.critic, o2.mean_return), (ot.actor, ot.critic, ot.mean_return));
    assert_eq!(o2.grads, ot.grads);
    assert_eq!(ac_2.range_ema, ac_t.range_ema);
}

#[test]
fn reinforce_actor_critic_equals_candle() {
    actor_critic_equal(false);
}

#[test]
fn backprop_actor_critic_equals_candle() {
    actor_critic_equal(true);
}

#[test]
fn dv3_reinforce_actor_critic_equals_candle() {
    actor_critic_equal_with(dv3(false), DEEP_HEADS);
}

#[test]
fn dv3_backprop_actor_critic_equals_candle() {
    actor_critic_equal_with(dv3(true), DEEP_HEADS);
}

/// Each DreamerV3 option changes the losses on its own (so the comparisons above are not
/// comparisons of options that do nothing).
#[test]
fn each_option_changes_the_losses() {
    let r = replay();
    let m = model_with(DEEP_HEADS);
    let params = engine::snapshot(&m).unwrap();
    let batch = batch(&r, 12);
    let mut rng = SimRng::new(5, 0);
    let step = engine::world_step(&m, &params, &batch, &mut rng, 1);
    let rows: Vec<usize> = (0..32).map(|k| (k * 53 + 3) % (batch.b * batch.len)).collect();
    let starts = engine::beliefs(
        &m,
        &params,
        &batch,
        &step,
        BeliefKind::Delayed(10),
        HostSampling::Sample,
        &rows,
    );
    let slow: Vec<Tensor> = m.critic_params().iter().map(|t| (t * 0.7).unwrap()).collect();
    let run = |cfg: ImagConfig| {
        let mut ac = AcState { slow: slow.clone(), range_ema: 3.0 };
        let cfg = ImagConfig { starts: rows.len(), ..cfg };
        engine::actor_critic(&m, &params, &starts, &mut ac, &cfg, &mut SimRng::new(6, 0), 1)
            .unwrap()
    };
    let base = ImagConfig { backprop: true, ..ImagConfig::default() };
    let b = run(base);
    let options = [
        ("fast_targets", ImagConfig { fast_targets: true, ..base }),
        ("slowreg", ImagConfig { slowreg: 1.0, ..base }),
        ("actor_baseline", ImagConfig { actor_baseline: true, ..base }),
        ("action_rescale", ImagConfig { action_rescale: true, ..base }),
        ("discount_weights", ImagConfig { discount_weights: true, ..base }),
    ];
    for (name, cfg) in options {
        let o = run(cfg);
        assert!(o.grads != b.grads, "{name} changes no gradient");
    }
}

/// The replay critic loss (today's DreamerV3 `repval`) with fast targets and the slow
/// regulariser, on two-layer heads: the same loss and critic gradients as candle, and the
/// tape's gradient against central differences of the tape's own loss (it is smooth in the
/// critic's parameters: features and targets are constants).
#[test]
fn replay_critic_loss_equals_candle_and_finite_differences() {
    let r = replay();
    let m = model_with(DEEP_HEADS);
    let params = engine::snapshot(&m).unwrap();
    let batch = batch(&r, 14);
    let mut rng_c = SimRng::new(4, 0);
    let mut rng_t = rng_c.clone();
    let out = learn::world_loss(&m, &batch, &mut rng_c).unwrap();
    let step = engine::world_step(&m, &params, &batch, &mut rng_t, 1);
    let slow: Vec<Tensor> = m.critic_params().iter().map(|t| (t * 0.7).unwrap()).collect();
    let ac = AcState { slow, range_ema: 3.0 };
    for (fast_targets, slowreg) in [(false, 0.0), (false, 1.0), (true, 1.0)] {
        let cfg = ImagConfig { repval: 0.3, fast_targets, slowreg, ..ImagConfig::default() };
        let lc = learn::replay_critic_loss(&m, &batch, &out, &ac, &cfg).unwrap();
        let (lt, gt) =
            engine::replay_critic(&m, &params, &batch, &step.post, &ac, &cfg, 1).unwrap();
        let c = lc.to_scalar::<f32>().unwrap();
        assert!(c > 0.0 && (c - lt).abs() < 1e-4 * c.abs().max(1.0), "loss {c} vs {lt}");
        let gc = lc.backward().unwrap();
        let mut checked = 0;
        for (i, name) in m.names.iter().enumerate() {
            if !name.starts_with("critic.") {
                assert!(gt[i].is_none(), "{name}: the replay critic loss trains it");
                continue;
            }
            let (Some(c), Some(t)) = (gc.get(m.vars[i].as_tensor()), gt[i].as_ref()) else {
                panic!("{name}: gradient missing")
            };
            let e = rel(t, &flat(c));
            assert!(e < 2e-3, "{name}: relative gradient error {e}");
            checked += 1;
        }
        assert_eq!(checked, DEEP_HEADS.tensors());
        // Central differences on a few entries of every critic tensor (with slow targets
        // only: fast targets are the critic's own parameters, held constant by the loss but
        // moved by a difference quotient).
        if fast_targets {
            continue;
        }
        for (i, name) in m.names.iter().enumerate().filter(|(_, n)| n.starts_with("critic.")) {
            let g = gt[i].as_ref().unwrap();
            for k in [0, params[i].data.len() / 2, params[i].data.len() - 1] {
                let eps = 1e-2f32;
                let loss_at = |d: f32| {
                    let mut p = params.clone();
                    p[i].data[k] += d;
                    engine::replay_critic(&m, &p, &batch, &step.post, &ac, &cfg, 1).unwrap().0
                };
                let fd = (loss_at(eps) - loss_at(-eps)) / (2.0 * eps);
                // The f32 loss (about 1.6, a mean of 256 rows of 255-bin cross-entropies)
                // is rounded to about 1e-6: over a step of 2e-2 that is about 1e-4.
                let tol = 3e-2 * fd.abs().max(g[k].abs()) + 1e-4;
                assert!(
                    (fd - g[k]).abs() < tol,
                    "{name}[{k}]: finite difference {fd}, tape {}",
                    g[k]
                );
            }
        }
    }
    // The returns: a row whose successor starts an episode, and each sequence's last row,
    // weigh 0 and return their value.
    let values: Vec<f32> = (0..batch.b * batch.len).map(|k| k as f32 * 0.01).collect();
    let (ret, w) = imagination::replay_returns(&values, &batch, 0.997, 0.95);
    for i in 0..batch.b {
        let last = (batch.len - 1) * batch.b + i;
        assert_eq!((ret[last], w[last]), (values[last], 0.0));
        for t in 0..batch.len - 1 {
            let row = t * batch.b + i;
            let boundary = batch.steps[i * batch.len + t + 1].is_first;
            assert_eq!(w[row] == 0.0, boundary, "row {row}");
        }
    }
}

/// One actor-critic step from the posterior at 64 starts of a batch collected under
/// `delay`: without a branch (the posterior-start ablation, `belief = None`) or with the
/// belief branch (`Some(detach)`), each with its own critic shape.
fn posterior_start_step(delay: &str, belief: Option<bool>, by_age: bool) -> engine::AcStep {
    let cfg = RunConfig {
        explore: true,
        episodes: 1,
        seed: 4,
        time_limit: Some(300),
        ..RunConfig::new("half-cheetah", delay, 10).unwrap()
    };
    let (_, _, episodes) = run_recorded(&default_blob(17, 6), &cfg).unwrap();
    let mut r = Replay::default();
    r.push(&episodes[0]);
    let batch = r.sample(&mut SimRng::new(2, 0), 8, 32).unwrap();
    let heads = HeadShape { critic_belief: belief.is_some(), ..HeadShape::default() };
    let m = model_with(heads);
    let params = engine::snapshot(&m).unwrap();
    let (wm, filter, rows, _) = engine::world_step_and_start_rows(
        &m,
        &params,
        &batch,
        BeliefKind::Delayed(10),
        HostSampling::Sample,
        64,
        &mut SimRng::new(3, 0),
        1,
    );
    let world = engine::rows_of(&wm.post, &batch, &rows);
    let mode = if belief.is_some() {
        imagination::ImagMode::Belief
    } else {
        imagination::ImagMode::PosteriorStart
    };
    let cfg = ImagConfig {
        horizon: 6,
        backprop: true,
        mode,
        detach_belief: belief == Some(true),
        critic_by_age: by_age,
        ..ImagConfig::default()
    };
    let branch = belief.map(|_| engine::BeliefBranch {
        batch: &batch,
        rows: &rows,
        post: &wm.post,
        filter: &filter,
        key: 11,
    });
    let starts = engine::ImagStarts { world, branch };
    let mut ac = AcState { slow: m.critic_params(), range_ema: 0.0 };
    engine::actor_critic_from(&m, &params, &starts, &mut ac, &cfg, &mut SimRng::new(6, 0), 1)
        .unwrap()
}

/// With every frame on time the belief is the imagined world at every step: the actor takes
/// the same actions, so the imagined rewards and entropies are the posterior start's to the
/// bit (the critics differ: one sees world and belief). Under U{0,10} the belief lags the
/// world and they differ; detaching the branch changes the actor's gradient, not the step.
#[test]
fn belief_branch_on_fresh_frames_is_the_world_and_lags_it_under_delays() {
    let plain = posterior_start_step("fixed:0", None, true);
    let branch = posterior_start_step("fixed:0", Some(false), true);
    assert_eq!(plain.diagnostics.imag_reward, branch.diagnostics.imag_reward);
    assert_eq!(plain.diagnostics.entropy, branch.diagnostics.entropy);
    // The critic's error by age: fresh frames make every step's belief age 0; without a
    // branch there is no age. 64 starts x 6 steps either way.
    let buckets = |s: &engine::AcStep| -> Vec<(engine::AgeBucket, usize)> {
        s.critic_by_age.iter().map(|e| (e.bucket, e.steps)).collect()
    };
    assert_eq!(buckets(&branch), [(engine::AgeBucket::Age(0), 64 * 6)]);
    assert_eq!(buckets(&plain), [(engine::AgeBucket::NoBranch, 64 * 6)]);

    let plain = posterior_start_step("uniform:0:10", None, true);
    let branch = posterior_start_step("uniform:0:10", Some(false), true);
    let detached = posterior_start_step("uniform:0:10", Some(true), true);
    let ages = buckets(&branch);
    assert!(ages.len() > 3, "stale beliefs of several ages: {ages:?}");
    assert_eq!(ages.iter().map(|a| a.1).sum::<usize>(), 64 * 6);
    assert!(branch.critic_by_age.iter().all(|e| e.abs_error >= e.error.abs() && e.weight > 0.0));
    // The figure is off the loss: without it, the same losses and gradients.
    let quiet = posterior_start_step("uniform:0:10", Some(false), false);
    assert!(quiet.critic_by_age.is_empty());
    assert_eq!((quiet.actor, quiet.critic), (branch.actor, branch.critic));
    assert_eq!(quiet.grads, branch.grads);
    assert_ne!(plain.diagnostics.imag_reward, branch.diagnostics.imag_reward);
    assert_eq!(branch.diagnostics.imag_reward, detached.diagnostics.imag_reward);
    assert_eq!(branch.actor, detached.actor);
    let m = model();
    let actor: Vec<usize> =
        (0..m.names.len()).filter(|&i| m.names[i].starts_with("actor.")).collect();
    let grad = |s: &engine::AcStep| -> Vec<f32> {
        actor.iter().flat_map(|&i| s.grads[i].clone().unwrap()).collect()
    };
    let (g, gd) = (grad(&branch), grad(&detached));
    assert!(g.iter().all(|v| v.is_finite()) && g != gd, "the branch carries a gradient");
}

/// The belief branch: the tape engine's chains (each anchor rolled once, every live chain
/// stepped per tick) against the candle reference's exact version (every belief rolled afresh
/// from its anchor at every step), from the same posterior starts, filter beliefs and keyed
/// draws, under U{0,10} with lost frames: losses, returns and every actor and critic
/// gradient agree, for both actor estimators, with and without the branch's gradient, and
/// with a step budget whose catch-up lag holds the anchors back.
fn belief_branch_equal(backprop: bool, detach_belief: bool, step_budget: Option<u32>) {
    let r = replay();
    let heads = HeadShape { critic_belief: true, ..HeadShape::default() };
    let m = model_with(heads);
    let params = engine::snapshot(&m).unwrap();
    let mut batch = batch(&r, 12);
    // Some frames lost (they never arrive), besides U{0,10}'s late ones.
    for s in batch.steps.iter_mut().step_by(13) {
        s.delay = None;
    }
    assert!(batch.steps.iter().any(|s| s.delay.is_some_and(|d| d >= 5)));
    let mut rng = SimRng::new(5, 0);
    let out = learn::world_loss(&m, &batch, &mut rng).unwrap();
    let rows: Vec<usize> = (0..48).map(|k| (k * 53 + 3) % (batch.b * batch.len)).collect();
    let filter = belief::beliefs(
        &m,
        &batch,
        &out.pass(),
        BeliefKind::Delayed(10),
        HostSampling::Sample,
        &rows,
    )
    .unwrap();
    let post = candle_posteriors(&out);
    let post = Latents { n: batch.b * batch.len, ..post };
    let world = engine::rows_of(&post, &batch, &rows);
    let world_c = LatentT {
        deter: Tensor::from_vec(
            world.deter.clone(),
            (rows.len(), m.dims.deter as usize),
            &m.device,
        )
        .unwrap(),
        stoch: Tensor::from_vec(
            world.stoch.clone(),
            (rows.len(), m.dims.stoch() as usize),
            &m.device,
        )
        .unwrap(),
    };
    let filter_t =
        Latents { deter: flat(&filter.deter), stoch: flat(&filter.stoch), n: rows.len() };
    let cfg = ImagConfig {
        starts: rows.len(),
        horizon: 8,
        backprop,
        detach_belief,
        mode: imagination::ImagMode::Belief,
        step_budget,
        ..ImagConfig::default()
    };
    let key = 77;
    if let Some(b) = step_budget {
        let plain = imagination::belief_schedule(&batch, &rows, 10, cfg.horizon, None, key);
        let held = imagination::belief_schedule(&batch, &rows, 10, cfg.horizon, Some(b), key);
        assert_ne!(plain.newest, held.newest, "the budget binds on this batch");
    }
    let slow: Vec<Tensor> = m.critic_params().iter().map(|t| (t * 0.7).unwrap()).collect();
    let mut ac_c = AcState { slow: slow.clone(), range_ema: 3.0 };
    let mut ac_t = AcState { slow, range_ema: 3.0 };
    let branch_c = learn::RefBranch {
        batch: &batch,
        rows: &rows,
        post_deter: &post.deter,
        post_stoch: &post.stoch,
        filter: &filter,
        key,
    };
    let starts = engine::ImagStarts {
        world,
        branch: Some(engine::BeliefBranch {
            batch: &batch,
            rows: &rows,
            post: &post,
            filter: &filter_t,
            key,
        }),
    };
    let (mut rc, mut rt) = (SimRng::new(6, 0), SimRng::new(6, 0));
    let oc =
        learn::actor_critic_from(&m, &world_c, Some(&branch_c), &mut ac_c, &cfg, &mut rc).unwrap();
    let ot = engine::actor_critic_from(&m, &params, &starts, &mut ac_t, &cfg, &mut rt, 1).unwrap();
    let (a, c) = (oc.actor.to_scalar::<f32>().unwrap(), oc.critic.to_scalar::<f32>().unwrap());
    assert!((a - ot.actor).abs() < 1e-3 * a.abs().max(1e-2), "actor loss {a} vs {}", ot.actor);
    assert!((c - ot.critic).abs() < 1e-4 * c.abs().max(1.0), "critic loss {c} vs {}", ot.critic);
    assert!((oc.mean_return - ot.mean_return).abs() < 1e-4 * oc.mean_return.abs().max(1.0));
    let ga = oc.actor.backward().unwrap();
    let gc = oc.critic.backward().unwrap();
    for (i, name) in m.names.iter().enumerate() {
        let candle = if name.starts_with("actor.") {
            ga.get(m.vars[i].as_tensor())
        } else if name.starts_with("critic.") {
            gc.get(m.vars[i].as_tensor())
        } else {
            continue;
        };
        let (Some(c), Some(t)) = (candle, ot.grads[i].as_ref()) else {
            panic!("{name}: gradient missing")
        };
        let e = rel(t, &flat(c));
        assert!(
            e < 5e-3,
            "{name} (backprop {backprop}, detached {detach_belief}): relative gradient error {e}"
        );
    }
    assert_eq!(rc.uniform(), rt.uniform(), "main random streams diverged");
    // Two threads (two parts of the starts, each with its own chains) give the same numbers.
    let mut ac_2 = AcState {
        slow: m.critic_params().iter().map(|t| (t * 0.7).unwrap()).collect(),
        range_ema: 3.0,
    };
    let o2 =
        engine::actor_critic_from(&m, &params, &starts, &mut ac_2, &cfg, &mut SimRng::new(6, 0), 2)
            .unwrap();
    assert_eq!((o2.actor, o2.critic, o2.mean_return), (ot.actor, ot.critic, ot.mean_return));
    assert_eq!(o2.grads, ot.grads);
}

#[test]
fn belief_branch_backprop_equals_candle() {
    belief_branch_equal(true, false, None);
}

#[test]
fn belief_branch_reinforce_equals_candle() {
    belief_branch_equal(false, false, None);
}

#[test]
fn belief_branch_detached_equals_candle() {
    belief_branch_equal(true, true, None);
}

#[test]
fn belief_branch_under_a_step_budget_equals_candle() {
    belief_branch_equal(true, false, Some(3));
}
