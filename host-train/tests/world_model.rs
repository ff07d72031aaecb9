//! The world-model loss falls on a fixed replay of real (delayed) HalfCheetah experience, and
//! every world-model parameter gets a non-zero gradient (the candle traps are avoided).

use firmware_sim::closed_loop::{RunConfig, run_recorded};
use firmware_sim::models::default_blob;
use firmware_sim::rng::SimRng;
use host_train::model::HostModel;
use host_train::optim::Adam;
use host_train::reference::learn::world_loss;
use host_train::replay::Replay;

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

#[test]
fn every_world_model_parameter_gets_a_gradient() {
    let r = replay();
    let m = HostModel::from_blob(&default_blob(17, 6), 1).unwrap();
    let mut rng = SimRng::new(0, 0);
    // The reward head's output layer starts at zero (DreamerV3), so its first layer gets a
    // gradient only after one update.
    let vars: Vec<_> = m
        .names
        .iter()
        .zip(&m.vars)
        .filter(|(n, _)| HostModel::is_world_model(n))
        .map(|(_, v)| v.clone())
        .collect();
    let mut opt = Adam::new(vars, 1e-3, 100.0).unwrap();
    let batch = r.sample(&mut rng, 4, 16).unwrap();
    opt.step(&world_loss(&m, &batch, &mut rng).unwrap().loss.backward().unwrap()).unwrap();
    let batch = r.sample(&mut rng, 4, 16).unwrap();
    let out = world_loss(&m, &batch, &mut rng).unwrap();
    let grads = out.loss.backward().unwrap();
    for (name, var) in m.names.iter().zip(&m.vars) {
        if !HostModel::is_world_model(name) {
            continue;
        }
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 0.0, "{name}: zero gradient");
    }
}

#[test]
fn world_model_loss_falls_on_a_fixed_replay() {
    let r = replay();
    let m = HostModel::from_blob(&default_blob(17, 6), 1).unwrap();
    let vars: Vec<_> = m
        .names
        .iter()
        .zip(&m.vars)
        .filter(|(n, _)| HostModel::is_world_model(n))
        .map(|(_, v)| v.clone())
        .collect();
    let mut opt = Adam::new(vars, 1e-3, 100.0).unwrap();
    let mut rng = SimRng::new(3, 0);
    let eval_batch = r.sample(&mut SimRng::new(99, 0), 8, 32).unwrap();
    let eval = |m: &HostModel| {
        world_loss(m, &eval_batch, &mut SimRng::new(5, 0)).unwrap().loss.to_scalar::<f32>().unwrap()
    };
    let before = eval(&m);
    for _ in 0..40 {
        let batch = r.sample(&mut rng, 8, 32).unwrap();
        let out = world_loss(&m, &batch, &mut rng).unwrap();
        let grads = out.loss.backward().unwrap();
        opt.step(&grads).unwrap();
    }
    let after = eval(&m);
    eprintln!("world-model loss on a held batch: {before:.3} -> {after:.3}");
    assert!(after < 0.7 * before, "loss {before} -> {after}");
}

#[test]
fn actor_and_critic_get_gradients_from_imagination() {
    gradients_from_imagination(false);
}

#[test]
fn actor_and_critic_get_gradients_through_the_dynamics() {
    gradients_from_imagination(true);
}

fn gradients_from_imagination(backprop: bool) {
    use host_train::imagination::{AcState, ImagConfig};
    use host_train::model::HostSampling;
    use host_train::reference::{belief::beliefs, learn::actor_critic};
    use host_train::replay::{BeliefKind, pick_rows};
    let r = replay();
    let m = HostModel::from_blob(&default_blob(17, 6), 1).unwrap();
    let mut rng = SimRng::new(2, 0);
    let batch = r.sample(&mut rng, 4, 16).unwrap();
    let out = world_loss(&m, &batch, &mut rng).unwrap();
    let rows = pick_rows(batch.b * batch.len, 32, &mut rng);
    let kind = BeliefKind::Delayed(10);
    let starts = beliefs(&m, &batch, &out.pass(), kind, HostSampling::Sample, &rows).unwrap();
    let mut ac = AcState { slow: m.critic_params(), range_ema: 0.0 };
    let imag = ImagConfig { starts: 32, horizon: 5, backprop, ..ImagConfig::default() };
    // The critic's output layer starts at zero: its first layer gets a gradient from the
    // second update on.
    let critic_vars: Vec<_> = m
        .names
        .iter()
        .zip(&m.vars)
        .filter(|(n, _)| n.starts_with("critic."))
        .map(|(_, v)| v.clone())
        .collect();
    let mut copt = Adam::new(critic_vars, 1e-3, 100.0).unwrap();
    let o = actor_critic(&m, &starts, &mut ac, &imag, &mut rng).unwrap();
    copt.step(&o.critic.backward().unwrap()).unwrap();
    let o = actor_critic(&m, &starts, &mut ac, &imag, &mut rng).unwrap();
    let ga = o.actor.backward().unwrap();
    let gc = o.critic.backward().unwrap();
    for (name, var) in m.names.iter().zip(&m.vars) {
        let g = if name.starts_with("actor.") {
            ga.get(var.as_tensor())
        } else if name.starts_with("critic.") {
            gc.get(var.as_tensor())
        } else {
            continue;
        };
        let norm = g
            .unwrap_or_else(|| panic!("{name}: no gradient"))
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "{name}: zero gradient");
    }
    // REINFORCE does not differentiate the world model; backprop goes through it (the
    // trainer steps only the actor's parameters with the actor's gradients).
    let wm_grad = ga
        .get(m.p("gru.w"))
        .map_or(0.0, |g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
    assert_eq!(wm_grad > 0.0, backprop);
}
