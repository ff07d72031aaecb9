//! `--plot`: one PNG with the returns per episode, the delay histogram, and the decoded
//! belief against the true observation for one signal (first episode).

use crate::closed_loop::{RunSummary, StepRow};
use crate::error::SimError;
use crate::font::register_font;
use plotters::prelude::*;
use std::path::Path;

/// Draws a PNG with `draw` into a temporary beside `path` (the label font registered, the
/// folder made) and renames it into place, so a reader never sees half a PNG. The
/// output is checked first (not a file the process read, a regular file if it exists), and
/// the temporary is removed whenever drawing or the rename fails: a refused or failed plot
/// leaves `path` as it was and nothing beside it.
fn write_png(
    path: &Path,
    tag: &str,
    draw: impl FnOnce(&Path) -> Result<(), SimError>,
) -> Result<(), SimError> {
    crate::inputs::check_output(path)?;
    crate::atomic::check_replaceable(path)?;
    register_font()?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(dir.to_path_buf(), e))?;
    let tmp = dir.join(format!(".{tag}.{}.tmp.png", std::process::id()));
    let result = draw(&tmp).and_then(|()| {
        crate::atomic::rename(&tmp, path).map_err(|e| SimError::Io(path.to_path_buf(), e))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn plot_err<E: std::fmt::Display>(e: E) -> SimError {
    SimError::OutputFailed(format!("plot: {e}"))
}

/// Draws the run plot to `path` (PNG, written atomically).
pub fn write_run_plot(path: &Path, s: &RunSummary, rows: &[StepRow]) -> Result<(), SimError> {
    write_png(path, "plot", |tmp| {
        let root = BitMapBackend::new(tmp, (2000, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let title = format!(
            "{} | {} | D={} | agent {}{}",
            s.task,
            s.delay,
            s.max_delay,
            s.agent.name(),
            if s.model.random_init { " | RANDOM WEIGHTS (untrained)" } else { "" }
        );
        let root = root.titled(&title, ("sans-serif", 20)).map_err(plot_err)?;
        let panels = root.split_evenly((1, 4));

        // Returns per episode.
        let rets: Vec<f64> = s.episodes.iter().map(|e| e.ret).collect();
        let (lo, hi) = rets
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| (a.min(*r), b.max(*r)));
        let pad = ((hi - lo).abs() * 0.1).max(1.0);
        let mut c = ChartBuilder::on(&panels[0])
            .caption(
                format!("return per episode (mean {:.1} +- {:.1})", s.mean_return, s.ci95),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(
                0f64..(rets.len().max(2) as f64 - 1.0).max(1.0),
                (lo - pad)..(hi + pad),
            )
            .map_err(plot_err)?;
        c.configure_mesh().x_desc("episode").y_desc("return").draw().map_err(plot_err)?;
        c.draw_series(LineSeries::new(rets.iter().enumerate().map(|(i, r)| (i as f64, *r)), &BLUE))
            .map_err(plot_err)?;
        c.draw_series(
            rets.iter().enumerate().map(|(i, r)| Circle::new((i as f64, *r), 4, BLUE.filled())),
        )
        .map_err(plot_err)?;

        // Delay histogram.
        let total: u64 = s.delay_histogram.values().sum();
        let max_d = s.delay_histogram.keys().max().copied().unwrap_or(0).max(s.max_delay as u64);
        let top = s
            .delay_histogram
            .values()
            .map(|n| *n as f64 / total.max(1) as f64)
            .fold(0.0, f64::max)
            .max(0.01);
        let mut c = ChartBuilder::on(&panels[1])
            .caption(
                format!(
                    "delay of delivered frames ({} lost of {})",
                    s.frames.lost, s.frames.emitted
                ),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d((0u64..max_d + 1).into_segmented(), 0f64..top * 1.1)
            .map_err(plot_err)?;
        c.configure_mesh().x_desc("delay (ticks)").y_desc("share").draw().map_err(plot_err)?;
        c.draw_series(
            Histogram::vertical(&c)
                .style(GREEN.mix(0.7).filled())
                .margin(2)
                .data(s.delay_histogram.iter().map(|(d, n)| (*d, *n as f64 / total.max(1) as f64))),
        )
        .map_err(plot_err)?;

        // Belief vs truth for the recorded signal, first episode.
        let ep: Vec<&StepRow> = rows.iter().filter(|r| r.episode == 0).collect();
        let vals =
            ep.iter().flat_map(|r| [r.signal_true, r.signal_belief]).filter(|v| v.is_finite());
        let (lo, hi) =
            vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (-1.0, 1.0) };
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let has_decoder = ep.iter().any(|r| r.signal_belief.is_finite());
        let mut c = ChartBuilder::on(&panels[2])
            .caption(
                if has_decoder {
                    format!("obs[{}]: truth (black) vs decoded belief (red)", s.signal)
                } else {
                    format!("obs[{}]: truth (blob has no decoder)", s.signal)
                },
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..ep.len().max(2) as f64, (lo - pad)..(hi + pad))
            .map_err(plot_err)?;
        c.configure_mesh().x_desc("tick").y_desc("value").draw().map_err(plot_err)?;
        c.draw_series(LineSeries::new(ep.iter().map(|r| (r.tick as f64, r.signal_true)), &BLACK))
            .map_err(plot_err)?;
        if has_decoder {
            c.draw_series(LineSeries::new(
                ep.iter()
                    .filter(|r| r.signal_belief.is_finite())
                    .map(|r| (r.tick as f64, r.signal_belief)),
                &RED,
            ))
            .map_err(plot_err)?;
        }

        // Belief health over time, first episode: staleness and the step budget's lag.
        let top = ep.iter().map(|r| r.kappa_lag.max(r.catchup_lag)).max().unwrap_or(0).max(1);
        let budget = s
            .health
            .as_ref()
            .and_then(|h| h.step_budget)
            .map_or("no step budget".to_string(), |b| format!("step budget {b}"));
        let mut c = ChartBuilder::on(&panels[3])
            .caption(
                format!("staleness t-kappa (blue), catch-up lag (red); {budget}"),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..ep.len().max(2) as f64, 0f64..top as f64 * 1.1)
            .map_err(plot_err)?;
        c.configure_mesh().x_desc("tick").y_desc("ticks").draw().map_err(plot_err)?;
        c.draw_series(LineSeries::new(
            ep.iter().map(|r| (r.tick as f64, r.kappa_lag as f64)),
            &BLUE,
        ))
        .map_err(plot_err)?;
        c.draw_series(LineSeries::new(
            ep.iter().map(|r| (r.tick as f64, r.catchup_lag as f64)),
            &RED,
        ))
        .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
        Ok(())
    })
}

/// A line chart of one or more named series (e.g. a learning curve), written atomically.
pub fn write_curve(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<(), SimError> {
    write_png(path, "curve", |tmp| {
        let root = BitMapBackend::new(tmp, (900, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let pts = series.iter().flat_map(|(_, v)| v.iter());
        let (x0, x1, y0, y1) = pts.fold(
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY),
            |a, (x, y)| (a.0.min(*x), a.1.max(*x), a.2.min(*y), a.3.max(*y)),
        );
        let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
        let (y0, y1) = if y0.is_finite() { (y0, y1.max(y0 + 1e-9)) } else { (0.0, 1.0) };
        let pad = (y1 - y0) * 0.1 + 1e-6;
        let mut c = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(plot_err)?;
        c.configure_mesh().x_desc(x_label).y_desc(y_label).draw().map_err(plot_err)?;
        let colors = [BLUE, RED, GREEN, BLACK, MAGENTA, CYAN];
        for (k, (name, pts)) in series.iter().enumerate() {
            let color = colors[k % colors.len()];
            c.draw_series(LineSeries::new(pts.iter().copied(), color))
                .map_err(plot_err)?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color));
            c.draw_series(pts.iter().map(|p| Circle::new(*p, 3, color.filled())))
                .map_err(plot_err)?;
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
        Ok(())
    })
}

/// A named curve with a shaded band: points `(x, line, band low, band high)`.
pub struct BandSeries {
    /// Legend label.
    pub name: String,
    /// Points in x order.
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// A line chart of curves, each with a shaded band (e.g. the mean over seeds and their
/// range), written atomically. `note` goes under the title (say what the band is).
pub fn write_band_curve(
    path: &Path,
    title: &str,
    note: &str,
    x_label: &str,
    y_label: &str,
    series: &[BandSeries],
) -> Result<(), SimError> {
    write_png(path, "band", |tmp| {
        let root = BitMapBackend::new(tmp, (1000, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let pts = series.iter().flat_map(|s| s.points.iter());
        let (x0, x1, y0, y1) = pts
            .fold((f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY), |a, p| {
                (a.0.min(p.0), a.1.max(p.0), a.2.min(p.2.min(p.1)), a.3.max(p.3.max(p.1)))
            });
        let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
        let (y0, y1) = if y0.is_finite() { (y0, y1.max(y0 + 1e-9)) } else { (0.0, 1.0) };
        let pad = (y1 - y0) * 0.08 + 1e-6;
        let caption = if note.is_empty() { title.to_string() } else { format!("{title} ({note})") };
        let mut c = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 17))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(plot_err)?;
        c.configure_mesh().x_desc(x_label).y_desc(y_label).draw().map_err(plot_err)?;
        let colors = [
            RGBColor(31, 119, 180),
            RGBColor(214, 39, 40),
            RGBColor(44, 160, 44),
            RGBColor(255, 127, 14),
            RGBColor(148, 103, 189),
            RGBColor(140, 86, 75),
            RGBColor(227, 119, 194),
            RGBColor(23, 190, 207),
            RGBColor(0, 0, 0),
        ];
        for (k, s) in series.iter().enumerate() {
            let color = colors[k % colors.len()];
            if s.points.len() > 1 {
                let band: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .map(|p| (p.0, p.3))
                    .chain(s.points.iter().rev().map(|p| (p.0, p.2)))
                    .collect();
                c.draw_series(std::iter::once(Polygon::new(band, color.mix(0.18).filled())))
                    .map_err(plot_err)?;
            }
            c.draw_series(LineSeries::new(
                s.points.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))
            .map_err(plot_err)?
            .label(s.name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
        Ok(())
    })
}
