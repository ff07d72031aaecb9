//! The posture aids: how a run's *training* episodes treat the torso turned upside down, on
//! tasks with a posture measure (HalfCheetah, whose runs can settle on the back-running
//! optimum of gymnasium's reward in their first policy-driven episodes; docs/results.md).
//!
//! One value of [`PostureAid`] goes with a run from the plan to its trainer, checkpoint and
//! `result.json`, so its settings are named, checked, compared and printed in one place.
//! Every aid acts on the collected data only: evaluations and the training returns reported
//! are the task's.
//!
//! One setting acts on the run instead: the restart ([`PostureAid::restart_upside_down_at`]).
//! A run whose evaluations at a step show it running on its back starts over with the next
//! seed of its sequence ([`attempt_seed`]); attempt 0 is the run of the seed itself, so a run
//! that passes is the run without the setting, number for number, and each later attempt is
//! the plain run of its own seed. What a restart ends is kept ([`Restart`], and the attempt's
//! metrics in `attempt-K/` of the run folder).

use crate::error::{Result, TrainError};
use crate::metrics::Metrics;
use firmware_sim::closed_loop::UpsideDownEnd;
use firmware_sim::plant::Task;
use serde::{Deserialize, Serialize};

/// How training episodes treat the torso upside down; the default is the task as it is.
///
/// Serialised flat (its keys beside a run's other settings, absent when unset), so the
/// checkpoints and `result.json` files written before this type existed read the same.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PostureAid {
    /// End a training episode, truncated (as at the time limit: the reward, the continuation
    /// targets and the evaluations are the task's), once the torso has been upside down this
    /// many ticks in a row (`firmware_sim::closed_loop::RunConfig::end_upside_down`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truncate_upside_down: Option<u32>,
    /// End a training episode as a termination (no return after it, as gymnasium's Hopper
    /// ends when unhealthy; the replay's continuation target 0 there) once the torso has
    /// been upside down this many ticks in a row. Unlike the truncation this changes what
    /// training maximises (the return until the torso stays upside down).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminate_upside_down: Option<u32>,
    /// Subtracted from the replay's reward of every training tick that ends with the torso
    /// upside down (`firmware_sim::closed_loop::RunConfig::upside_down_penalty`), so that the
    /// reward model, and through it the imagination, prices every tick on the back (a
    /// termination reaches the imagination only through the continuation head, from one
    /// target per episode). Combines with the truncation or termination.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upside_down_penalty: Option<f64>,
    /// Added to the replay's reward of every training tick that ends with the torso upright
    /// (`firmware_sim::closed_loop::RunConfig::upright_reward`), as gymnasium's Hopper pays
    /// `healthy_reward` beside its termination. With a termination upside down and the first
    /// policies' negative rewards, an episode that ends is worth more than one that goes on,
    /// and runs learned to turn over to end them (docs/results.md); a reward for each tick
    /// upright makes the termination cost the rest of the episode instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upright_reward: Option<f64>,
    /// Subtracted from the replay's reward of each training tick on which the torso turns
    /// upside down, added back on each on which it turns upright again
    /// (`firmware_sim::closed_loop::RunConfig::turn_over_cost`): a shaping by a potential of
    /// the posture, so no tick is priced for the posture it keeps. The other aids price the
    /// back per tick, or end the episode there, and so change what every run learns; this one
    /// costs a run that stays upright nothing, and a run that turns over pays once, within
    /// the imagination's horizon, and is paid back for turning upright again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turn_over_cost: Option<f64>,
    /// The aids above apply only to the training episodes that start before this
    /// environment step; later episodes are the task's (a start-up aid: it can keep a run off
    /// the back-running optimum of its first policies without pricing the posture for the
    /// rest of the run). A run stopped at or before the step is the same run as one without
    /// it. `None`: throughout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upside_down_until: Option<u64>,
    /// The run's gate: at its first periodic evaluation at or after this environment step, a
    /// run whose last two evaluations spent on average at least
    /// [`PostureAid::restart_upside_down_share`] of their ticks upside down starts over
    /// from scratch with the next seed of its sequence ([`attempt_seed`]), at most
    /// [`PostureAid::restart_attempts`] times. The back-running optimum is entered in the
    /// first policies and, once settled (by about 30k steps), kept to 100k (docs/results.md):
    /// a restart spends the gate's steps again instead of changing what any run learns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_upside_down_at: Option<u64>,
    /// The gate's share of ticks upside down ([`RESTART_SHARE`] when unset; 0 restarts every
    /// attempt that reaches the gate, for tests).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_upside_down_share: Option<f64>,
    /// The most restarts of a run ([`RESTART_ATTEMPTS`] when unset): the last attempt trains
    /// to the end whatever its posture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_attempts: Option<u32>,
    /// The attempt the run starts at (0 when unset): attempt K trains with
    /// `attempt_seed(seed, K)` from scratch, so a run started at K is, number for number, the
    /// gated run after K restarts. For a seed whose earlier attempts were trained already (its
    /// plain run published, its evaluations at the gate's step on the back), so that they are
    /// not trained again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_first_attempt: Option<u32>,
}

/// The restart gate's share of ticks upside down when a run sets none: a quarter, far below
/// the 0.86-0.98 of the runs that settled on their backs (seeds 2 and 4 from 10k on). Whether
/// the seeds that reached 3,000 stayed under it at 25-30k was not measured (their runs
/// predate the posture measure); their gate runs say.
pub const RESTART_SHARE: f64 = 0.25;

/// The most restarts of a run when it sets none.
pub const RESTART_ATTEMPTS: u32 = 3;

/// The seed attempt `attempt` of a run of seed `seed` trains with: the seed itself for
/// attempt 0 (a run that never restarts is the run without the gate), then a sequence that
/// no small seed of another run meets (the golden-ratio increment of splitmix64).
pub fn attempt_seed(seed: u64, attempt: u32) -> u64 {
    seed.wrapping_add(u64::from(attempt).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Environment steps trained over every attempt of a run: the current attempt's `env_steps`
/// and those of the attempts the gate ended (what the run's training seconds were spent on).
pub fn steps_over_attempts(env_steps: u64, restarts: &[Restart]) -> u64 {
    env_steps + restarts.iter().map(|r| r.env_steps).sum::<u64>()
}

/// The folder, relative to its run's folder, where attempt `attempt` keeps what its restart
/// ended: its metrics, curve, last blob and evaluated blobs.
pub fn attempt_folder(attempt: u32) -> std::path::PathBuf {
    std::path::PathBuf::from(format!("attempt-{attempt}"))
}

/// An attempt the restart gate ended: what it reached and why it stopped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Restart {
    /// The attempt (0 is the run's own seed).
    pub attempt: u32,
    /// The seed it trained with ([`attempt_seed`]).
    pub seed: u64,
    /// Environment steps it trained.
    pub env_steps: u64,
    /// Its last evaluation's mean return.
    pub eval_return: f64,
    /// The gate's figure: the mean share of ticks upside down of its last two evaluations.
    pub upside_down: f64,
    /// Training seconds of the run up to its end (all attempts so far).
    pub train_seconds: f64,
}

impl PostureAid {
    /// No aid: the task as it is.
    pub fn is_none(&self) -> bool {
        *self == PostureAid::default()
    }

    /// How a training episode ends upside down, if it does.
    pub fn end(&self) -> Option<UpsideDownEnd> {
        let end = |ticks: u32, terminate| UpsideDownEnd { ticks: ticks as usize, terminate };
        self.truncate_upside_down
            .map(|t| end(t, false))
            .or(self.terminate_upside_down.map(|t| end(t, true)))
    }

    /// The aid for a training episode that starts at environment step `step`: all of it
    /// before [`PostureAid::upside_down_until`], none from then on.
    pub fn for_episode_at(&self, step: u64) -> PostureAid {
        if self.upside_down_until.is_none_or(|n| step < n) { *self } else { PostureAid::default() }
    }

    /// Refuses settings that could not act on `task` or contradict each other, one line
    /// naming the `train` flag as given.
    pub fn check(&self, task: &str) -> Result<()> {
        fn bad<T>(message: String) -> Result<T> {
            Err(TrainError::BadSetting(message))
        }
        if self.truncate_upside_down.is_some() && self.terminate_upside_down.is_some() {
            return bad("--truncate-upside-down and --terminate-upside-down: a training episode ends one way; pick one".into());
        }
        // Every aid acts on HalfCheetah's posture measure; `option` is the flag as given.
        let posture_task = |option: String| {
            let task = Task::parse(task).map_err(|e| TrainError::BadSetting(e.to_string()))?;
            match task.pitch_qpos() {
                Some(_) => Ok(task),
                None => bad(format!(
                    "{option}: {} has no posture measure (HalfCheetah has)",
                    task.name()
                )),
            }
        };
        for (name, ticks) in [
            ("truncate-upside-down", self.truncate_upside_down),
            ("terminate-upside-down", self.terminate_upside_down),
        ] {
            let Some(ticks) = ticks else { continue };
            let task = posture_task(format!("--{name} {ticks}"))?;
            let most = task.max_steps() as u64;
            if !(1..=most).contains(&(ticks as u64)) {
                return bad(format!("--{name} {ticks} is out of range: it takes 1 to {most}"));
            }
        }
        for (name, reward) in [
            ("--upside-down-penalty", self.upside_down_penalty),
            ("--upright-reward", self.upright_reward),
            ("--turn-over-cost", self.turn_over_cost),
        ] {
            let Some(r) = reward else { continue };
            if !(r.is_finite() && r > 0.0) {
                return bad(format!("{name} {r} must be finite and positive"));
            }
            posture_task(format!("{name} {r}"))?;
        }
        if let Some(at) = self.restart_upside_down_at {
            posture_task(format!("--restart-upside-down-at {at}"))?;
            if at == 0 {
                return bad("--restart-upside-down-at 0: the gate reads the evaluations at or after its step; 0 has none before it".into());
            }
        } else if self.restart_upside_down_share.is_some()
            || self.restart_attempts.is_some()
            || self.restart_first_attempt.is_some()
        {
            return bad("--restart-upside-down-share, --restart-attempts and --restart-first-attempt set the gate of --restart-upside-down-at; it is not set".into());
        }
        if let Some(share) = self.restart_upside_down_share
            && !(0.0..=1.0).contains(&share)
        {
            return bad(format!(
                "--restart-upside-down-share {share} is a share of ticks: it takes 0 to 1"
            ));
        }
        if self.restart_attempts == Some(0) {
            return bad("--restart-attempts 0: the gate would never restart; leave --restart-upside-down-at out".into());
        }
        if let (Some(first), Some((_, _, attempts))) =
            (self.restart_first_attempt, self.restart_gate())
            && first > attempts
        {
            return bad(format!(
                "--restart-first-attempt {first}: the gate has attempts 0 to {attempts} (--restart-attempts {attempts})"
            ));
        }
        if let Some(n) = self.upside_down_until {
            let aids = PostureAid {
                upside_down_until: None,
                restart_upside_down_at: None,
                restart_upside_down_share: None,
                restart_attempts: None,
                restart_first_attempt: None,
                ..*self
            };
            if aids.is_none() {
                return bad(format!(
                    "--upside-down-until {n}: limits a posture option (--truncate-upside-down, --terminate-upside-down, --upside-down-penalty, --upright-reward or --turn-over-cost); none is set"
                ));
            }
            // Past the run's steps it is the option throughout (a `--quick` smoke run of a
            // plan caps the steps); 0 would be no option at all.
            if n == 0 {
                return bad("--upside-down-until 0: no training episode would have the posture option; leave the posture option out".into());
            }
        }
        Ok(())
    }

    /// The aid's part of a run id or a table label, each setting behind `sep`: `.flipcut50`,
    /// `+flipend10+upright1+until30000`; nothing for no aid.
    pub fn suffix(&self, sep: char) -> String {
        let mut s = String::new();
        let mut add = |name: &str, v: Option<String>| {
            if let Some(v) = v {
                s.push(sep);
                s.push_str(name);
                s.push_str(&v);
            }
        };
        add("flipcut", self.truncate_upside_down.map(|t| t.to_string()));
        add("flipend", self.terminate_upside_down.map(|t| t.to_string()));
        add("flippen", self.upside_down_penalty.map(|p| p.to_string()));
        add("upright", self.upright_reward.map(|r| r.to_string()));
        add("turnover", self.turn_over_cost.map(|c| c.to_string()));
        add("until", self.upside_down_until.map(|n| n.to_string()));
        add("restart", self.restart_upside_down_at.map(|n| n.to_string()));
        add("share", self.restart_upside_down_share.map(|x| x.to_string()));
        add("attempts", self.restart_attempts.map(|n| n.to_string()));
        add("from", self.restart_first_attempt.map(|n| n.to_string()));
        s
    }

    /// The attempt a run of this setting starts at (0 unless
    /// [`PostureAid::restart_first_attempt`] says otherwise).
    pub fn first_attempt(&self) -> u32 {
        self.restart_first_attempt.unwrap_or(0)
    }

    /// The restart gate, if set: (step, share, most restarts).
    pub fn restart_gate(&self) -> Option<(u64, f64, u32)> {
        self.restart_upside_down_at.map(|at| {
            (
                at,
                self.restart_upside_down_share.unwrap_or(RESTART_SHARE),
                self.restart_attempts.unwrap_or(RESTART_ATTEMPTS),
            )
        })
    }

    /// Whether attempt `attempt`, whose metrics so far are `metrics` (the last row just
    /// collected), stops here and starts over: `Some(figure)` with the gate's figure (the
    /// mean share of ticks upside down of the last two evaluations) when the last row holds
    /// the attempt's first evaluation at or after the gate's step, the figure is at least the
    /// gate's share and restarts are left; `None` otherwise.
    pub fn restart_due(&self, metrics: &[Metrics], attempt: u32) -> Option<f64> {
        let (at, share, attempts) = self.restart_gate()?;
        let last = metrics.last()?;
        last.eval_return?;
        let evals: Vec<&Metrics> = metrics.iter().filter(|m| m.eval_return.is_some()).collect();
        let first_past = evals.iter().filter(|m| m.env_steps >= at).count() == 1;
        if !first_past || last.env_steps < at || attempt >= attempts {
            return None;
        }
        let recent: Vec<f64> =
            evals.iter().rev().take(2).filter_map(|m| m.eval_upside_down).collect();
        if recent.is_empty() {
            return None;
        }
        let figure = recent.iter().sum::<f64>() / recent.len() as f64;
        (figure >= share).then_some(figure)
    }

    /// The aid in words, each setting behind a space (`" terminated after 10 ticks upside
    /// down (for the training episodes that start before step 30000)"`); nothing for none.
    pub fn describe(&self) -> String {
        let mut s = String::new();
        if let Some(t) = self.truncate_upside_down {
            s += &format!(" truncated after {t} ticks upside down");
        }
        if let Some(t) = self.terminate_upside_down {
            s += &format!(" terminated after {t} ticks upside down");
        }
        if let Some(p) = self.upside_down_penalty {
            s += &format!(" penalised {p} per tick upside down");
        }
        if let Some(r) = self.upright_reward {
            s += &format!(" rewarded {r} per tick upright");
        }
        if let Some(c) = self.turn_over_cost {
            s += &format!(" charged {c} per turn upside down");
        }
        if let Some(n) = self.upside_down_until {
            s += &format!(" (for the training episodes that start before step {n})");
        }
        if let Some((at, share, attempts)) = self.restart_gate() {
            s += &format!(
                " restarted with the next seed (at most {attempts} times) when its evaluations at step {at} spend {share} of their ticks upside down"
            );
            if let Some(first) = self.restart_first_attempt {
                s += &format!(", starting at attempt {first}");
            }
        }
        s
    }

    /// The settings in which `self` differs from `want`, by their plan-file names:
    /// `(name, self's, want's)` in `Debug` form.
    pub fn differences(&self, want: &PostureAid) -> Vec<(&'static str, String, String)> {
        let pair =
            |a: &dyn std::fmt::Debug, b: &dyn std::fmt::Debug| (format!("{a:?}"), format!("{b:?}"));
        [
            ("truncate_upside_down", pair(&self.truncate_upside_down, &want.truncate_upside_down)),
            (
                "terminate_upside_down",
                pair(&self.terminate_upside_down, &want.terminate_upside_down),
            ),
            ("upside_down_penalty", pair(&self.upside_down_penalty, &want.upside_down_penalty)),
            ("upright_reward", pair(&self.upright_reward, &want.upright_reward)),
            ("turn_over_cost", pair(&self.turn_over_cost, &want.turn_over_cost)),
            ("upside_down_until", pair(&self.upside_down_until, &want.upside_down_until)),
            (
                "restart_upside_down_at",
                pair(&self.restart_upside_down_at, &want.restart_upside_down_at),
            ),
            (
                "restart_upside_down_share",
                pair(&self.restart_upside_down_share, &want.restart_upside_down_share),
            ),
            ("restart_attempts", pair(&self.restart_attempts, &want.restart_attempts)),
            (
                "restart_first_attempt",
                pair(&self.restart_first_attempt, &want.restart_first_attempt),
            ),
        ]
        .into_iter()
        .filter(|(_, (a, b))| a != b)
        .map(|(name, (a, b))| (name, a, b))
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flipend10_until() -> PostureAid {
        PostureAid {
            terminate_upside_down: Some(10),
            upright_reward: Some(1.0),
            upside_down_until: Some(30_000),
            ..PostureAid::default()
        }
    }

    #[test]
    fn steps_over_attempts_add_every_ended_attempt_to_the_current_one() {
        let ended = |attempt, env_steps| Restart {
            attempt,
            seed: attempt_seed(7, attempt),
            env_steps,
            eval_return: 0.0,
            upside_down: 0.9,
            train_seconds: 0.0,
        };
        assert_eq!(steps_over_attempts(1_200, &[]), 1_200);
        assert_eq!(steps_over_attempts(1_200, &[ended(0, 30_000), ended(1, 30_500)]), 61_700);
        assert_eq!(attempt_folder(2), std::path::Path::new("attempt-2"));
    }

    #[test]
    fn names_and_words_list_each_setting_in_one_order() {
        assert_eq!(PostureAid::default().suffix('.'), "");
        assert_eq!(PostureAid::default().describe(), "");
        let a = flipend10_until();
        assert_eq!(a.suffix('.'), ".flipend10.upright1.until30000");
        assert_eq!(a.suffix('+'), "+flipend10+upright1+until30000");
        let cut = PostureAid {
            truncate_upside_down: Some(50),
            upside_down_penalty: Some(2.5),
            ..PostureAid::default()
        };
        assert_eq!(cut.suffix('.'), ".flipcut50.flippen2.5");
        let turn = PostureAid { turn_over_cost: Some(20.0), ..PostureAid::default() };
        assert_eq!(turn.suffix('+'), "+turnover20");
        assert_eq!(turn.describe(), " charged 20 per turn upside down");
        assert_eq!(
            a.describe(),
            " terminated after 10 ticks upside down rewarded 1 per tick upright (for the training episodes that start before step 30000)"
        );
    }

    #[test]
    fn the_last_step_turns_the_aid_off_for_later_episodes() {
        let a = flipend10_until();
        assert_eq!(a.for_episode_at(29_999), a);
        assert!(a.for_episode_at(30_000).is_none());
        let always = PostureAid { upside_down_until: None, ..a };
        assert_eq!(always.for_episode_at(u64::MAX), always);
        assert_eq!(a.end(), Some(UpsideDownEnd { ticks: 10, terminate: true }));
        assert_eq!(PostureAid::default().end(), None);
    }

    #[test]
    fn differences_name_only_the_settings_that_differ() {
        let a = flipend10_until();
        let b = PostureAid { upright_reward: None, ..a };
        assert_eq!(a.differences(&a), vec![]);
        assert_eq!(a.differences(&b), vec![("upright_reward", "Some(1.0)".into(), "None".into())]);
    }

    /// Rows of evaluations at `steps`, each with its share of ticks upside down, and a row
    /// without an evaluation between each two.
    fn evaluations(rows: &[(u64, f64)]) -> Vec<Metrics> {
        let mut m = Vec::new();
        for &(env_steps, share) in rows {
            m.push(Metrics { env_steps: env_steps - 1, ..Metrics::default() });
            m.push(Metrics {
                env_steps,
                eval_return: Some(100.0),
                eval_upside_down: Some(share),
                ..Metrics::default()
            });
        }
        m
    }

    #[test]
    fn the_gate_reads_the_first_evaluation_past_its_step_and_the_one_before() {
        let gate = PostureAid { restart_upside_down_at: Some(30), ..PostureAid::default() };
        assert_eq!(gate.restart_gate(), Some((30, RESTART_SHARE, RESTART_ATTEMPTS)));
        let on_back = evaluations(&[(10, 0.0), (20, 0.9), (30, 0.7)]);
        assert_eq!(gate.restart_due(&on_back, 0), Some(0.8));
        // Before the gate, on a row without an evaluation, and at the evaluations after the
        // first one past the step it says nothing.
        assert_eq!(gate.restart_due(&on_back[..4], 0), None);
        assert_eq!(gate.restart_due(&on_back[..5], 0), None);
        let later = evaluations(&[(10, 0.0), (20, 0.9), (30, 0.1), (40, 0.9)]);
        assert_eq!(gate.restart_due(&later, 0), None);
        // The figure is a mean of two evaluations against the share, "at least" included.
        let fifth = evaluations(&[(20, 0.4), (30, 0.0)]);
        assert_eq!(gate.restart_due(&fifth, 0), None);
        let share = |x| PostureAid { restart_upside_down_share: Some(x), ..gate };
        assert_eq!(share(0.2).restart_due(&fifth, 0), Some(0.2));
        assert_eq!(share(0.0).restart_due(&evaluations(&[(30, 0.0)]), 0), Some(0.0));
        // Restarts run out; the last attempt trains on whatever its posture.
        assert_eq!(gate.restart_due(&on_back, RESTART_ATTEMPTS - 1), Some(0.8));
        assert_eq!(gate.restart_due(&on_back, RESTART_ATTEMPTS), None);
        let once = PostureAid { restart_attempts: Some(1), ..gate };
        assert_eq!(once.restart_due(&on_back, 1), None);
        assert_eq!(PostureAid::default().restart_due(&on_back, 0), None);
    }

    #[test]
    fn attempt_zero_is_the_runs_own_seed_and_later_attempts_meet_no_small_seed() {
        assert_eq!(attempt_seed(4, 0), 4);
        let seeds: Vec<u64> =
            (0..100).flat_map(|s| (0..4).map(move |a| attempt_seed(s, a))).collect();
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), seeds.len());
        assert!(
            (0..100).flat_map(|s| (1..4).map(move |a| attempt_seed(s, a))).all(|x| x > 1 << 32)
        );
    }

    #[test]
    fn the_gate_is_named_described_and_checked() {
        let gate = PostureAid { restart_upside_down_at: Some(30_000), ..PostureAid::default() };
        assert_eq!(gate.suffix('.'), ".restart30000");
        let set =
            PostureAid { restart_upside_down_share: Some(0.5), restart_attempts: Some(2), ..gate };
        assert_eq!(set.suffix('+'), "+restart30000+share0.5+attempts2");
        assert_eq!(
            set.describe(),
            " restarted with the next seed (at most 2 times) when its evaluations at step 30000 spend 0.5 of their ticks upside down"
        );
        assert!(gate.check("half-cheetah").is_ok());
        let refused = |a: PostureAid, task: &str, says: &str| {
            let e = a.check(task).unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        };
        refused(gate, "hopper", "has no posture measure");
        refused(
            PostureAid { restart_upside_down_at: Some(0), ..gate },
            "half-cheetah",
            "0 has none",
        );
        refused(PostureAid { restart_attempts: Some(0), ..gate }, "half-cheetah", "never restart");
        refused(
            PostureAid { restart_upside_down_share: Some(1.5), ..gate },
            "half-cheetah",
            "takes 0 to 1",
        );
        refused(
            PostureAid { restart_attempts: Some(2), ..PostureAid::default() },
            "half-cheetah",
            "it is not set",
        );
        // The gate is no aid that --upside-down-until could limit.
        refused(PostureAid { upside_down_until: Some(10), ..gate }, "half-cheetah", "none is set");
        // Starting at a later attempt: named, and only within the gate's attempts.
        let from1 = PostureAid { restart_first_attempt: Some(1), ..gate };
        assert_eq!(from1.suffix('.'), ".restart30000.from1");
        assert_eq!((gate.first_attempt(), from1.first_attempt()), (0, 1));
        assert!(from1.describe().ends_with(", starting at attempt 1"), "{}", from1.describe());
        assert!(
            PostureAid { restart_first_attempt: Some(3), ..gate }.check("half-cheetah").is_ok()
        );
        refused(
            PostureAid { restart_first_attempt: Some(4), ..gate },
            "half-cheetah",
            "attempts 0 to 3",
        );
        refused(
            PostureAid { restart_first_attempt: Some(1), ..PostureAid::default() },
            "half-cheetah",
            "it is not set",
        );
    }

    /// Flat and absent when unset: a `result.json` or checkpoint written before the type
    /// existed (every key at the top level, `null` or missing) reads the same.
    #[test]
    fn serialises_flat_and_reads_the_older_files() {
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct Outer {
            seed: u64,
            #[serde(flatten)]
            posture: PostureAid,
        }
        let o = Outer { seed: 3, posture: flipend10_until() };
        let text = serde_json::to_string(&o).unwrap();
        assert_eq!(
            text,
            r#"{"seed":3,"terminate_upside_down":10,"upright_reward":1.0,"upside_down_until":30000}"#
        );
        assert_eq!(serde_json::from_str::<Outer>(&text).unwrap(), o);
        let older = r#"{"seed":3,"truncate_upside_down":null,"terminate_upside_down":10,"upside_down_penalty":null,"upright_reward":1.0,"upside_down_until":30000}"#;
        assert_eq!(serde_json::from_str::<Outer>(older).unwrap(), o);
        let none = Outer { seed: 3, posture: PostureAid::default() };
        assert_eq!(serde_json::to_string(&none).unwrap(), r#"{"seed":3}"#);
        assert_eq!(serde_json::from_str::<Outer>(r#"{"seed":3}"#).unwrap(), none);
    }
}
