//! `debug.json`: writes a JSON array describing every message it receives.

use std::fs::File;
use std::hash::{DefaultHasher, Hasher};
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use flow_engine::payload::Image;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::output::OutputFile;
use serde_json::{Value, json};

/// Writes one JSON record per message (input, sequence, stamp, type and a
/// summary of the payload, with a digest of pixel data) into a JSON array.
/// The array is closed when the stream ends or the run is stopped, so the
/// file is valid JSON after any orderly stop: handy for golden tests.
/// Missing parent folders are created.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Json {
    /// Output file; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
}

const INPUTS: [&str; 4] = ["in0", "in1", "in2", "in3"];

impl BuiltinOperator for Json {
    const NAME: &'static str = "debug.json";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        let first = PortSpec::new(INPUTS[0], PortType::Any, "Messages of any type");
        let more = INPUTS[1..]
            .iter()
            .map(|name| PortSpec::new(name, PortType::Any, "More messages, merged by timestamp").optional());
        std::iter::once(first).chain(more).collect()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        crate::output::check(ctx, &self.path, "out/log.json")
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (output, file) = OutputFile::create(ctx, &self.path)?;
        let mut out = BufWriter::new(file);
        out.write_all(b"[").map_err(|e| BuildError::param("path", e.to_string()))?;
        Ok(NodeImpl::Sink(Box::new(JsonSink { out, output, records: 0 })))
    }
}

struct JsonSink {
    out: BufWriter<File>,
    output: OutputFile,
    records: u64,
}

impl Sink for JsonSink {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        let record = json!({
            "input": INPUTS[input],
            "seq": msg.header.seq,
            "stamp_ns": msg.header.stamp.nanos,
            "clock": msg.header.stamp.clock,
            "type": msg.payload.port_type(),
            "value": summary(&msg.payload),
        });
        let separator = if self.records == 0 { "\n" } else { ",\n" };
        self.out.write_all(separator.as_bytes())?;
        serde_json::to_writer(&mut self.out, &record)?;
        self.records += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        self.out.write_all(b"\n]\n")?;
        self.out.flush()?;
        Ok(self.output.finish(self.out.get_ref())?)
    }
}

fn summary(payload: &Payload) -> Value {
    match payload {
        Payload::Scalar(v) => json!(v),
        Payload::Image(image) => image_summary(image),
        Payload::Stereo(pair) => {
            let mut value = json!({ "left": image_summary(&pair.left), "right": image_summary(&pair.right), "skew_ns": pair.skew_ns });
            if let Some(g) = pair.geometry {
                value["geometry"] =
                    json!({ "focal_px": g.focal_px, "cu": g.cu, "cv": g.cv, "baseline_m": g.baseline_m });
            }
            value
        }
        Payload::Disparity(d) => json!({ "map": image_summary(&d.map), "density": d.density }),
        Payload::Bytes(blob) => {
            // JSON payloads are shown as they are; others by digest.
            match serde_json::from_slice::<Value>(&blob.data) {
                Ok(value) if value.is_object() => json!({ "schema": &*blob.schema, "json": value }),
                _ => json!({ "schema": &*blob.schema, "len": blob.data.len(), "digest": digest(&blob.data) }),
            }
        }
        Payload::Pose(p) => {
            let (t, q) = (p.transform.translation.vector, p.transform.rotation);
            json!({ "frame": &*p.frame, "translation": [t.x, t.y, t.z], "rotation_wxyz": [q.w, q.i, q.j, q.k] })
        }
        Payload::Orientation(o) => {
            let q = o.rotation;
            json!({ "rotation_wxyz": [q.w, q.i, q.j, q.k], "accuracy_rad": o.accuracy_rad })
        }
        Payload::Acceleration(a) => json!([a.linear.x, a.linear.y, a.linear.z]),
        Payload::Gps(g) => json!({
            "latitude_deg": g.latitude_deg, "longitude_deg": g.longitude_deg, "altitude_m": g.altitude_m,
            "accuracy_m": g.accuracy_m, "speed_mps": g.speed_mps, "bearing_deg": g.bearing_deg,
        }),
        Payload::PointCloud(c) => json!({ "points": c.points.len() }),
        Payload::Typed(typed) => json!({ "schema": typed.message_type().decl().schema_name, "json": typed.describe() }),
    }
}

fn image_summary(image: &Image) -> Value {
    json!({ "width": image.width(), "height": image.height(), "format": image.format(), "digest": digest(image.data()) })
}

/// A hash of the bytes, stable from run to run, to compare outputs without storing pixels.
fn digest(bytes: &[u8]) -> String {
    let mut hasher = DefaultHasher::new();
    hasher.write(bytes);
    format!("{:016x}", hasher.finish())
}
