//! One row of a run's training metrics (losses, gradient norms, imagination diagnostics,
//! posture shares) and `metrics.csv`, the one place its columns are named. Read by the
//! trainer, `compare` and the sweep's collection.

use crate::losses::WorldLoss;
use serde::{Deserialize, Serialize};

/// One metrics row: one per collected episode; the update figures (losses, gradient norms,
/// imagination diagnostics) are the mean over the updates that episode paid for.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    /// Environment steps so far.
    pub env_steps: u64,
    /// Updates so far.
    pub updates: u64,
    /// Episodes collected.
    pub episodes: usize,
    /// Last collected episode's return.
    pub train_return: f64,
    /// Mean evaluation return (when evaluated at this row).
    pub eval_return: Option<f64>,
    /// World-model loss parts.
    pub wm: WorldLoss,
    /// Actor loss.
    pub actor_loss: f32,
    /// Critic loss.
    pub critic_loss: f32,
    /// Mean imagined return.
    pub imag_return: f32,
    /// The run's replay ratio (replayed steps per environment step).
    #[serde(default)]
    pub train_ratio: f64,
    /// Global gradient norms before clipping: world model, actor, critic.
    #[serde(default)]
    pub grad_norms: [f32; 3],
    /// Entropy of the actor's Gaussian in imagination (nats per action vector).
    #[serde(default)]
    pub actor_entropy: f32,
    /// The return scale `S` (EMA of the 5th-95th percentile range, at least 1).
    #[serde(default)]
    pub return_scale: f32,
    /// Mean of the normalised advantages `(R - V) / S`.
    #[serde(default)]
    pub adv_mean: f32,
    /// Standard deviation of the normalised advantages.
    #[serde(default)]
    pub adv_std: f32,
    /// Mean predicted reward per imagined step.
    #[serde(default)]
    pub imag_reward: f32,
    /// Mean reward per step of the last collected episode.
    #[serde(default)]
    pub real_reward: f32,
    /// The replay critic loss (0 when `repval` is off).
    #[serde(default)]
    pub repval_loss: f32,
    /// Share of the collected episode's ticks with the torso upside down, for a task that
    /// measures it (HalfCheetah; firmware-sim's `EpisodeSummary::upside_down`): a run whose
    /// policy learns to run on its back shows it here within its first episodes.
    #[serde(default)]
    pub train_upside_down: Option<f64>,
    /// The same over the evaluation episodes (when evaluated at this row).
    #[serde(default)]
    pub eval_upside_down: Option<f64>,
}

impl Metrics {
    /// Imagined over real reward per step: above 1 the policy finds more reward in its
    /// model than in the plant (`None` while the real reward is not positive).
    pub fn imag_real_ratio(&self) -> Option<f32> {
        (self.real_reward > 0.0).then(|| self.imag_reward / self.real_reward)
    }
}

/// metrics.csv's header and one row per [`Metrics`]: the one place its columns are named.
pub fn metrics_csv(rows: &[Metrics]) -> String {
    let mut cols: Vec<&str> =
        vec!["env_steps", "updates", "episodes", "train_return", "eval_return"];
    cols.extend(WorldLoss::COLUMNS);
    cols.extend([
        "actor_loss",
        "critic_loss",
        "imag_return",
        "train_ratio",
        "wm_grad_norm",
        "actor_grad_norm",
        "critic_grad_norm",
        "actor_entropy",
        "return_scale",
        "adv_mean",
        "adv_std",
        "imag_reward",
        "real_reward",
        "imag_real_ratio",
        "repval_loss",
        "train_upside_down",
        "eval_upside_down",
    ]);
    let mut csv = cols.join(",") + "\n";
    for m in rows {
        let mut v: Vec<String> = vec![
            m.env_steps.to_string(),
            m.updates.to_string(),
            m.episodes.to_string(),
            m.train_return.to_string(),
            m.eval_return.map_or(String::new(), |v| v.to_string()),
        ];
        v.extend(m.wm.values().iter().map(|x| x.to_string()));
        v.extend([m.actor_loss, m.critic_loss, m.imag_return].iter().map(|x| x.to_string()));
        v.push(m.train_ratio.to_string());
        v.extend(m.grad_norms.iter().map(|x| x.to_string()));
        v.extend(
            [m.actor_entropy, m.return_scale, m.adv_mean, m.adv_std, m.imag_reward, m.real_reward]
                .iter()
                .map(|x| x.to_string()),
        );
        v.push(m.imag_real_ratio().map_or(String::new(), |r| r.to_string()));
        v.push(m.repval_loss.to_string());
        for share in [m.train_upside_down, m.eval_upside_down] {
            v.push(share.map_or(String::new(), |u| u.to_string()));
        }
        debug_assert_eq!(v.len(), cols.len());
        csv.push_str(&(v.join(",") + "\n"));
    }
    csv
}
