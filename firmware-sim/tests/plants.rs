//! Task names, the positions-only variants, and plant input checks.

use firmware_sim::SimError;
use firmware_sim::plant::{Family, Plant, Task, assets_dir};
use firmware_sim::rng::SimRng;

#[test]
fn task_names_short_and_gymnasium_ids() {
    assert_eq!(
        Task::parse("half-cheetah").unwrap(),
        Task { family: Family::HalfCheetah, pos_only: false }
    );
    assert_eq!(Task::parse("HalfCheetah-v5").unwrap(), Task::parse("half-cheetah").unwrap());
    assert_eq!(
        Task::parse("half-cheetah-pos").unwrap(),
        Task { family: Family::HalfCheetah, pos_only: true }
    );
    assert_eq!(
        Task::parse("InvertedDoublePendulum-v5").unwrap().family,
        Family::InvertedDoublePendulum
    );
    for name in Task::all_names() {
        assert_eq!(Task::parse(&name).unwrap().name(), name);
    }
    let err = Task::parse("cheetah").unwrap_err();
    assert!(matches!(err, SimError::UnknownTask(..)));
    assert!(err.to_string().contains("half-cheetah"), "the message lists the valid names");
}

/// (family, velocity indices in the full observation)
fn velocity_indices(plant: &Plant) -> Vec<usize> {
    let (nq, nv) = (plant.nq(), plant.nv());
    match plant.task().family {
        Family::HalfCheetah | Family::Hopper | Family::Walker2d => (nq - 1..nq - 1 + nv).collect(),
        Family::Swimmer => (nq - 2..nq - 2 + nv).collect(),
        Family::Reacher => vec![6, 7],
        Family::InvertedDoublePendulum => (5..5 + nv).collect(),
    }
}

#[test]
fn pos_variants_drop_exactly_the_velocities() {
    let assets = assets_dir().unwrap();
    for name in
        ["half-cheetah", "hopper", "walker2d", "reacher", "swimmer", "inverted-double-pendulum"]
    {
        let mut full = Plant::new(Task::parse(name).unwrap(), &assets).unwrap();
        let mut pos = Plant::new(Task::parse(&format!("{name}-pos")).unwrap(), &assets).unwrap();
        let o_full = full.reset(&mut SimRng::new(3, 0));
        let o_pos = pos.reset(&mut SimRng::new(3, 0));
        let vel = velocity_indices(&full);
        let expect: Vec<f64> =
            o_full.iter().enumerate().filter(|(i, _)| !vel.contains(i)).map(|(_, v)| *v).collect();
        assert_eq!(o_pos, expect, "{name}");
        let a = vec![0.3; full.act_dim()];
        let (rf, rp) = (full.step(&a).unwrap(), pos.step(&a).unwrap());
        assert_eq!(rf.reward, rp.reward, "{name}: same dynamics and reward");
        assert_eq!(rp.obs.len(), expect.len());
    }
}

#[test]
fn bad_actions_and_states_are_refused() {
    let mut p = Plant::new(Task::parse("hopper").unwrap(), &assets_dir().unwrap()).unwrap();
    p.reset(&mut SimRng::new(0, 0));
    assert!(p.step(&[0.0; 2]).is_err());
    assert!(p.step(&[f64::NAN, 0.0, 0.0]).is_err());
    assert!(p.set_state(&[0.0; 3], &[0.0; 6]).is_err());
    assert!(p.step(&[0.0; 3]).is_ok());
}

#[test]
fn reset_is_seeded() {
    let mut p = Plant::new(Task::parse("half-cheetah").unwrap(), &assets_dir().unwrap()).unwrap();
    let a = p.reset(&mut SimRng::new(9, 0));
    let b = p.reset(&mut SimRng::new(9, 0));
    let c = p.reset(&mut SimRng::new(10, 0));
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(a.len(), 17);
}

#[test]
fn time_limit_truncates() {
    let mut p = Plant::new(Task::parse("reacher").unwrap(), &assets_dir().unwrap()).unwrap();
    p.reset(&mut SimRng::new(0, 0));
    for i in 1..=50 {
        let r = p.step(&[0.0, 0.0]).unwrap();
        assert_eq!(r.truncated, i == 50, "step {i}");
    }
}

#[test]
fn the_torso_is_upside_down_past_a_quarter_turn_either_way() {
    let assets = assets_dir().unwrap();
    let mut cheetah = Plant::new(Task::parse("half-cheetah").unwrap(), &assets).unwrap();
    let (qpos, qvel) = cheetah.state();
    let pitch = Task::parse("half-cheetah").unwrap().pitch_qpos().unwrap();
    let half_pi = std::f64::consts::FRAC_PI_2;
    for (angle, down) in [
        (0.0, false),
        (half_pi - 0.01, false),
        (half_pi + 0.01, true),
        (std::f64::consts::PI, true),
        (-half_pi - 0.01, true),
        (-half_pi + 0.01, false),
        (2.0 * std::f64::consts::PI + 0.3, false),
        (3.0 * std::f64::consts::PI, true),
    ] {
        let mut q = qpos.clone();
        q[pitch] = angle;
        let obs = cheetah.set_state(&q, &qvel).unwrap();
        // The observation's second entry is the same joint (what steps.csv's --signal 1 shows).
        assert_eq!(obs[1], angle);
        assert_eq!(cheetah.upside_down(), Some(down), "pitch {angle}");
    }
    for name in ["hopper", "walker2d", "reacher", "swimmer", "inverted-double-pendulum"] {
        let plant = Plant::new(Task::parse(name).unwrap(), &assets).unwrap();
        assert_eq!(plant.upside_down(), None, "{name} has no pitch that can turn over");
    }
}
