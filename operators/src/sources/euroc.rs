//! `euroc.replay`: a EuRoC MAV (ASL format) sequence folder.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::{Acceleration, Pose};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType, Ports,
    Problems,
};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::dataset::{DatasetSource, Event, Timeline, dataset_error, isometry_from_tq, numbers, read_text};

/// Replays a EuRoC MAV sequence in ASL layout (`mav0/cam0`, `mav0/cam1`,
/// `mav0/imu0`, `sensor.yaml`): raw (distorted) gray stereo pairs, the
/// accelerometer (gravity included, IMU axes) over the images' time span, and
/// ground truth as the left camera's pose (body pose × cam0's `T_BS`), from
/// `mav0/state_groundtruth_estimate0/data.csv` or a TUM-format file (`truth`).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EurocReplay {
    /// The sequence folder (holding `mav0/`); relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// Ground truth in TUM format (`t tx ty tz qx qy qz qw`, body in world); empty: the sequence's own.
    #[serde(default)]
    pub truth: PathBuf,
}

flow_engine::ports! {
    /// What `euroc.replay` sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Raw (distorted, unrectified) gray stereo pairs"),
        Acceleration => PortSpec::new(
            "acceleration",
            PortType::Acceleration,
            "Accelerometer samples, m/s², IMU axes, gravity included",
        ),
        Truth => PortSpec::new("truth", PortType::Pose, "Ground-truth pose of the left camera in the world"),
    }
}

impl BuiltinOperator for EurocReplay {
    const NAME: &'static str = "euroc.replay";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        let mav = ctx.resolve(&self.path).join("mav0");
        if let Some(missing) =
            ["cam0/data.csv", "cam1/data.csv", "cam0/sensor.yaml"].iter().find(|needed| !mav.join(needed).is_file())
        {
            problems.push(
                BuildError::param("path", format!("`{}` is missing", mav.join(missing).display()))
                    .help("point `path` at a EuRoC sequence folder in ASL format (the one holding mav0/)"),
            );
        }
        problems.require(self.truth.as_os_str().is_empty() || ctx.resolve(&self.truth).is_file(), || {
            BuildError::param("truth", format!("no ground-truth file at `{}`", ctx.resolve(&self.truth).display()))
        });
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let root = ctx.resolve(&self.path);
        let truth = (!self.truth.as_os_str().is_empty()).then(|| ctx.resolve(&self.truth));
        let timeline =
            timeline(&root.join("mav0"), truth.as_deref()).map_err(|e| BuildError::param("path", e.to_string()))?;
        Ok(NodeImpl::Source(Box::new(DatasetSource(timeline))))
    }
}

/// `(timestamp ns, file)` rows of a camera's `data.csv`.
fn camera_rows(cam: &Path) -> Result<Vec<(i64, PathBuf)>, NodeError> {
    let csv = cam.join("data.csv");
    read_text(&csv)?
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (t, file) =
                l.split_once(',').ok_or_else(|| dataset_error(&csv, format!("`{l}` is not `timestamp,filename`")))?;
            let t = t.trim().parse().map_err(|_| dataset_error(&csv, format!("`{t}` is not a timestamp")))?;
            Ok((t, cam.join("data").join(file.trim())))
        })
        .collect()
}

/// cam0's `T_BS` (camera to body) from its sensor.yaml.
fn camera_to_body(sensor: &Path) -> Result<Isometry3<f64>, NodeError> {
    let text = read_text(sensor)?;
    let after = text.split_once("T_BS:").map(|(_, rest)| rest).ok_or_else(|| dataset_error(sensor, "no T_BS"))?;
    let data = after.split_once('[').and_then(|(_, rest)| rest.split_once(']')).map(|(d, _)| d);
    let values = numbers(data.ok_or_else(|| dataset_error(sensor, "T_BS has no data [...]"))?)
        .map_err(|e| dataset_error(sensor, e))?;
    if values.len() != 16 {
        return Err(dataset_error(sensor, "T_BS must have 16 numbers").into());
    }
    let r = Matrix3::new(
        values[0], values[1], values[2], values[4], values[5], values[6], values[8], values[9], values[10],
    );
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Ok(Isometry3::from_parts(Translation3::new(values[3], values[7], values[11]), rotation))
}

/// Body poses in the world: TUM text (seconds) or EuRoC's ground-truth csv (ns).
fn body_poses(file: &Path) -> Result<Vec<(i64, Isometry3<f64>)>, NodeError> {
    let euroc_csv = file.extension().is_some_and(|e| e == "csv");
    read_text(file)?
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v = numbers(l).map_err(|e| dataset_error(file, e))?;
            if v.len() < 8 {
                return Err(dataset_error(file, format!("`{l}` has fewer than 8 numbers")).into());
            }
            Ok(if euroc_csv {
                // timestamp, p x y z, q w x y z, ...
                (v[0] as i64, isometry_from_tq([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]]))
            } else {
                // t, tx ty tz, qx qy qz qw
                ((v[0] * 1e9).round() as i64, isometry_from_tq([v[1], v[2], v[3]], [v[7], v[4], v[5], v[6]]))
            })
        })
        .collect()
}

fn timeline(mav: &Path, truth: Option<&Path>) -> Result<Timeline, NodeError> {
    let (left, right) = (camera_rows(&mav.join("cam0"))?, camera_rows(&mav.join("cam1"))?);
    let right_at: std::collections::HashMap<i64, PathBuf> = right.into_iter().collect();
    let mut events: Vec<(i64, Event)> = Vec::new();
    for (t, left) in left {
        // EuRoC triggers both cameras together: a pair shares its timestamp.
        if let Some(right) = right_at.get(&t) {
            events.push((t, Event::Pair { port: Out::Stereo.index(), left, right: right.clone() }));
        }
    }
    let (Some(first), Some(last)) = (events.first().map(|e| e.0), events.last().map(|e| e.0)) else {
        return Err(dataset_error(mav, "no stereo pairs (no cam0 timestamp has a cam1 image)").into());
    };
    let imu = mav.join("imu0/data.csv");
    if imu.is_file() {
        for line in read_text(&imu)?.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
            let v = numbers(line).map_err(|e| dataset_error(&imu, e))?;
            let t = v[0] as i64;
            if v.len() == 7 && (first..=last).contains(&t) {
                let payload = Payload::Acceleration(Acceleration { linear: Vector3::new(v[4], v[5], v[6]) });
                events.push((t, Event::Ready { port: Out::Acceleration.index(), payload }));
            }
        }
    }
    let own = mav.join("state_groundtruth_estimate0/data.csv");
    let truth = truth.map(Path::to_path_buf).or_else(|| own.is_file().then_some(own));
    if let Some(file) = truth {
        let body_to_camera = camera_to_body(&mav.join("cam0/sensor.yaml"))?;
        for (t, body) in body_poses(&file)? {
            if (first..=last).contains(&t) {
                let pose = Pose { transform: body * body_to_camera, frame: "world".into() };
                events.push((t, Event::Ready { port: Out::Truth.index(), payload: Payload::Pose(Arc::new(pose)) }));
            }
        }
    }
    Ok(Timeline::new(events))
}
