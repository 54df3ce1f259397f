//! `flow`: check, draw, describe and run dataflow graphs declared in TOML.

/// `print!` that never panics: a closed stdout (`flow list | head`) loses
/// the rest of the text, not the command's work.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stdout(), $($arg)*);
    }};
}

/// `eprintln!` that never panics: a closed stderr (`flow run ... 2>&1 | head`)
/// loses the message, not the run's results.
macro_rules! note {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

mod describe;
mod eval;
mod phone_replay;
mod run;
mod signals;
mod sim;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use flow_engine::{Diagnostics, GraphSpec, LoadError, Plan, Registry, StartError, compile};

/// Run stereo visual-odometry dataflow graphs declared in TOML.
#[derive(Debug, Parser)]
#[command(name = "flow", version, about)]
struct Cli {
    /// Load operators from this plugin library (repeatable); graphs may also
    /// name theirs in `[plugins] paths = [...]`.
    #[arg(long = "plugin", value_name = "PATH", global = true)]
    plugins: Vec<PathBuf>,
    /// Colour in log lines: `auto` (only on a terminal, and not under NO_COLOR), `always` or `never`.
    #[arg(long, value_enum, default_value_t = Color::Auto, global = true)]
    color: Color,
    #[command(subcommand)]
    command: Command,
}

/// When log lines are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Color {
    /// On a terminal, unless NO_COLOR is set.
    Auto,
    /// Always (e.g. through a pager that shows colour).
    Always,
    /// Never.
    Never,
}

impl Color {
    fn enabled(self) -> bool {
        match self {
            Color::Auto => std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none(),
            Color::Always => true,
            Color::Never => false,
        }
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a graph until its sources end (or Ctrl-C), then print its metrics.
    Run(run::RunArgs),
    /// Simulate a scenario (stereo rig and phone, with ground truth) into an MCAP recording.
    Sim(sim::SimArgs),
    /// Evaluate a run: the density filter against the true skew (and trajectories), as Markdown, JSON and SVG.
    Eval(eval::EvalArgs),
    /// Play a recording's phone samples into a `phone.tcp` server, as a phone would.
    PhoneReplay(phone_replay::PhoneReplayArgs),
    /// Validate a graph without running it; reports every problem at once.
    Check {
        /// The graph file.
        graph: PathBuf,
    },
    /// Print a graph as Graphviz DOT (pipe into `dot -Tsvg`).
    Graph {
        /// The graph file.
        graph: PathBuf,
    },
    /// List every operator with its ports and parameters.
    List {
        /// Print the Markdown reference (as in docs/operators.md).
        #[arg(long)]
        markdown: bool,
    },
    /// Show one operator's ports and parameters.
    Inspect {
        /// The operator's name, e.g. `passthrough`.
        op: String,
    },
    /// Summarise an MCAP file: topics, schemas, message counts, rates, duration, chunk compression, damage.
    McapInfo {
        /// The MCAP file, or a rosbag2 directory (each split is summarised).
        file: PathBuf,
        /// Exit with status 1 unless the file is whole: every chunk and the
        /// data section match their CRCs, nothing is unreadable, the footer is there.
        #[arg(long)]
        check: bool,
        /// Do not verify CRCs (faster on large files; damage inside chunks then goes unseen).
        #[arg(long, conflicts_with = "check")]
        no_crc: bool,
    },
    /// List the V4L2 cameras with their stable names, formats, frame rates and controls.
    Devices,
}

/// Warnings and errors, except the Foxglove server's one error per queued
/// message when a viewer goes away mid-send (the view reports its own
/// summary).
/// Zenoh's routing and connection loop warn about settings flow makes on
/// purpose (gossip and scouting off) and at every retry of a connection a
/// subscriber keeps retrying; `zenoh.subscribe` says once that it waits instead.
const DEFAULT_LOG: &str = "warn,foxglove::websocket::connected_client::poller=off,\
                           zenoh::net::routing::hat=error,zenoh::net::runtime::orchestrator=error";

/// The defaults with `FLOW_LOG`'s directives after them (so `FLOW_LOG=info`
/// raises the level and keeps the exceptions; a directive for the same
/// target overrides one); the defaults alone if `FLOW_LOG` does not parse.
fn log_filter() -> tracing_subscriber::EnvFilter {
    let default = || tracing_subscriber::EnvFilter::new(DEFAULT_LOG);
    match std::env::var("FLOW_LOG") {
        Ok(extra) => {
            tracing_subscriber::EnvFilter::try_new(format!("{DEFAULT_LOG},{extra}")).unwrap_or_else(|_| default())
        }
        Err(_) => default(),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(log_filter())
        .with_writer(std::io::stderr)
        .with_ansi(cli.color.enabled())
        // A closed stderr (`flow run ... 2>&1 | head`) loses the log, not the run: the
        // subscriber's report of a failed write would itself panic on it.
        .log_internal_errors(false)
        .init();
    match dispatch(cli) {
        Ok(code) => code,
        Err(err) => {
            // Diagnostics render themselves, positions and all.
            let diagnostics = err.downcast_ref::<Diagnostics>().or_else(|| match err.downcast_ref::<StartError>() {
                Some(StartError::Invalid(diagnostics)) => Some(diagnostics),
                _ => None,
            });
            match diagnostics {
                Some(diagnostics) => note!("{diagnostics}"),
                None => note!("error: {err:#}"),
            }
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> anyhow::Result<ExitCode> {
    let mut registry = flow_operators::builtin_registry();
    for path in &cli.plugins {
        flow_engine::plugin::load_into(&mut registry, path).map_err(|e| anyhow::anyhow!(e))?;
    }
    match cli.command {
        Command::Run(args) => run::run(&registry, &args),
        Command::Sim(args) => sim::sim(&registry, &args),
        Command::Eval(args) => eval::eval(&args),
        Command::PhoneReplay(args) => phone_replay::phone_replay(&registry, &args),
        Command::Check { graph } => {
            let plan = load_plan(&graph, &registry)?;
            plan.check_context()?;
            out!("{}: ok ({} nodes, {} edges)\n", graph.display(), plan.nodes.len(), plan.edges.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Graph { graph } => {
            out!("{}", flow_engine::dot::to_dot(&load_plan(&graph, &registry)?));
            Ok(ExitCode::SUCCESS)
        }
        Command::List { markdown } => {
            out!("{}", if markdown { describe::markdown(&registry) } else { describe::text(&registry) });
            Ok(ExitCode::SUCCESS)
        }
        Command::McapInfo { file, check, no_crc } => {
            let options = flow_operators::mcap::read::ReadOptions { verify_crcs: !no_crc, ..Default::default() };
            // A bag directory: each of its splits, in order.
            let mut intact = true;
            for part in flow_operators::mcap::bag::files(&file)? {
                let info = flow_operators::mcap::info::info(&part, options)?;
                out!("{}", info.render(&part));
                if check && !info.is_intact() {
                    note!("{}: damaged or incomplete (see above)", part.display());
                    intact = false;
                }
            }
            Ok(if intact { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        #[cfg(feature = "v4l")]
        Command::Devices => {
            out!("{}", flow_operators::capture::v4l2::describe_devices());
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(not(feature = "v4l"))]
        Command::Devices => bail!("this flow was built without the `v4l` feature: rebuild with default features"),
        Command::Inspect { op } => match registry.get(&op) {
            Some(descriptor) => {
                out!("{}", describe::operator_text(descriptor));
                Ok(ExitCode::SUCCESS)
            }
            None => match registry.nearest(&op) {
                Some(near) => bail!("unknown operator `{op}`: did you mean `{near}`? `flow list` shows every operator"),
                None => bail!("unknown operator `{op}`: `flow list` shows every operator"),
            },
        },
    }
}

/// Reads and parses a graph file, loads the plugins it names, and checks it
/// against the operators.
fn load_plan(path: &Path, registry: &Registry) -> anyhow::Result<Plan> {
    let mut spec = GraphSpec::load(path).map_err(|err| match err {
        LoadError::Invalid(diagnostics) => anyhow::Error::new(diagnostics),
        read => anyhow::Error::new(read),
    })?;
    let mut registry = registry.clone();
    let plugin_problems = flow_engine::plugin::load_for_graph(&spec, &mut registry);
    spec.problems.extend(plugin_problems);
    compile(spec, &registry).map_err(anyhow::Error::new).with_context(|| format!("checking {}", path.display()))
}
