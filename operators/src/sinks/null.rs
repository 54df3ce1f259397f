//! `null`: discards everything.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, PortSpec, PortType, Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Discards every message (the engine still counts them and their latency).
#[derive(Debug, Clone, Default, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Null {}

impl BuiltinOperator for Null {
    const NAME: &'static str = "null";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("in", PortType::Any, "Messages of any type")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Sink(Box::new(self)))
    }
}

impl Sink for Null {
    fn consume(&mut self, _input: usize, _msg: &Message) -> Result<(), NodeError> {
        Ok(())
    }
}
