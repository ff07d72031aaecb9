//! `--collect`: aggregates whatever has finished into tables and plots.
//!
//! Reads each run's `result.json` and `metrics.csv` (so a folder holding only those two files
//! per run, as committed to the repository, collects the same as the live sweep folder) and
//! writes, into the output folder:
//! - `results.csv`: one row per part x cell x evaluation: seeds done, mean, 95% CI (Student t
//!   over seeds), std, min, max, the Welch t-test against the part's reference (t, df, p), and
//!   every seed's return;
//! - `results.md`: the same as Markdown tables, one per part, and a table of the plan's
//!   differences of gaps;
//! - `gaps.csv` (when the plan has `[[gap]]`s): each gap in both parts, their difference and
//!   its Welch-Satterthwaite test over the four rows' seeds;
//! - `curves-<task>.png`: the evaluation return during training, mean over seeds with the
//!   seeds' range shaded, one curve per method and training delay.

use super::plan::{Gap, Grid, Row, trains_undelayed};
use super::run::{RunOptions, RunResult, run_dir, run_steps};
use crate::error::{Result, TrainError};
use crate::imagination::ImagMode;
use firmware_sim::atomic::write_atomic;
use firmware_sim::plot::{BandSeries, write_band_curve};
use firmware_sim::stats::{contrast, fisher_exact, summarise, welch};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One aggregated row.
#[derive(Clone, Debug)]
pub struct RowStats {
    /// Seeds whose run has this evaluation.
    pub done: usize,
    /// Seeds in the plan.
    pub planned: usize,
    /// Each finished seed's mean evaluation return, (seed, return).
    pub returns: Vec<(u64, f64)>,
    /// Mean over seeds.
    pub mean: f64,
    /// 95% CI half-width over seeds.
    pub ci95: f64,
    /// Sample std over seeds.
    pub std: f64,
    /// Welch t-test against the reference row: (t, df, p).
    pub welch: Option<(f64, f64, f64)>,
    /// Each finished seed's episodes that ran mostly upside down, of its episodes, where the
    /// task measures it: (seed, episodes more than half upside down, episodes).
    pub upside_down: Vec<(u64, usize, usize)>,
    /// Fisher's exact test (two-sided p) of the episodes upside down, pooled over the seeds,
    /// against the reference row's; `None` without a reference or where either row has no
    /// measure.
    pub upside_down_fisher: Option<f64>,
}

impl RowStats {
    /// Episodes upside down and episodes, pooled over the seeds that measured them.
    pub fn upside_down_pooled(&self) -> Option<(usize, usize)> {
        pooled(&self.upside_down)
    }
}

/// (episodes upside down, episodes) summed over seeds' `(seed, upside down, episodes)`;
/// `None` where no seed measured them.
fn pooled(by_seed: &[(u64, usize, usize)]) -> Option<(usize, usize)> {
    (!by_seed.is_empty())
        .then(|| by_seed.iter().fold((0, 0), |(k, n), (_, dk, dn)| (k + dk, n + dn)))
}

/// One aggregated difference of gaps.
#[derive(Clone, Debug)]
pub struct GapStats {
    /// The gap.
    pub gap: Gap,
    /// Mean of `a` minus mean of `b` in the base part (NaN while a row has no seed).
    pub base_gap: f64,
    /// The same in the other part.
    pub part_gap: f64,
    /// Test of `part_gap - base_gap = 0`: (t, df, p); `None` below two seeds in a row.
    pub test: Option<(f64, f64, f64)>,
}

/// What a collection found and wrote.
#[derive(Clone, Debug)]
pub struct Collected {
    /// Rows, in plan order, with their stats.
    pub rows: Vec<(Row, RowStats)>,
    /// Differences of gaps, in plan order.
    pub gaps: Vec<GapStats>,
    /// Runs finished / in the plan.
    pub finished: usize,
    /// Runs in the plan.
    pub planned: usize,
    /// The Markdown text (also in `results.md`).
    pub markdown: String,
    /// Files written.
    pub files: Vec<PathBuf>,
}

/// A run's result when it counts for this collection: trained to the plan's steps under the
/// same `--quick` setting, and consistent with the plan ([`check_result`]). `Err` says what
/// is wrong with a result file that is there.
fn finished(
    grid: &Grid,
    sweep: &Path,
    spec: &super::plan::RunSpec,
    opts: &RunOptions,
) -> Result<Option<RunResult>> {
    let dir = run_dir(sweep, &spec.id);
    let Some(r) = RunResult::read(&dir)? else { return Ok(None) };
    if !(r.env_steps >= run_steps(grid, opts) && r.quick == opts.quick) {
        return Ok(None);
    }
    let problems = check_result(grid, spec, &r, opts);
    if !problems.is_empty() {
        return Err(TrainError::BadRun(format!(
            "{}: {}",
            dir.join("result.json").display(),
            problems.join("; ")
        )));
    }
    if !dir.join("metrics.csv").is_file() {
        return Err(TrainError::BadRun(format!(
            "{}: no metrics.csv beside result.json",
            dir.display()
        )));
    }
    Ok(Some(r))
}

/// Largest episode return `--collect` believes: far beyond any task's (HalfCheetah's best
/// are about 1e4), well inside `f64`, so sums of thousands of returns stay finite.
pub const MAX_PLAUSIBLE_RETURN: f64 = 1e12;

/// One CSV field: quoted (RFC 4180) when it holds a comma, a quote or a line break, so a
/// delay spec such as `mix:0.5,uniform:0:10` keeps its column.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// What is inconsistent between a result file and the run the plan says it is: its id,
/// task, method, delay, seed and learner, and each evaluation's episodes, seed and mean.
pub fn check_result(
    grid: &Grid,
    spec: &super::plan::RunSpec,
    r: &RunResult,
    opts: &RunOptions,
) -> Vec<String> {
    let mut p = Vec::new();
    let mut differ = |what: &str, got: String, want: String| {
        if got != want {
            p.push(format!("{what} is {got:?}, the plan says {want:?}"));
        }
    };
    differ("id", r.id.clone(), spec.id.clone());
    differ("task", r.task.clone(), spec.task.clone());
    differ("method", r.method.clone(), spec.method.name().into());
    differ("delay", r.delay.clone(), spec.delay.clone());
    differ("seed", r.seed.to_string(), spec.seed.to_string());
    differ("learner", r.learner.name().into(), spec.learner.name().into());
    differ("qat_from", format!("{:?}", r.qat_from), format!("{:?}", spec.qat_from));
    differ("imagination", r.imagination.name().into(), spec.imagination.name().into());
    differ("detach_belief", r.detach_belief.to_string(), spec.detach_belief.to_string());
    differ("action_noise", format!("{:?}", r.action_noise), format!("{:?}", spec.action_noise));
    differ("step_budget", format!("{:?}", r.step_budget), format!("{:?}", spec.step_budget));
    differ("model", r.model.name().into(), spec.model.name().into());
    differ("window D", r.max_delay.to_string(), spec.max_delay.to_string());
    let episodes = if opts.quick { 1 } else { grid.plan.eval_episodes };
    let mut seen = std::collections::BTreeSet::new();
    for e in &r.evals {
        let key = e.key();
        if !seen.insert(key.clone()) {
            p.push(format!("{key}: listed twice"));
        }
        // No episode of any task returns anything near this; a sum of such values
        // overflows to infinity and every figure built on it would be meaningless.
        if let Some(v) = e.returns.iter().find(|v| v.abs() > MAX_PLAUSIBLE_RETURN) {
            p.push(format!(
                "{key}: a return of {v:e} is out of range (|return| <= {MAX_PLAUSIBLE_RETURN:e})"
            ));
            continue;
        }
        if e.episodes != episodes || e.returns.len() != episodes {
            p.push(format!(
                "{key}: {} episodes ({} returns), the plan says {episodes}",
                e.episodes,
                e.returns.len()
            ));
        }
        if e.seed != grid.plan.eval_seed {
            p.push(format!(
                "{key}: evaluation seed {}, the plan says {}",
                e.seed, grid.plan.eval_seed
            ));
        }
        let mean = e.returns.iter().sum::<f64>() / e.returns.len().max(1) as f64;
        if !e.mean_return.is_finite() || e.returns.iter().any(|v| !v.is_finite()) {
            p.push(format!("{key}: a return is not finite"));
        } else if (e.mean_return - mean).abs() > 1e-6 * mean.abs().max(1.0) {
            p.push(format!(
                "{key}: mean {} is not the mean of its returns ({mean})",
                e.mean_return
            ));
        }
    }
    if spec.evals.iter().any(|e| r.eval(e).is_none()) {
        p.push("an evaluation the plan asks for is missing".into());
    }
    p
}

/// The `(env_steps, eval_return)` points of a run's metrics.csv.
fn eval_curve(dir: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = firmware_sim::inputs::read_to_string(&dir.join("metrics.csv")) else {
        return Vec::new();
    };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let (Some(xs), Some(ys)) = (
        header.iter().position(|h| *h == "env_steps"),
        header.iter().position(|h| *h == "eval_return"),
    ) else {
        return Vec::new();
    };
    // Only finite points: an `inf` or `NaN` in a damaged or hand-edited file would give the
    // plot an unbounded axis (its tick search then never ends).
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let point: (f64, f64) = (f.get(xs)?.parse().ok()?, f.get(ys)?.parse().ok()?);
            (point.0.is_finite() && point.1.is_finite()).then_some(point)
        })
        .collect()
}

/// The seeds' curves as one band: the k-th evaluation of every curve, at the mean of their
/// environment steps, with the mean, min and max return. Evaluations are aligned by number,
/// not by step: a run evaluates at the first episode end after each `eval_every` steps, so
/// on tasks whose episodes terminate early (Hopper) the seeds evaluate at different steps.
/// Points past the shortest curve are left out.
fn band(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64, f64, f64)> {
    let len = curves.iter().map(Vec::len).min().unwrap_or(0);
    (0..len)
        .map(|k| {
            let n = curves.len() as f64;
            let x = curves.iter().map(|c| c[k].0).sum::<f64>() / n;
            let ys = curves.iter().map(|c| c[k].1);
            let mean = ys.clone().sum::<f64>() / n;
            let lo = ys.clone().fold(f64::INFINITY, f64::min);
            let hi = ys.fold(f64::NEG_INFINITY, f64::max);
            (x, mean, lo, hi)
        })
        .collect()
}

fn fmt(v: f64, digits: usize) -> String {
    if v.is_finite() { format!("{v:.digits$}") } else { String::new() }
}

/// A t-test's (t, df, p) as CSV fields (empty when there is no test).
fn test_fields(test: Option<(f64, f64, f64)>) -> (String, String, String) {
    test.map_or((String::new(), String::new(), String::new()), |w| {
        (fmt(w.0, 3), fmt(w.1, 2), format!("{:.4}", w.2))
    })
}

fn p_text(p: f64) -> String {
    if p < 0.001 { "<0.001".into() } else { format!("{p:.3}") }
}

/// Aggregates the sweep folder `sweep` into `out` (often the same folder).
pub fn collect(grid: &Grid, sweep: &Path, out: &Path, opts: &RunOptions) -> Result<Collected> {
    let mut problems: Vec<String> = Vec::new();
    let mut results: BTreeMap<String, RunResult> = BTreeMap::new();
    for spec in &grid.runs {
        match finished(grid, sweep, spec, opts) {
            Ok(Some(r)) => {
                results.insert(spec.id.clone(), r);
            }
            Ok(None) => {}
            Err(e) => problems.push(e.to_string()),
        }
    }
    // A result file that is there but refused (unreadable, another run's, inconsistent with
    // the plan) stops the collection before any table is written: tables without it would
    // read as complete, so the outputs stay as they were until it is fixed or removed.
    if !problems.is_empty() {
        return Err(TrainError::BadRun(format!(
            "{} result file(s) refused, so no table was written (results.csv, results.md, gaps.csv and the curves are as they were): {}",
            problems.len(),
            problems.join("; ")
        )));
    }
    let values = |row: &Row| -> Vec<(u64, f64)> {
        row.runs
            .iter()
            .filter_map(|id| {
                let r = results.get(id)?;
                Some((r.seed, r.eval(&row.eval)?.mean_return))
            })
            .collect()
    };
    let upside_down = |row: &Row| -> Vec<(u64, usize, usize)> {
        row.runs
            .iter()
            .filter_map(|id| {
                let r = results.get(id)?;
                let shares = &r.eval(&row.eval)?.upside_down;
                let mostly = shares
                    .iter()
                    .filter(|u| **u > firmware_sim::summary::MOSTLY_UPSIDE_DOWN)
                    .count();
                (!shares.is_empty()).then_some((r.seed, mostly, shares.len()))
            })
            .collect()
    };
    let mut rows: Vec<(Row, RowStats)> = Vec::new();
    for row in &grid.rows {
        let returns = values(row);
        let xs: Vec<f64> = returns.iter().map(|v| v.1).collect();
        let s = summarise(&xs);
        let welch = row.reference.and_then(|j| {
            let ys: Vec<f64> = values(&grid.rows[j]).iter().map(|v| v.1).collect();
            welch(&xs, &ys)
        });
        let flipped = upside_down(row);
        let upside_down_fisher = row.reference.and_then(|j| {
            let ((a, n_a), (b, n_b)) = (pooled(&flipped)?, pooled(&upside_down(&grid.rows[j]))?);
            fisher_exact(a, n_a, b, n_b)
        });
        rows.push((
            row.clone(),
            RowStats {
                done: returns.len(),
                planned: row.runs.len(),
                returns,
                mean: s.mean,
                ci95: s.ci95,
                std: s.std,
                welch,
                upside_down: flipped,
                upside_down_fisher,
            },
        ));
    }
    let gaps: Vec<GapStats> = grid
        .gaps
        .iter()
        .map(|gap| {
            let xs: Vec<Vec<f64>> =
                gap.rows.iter().map(|&i| rows[i].1.returns.iter().map(|v| v.1).collect()).collect();
            let mean = |k: usize| rows[gap.rows[k]].1.mean;
            GapStats {
                gap: gap.clone(),
                base_gap: mean(0) - mean(1),
                part_gap: mean(2) - mean(3),
                test: contrast(&[(&xs[2], 1.0), (&xs[3], -1.0), (&xs[0], -1.0), (&xs[1], 1.0)]),
            }
        })
        .collect();
    std::fs::create_dir_all(out).map_err(|e| TrainError::Io(format!("{}: {e}", out.display())))?;
    let mut files = Vec::new();

    let mut csv = String::from(
        "part,task,method,train_delay,agent,eval_delay,seeds_done,seeds_planned,mean,ci95,std,min,max,reference,welch_t,welch_df,p_value,returns,upside_down,upside_down_pooled,upside_down_fisher_p\n",
    );
    for (row, s) in &rows {
        let (lo, hi) = s
            .returns
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| (a.0.min(v.1), a.1.max(v.1)));
        let reference = row.reference.map(|j| label(&grid.rows[j])).unwrap_or_default();
        let (t, df, p) = test_fields(s.welch);
        let seeds: Vec<String> =
            s.returns.iter().map(|(seed, v)| format!("{seed}:{v:.1}")).collect();
        let flipped: Vec<String> =
            s.upside_down.iter().map(|(seed, k, n)| format!("{seed}:{k}/{n}")).collect();
        let flipped_pooled =
            s.upside_down_pooled().map_or(String::new(), |(k, n)| format!("{k}/{n}"));
        let fisher = s.upside_down_fisher.map_or(String::new(), |p| format!("{p:.4e}"));
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            csv_field(&row.part),
            csv_field(&row.task),
            csv_field(&method_label(row)),
            csv_field(&trained_on(row)),
            row.eval.agent.name(),
            csv_field(&row.eval.delay),
            s.done,
            s.planned,
            fmt(s.mean, 1),
            fmt(s.ci95, 1),
            fmt(s.std, 1),
            fmt(lo, 1),
            fmt(hi, 1),
            csv_field(&reference),
            t,
            df,
            p,
            seeds.join(" "),
            flipped.join(" "),
            flipped_pooled,
            fisher
        ));
    }
    let csv_path = out.join("results.csv");
    write_atomic(&csv_path, csv.as_bytes())?;
    files.push(csv_path);

    let mut md = String::new();
    let steps = run_steps(grid, opts);
    md.push_str(&format!(
        "Sweep `{}`: {} of {} runs finished; {} environment steps per run, {} evaluation episodes (seed {}) per blob{}.\n",
        grid.plan.name,
        results.len(),
        grid.runs.len(),
        steps,
        if opts.quick { 1 } else { grid.plan.eval_episodes },
        grid.plan.eval_seed,
        if opts.quick { ", QUICK (not a result)" } else { "" }
    ));
    md.push_str("Mean over seeds of each seed's mean evaluation return, 95% CI (Student t over seeds), Welch t-test against the part's reference row under the same evaluation delay; a seed's return is followed by how many of its episodes ran mostly upside down, when any did (HalfCheetah), and the last column pools those episodes over the seeds, with Fisher's exact test (two-sided p) against the reference row's.\n");
    let mut part = String::new();
    for (row, s) in &rows {
        if row.part != part {
            part = row.part.clone();
            md.push_str(&format!("\n**{}** ({})\n\n", row.part, row.task));
            md.push_str("| method | trained on | evaluated on | seeds | mean | 95% CI | per seed | vs reference (p) | upside down (Fisher p) |\n");
            md.push_str("|---|---|---|---|---|---|---|---|---|\n");
        }
        let vs = if row.is_reference {
            "reference".to_string()
        } else {
            match (row.reference, s.welch) {
                (Some(j), Some(w)) => format!("{} ({})", label(&grid.rows[j]), p_text(w.2)),
                (Some(j), None) => format!("{} (n/a)", label(&grid.rows[j])),
                (None, _) => String::new(),
            }
        };
        // A seed whose policy ran on its back in some episodes says so beside its return.
        let seeds: Vec<String> = s
            .returns
            .iter()
            .map(|(seed, v)| match s.upside_down.iter().find(|u| u.0 == *seed) {
                Some((_, k, n)) if *k > 0 => format!("{v:.0} ({k} of {n} upside down)"),
                _ => format!("{v:.0}"),
            })
            .collect();
        let flipped = match (s.upside_down_pooled(), s.upside_down_fisher) {
            (Some((k, n)), Some(p)) => format!("{k} of {n} ({})", p_text(p)),
            (Some((k, n)), None) => format!("{k} of {n}"),
            (None, _) => "-".into(),
        };
        md.push_str(&format!(
            "| {} | {} | {} ({}) | {}/{} | {} | {} | {} | {} | {} |\n",
            method_label(row),
            trained_on(row),
            row.eval.delay,
            row.eval.agent.name(),
            s.done,
            s.planned,
            if s.done > 0 { fmt(s.mean, 1) } else { "-".into() },
            if s.ci95.is_finite() { format!("± {}", fmt(s.ci95, 1)) } else { "-".into() },
            seeds.join(", "),
            vs,
            flipped
        ));
    }
    if !gaps.is_empty() {
        md.push_str("\n**Differences of gaps** (a gap is the mean of `a` minus the mean of `b`; the test is gap in part - gap in base = 0, Welch-Satterthwaite over the four rows' seeds)\n\n");
        md.push_str(
            "| gap | a - b | evaluated on | base: gap | part: gap | difference | seeds | p |\n",
        );
        md.push_str("|---|---|---|---|---|---|---|---|\n");
        let mut csv = String::from(
            "name,a,b,eval_delay,base,part,base_gap,part_gap,difference,t,df,p_value,seeds\n",
        );
        for g in &gaps {
            let r = |k: usize| &rows[g.gap.rows[k]];
            let seeds: Vec<String> = (0..4).map(|k| r(k).1.done.to_string()).collect();
            let (t, df, p) = test_fields(g.test);
            csv.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                csv_field(&g.gap.name),
                csv_field(&label(&r(0).0)),
                csv_field(&label(&r(1).0)),
                csv_field(&r(0).0.eval.delay),
                csv_field(&r(0).0.part),
                csv_field(&r(2).0.part),
                fmt(g.base_gap, 1),
                fmt(g.part_gap, 1),
                fmt(g.part_gap - g.base_gap, 1),
                t,
                df,
                p,
                seeds.join(" ")
            ));
            let cell = |v: f64| if v.is_finite() { fmt(v, 1) } else { "-".into() };
            md.push_str(&format!(
                "| {} | {} - {} | {} | {}: {} | {}: {} | {} | {} | {} |\n",
                g.gap.name,
                label(&r(0).0),
                label(&r(1).0),
                r(0).0.eval.delay,
                r(0).0.part,
                cell(g.base_gap),
                r(2).0.part,
                cell(g.part_gap),
                cell(g.part_gap - g.base_gap),
                seeds.join(", "),
                g.test.map_or("n/a".into(), |w| p_text(w.2))
            ));
        }
        let gaps_path = out.join("gaps.csv");
        write_atomic(&gaps_path, csv.as_bytes())?;
        files.push(gaps_path);
    }
    let md_path = out.join("results.md");
    write_atomic(&md_path, md.as_bytes())?;
    files.push(md_path);

    // Learning curves: per task, per (method, training delay), over the seeds that have
    // finished (their metrics.csv evaluation points, aligned by evaluation number).
    let mut tasks: Vec<&str> = grid.runs.iter().map(|r| r.task.as_str()).collect();
    tasks.dedup();
    tasks.sort_unstable();
    tasks.dedup();
    for task in tasks {
        let mut groups: Vec<(String, Vec<&str>)> = Vec::new();
        for r in grid.runs.iter().filter(|r| r.task == task && results.contains_key(&r.id)) {
            let method = format!(
                "{}{}{}",
                r.method.name(),
                learner_suffix(r.learner),
                variant_suffix(
                    r.qat_from,
                    r.imagination,
                    r.detach_belief,
                    r.action_noise,
                    r.step_budget
                )
            );
            let name = if trains_undelayed(r.method) {
                format!("{method} (no delay)")
            } else {
                format!("{method} ({})", r.delay)
            };
            match groups.iter_mut().find(|g| g.0 == name) {
                Some(g) => g.1.push(&r.id),
                None => groups.push((name, vec![&r.id])),
            }
        }
        if groups.is_empty() {
            continue;
        }
        let series: Vec<BandSeries> = groups
            .iter()
            .map(|(name, ids)| {
                let curves: Vec<_> = ids.iter().map(|id| eval_curve(&run_dir(sweep, id))).collect();
                let points = band(&curves);
                BandSeries { name: format!("{name}, {} seeds", ids.len()), points }
            })
            .collect();
        let path = out.join(format!("curves-{task}.png"));
        write_band_curve(
            &path,
            &format!("{task}: evaluation return during training"),
            "line: mean over seeds, band: their range",
            "environment steps",
            "return",
            &series,
        )?;
        files.push(path);
    }
    Ok(Collected {
        rows,
        gaps,
        finished: results.len(),
        planned: grid.runs.len(),
        markdown: md,
        files,
    })
}

/// The delay a row's model was trained under (`none` for the undelayed-trained methods).
fn trained_on(row: &Row) -> String {
    if trains_undelayed(row.method) { "none".into() } else { row.train.clone() }
}

/// `method@train`, with `#learner` for a preset other than the default (the short name of
/// a row's cell, as plans write it).
fn label(row: &Row) -> String {
    let (method, train, learner) = (row.method.name(), &row.train, learner_suffix(row.learner));
    format!("{method}@{train}{learner}{}", row_variant(row))
}

/// The method with its learner preset (`da`, `da#dv3`), quantisation-aware step
/// (`da+qat95000`), imagination and action noise: the method column of the tables.
fn method_label(row: &Row) -> String {
    format!("{}{}{}", row.method.name(), learner_suffix(row.learner), row_variant(row))
}

/// A row's [`variant_suffix`].
fn row_variant(row: &Row) -> String {
    variant_suffix(
        row.qat_from,
        row.imagination,
        row.detach_belief,
        row.action_noise,
        row.step_budget,
    )
}

/// `+qatN` for a run quantisation-aware from step N, then its imagination (`+imagbelief`,
/// `+imagpost`, `+detached`), action noise (`+noise0.6`) and the filter's step budget
/// (`+budget4`); nothing for a plain run.
fn variant_suffix(
    qat_from: Option<u64>,
    imagination: ImagMode,
    detach_belief: bool,
    action_noise: Option<f64>,
    step_budget: Option<u32>,
) -> String {
    qat_from.map_or(String::new(), |q| format!("+qat{q}"))
        + &imagination.suffix().replace('.', "+")
        + if detach_belief { "+detached" } else { "" }
        + &action_noise.map_or(String::new(), |a| format!("+noise{a}"))
        + &step_budget.map_or(String::new(), |b| format!("+budget{b}"))
}

/// `#name` of a learner preset other than `legacy` (whose runs predate presets), else
/// nothing.
fn learner_suffix(p: crate::train::LearnerPreset) -> String {
    if p == crate::train::LearnerPreset::Legacy { String::new() } else { format!("#{}", p.name()) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::run::EvalResult;

    const PLAN: &str = r#"
name = "g"
steps = 1000
seeds = [0, 1, 2]
[[part]]
name = "full"
task = "half-cheetah"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da", "memoryless"]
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
base = "full"
part = "hidden"
"#;

    /// Writes a finished run's result.json with one evaluation of mean `ret`.
    fn finish(sweep: &Path, grid: &Grid, id: &str, ret: f64) {
        let spec = grid.run(id).unwrap();
        let e = &spec.evals[0];
        let r = RunResult {
            id: id.into(),
            task: spec.task.clone(),
            method: spec.method.name().into(),
            delay: spec.delay.clone(),
            max_delay: spec.max_delay,
            seed: spec.seed,
            env_steps: grid.plan.steps,
            updates: 1,
            train_ratio: 1.0,
            learner: spec.learner,
            model: spec.model,
            qat_from: spec.qat_from,
            imagination: spec.imagination,
            detach_belief: spec.detach_belief,
            action_noise: spec.action_noise,
            step_budget: spec.step_budget,
            quick: false,
            commit: "test".into(),
            train_seconds: 0.0,
            evals: vec![EvalResult {
                agent: e.agent.name().into(),
                delay: e.delay.clone(),
                episodes: grid.plan.eval_episodes,
                seed: grid.plan.eval_seed,
                mean_return: ret,
                ci95: None,
                returns: vec![ret; grid.plan.eval_episodes],
                upside_down: Vec::new(),
            }],
        };
        let dir = run_dir(sweep, id);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("result.json"), serde_json::to_string(&r).unwrap()).unwrap();
        std::fs::write(dir.join("metrics.csv"), "env_steps,eval_return\n").unwrap();
    }

    #[test]
    fn seeds_that_ran_upside_down_say_so_in_both_tables() {
        let grid = Grid::parse(PLAN).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let id = |seed: u64| format!("half-cheetah.da.uniform-0-10.s{seed}");
        for (seed, shares) in [(0, vec![0.0, 0.1, 0.0]), (1, vec![0.98, 0.2, 0.51])] {
            finish(d, &grid, &id(seed), 100.0 * (seed + 1) as f64);
            let path = run_dir(d, &id(seed)).join("result.json");
            let mut r: RunResult =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            r.evals[0].upside_down = shares;
            std::fs::write(&path, serde_json::to_string(&r).unwrap()).unwrap();
        }
        // Seed 2 was written before the measure existed: no field, nothing claimed for it.
        finish(d, &grid, &id(2), 300.0);
        let path = run_dir(d, &id(2)).join("result.json");
        assert!(!std::fs::read_to_string(&path).unwrap().contains("upside_down"));
        let c = collect(&grid, d, d, &RunOptions::default()).unwrap();
        assert_eq!(c.rows[0].1.upside_down, [(0, 0, 3), (1, 2, 3)]);
        assert!(c.markdown.contains("| 100, 200 (2 of 3 upside down), 300 |"), "{}", c.markdown);
        let csv = std::fs::read_to_string(d.join("results.csv")).unwrap();
        assert!(
            csv.lines()
                .next()
                .unwrap()
                .ends_with(",returns,upside_down,upside_down_pooled,upside_down_fisher_p"),
            "{csv}"
        );
        assert!(csv.lines().nth(1).unwrap().ends_with(",0:100.0 1:200.0 2:300.0,0:0/3 1:2/3,2/6,"));
        // The reference row has no test of its own; memoryless, with every episode upside
        // down in its two seeds, is tested against da's pooled 2 of 6 (the exact two-sided
        // sum is 2 / 33).
        assert_eq!(c.rows[0].1.upside_down_fisher, None);
        for seed in 0..2 {
            let mid = format!("half-cheetah.memoryless.uniform-0-10.s{seed}");
            finish(d, &grid, &mid, 50.0);
            let path = run_dir(d, &mid).join("result.json");
            let mut r: RunResult =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            r.evals[0].upside_down = vec![0.9; 3];
            std::fs::write(&path, serde_json::to_string(&r).unwrap()).unwrap();
        }
        let c = collect(&grid, d, d, &RunOptions::default()).unwrap();
        assert_eq!(c.rows[1].1.upside_down_pooled(), Some((6, 6)));
        let p = c.rows[1].1.upside_down_fisher.unwrap();
        assert!((p - 2.0 / 33.0).abs() < 1e-12, "{p}");
        assert!(c.markdown.contains("| 6 of 6 (0.061) |"), "{}", c.markdown);
        assert!(c.markdown.contains("| 2 of 6 |"), "{}", c.markdown);
    }

    /// A metrics.csv with `inf` and `NaN` evaluations (a damaged file) is collected, with
    /// those points left out of the curves, instead of hanging the plot.
    #[test]
    fn non_finite_metrics_points_are_left_out() {
        let grid = Grid::parse(PLAN).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for seed in 0..3 {
            let id = format!("half-cheetah.da.uniform-0-10.s{seed}");
            finish(d, &grid, &id, 100.0);
            std::fs::write(
                run_dir(d, &id).join("metrics.csv"),
                "env_steps,eval_return\n500,inf\n1000,12.5\ninf,3.0\n1500,NaN\n2000,-inf\n",
            )
            .unwrap();
            assert_eq!(eval_curve(&run_dir(d, &id)), [(1000.0, 12.5)]);
        }
        let c = collect(&grid, d, d, &RunOptions::default()).unwrap();
        assert!(c.markdown.contains("| 100, 100, 100 |"), "{}", c.markdown);
    }

    #[test]
    fn curves_align_by_evaluation_number() {
        // Two seeds evaluating at different steps (episode ends), one a point short.
        let a = vec![(5082.0, 10.0), (10069.0, 30.0), (15000.0, 50.0)];
        let b = vec![(5028.0, 20.0), (10031.0, 10.0)];
        assert_eq!(band(&[a, b]), [(5055.0, 15.0, 10.0, 20.0), (10050.0, 20.0, 10.0, 30.0)]);
        assert!(band(&[]).is_empty());
    }

    #[test]
    fn collects_the_difference_of_gaps() {
        let grid = Grid::parse(PLAN).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let opts = RunOptions::default();
        // Every run but the last hidden memoryless seed.
        let returns = [
            ("half-cheetah.da.uniform-0-10", [1.0, 2.0, 3.0]),
            ("half-cheetah.memoryless.uniform-0-10", [0.0, 1.0, 2.0]),
            ("half-cheetah-pos.da.uniform-0-10", [5.0, 6.0, 7.0]),
            ("half-cheetah-pos.memoryless.uniform-0-10", [1.0, 2.0, 3.0]),
        ];
        for (base, rs) in returns {
            for (seed, r) in rs.iter().enumerate() {
                if !(base.starts_with("half-cheetah-pos.memoryless") && seed == 2) {
                    finish(d, &grid, &format!("{base}.s{seed}"), *r);
                }
            }
        }
        let c = collect(&grid, d, d, &opts).unwrap();
        let g = &c.gaps[0];
        assert_eq!((g.base_gap, g.part_gap), (1.0, 4.5));
        // Hidden memoryless has seeds 0 and 1 (1, 2: variance 0.5, over 2): se^2 = 3 (1/3) + 0.25.
        let (t, df, _) = g.test.unwrap();
        let se2: f64 = 1.0 + 0.25;
        assert!((t - 3.5 / se2.sqrt()).abs() < 1e-12, "{t}");
        let want_df = se2 * se2 / (3.0 * (1.0f64 / 3.0).powi(2) / 2.0 + 0.25 * 0.25 / 1.0);
        assert!((df - want_df).abs() < 1e-9, "{df} vs {want_df}");
        assert!(c.markdown.contains(
            "| hidden velocities | da@uniform:0:10 - memoryless@uniform:0:10 | uniform:0:10 | full: 1.0 | hidden: 4.5 | 3.5 | 3, 3, 3, 2 |"
        ), "{}", c.markdown);
        let csv = std::fs::read_to_string(d.join("gaps.csv")).unwrap();
        assert!(csv.lines().nth(1).unwrap().starts_with(
            "hidden velocities,da@uniform:0:10,memoryless@uniform:0:10,uniform:0:10,full,hidden,1.0,4.5,3.5,"
        ), "{csv}");
        // The last seed: the test now matches stats' equal-variance case (df = 8).
        finish(d, &grid, "half-cheetah-pos.memoryless.uniform-0-10.s2", 3.0);
        let c = collect(&grid, d, d, &opts).unwrap();
        let (t, df, p) = c.gaps[0].test.unwrap();
        assert!((df - 8.0).abs() < 1e-12 && (t - 3.0 / (4.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((p - 0.031712487410019086).abs() < 1e-9, "{p}");
    }

    /// `--collect` checks what a result file claims: its model and window against the plan,
    /// each evaluation once, returns in range (1.7e308 used to overflow the sums); and a
    /// value with a comma keeps its CSV column.
    #[test]
    fn collect_refuses_results_that_do_not_match_and_quotes_csv_fields() {
        let grid = Grid::parse(PLAN).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let opts = RunOptions::default();
        let ids = [
            "half-cheetah.da.uniform-0-10.s0",
            "half-cheetah.da.uniform-0-10.s1",
            "half-cheetah.da.uniform-0-10.s2",
            "half-cheetah.memoryless.uniform-0-10.s0",
        ];
        for id in ids {
            finish(d, &grid, id, 100.0);
        }
        collect(&grid, d, d, &opts).unwrap();
        let edit = |id: &str, f: &dyn Fn(&mut RunResult)| {
            let dir = run_dir(d, id);
            let mut r = RunResult::read(&dir).unwrap().unwrap();
            f(&mut r);
            std::fs::write(dir.join("result.json"), serde_json::to_string(&r).unwrap()).unwrap();
        };
        edit(ids[0], &|r| r.model = crate::train::ModelSize::Large);
        edit(ids[1], &|r| r.max_delay = 20);
        edit(ids[2], &|r| {
            let e = r.evals[0].clone();
            r.evals.push(e);
        });
        edit(ids[3], &|r| {
            r.evals[0].returns = vec![1.7e308; r.evals[0].returns.len()];
            r.evals[0].mean_return = 1.7e308;
        });
        // The tables of a collection before the damage: a refused collection leaves them.
        let before: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
            .collect();
        assert!(before.iter().any(|(p, _)| p.ends_with("results.csv")), "{before:?}");
        let all = collect(&grid, d, d, &opts).unwrap_err().to_string();
        for want in
            ["4 result file(s) refused", "model is", "window D is", "listed twice", "out of range"]
        {
            assert!(all.contains(want), "{want}: {all}");
        }
        for (p, bytes) in &before {
            assert_eq!(&std::fs::read(p).unwrap(), bytes, "{} was rewritten", p.display());
        }
        assert_eq!(csv_field("mix:0.5,uniform:0:10"), "\"mix:0.5,uniform:0:10\"");
        assert_eq!(csv_field("a\"b"), "\"a\"\"b\"");
        assert_eq!(csv_field("uniform:0:10"), "uniform:0:10");
    }
}
