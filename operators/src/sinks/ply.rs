//! `ply.write`: accumulates point clouds into one binary PLY file.

use std::collections::HashMap;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::output::OutputFile;

/// Accumulates the point clouds of every kept frame into a binary PLY file
/// (x y z float, red green blue uchar), averaging the points that fall in
/// one voxel: memory grows with the mapped volume, not with the run's length.
/// Written when the stream ends (or the run is stopped).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlyWrite {
    /// Output file; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// Voxel side, m.
    #[serde(default = "default_voxel")]
    #[schemars(range(min = 0.001, max = 100.0))]
    pub voxel_m: f64,
}

fn default_voxel() -> f64 {
    0.05
}

impl BuiltinOperator for PlyWrite {
    const NAME: &'static str = "ply.write";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("cloud", PortType::PointCloud, "Point clouds, in one frame (e.g. the world's)")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        crate::output::check(ctx, &self.path, "out/map.ply")
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (output, file) = OutputFile::create(ctx, &self.path)?;
        Ok(NodeImpl::Sink(Box::new(PlyWriter {
            file: Some(file),
            output,
            voxel: self.voxel_m as f32,
            voxels: HashMap::new(),
        })))
    }
}

/// Sums of the points in a voxel.
#[derive(Default)]
struct Voxel {
    xyz: [f64; 3],
    rgb: [u64; 3],
    count: u32,
}

struct PlyWriter {
    file: Option<std::fs::File>,
    output: OutputFile,
    voxel: f32,
    voxels: HashMap<(i32, i32, i32), Voxel>,
}

impl Sink for PlyWriter {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let Payload::PointCloud(cloud) = &msg.payload else { return Err("ply.write takes point clouds".into()) };
        for (p, c) in cloud.points.iter().zip(&cloud.colors) {
            let key = (
                (p.x / self.voxel).floor() as i32,
                (p.y / self.voxel).floor() as i32,
                (p.z / self.voxel).floor() as i32,
            );
            let v = self.voxels.entry(key).or_default();
            for k in 0..3 {
                v.xyz[k] += p[k] as f64;
                v.rgb[k] += c[k] as u64;
            }
            v.count += 1;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        let Some(file) = self.file.take() else { return Ok(()) };
        let mut out = BufWriter::new(file);
        write!(
            out,
            "ply\nformat binary_little_endian 1.0\ncomment written by flow\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            self.voxels.len()
        )?;
        let mut keys: Vec<_> = self.voxels.keys().copied().collect();
        // Sorted, so the same input always gives the same file.
        keys.sort_unstable();
        for key in keys {
            let v = &self.voxels[&key];
            let n = v.count as f64;
            for k in 0..3 {
                out.write_all(&((v.xyz[k] / n) as f32).to_le_bytes())?;
            }
            out.write_all(&[
                (v.rgb[0] / v.count as u64) as u8,
                (v.rgb[1] / v.count as u64) as u8,
                (v.rgb[2] / v.count as u64) as u8,
            ])?;
        }
        out.flush()?;
        self.output.finish(out.get_ref())?;
        tracing::info!(path = %self.output.target().display(), points = self.voxels.len(), "point cloud written");
        Ok(())
    }
}
