//! SVG plots of a run: density per frame with the filter's verdicts.

use std::path::Path;

use plotters::prelude::*;

use super::EvalError;
use super::filter::{SkewClasses, Verdict};

/// One colour per series, distinguishable in print.
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
];

/// The colour of series `i`.
pub fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

fn plot_error(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::file(path, format!("drawing the plot: {e}"))
}

/// Density per frame for each named run, dropped frames marked with a cross;
/// below, each frame's |skew| in frame periods with the desynchronisation line.
pub fn density(path: &Path, runs: &[(String, Vec<Verdict>)], classes: &SkewClasses) -> Result<(), EvalError> {
    let frames = runs.iter().map(|(_, v)| v.len()).max().unwrap_or(0).max(1) as f64;
    let skews = runs.iter().any(|(_, v)| v.iter().any(|v| v.skew_ms.is_some()));
    let root = SVGBackend::new(path, (1000, if skews { 640 } else { 420 })).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let (top, bottom) = if skews { root.split_vertically(420) } else { (root.clone(), root.clone()) };
    let mut chart = ChartBuilder::on(&top)
        .caption("Disparity density per frame (× dropped by the filter)", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(0.0..frames, 0.0..100.0)
        .map_err(|e| plot_error(path, e))?;
    chart.configure_mesh().x_desc("frame").y_desc("density %").draw().map_err(|e| plot_error(path, e))?;
    for (i, (name, verdicts)) in runs.iter().enumerate() {
        let c = color(i);
        chart
            .draw_series(LineSeries::new(verdicts.iter().enumerate().map(|(k, v)| (k as f64, v.density)), c))
            .map_err(|e| plot_error(path, e))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
        let dropped = verdicts.iter().enumerate().filter(|(_, v)| !v.kept);
        chart
            .draw_series(dropped.map(|(k, v)| Cross::new((k as f64, v.density), 3, c.stroke_width(1))))
            .map_err(|e| plot_error(path, e))?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(|e| plot_error(path, e))?;
    if skews {
        let skew_frames = |v: &Verdict| v.skew_ms.map(|s| s.abs() / classes.frame_ms);
        let top_skew = runs.iter().flat_map(|(_, v)| v.iter().filter_map(skew_frames)).fold(0.5, f64::max);
        let mut chart = ChartBuilder::on(&bottom)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(52)
            .build_cartesian_2d(0.0..frames, 0.0..top_skew * 1.05)
            .map_err(|e| plot_error(path, e))?;
        chart.configure_mesh().x_desc("frame").y_desc("|skew|, frames").draw().map_err(|e| plot_error(path, e))?;
        let (_, verdicts) = &runs[0];
        chart
            .draw_series(
                verdicts
                    .iter()
                    .enumerate()
                    .filter_map(|(k, v)| skew_frames(v).map(|s| Circle::new((k as f64, s), 2, BLACK.filled()))),
            )
            .map_err(|e| plot_error(path, e))?;
        let line = classes.desynced_frames;
        chart.draw_series(LineSeries::new([(0.0, line), (frames, line)], RED)).map_err(|e| plot_error(path, e))?;
    }
    root.present().map_err(|e| plot_error(path, e))
}
