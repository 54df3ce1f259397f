//! `flow sim`: renders a scenario into an MCAP recording, with ground truth.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use flow_engine::{GraphSpec, Registry, RunOptions, SourceFile, compile};
use flow_operators::mcap::record::ImageEncoding;
use flow_operators::sim::SimRig;
use flow_operators::sim::scenario::SkewMode;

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
    };
    let (scenario, truth) = flow_operators::sim::rig_truth(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(path) = &args.calibration {
        write_calibration(&truth, &scenario, path)?;
    }
    let images = if args.images == "raw" { ImageEncoding::Raw } else { ImageEncoding::Png };
    let output = std::path::absolute(&args.output).with_context(|| format!("resolving {}", args.output.display()))?;
    let mut sim = toml::Table::try_from(&config)?;
    sim.insert("op".into(), "sim.rig".into());
    let mut record = toml::Table::new();
    record.insert("op".into(), "mcap.record".into());
    record.insert("path".into(), output.display().to_string().into());
    record.insert("images".into(), toml::Value::try_from(images)?);
    record.insert("rig".into(), toml::Value::try_from(truth.metadata(&scenario))?);
    let inputs: toml::Table = [
        ("stereo", "stereo"),
        ("truth", "truth"),
        ("orientation", "orientation"),
        ("acceleration", "acceleration"),
        ("gps", "gps"),
        ("true_orientation", "true_orientation"),
        ("true_acceleration", "true_acceleration"),
        ("true_gps", "true_gps"),
    ]
    .into_iter()
    .map(|(input, output)| (input.to_string(), toml::Value::from(format!("sim.{output}"))))
    .collect();
    record.insert("inputs".into(), inputs.into());
    let mut nodes = toml::Table::new();
    nodes.insert("sim".into(), sim.into());
    nodes.insert("record".into(), record.into());
    let mut graph = toml::Table::new();
    graph.insert(
        "graph".into(),
        toml::Value::Table(
            [("name".to_string(), toml::Value::from(format!("sim {}", args.scenario)))].into_iter().collect(),
        ),
    );
    graph.insert("nodes".into(), nodes.into());
    let text = toml::to_string(&graph)?;
    let spec = GraphSpec::parse(SourceFile { path: "<flow sim>".into(), text }).map_err(anyhow::Error::new)?;
    let plan = compile(spec, registry).map_err(anyhow::Error::new)?;
    let how = super::run::How::new(RunOptions::default(), args.quiet);
    let code = super::run::execute(&plan, &how)?;
    if !args.quiet {
        eprintln!("wrote {} ({}, {} s)", args.output.display(), scenario.scenario.name, scenario.scenario.duration_s);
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
