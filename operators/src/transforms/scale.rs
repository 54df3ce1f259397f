//! `math.scale`: an affine map on scalars.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Transform,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Multiplies every scalar by `factor` and adds `offset` (unit conversions,
/// sign flips).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Scale {
    /// The multiplier.
    pub factor: f64,
    /// Added after multiplying.
    pub offset: f64,
}

impl Default for Scale {
    fn default() -> Self {
        Self { factor: 1.0, offset: 0.0 }
    }
}

impl BuiltinOperator for Scale {
    const NAME: &'static str = "math.scale";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("in", PortType::Scalar, "Numbers")]
    }

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("out", PortType::Scalar, "factor × in + offset")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Transform(Box::new(self)))
    }
}

impl Transform for Scale {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Scalar(value) = msg.payload else {
            return Err(format!("expected a scalar, got {}", msg.payload.port_type()).into());
        };
        Ok(out.send(0, Payload::Scalar(value * self.factor + self.offset))?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flow_engine::{Header, Timestamp};

    #[test]
    fn scales_and_offsets() {
        let mut scale = Scale { factor: 2.0, offset: 1.0 };
        let mut out = Outputs::detached(&[PortType::Scalar]);
        let msg = Message {
            header: Header { stamp: Timestamp::dataset(42), seq: 0, origin_ns: 0 },
            payload: Payload::Scalar(3.0),
        };
        out.set_current(&msg.header);
        scale.process(0, &msg, &mut out).unwrap();
        assert_eq!(out.captured()[0].1.payload, Payload::Scalar(7.0));
        assert_eq!(out.captured()[0].1.header.stamp, msg.header.stamp, "the stamp travels with the data");
        let wrong = Message {
            payload: Payload::Bytes(flow_engine::payload::Blob { schema: "x".into(), data: bytes::Bytes::new() }),
            ..msg
        };
        assert!(scale.process(0, &wrong, &mut out).is_err());
    }
}
