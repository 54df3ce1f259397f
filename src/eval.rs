//! `flow eval`: reads what a run wrote and reports on it.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Args;
use flow_operators::eval::filter::{SkewClasses, read_verdicts};
use flow_operators::eval::report::{Inputs, Report};
use flow_operators::eval::trajectory::{self, Anchor};

/// Options of `flow eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A `verdict.write` file, optionally named: `bm=out/bm.csv` (repeatable).
    #[arg(long = "verdicts", value_name = "[NAME=]FILE")]
    verdicts: Vec<String>,
    /// Ground-truth trajectory (TUM, KITTI or CSV).
    #[arg(long, value_name = "FILE")]
    truth: Option<PathBuf>,
    /// An estimated trajectory, optionally named: `vo=out/vo.tum` (repeatable).
    #[arg(long = "estimate", value_name = "[NAME=]FILE")]
    estimates: Vec<String>,
    /// A `flow run --metrics` file: per-stage timing joins the report.
    #[arg(long, value_name = "FILE")]
    metrics: Option<PathBuf>,
    /// A straight stretch, `START_S:END_S`, for the NRMSE against a line.
    #[arg(long, value_name = "START:END")]
    straight: Option<String>,
    /// How estimates are laid onto the truth: `pose` (both from their first pose: raw VO),
    /// `position` (first positions made to coincide), `none` (already in the truth's frame).
    #[arg(long, default_value = "pose", value_parser = ["pose", "position", "none"])]
    anchor: String,
    /// Evaluate from this time on, s: every trajectory's earlier poses are left out, so the
    /// estimates are laid onto the truth there (e.g. past a stretch where the truth is unreliable).
    #[arg(long, value_name = "SECONDS")]
    from: Option<f64>,
    /// RPE stretch, m.
    #[arg(long, default_value_t = 10.0)]
    rpe_m: f64,
    /// Camera frame rate, for skews in frame periods.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Skew above this many frames counts as desynchronised.
    #[arg(long, default_value_t = 1.0 / 3.0)]
    desynced_frames: f64,
    /// Skew at most this many frames counts as synchronised.
    #[arg(long, default_value_t = 0.1)]
    synced_frames: f64,
    /// Folder for report.md, report.json and the SVG plots.
    #[arg(short, long, value_name = "DIR")]
    output: Option<PathBuf>,
}

/// A `NAME=FILE` argument, or a bare file named after its stem.
fn named(arg: &str) -> (String, PathBuf) {
    match arg.split_once('=') {
        Some((name, file)) => (name.to_string(), PathBuf::from(file)),
        None => {
            let path = PathBuf::from(arg);
            let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| arg.into());
            (name, path)
        }
    }
}

/// Runs `flow eval`.
pub fn eval(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    if args.verdicts.is_empty() && args.estimates.is_empty() && args.truth.is_none() {
        bail!("nothing to evaluate: pass --estimate FILE (and --truth FILE), or --verdicts FILE");
    }
    if args.fps.is_nan() || args.fps <= 0.0 {
        bail!("--fps must be positive, got {}", args.fps);
    }
    let verdicts = args
        .verdicts
        .iter()
        .map(|arg| {
            let (name, path) = named(arg);
            Ok((name, read_verdicts(&path)?))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let from = args.from.unwrap_or(f64::NEG_INFINITY);
    let read = |path: &std::path::Path| -> anyhow::Result<Vec<trajectory::Stamped>> {
        let mut poses = trajectory::read(path)?;
        let last = poses.last().map(|p| p.stamp_s);
        poses.retain(|p| p.stamp_s >= from);
        if let (true, Some(last)) = (poses.is_empty(), last) {
            bail!("--from {from} s leaves no pose of {} (its last is at {last:.3} s)", path.display());
        }
        Ok(poses)
    };
    let estimates = args
        .estimates
        .iter()
        .map(|arg| {
            let (name, path) = named(arg);
            Ok((name, read(&path)?))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let truth = args.truth.as_deref().map(read).transpose()?;
    let metrics = args
        .metrics
        .as_ref()
        .map(|path| -> anyhow::Result<serde_json::Value> {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not a `flow run --metrics` file", path.display()))
        })
        .transpose()?;
    let straight = args
        .straight
        .as_deref()
        .map(|s| -> anyhow::Result<(f64, f64)> {
            let (a, b) = s.split_once(':').context("--straight takes START_S:END_S")?;
            Ok((a.trim().parse().context("--straight START_S")?, b.trim().parse().context("--straight END_S")?))
        })
        .transpose()?;
    let anchor = match args.anchor.as_str() {
        "position" => Anchor::Position,
        "none" => Anchor::None,
        _ => Anchor::Pose,
    };
    let inputs = Inputs { verdicts, truth, estimates, metrics, straight, rpe_delta_m: args.rpe_m, anchor };
    let classes = SkewClasses {
        desynced_frames: args.desynced_frames,
        synced_frames: args.synced_frames,
        ..SkewClasses::at_fps(args.fps)
    };
    let report = Report::new(inputs, classes);
    out!("{}", report.markdown());
    if let Some(dir) = &args.output {
        let written = report.write(dir).with_context(|| format!("writing the report into {}", dir.display()))?;
        for path in written {
            note!("wrote {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
