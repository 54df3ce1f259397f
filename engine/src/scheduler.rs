//! Runs a [`Plan`]: sources on threads of their own, transforms and sinks as
//! tasks on a worker pool ([`crate::task`]), a bounded queue per edge, end of
//! stream by closing edges, and a stop that drains rather than aborts.
//!
//! Stopping (Ctrl-C, or a node failing under `on_error = "stop"`) only stops
//! the sources; everything already queued flows on to the sinks, which then
//! finish and close their files.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::diagnostic::Diagnostics;
use crate::live::{LiveMetrics, NodeCounters};
use crate::merge::{Merge, MergeInput, Poll};
use crate::message::{Message, engine_now_ns};
use crate::metrics::{EdgeReport, NodeFailure, NodeMetrics, NodeReport, RunReport};
use crate::node::{NodeError, NodeImpl, OutputPort, Outputs, Source, SourceStatus, StopToken};
use crate::operator::NodeKind;
use crate::pacing::Pacer;
use crate::plan::Plan;
use crate::queue::{Edge, EdgeCounters};
use crate::spec::OnError;
use crate::task::{BUDGET, Pool, RunResult, TaskBody, Timers};

/// How a run is paced and how many threads run its tasks.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// The handle the run's live counters are read through (nodes get it too).
    pub metrics: LiveMetrics,
    /// Replay at this multiple of real time; `None` runs as fast as possible.
    /// Live sources are paced by their devices and ignore it.
    pub speed: Option<f64>,
    /// Worker threads for transforms and sinks; `None`: one per core.
    pub workers: Option<usize>,
}

impl RunOptions {
    /// The worker threads a run of `plan` gets: `workers`, or one per core,
    /// but never more than it has tasks (more would only sleep).
    pub fn worker_threads(&self, plan: &Plan) -> usize {
        let tasks = plan.nodes.iter().filter(|n| !matches!(n.op.kind, NodeKind::Source { .. })).count();
        self.workers.unwrap_or_else(cores).clamp(1, tasks.max(1))
    }

    /// The threads one node may use for parallel work of its own (OpenCV's
    /// loops, a matcher's row bands): the cores per worker, at least one. So
    /// adding a worker takes threads from the nodes instead of adding
    /// threads that compete for the same cores.
    pub fn threads_per_node(&self, plan: &Plan) -> usize {
        (cores() / self.worker_threads(plan)).max(1)
    }
}

/// The machine's cores (2 when it cannot say).
fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// How far the sources have got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Messages the sources have sent.
    pub sent: u64,
    /// How many they will send in all, when every source knows.
    pub expected: Option<u64>,
}

/// What one node hands back when it ends.
struct NodeOutcome {
    metrics: NodeMetrics,
    failure: Option<String>,
}

type OutcomeSlot = Arc<Mutex<Option<NodeOutcome>>>;

/// A graph that is running.
pub struct Running {
    threads: Vec<JoinHandle<()>>,
    outcomes: Vec<OutcomeSlot>,
    stop: StopToken,
    sent: Vec<Arc<AtomicU64>>,
    expected: Option<u64>,
    started: Instant,
    graph: String,
    node_names: Vec<(String, String)>,
    edge_reports: Vec<EdgeReport>,
    /// The queues themselves, by edge id, for [`Running::activity`] and [`Running::stall_report`].
    queues: Vec<Arc<Edge>>,
}

/// Why a run could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// A node could not be built: its parameters or what they refer to.
    #[error(transparent)]
    Invalid(#[from] Diagnostics),
    /// The system refused a thread.
    #[error(
        "cannot start a thread for {what}: {error} (the system's thread or memory limit; fewer sources or `--workers` may help)"
    )]
    Thread {
        /// What the thread was for.
        what: String,
        /// The system's error.
        error: std::io::Error,
    },
}

/// Builds every node of `plan` and starts them.
pub fn start(plan: &Plan, options: &RunOptions) -> Result<Running, StartError> {
    let stop = StopToken::default();
    let built = plan.build_nodes(&stop, &options.metrics, options.threads_per_node(plan))?;
    stop.mark_started();
    let watermarks: Vec<Arc<AtomicI64>> = plan.nodes.iter().map(|_| Arc::new(AtomicI64::new(i64::MIN))).collect();

    // Every node but the sources is a task.
    let workers = options.worker_threads(plan);
    let mut task_of = Vec::new();
    let mut tasks = 0;
    for node in &built {
        task_of.push((!matches!(node, NodeImpl::Source(_))).then(|| {
            tasks += 1;
            tasks - 1
        }));
    }
    let pool = Pool::new(tasks, workers);

    let mut outputs: Vec<Vec<OutputPort>> = plan
        .nodes
        .iter()
        .map(|n| {
            n.op.outputs
                .iter()
                .zip(&n.output_types)
                .map(|(spec, ty)| OutputPort { name: spec.name.to_string(), ty: *ty, edges: Vec::new(), next_seq: 0 })
                .collect()
        })
        .collect();
    let mut inputs: Vec<Vec<MergeInput>> = plan.nodes.iter().map(|_| Vec::new()).collect();
    let mut queues = Vec::new();
    for (id, e) in plan.edges.iter().enumerate() {
        let consumer = pool.waker(task_of[e.to.0].expect("sources have no inputs"));
        let producer = task_of[e.from.0].map(|task| pool.waker(task));
        let edge = Arc::new(Edge::new(e.capacity, e.policy, consumer, producer));
        outputs[e.from.0][e.from.1].edges.push((id, edge.clone()));
        queues.push(edge.clone());
        let input = MergeInput::new(e.to.1, edge, watermarks[e.from.0].clone(), e.lateness);
        let unordered = plan.nodes[e.to.0].op.inputs[e.to.1].unordered;
        inputs[e.to.0].push(if unordered { input.unordered() } else { input });
    }

    let node_names: Vec<(String, String)> = plan.nodes.iter().map(|n| (n.name.clone(), n.op.name.clone())).collect();
    let names = |(node, port): (usize, usize), outputs: bool| {
        let n = &plan.nodes[node];
        let ports = if outputs { &n.op.outputs } else { &n.op.inputs };
        format!("{}.{}", n.name, ports[port].name)
    };
    let live_edges = plan
        .edges
        .iter()
        .zip(&queues)
        .map(|(e, q)| (names(e.from, true), names(e.to, false), e.capacity, q.clone()))
        .collect();
    let mut counters = options.metrics.register(node_names.clone(), live_edges).into_iter();

    let expected = built
        .iter()
        .filter_map(|n| match n {
            NodeImpl::Source(s) => Some(s.expected_messages()),
            _ => None,
        })
        .sum::<Option<u64>>();
    let mut sent = Vec::new();
    let mut threads = Vec::new();
    let mut outcomes = Vec::new();
    let nodes = built.into_iter().zip(&plan.nodes).zip(outputs).zip(inputs).enumerate();
    for (id, (((node, planned), ports), node_inputs)) in nodes {
        let runner = NodeRunner {
            on_error: planned.on_error,
            stop: stop.clone(),
            metrics: NodeMetrics::default(),
            live: counters.next().expect("one per node"),
            failure: None,
        };
        let slot = OutcomeSlot::default();
        outcomes.push(slot.clone());
        let merge = Merge::new(node_inputs);
        match node {
            NodeImpl::Source(source) => {
                let pacer = options.speed.filter(|_| !planned.live).map(|speed| Pacer::new(speed, stop.clone()));
                let outputs = Outputs::new(ports, watermarks[id].clone(), pacer);
                let counter = Arc::new(AtomicU64::new(0));
                sent.push(counter.clone());
                let spawned = std::thread::Builder::new()
                    .name(format!("flow:{}", planned.name))
                    .spawn(move || runner.run_source(source, outputs, &counter, &slot));
                match spawned {
                    Ok(thread) => threads.push(thread),
                    Err(error) => {
                        abort_started(&stop, &queues, threads);
                        return Err(StartError::Thread { what: format!("source `{}`", planned.name), error });
                    }
                }
            }
            node => {
                let outputs = Outputs::new(ports, watermarks[id].clone(), None);
                let body = NodeTask { runner, node, merge, outputs, slot, waiting_for_room: None };
                pool.set_body(task_of[id].expect("a task"), Box::new(body));
            }
        }
    }
    match pool.spawn_workers(workers) {
        Ok(workers) => threads.extend(workers),
        Err(error) => {
            abort_started(&stop, &queues, threads);
            return Err(StartError::Thread { what: "the workers".into(), error });
        }
    }

    let edge_reports = plan
        .edges
        .iter()
        .map(|e| EdgeReport {
            from: names(e.from, true),
            to: names(e.to, false),
            policy: e.policy,
            capacity: e.capacity,
            counters: EdgeCounters::default(),
        })
        .collect();
    Ok(Running {
        threads,
        outcomes,
        stop,
        sent,
        expected,
        started: Instant::now(),
        graph: plan.spec.settings.name.clone(),
        node_names,
        edge_reports,
        queues,
    })
}

/// Stops what a start that failed half-way had started, and waits for it.
fn abort_started(stop: &StopToken, queues: &[Arc<Edge>], threads: Vec<JoinHandle<()>>) {
    stop.fail();
    queues.iter().for_each(|q| q.discard());
    for thread in threads {
        let _ = thread.join();
    }
}

/// Builds, runs and waits for `plan`.
pub fn run(plan: &Plan, options: &RunOptions) -> Result<RunReport, StartError> {
    Ok(start(plan, options)?.wait())
}

impl Running {
    /// A token that stops the sources when triggered (e.g. from a Ctrl-C handler).
    pub fn stop_token(&self) -> StopToken {
        self.stop.clone()
    }

    /// How far the sources have got.
    pub fn progress(&self) -> Progress {
        Progress { sent: self.sent.iter().map(|c| c.load(Ordering::Relaxed)).sum(), expected: self.expected }
    }

    /// Messages offered to all edges so far: unchanged over a long time, nothing moves.
    pub fn activity(&self) -> u64 {
        self.queues.iter().map(|q| q.counters().offered).sum()
    }

    /// What a graph in which nothing moves is waiting for: the full queues, and the
    /// merges waiting for an input's producer to pass a timestamp.
    pub fn stall_report(&self) -> String {
        let full: Vec<String> = self
            .queues
            .iter()
            .zip(&self.edge_reports)
            .filter(|(q, _)| q.is_full())
            .map(|(_, r)| format!("{} → {} ({} of {})", r.from, r.to, r.capacity, r.capacity))
            .collect();
        let waiting: Vec<String> = self
            .queues
            .iter()
            .zip(&self.edge_reports)
            .filter(|(q, _)| q.waits_for_watermark())
            .map(|(_, r)| format!("{} waits for {} to pass its next timestamp", r.to, r.from))
            .collect();
        let list = |items: &[String]| if items.is_empty() { "none".to_string() } else { items.join("; ") };
        format!("full queues: {}; merges waiting: {}", list(&full), list(&waiting))
    }

    /// Ends the drain after a stop now: every queue drops what it holds
    /// (counted as discarded), every node sees its inputs end, and sinks
    /// finish with what they already have. For a stop that must not wait for
    /// a slow operator or a stalled graph.
    pub fn abort(&self) {
        self.stop.stop();
        self.queues.iter().for_each(|q| q.discard());
    }

    /// The nodes that have not finished yet, by name.
    pub fn unfinished(&self) -> Vec<&str> {
        self.outcomes
            .iter()
            .zip(&self.node_names)
            .filter(|(slot, _)| slot.lock().unwrap_or_else(|p| p.into_inner()).is_none())
            .map(|(_, (name, _))| name.as_str())
            .collect()
    }

    /// Whether every node has finished.
    pub fn is_finished(&self) -> bool {
        self.threads.iter().all(JoinHandle::is_finished)
    }

    /// Waits for every node to finish and reports what they did.
    pub fn wait(self) -> RunReport {
        for thread in self.threads {
            // Operator panics are caught inside; a panicking thread leaves its
            // slot empty and is reported below.
            let _ = thread.join();
        }
        // Read once every node has ended: consumers count what a stop made them discard.
        let mut edges = self.edge_reports;
        for (report, queue) in edges.iter_mut().zip(&self.queues) {
            report.counters = queue.counters();
        }
        let mut nodes = Vec::new();
        let mut failures = Vec::new();
        for (slot, (name, op)) in self.outcomes.iter().zip(&self.node_names) {
            let outcome = slot.lock().unwrap_or_else(|p| p.into_inner()).take().unwrap_or_else(|| NodeOutcome {
                metrics: NodeMetrics::default(),
                failure: Some("the node ended without reporting (an engine bug)".into()),
            });
            if let Some(error) = outcome.failure {
                failures.push(NodeFailure { node: name.clone(), op: op.clone(), error });
            }
            nodes.push(NodeReport::new(name, op, &outcome.metrics));
        }
        RunReport {
            graph: self.graph,
            wall_s: self.started.elapsed().as_secs_f64(),
            stopped_early: self.stop.is_stopped(),
            nodes,
            edges,
            failures,
        }
    }
}

/// Calls into one operator and keeps its metrics and failure.
struct NodeRunner {
    on_error: OnError,
    stop: StopToken,
    metrics: NodeMetrics,
    /// The same, as the live view reads it.
    live: Arc<NodeCounters>,
    failure: Option<String>,
}

impl NodeRunner {
    /// Runs one operator call, timing it (less time a source waited for room)
    /// and turning errors and panics into the node's policy. Returns the
    /// call's value, `Some(None)` for a skipped error, or `None` when the
    /// node must stop.
    fn call<T>(
        &mut self,
        outputs: &mut Outputs,
        f: impl FnOnce(&mut Outputs) -> Result<T, NodeError>,
    ) -> Option<Option<T>> {
        let blocked_before = outputs.blocked_ns;
        let started = quanta::Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| f(outputs)));
        let blocked = outputs.blocked_ns - blocked_before;
        let busy = (started.elapsed().as_nanos() as u64).saturating_sub(blocked);
        self.metrics.processing.record(busy);
        self.live.busy(busy);
        self.live.sent_total(outputs.sent);
        match result {
            Ok(Ok(value)) => Some(Some(value)),
            Ok(Err(err)) if self.on_error == OnError::Skip => {
                self.metrics.errors_skipped += 1;
                self.live.error();
                if self.metrics.errors_skipped <= 3 {
                    tracing::warn!(error = %error_chain(&*err), "skipped an operator error");
                }
                Some(None)
            }
            Ok(Err(err)) => self.fail(error_chain(&*err)),
            Err(panic) => self.fail(format!("the operator panicked: {}", panic_message(&*panic))),
        }
    }

    fn fail<T>(&mut self, error: String) -> Option<T> {
        // The run's report carries the error to whoever prints it, once.
        tracing::debug!(%error, "node failed; stopping the graph");
        // The first error is the cause; later ones (e.g. from closing) follow from it.
        self.failure.get_or_insert(error);
        self.stop.fail();
        None
    }

    fn run_source(mut self, mut source: Box<dyn Source>, mut outputs: Outputs, sent: &AtomicU64, slot: &OutcomeSlot) {
        let stop = self.stop.clone();
        if self.call(&mut outputs, |_| source.start(&stop)).is_some() {
            while !self.stop.is_stopped() {
                let status = self.call(&mut outputs, |out| source.produce(out));
                sent.store(outputs.sent, Ordering::Relaxed);
                match status {
                    None | Some(Some(SourceStatus::End)) => break,
                    Some(Some(SourceStatus::Idle)) => std::thread::sleep(Duration::from_millis(1)),
                    Some(_) => {}
                }
            }
            // Stop even after a failure: the source may hold a device or a file.
            self.call(&mut outputs, |_| source.stop());
        }
        self.metrics.blocked_ns = outputs.blocked_ns;
        self.store(outputs, slot);
    }

    fn store(mut self, mut outputs: Outputs, slot: &OutcomeSlot) {
        self.metrics.messages_out = outputs.sent;
        self.metrics.out_of_order_sends = outputs.out_of_order;
        outputs.close();
        *slot.lock().unwrap_or_else(|p| p.into_inner()) =
            Some(NodeOutcome { metrics: self.metrics, failure: self.failure });
    }
}

/// A transform or a sink, run as a task.
struct NodeTask {
    runner: NodeRunner,
    node: NodeImpl,
    merge: Merge,
    outputs: Outputs,
    slot: OutcomeSlot,
    /// Since when the task has waited for room downstream.
    waiting_for_room: Option<Instant>,
}

impl TaskBody for NodeTask {
    fn run(&mut self, timers: &Timers, task: usize) -> RunResult {
        for _ in 0..BUDGET {
            if !self.outputs.has_room() {
                self.waiting_for_room.get_or_insert_with(Instant::now);
                return RunResult::Waiting;
            }
            if let Some(since) = self.waiting_for_room.take() {
                self.runner.metrics.blocked_ns += since.elapsed().as_nanos() as u64;
            }
            match self.merge.poll() {
                Poll::Ready(port, msg) => {
                    if !self.handle(port, &msg) {
                        self.finish(false);
                        return RunResult::Finished;
                    }
                }
                Poll::Pending(deadline) => {
                    if self.follow_inputs() {
                        continue;
                    }
                    if let Some(deadline) = deadline {
                        timers.add(deadline, task);
                    }
                    return RunResult::Waiting;
                }
                Poll::Ended => {
                    self.finish(true);
                    return RunResult::Finished;
                }
            }
        }
        RunResult::Busy
    }
}

impl NodeTask {
    /// Whether the node is a transform that sends its inputs' stamps.
    fn sends_input_stamps(&self) -> bool {
        matches!(&self.node, NodeImpl::Transform(t) if t.sends_input_stamps())
    }

    /// For a transform that sends its inputs' stamps: raises its watermark to
    /// what its inputs may still deliver, so merges downstream need not wait
    /// for its next output. `true` if a message arrived meanwhile.
    fn follow_inputs(&mut self) -> bool {
        if !self.sends_input_stamps() {
            return false;
        }
        let (settled, arrived) = self.merge.settled();
        if let Some(stamp) = settled {
            self.outputs.advance(stamp);
        }
        arrived
    }

    /// Hands one message to the operator; `false` when the node must stop.
    fn handle(&mut self, port: usize, msg: &Message) -> bool {
        self.runner.metrics.messages_in += 1;
        self.runner.live.received();
        let (runner, outputs) = (&mut self.runner, &mut self.outputs);
        match &mut self.node {
            NodeImpl::Transform(transform) => {
                if transform.sends_input_stamps() {
                    // Nothing it sends from now on is older than this message.
                    outputs.advance(msg.header.stamp.nanos);
                }
                outputs.set_current(&msg.header);
                runner.call(outputs, |out| transform.process(port, msg, out)).is_some()
            }
            NodeImpl::Sink(sink) => {
                let latency = engine_now_ns().saturating_sub(msg.header.origin_ns);
                runner.metrics.latency.record(latency);
                runner.live.latency(latency);
                runner.call(outputs, |_| sink.consume(port, msg)).is_some()
            }
            NodeImpl::Source(_) => unreachable!("sources run on threads"),
        }
    }

    /// Ends the node: flushes a transform (if its inputs ended normally),
    /// always finishes a sink (so files close), and closes its edges.
    fn finish(&mut self, inputs_ended: bool) {
        let (runner, outputs) = (&mut self.runner, &mut self.outputs);
        match &mut self.node {
            NodeImpl::Transform(transform) if inputs_ended => {
                runner.call(outputs, |out| transform.finish(out));
            }
            NodeImpl::Sink(sink) => {
                runner.call(outputs, |_| sink.finish());
            }
            _ => {}
        }
        if !inputs_ended {
            self.merge.abandon();
        }
        self.runner.metrics.lateness_skips = self.merge.counters.lateness_skips;
        self.runner.metrics.late_messages = self.merge.counters.late;
        let runner = std::mem::replace(
            &mut self.runner,
            NodeRunner {
                on_error: OnError::Stop,
                stop: StopToken::default(),
                metrics: NodeMetrics::default(),
                live: Arc::default(),
                failure: None,
            },
        );
        let outputs = std::mem::replace(&mut self.outputs, Outputs::detached(&[]));
        runner.store(outputs, &self.slot);
    }
}

/// An error and its causes, as one line.
pub fn error_chain(err: &(dyn std::error::Error + 'static)) -> String {
    let mut text = err.to_string();
    let mut source = err.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}
