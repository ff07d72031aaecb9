//! MuJoCo plants identical to gymnasium's v5 MuJoCo tasks: the same XML files, frame skip,
//! observation, reward, termination, reset noise distribution and time limit.
//!
//! A step sets `ctrl`, runs `mj_step` `frame_skip` times and then `mj_rnePostConstraint`,
//! exactly as gymnasium's `MujocoEnv._step_mujoco_simulation`. `set_state` writes qpos and
//! qvel and runs `mj_forward`, as gymnasium's `set_state`. Rewards are summed in f64, so with
//! float64 actions the plant reproduces gymnasium to the last bit (see the reference test).
//! Reset noise has gymnasium's distributions but not numpy's random stream.

use crate::error::SimError;
use crate::rng::SimRng;
use mujoco_rs::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The task family.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    /// HalfCheetah-v5.
    HalfCheetah,
    /// Hopper-v5.
    Hopper,
    /// Walker2d-v5.
    Walker2d,
    /// Reacher-v5.
    Reacher,
    /// Swimmer-v5.
    Swimmer,
    /// InvertedDoublePendulum-v5.
    InvertedDoublePendulum,
}

/// A task: a gymnasium v5 family, optionally with velocities removed from the observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Task {
    /// Family.
    pub family: Family,
    /// Positions only (`-pos` suffix): the belief must integrate history to get velocities.
    pub pos_only: bool,
}

struct FamilySpec {
    family: Family,
    short: &'static str,
    gym_id: &'static str,
    xml: &'static str,
    frame_skip: usize,
    max_steps: usize,
}

const FAMILIES: [FamilySpec; 6] = [
    FamilySpec {
        family: Family::HalfCheetah,
        short: "half-cheetah",
        gym_id: "HalfCheetah-v5",
        xml: "half_cheetah.xml",
        frame_skip: 5,
        max_steps: 1000,
    },
    FamilySpec {
        family: Family::Hopper,
        short: "hopper",
        gym_id: "Hopper-v5",
        xml: "hopper.xml",
        frame_skip: 4,
        max_steps: 1000,
    },
    FamilySpec {
        family: Family::Walker2d,
        short: "walker2d",
        gym_id: "Walker2d-v5",
        xml: "walker2d_v5.xml",
        frame_skip: 4,
        max_steps: 1000,
    },
    FamilySpec {
        family: Family::Reacher,
        short: "reacher",
        gym_id: "Reacher-v5",
        xml: "reacher.xml",
        frame_skip: 2,
        max_steps: 50,
    },
    FamilySpec {
        family: Family::Swimmer,
        short: "swimmer",
        gym_id: "Swimmer-v5",
        xml: "swimmer.xml",
        frame_skip: 4,
        max_steps: 1000,
    },
    FamilySpec {
        family: Family::InvertedDoublePendulum,
        short: "inverted-double-pendulum",
        gym_id: "InvertedDoublePendulum-v5",
        xml: "inverted_double_pendulum.xml",
        frame_skip: 5,
        max_steps: 1000,
    },
];

impl Task {
    fn spec(&self) -> &'static FamilySpec {
        FAMILIES.iter().find(|f| f.family == self.family).unwrap_or(&FAMILIES[0])
    }

    /// Parses `half-cheetah`, `HalfCheetah-v5`, `half-cheetah-pos`, `HalfCheetah-v5-pos`, ...
    pub fn parse(name: &str) -> Result<Task, SimError> {
        let (base, pos_only) = match name.strip_suffix("-pos") {
            Some(b) => (b, true),
            None => (name, false),
        };
        FAMILIES
            .iter()
            .find(|f| f.short == base || f.gym_id.eq_ignore_ascii_case(base))
            .map(|f| Task { family: f.family, pos_only })
            .ok_or_else(|| SimError::UnknownTask(name.to_string(), Task::all_names().join(", ")))
    }

    /// All task names (short form), velocities-included first.
    pub fn all_names() -> Vec<String> {
        let mut v: Vec<String> = FAMILIES.iter().map(|f| f.short.to_string()).collect();
        v.extend(FAMILIES.iter().map(|f| format!("{}-pos", f.short)));
        v
    }

    /// The short name (`half-cheetah`, `hopper-pos`, ...).
    pub fn name(&self) -> String {
        format!("{}{}", self.spec().short, if self.pos_only { "-pos" } else { "" })
    }

    /// gymnasium's id of the family (`HalfCheetah-v5`).
    pub fn gym_id(&self) -> &'static str {
        self.spec().gym_id
    }

    /// The task's MuJoCo XML file (in [`assets_dir`]).
    pub fn xml_file(&self) -> &'static str {
        self.spec().xml
    }

    /// MuJoCo steps per control tick.
    pub fn frame_skip(&self) -> usize {
        self.spec().frame_skip
    }

    /// Time limit in control ticks (gymnasium's `max_episode_steps`).
    pub fn max_steps(&self) -> usize {
        self.spec().max_steps
    }

    /// The joint positions an observation describes: the inverse of the position part of
    /// [`Plant::observe`]. Coordinates the observation leaves out (the root's x, and y for
    /// Swimmer) come from `true_qpos`; angles observed as cosine and sine come back through
    /// `atan2`. The video draws the filter's decoded belief this way. `None` if `obs` is
    /// shorter than the observation's position part or `true_qpos` is not the task's qpos.
    pub fn positions_from_obs(&self, obs: &[f64], true_qpos: &[f64]) -> Option<Vec<f64>> {
        let nq = true_qpos.len();
        let mut q = true_qpos.to_vec();
        match self.family {
            Family::HalfCheetah | Family::Hopper | Family::Walker2d => {
                q.get_mut(1..)?.copy_from_slice(obs.get(..nq.checked_sub(1)?)?);
            }
            Family::Swimmer => q.get_mut(2..)?.copy_from_slice(obs.get(..nq.checked_sub(2)?)?),
            Family::Reacher => {
                // cos q0, cos q1, sin q0, sin q1, then the target's qpos.
                let o = obs.get(..4 + nq.checked_sub(2)?)?;
                *q.get_mut(0)? = o[2].atan2(o[0]);
                *q.get_mut(1)? = o[3].atan2(o[1]);
                q.get_mut(2..)?.copy_from_slice(&o[4..]);
            }
            Family::InvertedDoublePendulum => {
                // The cart's x, sin of the hinges, cos of the hinges.
                let hinges = nq.checked_sub(1)?;
                let o = obs.get(..1 + 2 * hinges)?;
                *q.get_mut(0)? = o[0];
                for i in 0..hinges {
                    *q.get_mut(1 + i)? = o[1 + i].atan2(o[1 + hinges + i]);
                }
            }
        }
        Some(q)
    }

    /// The qpos index of the torso's pitch joint, for the tasks whose torso can turn over and
    /// go on without the episode ending (HalfCheetah's `rooty`): a policy can learn to run on
    /// its back there, a known local optimum of the forward-speed reward that the return
    /// alone does not show. Hopper and Walker2d end an episode before the torso turns over.
    pub fn pitch_qpos(&self) -> Option<usize> {
        match self.family {
            Family::HalfCheetah => Some(2),
            _ => None,
        }
    }

    /// Whether the task defines success (`reward_threshold`-style): returns the per-episode
    /// return threshold, if any. Reacher's is gymnasium's registered threshold.
    pub fn success_threshold(&self) -> Option<f64> {
        match self.family {
            Family::Reacher => Some(-3.75),
            Family::InvertedDoublePendulum => Some(9100.0),
            _ => None,
        }
    }
}

/// Where the task XML files are: `$DA_MUJOCO_ASSETS` at run time, else the folder that
/// scripts/setup.sh filled when this binary was built.
pub fn assets_dir() -> Result<PathBuf, SimError> {
    let dir = std::env::var_os("DA_MUJOCO_ASSETS")
        .map(PathBuf::from)
        .or_else(|| option_env!("DA_MUJOCO_ASSETS").map(PathBuf::from))
        .ok_or(SimError::MissingAssets(PathBuf::from("(DA_MUJOCO_ASSETS not set)")))?;
    if dir.join("half_cheetah.xml").is_file() { Ok(dir) } else { Err(SimError::MissingAssets(dir)) }
}

/// One control tick's result.
#[derive(Clone, Debug, PartialEq)]
pub struct StepResult {
    /// Observation after the step.
    pub obs: Vec<f64>,
    /// Reward of the step.
    pub reward: f64,
    /// The task ended (unhealthy, fell).
    pub terminated: bool,
    /// The time limit was reached.
    pub truncated: bool,
}

/// A MuJoCo plant running one task.
pub struct Plant {
    task: Task,
    data: MjData<Arc<MjModel>>,
    model: Arc<MjModel>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    steps: usize,
    /// Reacher's fingertip and target body ids.
    bodies: (usize, usize),
}

impl Plant {
    /// Loads the task's XML from `assets`.
    pub fn new(task: Task, assets: &Path) -> Result<Plant, SimError> {
        let path = assets.join(task.spec().xml);
        if !path.is_file() {
            return Err(SimError::MissingAssets(assets.to_path_buf()));
        }
        let model = Arc::new(
            MjModel::from_xml(&path)
                .map_err(|e| SimError::Mujoco(format!("{}: {e}", path.display())))?,
        );
        let data = MjData::new(model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        let bodies = if task.family == Family::Reacher {
            let id = |n: &str| {
                model
                    .name_to_id(MjtObjBase::mjOBJ_BODY, n)
                    .ok_or_else(|| SimError::Mujoco(format!("no body {n}")))
            };
            (id("fingertip")?, id("target")?)
        } else {
            (0, 0)
        };
        Ok(Plant { task, data, model, init_qpos, init_qvel, steps: 0, bodies })
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// Number of position coordinates.
    pub fn nq(&self) -> usize {
        self.init_qpos.len()
    }

    /// Number of velocity coordinates.
    pub fn nv(&self) -> usize {
        self.init_qvel.len()
    }

    /// Number of actuators (action size).
    pub fn act_dim(&self) -> usize {
        self.model.ffi().nu as usize
    }

    /// Actuator control range `(low, high)` per actuator.
    pub fn ctrl_range(&self) -> Vec<(f64, f64)> {
        let r = self.model.actuator_ctrlrange();
        r.iter().map(|x| (x[0], x[1])).collect()
    }

    /// Observation size.
    pub fn obs_dim(&self) -> usize {
        self.observe().len()
    }

    /// Control period in seconds (`timestep * frame_skip`).
    pub fn dt(&self) -> f64 {
        self.model.opt().timestep * self.task.frame_skip() as f64
    }

    /// Whether the torso is upside down (its pitch past a quarter turn either way, any
    /// number of turns), for the tasks with a [`Task::pitch_qpos`]; `None` for the others.
    pub fn upside_down(&self) -> Option<bool> {
        let i = self.task.pitch_qpos()?;
        self.data.qpos().get(i).map(|pitch| pitch.cos() < 0.0)
    }

    /// Current qpos and qvel.
    pub fn state(&self) -> (Vec<f64>, Vec<f64>) {
        (self.data.qpos().to_vec(), self.data.qvel().to_vec())
    }

    /// Sets qpos and qvel as gymnasium's `set_state` does (then `mj_forward`) and returns the
    /// observation. Resets the step counter.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, SimError> {
        if qpos.len() != self.nq() || qvel.len() != self.nv() {
            return Err(SimError::BadInput(format!(
                "state has {} qpos and {} qvel values; {} needs {} and {}",
                qpos.len(),
                qvel.len(),
                self.task.name(),
                self.nq(),
                self.nv()
            )));
        }
        if let Some(v) = qpos.iter().chain(qvel).find(|v| !v.is_finite()) {
            return Err(SimError::BadInput(format!("state value {v} is not finite")));
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.steps = 0;
        Ok(self.observe())
    }

    /// Starts an episode with gymnasium's reset noise for the task, drawn from `rng`.
    pub fn reset(&mut self, rng: &mut SimRng) -> Vec<f64> {
        self.data.reset();
        let (nq, nv) = (self.nq(), self.nv());
        let mut qpos = self.init_qpos.clone();
        let mut qvel = self.init_qvel.clone();
        match self.task.family {
            Family::HalfCheetah => {
                qpos.iter_mut().for_each(|q| *q += rng.range(-0.1, 0.1));
                qvel.iter_mut().for_each(|v| *v += 0.1 * rng.normal());
            }
            Family::Hopper | Family::Walker2d => {
                qpos.iter_mut().for_each(|q| *q += rng.range(-5e-3, 5e-3));
                qvel.iter_mut().for_each(|v| *v += rng.range(-5e-3, 5e-3));
            }
            Family::Swimmer => {
                qpos.iter_mut().for_each(|q| *q += rng.range(-0.1, 0.1));
                qvel.iter_mut().for_each(|v| *v += rng.range(-0.1, 0.1));
            }
            Family::InvertedDoublePendulum => {
                qpos.iter_mut().for_each(|q| *q += rng.range(-0.1, 0.1));
                qvel.iter_mut().for_each(|v| *v += 0.1 * rng.normal());
            }
            Family::Reacher => {
                qpos.iter_mut().for_each(|q| *q += rng.range(-0.1, 0.1));
                let goal = loop {
                    let g = [rng.range(-0.2, 0.2), rng.range(-0.2, 0.2)];
                    if (g[0] * g[0] + g[1] * g[1]).sqrt() < 0.2 {
                        break g;
                    }
                };
                qpos[nq - 2] = goal[0];
                qpos[nq - 1] = goal[1];
                qvel.iter_mut().for_each(|v| *v += rng.range(-0.005, 0.005));
                qvel[nv - 2] = 0.0;
                qvel[nv - 1] = 0.0;
            }
        }
        self.set_state(&qpos, &qvel).unwrap_or_default()
    }

    /// The observation of the current state.
    pub fn observe(&self) -> Vec<f64> {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let clip = |v: &f64| v.clamp(-10.0, 10.0);
        let vel = !self.task.pos_only;
        let mut o = Vec::new();
        match self.task.family {
            Family::HalfCheetah => {
                o.extend_from_slice(&qpos[1..]);
                if vel {
                    o.extend_from_slice(qvel);
                }
            }
            Family::Hopper | Family::Walker2d => {
                o.extend_from_slice(&qpos[1..]);
                if vel {
                    o.extend(qvel.iter().map(clip));
                }
            }
            Family::Swimmer => {
                o.extend_from_slice(&qpos[2..]);
                if vel {
                    o.extend_from_slice(qvel);
                }
            }
            Family::Reacher => {
                o.extend(qpos[..2].iter().map(|t| t.cos()));
                o.extend(qpos[..2].iter().map(|t| t.sin()));
                o.extend_from_slice(&qpos[2..]);
                if vel {
                    o.extend_from_slice(&qvel[..2]);
                }
                let xpos = self.data.xpos();
                let (f, t) = (xpos[self.bodies.0], xpos[self.bodies.1]);
                o.extend([f[0] - t[0], f[1] - t[1]]);
            }
            Family::InvertedDoublePendulum => {
                o.push(qpos[0]);
                o.extend(qpos[1..].iter().map(|q| q.sin()));
                o.extend(qpos[1..].iter().map(|q| q.cos()));
                if vel {
                    o.extend(qvel.iter().map(clip));
                }
                o.push(clip(&self.data.qfrc_constraint()[0]));
            }
        }
        o
    }

    fn healthy(&self) -> bool {
        let qpos = self.data.qpos();
        let (z, angle) = (qpos[1], qpos[2]);
        match self.task.family {
            Family::Hopper => {
                let qvel = self.data.qvel();
                let state_ok =
                    qpos[2..].iter().chain(qvel.iter()).all(|s| -100.0 < *s && *s < 100.0);
                state_ok && 0.7 < z && -0.2 < angle && angle < 0.2
            }
            Family::Walker2d => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
            _ => true,
        }
    }

    /// Applies `action` for one control tick (`frame_skip` MuJoCo steps).
    pub fn step(&mut self, action: &[f64]) -> Result<StepResult, SimError> {
        if action.len() != self.act_dim() {
            return Err(SimError::BadInput(format!(
                "action has {} values, {} has {} actuators",
                action.len(),
                self.task.name(),
                self.act_dim()
            )));
        }
        if let Some(v) = action.iter().find(|v| !v.is_finite()) {
            return Err(SimError::BadInput(format!("action value {v} is not finite")));
        }
        let before = self.data.qpos()[..2].to_vec();
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.task.frame_skip() {
            self.data.step();
        }
        self.data.rne_post_constraint();
        self.steps += 1;
        let dt = self.dt();
        let qpos = self.data.qpos();
        let x_velocity = (qpos[0] - before[0]) / dt;
        let ctrl_sq: f64 = action.iter().map(|a| a * a).sum();
        let (reward, terminated) = match self.task.family {
            Family::HalfCheetah => (x_velocity - 0.1 * ctrl_sq, false),
            Family::Swimmer => (x_velocity - 1e-4 * ctrl_sq, false),
            Family::Hopper | Family::Walker2d => {
                let healthy = self.healthy();
                (x_velocity + if healthy { 1.0 } else { 0.0 } - 1e-3 * ctrl_sq, !healthy)
            }
            Family::Reacher => {
                let xpos = self.data.xpos();
                let (f, t) = (xpos[self.bodies.0], xpos[self.bodies.1]);
                let d = [f[0] - t[0], f[1] - t[1], f[2] - t[2]];
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                (-dist - ctrl_sq, false)
            }
            Family::InvertedDoublePendulum => {
                let site = self.data.site_xpos()[0];
                let (x, y) = (site[0], site[2]);
                let qvel = self.data.qvel();
                let (v1, v2) = (qvel[1], qvel[2]);
                let terminated = y <= 1.0;
                let dist_penalty = 0.01 * x * x + (y - 2.0) * (y - 2.0);
                let vel_penalty = 1e-3 * v1 * v1 + 5e-3 * v2 * v2;
                let alive = if terminated { 0.0 } else { 10.0 };
                (alive - dist_penalty - vel_penalty, terminated)
            }
        };
        Ok(StepResult {
            obs: self.observe(),
            reward,
            terminated,
            truncated: self.steps >= self.task.max_steps(),
        })
    }
}
