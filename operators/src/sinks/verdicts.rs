//! `verdict.write`: the density filter's verdicts as CSV, for `flow eval`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::transforms::density::FrameVerdict;

use crate::output::OutputFile;

use crate::eval::filter::CSV_HEADER;

/// Writes one CSV line per verdict: `stamp_s,frame_seq,density,kept,skew_ms`
/// (skew empty where unknown). `flow eval --verdicts` reads it back.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VerdictWrite {
    /// Output file; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
}

impl BuiltinOperator for VerdictWrite {
    const NAME: &'static str = "verdict.write";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("verdict", PortType::of::<FrameVerdict>(), "The density filter's verdicts")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        crate::output::check(ctx, &self.path, "out/verdicts.csv")
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (output, file) = OutputFile::create(ctx, &self.path)?;
        let mut out = BufWriter::new(file);
        writeln!(out, "{CSV_HEADER}").map_err(|e| BuildError::param("path", e.to_string()))?;
        Ok(NodeImpl::Sink(Box::new(VerdictWriter { out, output })))
    }
}

struct VerdictWriter {
    out: BufWriter<File>,
    output: OutputFile,
}

impl Sink for VerdictWriter {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let Payload::Typed(typed) = &msg.payload else { return Err("verdict.write takes verdicts".into()) };
        let v = typed.get::<FrameVerdict>()?;
        let skew = v.skew_ms.map(|s| format!("{s:.3}")).unwrap_or_default();
        let stamp = msg.header.stamp.nanos as f64 / 1e9;
        writeln!(self.out, "{stamp:.9},{},{:.4},{},{skew}", v.frame_seq, v.density, v.kept as u8)?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        self.out.flush()?;
        Ok(self.output.finish(self.out.get_ref())?)
    }
}
