//! What a closed-loop run reports: per-tick rows (steps.csv), per-episode results, the run
//! summary (summary.json and the text the CLI prints) and the statistics behind them.

use crate::agent::Agent;
use filter_core::Health;
use serde::Serialize;
use std::collections::BTreeMap;

/// One recorded control tick.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StepRow {
    /// Episode.
    pub episode: usize,
    /// Tick.
    pub tick: u64,
    /// Reward of the step.
    pub reward: f64,
    /// Frames that arrived this tick.
    pub arrived: u32,
    /// Of those, accepted by the filter.
    pub accepted: u32,
    /// Of those, refused as too late.
    pub late: u32,
    /// Ticks between now and the oldest missing observation (`t - kappa`).
    pub kappa_lag: u64,
    /// Model steps the filter evaluated this tick.
    pub recomputed: u32,
    /// Ticks of the window whose frame has not arrived (`Health::missing_in_window`).
    pub missing: u32,
    /// Frames declared lost so far this episode.
    pub lost: u32,
    /// Frames the step budget dropped so far this episode.
    pub dropped: u32,
    /// Catch-up lag in ticks: the belief is exact given the frames of tick `t - lag`.
    pub catchup_lag: u64,
    /// KL(posterior || prior) of the newest fused frame, nats (none before the first).
    pub surprise: Option<f64>,
    /// The recorded signal's true value.
    pub signal_true: f64,
    /// The belief's decoded estimate of it (NaN without a decoder).
    pub signal_belief: f64,
    /// First actuator command.
    pub action_0: f64,
}

/// Per-episode results.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EpisodeSummary {
    /// Return.
    #[serde(rename = "return")]
    pub ret: f64,
    /// Ticks run.
    pub steps: u64,
    /// Ended by termination (fell, unhealthy).
    pub terminated: bool,
    /// Reached the task's success threshold, where the task defines one.
    pub success: Option<bool>,
    /// Share of the episode's ticks that ended with the torso upside down, for the tasks
    /// whose torso can turn over without ending the episode (HalfCheetah): a policy that
    /// runs on its back scores about half of one that runs upright, and only this shows why.
    pub upside_down: Option<f64>,
}

/// The share of an episode's ticks upside down above which it counts as run upside down
/// (the summary's "mostly upside down", host-train's sweep tables).
pub const MOSTLY_UPSIDE_DOWN: f64 = 0.5;

/// Episodes that spent more than half their ticks upside down ([`MOSTLY_UPSIDE_DOWN`]), and
/// the share of all ticks upside down, for a task that measures it (`None` otherwise).
pub fn upside_down(episodes: &[EpisodeSummary]) -> Option<(usize, f64)> {
    let shares: Vec<(f64, u64)> =
        episodes.iter().map(|e| e.upside_down.map(|u| (u, e.steps))).collect::<Option<_>>()?;
    if shares.is_empty() {
        return None;
    }
    let mostly = shares.iter().filter(|(u, _)| *u > MOSTLY_UPSIDE_DOWN).count();
    let ticks: u64 = shares.iter().map(|(_, n)| n).sum();
    let down: f64 = shares.iter().map(|(u, n)| u * *n as f64).sum();
    Some((mostly, down / ticks.max(1) as f64))
}

/// Everything a run reports.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    /// Task name.
    pub task: String,
    /// Delay spec.
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Agent.
    pub agent: Agent,
    /// Seed.
    pub seed: u64,
    /// The actions were samples of the actor's distribution (`RunConfig::explore`), not its
    /// mean; written only when true, so mean-action summaries read as before.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub sample_actions: bool,
    /// Observation index recorded as the signal (steps.csv, the plot).
    pub signal: usize,
    /// The plant's action-noise variance (`RunConfig::action_noise`), when set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<f64>,
    /// The model's provenance, as the blob states it.
    pub model: ModelInfo,
    /// Per-episode results.
    pub episodes: Vec<EpisodeSummary>,
    /// Mean return.
    pub mean_return: f64,
    /// Half-width of the 95% confidence interval of the mean (Student t).
    pub ci95: f64,
    /// Fraction of episodes that reached the success threshold (if the task has one).
    pub success_rate: Option<f64>,
    /// Frame counts.
    pub frames: FrameCounts,
    /// Accepted frames by delay in ticks.
    pub delay_histogram: BTreeMap<u64, u64>,
    /// The age of the newest accepted frame, tick by tick (its law per run).
    pub newest_age: NewestAge,
    /// With a step budget: the age of the newest frame the published belief has fused, tick
    /// by tick (the newest accepted frame received by `t - lag`, the filter's catch-up lag):
    /// what the agent acts on. Without a budget it is [`RunSummary::newest_age`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub newest_fused_age: Option<NewestAge>,
    /// Filter work per tick.
    pub compute: Compute,
    /// The delay filter's health figures over the run (none for the stack agent).
    pub health: Option<HealthSummary>,
    /// Bus counters (CAN delay models only).
    pub bus: Option<crate::can::bus::BusCounters>,
    /// What makes the run's figures doubtful (a bus that delivers little or nothing).
    pub warnings: Vec<String>,
    /// Every successful transmission on the bus, when `RunConfig::log_bus` asked for it.
    #[serde(skip)]
    pub bus_log: Vec<crate::can::LoggedFrame>,
    /// The filmed episode's ticks, when `RunConfig::video_episode` asked for them.
    #[serde(skip)]
    pub video: Vec<crate::video::VideoTick>,
}

/// The blob's identity.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ModelInfo {
    /// Random weights (not trained).
    pub random_init: bool,
    /// Training method.
    pub method: String,
    /// Training task.
    pub task: String,
    /// Training delay model.
    pub delay: String,
    /// Blob CRC.
    pub crc: String,
    /// Replayed steps per environment step in training, if the blob records it (format
    /// version 3).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_ratio: Option<f32>,
}

/// Frame counts over the run.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct FrameCounts {
    /// Observations emitted by the plant.
    pub emitted: u64,
    /// Accepted by the filter (delivered within the window).
    pub delivered: u64,
    /// Arrived, but after the window (refused as too late).
    pub late: u64,
    /// Never usable: emitted minus delivered.
    pub lost: u64,
    /// Arrived after a newer observation had already arrived.
    pub reordered: u64,
    /// Duplicates ignored.
    pub duplicate: u64,
}

/// The age of the newest frame accepted so far (`t` minus its emission tick), tick by tick:
/// how old the latest observation a belief (or the newest-frame agent) has seen is. Not the
/// filter's staleness (`t - kappa`, the oldest frame still missing): under i.i.d. U{0,10}
/// this averages about 2.85 ticks, the staleness about 6.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NewestAge {
    /// Mean over the ticks that had a frame.
    pub mean: f64,
    /// Largest.
    pub max: u64,
    /// Ticks by age.
    pub histogram: BTreeMap<u64, u64>,
    /// Ticks before an episode's first accepted frame.
    pub none: u64,
}

impl NewestAge {
    /// Counts one tick: `age`, or `None` before any frame.
    pub(crate) fn add(&mut self, age: Option<u64>) {
        match age {
            Some(a) => *self.histogram.entry(a).or_default() += 1,
            None => self.none += 1,
        }
    }

    /// Sets the mean and the largest age from the histogram.
    pub(crate) fn finish(mut self) -> NewestAge {
        let n: u64 = self.histogram.values().sum();
        let sum: u64 = self.histogram.iter().map(|(a, c)| a * c).sum();
        self.mean = if n == 0 { 0.0 } else { sum as f64 / n as f64 };
        self.max = self.histogram.keys().max().copied().unwrap_or(0);
        self
    }
}

/// Filter compute.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Compute {
    /// Mean model steps evaluated per tick.
    pub steps_per_tick: f64,
    /// Mean host nanoseconds per tick for receive + belief + actor (not deterministic).
    pub host_ns_per_tick: f64,
}

/// The delay filter's health over a run (`filter_core::Health`, aggregated over every tick).
#[derive(Clone, Debug, Default, Serialize)]
pub struct HealthSummary {
    /// The step budget the filter ran with (`None`: unlimited).
    pub step_budget: Option<u32>,
    /// Most steps the filter computed in one tick.
    pub max_steps_per_tick: u32,
    /// Mean and largest staleness (`t - kappa`), ticks.
    pub mean_staleness: f64,
    /// See `mean_staleness`.
    pub max_staleness: u64,
    /// Mean and largest catch-up lag, ticks (0 without a binding budget).
    pub mean_lag: f64,
    /// See `mean_lag`.
    pub max_lag: u64,
    /// Share of ticks acting on a lagging belief.
    pub lagging_share: f64,
    /// Frames declared lost (window passed without them), all episodes.
    pub lost: u64,
    /// Accepted frames the step budget dropped, all episodes.
    pub budget_dropped: u64,
    /// Mean and largest surprise, nats (over ticks where one is known; none if never).
    pub mean_surprise: Option<f64>,
    /// See `mean_surprise`.
    pub max_surprise: Option<f64>,
}

/// Accumulates [`Health`] over a run.
#[derive(Default)]
pub(crate) struct HealthAcc {
    ticks: u64,
    staleness: u64,
    lag: u64,
    lagging: u64,
    surprise: f64,
    surprise_n: u64,
    out: HealthSummary,
}

impl HealthAcc {
    pub(crate) fn add(&mut self, h: &Health) {
        self.ticks += 1;
        self.staleness += h.staleness;
        self.lag += h.lag;
        self.lagging += u64::from(h.lag > 0);
        let o = &mut self.out;
        o.max_steps_per_tick = o.max_steps_per_tick.max(h.steps_this_tick);
        o.max_staleness = o.max_staleness.max(h.staleness);
        o.max_lag = o.max_lag.max(h.lag);
        if let Some(s) = h.surprise {
            self.surprise += s as f64;
            self.surprise_n += 1;
            o.max_surprise = Some(o.max_surprise.map_or(s as f64, |m| m.max(s as f64)));
        }
    }
    /// Adds an episode's final counts.
    pub(crate) fn end_episode(&mut self, h: &Health) {
        self.out.lost += h.lost as u64;
        self.out.budget_dropped += h.budget_dropped as u64;
    }
    pub(crate) fn finish(mut self, step_budget: Option<u32>) -> HealthSummary {
        let n = self.ticks.max(1) as f64;
        self.out.step_budget = step_budget;
        self.out.mean_staleness = self.staleness as f64 / n;
        self.out.mean_lag = self.lag as f64 / n;
        self.out.lagging_share = self.lagging as f64 / n;
        self.out.mean_surprise =
            (self.surprise_n > 0).then(|| self.surprise / self.surprise_n as f64);
        self.out
    }
}

/// The per-step CSV.
pub fn steps_csv(rows: &[StepRow]) -> String {
    let mut s = String::from(
        "episode,tick,reward,arrived,accepted,late,kappa_lag,recomputed,missing,lost,dropped,catchup_lag,surprise,signal_true,signal_belief,action_0\n",
    );
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.episode,
            r.tick,
            r.reward,
            r.arrived,
            r.accepted,
            r.late,
            r.kappa_lag,
            r.recomputed,
            r.missing,
            r.lost,
            r.dropped,
            r.catchup_lag,
            r.surprise.map_or(String::new(), |v| v.to_string()),
            r.signal_true,
            r.signal_belief,
            r.action_0
        ));
    }
    s
}

/// The human-readable summary.
pub fn summary_text(s: &RunSummary) -> String {
    let mut out = String::new();
    let label = if s.model.random_init {
        "RANDOM WEIGHTS (not trained: a deterministic random-init blob)".to_string()
    } else {
        // The blob's own strings: escaped, a blob may hold anything.
        use crate::printable::escaped;
        format!(
            "trained: method {}, task {}, delay {}",
            escaped(&s.model.method),
            escaped(&s.model.task),
            escaped(&s.model.delay)
        )
    };
    out.push_str(&format!("model      {label}, crc {}\n", s.model.crc));
    out.push_str(&format!(
        "run        task {}, delay {}, D = {}, agent {}, seed {}, {} episodes\n",
        s.task,
        s.delay,
        s.max_delay,
        s.agent.name(),
        s.seed,
        s.episodes.len()
    ));
    if let Some(a) = s.action_noise {
        out.push_str(&format!(
            "noise      Gaussian action noise of variance {a} (std {:.3}) before the plant\n",
            a.sqrt()
        ));
    }
    if s.sample_actions {
        out.push_str("actions    sampled from the actor (as in training), not its mean\n");
    }
    if s.ci95.is_finite() {
        out.push_str(&format!("return     {:.2} +- {:.2} (mean, 95% CI)\n", s.mean_return, s.ci95));
    } else {
        out.push_str(&format!(
            "return     {:.2} (one episode: no confidence interval)\n",
            s.mean_return
        ));
    }
    if let Some(r) = s.success_rate {
        out.push_str(&format!("success    {:.0}% of episodes\n", 100.0 * r));
    }
    if let Some((mostly, share)) = upside_down(&s.episodes) {
        out.push_str(&format!(
            "posture    torso upside down in {:.1}% of ticks; {mostly} of {} episodes mostly upside down\n",
            100.0 * share,
            s.episodes.len()
        ));
    }
    let f = &s.frames;
    out.push_str(&format!(
        "frames     {} emitted, {} delivered, {} late, {} lost, {} reordered, {} duplicate\n",
        f.emitted, f.delivered, f.late, f.lost, f.reordered, f.duplicate
    ));
    let total: u64 = s.delay_histogram.values().sum();
    out.push_str("delay      ticks: share of delivered frames\n");
    for (d, n) in &s.delay_histogram {
        let share = *n as f64 / total.max(1) as f64;
        out.push_str(&format!(
            "  {d:>3}  {:>6.2}%  {}\n",
            100.0 * share,
            "#".repeat((share * 50.0).round() as usize)
        ));
    }
    let a = &s.newest_age;
    let ticks: u64 = a.histogram.values().sum();
    let law: Vec<String> = a
        .histogram
        .iter()
        .map(|(age, n)| format!("{age}: {:.0}%", 100.0 * *n as f64 / ticks.max(1) as f64))
        .collect();
    out.push_str(&format!(
        "newest     frame's age {:.2} mean, {} max ticks ({} ticks before a first frame); law {}\n",
        a.mean,
        a.max,
        a.none,
        law.join(", ")
    ));
    if let Some(f) = &s.newest_fused_age {
        out.push_str(&format!(
            "fused      newest fused frame's age under the step budget {:.2} mean, {} max ticks ({} ticks before a first)\n",
            f.mean, f.max, f.none
        ));
    }
    out.push_str(&format!(
        "compute    {:.2} model steps per tick, {:.1} us per tick on this host\n",
        s.compute.steps_per_tick,
        s.compute.host_ns_per_tick / 1000.0
    ));
    if let Some(h) = &s.health {
        let budget = h.step_budget.map_or("unlimited".to_string(), |b| format!("{b} steps"));
        out.push_str(&format!(
            "health     step budget {budget}: at most {} steps in a tick; staleness {:.2} mean, {} max ticks; catch-up lag {:.2} mean, {} max ({:.1}% of ticks lagging)\n",
            h.max_steps_per_tick,
            h.mean_staleness,
            h.max_staleness,
            h.mean_lag,
            h.max_lag,
            100.0 * h.lagging_share
        ));
        out.push_str(&format!(
            "           {} frames lost, {} dropped by the budget; surprise {} mean, {} max nats\n",
            h.lost,
            h.budget_dropped,
            h.mean_surprise.map_or("-".into(), |v| format!("{v:.2}")),
            h.max_surprise.map_or("-".into(), |v| format!("{v:.2}"))
        ));
    }
    for w in &s.warnings {
        out.push_str(&format!("WARNING    {w}\n"));
    }
    if let Some(b) = &s.bus {
        out.push_str(&format!(
            "bus        {} frames ok, {} error frames, {} dropped, {} bus-off events, {} frames reordered in mailboxes\n",
            b.frames_ok, b.errors, b.dropped, b.bus_off_events, b.reordered_frames
        ));
    }
    out
}
