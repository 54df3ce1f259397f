//! Metrics while a graph runs: counters every node and edge updates as it
//! goes, read by whoever wants to show them (a live viewer) without taking
//! a lock on the hot path.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use serde::Serialize;

use crate::queue::Edge;

/// A handle on a run's live counters. Nodes get it at build time, before
/// the run has its queues; it reads empty until the run starts.
#[derive(Clone, Default)]
pub struct LiveMetrics(Arc<OnceLock<Board>>);

impl std::fmt::Debug for LiveMetrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveMetrics").field("started", &self.0.get().is_some()).finish()
    }
}

/// What a run registers once it has started.
struct Board {
    nodes: Vec<(String, String, Arc<NodeCounters>)>,
    edges: Vec<(String, String, usize, Arc<Edge>)>,
}

/// One node's running counters.
#[derive(Debug, Default)]
pub(crate) struct NodeCounters {
    messages_in: AtomicU64,
    messages_out: AtomicU64,
    busy_ns: AtomicU64,
    errors: AtomicU64,
    latency_ns: AtomicU64,
}

impl NodeCounters {
    pub(crate) fn received(&self) {
        self.messages_in.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn sent_total(&self, sent: u64) {
        self.messages_out.store(sent, Ordering::Relaxed);
    }

    pub(crate) fn busy(&self, nanos: u64) {
        self.busy_ns.fetch_add(nanos, Ordering::Relaxed);
    }

    pub(crate) fn error(&self) {
        self.errors.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn latency(&self, nanos: u64) {
        self.latency_ns.store(nanos, Ordering::Relaxed);
    }
}

/// A node's counters at one moment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NodeSnapshot {
    /// The node's name.
    pub name: String,
    /// Its operator.
    pub op: String,
    /// Messages received so far.
    pub messages_in: u64,
    /// Messages sent so far.
    pub messages_out: u64,
    /// Time spent in the operator so far, ms.
    pub busy_ms: f64,
    /// Errors skipped so far (`on_error = "skip"`).
    pub errors: u64,
    /// Capture-to-here latency of the newest message a sink consumed, ms.
    pub latency_ms: Option<f64>,
}

/// An edge's counters at one moment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdgeSnapshot {
    /// `node.port` it comes from.
    pub from: String,
    /// `node.port` it feeds.
    pub to: String,
    /// Its capacity.
    pub capacity: usize,
    /// Messages offered so far.
    pub offered: u64,
    /// Messages its policy dropped so far.
    pub dropped: u64,
    /// Messages waiting in it now.
    pub queued: usize,
}

/// Every node's and edge's counters at one moment.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LiveSnapshot {
    /// Per node, in graph order.
    pub nodes: Vec<NodeSnapshot>,
    /// Per edge, in graph order.
    pub edges: Vec<EdgeSnapshot>,
}

impl LiveMetrics {
    /// The counters now; empty before the run starts.
    pub fn snapshot(&self) -> LiveSnapshot {
        let Some(board) = self.0.get() else { return LiveSnapshot::default() };
        let nodes = board
            .nodes
            .iter()
            .map(|(name, op, c)| {
                let latency = c.latency_ns.load(Ordering::Relaxed);
                NodeSnapshot {
                    name: name.clone(),
                    op: op.clone(),
                    messages_in: c.messages_in.load(Ordering::Relaxed),
                    messages_out: c.messages_out.load(Ordering::Relaxed),
                    busy_ms: c.busy_ns.load(Ordering::Relaxed) as f64 / 1e6,
                    errors: c.errors.load(Ordering::Relaxed),
                    latency_ms: (latency > 0).then(|| latency as f64 / 1e6),
                }
            })
            .collect();
        let edges = board
            .edges
            .iter()
            .map(|(from, to, capacity, edge)| {
                let counters = edge.counters();
                EdgeSnapshot {
                    from: from.clone(),
                    to: to.clone(),
                    capacity: *capacity,
                    offered: counters.offered,
                    dropped: counters.dropped,
                    queued: edge.queued(),
                }
            })
            .collect();
        LiveSnapshot { nodes, edges }
    }

    /// Registers the run's nodes (name, operator) and edges (from, to,
    /// capacity, queue), and hands back each node's counters.
    pub(crate) fn register(
        &self,
        nodes: Vec<(String, String)>,
        edges: Vec<(String, String, usize, Arc<Edge>)>,
    ) -> Vec<Arc<NodeCounters>> {
        let counters: Vec<Arc<NodeCounters>> = nodes.iter().map(|_| Arc::default()).collect();
        let nodes = nodes.into_iter().zip(&counters).map(|((name, op), c)| (name, op, c.clone())).collect();
        // A handle registers once: a second run with the same handle keeps the first's board.
        let _ = self.0.set(Board { nodes, edges });
        counters
    }
}
