//! `trajectory.write`: poses in TUM, KITTI or CSV form, for evo and friends.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::output::OutputFile;

use crate::eval::trajectory::{Format, Stamped, kitti_times_path, write_line};

/// Writes every pose it receives, one line each: `tum` (`stamp tx ty tz qx
/// qy qz qw`), `kitti` (the 3x4 matrix row by row, with the stamps in a
/// times file beside it: `vo.kitti` → `vo.times.txt`) or `csv` (with a
/// header). Lines are flushed as they come, so a stopped run keeps them.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryWrite {
    /// Output file; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// File format.
    #[serde(default)]
    pub format: Format,
}

impl BuiltinOperator for TrajectoryWrite {
    const NAME: &'static str = "trajectory.write";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("pose", PortType::Pose, "Poses (child to reference frame)")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        crate::output::check(ctx, &self.path, "out/trajectory.tum")
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (output, file) = OutputFile::create(ctx, &self.path)?;
        let mut out = BufWriter::new(file);
        if let Some(header) = self.format.header() {
            writeln!(out, "{header}").map_err(|e| BuildError::param("path", e.to_string()))?;
        }
        let times = match self.format {
            Format::Kitti => {
                let (output, file) = OutputFile::create(ctx, &kitti_times_path(&self.path))?;
                Some((BufWriter::new(file), output))
            }
            _ => None,
        };
        Ok(NodeImpl::Sink(Box::new(TrajectoryWriter { out, output, times, format: self.format })))
    }
}

struct TrajectoryWriter {
    out: BufWriter<File>,
    output: OutputFile,
    /// KITTI's times file, one stamp a line.
    times: Option<(BufWriter<File>, OutputFile)>,
    format: Format,
}

impl Sink for TrajectoryWriter {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let Payload::Pose(pose) = &msg.payload else { return Err("trajectory.write takes poses".into()) };
        let stamped = Stamped { stamp_s: msg.header.stamp.nanos as f64 / 1e9, pose: pose.transform };
        write_line(&mut self.out, self.format, &stamped)?;
        if let Some((times, _)) = &mut self.times {
            writeln!(times, "{:.9}", stamped.stamp_s)?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        self.out.flush()?;
        self.output.finish(self.out.get_ref())?;
        if let Some((times, output)) = &mut self.times {
            times.flush()?;
            output.finish(times.get_ref())?;
        }
        Ok(())
    }
}
