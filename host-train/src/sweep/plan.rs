//! The sweep plan (TOML) and the grid it expands to: the runs to train (deduplicated across
//! parts, one per task x method x training delay x seed), the evaluations of each final
//! blob, and the table rows that aggregate them over seeds.
//!
//! ```toml
//! name = "evidence"          # the sweep's name (default output folder sweeps/<name>)
//! steps = 100000             # environment steps of every run
//! seeds = [0, 1, 2]
//! eval_episodes = 10         # per evaluation of a final blob (default 10)
//! eval_seed = 100            # (default 100, as scripts/results.sh)
//!
//! [slurm]                    # used by --slurm
//! cpus_per_task = 2
//! time = "02:00:00"
//!
//! [[part]]                   # one table of the results
//! name = "delays"
//! task = "half-cheetah"
//! train = "uniform:0:10"     # the part's default training delay
//! eval = ["uniform:0:10"]    # the part's default evaluations (delay specs)
//! methods = ["da", "memoryless"]
//! # model = "large"          # model size of the part's runs (`train --model`; default the
//! #                          # reference model); other sizes add `.SIZE` to the run ids
//! [[part.cell]]              # a cell with its own training delay or evaluations
//! method = "undelayed"
//! eval = ["fixed:0"]
//!
//! [[part.cell]]              # a baseline at fewer seeds than the plan's (its row says
//! method = "stack"           # 3/3 seeds; Welch's test takes unequal counts)
//! seeds = [0, 1, 2]
//!
//! [[part.cell]]              # the same method with other learner settings
//! method = "da"
//! learner = "dv3"            # a `host-train train --learner` preset (default: the part's,
//!                            # else the trainer's default)
//!
//! [[part.cell]]              # quantisation-aware from step 95000 on (`train --qat`): the
//! method = "da"              # run id gains `.qat95000`, its blob is int8; an f32 run's
//! qat_from = 95000           # folder copied in before that step is continued
//!
//! [[part]]                   # a stochastic task: Gaussian noise of variance 0.6 on the
//! name = "noise"             # normalised action before the plant, in training and in the
//! task = "half-cheetah"      # final blobs' evaluations (`train --action-noise`); the run
//! train = "uniform:0:10"     # ids gain `.noise0.6`; a cell may set its own `action_noise`
//! eval = ["uniform:0:10"]
//! action_noise = 0.6
//! methods = ["da", "stack"]
//!
//! [[gap]]                    # does da's lead over memoryless change from part to part?
//! name = "hidden"
//! a = "da"                   # cells as METHOD or METHOD@TRAIN-DELAY
//! b = "memoryless"
//! base = "delays"
//! part = "hidden"            # (another [[part]], e.g. task = "half-cheetah-pos")
//! eval = "uniform:0:10"      # needed only when a cell has several evaluations
//! ```
//!
//! Each final blob is evaluated with its method's agent (`belief` for da, da-inference and
//! undelayed; `memoryless`, `wait`, `stack` for those) under each evaluation delay, as
//! `scripts/results.sh` does. Rows are compared (Welch) against the part's `reference`
//! (`"METHOD"` or `"METHOD@TRAIN-DELAY"`; default `da` at the part's training delay) at the
//! same evaluation delay. A `[[gap]]` tests whether `a - b` in `part` equals `a - b` in
//! `base` (a Welch-Satterthwaite contrast over the four rows' seeds). A cell label may name
//! a learner preset with `#`: `da#dv3`, `da@uniform:0:20#legacy`.

use crate::error::{Result, TrainError};
use crate::imagination::ImagMode;
use crate::train::{LearnerPreset, Method, ModelSize, TRAINER_DEFAULT, TrainConfig};
use firmware_sim::closed_loop::Agent;
use firmware_sim::delay::DelaySpec;
use firmware_sim::plant::Task;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// A sweep plan as written in the TOML file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// The sweep's name.
    pub name: String,
    /// Environment steps of every run.
    #[serde(default = "default_steps")]
    pub steps: u64,
    /// Seeds; every cell runs once per seed.
    pub seeds: Vec<u64>,
    /// Episodes per evaluation of a final blob.
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: usize,
    /// Seed of the evaluations.
    #[serde(default = "default_eval_seed")]
    pub eval_seed: u64,
    /// Slurm settings (`--slurm`).
    #[serde(default)]
    pub slurm: SlurmSettings,
    /// The parts (tables) of the sweep.
    #[serde(rename = "part")]
    pub parts: Vec<Part>,
    /// Differences of gaps between parts to test (`[[gap]]`).
    #[serde(default, rename = "gap")]
    pub gaps: Vec<GapSpec>,
}

fn default_steps() -> u64 {
    100_000
}
fn default_eval_episodes() -> usize {
    10
}
fn default_eval_seed() -> u64 {
    100
}

/// Slurm job-array settings.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmSettings {
    /// CPUs per array task (also the run's `--threads`).
    #[serde(default = "default_cpus")]
    pub cpus_per_task: usize,
    /// Time limit per array task (`HH:MM:SS` or Slurm's other forms).
    #[serde(default = "default_time")]
    pub time: String,
    /// Partition, if not the cluster's default.
    pub partition: Option<String>,
    /// Memory per array task (e.g. `8G`), if not the cluster's default.
    pub mem: Option<String>,
    /// Most array tasks running at once (`--array=0-N%M`).
    pub max_parallel: Option<usize>,
}

fn default_cpus() -> usize {
    2
}
fn default_time() -> String {
    "02:00:00".into()
}

impl Default for SlurmSettings {
    fn default() -> Self {
        SlurmSettings {
            cpus_per_task: default_cpus(),
            time: default_time(),
            partition: None,
            mem: None,
            max_parallel: None,
        }
    }
}

/// One part (table) of the plan.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Part {
    /// Name (table heading).
    pub name: String,
    /// Task of every cell.
    pub task: String,
    /// Default training delay of the part's cells.
    pub train: Option<String>,
    /// Default evaluation delays of the part's cells.
    #[serde(default)]
    pub eval: Vec<String>,
    /// Methods with the part's defaults (shorthand for cells).
    #[serde(default)]
    pub methods: Vec<Method>,
    /// Default learner preset of the part's cells (default: the trainer's).
    pub learner: Option<LearnerPreset>,
    /// Model size of every run of the part (default: the device-sized reference model);
    /// other sizes add `.SIZE` to the run ids (`host-train train --model`).
    pub model: Option<ModelSize>,
    /// Cells with their own settings.
    #[serde(default, rename = "cell")]
    pub cells: Vec<CellSpec>,
    /// The task's action-noise variance for every cell of the part (a cell may set its own):
    /// the part's labels and reference name its noisy cells.
    pub action_noise: Option<f64>,
    /// The row the others are tested against: `METHOD` or `METHOD@TRAIN-DELAY`.
    pub reference: Option<String>,
}

/// A cell: one method trained under one delay, evaluated under some.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellSpec {
    /// Method.
    pub method: Method,
    /// Training delay (default: the part's).
    pub train: Option<String>,
    /// Evaluation delays (default: the part's).
    pub eval: Option<Vec<String>>,
    /// Window D (default: 10, or the smallest supported window covering the delay's maximum).
    pub max_delay: Option<u32>,
    /// Seeds of this cell (default: the plan's `seeds`): a baseline run at fewer seeds than
    /// the cell it is compared with, in one table.
    pub seeds: Option<Vec<u64>>,
    /// Learner preset (default: the part's).
    pub learner: Option<LearnerPreset>,
    /// Quantisation-aware training from this environment step on (`train --qat`;
    /// [`TrainConfig::qat_from`]); below the plan's `steps`.
    pub qat_from: Option<u64>,
    /// Imagination (`train --imagination`; da only): the run id gains `.imagbelief` or
    /// `.imagpost`.
    pub imagination: Option<ImagMode>,
    /// The belief branch passes no gradient (`train --detach-belief`; id `.detached`).
    pub detach_belief: Option<bool>,
    /// The task's action-noise variance (`train --action-noise`): the run id gains
    /// `.noiseALPHA`, and the final blob's evaluations run with the same noise.
    pub action_noise: Option<f64>,
    /// The delay filter's step budget (`train --step-budget`; da and da-inference): the run
    /// id gains `.budgetB`, and the final blob's evaluations run the budgeted filter.
    pub step_budget: Option<u32>,
}

/// A difference of gaps: does the lead of cell `a` over cell `b` change from part `base` to
/// part `part`? (The paper's "the gap grows where the observation hides the state".)
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GapSpec {
    /// Name (its row in the gaps table).
    pub name: String,
    /// The leading cell, in both parts: `METHOD` or `METHOD@TRAIN-DELAY`.
    pub a: String,
    /// The trailing cell, in both parts.
    pub b: String,
    /// The part where the gap is measured first.
    pub base: String,
    /// The part where it is measured again; the test is gap(part) - gap(base) = 0.
    pub part: String,
    /// Evaluation delay of the four rows (needed only when a cell has several).
    pub eval: Option<String>,
}

/// A resolved [`GapSpec`].
#[derive(Clone, Debug, PartialEq)]
pub struct Gap {
    /// Name.
    pub name: String,
    /// Row indices: `a` and `b` in the base part, then `a` and `b` in the other part.
    pub rows: [usize; 4],
}

/// One evaluation of a final blob: agent and delay.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EvalSpec {
    /// Agent.
    pub agent: Agent,
    /// Delay spec.
    pub delay: String,
}

impl EvalSpec {
    /// `agent@delay`, the key in result files.
    pub fn key(&self) -> String {
        format!("{}@{}", self.agent.name(), self.delay)
    }
}

/// One training run of the grid.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    /// Folder name: `task.method.delay.sSEED`.
    pub id: String,
    /// Task.
    pub task: String,
    /// Method.
    pub method: Method,
    /// Training delay.
    pub delay: String,
    /// Window D.
    pub max_delay: u32,
    /// Seed.
    pub seed: u64,
    /// Learner preset.
    pub learner: LearnerPreset,
    /// Model size.
    pub model: ModelSize,
    /// Quantisation-aware from this environment step on.
    pub qat_from: Option<u64>,
    /// Imagination.
    pub imagination: ImagMode,
    /// The belief branch passes no gradient.
    pub detach_belief: bool,
    /// The task's action-noise variance.
    pub action_noise: Option<f64>,
    /// The delay filter's step budget.
    pub step_budget: Option<u32>,
    /// Evaluations of its final blob.
    pub evals: Vec<EvalSpec>,
}

impl RunSpec {
    /// The run's training settings for `steps` environment steps (`quick`: the smoke test's
    /// short episodes), as `train` would take them; the sweep trains with these.
    pub fn train_config(&self, steps: u64, quick: bool) -> TrainConfig {
        let mut cfg =
            TrainConfig::new(&self.task, &self.delay, self.method, steps, self.seed, quick)
                .with_preset(self.learner);
        cfg.max_delay = self.max_delay;
        cfg.model = self.model;
        cfg.qat_from = self.qat_from;
        cfg.imagination = self.imagination;
        cfg.detach_belief = self.detach_belief;
        cfg.action_noise = self.action_noise;
        cfg.step_budget = self.step_budget;
        cfg
    }
}

/// One row of a results table: a cell at one evaluation, over the seeds.
#[derive(Clone, Debug)]
pub struct Row {
    /// Part name.
    pub part: String,
    /// Task.
    pub task: String,
    /// Method.
    pub method: Method,
    /// Training delay.
    pub train: String,
    /// Learner preset.
    pub learner: LearnerPreset,
    /// Quantisation-aware from this environment step on.
    pub qat_from: Option<u64>,
    /// Imagination.
    pub imagination: ImagMode,
    /// The belief branch passes no gradient.
    pub detach_belief: bool,
    /// The task's action-noise variance.
    pub action_noise: Option<f64>,
    /// The delay filter's step budget.
    pub step_budget: Option<u32>,
    /// Evaluation.
    pub eval: EvalSpec,
    /// The run ids, one per seed (the plan's seed order).
    pub runs: Vec<String>,
    /// Whether this row is its part's reference at its evaluation.
    pub is_reference: bool,
    /// The reference row's index for the Welch test (same part and evaluation), if any.
    pub reference: Option<usize>,
}

/// The expanded plan.
#[derive(Clone, Debug)]
pub struct Grid {
    /// The plan.
    pub plan: Plan,
    /// Runs, in plan order (the Slurm array index is the position here).
    pub runs: Vec<RunSpec>,
    /// Table rows, in plan order.
    pub rows: Vec<Row>,
    /// Differences of gaps, in plan order.
    pub gaps: Vec<Gap>,
}

/// Most environment steps of a plan's runs.
pub const MAX_STEPS: u64 = 10_000_000;
/// Most evaluation episodes per blob.
pub const MAX_EVAL_EPISODES: usize = 10_000;
/// Most threads per Slurm task (the trainer's `--threads` limit).
pub const MAX_CPUS_PER_TASK: usize = 64;

/// Refuses a name that is not a safe path component: 1 to 64 ASCII letters, digits, `-`,
/// `_` or `.`, not starting with `.` (so no `..`, no hidden folders, no separators).
fn safe_name(what: &str, s: &str) -> Result<()> {
    let ok = (1..=64).contains(&s.len())
        && !s.starts_with('.')
        && s.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'));
    if ok {
        Ok(())
    } else {
        Err(TrainError::BadPlan(format!(
            "{what} {:?} is not a safe folder name: use 1 to 64 letters, digits, `-`, `_` or `.`, not starting with `.`",
            s.chars().take(40).collect::<String>()
        )))
    }
}

/// Refuses an empty seed list or one that names a seed twice (the error completes
/// "`seeds` ...").
fn check_seeds(seeds: &[u64]) -> std::result::Result<(), String> {
    if seeds.is_empty() {
        return Err("is empty: every cell runs once per seed".into());
    }
    let mut seen = seeds.to_vec();
    seen.sort_unstable();
    seen.dedup();
    if seen.len() != seeds.len() {
        return Err("lists a seed twice".into());
    }
    Ok(())
}

/// Whether `s` is a Slurm time limit: `M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`, `D-H:M:S`
/// (decimal numbers), `UNLIMITED` or `INFINITE`.
fn is_slurm_time(s: &str) -> bool {
    if matches!(s, "UNLIMITED" | "INFINITE") {
        return true;
    }
    let num = |p: &str| (1..=6).contains(&p.len()) && p.bytes().all(|b| b.is_ascii_digit());
    let (days, rest) = match s.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, s),
    };
    let parts: Vec<&str> = rest.split(':').collect();
    days.is_none_or(num) && (1..=3).contains(&parts.len()) && parts.iter().all(|p| num(p))
}

impl SlurmSettings {
    /// Refuses settings that would not make a valid `#SBATCH` line (or would change the
    /// script: newlines, spaces), each with one line naming the field.
    fn check(&self) -> Result<()> {
        if !(1..=MAX_CPUS_PER_TASK).contains(&self.cpus_per_task) {
            return Err(TrainError::BadPlan(format!(
                "[slurm] cpus_per_task = {} is out of range: it takes 1 to {MAX_CPUS_PER_TASK} (the trainer's --threads)",
                self.cpus_per_task
            )));
        }
        if !is_slurm_time(&self.time) {
            return Err(TrainError::BadPlan(format!(
                "[slurm] time = {:?} is not a Slurm time limit (MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS)",
                self.time.chars().take(40).collect::<String>()
            )));
        }
        if let Some(p) = &self.partition {
            let ok = (1..=64).contains(&p.len())
                && p.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b','));
            if !ok {
                return Err(TrainError::BadPlan(format!(
                    "[slurm] partition = {:?} is not a partition name (letters, digits, `-`, `_`, `.`; `,` between several)",
                    p.chars().take(40).collect::<String>()
                )));
            }
        }
        if let Some(m) = &self.mem {
            let digits = m.trim_end_matches(['K', 'M', 'G', 'T']);
            let ok = m.len() - digits.len() <= 1
                && (1..=12).contains(&digits.len())
                && digits.bytes().all(|b| b.is_ascii_digit())
                && digits.bytes().any(|b| b != b'0');
            if !ok {
                return Err(TrainError::BadPlan(format!(
                    "[slurm] mem = {:?} is not a Slurm memory size (a positive number, optionally K, M, G or T: `8G`)",
                    m.chars().take(40).collect::<String>()
                )));
            }
        }
        if self.max_parallel == Some(0) {
            return Err(TrainError::BadPlan(
                "[slurm] max_parallel = 0: at least one array task must run".into(),
            ));
        }
        Ok(())
    }
}

/// Stands in for characters that do not belong in a folder name.
fn slug(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '.' { c } else { '-' }).collect()
}

/// The window for a training delay: 10 (the trainer's default), or the smallest window
/// firmware-sim compiles that covers the delay's largest value.
fn default_window(delay: &str) -> u32 {
    let parts: Vec<&str> = delay.split(':').collect();
    let top = match parts.as_slice() {
        ["uniform", _, b] => b.parse::<u32>().ok(),
        ["fixed", n] => n.parse::<u32>().ok(),
        _ => None,
    };
    match top {
        Some(top) if top > 10 => {
            firmware_sim::models::SUPPORTED_D.iter().copied().find(|&d| d >= top).unwrap_or(top)
        }
        _ => 10,
    }
}

/// A parsed cell label.
struct CellLabel {
    method: Method,
    /// Training delay (`None`: any).
    train: Option<String>,
    /// Learner preset (`None`: any).
    learner: Option<LearnerPreset>,
}

/// A cell label, `METHOD`, `METHOD@TRAIN-DELAY`, either with `#LEARNER`: the method, the
/// training delay (`default_train` when the label has none) and the learner preset.
fn parse_cell(label: &str, default_train: Option<&String>) -> Option<CellLabel> {
    let (label, learner) = match label.split_once('#') {
        Some((l, p)) => (l, Some(<LearnerPreset as clap::ValueEnum>::from_str(p, false).ok()?)),
        None => (label, None),
    };
    let (m, t) = match label.split_once('@') {
        Some((m, t)) => (m, Some(t.to_string())),
        None => (label, default_train.cloned()),
    };
    let method = <Method as clap::ValueEnum>::from_str(m, false).ok()?;
    Some(CellLabel { method, train: t, learner })
}

/// Whether a row is the cell (any training delay or learner where the label has none; a
/// label never names a quantisation-aware row, which is compared with the plain run's
/// reference).
fn is_cell(row: &Row, cell: &CellLabel, noise: Option<f64>) -> bool {
    row.qat_from.is_none()
        && row.imagination == ImagMode::FilterStart
        && !row.detach_belief
        && row.step_budget.is_none()
        && row.action_noise == noise
        && row.method == cell.method
        && cell.train.as_ref().is_none_or(|t| &row.train == t)
        && cell.learner.is_none_or(|p| row.learner == p)
}

/// Whether a method trains without delays (undelayed, and da-inference, which deploys that
/// model with the delay filter).
pub fn trains_undelayed(method: Method) -> bool {
    matches!(method, Method::Undelayed | Method::DaInference)
}

/// The agent that runs a method's blob.
pub fn agent_for(method: Method) -> Agent {
    match method {
        Method::Da | Method::DaInference | Method::Undelayed => Agent::Belief,
        Method::Memoryless => Agent::Memoryless,
        Method::Wait => Agent::Wait,
        Method::Stack => Agent::Stack,
    }
}

impl Grid {
    /// Reads and expands a plan file.
    pub fn load(path: &Path) -> Result<Grid> {
        let text = firmware_sim::inputs::read_to_string(path)
            .map_err(|e| TrainError::Io(format!("cannot read the plan: {e}")))?;
        Grid::parse(&text).map_err(|e| TrainError::BadPlan(format!("{}: {e}", path.display())))
    }

    /// Parses and expands plan text; every task, delay and method is checked here, before
    /// any work starts.
    pub fn parse(text: &str) -> Result<Grid> {
        if let Ok(value) = text.parse::<toml::Table>() {
            crate::retired::check_toml(&value).map_err(TrainError::BadPlan)?;
        }
        let plan: Plan =
            toml::from_str(text).map_err(|e| TrainError::BadPlan(e.message().to_string()))?;
        Grid::expand(plan)
    }

    fn expand(plan: Plan) -> Result<Grid> {
        safe_name("`name`", &plan.name)?;
        if !(1..=MAX_STEPS).contains(&plan.steps) {
            return Err(TrainError::BadPlan(format!(
                "`steps` = {} is out of range: it takes 1 to {MAX_STEPS}",
                plan.steps
            )));
        }
        if plan.eval_episodes > MAX_EVAL_EPISODES {
            return Err(TrainError::BadPlan(format!(
                "`eval_episodes` = {} is out of range: it takes 1 to {MAX_EVAL_EPISODES}",
                plan.eval_episodes
            )));
        }
        plan.slurm.check()?;
        let mut gap_names: Vec<&str> = Vec::new();
        for g in &plan.gaps {
            // A gap names a row of results.md and gaps.csv (not a path): printable text
            // without the separators of those tables.
            let ok = (1..=64).contains(&g.name.chars().count())
                && !g.name.chars().any(|c| c.is_control() || matches!(c, ',' | '"' | '|'));
            if !ok {
                return Err(TrainError::BadPlan(format!(
                    "a gap's `name` {:?} must be 1 to 64 printable characters without `,`, `\"` or `|`",
                    g.name.chars().take(40).collect::<String>()
                )));
            }
            if gap_names.contains(&g.name.as_str()) {
                return Err(TrainError::BadPlan(format!("gap `{}` appears twice", g.name)));
            }
            gap_names.push(&g.name);
        }
        check_seeds(&plan.seeds).map_err(|e| TrainError::BadPlan(format!("`seeds` {e}")))?;
        if plan.steps == 0 {
            return Err(TrainError::BadPlan(
                "`steps` is 0: a run needs at least one environment step".into(),
            ));
        }
        if plan.eval_episodes == 0 {
            return Err(TrainError::BadPlan("`eval_episodes` is 0".into()));
        }
        if plan.parts.is_empty() {
            return Err(TrainError::BadPlan("the plan has no [[part]]".into()));
        }
        let mut runs: Vec<RunSpec> = Vec::new();
        let mut index: BTreeMap<String, usize> = BTreeMap::new();
        let mut rows: Vec<Row> = Vec::new();
        let mut part_names = Vec::new();
        let mut part_rows: Vec<std::ops::Range<usize>> = Vec::new();
        for part in &plan.parts {
            safe_name("a part's `name`", &part.name)?;
            if part_names.contains(&part.name) {
                return Err(TrainError::BadPlan(format!("part `{}` appears twice", part.name)));
            }
            part_names.push(part.name.clone());
            let task = Task::parse(&part.task)
                .map_err(|e| TrainError::BadPlan(format!("part `{}`: {e}", part.name)))?;
            let task = task.name();
            let mut cells: Vec<CellSpec> = part
                .methods
                .iter()
                .map(|&method| CellSpec {
                    method,
                    train: None,
                    eval: None,
                    max_delay: None,
                    seeds: None,
                    learner: None,
                    qat_from: None,
                    imagination: None,
                    detach_belief: None,
                    action_noise: None,
                    step_budget: None,
                })
                .collect();
            cells.extend(part.cells.iter().cloned());
            if cells.is_empty() {
                return Err(TrainError::BadPlan(format!(
                    "part `{}` has no methods or cells",
                    part.name
                )));
            }
            let first_row = rows.len();
            for cell in &cells {
                let train = cell.train.clone().or_else(|| part.train.clone()).ok_or_else(|| {
                    TrainError::BadPlan(format!(
                        "part `{}`: {} has no training delay (set `train` on the part or the cell)",
                        part.name,
                        cell.method.name()
                    ))
                })?;
                let evals = cell.eval.clone().unwrap_or_else(|| part.eval.clone());
                if evals.is_empty() {
                    return Err(TrainError::BadPlan(format!(
                        "part `{}`: {} has no evaluations (set `eval` on the part or the cell)",
                        part.name,
                        cell.method.name()
                    )));
                }
                let max_delay = cell.max_delay.unwrap_or_else(|| default_window(&train));
                let learner = cell.learner.or(part.learner).unwrap_or(TRAINER_DEFAULT);
                let ctx = |e: String| {
                    TrainError::BadPlan(format!(
                        "part `{}`, {}: {e}",
                        part.name,
                        cell.method.name()
                    ))
                };
                if !firmware_sim::models::SUPPORTED_D.contains(&max_delay) {
                    return Err(ctx(format!(
                        "window D = {max_delay} is not one firmware-sim compiles ({:?})",
                        firmware_sim::models::SUPPORTED_D
                    )));
                }
                DelaySpec::parse(&train, max_delay).map_err(|e| ctx(e.to_string()))?;
                if let Some(q) = cell.qat_from.filter(|&q| q >= plan.steps) {
                    return Err(ctx(format!(
                        "qat_from = {q} is not below the plan's steps ({}): no update would be quantisation-aware",
                        plan.steps
                    )));
                }
                if cell.method == Method::Stack {
                    // Checked here, not when the run starts: the stacked model is compiled into
                    // firmware-sim for some (frame, actions, window) shapes only.
                    let plant = firmware_sim::plant::Plant::new(
                        Task::parse(&task).map_err(|e| ctx(e.to_string()))?,
                        &firmware_sim::plant::assets_dir().map_err(|e| ctx(e.to_string()))?,
                    )
                    .map_err(|e| ctx(e.to_string()))?;
                    let shape = (plant.obs_dim() as u32, plant.act_dim() as u32, max_delay + 1);
                    if !firmware_sim::models::STACK_SHAPES.contains(&shape) {
                        return Err(ctx(format!(
                            "method stack at D = {max_delay} is not compiled into firmware-sim for {task} (frames of {}, {} actions); it runs (frame, actions, window D + 1) in {:?}",
                            shape.0,
                            shape.1,
                            firmware_sim::models::STACK_SHAPES
                        )));
                    }
                }
                let agent = agent_for(cell.method);
                let evals: Vec<EvalSpec> = evals
                    .iter()
                    .map(|d| {
                        DelaySpec::parse(d, max_delay)
                            .map_err(|e| ctx(format!("evaluation: {e}")))?;
                        Ok(EvalSpec { agent, delay: d.clone() })
                    })
                    .collect::<Result<_>>()?;
                // da-inference trains exactly as undelayed (the same code path and random
                // stream: only its periodic evaluations run under delays), so both cells share
                // the undelayed run, whose final blob is evaluated with each one's agent and
                // delays. The training delay does not affect an undelayed run.
                let run_method =
                    if trains_undelayed(cell.method) { Method::Undelayed } else { cell.method };
                let base = if trains_undelayed(cell.method) {
                    format!("{task}.undelayed")
                } else {
                    format!("{task}.{}.{}", cell.method.name(), slug(&train))
                };
                let base = match cell.max_delay {
                    Some(d) if d != default_window(&train) => format!("{base}.d{d}"),
                    _ => base,
                };
                // `legacy` runs keep the ids they had before presets existed.
                let base = if learner == LearnerPreset::Legacy {
                    base
                } else {
                    format!("{base}.{}", learner.name())
                };
                let model = part.model.unwrap_or_default();
                let base = match model {
                    ModelSize::Reference => base,
                    other => format!("{base}.{}", other.name()),
                };
                let base = match cell.qat_from {
                    Some(q) => format!("{base}.qat{q}"),
                    None => base,
                };
                let imagination = cell.imagination.unwrap_or_default();
                let detach_belief = cell.detach_belief.unwrap_or(false);
                if imagination != ImagMode::FilterStart && cell.method != Method::Da {
                    return Err(ctx(format!(
                        "imagination = \"{}\" is for method da only",
                        imagination.name()
                    )));
                }
                if detach_belief && imagination != ImagMode::Belief {
                    return Err(ctx(
                        "detach_belief = true detaches the belief branch of imagination = \"belief\", which the cell does not set".into(),
                    ));
                }
                let base =
                    base + imagination.suffix() + if detach_belief { ".detached" } else { "" };
                let action_noise = cell.action_noise.or(part.action_noise);
                firmware_sim::closed_loop::check_action_noise(action_noise)
                    .map_err(|e| ctx(e.to_string().replace("--action-noise", "action_noise =")))?;
                let base = match action_noise {
                    Some(a) => format!("{base}.noise{a}"),
                    None => base,
                };
                let step_budget = cell.step_budget;
                firmware_sim::closed_loop::check_step_budget(step_budget)
                    .map_err(|e| ctx(e.to_string().replace("--step-budget", "step_budget =")))?;
                if step_budget.is_some() && !matches!(cell.method, Method::Da | Method::DaInference)
                {
                    return Err(ctx(
                        "step_budget is the delay filter's: for methods da and da-inference only"
                            .into(),
                    ));
                }
                let base = match step_budget {
                    Some(b) => format!("{base}.budget{b}"),
                    None => base,
                };
                let seeds = match &cell.seeds {
                    Some(s) => {
                        check_seeds(s).map_err(|e| ctx(format!("`seeds` {e}")))?;
                        s
                    }
                    None => &plan.seeds,
                };
                let mut ids = Vec::new();
                for &seed in seeds {
                    let id = format!("{base}.s{seed}");
                    let at = *index.entry(id.clone()).or_insert_with(|| {
                        runs.push(RunSpec {
                            id: id.clone(),
                            task: task.clone(),
                            method: run_method,
                            delay: train.clone(),
                            max_delay,
                            seed,
                            learner,
                            model,
                            qat_from: cell.qat_from,
                            imagination,
                            detach_belief,
                            action_noise,
                            step_budget,
                            evals: Vec::new(),
                        });
                        runs.len() - 1
                    });
                    for e in &evals {
                        if !runs[at].evals.contains(e) {
                            runs[at].evals.push(e.clone());
                        }
                    }
                    ids.push(id);
                }
                for e in evals {
                    let dup = rows[first_row..].iter().any(|r| {
                        r.method == cell.method
                            && r.train == train
                            && r.learner == learner
                            && r.qat_from == cell.qat_from
                            && r.imagination == imagination
                            && r.detach_belief == detach_belief
                            && r.action_noise == action_noise
                            && r.step_budget == step_budget
                            && r.eval == e
                    });
                    if dup {
                        return Err(ctx(format!(
                            "the cell {}@{train} evaluated under {} is listed twice",
                            cell.method.name(),
                            e.delay
                        )));
                    }
                    rows.push(Row {
                        part: part.name.clone(),
                        task: task.clone(),
                        method: cell.method,
                        train: train.clone(),
                        learner,
                        qat_from: cell.qat_from,
                        imagination,
                        detach_belief,
                        action_noise,
                        step_budget,
                        eval: e,
                        runs: ids.clone(),
                        is_reference: false,
                        reference: None,
                    });
                }
            }
            // The reference cell: named, or da at the part's training delay.
            let reference = match &part.reference {
                Some(r) => parse_cell(r, part.train.as_ref()).ok_or_else(|| {
                    TrainError::BadPlan(format!(
                        "part `{}`: reference `{r}` names no method",
                        part.name
                    ))
                })?,
                None => CellLabel {
                    method: Method::Da,
                    train: part.train.clone(),
                    learner: Some(part.learner.unwrap_or(TRAINER_DEFAULT)),
                },
            };
            let is_ref = |r: &Row| is_cell(r, &reference, part.action_noise);
            if part.reference.is_some() && !rows[first_row..].iter().any(is_ref) {
                return Err(TrainError::BadPlan(format!(
                    "part `{}`: the reference `{}` is not one of its cells",
                    part.name,
                    part.reference.as_deref().unwrap_or("")
                )));
            }
            for row in &mut rows[first_row..] {
                row.is_reference = is_ref(row);
            }
            for i in first_row..rows.len() {
                rows[i].reference = (first_row..rows.len()).find(|&j| {
                    rows[j].is_reference && rows[j].eval.delay == rows[i].eval.delay && j != i
                });
            }
            part_rows.push(first_row..rows.len());
        }
        let mut gaps = Vec::new();
        for spec in &plan.gaps {
            let ctx = |e: String| TrainError::BadPlan(format!("gap `{}`: {e}", spec.name));
            let mut found = [0; 4];
            for (k, (part_name, label)) in [
                (&spec.base, &spec.a),
                (&spec.base, &spec.b),
                (&spec.part, &spec.a),
                (&spec.part, &spec.b),
            ]
            .into_iter()
            .enumerate()
            {
                let p = plan
                    .parts
                    .iter()
                    .position(|p| &p.name == part_name)
                    .ok_or_else(|| ctx(format!("no part `{part_name}`")))?;
                let cell = parse_cell(label, plan.parts[p].train.as_ref())
                    .ok_or_else(|| ctx(format!("`{label}` names no method")))?;
                let matches: Vec<usize> = part_rows[p]
                    .clone()
                    .filter(|&j| {
                        is_cell(&rows[j], &cell, plan.parts[p].action_noise)
                            && spec.eval.as_ref().is_none_or(|e| &rows[j].eval.delay == e)
                    })
                    .collect();
                found[k] = match matches.as_slice() {
                    [j] => *j,
                    [] => {
                        return Err(ctx(format!(
                            "part `{part_name}` has no cell `{label}`{}",
                            spec.eval
                                .as_ref()
                                .map_or(String::new(), |e| format!(" evaluated under {e}"))
                        )));
                    }
                    _ => {
                        return Err(ctx(format!(
                            "`{label}` in part `{part_name}` has {} rows; name one with `eval`, `METHOD@TRAIN-DELAY` or `METHOD#LEARNER`",
                            matches.len()
                        )));
                    }
                };
            }
            if found[0] == found[1] {
                return Err(ctx("`a` and `b` are the same cell".into()));
            }
            if spec.base == spec.part {
                return Err(ctx("`base` and `part` are the same part".into()));
            }
            gaps.push(Gap { name: spec.name.clone(), rows: found });
        }
        // Every run's training settings pass the checks `train` applies, before any work.
        for r in &runs {
            r.train_config(plan.steps, false).check().map_err(|e| {
                TrainError::BadPlan(format!(
                    "run {}: {e} (a cell's key is the flag's name with `_` for `-`)",
                    r.id
                ))
            })?;
        }
        // Every run through the trainer's own checks of task, model size, method and window,
        // so that a plan is refused here for what `train` would refuse at the run's start.
        for r in &runs {
            crate::train::run_dims(&r.train_config(plan.steps, false))
                .map_err(|e| TrainError::BadPlan(format!("run {}: {e}", r.id)))?;
        }
        Ok(Grid { plan, runs, rows, gaps })
    }

    /// The run with this id.
    pub fn run(&self, id: &str) -> Option<&RunSpec> {
        self.runs.iter().find(|r| r.id == id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLAN: &str = r#"
name = "t"
steps = 1000
seeds = [0, 1]

[[part]]
name = "delays"
task = "half-cheetah"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da", "memoryless", "da-inference"]
[[part.cell]]
method = "undelayed"
eval = ["fixed:0"]

[[part]]
name = "shift"
task = "half-cheetah"
reference = "da@uniform:0:20"
[[part.cell]]
method = "da"
train = "uniform:0:20"
eval = ["uniform:0:10", "uniform:10:20"]
[[part.cell]]
method = "da"
train = "uniform:0:10"
eval = ["uniform:0:10"]
"#;

    #[test]
    fn imagination_cells_have_their_own_ids_rows_and_checks() {
        let plan = PLAN.replacen(
            "method = \"undelayed\"\neval = [\"fixed:0\"]",
            "method = \"undelayed\"\neval = [\"fixed:0\"]\n[[part.cell]]\nmethod = \"da\"\nimagination = \"belief\"\n[[part.cell]]\nmethod = \"da\"\nimagination = \"belief\"\ndetach_belief = true\n[[part.cell]]\nmethod = \"da\"\nimagination = \"posterior-start\"",
            1,
        );
        let g = Grid::parse(&plan).unwrap();
        for (id, mode, detach) in [
            ("half-cheetah.da.uniform-0-10.imagbelief.s1", ImagMode::Belief, false),
            ("half-cheetah.da.uniform-0-10.imagbelief.detached.s0", ImagMode::Belief, true),
            ("half-cheetah.da.uniform-0-10.imagpost.s0", ImagMode::PosteriorStart, false),
            ("half-cheetah.da.uniform-0-10.s0", ImagMode::FilterStart, false),
        ] {
            let r = g.run(id).unwrap_or_else(|| panic!("{id}"));
            let c = r.train_config(1000, false);
            assert_eq!((c.imagination, c.detach_belief), (mode, detach), "{id}");
        }
        // Plain da stays the part's reference; the belief cell is tested against it.
        let belief =
            g.rows.iter().find(|r| r.imagination == ImagMode::Belief && !r.detach_belief).unwrap();
        let reference = &g.rows[belief.reference.unwrap()];
        assert_eq!((reference.method, reference.imagination), (Method::Da, ImagMode::FilterStart));
        for (cell, says) in [
            ("method = \"memoryless\"\nimagination = \"belief\"", "for method da only"),
            ("method = \"da\"\ndetach_belief = true", "does not set"),
        ] {
            let plan = PLAN.replacen(
                "method = \"undelayed\"\neval = [\"fixed:0\"]",
                &format!("method = \"undelayed\"\neval = [\"fixed:0\"]\n[[part.cell]]\n{cell}"),
                1,
            );
            let e = Grid::parse(&plan).unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
    }

    #[test]
    fn a_step_budget_cell_names_its_runs_and_is_a_variant() {
        let plan = PLAN.replacen(
            "method = \"undelayed\"\neval = [\"fixed:0\"]",
            "method = \"undelayed\"\neval = [\"fixed:0\"]\n[[part.cell]]\nmethod = \"da\"\nimagination = \"belief\"\nstep_budget = 4",
            1,
        );
        let g = Grid::parse(&plan).unwrap();
        let r = g.run("half-cheetah.da.uniform-0-10.imagbelief.budget4.s0").unwrap();
        assert_eq!(r.train_config(1000, false).step_budget, Some(4));
        assert_eq!(g.run("half-cheetah.da.uniform-0-10.s0").unwrap().step_budget, None);
        // The part's reference stays the plain da cell.
        let budgeted = g.rows.iter().find(|r| r.step_budget == Some(4)).unwrap();
        assert_eq!(g.rows[budgeted.reference.unwrap()].step_budget, None);
        for (cell, says) in [
            ("method = \"da\"\nstep_budget = 2", "step_budget = 2 is below"),
            ("method = \"wait\"\nstep_budget = 4", "da and da-inference only"),
        ] {
            let plan = PLAN.replacen(
                "method = \"undelayed\"\neval = [\"fixed:0\"]",
                &format!("method = \"undelayed\"\neval = [\"fixed:0\"]\n[[part.cell]]\n{cell}"),
                1,
            );
            let e = Grid::parse(&plan).unwrap_err().to_string();
            assert!(e.contains(says), "{cell}: {e}");
        }
    }

    #[test]
    fn action_noise_parts_name_their_runs_and_reference() {
        let plan = format!(
            "{PLAN}\n[[part]]\nname = \"noise\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\naction_noise = 0.6\nmethods = [\"da\", \"memoryless\"]\n"
        );
        let g = Grid::parse(&plan).unwrap();
        let r = g.run("half-cheetah.memoryless.uniform-0-10.noise0.6.s1").unwrap();
        assert_eq!(r.train_config(1000, false).action_noise, Some(0.6));
        assert_eq!(g.run("half-cheetah.da.uniform-0-10.s0").unwrap().action_noise, None);
        // In the noise part, memoryless is tested against the noisy da, not the plain one.
        let row =
            g.rows.iter().find(|r| r.part == "noise" && r.method == Method::Memoryless).unwrap();
        let reference = &g.rows[row.reference.unwrap()];
        assert_eq!((reference.method, reference.action_noise), (Method::Da, Some(0.6)));
        for bad in ["0", "-1", "nan", "1000"] {
            let e =
                Grid::parse(&plan.replace("action_noise = 0.6", &format!("action_noise = {bad}")))
                    .unwrap_err()
                    .to_string();
            assert!(e.contains("action_noise ="), "{bad}: {e}");
        }
    }

    /// `sweep --list` refuses what `train` would: the larger model on Hopper.
    #[test]
    fn a_run_the_trainer_refuses_is_refused_by_the_plan() {
        let plan = PLAN.replacen(
            "name = \"delays\"\ntask = \"half-cheetah\"",
            "name = \"delays\"\ntask = \"hopper\"\nmodel = \"large\"",
            1,
        );
        let e = Grid::parse(&plan).unwrap_err().to_string();
        assert!(e.contains("run hopper.") && e.contains("--model large"), "{e}");
    }

    #[test]
    fn a_cell_runs_its_own_seeds() {
        let plan = PLAN.replacen(
            "method = \"undelayed\"\neval = [\"fixed:0\"]",
            "method = \"undelayed\"\neval = [\"fixed:0\"]\nseeds = [1, 7]",
            1,
        );
        let g = Grid::parse(&plan).unwrap();
        let undelayed: Vec<&str> = g
            .runs
            .iter()
            .filter(|r| r.method == Method::Undelayed)
            .map(|r| r.id.as_str())
            .collect();
        // da-inference shares the undelayed run at the plan's seeds; the cell adds seed 7.
        assert_eq!(
            undelayed,
            ["half-cheetah.undelayed.s0", "half-cheetah.undelayed.s1", "half-cheetah.undelayed.s7"]
        );
        let row = g.rows.iter().find(|r| r.method == Method::Undelayed).unwrap();
        assert_eq!(row.runs, ["half-cheetah.undelayed.s1", "half-cheetah.undelayed.s7"]);
        assert_eq!(g.run("half-cheetah.undelayed.s7").unwrap().seed, 7);
        for (bad, says) in [("[]", "is empty"), ("[2, 2]", "lists a seed twice")] {
            let plan = PLAN.replacen(
                "method = \"undelayed\"\neval = [\"fixed:0\"]",
                &format!("method = \"undelayed\"\neval = [\"fixed:0\"]\nseeds = {bad}"),
                1,
            );
            let e = Grid::parse(&plan).unwrap_err().to_string();
            assert!(e.contains("undelayed") && e.contains(says), "{e}");
        }
    }

    #[test]
    fn expands_dedups_and_links_references() {
        let g = Grid::parse(PLAN).unwrap();
        let ids: Vec<&str> = g.runs.iter().map(|r| r.id.as_str()).collect();
        // The shift part's da@0:10 is the delays part's da run: trained once.
        assert_eq!(
            ids,
            [
                "half-cheetah.da.uniform-0-10.s0",
                "half-cheetah.da.uniform-0-10.s1",
                "half-cheetah.memoryless.uniform-0-10.s0",
                "half-cheetah.memoryless.uniform-0-10.s1",
                "half-cheetah.undelayed.s0",
                "half-cheetah.undelayed.s1",
                "half-cheetah.da.uniform-0-20.s0",
                "half-cheetah.da.uniform-0-20.s1",
            ]
        );
        let wide = g.run("half-cheetah.da.uniform-0-20.s0").unwrap();
        assert_eq!(wide.max_delay, 20);
        assert_eq!(wide.evals.len(), 2);
        assert_eq!(g.run("half-cheetah.da.uniform-0-10.s1").unwrap().max_delay, 10);
        assert_eq!(
            g.run("half-cheetah.memoryless.uniform-0-10.s0").unwrap().evals[0].agent,
            Agent::Memoryless
        );
        // da-inference and undelayed share one undelayed run with both evaluations.
        let undelayed = g.run("half-cheetah.undelayed.s1").unwrap();
        assert_eq!(undelayed.method, Method::Undelayed);
        let keys: Vec<String> = undelayed.evals.iter().map(|e| e.key()).collect();
        assert_eq!(keys, ["belief@uniform:0:10", "belief@fixed:0"]);
        assert_eq!(g.rows.len(), 7);
        assert_eq!(g.rows[2].method, Method::DaInference);
        assert_eq!(g.rows[2].runs, ["half-cheetah.undelayed.s0", "half-cheetah.undelayed.s1"]);
        // delays: da is the reference of memoryless and da-inference (same evaluation delay,
        // other agents); undelayed (fixed:0) has none.
        assert!(g.rows[0].is_reference && g.rows[0].reference.is_none());
        assert_eq!(g.rows[1].reference, Some(0));
        assert_eq!(g.rows[2].reference, Some(0));
        assert_eq!(g.rows[3].reference, None);
        // shift: da@0:10 under 0:10 is tested against da@0:20 under 0:10.
        assert!(g.rows[4].is_reference && g.rows[5].is_reference);
        assert_eq!(g.rows[6].reference, Some(4));
    }

    const GAPS: &str = r#"
[[part]]
name = "hidden"
task = "half-cheetah-pos"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da", "memoryless"]

[[gap]]
name = "hidden velocities"
a = "da"
b = "memoryless"
base = "delays"
part = "hidden"
"#;

    #[test]
    fn every_plan_error_is_a_bad_plan() {
        // A run's settings are checked by the trainer's own check, and still reported as the
        // plan's fault, with the run named.
        let too_short = PLAN.replacen("steps = 1000", "steps = 10", 1);
        for text in ["not toml [", "name = \"x\"", &too_short] {
            match Grid::parse(text) {
                Err(TrainError::BadPlan(_)) => {}
                other => panic!("{text:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn gaps_name_four_rows() {
        let g = Grid::parse(&format!("{PLAN}{GAPS}")).unwrap();
        // delays rows 0 (da) and 1 (memoryless); hidden rows 7 and 8 (after shift's 4..7).
        assert_eq!(g.gaps, [Gap { name: "hidden velocities".into(), rows: [0, 1, 7, 8] }]);
        assert_eq!(g.rows[7].task, "half-cheetah-pos");
        assert_eq!(g.rows[8].method, Method::Memoryless);
        // A cell with two evaluations needs `eval`: shift's da@0:20 against da@0:10.
        let shift = format!(
            "{PLAN}{GAPS}[[gap]]\nname = \"s\"\na = \"da@uniform:0:20\"\nb = \"da@uniform:0:10\"\nbase = \"shift\"\npart = \"delays\"\n"
        );
        let err = Grid::parse(&shift).unwrap_err().to_string();
        assert!(err.contains("gap `s`") && err.contains("2 rows"), "{err}");
        // With `eval` it resolves the base part, then finds no da@0:20 in delays.
        let err =
            Grid::parse(&format!("{shift}eval = \"uniform:0:10\"\n")).unwrap_err().to_string();
        assert!(err.contains("part `delays` has no cell `da@uniform:0:20`"), "{err}");
        let bad = |from: &str, to: &str| {
            Grid::parse(&format!("{PLAN}{}", GAPS.replacen(from, to, 1))).unwrap_err().to_string()
        };
        assert!(bad("base = \"delays\"", "base = \"delay\"").contains("no part `delay`"));
        assert!(bad("b = \"memoryless\"", "b = \"memoryles\"").contains("names no method"));
        assert!(bad("b = \"memoryless\"", "b = \"stack\"").contains("no cell `stack`"));
        assert!(bad("b = \"memoryless\"", "b = \"da\"").contains("same cell"));
        assert!(bad("base = \"delays\"", "base = \"hidden\"").contains("same part"));
        assert!(bad("base = \"delays\"", "base = \"delays\"\nwhat = 1").contains("what"));
    }

    #[test]
    fn the_committed_evidence_plan_expands() {
        let g = Grid::parse(include_str!("../../../plans/evidence.toml")).unwrap();
        assert_eq!(g.runs.len(), 33);
        assert_eq!(g.gaps.len(), 1);
        let [a1, b1, a2, b2] = g.gaps[0].rows.map(|i| &g.rows[i]);
        assert_eq!(
            (a1.task.as_str(), a1.method, b1.method),
            ("half-cheetah", Method::Da, Method::Memoryless)
        );
        assert_eq!(
            (a2.task.as_str(), a2.method, b2.method),
            ("half-cheetah-pos", Method::Da, Method::Memoryless)
        );
    }

    /// A part's model size reaches its runs and their ids; the reference model keeps the
    /// ids it had.
    #[test]
    fn a_parts_model_size_names_its_runs() {
        let text = "name = \"m\"\nsteps = 1000\nseeds = [0]\n\n[[part]]\nname = \"big\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmodel = \"large\"\nmethods = [\"da\"]\n\n[[part]]\nname = \"ref\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmethods = [\"da\"]\n";
        let g = Grid::parse(text).unwrap();
        assert_eq!(g.runs.len(), 2);
        assert_eq!(g.runs[0].id, "half-cheetah.da.uniform-0-10.large.s0");
        assert_eq!(g.runs[0].model, ModelSize::Large);
        assert_eq!(g.runs[1].id, "half-cheetah.da.uniform-0-10.s0");
        assert_eq!(g.runs[1].model, ModelSize::Reference);
        let bad = text.replace("\"large\"", "\"huge\"");
        assert!(Grid::parse(&bad).is_err());
    }

    /// A cell with a retired posture setting is refused, naming the setting and the binary
    /// that still runs it, in whichever table of the plan it stands.
    #[test]
    fn a_plan_with_a_retired_posture_setting_is_refused() {
        let text = "name = \"f\"\nsteps = 30000\nseeds = [2, 3]\n\n[[part]]\nname = \"large\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmodel = \"large\"\nmethods = [\"da\"]\n";
        assert!(Grid::parse(text).is_ok());
        for key in crate::retired::POSTURE_KEYS {
            let with = format!("{text}\n[[part.cell]]\nmethod = \"da\"\n{key} = 1\n");
            let e = Grid::parse(&with).unwrap_err().to_string();
            assert!(
                e.contains(&format!("`{key}`")) && e.contains(crate::retired::LAST_BINARY),
                "{key}: {e}"
            );
        }
    }

    /// A quantisation-aware cell is its own run and row (`.qatN`), compared with the f32
    /// cell as its reference; it reaches the run's training settings; a step the plan never
    /// reaches is refused.
    #[test]
    fn the_committed_large_model_plan_has_a_quantisation_aware_cell() {
        let text = include_str!("../../../plans/large-int8.toml");
        let g = Grid::parse(text).unwrap();
        let ids: Vec<&str> = g.runs.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "half-cheetah.da.uniform-0-10.large.s0",
                "half-cheetah.da.uniform-0-10.large.qat95000.s0"
            ]
        );
        assert_eq!(g.runs[1].train_config(100_000, false).qat_from, Some(95_000));
        assert_eq!(g.runs[0].train_config(100_000, false).qat_from, None);
        assert_eq!(g.rows.len(), 4);
        for r in &g.rows {
            assert_eq!(r.is_reference, r.qat_from.is_none());
            if r.qat_from.is_some() {
                assert_eq!(g.rows[r.reference.unwrap()].eval, r.eval);
            }
        }
        let late = text.replace("qat_from = 95000", "qat_from = 100000");
        let e = Grid::parse(&late).unwrap_err().to_string();
        assert!(e.contains("qat_from = 100000 is not below the plan's steps (100000)"), "{e}");
    }

    /// Cells of one method with different learner presets are different runs and rows; the
    /// default preset keeps the ids runs had before presets; `#PRESET` names a reference.
    #[test]
    fn the_committed_learner_plan_expands() {
        let g = Grid::parse(include_str!("../../../plans/learner.toml")).unwrap();
        assert_eq!(g.runs.len(), 21);
        assert_eq!(g.runs[0].id, "half-cheetah.da.uniform-0-10.dv3.s0");
        assert_eq!(g.runs[0].learner, LearnerPreset::Dv3);
        assert_eq!(g.runs[3].id, "half-cheetah.da.uniform-0-10.s0");
        assert_eq!(g.runs[3].learner, LearnerPreset::Legacy);
        assert_eq!(g.rows.len(), 7);
        let refs: Vec<LearnerPreset> =
            g.rows.iter().filter(|r| r.is_reference).map(|r| r.learner).collect();
        assert_eq!(refs, [LearnerPreset::Legacy]);
        assert!(g.rows.iter().all(|r| r.is_reference || r.reference == Some(1)));
        // An unknown preset in a label is refused with the label.
        let bad =
            include_str!("../../../plans/learner.toml").replace("\"da#legacy\"", "\"da#dv4\"");
        assert!(Grid::parse(&bad).unwrap_err().to_string().contains("da#dv4"));
    }

    #[test]
    fn refuses_bad_plans_with_the_reason() {
        let bad = |from: &str, to: &str| {
            Grid::parse(&PLAN.replacen(from, to, 1)).unwrap_err().to_string()
        };
        assert!(bad("seeds = [0, 1]", "seeds = []").contains("seeds"));
        assert!(bad("seeds = [0, 1]", "seeds = [1, 1]").contains("twice"));
        assert!(bad("\"memoryless\"", "\"memoryles\"").contains("memoryles"));
        assert!(bad("task = \"half-cheetah\"", "task = \"half-chetah\"").contains("half-chetah"));
        assert!(bad("eval = [\"fixed:0\"]", "eval = [\"uniform:0:30\"]").contains("evaluation"));
        assert!(bad("da@uniform:0:20", "da@uniform:0:5").contains("reference"));
        assert!(bad("steps = 1000", "stepz = 1000").contains("stepz"));
        // Names that would shape paths, and numbers without a bound.
        assert!(bad("name = \"t\"", "name = \"../../../x\"").contains("safe folder name"));
        assert!(bad("name = \"t\"", "name = \"\"").contains("safe folder name"));
        assert!(bad("name = \"delays\"", "name = \"../x\"").contains("a part's `name`"));
        assert!(bad("steps = 1000", "steps = 1000000000000").contains("`steps`"));
        let stack =
            PLAN.replacen("task = \"half-cheetah\"", "task = \"half-cheetah-pos\"", 1).replacen(
                "methods = [\"da\", \"memoryless\", \"da-inference\"]",
                "methods = [\"stack\"]",
                1,
            );
        let e = Grid::parse(&stack).unwrap_err().to_string();
        assert!(e.contains("method stack at D = 10 is not compiled"), "{e}");
        // The same method where it is compiled expands.
        Grid::parse(&stack.replacen("half-cheetah-pos", "hopper", 1)).unwrap();
        assert!(
            bad("steps = 1000", "steps = 1000\neval_episodes = 1000000000")
                .contains("eval_episodes")
        );
        // Each run's training settings get `train`'s checks at expansion: 10 steps cannot
        // hold one 64-step training window.
        let e = bad("steps = 1000", "steps = 10");
        assert!(e.contains("run half-cheetah.da.uniform-0-10.s0: --seq-len 64 exceeds"), "{e}");
    }

    /// Slurm settings go into `#SBATCH` lines: anything that is not Slurm's own spelling is
    /// refused (a newline would add a line, a space another option).
    #[test]
    fn refuses_slurm_settings_that_would_change_the_script() {
        let with = |slurm: &str| {
            Grid::parse(&PLAN.replacen(
                "seeds = [0, 1]",
                &format!("seeds = [0, 1]\n[slurm]\n{slurm}"),
                1,
            ))
        };
        for ok in [
            "time = \"30\"",
            "time = \"1-12\"",
            "time = \"2-03:04:05\"",
            "time = \"UNLIMITED\"",
            "mem = \"8G\"",
            "partition = \"cpu,gpu\"",
            "max_parallel = 2",
            "cpus_per_task = 64",
        ] {
            with(ok).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
        for (bad, want) in [
            ("time = \"02:00:00\\n#SBATCH --wrap=rm\"", "time"),
            ("time = \"lots\"", "time"),
            ("time = \"1:2:3:4\"", "time"),
            ("partition = \"cpu --wrap=x\"", "partition"),
            ("mem = \"lots\"", "mem"),
            ("mem = \"0G\"", "mem"),
            ("max_parallel = 0", "max_parallel"),
            ("cpus_per_task = 100000", "cpus_per_task"),
            ("cpus_per_task = 0", "cpus_per_task"),
        ] {
            let e = with(bad).unwrap_err().to_string();
            assert!(e.contains(want) && !e.contains('\n'), "{bad}: {e}");
        }
        let two = format!(
            "{PLAN}\n[[gap]]\nname = \"g\"\na = \"da\"\nb = \"memoryless\"\nbase = \"delays\"\npart = \"shift\"\n"
        );
        let _ = Grid::parse(&two);
        let twice = format!("{two}{}", &two[PLAN.len()..]);
        assert!(Grid::parse(&twice).unwrap_err().to_string().contains("appears twice"));
    }
}
