//! What a run measured: the same baseline metrics for every node and edge,
//! gathered by the scheduler (operators get them for free), and the report
//! built from them: a summary table and JSON.

use comfy_table::{Table, presets::UTF8_BORDERS_ONLY};
use hdrhistogram::Histogram;
use serde::Serialize;

use crate::queue::{EdgeCounters, Policy};

/// A latency or duration distribution in nanoseconds.
#[derive(Debug, Clone)]
pub struct Timings(Histogram<u64>);

impl Default for Timings {
    fn default() -> Self {
        // Two significant digits (1% resolution), grown as values come: a
        // node that records nothing costs a few hundred bytes, not the
        // quarter megabyte of a fixed 1 ns to 1 h range at three digits.
        Self(Histogram::new(2).expect("valid histogram precision"))
    }
}

impl Timings {
    /// Records one duration.
    pub fn record(&mut self, nanos: u64) {
        // `record` grows the range; `saturating_record` alone would clamp
        // every value to the histogram's first, tiny range.
        if self.0.record(nanos.max(1)).is_err() {
            self.0.saturating_record(nanos.max(1));
        }
    }

    /// How many durations were recorded.
    pub fn count(&self) -> u64 {
        self.0.len()
    }

    /// Mean, ns.
    pub fn mean_ns(&self) -> f64 {
        if self.0.is_empty() { 0.0 } else { self.0.mean() }
    }

    /// A quantile (0..1), ns.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        if self.0.is_empty() { 0 } else { self.0.value_at_quantile(q) }
    }

    fn summary(&self) -> TimingSummary {
        TimingSummary {
            count: self.count(),
            mean_us: self.mean_ns() / 1e3,
            p50_us: self.quantile_ns(0.5) as f64 / 1e3,
            p99_us: self.quantile_ns(0.99) as f64 / 1e3,
            max_us: if self.0.is_empty() { 0.0 } else { self.0.max() as f64 / 1e3 },
        }
    }
}

/// Timings reduced to numbers for reports.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct TimingSummary {
    /// Samples.
    pub count: u64,
    /// Mean, µs.
    pub mean_us: f64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Largest, µs.
    pub max_us: f64,
}

/// What the scheduler measured for one node.
#[derive(Debug, Clone, Default)]
pub struct NodeMetrics {
    /// Messages handed to the operator.
    pub messages_in: u64,
    /// Messages the operator sent.
    pub messages_out: u64,
    /// Errors counted under `on_error = "skip"`.
    pub errors_skipped: u64,
    /// Time inside the operator's calls.
    pub processing: Timings,
    /// Time blocked on full output queues, ns.
    pub blocked_ns: u64,
    /// Capture-to-here latency of consumed messages (sinks only).
    pub latency: Timings,
    /// Times the input merge moved on without a silent input.
    pub lateness_skips: u64,
    /// Messages that arrived older than one already delivered.
    pub late_messages: u64,
    /// Messages sent with a stamp older than one sent before.
    pub out_of_order_sends: u64,
}

/// One node's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct NodeReport {
    /// Node name.
    pub name: String,
    /// Operator name.
    pub op: String,
    /// Messages in.
    pub messages_in: u64,
    /// Messages out.
    pub messages_out: u64,
    /// Skipped errors.
    pub errors_skipped: u64,
    /// Time inside the operator, ms.
    pub busy_ms: f64,
    /// Per-call processing time.
    pub processing: TimingSummary,
    /// Time blocked by backpressure, ms.
    pub blocked_ms: f64,
    /// Capture-to-sink latency (sinks).
    pub latency: Option<TimingSummary>,
    /// Merge lateness skips.
    pub lateness_skips: u64,
    /// Late arrivals.
    pub late_messages: u64,
    /// Sends that went back in time.
    pub out_of_order_sends: u64,
}

impl NodeReport {
    /// Builds a node's report line.
    pub fn new(name: &str, op: &str, m: &NodeMetrics) -> Self {
        Self {
            name: name.into(),
            op: op.into(),
            messages_in: m.messages_in,
            messages_out: m.messages_out,
            errors_skipped: m.errors_skipped,
            busy_ms: m.processing.mean_ns() * m.processing.count() as f64 / 1e6,
            processing: m.processing.summary(),
            blocked_ms: m.blocked_ns as f64 / 1e6,
            latency: (m.latency.count() > 0).then(|| m.latency.summary()),
            lateness_skips: m.lateness_skips,
            late_messages: m.late_messages,
            out_of_order_sends: m.out_of_order_sends,
        }
    }
}

/// One edge's line in the report.
#[derive(Debug, Clone, Serialize)]
pub struct EdgeReport {
    /// `node.port` of the producer.
    pub from: String,
    /// `node.port` of the consumer.
    pub to: String,
    /// Queue policy.
    pub policy: Policy,
    /// Queue capacity.
    pub capacity: usize,
    /// What the queue saw.
    #[serde(flatten)]
    pub counters: EdgeCounters,
}

/// A node that failed, and why.
#[derive(Debug, Clone, Serialize)]
pub struct NodeFailure {
    /// The node's name.
    pub node: String,
    /// Its operator.
    pub op: String,
    /// The error and its causes.
    pub error: String,
}

/// Everything a run measured.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// The graph's name.
    pub graph: String,
    /// Wall time of the run, s.
    pub wall_s: f64,
    /// Whether the run was stopped early (Ctrl-C or a failure).
    pub stopped_early: bool,
    /// Per node, in file order.
    pub nodes: Vec<NodeReport>,
    /// Per edge.
    pub edges: Vec<EdgeReport>,
    /// Nodes that failed.
    pub failures: Vec<NodeFailure>,
}

impl RunReport {
    /// Total drops over all edges.
    pub fn total_drops(&self) -> u64 {
        self.edges.iter().map(|e| e.counters.dropped).sum()
    }

    /// Messages discarded over all edges because the drain after a stop ran out of time.
    pub fn total_discarded(&self) -> u64 {
        self.edges.iter().map(|e| e.counters.discarded).sum()
    }

    /// The node called `name`.
    pub fn node(&self, name: &str) -> Option<&NodeReport> {
        self.nodes.iter().find(|n| n.name == name)
    }

    /// A human-readable summary: one table of nodes, one of edges.
    pub fn summary_table(&self) -> String {
        let mut nodes = Table::new();
        nodes.load_preset(UTF8_BORDERS_ONLY).set_header([
            "node",
            "op",
            "in",
            "out",
            "mean ms",
            "p50 ms",
            "p99 ms",
            "busy ms",
            "blocked ms",
            "latency p50 ms",
            "notes",
        ]);
        for n in &self.nodes {
            let mut notes = Vec::new();
            if n.errors_skipped > 0 {
                notes.push(format!("{} errors skipped", n.errors_skipped));
            }
            if n.lateness_skips > 0 {
                notes.push(format!("{} lateness skips", n.lateness_skips));
            }
            if n.late_messages > 0 {
                notes.push(format!("{} late", n.late_messages));
            }
            nodes.add_row([
                n.name.clone(),
                n.op.clone(),
                n.messages_in.to_string(),
                n.messages_out.to_string(),
                format!("{:.3}", n.processing.mean_us / 1e3),
                format!("{:.3}", n.processing.p50_us / 1e3),
                format!("{:.3}", n.processing.p99_us / 1e3),
                format!("{:.1}", n.busy_ms),
                format!("{:.1}", n.blocked_ms),
                n.latency.map_or("-".into(), |l| format!("{:.3}", l.p50_us / 1e3)),
                notes.join(", "),
            ]);
        }
        let mut edges = Table::new();
        edges.load_preset(UTF8_BORDERS_ONLY).set_header([
            "edge",
            "policy",
            "capacity",
            "sent",
            "dropped",
            "high water",
        ]);
        for e in &self.edges {
            edges.add_row([
                format!("{} → {}", e.from, e.to),
                e.policy.name().to_string(),
                e.capacity.to_string(),
                e.counters.offered.to_string(),
                match e.counters.discarded {
                    0 => e.counters.dropped.to_string(),
                    at_stop => format!("{} (+{at_stop} at stop)", e.counters.dropped),
                },
                e.counters.high_water.to_string(),
            ]);
        }
        format!("{} in {:.2} s\n{nodes}\n{edges}", self.graph, self.wall_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timings_keep_their_values_from_nanoseconds_to_minutes() {
        let mut timings = Timings::default();
        for nanos in [1_000, 5_000_000, 5_000_000, 90_000_000_000] {
            timings.record(nanos);
        }
        let summary = timings.summary();
        assert!((summary.p50_us - 5_000.0).abs() < 50.0, "{summary:?}");
        assert!((summary.max_us - 90e6).abs() < 1e6, "{summary:?}");
        assert_eq!(summary.count, 4);
    }
}
