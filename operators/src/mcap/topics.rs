//! The one table of what flow records: each topic's default name, what it
//! carries and how, and the `flow.*` JSON records with their schemas.
//! `mcap.record` writes by it, `mcap.replay`'s topic parameters default to
//! it and its dispatch follows it, and `flow mcap-info` names the replay
//! output that reads each topic. (Declared message types, verdicts among
//! them, name their own topics: see `flow_engine::types`.)

use flow_engine::PortType;
use flow_engine::payload::{Acceleration, Orientation};
use flow_engine::types::json_schema_of;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::transforms::density::FrameVerdict;

/// What a topic's messages are, and so how they are written and read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carries {
    /// Images: foxglove.RawImage or CompressedImage (sensor_msgs/msg/Image or
    /// CompressedImage in ROS 2 bags).
    Image,
    /// foxglove.PoseInFrame.
    Pose,
    /// foxglove.FrameTransform, written with each estimated pose.
    Transform,
    /// [`RotationVector`] JSON.
    RotationVector,
    /// [`LinearAcceleration`] JSON.
    LinearAcceleration,
    /// foxglove.LocationFix (sensor_msgs/msg/NavSatFix in ROS 2 bags).
    Fix,
    /// The density filter's verdicts (a declared type, `flow.FrameVerdict` JSON).
    Verdict,
    /// foxglove.CameraCalibration, written beside stereo pairs.
    Calibration,
}

impl Carries {
    /// The port type of what it carries.
    pub fn port_type(self) -> PortType {
        match self {
            Carries::Image => PortType::Image,
            Carries::Pose | Carries::Transform => PortType::Pose,
            Carries::RotationVector => PortType::Orientation,
            Carries::LinearAcceleration => PortType::Acceleration,
            Carries::Fix => PortType::Gps,
            Carries::Verdict => PortType::of::<FrameVerdict>(),
            Carries::Calibration => PortType::Stereo,
        }
    }

    /// Whether `mcap.record` can have an input for it (calibrations and
    /// transforms come with pairs and poses).
    pub fn is_recorded_input(self) -> bool {
        !matches!(self, Carries::Transform | Carries::Calibration)
    }
}

/// A topic flow records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Topic {
    /// The name of the `mcap.replay` parameter (and output, but for the
    /// images of a pair, which both feed `stereo`) and `mcap.record` input.
    pub param: &'static str,
    /// The topic's name in flow's recordings.
    pub name: &'static str,
    /// What it carries.
    pub carries: Carries,
    /// What it is.
    pub doc: &'static str,
}

/// Left camera images.
pub const LEFT: Topic =
    Topic { param: "left", name: "/camera/left/image", carries: Carries::Image, doc: "Left camera images" };
/// Right camera images (their timestamp is the right capture time).
pub const RIGHT: Topic =
    Topic { param: "right", name: "/camera/right/image", carries: Carries::Image, doc: "Right camera images" };
/// Single images.
pub const IMAGE: Topic = Topic { param: "image", name: "/camera/image", carries: Carries::Image, doc: "Single images" };
/// Estimated poses.
pub const POSE: Topic = Topic { param: "pose", name: "/pose", carries: Carries::Pose, doc: "Estimated poses" };
/// VO's poses (the `vo` frame becomes `odom`; see `view::frames`).
pub const VO_POSE: Topic = Topic { param: "vo", name: "/vo/pose", carries: Carries::Pose, doc: "VO's poses" };
/// Ground-truth poses.
pub const TRUTH: Topic =
    Topic { param: "truth", name: "/ground_truth/pose", carries: Carries::Pose, doc: "Ground-truth poses" };
/// The transform tree (docs/recording.md): the estimated poses and the cameras on the rig.
pub const TF: Topic =
    Topic { param: "tf", name: "/tf", carries: Carries::Transform, doc: "The transform tree: poses and cameras" };
/// The left camera's calibration.
pub const LEFT_CALIBRATION: Topic = Topic {
    param: "left_calibration",
    name: "/camera/left/camera_info",
    carries: Carries::Calibration,
    doc: "Left camera calibration",
};
/// The right camera's calibration.
pub const RIGHT_CALIBRATION: Topic = Topic {
    param: "right_calibration",
    name: "/camera/right/camera_info",
    carries: Carries::Calibration,
    doc: "Right camera calibration",
};
/// Phone rotation vector.
pub const ORIENTATION: Topic = Topic {
    param: "orientation",
    name: "/phone/rotation_vector",
    carries: Carries::RotationVector,
    doc: "Rotation vector",
};
/// Phone linear acceleration.
pub const ACCELERATION: Topic = Topic {
    param: "acceleration",
    name: "/phone/linear_acceleration",
    carries: Carries::LinearAcceleration,
    doc: "Linear acceleration",
};
/// Phone GPS.
pub const GPS: Topic = Topic { param: "gps", name: "/phone/gps", carries: Carries::Fix, doc: "GPS fixes" };
/// The fused track as fixes, for maps.
pub const FUSED_FIX: Topic =
    Topic { param: "fused_fix", name: "/fused/fix", carries: Carries::Fix, doc: "The fused track as fixes" };
/// Density filter verdicts.
pub const VERDICT: Topic =
    Topic { param: "verdict", name: "/filter/verdict", carries: Carries::Verdict, doc: "Density filter verdicts" };
/// True rotation (simulations).
pub const TRUE_ORIENTATION: Topic = Topic {
    param: "true_orientation",
    name: "/ground_truth/rotation_vector",
    carries: Carries::RotationVector,
    doc: "True rotation (simulations)",
};
/// True linear acceleration (simulations).
pub const TRUE_ACCELERATION: Topic = Topic {
    param: "true_acceleration",
    name: "/ground_truth/linear_acceleration",
    carries: Carries::LinearAcceleration,
    doc: "True linear acceleration (simulations)",
};
/// True position as a fix (simulations).
pub const TRUE_GPS: Topic =
    Topic { param: "true_gps", name: "/ground_truth/gps", carries: Carries::Fix, doc: "True position (simulations)" };

/// Every topic flow records, in the order `mcap.record` lists its inputs.
pub const TOPICS: [Topic; 17] = [
    LEFT,
    RIGHT,
    LEFT_CALIBRATION,
    RIGHT_CALIBRATION,
    IMAGE,
    POSE,
    VO_POSE,
    TRUTH,
    TF,
    ORIENTATION,
    ACCELERATION,
    GPS,
    FUSED_FIX,
    VERDICT,
    TRUE_ORIENTATION,
    TRUE_ACCELERATION,
    TRUE_GPS,
];

/// The topic `mcap.record` and `mcap.replay` call `param`.
pub fn by_param(param: &str) -> Option<&'static Topic> {
    TOPICS.iter().find(|t| t.param == param)
}

/// The topic recorded as `name`.
pub fn by_name(name: &str) -> Option<&'static Topic> {
    TOPICS.iter().find(|t| t.name == name)
}

/// A `flow.*` JSON record: its schema comes from its type.
pub trait JsonRecord: Serialize + DeserializeOwned + JsonSchema {
    /// The schema's name.
    const SCHEMA: &'static str;

    /// The JSON schema, as `mcap.record` writes it.
    fn schema() -> Vec<u8> {
        json_schema_of::<Self>()
    }
}

/// Device-to-world rotation (x east, y north, z up) as a unit quaternion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "flow.RotationVector")]
pub struct RotationVector {
    /// Capture time, ns (the log time where absent).
    #[serde(default)]
    pub timestamp_ns: Option<i64>,
    /// Quaternion x.
    pub x: f64,
    /// Quaternion y.
    pub y: f64,
    /// Quaternion z.
    pub z: f64,
    /// Quaternion w.
    pub w: f64,
    /// Heading accuracy, rad.
    #[serde(default)]
    pub accuracy_rad: Option<f64>,
}

impl JsonRecord for RotationVector {
    const SCHEMA: &'static str = "flow.RotationVector";
}

impl RotationVector {
    /// The record of a sample captured at `stamp_ns`.
    pub fn of(orientation: &Orientation, stamp_ns: i64) -> Self {
        let q = orientation.rotation;
        Self { timestamp_ns: Some(stamp_ns), x: q.i, y: q.j, z: q.k, w: q.w, accuracy_rad: orientation.accuracy_rad }
    }

    /// The sample, its quaternion normalised (other writers may round it).
    pub fn orientation(&self) -> Orientation {
        let rotation = UnitQuaternion::from_quaternion(Quaternion::new(self.w, self.x, self.y, self.z));
        Orientation { rotation, accuracy_rad: self.accuracy_rad }
    }
}

/// Acceleration without gravity in the device's axes, m/s².
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "flow.LinearAcceleration")]
pub struct LinearAcceleration {
    /// Capture time, ns (the log time where absent).
    #[serde(default)]
    pub timestamp_ns: Option<i64>,
    /// Along x, m/s².
    pub x: f64,
    /// Along y, m/s².
    pub y: f64,
    /// Along z, m/s².
    pub z: f64,
}

impl JsonRecord for LinearAcceleration {
    const SCHEMA: &'static str = "flow.LinearAcceleration";
}

impl LinearAcceleration {
    /// The record of a sample captured at `stamp_ns`.
    pub fn of(acceleration: &Acceleration, stamp_ns: i64) -> Self {
        let a = acceleration.linear;
        Self { timestamp_ns: Some(stamp_ns), x: a.x, y: a.y, z: a.z }
    }

    /// The sample.
    pub fn acceleration(&self) -> Acceleration {
        Acceleration { linear: Vector3::new(self.x, self.y, self.z) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_and_names_are_unique() {
        for (i, a) in TOPICS.iter().enumerate() {
            for b in &TOPICS[i + 1..] {
                assert!(a.param != b.param && a.name != b.name, "{a:?} and {b:?}");
            }
        }
        assert_eq!(by_name("/phone/gps"), Some(&GPS));
    }

    #[test]
    fn records_are_written_as_before() {
        let record = RotationVector { timestamp_ns: Some(5), x: 0.0, y: 0.0, z: 0.5, w: 0.75, accuracy_rad: None };
        assert_eq!(
            serde_json::to_string(&record).unwrap(),
            r#"{"timestamp_ns":5,"x":0.0,"y":0.0,"z":0.5,"w":0.75,"accuracy_rad":null}"#
        );
        let schema: serde_json::Value = serde_json::from_slice(&RotationVector::schema()).unwrap();
        assert_eq!(schema["title"], "flow.RotationVector");
    }
}
