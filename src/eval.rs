//! `flow eval`: reads what a run wrote and reports on it.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Args;
use flow_operators::eval::filter::{SkewClasses, read_verdicts};
use flow_operators::eval::report::Report;

/// Options of `flow eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A `verdict.write` file, optionally named: `bm=out/bm.csv` (repeatable).
    #[arg(long = "verdicts", value_name = "[NAME=]FILE")]
    verdicts: Vec<String>,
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
    if args.verdicts.is_empty() {
        bail!("nothing to evaluate: pass --verdicts FILE (written by `verdict.write`)");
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
    let classes = SkewClasses {
        desynced_frames: args.desynced_frames,
        synced_frames: args.synced_frames,
        ..SkewClasses::at_fps(args.fps)
    };
    let report = Report::new(verdicts, classes);
    print!("{}", report.markdown());
    if let Some(dir) = &args.output {
        let written = report.write(dir).with_context(|| format!("writing the report into {}", dir.display()))?;
        for path in written {
            eprintln!("wrote {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
