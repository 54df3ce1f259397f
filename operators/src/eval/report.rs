//! A run's evaluation as Markdown, JSON and SVG plots in one folder.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::EvalError;
use super::filter::{FilterReport, SkewClasses, Verdict};

/// Everything `flow eval` found, ready to render.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Skew classes the filter was judged by.
    pub classes: SkewClasses,
    /// The density filter, per named run.
    pub filters: Vec<(String, FilterReport)>,
    #[serde(skip)]
    verdicts: Vec<(String, Vec<Verdict>)>,
}

fn percent(value: Option<f64>) -> String {
    value.map(|v| format!("{v:.2}%")).unwrap_or_else(|| "–".into())
}

impl Report {
    /// Evaluates the named verdict files.
    pub fn new(verdicts: Vec<(String, Vec<Verdict>)>, classes: SkewClasses) -> Self {
        let filters = verdicts.iter().map(|(name, v)| (name.clone(), FilterReport::new(v, &classes))).collect();
        Self { classes, filters, verdicts }
    }

    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        let mut md = String::from("# flow evaluation\n");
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
        if !self.verdicts.is_empty() {
            let path = dir.join("density.svg");
            super::plot::density(&path, &self.verdicts, &self.classes)?;
            written.push(path);
        }
        Ok(written)
    }
}
