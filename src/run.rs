//! `flow run`: runs a graph with a progress bar, stops cleanly on Ctrl-C and
//! prints what every node and edge did.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use flow_engine::{Registry, RunOptions};
use indicatif::{ProgressBar, ProgressStyle};

/// How long nothing may move, by default, before `flow run` says what the graph waits for.
pub const STALL_S: u64 = 30;
/// How long, by default, a stop may drain queued messages before they are discarded.
pub const DRAIN_S: f64 = 5.0;
/// The most worker threads a run may ask for.
const MAX_WORKERS: usize = 1024;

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
    /// After Ctrl-C, SIGTERM or a failure, let queued messages drain this
    /// long (s); then they are discarded (counted) and the sinks close.
    #[arg(long, default_value_t = DRAIN_S, value_name = "SECONDS")]
    drain_s: f64,
}

/// Runs the graph; the exit code says how it ended.
pub fn run(registry: &Registry, args: &RunArgs) -> anyhow::Result<ExitCode> {
    let speed = if args.realtime { Some(1.0) } else { args.speed };
    if let Some(speed) = speed.filter(|s| !(*s > 0.0 && s.is_finite())) {
        bail!("--speed must be a positive number, got {speed}");
    }
    if let Some(workers) = args.workers.filter(|w| !(1..=MAX_WORKERS).contains(w)) {
        bail!("--workers must be between 1 and {MAX_WORKERS}, got {workers}");
    }
    if !(args.drain_s.is_finite() && args.drain_s >= 0.0 && args.drain_s <= 3600.0) {
        bail!("--drain-s must be a number of seconds between 0 and 3600, got {}", args.drain_s);
    }
    let plan = super::load_plan(&args.graph, registry)?;
    let how = How {
        options: RunOptions { speed, workers: args.workers, ..RunOptions::default() },
        quiet: args.quiet,
        metrics: args.metrics.clone(),
        stall: Duration::from_secs(args.stall_s),
        drain: Duration::from_secs_f64(args.drain_s),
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
    /// How long a stop may drain before queued messages are discarded.
    pub drain: Duration,
}

impl How {
    /// The defaults of `flow run` for a command that runs a graph it made itself.
    pub fn new(options: RunOptions, quiet: bool) -> Self {
        Self {
            options,
            quiet,
            metrics: None,
            stall: Duration::from_secs(STALL_S),
            drain: Duration::from_secs_f64(DRAIN_S),
        }
    }
}

/// Runs a checked plan with a progress bar and signal handling, and reports.
pub fn execute(plan: &flow_engine::Plan, how: &How) -> anyhow::Result<ExitCode> {
    let interrupt = crate::signals::install()?;
    let running = flow_engine::start(plan, &how.options)?;
    interrupt.stops(running.stop_token());

    let bar = progress_bar(how.quiet, running.progress().expected);
    let mut stall = StallWatch::new(running.activity());
    let mut drain = Drain::default();
    while !running.is_finished() {
        bar.set_position(running.progress().sent);
        std::thread::sleep(Duration::from_millis(50));
        if stall.nothing_moved_for(running.activity(), how.stall) {
            // Slow operators move nothing for a while too, so this warns and does not stop.
            bar.suspend(|| {
                note!(
                    "warning: no message has moved for {} s. {}. If a merge waits on an input whose producer \
                     holds messages back or drops them (e.g. after filter.density or fusion), give the merge's \
                     other inputs more `capacity` (ARCHITECTURE.md, Scheduling).",
                    how.stall.as_secs(),
                    running.stall_report()
                )
            });
        }
        if running.stop_token().is_stopped() {
            drain.watch(&running, how.drain, &bar);
        }
    }
    bar.finish_and_clear();
    let report = running.wait();

    if let Some(path) = &how.metrics {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing metrics to {}", path.display()))?;
    }
    if !how.quiet {
        out!("{}\n", report.summary_table());
    }
    if let Some(failure) = report.failures.first() {
        bail!("node `{}` ({}) failed: {}", failure.node, failure.op, failure.error);
    }
    let drops = report.total_drops();
    if drops > 0 {
        note!("note: {drops} messages were dropped by queue policies (see the edge table)");
    }
    let discarded = report.total_discarded();
    if discarded > 0 {
        note!(
            "note: the stop's drain ran out of time (--drain-s {:.1}): {discarded} queued messages were discarded, \
             and the sinks closed with what they had",
            how.drain.as_secs_f64()
        );
    }
    if let Some(code) = interrupt.exit_code() {
        return Ok(ExitCode::from(code));
    }
    let empty = empty_sources(plan, &report);
    if !empty.is_empty() {
        note!(
            "warning: {} sent nothing: check paths, topics and devices (`flow mcap-info` lists a recording's \
             topics); if that is expected, set `allow_empty = true` on the node",
            empty.join(", ")
        );
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

/// The sources that ended having sent nothing and whose node does not allow it.
fn empty_sources(plan: &flow_engine::Plan, report: &flow_engine::metrics::RunReport) -> Vec<String> {
    plan.nodes
        .iter()
        .filter(|node| matches!(node.op.kind, flow_engine::NodeKind::Source { .. }) && !node.allow_empty)
        .filter(|node| report.nodes.iter().any(|r| r.name == node.name && r.messages_out == 0))
        .map(|node| format!("source `{}` ({})", node.name, node.op.name))
        .collect()
}

/// Notices when nothing has moved for a while, once per quiet spell.
struct StallWatch {
    activity: u64,
    since: Instant,
    warned: bool,
}

impl StallWatch {
    fn new(activity: u64) -> Self {
        Self { activity, since: Instant::now(), warned: false }
    }

    /// Whether the quiet spell has just reached `limit`.
    fn nothing_moved_for(&mut self, activity: u64, limit: Duration) -> bool {
        if activity != self.activity {
            *self = Self::new(activity);
            return false;
        }
        let reached = !self.warned && self.since.elapsed() > limit;
        self.warned |= reached;
        reached
    }
}

/// The bounded drain after a stop: queued messages may flow to the sinks for
/// a while; then they are discarded and the sinks close with what they have.
#[derive(Default)]
struct Drain {
    since: Option<Instant>,
    aborted: Option<Instant>,
    reported: bool,
}

/// How long nodes may take to finish their current call after the drain was cut short.
const FINISH_GRACE: Duration = Duration::from_secs(10);

impl Drain {
    fn watch(&mut self, running: &flow_engine::Running, limit: Duration, bar: &ProgressBar) {
        let since = *self.since.get_or_insert_with(Instant::now);
        if self.aborted.is_none() && since.elapsed() >= limit {
            running.abort();
            self.aborted = Some(Instant::now());
        }
        if let Some(aborted) = self.aborted
            && aborted.elapsed() > FINISH_GRACE
            && !self.reported
        {
            self.reported = true;
            bar.suspend(|| {
                note!(
                    "warning: still waiting for {} to finish its current call; a second Ctrl-C exits at once \
                     (unfinished outputs stay as `*.partial`)",
                    running.unfinished().join(", ")
                )
            });
        }
    }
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
