//! `flow run`: runs a graph with a progress bar, stops cleanly on Ctrl-C and
//! prints what every node and edge did.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use flow_engine::{Registry, RunOptions};
use indicatif::{ProgressBar, ProgressStyle};

/// Exit code after an interrupted run, as shells expect for SIGINT.
const INTERRUPTED: u8 = 130;
/// How long nothing may move, by default, before `flow run` says what the graph waits for.
pub const STALL_S: u64 = 30;

/// Options of `flow run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The graph file.
    graph: PathBuf,
    /// Pace replayed sources by their timestamps, in real time.
    #[arg(long, conflicts_with = "speed")]
    realtime: bool,
    /// Pace replayed sources at this multiple of real time.
    #[arg(long, value_name = "X")]
    speed: Option<f64>,
    /// Worker threads for transforms and sinks (default: one per core).
    #[arg(long, value_name = "N")]
    workers: Option<usize>,
    /// Write the run's metrics as JSON to this file.
    #[arg(long, value_name = "FILE")]
    metrics: Option<PathBuf>,
    /// No progress bar and no summary table.
    #[arg(long, short)]
    quiet: bool,
    /// When nothing has moved for this long, say what the graph waits for (s).
    #[arg(long, default_value_t = STALL_S, value_name = "SECONDS")]
    stall_s: u64,
}

/// Runs the graph; the exit code says how it ended.
pub fn run(registry: &Registry, args: &RunArgs) -> anyhow::Result<ExitCode> {
    let speed = if args.realtime { Some(1.0) } else { args.speed };
    if let Some(speed) = speed.filter(|s| !(*s > 0.0 && s.is_finite())) {
        bail!("--speed must be a positive number, got {speed}");
    }
    let plan = super::load_plan(&args.graph, registry)?;
    let how = How {
        options: RunOptions { speed, workers: args.workers },
        quiet: args.quiet,
        metrics: args.metrics.clone(),
        stall: Duration::from_secs(args.stall_s),
    };
    execute(&plan, &how)
}

/// How to run a plan and what to show.
pub struct How {
    /// Pacing and workers.
    pub options: RunOptions,
    /// No progress bar, no table.
    pub quiet: bool,
    /// How long nothing may move before the run says what it waits for.
    pub stall: Duration,
    /// Where to write the metrics JSON.
    pub metrics: Option<PathBuf>,
}

/// Runs a checked plan with a progress bar and Ctrl-C handling, and reports.
pub fn execute(plan: &flow_engine::Plan, how: &How) -> anyhow::Result<ExitCode> {
    let running = flow_engine::start(plan, &how.options)?;

    static INTERRUPTS: AtomicBool = AtomicBool::new(false);
    let stop = running.stop_token();
    ctrlc::set_handler(move || {
        if INTERRUPTS.swap(true, Ordering::SeqCst) {
            eprintln!("\ninterrupted twice: exiting without draining");
            #[allow(clippy::disallowed_methods)] // the user asked twice not to wait
            std::process::exit(INTERRUPTED.into());
        }
        eprintln!("\nstopping: draining queues and closing sinks (Ctrl-C again to exit at once)");
        stop.stop();
    })
    .context("installing the Ctrl-C handler")?;

    let bar = progress_bar(how.quiet, running.progress().expected);
    let (mut activity, mut since, mut warned) = (running.activity(), std::time::Instant::now(), false);
    while !running.is_finished() {
        bar.set_position(running.progress().sent);
        std::thread::sleep(Duration::from_millis(50));
        let now = running.activity();
        if now != activity {
            (activity, since, warned) = (now, std::time::Instant::now(), false);
        } else if !warned && since.elapsed() > how.stall {
            // Slow operators move nothing for a while too, so this warns and does not stop.
            warned = true;
            bar.suspend(|| {
                eprintln!(
                    "warning: no message has moved for {} s. {}. If a merge waits on an input whose producer \
                     holds messages back or drops them (e.g. after filter.density or fusion), give the merge's \
                     other inputs more `capacity` (ARCHITECTURE.md, Scheduling).",
                    how.stall.as_secs(),
                    running.stall_report()
                )
            });
        }
    }
    bar.finish_and_clear();
    let report = running.wait();

    if let Some(path) = &how.metrics {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing metrics to {}", path.display()))?;
    }
    if !how.quiet {
        println!("{}", report.summary_table());
    }
    if let Some(failure) = report.failures.first() {
        bail!("node `{}` ({}) failed: {}", failure.node, failure.op, failure.error);
    }
    let drops = report.total_drops();
    if drops > 0 {
        eprintln!("note: {drops} messages were dropped by queue policies (see the edge table)");
    }
    Ok(if INTERRUPTS.load(Ordering::SeqCst) { ExitCode::from(INTERRUPTED) } else { ExitCode::SUCCESS })
}

fn progress_bar(quiet: bool, expected: Option<u64>) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    match expected {
        Some(total) => ProgressBar::new(total).with_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} messages, ETA {eta}")
                .expect("valid template"),
        ),
        None => ProgressBar::new_spinner().with_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {pos} messages").expect("valid template"),
        ),
    }
}
