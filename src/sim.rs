//! `flow sim`: renders a scenario into an MCAP recording, with ground truth.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use flow_engine::operator::config_of;
use flow_engine::{GraphBuilder, Registry, RunOptions, compile};
use flow_operators::mcap::record::McapRecord;
use flow_operators::sim::SimRig;
use flow_operators::sim::scenario::SkewMode;
use flow_operators::view::encode::ImageEncoding;

/// Options of `flow sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// A built-in scenario (parking-loop, open-field, car-loop, calibration) or a scenario file.
    scenario: String,
    /// The recording to write.
    #[arg(short, long, value_name = "FILE.mcap")]
    output: PathBuf,
    /// Seconds to simulate (default: the scenario's, or one lap).
    #[arg(long)]
    seconds: Option<f64>,
    /// Image width, px.
    #[arg(long)]
    width: Option<u32>,
    /// Image height, px.
    #[arg(long)]
    height: Option<u32>,
    /// Seed (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Camera synchronisation: software (skewed) or hardware (none).
    #[arg(long, value_parser = ["software", "hardware"])]
    sync: Option<String>,
    /// Largest software-sync skew, ms.
    #[arg(long)]
    max_skew_ms: Option<f64>,
    /// Smallest software-sync skew, ms: negative for right images taken before the left ones
    /// (nearest-frame pairing gives minus to plus half a frame).
    #[arg(long, allow_negative_numbers = true)]
    min_skew_ms: Option<f64>,
    /// Error of each reported skew, uniform within ± this, ms (the images keep the true skew).
    #[arg(long)]
    skew_jitter_ms: Option<f64>,
    /// Constant error of every reported skew, ms.
    #[arg(long, allow_negative_numbers = true)]
    skew_bias_ms: Option<f64>,
    /// Store images as png (lossless, smaller) or raw.
    #[arg(long, default_value = "png", value_parser = ["png", "raw"])]
    images: String,
    /// Also write the rig's true calibration here (OpenCV YAML, as `calibrate.stereo` writes), for `rectify`.
    #[arg(long, value_name = "FILE.yaml")]
    calibration: Option<PathBuf>,
    /// No progress bar and no summary table.
    #[arg(long, short)]
    quiet: bool,
}

/// Builds `sim.rig → mcap.record` and runs it.
pub fn sim(registry: &Registry, args: &SimArgs) -> anyhow::Result<ExitCode> {
    let config = SimRig {
        scenario: args.scenario.clone(),
        width: args.width,
        height: args.height,
        duration_s: args.seconds,
        seed: args.seed,
        skew: args.sync.as_deref().map(|s| if s == "hardware" { SkewMode::Hardware } else { SkewMode::Software }),
        max_skew_ms: args.max_skew_ms,
        min_skew_ms: args.min_skew_ms,
        skew_jitter_ms: args.skew_jitter_ms,
        skew_bias_ms: args.skew_bias_ms,
    };
    let (scenario, truth) = flow_operators::sim::rig_truth(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(path) = &args.calibration {
        write_calibration(&truth, &scenario, path)?;
    }
    let images = if args.images == "raw" { ImageEncoding::Raw } else { ImageEncoding::Png };
    let output = std::path::absolute(&args.output).with_context(|| format!("resolving {}", args.output.display()))?;
    let path = toml::Table::from_iter([("path".to_string(), output.display().to_string().into())]);
    let record = McapRecord { images, rig: truth.metadata(&scenario), ..config_of::<McapRecord>(&path)? };
    let mut graph = GraphBuilder::new(format!("sim {}", args.scenario));
    graph.node("sim", &config)?.node("record", &record)?;
    for port in
        ["stereo", "truth", "orientation", "acceleration", "gps", "true_orientation", "true_acceleration", "true_gps"]
    {
        graph.edge(&format!("sim.{port}"), "record", port);
    }
    let spec = graph.spec("<flow sim>")?;
    let plan = compile(spec, registry).map_err(anyhow::Error::new)?;
    let how = super::run::How::new(RunOptions::default(), args.quiet);
    let code = super::run::execute(&plan, &how)?;
    if !args.quiet {
        note!("wrote {} ({}, {} s)", args.output.display(), scenario.scenario.name, scenario.scenario.duration_s);
    }
    Ok(code)
}

/// Writes the rig's true calibration, as `calibrate.stereo` would.
#[cfg(feature = "opencv")]
fn write_calibration(
    truth: &flow_operators::sim::RigTruth,
    scenario: &flow_operators::sim::scenario::Scenario,
    path: &std::path::Path,
) -> anyhow::Result<()> {
    let calibration = truth.calibration(scenario).context("rectifying the true rig")?;
    Ok(calibration.write(path, &[("baseline", scenario.rig.baseline_m)])?)
}

#[cfg(not(feature = "opencv"))]
fn write_calibration(
    _: &flow_operators::sim::RigTruth,
    _: &flow_operators::sim::scenario::Scenario,
    _: &std::path::Path,
) -> anyhow::Result<()> {
    anyhow::bail!("--calibration needs OpenCV: this flow was built without the `opencv` feature")
}
