//! The replay buffer: complete, time-ordered episodes with each observation's delay, stored
//! as one flat sequence of steps (episodes back to back, marked by `is_first`), from which
//! fixed-length windows are sampled (DreamerV3's layout).

use firmware_sim::closed_loop::Episode;
use firmware_sim::rng::SimRng;
use serde::{Deserialize, Serialize};

/// One stored step: observation `o_t` with what led to it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// `o_t` as sent.
    pub obs: Vec<f32>,
    /// `a_{t-1}` (zero at the first step of an episode).
    pub prev_action: Vec<f32>,
    /// `r_{t-1}` (zero at the first step).
    pub prev_reward: f32,
    /// First step of an episode.
    pub is_first: bool,
    /// The episode terminated on arriving here.
    pub is_terminal: bool,
    /// Delay of `o_t` in ticks, or `None` if it never became usable.
    pub delay: Option<u32>,
}

/// The buffer.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Replay {
    /// All steps, episode after episode.
    pub steps: Vec<Step>,
    /// Episodes stored.
    pub episodes: usize,
}

/// A sampled batch, time-major flattened as `[b * len + t]`.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Batch size.
    pub b: usize,
    /// Sequence length.
    pub len: usize,
    /// The steps, row `i * len + t` for sequence `i`, time `t`.
    pub steps: Vec<Step>,
}

impl Replay {
    /// Appends a recorded episode.
    pub fn push(&mut self, e: &Episode) {
        let act = e.actions.first().map_or(0, |a| a.len());
        for (t, obs) in e.obs.iter().enumerate() {
            self.steps.push(Step {
                obs: obs.clone(),
                prev_action: if t == 0 { vec![0.0; act] } else { e.actions[t - 1].clone() },
                prev_reward: if t == 0 { 0.0 } else { e.rewards[t - 1] as f32 },
                is_first: t == 0,
                is_terminal: e.terminated && t + 1 == e.obs.len(),
                delay: e.delays.get(t).copied().flatten(),
            });
        }
        self.episodes += 1;
    }

    /// Steps stored.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// `b` windows of `len` consecutive steps, uniformly placed.
    pub fn sample(&self, rng: &mut SimRng, b: usize, len: usize) -> Option<Batch> {
        if self.steps.len() < len {
            return None;
        }
        let mut steps = Vec::with_capacity(b * len);
        for _ in 0..b {
            let start = rng.below((self.steps.len() - len + 1) as u64) as usize;
            let mut window = self.steps[start..start + len].to_vec();
            // A window starts a fresh latent state, as an episode start does.
            window[0].is_first = true;
            steps.extend(window);
        }
        Some(Batch { b, len, steps })
    }
}
