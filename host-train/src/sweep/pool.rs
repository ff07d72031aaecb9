//! The local pool: up to `jobs` worker processes (`host-train sweep PLAN --run ID`), each
//! with `threads` threads, over the runs that are not finished, with one progress bar for
//! the whole grid and an estimate of the time left.
//!
//! Workers are separate processes so that a run's memory and threads end with it, and each
//! asks the kernel to end it when the pool process dies (`PR_SET_PDEATHSIG`), so killing
//! the sweep stops every run at once; each keeps what its last checkpoint saved, and the
//! next sweep resumes from there.

use super::plan::Grid;
use super::run::{
    RunOptions, RunResult, Status, progress, recorded_train_seconds, run_dir, run_steps, status,
};
use crate::error::{Result, TrainError};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The environment variable that tells a worker the pool's process id (it then dies with the
/// pool).
pub const PARENT_ENV: &str = "DA_SWEEP_PARENT";

/// Makes this process die with the pool that started it, if it was started by one.
pub fn die_with_parent() {
    let Some(parent) = std::env::var(PARENT_ENV).ok().and_then(|v| v.parse::<i32>().ok()) else {
        return;
    };
    // SAFETY: prctl with an integer signal number and getppid take no pointers.
    let now_parent = unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        libc::getppid()
    };
    // The pool may have died before the prctl: then the parent is already someone else.
    if now_parent != parent {
        std::process::exit(BUSY_EXIT);
    }
}

/// How the pool ended.
#[derive(Clone, Debug, Default)]
pub struct PoolReport {
    /// Runs finished by this invocation.
    pub finished: Vec<String>,
    /// Runs that were already finished.
    pub skipped: Vec<String>,
    /// Runs another process was working on.
    pub busy: Vec<String>,
    /// Runs whose worker failed, with the log to read.
    pub failed: Vec<(String, PathBuf)>,
}

/// Exit code of a worker whose run folder is locked by another process.
pub const BUSY_EXIT: i32 = 4;

struct Worker {
    id: String,
    child: Child,
    log: PathBuf,
    started: Instant,
}

fn hms(secs: f64) -> String {
    let s = secs.max(0.0) as u64;
    if s < 60 {
        return format!("{s}s");
    }
    format!("{}h{:02}m", s / 3600, (s / 60) % 60)
}

/// Set by SIGINT or SIGTERM while a pool runs (see [`run_pool`]).
static INTERRUPTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_interrupt(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Exit code of a pool stopped by SIGINT or SIGTERM (128 + SIGINT, as shells report it).
pub const INTERRUPTED_EXIT: i32 = 130;

/// The options a resume command repeats: ` --threads N`, ` --quick`, ` --publish DIR` (by
/// its absolute path), as the interrupted invocation ran.
fn same_options(threads: usize, opts: &RunOptions) -> String {
    let mut same = format!(" --threads {threads}");
    if opts.quick {
        same += " --quick";
    }
    if let Some(p) = &opts.publish {
        let p = std::path::absolute(p).unwrap_or_else(|_| p.clone());
        same += &format!(" --publish {}", p.display());
    }
    same
}

/// One unfinished run's line: how far it got and the command that continues it.
fn resume_line(plan: &Path, sweep: &Path, id: &str, steps: u64, same: &str) -> String {
    let at = progress(&run_dir(sweep, id)).unwrap_or(0).min(steps);
    format!(
        "  {id}: {at} of {steps} env steps reached (it continues from its last checkpoint); resume it with: host-train sweep {} --out {} --run {id}{same}",
        plan.display(),
        sweep.display()
    )
}

/// For one run started on its own (`--run`, `--index`): on SIGINT or SIGTERM it prints the
/// run's resume command, as the pool does for its workers, and exits with
/// [`INTERRUPTED_EXIT`]. A pool's worker is left to the pool. Ending at once is as safe as
/// the kill a pool gives its workers: a checkpoint is staged and renamed in, so an end at
/// any instant leaves the last one whole and the run continues from it.
pub fn resume_on_interrupt(
    plan: &Path,
    sweep: &Path,
    id: &str,
    steps: u64,
    threads: usize,
    opts: &RunOptions,
) {
    if std::env::var_os(PARENT_ENV).is_some() {
        return;
    }
    let line = {
        let (plan, sweep) = (plan.to_path_buf(), sweep.to_path_buf());
        let (id, same) = (id.to_string(), same_options(threads, opts));
        move || resume_line(&plan, &sweep, &id, steps, &same)
    };
    // SAFETY: installs a handler that only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_interrupt as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_interrupt as *const () as libc::sighandler_t);
    }
    // The handler may only store; a thread of its own does the printing.
    std::thread::spawn(move || {
        while !INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(50));
        }
        println!("interrupted: 1 run not finished");
        println!("{}", line());
        std::process::exit(INTERRUPTED_EXIT);
    });
}

/// What the pool says before it starts: how much is left and, at the speed this sweep's
/// runs trained at (their recorded training seconds), how long that takes. Finished runs
/// give the speed when there are any; else the unfinished runs' progress so far (training
/// seconds over env steps reached), so that a sweep resumed before its first run finishes
/// still gets an estimate.
fn start_estimate(
    grid: &Grid,
    sweep: &Path,
    opts: &RunOptions,
    steps: u64,
    left: u64,
    jobs: usize,
    runs: usize,
) -> String {
    let (mut done_secs, mut done_steps) = (0.0, 0u64);
    let (mut part_secs, mut part_steps) = (0.0, 0u64);
    for r in &grid.runs {
        let dir = run_dir(sweep, &r.id);
        if let Ok(Some(res)) = RunResult::read(&dir) {
            if res.quick == opts.quick && res.train_seconds > 0.0 {
                done_secs += res.train_seconds;
                done_steps += res.env_steps;
            }
        } else if let (Some(at), Some(secs)) = (progress(&dir), recorded_train_seconds(&dir))
            && at > 0
            && secs > 0.0
        {
            part_secs += secs;
            part_steps += at;
        }
    }
    let head = format!("{runs} runs to run or resume, {left} env steps left ({steps} per run)");
    if runs == 0 {
        return format!("{head}: nothing to do");
    }
    let (secs, measured, whose) = if done_steps > 0 {
        (done_secs, done_steps, "this sweep's finished runs")
    } else if part_steps > 0 {
        (part_secs, part_steps, "this sweep's unfinished runs so far")
    } else {
        return format!(
            "{head}; no run of this sweep has trained yet, so there is no measured speed: the progress line estimates the time left once runs move"
        );
    };
    let per_step = secs / measured as f64;
    let workers = jobs.min(runs).max(1) as f64;
    format!(
        "{head}; at the speed of {whose} ({} per {steps} env steps, one worker each) that is about {} with {} workers",
        hms(per_step * steps as f64),
        hms(per_step * left as f64 / workers),
        workers as usize
    )
}

/// How the pool reports its progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// A progress bar (standard error is a terminal).
    Bar,
    /// Plain lines, for a log file or a scheduler's output: one at each tenth of the sweep's
    /// env steps and at least every [`PLAIN_PROGRESS_EVERY`].
    Lines,
    /// Only the start, each run's end and the summary (`--quiet`).
    Quiet,
}

/// Longest time between two plain progress lines ([`Progress::Lines`]).
pub const PLAIN_PROGRESS_EVERY: Duration = Duration::from_secs(600);

/// Runs the unfinished runs of `grid` in `sweep` with `jobs` workers of `threads` threads.
#[allow(clippy::too_many_arguments)]
pub fn run_pool(
    grid: &Grid,
    plan: &Path,
    sweep: &Path,
    opts: &RunOptions,
    jobs: usize,
    threads: usize,
    exe: &Path,
    progress_kind: Progress,
) -> Result<PoolReport> {
    let show_progress = progress_kind == Progress::Bar;
    let mut report = PoolReport::default();
    let steps = run_steps(grid, opts);
    let mut queue: Vec<String> = Vec::new();
    for r in &grid.runs {
        if status(grid, r, sweep, opts) == Status::Done {
            report.skipped.push(r.id.clone());
        } else {
            queue.push(r.id.clone());
        }
    }
    queue.reverse(); // pop() takes plan order
    let total = steps * grid.runs.len() as u64;
    let bar = if show_progress {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let say = |line: String| if show_progress { bar.println(line) } else { println!("{line}") };
    let started = Instant::now();
    let reached = |id: &str| -> u64 {
        match RunResult::read(&run_dir(sweep, id)) {
            Ok(Some(r)) if r.env_steps >= steps && r.quick == opts.quick => steps,
            _ if report.skipped.iter().any(|s| s == id) => steps,
            _ => progress(&run_dir(sweep, id)).unwrap_or(0).min(steps),
        }
    };
    let at_start: u64 = grid.runs.iter().map(|r| reached(&r.id)).sum();
    // The last plain progress line: when, and at which tenth of the steps.
    let mut last_line = (Instant::now(), at_start * 10 / total.max(1));
    // Ctrl-C or a scheduler's SIGTERM: stop the workers (each resumes from its last
    // checkpoint) and say how to continue, instead of dying without a word.
    // SAFETY: installs a handler that only stores to an atomic; no other thread handles these.
    unsafe {
        libc::signal(libc::SIGINT, on_interrupt as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_interrupt as *const () as libc::sighandler_t);
    }
    say(start_estimate(grid, sweep, opts, steps, total - at_start.min(total), jobs, queue.len()));
    let mut running: Vec<Worker> = Vec::new();
    loop {
        while running.len() < jobs
            && let Some(id) = queue.pop()
        {
            let dir = run_dir(sweep, &id);
            std::fs::create_dir_all(&dir)
                .map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))?;
            let log = dir.join("worker.log");
            // An append is not a rename, which refuses inputs itself: checked here.
            firmware_sim::inputs::check_output(&log)?;
            let out = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log)
                .map_err(|e| TrainError::Io(format!("{}: {e}", log.display())))?;
            let err = out.try_clone().map_err(TrainError::io)?;
            let mut cmd = Command::new(exe);
            cmd.arg("sweep")
                .arg(plan)
                .arg("--out")
                .arg(sweep)
                .args(["--run", &id, "--threads", &threads.to_string()])
                .env(PARENT_ENV, std::process::id().to_string())
                .stdin(Stdio::null())
                .stdout(out)
                .stderr(err);
            if opts.quick {
                cmd.arg("--quick");
            }
            if let Some(p) = &opts.publish {
                cmd.arg("--publish").arg(p);
            }
            let child = cmd.spawn().map_err(|e| {
                TrainError::Io(format!("{}: cannot start a worker: {e}", exe.display()))
            })?;
            running.push(Worker { id, child, log, started: Instant::now() });
        }
        if running.is_empty() {
            break;
        }
        if INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst) {
            bar.finish_and_clear();
            for w in &mut running {
                let _ = w.child.kill();
                let _ = w.child.wait();
            }
            let mut unfinished: Vec<&str> = running.iter().map(|w| w.id.as_str()).collect();
            unfinished.extend(queue.iter().rev().map(String::as_str));
            // The commands carry what this pool gave its workers, so that following them
            // trains, and publishes, as this pool would have.
            let same = same_options(threads, opts);
            println!("interrupted: {} runs not finished", unfinished.len());
            for id in &unfinished {
                println!("{}", resume_line(plan, sweep, id, steps, &same));
            }
            println!(
                "or the whole sweep: host-train sweep {} --out {} --jobs {jobs}{same}",
                plan.display(),
                sweep.display()
            );
            std::process::exit(INTERRUPTED_EXIT);
        }
        std::thread::sleep(Duration::from_millis(if show_progress { 1000 } else { 200 }));
        let mut still = Vec::new();
        for mut w in running {
            match w.child.try_wait().map_err(TrainError::io)? {
                None => still.push(w),
                Some(st) if st.success() => {
                    let line = match RunResult::read(&run_dir(sweep, &w.id)) {
                        Ok(Some(r)) => r
                            .evals
                            .iter()
                            .map(|e| format!("{} {:.1}", e.key(), e.mean_return))
                            .collect::<Vec<_>>()
                            .join(", "),
                        _ => String::new(),
                    };
                    say(format!(
                        "finished {} in {}: {line}",
                        w.id,
                        hms(w.started.elapsed().as_secs_f64())
                    ));
                    report.finished.push(w.id);
                }
                Some(st) if st.code() == Some(BUSY_EXIT) => {
                    say(format!("skipped {}: another process is running it", w.id));
                    report.busy.push(w.id);
                }
                Some(st) => {
                    say(format!("FAILED {} ({st}); see {}", w.id, w.log.display()));
                    report.failed.push((w.id, w.log));
                }
            }
        }
        running = still;
        let now: u64 = grid.runs.iter().map(|r| reached(&r.id)).sum();
        let rate = (now - at_start.min(now)) as f64 / started.elapsed().as_secs_f64().max(1e-9);
        let eta = if rate > 0.0 { hms((total - now.min(total)) as f64 / rate) } else { "-".into() };
        let message = format!(
            "{} of {} runs done, {} running | left ~{eta}",
            report.skipped.len() + report.finished.len(),
            grid.runs.len(),
            running.len()
        );
        let tenth = now * 10 / total.max(1);
        if progress_kind == Progress::Lines
            && !running.is_empty()
            && (tenth > last_line.1 || last_line.0.elapsed() >= PLAIN_PROGRESS_EVERY)
        {
            println!(
                "progress: {now} of {total} env steps ({:.0}%), {message}",
                100.0 * now as f64 / total.max(1) as f64
            );
            last_line = (Instant::now(), tenth);
        }
        bar.set_position(now);
        bar.set_message(message);
    }
    bar.finish_and_clear();
    Ok(report)
}
