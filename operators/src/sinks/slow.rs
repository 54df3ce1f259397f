//! `debug.slow`: a sink that takes its time, to exercise backpressure.

use std::time::Duration;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, PortSpec, PortType, Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Sleeps `delay_ms` per message, then discards it: a slow consumer for
/// testing backpressure and drop policies.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Slow {
    /// Time spent per message, ms.
    #[schemars(range(min = 0.0, max = 60000.0))]
    pub delay_ms: f64,
}

impl Default for Slow {
    fn default() -> Self {
        Self { delay_ms: 10.0 }
    }
}

impl BuiltinOperator for Slow {
    const NAME: &'static str = "debug.slow";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("in", PortType::Any, "Messages of any type")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Sink(Box::new(SlowSink(Duration::from_secs_f64(self.delay_ms / 1e3)))))
    }
}

struct SlowSink(Duration);

impl Sink for SlowSink {
    fn consume(&mut self, _input: usize, _msg: &Message) -> Result<(), NodeError> {
        std::thread::sleep(self.0);
        Ok(())
    }
}
