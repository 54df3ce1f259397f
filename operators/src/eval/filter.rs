//! The density filter as a classifier of desynchronised frames, and the
//! density of synchronised and desynchronised pairs (the dissertation's Table 4.1).

use std::path::Path;

use serde::Serialize;

use super::{EvalError, mean};

/// The columns `verdict.write` writes.
pub const CSV_HEADER: &str = "stamp_s,frame_seq,density,kept,skew_ms";

/// One frame's verdict, as read back from a `verdict.write` file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Verdict {
    /// Capture time, s.
    pub stamp_s: f64,
    /// Frame sequence number.
    pub frame_seq: u64,
    /// Disparity density, percent.
    pub density: f64,
    /// Whether the filter kept the frame.
    pub kept: bool,
    /// Right minus left capture time, ms, where known.
    pub skew_ms: Option<f64>,
}

/// Reads a `verdict.write` CSV file.
pub fn read_verdicts(path: &Path) -> Result<Vec<Verdict>, EvalError> {
    let text = flow_engine::files::read_text(path, flow_engine::files::MAX_TEXT_BYTES << 4)
        .map_err(|e| EvalError::file(path, e))?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, header)) if header.trim() == CSV_HEADER => {}
        _ => {
            return Err(EvalError::line(
                path,
                1,
                format!("expected the header `{CSV_HEADER}` (a `verdict.write` file)"),
            ));
        }
    }
    lines
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let bad = |what: &str| EvalError::line(path, i + 1, format!("{what} in `{line}`"));
            if fields.len() != 5 {
                return Err(bad(&format!("{} fields, expected 5 ({CSV_HEADER})", fields.len())));
            }
            let number =
                |k: usize, name: &str| fields[k].parse::<f64>().map_err(|_| bad(&format!("`{name}` is not a number")));
            Ok(Verdict {
                stamp_s: number(0, "stamp_s")?,
                frame_seq: fields[1].parse().map_err(|_| bad("`frame_seq` is not a whole number"))?,
                density: number(2, "density")?,
                kept: match fields[3] {
                    "1" | "true" => true,
                    "0" | "false" => false,
                    _ => return Err(bad("`kept` is neither 0 nor 1")),
                },
                skew_ms: if fields[4].is_empty() { None } else { Some(number(4, "skew_ms")?) },
            })
        })
        .collect()
}

/// What counts as synchronised and desynchronised, in frame periods.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SkewClasses {
    /// Frame period, ms.
    pub frame_ms: f64,
    /// |skew| at most this many frames: synchronised.
    pub synced_frames: f64,
    /// |skew| above this many frames: desynchronised (what the filter should drop).
    pub desynced_frames: f64,
}

impl SkewClasses {
    /// The dissertation's 30 fps, synchronised within a tenth of a frame, desynchronised beyond a third.
    pub fn at_fps(fps: f64) -> Self {
        Self { frame_ms: 1000.0 / fps, synced_frames: 0.1, desynced_frames: 1.0 / 3.0 }
    }

    fn is_desynced(&self, skew_ms: f64) -> bool {
        skew_ms.abs() > self.desynced_frames * self.frame_ms
    }

    fn is_synced(&self, skew_ms: f64) -> bool {
        skew_ms.abs() <= self.synced_frames * self.frame_ms
    }
}

/// How well dropping frames matches "skew above a third of a frame".
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Classification {
    /// Desynchronised and dropped.
    pub true_positives: usize,
    /// Synchronised enough but dropped.
    pub false_positives: usize,
    /// Desynchronised but kept.
    pub false_negatives: usize,
    /// Synchronised enough and kept.
    pub true_negatives: usize,
    /// Of the dropped frames, the share that was desynchronised.
    pub precision: Option<f64>,
    /// Of the desynchronised frames, the share that was dropped.
    pub recall: Option<f64>,
}

/// Densities and the filter's decisions over one run.
#[derive(Debug, Clone, Serialize)]
pub struct FilterReport {
    /// Frames judged.
    pub frames: usize,
    /// Frames dropped.
    pub dropped: usize,
    /// Mean density of all frames, percent.
    pub density: Option<f64>,
    /// Mean density of the kept frames.
    pub density_kept: Option<f64>,
    /// Mean density of synchronised frames (needs skews).
    pub density_synced: Option<f64>,
    /// Mean density of desynchronised frames (needs skews).
    pub density_desynced: Option<f64>,
    /// Synchronised and desynchronised frames counted.
    pub synced_frames: usize,
    /// See `synced_frames`.
    pub desynced_frames: usize,
    /// The filter as a classifier of desynchronised frames (needs skews).
    pub classification: Option<Classification>,
    /// Density and share dropped by |skew| in fifths of a frame (needs skews).
    pub by_skew: Vec<SkewBin>,
}

/// The frames whose |skew| falls in one bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SkewBin {
    /// Lower and upper |skew| bounds, frames.
    pub frames: [f64; 2],
    /// Frames in the bin.
    pub count: usize,
    /// Their mean density, percent.
    pub density: Option<f64>,
    /// The share the filter dropped.
    pub dropped: Option<f64>,
}

impl FilterReport {
    /// Evaluates a run's verdicts.
    pub fn new(verdicts: &[Verdict], classes: &SkewClasses) -> Self {
        let skewed: Vec<(f64, &Verdict)> = verdicts.iter().filter_map(|v| v.skew_ms.map(|s| (s, v))).collect();
        let synced: Vec<f64> = skewed.iter().filter(|(s, _)| classes.is_synced(*s)).map(|(_, v)| v.density).collect();
        let desynced: Vec<f64> =
            skewed.iter().filter(|(s, _)| classes.is_desynced(*s)).map(|(_, v)| v.density).collect();
        let count = |desynced: bool, dropped: bool| {
            skewed.iter().filter(|(s, v)| classes.is_desynced(*s) == desynced && v.kept != dropped).count()
        };
        let classification = (!skewed.is_empty()).then(|| {
            let (tp, fp, fn_, tn) = (count(true, true), count(false, true), count(true, false), count(false, false));
            let ratio = |a: usize, b: usize| (a + b > 0).then(|| a as f64 / (a + b) as f64);
            Classification {
                true_positives: tp,
                false_positives: fp,
                false_negatives: fn_,
                true_negatives: tn,
                precision: ratio(tp, fp),
                recall: ratio(tp, fn_),
            }
        });
        let by_skew = if skewed.is_empty() {
            Vec::new()
        } else {
            (0..5)
                .map(|b| {
                    let (lo, hi) = (b as f64 * 0.2, (b + 1) as f64 * 0.2);
                    let inside: Vec<&Verdict> = skewed
                        .iter()
                        .filter(|(s, _)| {
                            let f = s.abs() / classes.frame_ms;
                            f >= lo && (f < hi || b == 4)
                        })
                        .map(|(_, v)| *v)
                        .collect();
                    SkewBin {
                        frames: [lo, hi],
                        count: inside.len(),
                        density: mean(inside.iter().map(|v| v.density)),
                        dropped: mean(inside.iter().map(|v| if v.kept { 0.0 } else { 1.0 })),
                    }
                })
                .collect()
        };
        Self {
            by_skew,
            frames: verdicts.len(),
            dropped: verdicts.iter().filter(|v| !v.kept).count(),
            density: mean(verdicts.iter().map(|v| v.density)),
            density_kept: mean(verdicts.iter().filter(|v| v.kept).map(|v| v.density)),
            synced_frames: synced.len(),
            desynced_frames: desynced.len(),
            density_synced: mean(synced),
            density_desynced: mean(desynced),
            classification,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn verdict(density: f64, kept: bool, skew_ms: f64) -> Verdict {
        Verdict { stamp_s: 0.0, frame_seq: 0, density, kept, skew_ms: Some(skew_ms) }
    }

    #[test]
    fn counts_the_filter_as_a_classifier() {
        let classes = SkewClasses::at_fps(30.0);
        let verdicts = [
            verdict(60.0, true, 1.0),   // synced, kept: TN
            verdict(62.0, true, -2.0),  // synced, kept: TN
            verdict(15.0, false, 20.0), // desynced, dropped: TP
            verdict(30.0, false, 8.0),  // in between (not desynced), dropped: FP
            verdict(40.0, true, -25.0), // desynced, kept: FN
        ];
        let report = FilterReport::new(&verdicts, &classes);
        let c = report.classification.unwrap();
        assert_eq!((c.true_positives, c.false_positives, c.false_negatives, c.true_negatives), (1, 1, 1, 2));
        assert_eq!((c.precision, c.recall), (Some(0.5), Some(0.5)));
        assert_eq!((report.synced_frames, report.desynced_frames), (2, 2));
        assert_eq!(report.density_synced, Some(61.0));
        assert_eq!(report.density_desynced, Some(27.5));
        assert_eq!((report.frames, report.dropped), (5, 2));
    }

    #[test]
    fn a_bad_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.csv");
        std::fs::write(&path, format!("{CSV_HEADER}\n0.0,0,55.1,1,0.5\n0.033,1,abc,1,\n")).unwrap();
        let error = read_verdicts(&path).unwrap_err().to_string();
        assert!(error.ends_with("v.csv:3: `density` is not a number in `0.033,1,abc,1,`"), "{error}");
    }
}
