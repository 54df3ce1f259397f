//! SVG plots of a run: density per frame with the filter's verdicts.

use std::path::Path;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::EvalError;
use super::filter::{SkewClasses, Verdict};
use super::trajectory::{Anchor, Stamped, anchored, ground_plane};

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

/// A chart in metres, percent or frames on both axes.
type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The series' names in a framed box.
fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, path: &Path) -> Result<(), EvalError> {
    chart.configure_series_labels().border_style(BLACK).background_style(WHITE).draw().map_err(|e| plot_error(path, e))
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
    legend(&mut chart, path)?;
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

/// Every trajectory from above on one plot (the dissertation's Figs. 5.8-5.10):
/// the truth in black, each method in its colour, estimates started on the truth.
pub fn trajectories(
    path: &Path,
    truth: Option<&[Stamped]>,
    estimates: &[(String, Vec<Stamped>)],
    anchor: Anchor,
) -> Result<(), EvalError> {
    let placed: Vec<(String, Vec<Stamped>)> = estimates
        .iter()
        .map(|(name, poses)| (name.clone(), truth.map_or_else(|| poses.clone(), |t| anchored(poses, t, anchor))))
        .collect();
    let all: Vec<nalgebra::Vector3<f64>> = truth
        .into_iter()
        .flatten()
        .chain(placed.iter().flat_map(|(_, p)| p))
        .map(|s| s.pose.translation.vector)
        .collect();
    if all.is_empty() {
        return Err(EvalError::file(path, "no positions to plot"));
    }
    // The ground plane of the truth when there is one, else of everything.
    let reference: Vec<nalgebra::Vector3<f64>> =
        truth.map_or_else(|| all.clone(), |t| t.iter().map(|s| s.pose.translation.vector).collect());
    let (a, b) = ground_plane(&reference);
    let names = ["x", "y", "z"];
    let (lo_a, hi_a, lo_b, hi_b) =
        all.iter().fold((f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY), |r, p| {
            (r.0.min(p[a]), r.1.max(p[a]), r.2.min(p[b]), r.3.max(p[b]))
        });
    // Equal scales on both axes, with a margin.
    let half = ((hi_a - lo_a).max(hi_b - lo_b) / 2.0 * 1.1).max(1.0);
    let (mid_a, mid_b) = ((hi_a + lo_a) / 2.0, (hi_b + lo_b) / 2.0);
    let root = SVGBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("Trajectories, top view", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(mid_a - half..mid_a + half, mid_b - half..mid_b + half)
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc(format!("{} (m)", names[a]))
        .y_desc(format!("{} (m)", names[b]))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let line = |poses: &[Stamped]| {
        poses.iter().map(|s| (s.pose.translation.vector[a], s.pose.translation.vector[b])).collect::<Vec<_>>()
    };
    if let Some(truth) = truth {
        chart
            .draw_series(LineSeries::new(line(truth), BLACK.stroke_width(2)))
            .map_err(|e| plot_error(path, e))?
            .label("ground truth")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(2)));
    }
    for (i, (name, poses)) in placed.iter().enumerate() {
        let c = color(i);
        chart
            .draw_series(LineSeries::new(line(poses), c.stroke_width(2)))
            .map_err(|e| plot_error(path, e))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        if let Some(start) = poses.first() {
            let p = start.pose.translation.vector;
            chart
                .draw_series(std::iter::once(Circle::new((p[a], p[b]), 4, c.filled())))
                .map_err(|e| plot_error(path, e))?;
        }
    }
    legend(&mut chart, path)?;
    root.present().map_err(|e| plot_error(path, e))
}
