//! Runs a [`Plan`]: one thread per node, a bounded queue per edge, end of
//! stream by disconnection, and a stop that drains rather than aborts.
//!
//! Stopping (Ctrl-C, or a node failing under `on_error = "stop"`) only stops
//! the sources; everything already queued flows on to the sinks, which then
//! finish and close their files.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::diagnostic::Diagnostics;
use crate::merge::{Merge, MergeInput};
use crate::message::engine_now_ns;
use crate::metrics::{EdgeReport, NodeFailure, NodeMetrics, NodeReport, RunReport};
use crate::node::{NodeError, NodeImpl, OutputPort, Outputs, Sink, Source, SourceStatus, StopToken, Transform};
use crate::pacing::Pacer;
use crate::plan::Plan;
use crate::queue::{EdgeCounters, edge};
use crate::spec::OnError;

/// How a run is paced.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Replay at this multiple of real time; `None` runs as fast as possible.
    /// Live sources are paced by their devices and ignore it.
    pub speed: Option<f64>,
}

/// How far the sources have got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Messages the sources have sent.
    pub sent: u64,
    /// How many they will send in all, when every source knows.
    pub expected: Option<u64>,
}

/// What one node thread hands back.
struct NodeOutcome {
    metrics: NodeMetrics,
    edges: Vec<(usize, EdgeCounters)>,
    failure: Option<String>,
}

/// A graph that is running.
pub struct Running {
    threads: Vec<JoinHandle<NodeOutcome>>,
    stop: StopToken,
    sent: Vec<Arc<AtomicU64>>,
    expected: Option<u64>,
    started: Instant,
    graph: String,
    node_names: Vec<(String, String)>,
    edge_reports: Vec<EdgeReport>,
}

/// Builds every node of `plan` and starts them.
pub fn start(plan: &Plan, options: &RunOptions) -> Result<Running, Diagnostics> {
    let built = plan.build_nodes()?;
    let stop = StopToken::default();
    let watermarks: Vec<Arc<AtomicI64>> = plan.nodes.iter().map(|_| Arc::new(AtomicI64::new(i64::MIN))).collect();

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
    let mut inputs: Vec<Vec<(usize, MergeInput)>> = plan.nodes.iter().map(|_| Vec::new()).collect();
    for (id, e) in plan.edges.iter().enumerate() {
        let (tx, rx) = edge(e.capacity, e.policy);
        outputs[e.from.0][e.from.1].edges.push((id, tx));
        inputs[e.to.0].push((e.to.1, MergeInput::new(rx, watermarks[e.from.0].clone(), e.lateness)));
    }

    let expected = built
        .iter()
        .filter_map(|n| match n {
            NodeImpl::Source(s) => Some(s.expected_messages()),
            _ => None,
        })
        .sum::<Option<u64>>();
    let mut sent = Vec::new();
    let mut threads = Vec::new();
    for (id, (((node, planned), ports), node_inputs)) in built.into_iter().zip(&plan.nodes).zip(outputs).zip(inputs).enumerate() {
        let pacer = match (&node, options.speed) {
            (NodeImpl::Source(_), Some(speed)) if !planned.live => Some(Pacer::new(speed)),
            _ => None,
        };
        let outputs = Outputs::new(ports, watermarks[id].clone(), pacer);
        // Inputs are ordered by port index: the merge reports that index.
        let mut node_inputs = node_inputs;
        node_inputs.sort_by_key(|(port, _)| *port);
        let merge = Merge::new(node_inputs.into_iter().map(|(_, input)| input).collect());
        let counter = Arc::new(AtomicU64::new(0));
        if matches!(node, NodeImpl::Source(_)) {
            sent.push(counter.clone());
        }
        let runner = NodeRunner { on_error: planned.on_error, stop: stop.clone(), metrics: NodeMetrics::default(), failure: None };
        let thread = std::thread::Builder::new()
            .name(format!("flow:{}", planned.name))
            .spawn(move || runner.run(node, merge, outputs, &counter))
            .expect("spawn a node thread");
        threads.push(thread);
    }

    let names = |(node, port): (usize, usize), outputs: bool| {
        let n = &plan.nodes[node];
        let ports = if outputs { &n.op.outputs } else { &n.op.inputs };
        format!("{}.{}", n.name, ports[port].name)
    };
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
        stop,
        sent,
        expected,
        started: Instant::now(),
        graph: plan.spec.settings.name.clone(),
        node_names: plan.nodes.iter().map(|n| (n.name.clone(), n.op.name.clone())).collect(),
        edge_reports,
    })
}

/// Builds, runs and waits for `plan`.
pub fn run(plan: &Plan, options: &RunOptions) -> Result<RunReport, Diagnostics> {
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

    /// Whether every node has finished.
    pub fn is_finished(&self) -> bool {
        self.threads.iter().all(JoinHandle::is_finished)
    }

    /// Waits for every node to finish and reports what they did.
    pub fn wait(self) -> RunReport {
        let mut edges = self.edge_reports;
        let mut nodes = Vec::new();
        let mut failures = Vec::new();
        for (thread, (name, op)) in self.threads.into_iter().zip(&self.node_names) {
            let outcome = thread.join().unwrap_or_else(|panic| NodeOutcome {
                metrics: NodeMetrics::default(),
                edges: Vec::new(),
                failure: Some(format!("the node's thread panicked: {}", panic_message(&*panic))),
            });
            for (id, counters) in outcome.edges {
                edges[id].counters = counters;
            }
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

struct NodeRunner {
    on_error: OnError,
    stop: StopToken,
    metrics: NodeMetrics,
    failure: Option<String>,
}

impl NodeRunner {
    fn run(mut self, node: NodeImpl, merge: Merge, mut outputs: Outputs, sent: &AtomicU64) -> NodeOutcome {
        match node {
            NodeImpl::Source(source) => self.run_source(source, &mut outputs, sent),
            NodeImpl::Transform(transform) => self.run_transform(transform, merge, &mut outputs),
            NodeImpl::Sink(sink) => self.run_sink(sink, merge, &mut outputs),
        }
        self.metrics.messages_out = outputs.sent;
        self.metrics.out_of_order_sends = outputs.out_of_order;
        self.metrics.blocked_ns = outputs.blocked_ns();
        NodeOutcome { metrics: self.metrics, edges: outputs.close(), failure: self.failure }
    }

    /// Runs one operator call, timing it (less time blocked on full queues)
    /// and turning errors and panics into the node's policy. Returns the
    /// call's value, `Some(None)` for a skipped error, or `None` when the
    /// node must stop.
    fn call<T>(&mut self, outputs: &mut Outputs, f: impl FnOnce(&mut Outputs) -> Result<T, NodeError>) -> Option<Option<T>> {
        let blocked_before = outputs.blocked_ns();
        let started = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| f(outputs)));
        let blocked = outputs.blocked_ns() - blocked_before;
        self.metrics.processing.record((started.elapsed().as_nanos() as u64).saturating_sub(blocked));
        match result {
            Ok(Ok(value)) => Some(Some(value)),
            Ok(Err(err)) if self.on_error == OnError::Skip => {
                self.metrics.errors_skipped += 1;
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
        tracing::error!(%error, "node failed; stopping the graph");
        // The first error is the cause; later ones (e.g. from closing) follow from it.
        self.failure.get_or_insert(error);
        self.stop.stop();
        None
    }

    fn run_source(&mut self, mut source: Box<dyn Source>, outputs: &mut Outputs, sent: &AtomicU64) {
        let stop = self.stop.clone();
        if self.call(outputs, |_| source.start(&stop)).is_none() {
            return;
        }
        while !self.stop.is_stopped() {
            let status = self.call(outputs, |out| source.produce(out));
            sent.store(outputs.sent, Ordering::Relaxed);
            match status {
                None | Some(Some(SourceStatus::End)) => break,
                Some(Some(SourceStatus::Idle)) => std::thread::sleep(Duration::from_millis(1)),
                Some(_) => {}
            }
        }
        // Stop even after a failure: the source may hold a device or a file.
        self.call(outputs, |_| source.stop());
    }

    fn run_transform(&mut self, mut transform: Box<dyn Transform>, mut merge: Merge, outputs: &mut Outputs) {
        while let Some((port, msg)) = merge.next() {
            self.metrics.messages_in += 1;
            outputs.set_current(&msg.header);
            if self.call(outputs, |out| transform.process(port, &msg, out)).is_none() {
                return self.count_merge(&merge);
            }
        }
        self.count_merge(&merge);
        self.call(outputs, |out| transform.finish(out));
    }

    fn run_sink(&mut self, mut sink: Box<dyn Sink>, mut merge: Merge, outputs: &mut Outputs) {
        while let Some((port, msg)) = merge.next() {
            self.metrics.messages_in += 1;
            self.metrics.latency.record(engine_now_ns().saturating_sub(msg.header.origin_ns));
            if self.call(outputs, |_| sink.consume(port, &msg)).is_none() {
                break;
            }
        }
        self.count_merge(&merge);
        // Close files even after a failure: what was written must stay valid.
        self.call(outputs, |_| sink.finish());
    }

    fn count_merge(&mut self, merge: &Merge) {
        self.metrics.lateness_skips = merge.counters.lateness_skips;
        self.metrics.late_messages = merge.counters.late;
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
