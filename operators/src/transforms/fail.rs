//! `test.fail`: forwards messages, then fails on purpose.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, PortSpec, PortType,
    Transform,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// How `test.fail` fails.
#[derive(Debug, Clone, Copy, Default, Deserialize, Serialize, JsonSchema, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum FailMode {
    /// Return an error.
    #[default]
    Error,
    /// Panic.
    Panic,
}

/// Forwards messages and fails on every `every`-th one, starting with message
/// number `every`: for testing `on_error` and failure reporting.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Fail {
    /// Fail on messages number every, 2 × every, …
    #[schemars(range(min = 1))]
    pub every: u64,
    /// Error or panic.
    pub mode: FailMode,
}

impl Default for Fail {
    fn default() -> Self {
        Self { every: 10, mode: FailMode::Error }
    }
}

impl BuiltinOperator for Fail {
    const NAME: &'static str = "test.fail";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("in", PortType::Any, "Messages of any type")]
    }

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::like_input("out", "in", "The messages it did not fail on")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Transform(Box::new(FailNode { config: self, seen: 0 })))
    }
}

/// Why `test.fail` failed.
#[derive(Debug, thiserror::Error)]
#[error("planned failure at message {0}")]
pub struct PlannedFailure(u64);

struct FailNode {
    config: Fail,
    seen: u64,
}

impl Transform for FailNode {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        self.seen += 1;
        if self.seen.is_multiple_of(self.config.every) {
            match self.config.mode {
                FailMode::Error => return Err(PlannedFailure(self.seen).into()),
                FailMode::Panic => panic!("planned panic at message {}", self.seen),
            }
        }
        Ok(out.send(0, msg.payload.clone())?)
    }
}
