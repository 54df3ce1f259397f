//! `test.counter`: numbers on the dataset clock, as fast as the graph takes them.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec, PortType,
    Source, SourceStatus, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Emits `count` scalars 0, 1, 2, … stamped `start_ns + i * period_ns` on the
/// dataset clock: a replay-like source for tests and benchmarks.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Counter {
    /// How many messages to send.
    pub count: u64,
    /// Stamp of the first message, ns.
    pub start_ns: i64,
    /// Stamp step between messages, ns.
    #[schemars(range(min = 0))]
    pub period_ns: i64,
}

impl Default for Counter {
    fn default() -> Self {
        Self { count: 100, start_ns: 0, period_ns: 1_000_000 }
    }
}

impl BuiltinOperator for Counter {
    const NAME: &'static str = "test.counter";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("out", PortType::Scalar, "The count, as a number")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Source(Box::new(CounterSource { config: self, next: 0 })))
    }
}

struct CounterSource {
    config: Counter,
    next: u64,
}

impl Source for CounterSource {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        if self.next >= self.config.count {
            return Ok(SourceStatus::End);
        }
        let stamp = Timestamp::dataset(self.config.start_ns + self.next as i64 * self.config.period_ns);
        out.send_at(0, stamp, Payload::Scalar(self.next as f64))?;
        self.next += 1;
        Ok(SourceStatus::Continue)
    }

    fn expected_messages(&self) -> Option<u64> {
        Some(self.config.count)
    }
}
