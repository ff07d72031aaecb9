//! `host-train compare`: the evaluation curves of several runs in one PNG, and a table of
//! each run's final and best evaluation return (stdout and CSV).

use crate::error::{Result, TrainError};
use crate::metrics::Metrics;
use firmware_sim::atomic::write_atomic;
use std::path::{Path, PathBuf};

/// One run's evaluation curve.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    /// Label (the method, or the NAME of NAME=DIR).
    pub label: String,
    /// Environment steps trained.
    pub env_steps: u64,
    /// (env steps, mean evaluation return).
    pub eval: Vec<(f64, f64)>,
}

/// Reads `DIR` or `NAME=DIR`: the run's metrics.jsonl, labelled by its method; with
/// `until`, only the rows at or before that many env steps.
pub fn read_curve(arg: &str, until: Option<u64>) -> Result<Curve> {
    let (name, dir) = name_and_dir(arg);
    let path = dir.join("metrics.jsonl");
    let text = firmware_sim::inputs::read_to_string(&path)
        .map_err(|e| TrainError::BadRun(format!("{e} (not a run folder?)")))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let m: Metrics = serde_json::from_str(line)
            .map_err(|e| TrainError::BadRun(format!("{} line {}: {e}", path.display(), i + 1)))?;
        if until.is_none_or(|u| m.env_steps <= u) {
            rows.push(m);
        }
    }
    let label = label_of(name, &dir);
    Ok(Curve {
        label,
        env_steps: rows.last().map_or(0, |m| m.env_steps),
        eval: rows.iter().filter_map(|m| m.eval_return.map(|r| (m.env_steps as f64, r))).collect(),
    })
}

/// Reads `DIR` or `NAME=DIR`: one column of the run's metrics.csv (any of its columns, e.g.
/// `imag_real_ratio`, `actor_grad_norm`, `actor_entropy`) against env steps, skipping rows
/// where it is empty; with `until`, only rows at or before that many env steps. Works on a
/// published sweep run too (it has metrics.csv and no checkpoints).
pub fn read_metric(arg: &str, metric: &str, until: Option<u64>) -> Result<Curve> {
    let (name, dir) = name_and_dir(arg);
    let path = dir.join("metrics.csv");
    let text = firmware_sim::inputs::read_to_string(&path)
        .map_err(|e| TrainError::BadRun(format!("{e} (not a run folder?)")))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |c: &str| header.iter().position(|h| *h == c);
    let (Some(steps_at), Some(at)) = (col("env_steps"), col(metric)) else {
        return Err(TrainError::BadRun(format!(
            "{}: no column `{metric}`; it has: {}",
            path.display(),
            header.join(", ")
        )));
    };
    let mut points = Vec::new();
    let mut last_steps = 0;
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let cells: Vec<&str> = line.split(',').collect();
        let bad =
            || TrainError::BadRun(format!("{} line {}: not a metrics row", path.display(), i + 2));
        let steps: u64 = cells.get(steps_at).and_then(|c| c.parse().ok()).ok_or_else(bad)?;
        if until.is_some_and(|u| steps > u) {
            continue;
        }
        last_steps = steps;
        match cells.get(at).copied() {
            Some("") | None => {}
            Some(c) => {
                let v: f64 = c.parse().map_err(|_| bad())?;
                if v.is_finite() {
                    points.push((steps as f64, v));
                }
            }
        }
    }
    let label = label_of(name, &dir);
    Ok(Curve { label, env_steps: last_steps, eval: points })
}

/// `NAME=DIR` or `DIR`.
fn name_and_dir(arg: &str) -> (Option<String>, PathBuf) {
    match arg.split_once('=') {
        Some((n, d)) => (Some(n.to_string()), PathBuf::from(d)),
        None => (None, PathBuf::from(arg)),
    }
}

/// A curve's label: the given name, else the run's method, else its folder.
fn label_of(name: Option<String>, dir: &Path) -> String {
    name.unwrap_or_else(|| method_of(dir).unwrap_or_else(|| dir.display().to_string()))
}

/// The method named in the run's latest checkpoint.
fn method_of(dir: &Path) -> Option<String> {
    let latest = std::fs::read_to_string(dir.join("latest")).ok()?;
    let state = std::fs::read_to_string(dir.join(latest.trim()).join("state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&state).ok()?;
    v["config"]["method"].as_str().map(str::to_string)
}

impl Curve {
    /// The last evaluation's return (NaN if none).
    pub fn final_eval(&self) -> f64 {
        self.eval.last().map_or(f64::NAN, |p| p.1)
    }
    /// The best evaluation's return (NaN if none).
    pub fn best_eval(&self) -> f64 {
        self.eval.iter().map(|p| p.1).fold(f64::NAN, f64::max)
    }
}

/// The table as CSV: label, env steps, evaluations, final and best eval return.
pub fn table_csv(curves: &[Curve]) -> String {
    let mut s = String::from("run,env_steps,evaluations,final_eval_return,best_eval_return\n");
    for c in curves {
        let label = c.label.replace([',', '"'], "_");
        s.push_str(&format!(
            "{label},{},{},{},{}\n",
            c.env_steps,
            c.eval.len(),
            c.final_eval(),
            c.best_eval()
        ));
    }
    s
}

/// Reads the runs, writes the PNG and the CSV next to it, prints the table: the evaluation
/// return, or with `metric` that metrics.csv column (the table's "final" and "best" are then
/// its last and largest value).
pub fn run(args: &[String], out: &Path, until: Option<u64>, metric: Option<&str>) -> Result<()> {
    let curves = args
        .iter()
        .map(|a| match metric {
            Some(m) => read_metric(a, m, until),
            None => read_curve(a, until),
        })
        .collect::<Result<Vec<_>, _>>()?;
    // Both outputs checked before either is written (the runs read above are inputs now, so
    // an output over one of their files is refused here too): a refusal leaves no PNG.
    let csv_path = out.with_extension("csv");
    if csv_path == out {
        return Err(TrainError::BadSetting(format!(
            "--out {}: the table is written beside the plot as NAME.csv; name the plot NAME.png",
            firmware_sim::printable::path(out)
        )));
    }
    for (what, path) in [("--out", out), ("--out's table", csv_path.as_path())] {
        firmware_sim::run_files::check_output(path, what)?;
    }
    let series: Vec<(&str, Vec<(f64, f64)>)> =
        curves.iter().map(|c| (c.label.as_str(), c.eval.clone())).collect();
    let (title, y) = match metric {
        Some(m) => (format!("{m} by run"), m.to_string()),
        None => ("evaluation return by method".into(), "mean evaluation return".into()),
    };
    firmware_sim::plot::write_curve(out, &title, "environment steps", &y, &series)?;
    let csv = table_csv(&curves);
    write_atomic(&csv_path, csv.as_bytes())?;
    println!(
        "{:<16} {:>10} {:>6} {:>12} {:>12}",
        "run", "env steps", "evals", "final eval", "best eval"
    );
    for c in &curves {
        let num = |v: f64| if v.is_nan() { "-".to_string() } else { format!("{v:.1}") };
        println!(
            "{:<16} {:>10} {:>6} {:>12} {:>12}",
            firmware_sim::printable::escaped(&c.label),
            c.env_steps,
            c.eval.len(),
            num(c.final_eval()),
            num(c.best_eval())
        );
    }
    println!(
        "wrote {} and {}",
        firmware_sim::printable::path(out),
        firmware_sim::printable::path(&csv_path)
    );
    Ok(())
}
