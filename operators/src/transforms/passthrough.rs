//! `passthrough`: forwards every message unchanged.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, PortSpec, PortType,
    Transform,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Forwards every message unchanged (the payload is shared, not copied).
#[derive(Debug, Clone, Default, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Passthrough {}

impl BuiltinOperator for Passthrough {
    const NAME: &'static str = "passthrough";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("in", PortType::Any, "Messages of any type")]
    }

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::like_input("out", "in", "The same messages")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Transform(Box::new(self)))
    }
}

impl Transform for Passthrough {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        Ok(out.send(0, msg.payload.clone())?)
    }
}
