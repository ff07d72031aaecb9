//! The replay buffer: complete, time-ordered episodes with each observation's delay, stored
//! as one flat sequence of steps (episodes back to back, marked by `is_first`), from which
//! fixed-length windows are sampled (DreamerV3's layout); which beliefs a batch's rows are
//! learnt from ([`BeliefKind`]), the imagination starts drawn from them ([`pick_rows`]) and
//! where each row's belief window starts under the stored delays ([`windows`]).

use filter_core::Input;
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
        self.sample_as(rng, b, len, Input::Frames)
    }

    /// [`sample`](Self::sample) with each step's observation as the model's `input` sees
    /// it: for [`Input::Stack`], the stack the agent held at that tick ([`stacked_at`]),
    /// always on time (delay 0).
    pub fn sample_as(&self, rng: &mut SimRng, b: usize, len: usize, input: Input) -> Option<Batch> {
        if self.steps.len() < len {
            return None;
        }
        let mut steps = Vec::with_capacity(b * len);
        for _ in 0..b {
            let start = rng.below((self.steps.len() - len + 1) as u64) as usize;
            let mut window = self.steps[start..start + len].to_vec();
            if let Input::Stack { window: slots } = input {
                for (k, step) in window.iter_mut().enumerate() {
                    step.obs = stacked_at(&self.steps, start + k, slots as usize);
                    step.delay = Some(0);
                }
            }
            // A window starts a fresh latent state, as an episode start does.
            window[0].is_first = true;
            steps.extend(window);
        }
        Some(Batch { b, len, steps })
    }
}

/// The `stack` baseline's input at step `i` of `steps`, rebuilt from the stored delays as
/// `filter_core::FrameStack` held it on that tick: `window` slots, slot `a` = the frame of
/// step `i - a` if it had arrived by step `i` (delay <= a), else zeros, then its flag; slots
/// before the episode's first step stay empty.
pub fn stacked_at(steps: &[Step], i: usize, window: usize) -> Vec<f32> {
    let frame = steps.get(i).map_or(0, |s| s.obs.len());
    let mut v = vec![0.0; window * (frame + 1)];
    for (age, slot) in v.chunks_exact_mut(frame + 1).enumerate() {
        let Some(step) = i.checked_sub(age).and_then(|j| steps.get(j)) else {
            break;
        };
        if step.delay.is_some_and(|d| d as usize <= age) {
            slot[..frame].copy_from_slice(&step.obs);
            slot[frame] = 1.0;
        }
        if step.is_first {
            break;
        }
    }
    v
}

/// Which beliefs the policy learns from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BeliefKind {
    /// The delay-aware belief rebuilt from the stored delays (window `d`).
    Delayed(u32),
    /// The posterior (every frame on time): undelayed Dreamer.
    Posterior,
}

/// `count` rows drawn uniformly with replacement from `0..total` (imagination starts).
pub fn pick_rows(total: usize, count: usize, rng: &mut SimRng) -> Vec<usize> {
    (0..count.min(total)).map(|_| rng.below(total as u64) as usize).collect()
}

/// Where each chosen row's window roll starts.
pub struct Windows {
    /// The most recent window start (`is_first`, or the sequence's first step) at or before
    /// the row's step.
    pub starts: Vec<usize>,
    /// `kappa`: the oldest step of the row's window not usable by the row's step (the step
    /// after it when every frame is in).
    pub kappa: Vec<usize>,
    /// The batch row of the checkpoint `chain[kappa - 1]` (0, unused, at a window start).
    pub init_rows: Vec<usize>,
}

/// [`Windows`] for batch rows `rows` (batch-major `i * len + t`) with window `d`.
pub fn windows(batch: &Batch, d: usize, rows: &[usize]) -> Windows {
    let (b, len) = (batch.b, batch.len);
    let step = |i: usize, t: usize| &batch.steps[i * len + t];
    let usable = |i: usize, tau: usize, by: usize| -> bool {
        step(i, tau).delay.is_some_and(|dl| dl as usize <= d && tau + dl as usize <= by)
    };
    let mut start_of = vec![0usize; b * len];
    for i in 0..b {
        let mut s = 0;
        for t in 0..len {
            if step(i, t).is_first {
                s = t;
            }
            start_of[i * len + t] = s;
        }
    }
    let starts: Vec<usize> = rows.iter().map(|row| start_of[*row]).collect();
    let kappa: Vec<usize> = rows
        .iter()
        .zip(&starts)
        .map(|(row, start)| {
            let (i, t) = (row / len, row % len);
            let lo = (*start).max(t.saturating_sub(d));
            (lo..=t).find(|tau| !usable(i, *tau, t)).unwrap_or(t + 1)
        })
        .collect();
    let init_rows = (0..rows.len())
        .map(|k| if kappa[k] > starts[k] { rows[k] - rows[k] % len + kappa[k] - 1 } else { 0 })
        .collect();
    Windows { starts, kappa, init_rows }
}
