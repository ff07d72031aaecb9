//! The `host-train` command line.
use clap::{Parser, Subcommand};
use host_train::error::{Result, TrainError};
use host_train::train::{Method, TrainConfig, Trainer};
use std::path::{Path, PathBuf};

/// Delay-aware Dreamer training on the CPU (a small tape autodiff, with candle as its test
/// oracle); writes filter-core blobs. Errors print one
/// line and exit with code 2.
#[derive(Parser)]
#[command(name = "host-train", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a world model and actor-critic; writes metrics, a learning curve, checkpoints and
    /// the final blob into --out.
    Train(Box<TrainArgs>),
    /// Export a run's latest checkpoint as a blob, or write an existing blob again with other
    /// weights (e.g. a shipped f32 blob as int8).
    #[command(group(clap::ArgGroup::new("source").required(true).args(["run", "blob"])))]
    Export {
        /// Run folder (its latest checkpoint).
        #[arg(long)]
        run: Option<PathBuf>,
        /// An existing blob to write again (header kept, weights re-encoded).
        #[arg(long)]
        blob: Option<PathBuf>,
        /// Output blob.
        #[arg(long, default_value = "model.blob")]
        out: PathBuf,
        /// How to store the weight matrices: f32, or int8 with one f32 scale per row
        /// (post-training quantisation, format version 5; vectors stay f32).
        #[arg(long, value_enum, default_value_t = WeightsArg::F32)]
        weights: WeightsArg,
        /// Leave the decoder out: a blob for flashing (the device never runs the decoder;
        /// the larger model's blob is 105 KB smaller). firmware-sim runs it too, but its
        /// `--video` ghost needs the decoder.
        #[arg(long)]
        no_decoder: bool,
    },
    /// Benchmark: ms per world-model step, beliefs and actor-critic step; updates/s; for the
    /// device-sized and a 256-unit model (figures printed, JSON optional).
    Bench {
        /// Repetitions (median reported).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Threads (1 to 64): 2 runs the tape engine's two parts side by side; candle's baseline
        /// uses them for its matrix products.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Only the reference (device-sized) model.
        #[arg(long)]
        reference_only: bool,
        /// Only the tape engine (skip the candle baseline).
        #[arg(long)]
        tape_only: bool,
        /// One imagination-start count (default: 256 and 1024; 256 with --model).
        #[arg(long)]
        starts: Option<usize>,
        /// One model size instead of the reference and 256-unit pair: `large` is the shipped
        /// device model at the trainer's settings (16 x 64 batch, 256 starts, horizon 15).
        #[arg(long, value_enum)]
        model: Option<host_train::train::ModelSize>,
        /// Also time the tape's matrix products by shape and operand layout (per update,
        /// after each row; in the JSON too).
        #[arg(long)]
        products: bool,
        /// Also time each tape update with this imagination, right after today's (e.g.
        /// `belief`: the delay-aware imagination's cost against the default's).
        #[arg(long, value_enum)]
        imagination: Option<host_train::imagination::ImagMode>,
        /// With --imagination belief: also time it with the belief branch following a step
        /// budget's catch-up lag (the synthetic replay's delays are U{0,10} with 5% lost).
        #[arg(long = "step-budget", value_name = "STEPS")]
        step_budget: Option<u32>,
    },
    /// Compare runs: their evaluation curves in one PNG and a table (final and best eval
    /// return, env steps) on stdout and as CSV.
    Compare {
        /// Run folders (each with metrics.jsonl; labelled by method unless named NAME=DIR).
        #[arg(required = true)]
        runs: Vec<String>,
        /// Output PNG (the CSV goes next to it).
        #[arg(long, default_value = "compare.png")]
        out: PathBuf,
        /// Only evaluations at or before this many env steps (compare equal budgets).
        #[arg(long)]
        until: Option<u64>,
        /// Plot this metrics.csv column instead of the evaluation return (e.g.
        /// imag_real_ratio, actor_entropy, return_scale, adv_std, actor_grad_norm, wm_dyn).
        #[arg(long)]
        metric: Option<String>,
    },
    /// Run a grid of trainings from a plan file (tasks x delays x methods x seeds), each
    /// final blob evaluated as the plan says; locally with --jobs workers, or as a Slurm job
    /// array (--slurm); --collect aggregates what has finished. Resumable: finished runs are
    /// skipped, unfinished ones resumed from their last checkpoint.
    Sweep(SweepArgs),
    /// The belief gap by the newest frame's age on a blob's own episodes: the delay filter's
    /// belief against the posterior, the open-loop prediction on real data, and two imagined
    /// rolls from one state (forward only; table on stdout, JSON optional).
    BeliefGap {
        /// A trained blob with its decoder (a run's model.blob).
        #[arg(long)]
        blob: PathBuf,
        /// Task of the episodes.
        #[arg(long, default_value = "half-cheetah")]
        task: String,
        /// Delay law the episodes are collected under.
        #[arg(long, default_value = "uniform:0:10")]
        delay: String,
        /// Window D.
        #[arg(long, default_value_t = 10)]
        max_delay: u32,
        /// Episodes collected (the blob's belief agent, exploring as in training).
        #[arg(long, default_value_t = 5)]
        episodes: usize,
        /// Batches of 16 x 64 steps replayed.
        #[arg(long, default_value_t = 20)]
        batches: usize,
        /// Seed of the episodes and every draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write the table as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// What a trained run's actor-critic sees in imagination, on batches of its own replay
    /// at its last checkpoint: the trained critic's error by the belief's age, and the actor's
    /// gradient norm by path (world dynamics, belief branch) and how consistent each path
    /// is from batch to batch. Changes nothing of the run (table on stdout, JSON optional).
    Diagnose {
        /// The run folder (its `latest` checkpoint is read).
        run: PathBuf,
        /// Batches of the run's own shape replayed.
        #[arg(long, default_value_t = 20)]
        batches: usize,
        /// Seed of the batches and every draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write the tables as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Print a blob's header, dims, provenance and per-tensor statistics.
    Inspect {
        /// The blob.
        blob: PathBuf,
    },
}

fn fail(msg: impl std::fmt::Display) -> ! {
    // One line, whatever the message quotes from the input (control characters escaped).
    eprintln!("host-train: error: {}", firmware_sim::printable::escaped(&msg.to_string()));
    std::process::exit(2)
}

/// The commit this binary was built from (blob provenance; set by build.rs).
fn commit() -> String {
    env!("DA_BUILD_COMMIT").to_string()
}

fn writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| {
        TrainError::Io(format!("{}: cannot create the run folder: {e}", dir.display()))
    })?;
    let probe = dir.join(".write-test");
    std::fs::write(&probe, b"")
        .map_err(|e| TrainError::Io(format!("{}: not writable: {e}", dir.display())))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

/// Most environment steps of a `--quick` run.
const QUICK_MAX_STEPS: u64 = host_train::train::QUICK_STEPS;
/// Largest `--batch`: 1024 sequences of 64 steps already need several GB for the graph.
const MAX_BATCH: usize = host_train::train::MAX_BATCH;
/// `sweep --collect`'s exit status when the tables hold fewer runs than the plan has.
const INCOMPLETE_EXIT: i32 = 3;

/// Longest `--seq-len`.
const MAX_SEQ_LEN: usize = host_train::train::MAX_SEQ_LEN;
/// Most `--threads` (this kind of machine has 2 cores; more threads only contend).
const MAX_THREADS: usize = 64;

/// An override within `[lo, hi]`, or a one-line error naming the option and the range.
fn bounded<T: PartialOrd + Copy + std::fmt::Display>(
    name: &str,
    given: Option<T>,
    default: T,
    lo: T,
    hi: T,
) -> Result<T> {
    match given {
        None => Ok(default),
        Some(v) if v >= lo && v <= hi => Ok(v),
        Some(v) => Err(TrainError::BadSetting(format!(
            "{name} {v} is out of range: it takes {lo} to {hi}"
        ))),
    }
}

/// `host-train sweep` options.
#[derive(clap::Args)]
struct SweepArgs {
    /// The plan (TOML; format in docs/training.md and `host_train::sweep::plan`).
    plan: PathBuf,
    /// Sweep folder (default: sweeps/<plan name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Runs at once on this machine (default 1; only for running the grid here).
    #[arg(long, conflicts_with_all = ["slurm", "collect", "list", "run", "index"])]
    jobs: Option<usize>,
    /// Threads per run (default: this machine's cores / --jobs, at least 1).
    #[arg(long)]
    threads: Option<usize>,
    /// Tiny runs (a few hundred steps, one short evaluation episode): tests and smoke runs,
    /// not results.
    #[arg(long)]
    quick: bool,
    /// Write the Slurm job-array script (<out>/sweep.sbatch) instead of running.
    #[arg(long, conflicts_with_all = ["collect", "run", "index"])]
    slurm: bool,
    /// Aggregate the finished runs (results.csv, results.md, curves-<task>.png in <out>).
    #[arg(long, conflicts_with_all = ["run", "index"])]
    collect: bool,
    /// Print the grid: every run with its status.
    #[arg(long, conflicts_with_all = ["slurm", "collect", "run", "index"])]
    list: bool,
    /// Also copy each finished run's result.json, metrics.csv and model.blob to <DIR>/runs/<id>/ (a
    /// results folder to commit; --collect --out DIR rebuilds the tables from it).
    #[arg(long)]
    publish: Option<PathBuf>,
    /// Run only this run (by id; what the pool's workers do).
    #[arg(long)]
    run: Option<String>,
    /// Run only the run at this position (0-based; what a Slurm array task does).
    #[arg(long, conflicts_with = "run")]
    index: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Refuses a plan kept among the runs it makes: a run's own file (a worker appends its log
/// to `worker.log`, `--collect` rereads `result.json`), or anywhere under the sweep's or the
/// publish folder's `runs/`, whose folders the sweep writes. Checked before any run starts.
fn check_plan_outside_runs(plan: &Path, out: &Path, publish: Option<&Path>) -> Result<()> {
    firmware_sim::run_files::check_not_a_run_file(plan, "the plan")?;
    let real =
        |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| firmware_sim::atomic::resolved(p));
    let plan_real = real(plan);
    for (what, folder) in std::iter::once(("sweep", out)).chain(publish.map(|p| ("publish", p))) {
        let runs = real(&folder.join("runs"));
        if plan_real.starts_with(&runs) {
            return Err(TrainError::BadSetting(format!(
                "the plan {} is inside the {what} folder's runs/ ({}), whose run folders the sweep writes; keep it outside (plans/ is the place)",
                firmware_sim::printable::path(plan),
                firmware_sim::printable::path(&runs)
            )));
        }
    }
    Ok(())
}

/// Checks a `--json` output before the command's work ([`firmware_sim::run_files::check_output`]).
fn check_json_output(path: Option<&Path>) -> Result<()> {
    match path {
        Some(p) => Ok(firmware_sim::run_files::check_output(p, "--json")?),
        None => Ok(()),
    }
}

/// Writes `value` as pretty JSON to `--json`'s path, if one was given, and says so.
fn write_json(path: Option<&Path>, value: &impl serde::Serialize) -> Result<()> {
    let Some(p) = path else {
        return Ok(());
    };
    let text = serde_json::to_string_pretty(value).map_err(TrainError::io)?;
    firmware_sim::atomic::write_atomic(p, text.as_bytes()).map_err(TrainError::io)?;
    println!("wrote {}", firmware_sim::printable::path(p));
    Ok(())
}

/// Most repetitions of `bench` (each times every row; the default is 5).
const MAX_BENCH_REPS: usize = 1000;

/// Cores of this machine (1 if unknown).
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn sweep(a: SweepArgs) -> Result<()> {
    use host_train::sweep::{collect, plan::Grid, pool, run, slurm};
    let grid = Grid::load(&a.plan)?;
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("sweeps").join(&grid.plan.name));
    check_plan_outside_runs(&a.plan, &out, a.publish.as_deref())?;
    let opts = run::RunOptions {
        quick: a.quick,
        publish: a.publish.clone(),
        progress: !a.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
    };
    let abs = |p: &Path| std::path::absolute(p).map_err(|e| TrainError::io_at(p, e));
    if a.list {
        println!(
            "{} runs, {} environment steps each:",
            grid.runs.len(),
            run::run_steps(&grid, &opts)
        );
        for (i, r) in grid.runs.iter().enumerate() {
            let evals: Vec<String> = r.evals.iter().map(|e| e.key()).collect();
            let st = match run::status(&grid, r, &out, &opts) {
                run::Status::Done => "done".to_string(),
                run::Status::Evaluating => "evaluating".to_string(),
                run::Status::Partial(s) => format!("at {s} steps"),
                run::Status::Fresh => "not started".to_string(),
            };
            println!(
                "{i:>4}  {:<48} D {:<3} {st:<16} evals: {}",
                r.id,
                r.max_delay,
                evals.join(", ")
            );
        }
        return Ok(());
    }
    if a.collect {
        let c = collect::collect(&grid, &out, &out, &opts)?;
        print!("{}", c.markdown);
        for f in &c.files {
            println!("wrote {}", firmware_sim::printable::path(f));
        }
        if c.finished < c.planned {
            eprintln!(
                "host-train: the tables hold {} of the plan's {} runs (the rest are not finished)",
                c.finished, c.planned
            );
            std::process::exit(INCOMPLETE_EXIT);
        }
        return Ok(());
    }
    if a.slurm {
        slurm::check_output_dir(&abs(&out)?)?;
        writable(&out)?;
        std::fs::create_dir_all(out.join("slurm")).map_err(TrainError::io)?;
        let exe = std::env::current_exe().map_err(TrainError::io)?;
        let text = slurm::script(&grid, &exe, &abs(&a.plan)?, &abs(&out)?, a.quick);
        let path = out.join("sweep.sbatch");
        firmware_sim::atomic::write_atomic(&path, text.as_bytes())?;
        println!(
            "wrote {} ({} array tasks); submit with: sbatch {}",
            firmware_sim::printable::path(&path),
            grid.runs.len(),
            firmware_sim::printable::path(&path)
        );
        println!(
            "then aggregate with: host-train sweep {} --out {} --collect",
            a.plan.display(),
            out.display()
        );
        return Ok(());
    }
    let one = match (&a.run, a.index) {
        (Some(id), _) => Some(grid.run(id).ok_or_else(|| {
            TrainError::BadSetting(format!("--run {id}: no such run in the plan (see --list)"))
        })?),
        (None, Some(i)) => Some(grid.runs.get(i).ok_or_else(|| {
            TrainError::BadSetting(format!(
                "--index {i}: the plan has {} runs (0 to {})",
                grid.runs.len(),
                grid.runs.len().saturating_sub(1)
            ))
        })?),
        (None, None) => None,
    };
    if let Some(spec) = one {
        host_train::sweep::pool::die_with_parent();
        writable(&out)?;
        pool::resume_on_interrupt(
            &abs(&a.plan)?,
            &abs(&out)?,
            &spec.id,
            run::run_steps(&grid, &opts),
            a.threads.unwrap_or(1),
            &opts,
        );
        return match run::run_one(&grid, spec, &out, &opts, &commit())? {
            run::Outcome::Finished(r) => {
                for e in &r.evals {
                    let ci = e.ci95.map_or(String::new(), |c| format!(" +- {c:.1}"));
                    println!(
                        "{} {}: {:.1}{ci} ({} episodes)",
                        r.id,
                        e.key(),
                        e.mean_return,
                        e.episodes
                    );
                }
                Ok(())
            }
            run::Outcome::Busy => {
                eprintln!("host-train: {}: another process is running it; skipped", spec.id);
                std::process::exit(pool::BUSY_EXIT)
            }
        };
    }
    let jobs = a.jobs.unwrap_or(1);
    if jobs == 0 || jobs > MAX_THREADS {
        return Err(TrainError::BadSetting(format!(
            "--jobs {jobs} is out of range: it takes 1 to {MAX_THREADS}"
        )));
    }
    writable(&out)?;
    let threads = a.threads.unwrap_or((cores() / jobs).max(1));
    let exe = std::env::current_exe().map_err(TrainError::io)?;
    println!(
        "sweep {}: {} runs in {}, {} at a time with {} thread{} each",
        grid.plan.name,
        grid.runs.len(),
        out.display(),
        jobs,
        threads,
        if threads == 1 { "" } else { "s" }
    );
    let report = pool::run_pool(
        &grid,
        &abs(&a.plan)?,
        &abs(&out)?,
        &opts,
        jobs,
        threads,
        &exe,
        if a.quiet {
            pool::Progress::Quiet
        } else if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            pool::Progress::Bar
        } else {
            pool::Progress::Lines
        },
    )?;
    println!(
        "{} finished now, {} already finished, {} busy elsewhere, {} failed",
        report.finished.len(),
        report.skipped.len(),
        report.busy.len(),
        report.failed.len()
    );
    let c = collect::collect(&grid, &out, &out, &opts)?;
    print!("{}", c.markdown);
    for f in &c.files {
        println!("wrote {}", firmware_sim::printable::path(f));
    }
    if let Some((id, log)) = report.failed.first() {
        return Err(TrainError::RunFailed(format!(
            "{} run(s) failed, first {id}: see {}",
            report.failed.len(),
            log.display()
        )));
    }
    Ok(())
}

/// `host-train train` options.
#[derive(clap::Args)]
struct TrainArgs {
    /// Task (as firmware-sim: half-cheetah, hopper, ..., -pos variants).
    #[arg(long, default_value = "half-cheetah", conflicts_with = "resume")]
    task: String,
    /// Delay model of the delayed task (firmware-sim's specs).
    #[arg(long, default_value = "uniform:0:10", conflicts_with = "resume")]
    delay: String,
    /// Method: da (delay-aware), undelayed, memoryless, stack (last D + 1 frames + received
    /// flags as the input), wait, da-inference (trained undelayed, run with the filter).
    #[arg(long, value_enum, default_value_t = Method::Da, conflicts_with = "resume")]
    method: Method,
    /// Environment steps (default 100000; with --resume, the run's own unless given).
    #[arg(long)]
    steps: Option<u64>,
    /// Seed: same seed, same run.
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    seed: u64,
    /// Run folder.
    #[arg(long, default_value = "runs/default", conflicts_with = "resume")]
    out: PathBuf,
    /// A few hundred steps with tiny batches (tests, smoke runs).
    #[arg(long, conflicts_with = "resume")]
    quick: bool,
    /// Continue the run in this folder from its latest checkpoint (same result as an
    /// uninterrupted run); --steps may extend it and --qat, --threads, --quiet apply; every
    /// other option is the run's own, and giving one is refused (it would be ignored).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Threads (1 to 64): with 2 an update runs its world-model backward pass beside the
    /// beliefs and the actor-critic in two parts side by side (the same numbers with any count).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Quantisation-aware training for int8 weights: from here on every update takes its
    /// losses at the device's weight matrices rounded as `export --weights int8` rounds them
    /// (gradients pass straight through to the f32 weights), and the run's blobs are int8.
    /// With --resume it fine-tunes a trained run from its checkpoint (the blob header records
    /// the step it began at).
    #[arg(long)]
    qat: bool,
    #[command(flatten)]
    overrides: Overrides,
}

/// Overrides of the run settings from the command line.
#[derive(clap::Args)]
struct Overrides {
    /// Max delay D of the filter (ticks).
    #[arg(long = "max-delay", conflicts_with = "resume")]
    max_delay: Option<u32>,
    /// Sequences per batch (default 16; quick 4).
    #[arg(long, conflicts_with = "resume")]
    batch: Option<usize>,
    /// Sequence length (default 64; quick 16).
    #[arg(long = "seq-len", conflicts_with = "resume")]
    seq_len: Option<usize>,
    /// One update per this many environment steps (default 8). See --train-ratio.
    #[arg(long = "train-every", conflicts_with_all = ["train_ratio", "resume"])]
    train_every: Option<u64>,
    /// Replay ratio: replayed steps (batch x seq-len per update) per environment step,
    /// DreamerV3's `train_ratio`; sets --train-every to batch x seq-len / ratio (default 128).
    #[arg(long = "train-ratio", conflicts_with = "resume")]
    train_ratio: Option<u64>,
    /// Imagination starts per update, drawn from the replayed beliefs (default 256).
    #[arg(long = "imag-starts", conflicts_with = "resume")]
    imag_starts: Option<usize>,
    /// Evaluate every this many environment steps (default 5000).
    #[arg(long = "eval-every", conflicts_with = "resume")]
    eval_every: Option<u64>,
    /// Model size: reference (device-sized, the default) or large (deter 256, 16 x 16,
    /// hidden 192: the larger device model, which fits the microcontroller as int8; HalfCheetah
    /// and Walker2d, with velocities or without).
    #[arg(long, value_enum, conflicts_with = "resume")]
    model: Option<host_train::train::ModelSize>,
    /// Actor gradient: backprop (the default: through the imagined dynamics, DreamerV3's
    /// choice for continuous actions) or reinforce (about 0.75x the update time).
    #[arg(long = "actor-grad", value_parser = ["backprop", "reinforce"], conflicts_with = "resume")]
    actor_grad: Option<String>,
    /// Learner settings preset: legacy (the default), dv3 (DreamerV3's critic and actor,
    /// 2 x 128-unit training-only heads), dv3-lr (dv3 with DreamerV3's learning rates), or one
    /// group of dv3's changes on legacy: heads, critic, actor. README: "Learner settings".
    #[arg(long, value_enum, conflicts_with = "resume")]
    learner: Option<host_train::train::LearnerPreset>,
    /// Units of each hidden layer of the training-only heads (reward, continuation, critic;
    /// 0 = the model's hidden width). Not in the blob: the device cost does not change.
    #[arg(long = "head-units", conflicts_with = "resume")]
    head_units: Option<usize>,
    /// Hidden layers of the training-only heads (1 to 4).
    #[arg(long = "head-layers", conflicts_with = "resume")]
    head_layers: Option<usize>,
    /// Imagination (method da): filter-start (the default, the paper's: the imagined world
    /// starts at the delay filter's belief and the actor acts on it), belief (the world
    /// starts at the posterior and the actor acts on a belief that sees the imagined world's
    /// frames late, by delays drawn from the replay's; the critic sees both; run id
    /// `.imagbelief`) or posterior-start (the ablation: posterior start, actor on the world;
    /// `.imagpost`). docs/training.md: "Delay-aware imagination".
    #[arg(long, value_enum, conflicts_with = "resume")]
    imagination: Option<host_train::imagination::ImagMode>,
    /// With --imagination belief: the belief branch passes no gradient (an ablation).
    #[arg(long = "detach-belief", conflicts_with = "resume")]
    detach_belief: bool,
    /// A stochastic task: Gaussian noise of this variance (the paper's alpha, e.g. 0.6) on
    /// the normalised action before the plant, in collection and evaluation. Default: none.
    #[arg(long = "action-noise", value_name = "VARIANCE", conflicts_with = "resume")]
    action_noise: Option<f64>,
    /// The delay filter's step budget (model steps a tick, at least 3; methods da and
    /// da-inference), as the device runs it: collection and evaluation run the budgeted
    /// filter, and with --imagination belief the branch follows its catch-up lag. Default:
    /// unlimited.
    #[arg(long = "step-budget", value_name = "STEPS", conflicts_with = "resume")]
    step_budget: Option<u32>,
}

fn train(a: TrainArgs) -> Result<()> {
    let TrainArgs {
        task,
        delay,
        method,
        steps,
        seed,
        out,
        quick,
        resume,
        quiet,
        qat,
        overrides: o,
        ..
    } = a;
    let (mut t, dir) = match resume {
        Some(dir) => {
            // What a killed run left behind (temporaries) goes before anything is read.
            host_train::checkpoint::clean_run_dir(&dir);
            let mut t = Trainer::load(&dir, steps)?;
            if qat && t.cfg.qat_from.is_none() {
                t.cfg.qat_from = Some(t.env_steps);
            }
            (t, dir)
        }
        None => {
            let mut cfg =
                TrainConfig::new(&task, &delay, method, steps.unwrap_or(100_000), seed, quick);
            if quick && steps.is_some_and(|s| s > QUICK_MAX_STEPS) {
                return Err(TrainError::BadSetting(format!(
                    "--quick runs at most {QUICK_MAX_STEPS} environment steps; drop --quick for --steps {}",
                    steps.unwrap_or(0)
                )));
            }
            if let Some(p) = o.learner {
                cfg = cfg.with_preset(p);
            }
            cfg.learner.heads.units =
                bounded("--head-units", o.head_units, cfg.learner.heads.units, 0, 1024)?;
            cfg.learner.heads.layers =
                bounded("--head-layers", o.head_layers, cfg.learner.heads.layers, 1, 4)?;
            cfg.max_delay = o.max_delay.unwrap_or(cfg.max_delay);
            cfg.batch = bounded("--batch", o.batch, cfg.batch, 1, MAX_BATCH)?;
            cfg.seq_len = bounded("--seq-len", o.seq_len, cfg.seq_len, 2, MAX_SEQ_LEN)?;
            cfg.train_every =
                bounded("--train-every", o.train_every, cfg.train_every, 1, u64::MAX)?;
            let replayed = (cfg.batch * cfg.seq_len) as u64;
            if let Some(ratio) = o.train_ratio {
                let ratio = bounded("--train-ratio", Some(ratio), 1, 1, replayed)?;
                if !replayed.is_multiple_of(ratio) {
                    return Err(TrainError::BadSetting(format!(
                        "--train-ratio {ratio} does not divide batch x seq-len = {replayed}: \
                         an update replays {replayed} steps, so the ratio must be {replayed} / N"
                    )));
                }
                cfg.train_every = replayed / ratio;
            }
            // The default number of starts adapts to a smaller batch (a batch of B x L rows
            // holds at most B x L starts); a number the user gives is checked.
            cfg.imag_starts = bounded(
                "--imag-starts",
                o.imag_starts,
                cfg.imag_starts.min(cfg.batch * cfg.seq_len),
                1,
                cfg.batch * cfg.seq_len,
            )?;
            cfg.eval_every = bounded("--eval-every", o.eval_every, cfg.eval_every, 1, u64::MAX)?;
            cfg.model = o.model.unwrap_or(cfg.model);
            cfg.actor_backprop =
                o.actor_grad.as_deref().map_or(cfg.actor_backprop, |g| g == "backprop");
            cfg.qat_from = qat.then_some(0);
            cfg.imagination = o.imagination.unwrap_or(cfg.imagination);
            cfg.detach_belief = o.detach_belief;
            cfg.action_noise = o.action_noise;
            cfg.step_budget = o.step_budget;
            cfg.check()?;
            // A folder that holds a run (its pointer or its blob) is that run's: training
            // from scratch there would replace its model.blob and metrics.
            if let Some(f) =
                ["latest", "model.blob", "metrics.jsonl"].into_iter().find(|f| out.join(f).exists())
            {
                return Err(TrainError::BadSetting(format!(
                    "{}: holds a run already ({f}); continue it with --resume {}, or train into another --out",
                    out.display(),
                    out.display()
                )));
            }
            // Every refusal before the folder is made: a refused run leaves nothing behind.
            let trainer = Trainer::new(cfg)?;
            writable(&out)?;
            host_train::checkpoint::clean_run_dir(&out);
            (trainer, out)
        }
    };
    writable(&dir)?;
    let commit = commit();
    let bar = if quiet || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        indicatif::ProgressBar::hidden()
    } else {
        host_train::driver::steps_bar(t.cfg.steps)
    };
    let f = host_train::driver::train_to_end(&mut t, &dir, &commit, &bar, &mut |_| Ok(()))?;
    let (sps, ups) = (f.steps_per_sec, f.updates_per_sec);
    let last_eval = f.last_eval;
    println!(
        "trained {} env steps, {} updates ({sps:.0} env steps/s, {ups:.2} updates/s); final eval return {}",
        t.env_steps,
        t.updates,
        last_eval.map_or("n/a".into(), |v| format!("{v:.2}"))
    );
    println!(
        "wrote model.blob, metrics.jsonl, metrics.csv, learning-curve.png and checkpoints in {}",
        firmware_sim::printable::path(&dir)
    );
    Ok(())
}

/// `--weights`: how `export` stores the weight matrices.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum WeightsArg {
    /// `f32`, as trained.
    F32,
    /// int8 codes with one `f32` scale per row.
    Int8,
}

impl From<WeightsArg> for filter_core::blob::Encoding {
    fn from(w: WeightsArg) -> Self {
        match w {
            WeightsArg::F32 => filter_core::blob::Encoding::F32,
            WeightsArg::Int8 => filter_core::blob::Encoding::Int8Rows,
        }
    }
}

/// `export`: a run's latest checkpoint, or an existing blob, written with `encoding`.
fn export(
    run: Option<PathBuf>,
    blob: Option<PathBuf>,
    out: &Path,
    encoding: filter_core::blob::Encoding,
    keep_decoder: bool,
) -> Result<()> {
    use firmware_sim::atomic::{check_not_an_input, check_replaceable};
    let mut inputs: Vec<(&str, &Path)> = Vec::new();
    if let Some(b) = &blob {
        inputs.push(("input blob", b));
    }
    check_not_an_input(out, "--out", &inputs)?;
    check_replaceable(out)?;
    firmware_sim::run_files::check_not_a_run_file(out, "--out")?;
    let (f32_blob, source, what) = match (run, blob) {
        (Some(run), _) => {
            let t = Trainer::load(&run, None)?;
            // The run's pointer and checkpoint files are this command's inputs too.
            host_train::checkpoint::remember_as_inputs(&run);
            let what = format!("the latest checkpoint of {}", run.display());
            (t.blob(&commit())?, format!("{} env steps", t.env_steps), what)
        }
        (None, Some(b)) => {
            let what = b.display().to_string();
            (firmware_sim::models::read_blob_file(&b)?, format!("from {}", b.display()), what)
        }
        (None, None) => {
            return Err(TrainError::BadSetting("export needs --run DIR or --blob FILE".into()));
        }
    };
    // A refused blob is named: the input file, or the run it was exported from.
    let named = |e: TrainError| TrainError::BadBlob(format!("{}: {e}", escaped_text(&what)));
    let weights =
        filter_core::Weights::parse(&f32_blob).map_err(TrainError::from).map_err(named)?;
    let bytes = host_train::model::HostModel::reencode_blob(&f32_blob, encoding, keep_decoder)
        .map_err(named)?;
    // What quantisation did to the weights, so the user sees the cost before evaluating.
    let written = filter_core::Weights::parse(&bytes)?;
    let (mut max_err, mut max_w) = (0.0f32, 0.0f32);
    let tensors = if written.has_decoder {
        filter_core::blob::TENSOR_NAMES.len()
    } else {
        filter_core::blob::REQUIRED_TENSORS
    };
    for i in 0..tensors {
        for (a, b) in weights.tensor(i).iter().zip(written.tensor(i).iter()) {
            max_err = max_err.max((a - b).abs());
            max_w = max_w.max(a.abs());
        }
    }
    firmware_sim::atomic::write_atomic(out, &bytes)?;
    println!(
        "wrote {} ({} bytes, {} weights, format version {}, {}, {}; largest weight change {max_err:.3e} of |w| <= {max_w:.3})",
        escaped_text(&out.display().to_string()),
        bytes.len(),
        written.encoding.name(),
        written.version,
        if written.has_decoder { "with its decoder" } else { "no decoder" },
        escaped_text(&source),
    );
    Ok(())
}

/// Text from a path or a file, printable on a terminal.
fn escaped_text(s: &str) -> String {
    firmware_sim::printable::escaped(s).into_owned()
}

fn inspect(path: &Path) -> Result<()> {
    let bytes = firmware_sim::models::read_blob_file(path)?;
    let w = filter_core::Weights::parse(&bytes)
        .map_err(|e| TrainError::BadBlob(format!("{}: {e}", path.display())))?;
    let d = w.dims;
    // The blob's own strings and its path: escaped, a blob (or a file name) may hold anything.
    use firmware_sim::printable::escaped;
    println!(
        "blob       {} ({} bytes, format version {}, crc {:08x}, {} weights)",
        escaped(&path.display().to_string()),
        bytes.len(),
        w.version,
        w.crc,
        w.encoding.name()
    );
    println!(
        "dims       obs {}, act {}, deter {}, latents {}x{}, hidden {}",
        d.obs, d.act, d.deter, d.groups, d.classes, d.hidden
    );
    let p = w.provenance;
    println!(
        "provenance task {}, delay {}, method {}, seed {}, commit {}, env steps {}{}",
        escaped(p.task),
        escaped(p.delay),
        escaped(p.method),
        p.seed,
        escaped(p.commit),
        p.env_steps,
        if p.random_init { ", RANDOM WEIGHTS (not trained)" } else { "" }
    );
    match w.training {
        Some(t) => println!(
            "training   train ratio {} (batch {} x {} steps), actor gradient {}",
            t.train_ratio,
            t.batch,
            t.seq_len,
            escaped(t.actor_grad)
        ),
        None => println!("training   not recorded (random weights, or a format version 1-2 blob)"),
    }
    match w.learner {
        Some(l) => println!("learner    {}", escaped(l)),
        None => println!("learner    not recorded"),
    }
    match w.input {
        filter_core::Input::Frames => println!("input      one frame per tick"),
        filter_core::Input::Stack { window } => println!(
            "input      {window} stacked frames of {} + received flags (method stack, D = {})",
            w.input.frame_len(d.obs).unwrap_or(0),
            window.saturating_sub(1)
        ),
    }
    println!("decoder    {}", if w.has_decoder { "yes" } else { "no" });
    println!(
        "{:<12} {:>10} {:>5} {:>11} {:>11} {:>11} {:>11}",
        "tensor", "shape", "type", "min", "max", "mean", "std"
    );
    for (i, name) in filter_core::blob::TENSOR_NAMES.iter().enumerate() {
        let t = w.tensor(i);
        if t.rows() == 0 {
            continue;
        }
        let v: Vec<f64> = t.iter().map(|x| x as f64).collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let std = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt();
        let (lo, hi) =
            v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, x| (a.0.min(*x), a.1.max(*x)));
        println!(
            "{:<12} {:>10} {:>5} {:>11.4} {:>11.4} {:>11.4} {:>11.4}",
            name,
            format!("{}x{}", t.rows(), t.cols()),
            t.encoding().name(),
            lo,
            hi,
            mean,
            std
        );
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    // A closed stdout (`| head`) ends the process quietly, as Unix tools do, instead of a
    // panic in println! (Rust ignores SIGPIPE by default).
    // SAFETY: restoring a signal's default disposition, before any other thread exists.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    firmware_sim::error::install_panic_hook("host-train");
    // The trainer allocates and frees the same large activation buffers every update; glibc
    // would hand each one back to the kernel (mmap above 128 KiB) and fault it in again, 11%
    // of an update in `perf`. Keeping them on the heap makes the next update reuse them.
    // SAFETY: mallopt only sets allocator parameters; called before other threads exist.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
    let threads = match &cli.command {
        Command::Train(a) => a.threads,
        Command::Bench { threads, .. } => *threads,
        Command::Sweep(a) => a.threads.unwrap_or(1),
        _ => 1,
    };
    if !(1..=MAX_THREADS).contains(&threads) {
        fail(format!("--threads {threads} is out of range: it takes 1 to {MAX_THREADS}"));
    }
    // candle reads RAYON_NUM_THREADS on every matrix product otherwise re-reads /proc/cpuinfo.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: set before any thread is started.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
    }
    host_train::engine::tape::set_threads(threads);
    // MuJoCo warnings go to the (silent) log crate; see firmware-sim.
    // SAFETY: called once, before MuJoCo is used or other threads exist.
    unsafe { mujoco_rs::prelude::install_logging_hook() };
    firmware_sim::error::install_error_logger("host-train");
    let result = match cli.command {
        Command::Train(a) => train(*a),
        Command::Sweep(a) => sweep(a),
        Command::Export { run, blob, out, weights, no_decoder } => {
            export(run, blob, &out, weights.into(), !no_decoder)
        }
        Command::Inspect { blob } => inspect(&blob),
        Command::BeliefGap { blob, task, delay, max_delay, episodes, batches, seed, json } => {
            let cfg =
                host_train::gap::GapConfig { task, delay, max_delay, episodes, batches, seed };
            // The JSON may not replace the blob: refused before any work.
            firmware_sim::inputs::remember(&blob);
            check_json_output(json.as_deref())
                .and_then(|()| host_train::gap::run(&blob, &cfg))
                .and_then(|report| {
                    print!("{}", host_train::gap::text(&report));
                    write_json(json.as_deref(), &report)
                })
        }
        Command::Diagnose { run, batches, seed, json } => check_json_output(json.as_deref())
            .and_then(|()| host_train::diagnose::run(&run, batches, seed))
            .and_then(|d| {
                print!("{}", host_train::diagnose::text(&d));
                write_json(json.as_deref(), &d)
            }),
        Command::Compare { runs, out, until, metric } => {
            host_train::compare::run(&runs, &out, until, metric.as_deref())
        }
        Command::Bench {
            reps,
            json,
            reference_only,
            tape_only,
            starts,
            model,
            products,
            imagination,
            step_budget,
            ..
        } => {
            // Each repetition times every row: a bound keeps a typo from running for days.
            let reps_in_range = if (1..=MAX_BENCH_REPS).contains(&reps) {
                Ok(())
            } else {
                Err(TrainError::BadSetting(format!(
                    "--reps {reps}: takes 1 to {MAX_BENCH_REPS} (the median of the repetitions is reported)"
                )))
            };
            // The JSON's path is checked before the minutes of timing, not after them.
            reps_in_range
                .and_then(|()| check_json_output(json.as_deref()))
                .and_then(|()| {
                    host_train::bench::run(&host_train::bench::BenchOptions {
                        reps,
                        reference_only,
                        tape_only,
                        starts,
                        model,
                        products,
                        imagination,
                        step_budget,
                    })
                })
                .and_then(|rows| {
                    print!("{}", host_train::bench::text(&rows));
                    write_json(json.as_deref(), &rows)
                })
        }
    };
    if let Err(e) = result {
        fail(e);
    }
}
