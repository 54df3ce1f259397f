//! A run's evaluation as Markdown, JSON and SVG plots in one folder.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::EvalError;
use super::filter::{FilterReport, SkewClasses, Verdict};
use super::trajectory::{Accuracy, Anchor, Stamped, distance, loop_closure, straightness};

/// What `flow eval` was given.
#[derive(Debug, Default)]
pub struct Inputs {
    /// Named `verdict.write` files, read.
    pub verdicts: Vec<(String, Vec<Verdict>)>,
    /// Ground truth, when there is one.
    pub truth: Option<Vec<Stamped>>,
    /// Named estimated trajectories.
    pub estimates: Vec<(String, Vec<Stamped>)>,
    /// A `flow run --metrics` file, for per-stage timing.
    pub metrics: Option<serde_json::Value>,
    /// A stretch (start and end, s) that was straight, for NRMSE against a line.
    pub straight: Option<(f64, f64)>,
    /// RPE stretch, m.
    pub rpe_delta_m: f64,
    /// How estimates are laid onto the truth.
    pub anchor: Anchor,
}

/// One trajectory's measures.
#[derive(Debug, Serialize)]
pub struct TrajectoryReport {
    /// Poses in the file.
    pub poses: usize,
    /// Distance travelled by the trajectory itself, m.
    pub distance_m: f64,
    /// Distance between its first and last positions, m.
    pub loop_closure_m: f64,
    /// `loop_closure_m` over `distance_m`, percent.
    pub loop_closure_percent: f64,
    /// RMS distance from the best straight line over the `straight` stretch, percent of its length.
    pub nrmse_percent: Option<f64>,
    /// Against ground truth, when given.
    pub accuracy: Option<Accuracy>,
}

/// Mean processing time of one node, from a metrics file.
#[derive(Debug, Serialize)]
pub struct StageTime {
    /// Node name.
    pub node: String,
    /// Operator.
    pub op: String,
    /// Calls.
    pub calls: u64,
    /// Mean ms per call.
    pub mean_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
}

/// Everything `flow eval` found, ready to render.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Skew classes the filter was judged by.
    pub classes: SkewClasses,
    /// The density filter, per named run.
    pub filters: Vec<(String, FilterReport)>,
    /// The trajectories, by name ("truth" first when given).
    pub trajectories: Vec<(String, TrajectoryReport)>,
    /// Per-stage timing.
    pub stages: Vec<StageTime>,
    /// Wall time of the run, s.
    pub wall_s: Option<f64>,
    #[serde(skip)]
    inputs: Inputs,
}

fn percent(value: Option<f64>) -> String {
    value.map(|v| format!("{v:.2}%")).unwrap_or_else(|| "–".into())
}

fn number(value: Option<f64>, unit: &str) -> String {
    value.map(|v| format!("{v:.3}{unit}")).unwrap_or_else(|| "–".into())
}

impl TrajectoryReport {
    fn new(poses: &[Stamped], truth: Option<&[Stamped]>, inputs: &Inputs) -> Self {
        let distance_m = distance(poses);
        let loop_closure_m = loop_closure(poses);
        Self {
            poses: poses.len(),
            distance_m,
            loop_closure_m,
            loop_closure_percent: 100.0 * loop_closure_m / distance_m.max(1e-9),
            nrmse_percent: inputs.straight.and_then(|(a, b)| straightness(poses, a, b)),
            // Poses are matched to the truth within 20 ms.
            accuracy: truth.and_then(|t| Accuracy::new(poses, t, 0.02, inputs.rpe_delta_m, inputs.anchor)),
        }
    }
}

/// The processing time of every node in a `flow run --metrics` file.
fn stages(metrics: &serde_json::Value) -> Vec<StageTime> {
    let nodes = metrics["nodes"].as_array().map(Vec::as_slice).unwrap_or_default();
    nodes
        .iter()
        .filter(|n| n["processing"]["count"].as_u64().unwrap_or(0) > 0)
        .map(|n| StageTime {
            node: n["name"].as_str().unwrap_or("?").to_string(),
            op: n["op"].as_str().unwrap_or("?").to_string(),
            calls: n["processing"]["count"].as_u64().unwrap_or(0),
            mean_ms: n["processing"]["mean_us"].as_f64().unwrap_or(0.0) / 1e3,
            p99_ms: n["processing"]["p99_us"].as_f64().unwrap_or(0.0) / 1e3,
        })
        .collect()
}

impl Report {
    /// Evaluates what `flow eval` was given.
    pub fn new(inputs: Inputs, classes: SkewClasses) -> Self {
        let filters = inputs.verdicts.iter().map(|(name, v)| (name.clone(), FilterReport::new(v, &classes))).collect();
        let truth = inputs.truth.as_deref();
        let trajectories = truth
            .map(|t| ("truth".to_string(), TrajectoryReport::new(t, None, &inputs)))
            .into_iter()
            .chain(
                inputs
                    .estimates
                    .iter()
                    .map(|(name, poses)| (name.clone(), TrajectoryReport::new(poses, truth, &inputs))),
            )
            .collect();
        let stages = inputs.metrics.as_ref().map(stages).unwrap_or_default();
        let wall_s = inputs.metrics.as_ref().and_then(|m| m["wall_s"].as_f64());
        Self { classes, filters, trajectories, stages, wall_s, inputs }
    }

    fn trajectory_markdown(&self, md: &mut String) {
        if self.trajectories.is_empty() {
            return;
        }
        md.push_str("\n## Trajectories\n\nLoop closure: distance between the first and last positions, over the distance the method itself travelled. Against the truth (both from the same start): end-point error over the true distance, ATE (RMS after rigid alignment), RPE over ");
        let _ = write!(
            md,
            "{:.0} m of travel along the truth, starting at each pose: RMS translation error in percent of the stretch, \
             RMS rotation error in degrees per metre; RPE (evo): evo_rpe's definition, `--delta {} --delta_unit m --all_pairs` \
             (pairs along the estimate's path, the RMS translation error in metres).\n\n",
            self.inputs.rpe_delta_m, self.inputs.rpe_delta_m
        );
        md.push_str("| method | poses | distance | loop closure | LCE % | NRMSE (straight) | end error | end error % | ATE | RPE % | RPE °/m | RPE (evo) |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
        for (name, t) in &self.trajectories {
            let a = t.accuracy.as_ref();
            let _ = writeln!(
                md,
                "| {name} | {} | {:.2} m | {:.2} m | {:.2}% | {} | {} | {} | {} | {} | {} | {} |",
                t.poses,
                t.distance_m,
                t.loop_closure_m,
                t.loop_closure_percent,
                number(t.nrmse_percent, "%"),
                number(a.map(|a| a.end_error_m), " m"),
                number(a.map(|a| a.end_error_percent), "%"),
                number(a.map(|a| a.ate_m), " m"),
                number(a.and_then(|a| a.rpe_percent), "%"),
                number(a.and_then(|a| a.rpe_deg_per_m), ""),
                number(a.and_then(|a| a.rpe_evo_m), " m"),
            );
        }
        md.push_str("\n![trajectories, top view](trajectories.svg)\n");
    }

    fn timing_markdown(&self, md: &mut String) {
        if self.stages.is_empty() {
            return;
        }
        md.push_str("\n## Per-stage timing\n\n| node | operator | calls | mean ms | p99 ms |\n|---|---|---|---|---|\n");
        for s in &self.stages {
            let _ = writeln!(md, "| {} | {} | {} | {:.2} | {:.2} |", s.node, s.op, s.calls, s.mean_ms, s.p99_ms);
        }
        if let Some(wall) = self.wall_s {
            let _ = writeln!(md, "\nWall time {wall:.1} s.");
        }
    }

    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        let mut md = String::from("# flow evaluation\n");
        self.trajectory_markdown(&mut md);
        if !self.filters.is_empty() {
            let c = &self.classes;
            let _ = write!(
                md,
                "\n## Density filter\n\nSynchronised: |skew| ≤ {:.2} frame; desynchronised: |skew| > {:.2} frame \
                 ({:.1} ms at {:.1} ms per frame). Precision and recall treat dropping as predicting \
                 \"desynchronised\".\n\n\
                 | run | frames | dropped | density | density (kept) | synchronised | desynchronised | variation | precision | recall |\n\
                 |---|---|---|---|---|---|---|---|---|---|\n",
                c.synced_frames,
                c.desynced_frames,
                c.desynced_frames * c.frame_ms,
                c.frame_ms
            );
            for (name, f) in &self.filters {
                let variation = f.density_synced.zip(f.density_desynced).map(|(s, d)| 100.0 * s / d);
                let class = f.classification.as_ref();
                let _ = writeln!(
                    md,
                    "| {name} | {} | {} ({:.1}%) | {} | {} | {} (n={}) | {} (n={}) | {} | {} | {} |",
                    f.frames,
                    f.dropped,
                    100.0 * f.dropped as f64 / f.frames.max(1) as f64,
                    percent(f.density),
                    percent(f.density_kept),
                    percent(f.density_synced),
                    f.synced_frames,
                    percent(f.density_desynced),
                    f.desynced_frames,
                    percent(variation),
                    percent(class.and_then(|c| c.precision).map(|p| 100.0 * p)),
                    percent(class.and_then(|c| c.recall).map(|r| 100.0 * r)),
                );
            }
            for (name, f) in self.filters.iter().filter(|(_, f)| !f.by_skew.is_empty()) {
                let _ = write!(
                    md,
                    "\n{name}, by |skew|:\n\n| skew, frames | frames | density | dropped |\n|---|---|---|---|\n"
                );
                for bin in &f.by_skew {
                    let _ = writeln!(
                        md,
                        "| {:.1}–{:.1} | {} | {} | {} |",
                        bin.frames[0],
                        bin.frames[1],
                        bin.count,
                        percent(bin.density),
                        percent(bin.dropped.map(|d| 100.0 * d))
                    );
                }
            }
            md.push_str("\n![density per frame](density.svg)\n");
        }
        self.timing_markdown(&mut md);
        md
    }

    /// Writes report.md, report.json and the plots into `dir`; returns the files written.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::file(dir, format!("cannot create the folder: {e}")))?;
        let mut written = Vec::new();
        let mut put = |name: &str, text: String| -> Result<(), EvalError> {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(|e| EvalError::file(&path, e))?;
            written.push(path);
            Ok(())
        };
        put("report.md", self.markdown())?;
        put("report.json", serde_json::to_string_pretty(self).map_err(|e| EvalError::file(dir, e))? + "\n")?;
        #[cfg(feature = "plots")]
        self.plot(dir, &mut written)?;
        Ok(written)
    }

    /// Draws density.svg and trajectories.svg into `dir`, where there is something to draw.
    #[cfg(feature = "plots")]
    fn plot(&self, dir: &Path, written: &mut Vec<PathBuf>) -> Result<(), EvalError> {
        if !self.inputs.verdicts.is_empty() {
            let path = dir.join("density.svg");
            super::plot::density(&path, &self.inputs.verdicts, &self.classes)?;
            written.push(path);
        }
        if !self.trajectories.is_empty() {
            let path = dir.join("trajectories.svg");
            let truth = self.inputs.truth.as_deref();
            super::plot::trajectories(&path, truth, &self.inputs.estimates, self.inputs.anchor)?;
            written.push(path);
        }
        Ok(())
    }
}
