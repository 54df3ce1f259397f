//! `flow phone-replay`: plays a recording's phone samples into a `phone.tcp` server.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Args;
use flow_engine::operator::config_of;
use flow_engine::{GraphBuilder, Registry, RunOptions, compile};
use flow_operators::mcap::replay::McapReplay;
use flow_operators::phone::send::PhoneSend;

/// Options of `flow phone-replay`.
#[derive(Debug, Args)]
pub struct PhoneReplayArgs {
    /// A recording with phone samples (flow's MCAP, e.g. from `flow sim`).
    recording: PathBuf,
    /// The server, `HOST:PORT`.
    #[arg(long, default_value = "127.0.0.1:5555")]
    to: String,
    /// Replay at this multiple of real time.
    #[arg(long, default_value_t = 1.0, conflicts_with = "fast")]
    speed: f64,
    /// As fast as the server takes them.
    #[arg(long)]
    fast: bool,
    /// No progress bar and no summary table.
    #[arg(long, short)]
    quiet: bool,
}

/// Builds `mcap.replay → phone.send` and runs it.
pub fn phone_replay(registry: &Registry, args: &PhoneReplayArgs) -> anyhow::Result<ExitCode> {
    if !(args.speed > 0.0 && args.speed.is_finite()) {
        bail!("--speed must be a positive number, got {}", args.speed);
    }
    let recording =
        std::path::absolute(&args.recording).with_context(|| format!("resolving {}", args.recording.display()))?;
    let replay: McapReplay =
        config_of(&toml::Table::from_iter([("path".to_string(), recording.display().to_string().into())]))?;
    let send: PhoneSend = config_of(&toml::Table::from_iter([("to".to_string(), args.to.clone().into())]))?;
    let mut graph = GraphBuilder::new("phone-replay");
    graph.node("replay", &replay)?.node("phone", &send)?;
    for port in ["orientation", "acceleration", "gps"] {
        graph.edge(&format!("replay.{port}"), "phone", port);
    }
    let spec = graph.spec("<flow phone-replay>")?;
    let plan = compile(spec, registry).map_err(anyhow::Error::new)?;
    let speed = (!args.fast).then_some(args.speed);
    let how = super::run::How::new(RunOptions { speed, ..RunOptions::default() }, args.quiet);
    super::run::execute(&plan, &how)
}
