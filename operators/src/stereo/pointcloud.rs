//! `pointcloud`: 3D points from a disparity map, coloured from the left image.

use std::path::PathBuf;
use std::sync::Arc;

use flow_engine::payload::PointCloud;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Ports, Transform,
};
use nalgebra::{Isometry3, Point3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::calib::StereoCalibration;

/// Reprojects disparities to 3D with the calibration's Q (eq. 2.9:
/// `[x y z w] = Q [u v d 1]`, point = (x, y, z)/w), coloured from the left
/// image, skipping unmatched pixels and points beyond `max_depth_m`. With a
/// `pose` input (the camera's pose at each frame) points come out in the
/// world frame, ready to accumulate; without it, in the camera's. Give a
/// calibration file, or — for images that are already rectified (KITTI) —
/// `f`, `cu`, `cv` and `baseline_m`.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Pointcloud {
    /// Calibration file (its Q); empty: use `f`, `cu`, `cv`, `baseline_m`.
    #[serde(default)]
    pub calibration: PathBuf,
    /// Rectified focal length, px.
    #[serde(default)]
    pub f: f64,
    /// Rectified principal point, px.
    #[serde(default)]
    pub cu: f64,
    /// Rectified principal point, px.
    #[serde(default)]
    pub cv: f64,
    /// Baseline, m.
    #[serde(default)]
    pub baseline_m: f64,
    /// Output size relative to the calibration's (as `rectify`'s `scale`).
    #[serde(default = "one")]
    #[schemars(range(min = 0.05, max = 1.0))]
    pub scale: f64,
    /// Points farther than this are skipped (depth error grows with the square of depth), m.
    #[serde(default = "default_depth")]
    #[schemars(range(min = 0.1, max = 10000.0))]
    pub max_depth_m: f64,
    /// Use every `step`-th pixel in each direction.
    #[serde(default = "default_step")]
    #[schemars(range(min = 1, max = 64))]
    pub step: u32,
}

fn one() -> f64 {
    1.0
}
fn default_depth() -> f64 {
    30.0
}
fn default_step() -> u32 {
    2
}

flow_engine::ports! {
    /// What `pointcloud` takes.
    enum In {
        Pose => PortSpec::new("pose", PortType::Pose, "The left camera's pose per frame (camera to world)").optional(),
        Disparity => PortSpec::new("disparity", PortType::Disparity, "Disparity maps with their left images"),
    }
}

impl BuiltinOperator for Pointcloud {
    const NAME: &'static str = "pointcloud";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        In::specs()
    }

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("cloud", PortType::PointCloud, "Coloured points, m")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        self.geometry(ctx).map(|_| ())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let geometry = self.geometry(ctx)?;
        Ok(NodeImpl::Transform(Box::new(Reprojector {
            geometry,
            max_depth: self.max_depth_m,
            step: self.step,
            pose: None,
        })))
    }
}

/// The reprojection: Q (row-major) and the scale of the images it is applied to.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    q: [f64; 16],
    scale: f64,
}

impl Pointcloud {
    fn geometry(&self, ctx: &BuildContext) -> Result<Geometry, BuildError> {
        if self.calibration.as_os_str().is_empty() {
            if self.f <= 0.0 || self.baseline_m <= 0.0 {
                return Err(BuildError::new("give a `calibration` file, or `f`, `cu`, `cv` and `baseline_m`"));
            }
            // OpenCV's Q for a rectified pair with Tx = −baseline.
            let q = [
                1.0,
                0.0,
                0.0,
                -self.cu,
                0.0,
                1.0,
                0.0,
                -self.cv,
                0.0,
                0.0,
                0.0,
                self.f,
                0.0,
                0.0,
                1.0 / self.baseline_m,
                0.0,
            ];
            return Ok(Geometry { q, scale: self.scale });
        }
        let c = StereoCalibration::read(&ctx.resolve(&self.calibration))
            .map_err(|e| BuildError::param("calibration", e.to_string()))?;
        let q: [f64; 16] = c.q.as_slice().try_into().map_err(|_| BuildError::param("calibration", "Q must be 4x4"))?;
        Ok(Geometry { q, scale: self.scale })
    }
}

struct Reprojector {
    geometry: Geometry,
    max_depth: f64,
    step: u32,
    pose: Option<Isometry3<f64>>,
}

impl Transform for Reprojector {
    fn process(&mut self, input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        match &msg.payload {
            Payload::Pose(pose) if In::of(input)? == In::Pose => {
                self.pose = Some(pose.transform);
                Ok(())
            }
            Payload::Disparity(d) => {
                let left = d.left.as_ref();
                let Geometry { q, scale } = self.geometry;
                let (w, h) = (d.map.width(), d.map.height());
                let mut cloud = PointCloud::default();
                for v in (0..h).step_by(self.step as usize) {
                    let row = d.map.row(v);
                    for u in (0..w).step_by(self.step as usize) {
                        let i = u as usize * 2;
                        let disparity = i16::from_ne_bytes([row[i], row[i + 1]]) as f64 / 16.0;
                        if disparity <= 0.0 {
                            continue;
                        }
                        // Eq. 2.9 at the calibration's resolution: [x y z w] = Q [u v d 1].
                        let (cu, cv, d) = (u as f64 / scale, v as f64 / scale, disparity / scale);
                        let x = q[0] * cu + q[1] * cv + q[2] * d + q[3];
                        let y = q[4] * cu + q[5] * cv + q[6] * d + q[7];
                        let z = q[8] * cu + q[9] * cv + q[10] * d + q[11];
                        let w = q[12] * cu + q[13] * cv + q[14] * d + q[15];
                        if w.abs() < 1e-12 || z / w <= 0.0 || z / w > self.max_depth {
                            continue;
                        }
                        let p = Point3::new(x / w, y / w, z / w);
                        let p = self.pose.map_or(p, |pose| pose * p);
                        cloud.points.push(p.cast::<f32>());
                        cloud.colors.push(left.and_then(|l| l.rgb_at(u, v)).unwrap_or([200; 3]));
                    }
                }
                Ok(out.send(0, Payload::PointCloud(Arc::new(cloud)))?)
            }
            other => Err(format!("pointcloud cannot use a {} message", other.port_type()).into()),
        }
    }
}
