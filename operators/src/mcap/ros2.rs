//! The ROS 2 messages `mcap.replay` understands, in CDR (the encoding ROS 2
//! bags stored as MCAP use). Field order and types follow the `.msg` files.

use flow_engine::payload::{Acceleration, Orientation};
use nalgebra::{Quaternion as NaQuaternion, UnitQuaternion, Vector3 as Vector3Na};
use serde::Deserialize;

/// builtin_interfaces/msg/Time
#[derive(Debug, Deserialize)]
pub(super) struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub(super) fn nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

/// std_msgs/msg/Header
#[derive(Debug, Deserialize)]
pub(super) struct Header {
    pub stamp: Time,
    #[allow(dead_code)] // part of the wire format
    pub frame_id: String,
}

/// sensor_msgs/msg/Image
#[derive(Debug, Deserialize)]
pub(super) struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// sensor_msgs/msg/CompressedImage
#[derive(Debug, Deserialize)]
pub(super) struct CompressedImage {
    pub header: Header,
    #[allow(dead_code)] // the image's own bytes say what they are
    pub format: String,
    pub data: Vec<u8>,
}

/// geometry_msgs/msg/Quaternion
#[derive(Debug, Deserialize)]
pub(super) struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// geometry_msgs/msg/Vector3
#[derive(Debug, Deserialize)]
pub(super) struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// sensor_msgs/msg/Imu
#[derive(Debug, Deserialize)]
#[allow(dead_code)] // rates are part of the wire format
pub(super) struct Imu {
    pub header: Header,
    pub orientation: Quaternion,
    pub orientation_covariance: [f64; 9],
    pub angular_velocity: Vector3,
    pub angular_velocity_covariance: [f64; 9],
    pub linear_acceleration: Vector3,
    pub linear_acceleration_covariance: [f64; 9],
}

/// sensor_msgs/msg/RegionOfInterest
#[derive(Debug, Deserialize)]
#[allow(dead_code)] // part of the wire format
pub(super) struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// sensor_msgs/msg/CameraInfo
#[derive(Debug, Deserialize)]
#[allow(dead_code)] // part of the wire format
pub(super) struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// sensor_msgs/msg/NavSatStatus
#[derive(Debug, Deserialize)]
#[allow(dead_code)] // part of the wire format
pub(super) struct NavSatStatus {
    pub status: i8,
    pub service: u16,
}

/// sensor_msgs/msg/NavSatFix
#[derive(Debug, Deserialize)]
#[allow(dead_code)] // part of the wire format
pub(super) struct NavSatFix {
    pub header: Header,
    pub status: NavSatStatus,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub position_covariance: [f64; 9],
    pub position_covariance_type: u8,
}

impl Imu {
    /// What ROS calls standard gravity, m/s² (accelerometers in `Imu` include it).
    const GRAVITY: f64 = 9.80665;

    /// The orientation (IMU → world, as Android's rotation vector) and the
    /// acceleration with gravity taken out, in the IMU's axes; `None` where
    /// the message says it has no orientation (`orientation_covariance[0] =
    /// -1`), and no acceleration where it has none.
    pub(super) fn gravity_free(&self) -> Option<(Orientation, Option<Acceleration>)> {
        let q = &self.orientation;
        // -1: ROS's "no orientation"; a NaN or zero quaternion is none either.
        if self.orientation_covariance[0] == -1.0 || ![q.w, q.x, q.y, q.z].iter().all(|v| v.is_finite()) {
            return None;
        }
        let rotation = UnitQuaternion::try_new(NaQuaternion::new(q.w, q.x, q.y, q.z), 1e-9)?;
        let variance = [0, 4, 8].map(|i| self.orientation_covariance[i]).into_iter().fold(0.0, f64::max);
        let accuracy_rad = (variance > 0.0).then(|| variance.sqrt());
        let acceleration = (self.linear_acceleration_covariance[0] != -1.0).then(|| {
            let a = &self.linear_acceleration;
            let gravity = rotation.inverse() * Vector3Na::new(0.0, 0.0, Self::GRAVITY);
            Acceleration { linear: Vector3Na::new(a.x, a.y, a.z) - gravity }
        });
        Some((Orientation { rotation, accuracy_rad }, acceleration))
    }
}

impl NavSatStatus {
    /// `status` of a message without a fix.
    pub(super) const NO_FIX: i8 = -1;
}

/// Decodes a CDR message (with its 4-byte encapsulation header).
pub(super) fn decode<'de, T: Deserialize<'de>>(data: &'de [u8]) -> Result<T, cdr::Error> {
    cdr::deserialize(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu(orientation: [f64; 4], covariance: f64) -> Imu {
        let [w, x, y, z] = orientation;
        let header = Header { stamp: Time { sec: 0, nanosec: 0 }, frame_id: String::new() };
        Imu {
            header,
            orientation: Quaternion { x, y, z, w },
            orientation_covariance: [covariance, 0.0, 0.0, 0.0, covariance, 0.0, 0.0, 0.0, covariance],
            angular_velocity: Vector3 { x: 0.0, y: 0.0, z: 0.0 },
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration: Vector3 { x: 0.0, y: 0.0, z: 9.80665 },
            linear_acceleration_covariance: [0.0; 9],
        }
    }

    #[test]
    fn imu_samples_without_a_usable_orientation_are_none() {
        let (orientation, acceleration) = imu([1.0, 0.0, 0.0, 0.0], 0.01).gravity_free().unwrap();
        assert!((orientation.accuracy_rad.unwrap() - 0.1).abs() < 1e-12);
        assert!(acceleration.unwrap().linear.norm() < 1e-12, "a still IMU, gravity taken out");
        assert!(imu([1.0, 0.0, 0.0, 0.0], -1.0).gravity_free().is_none(), "ROS's no orientation");
        assert!(imu([f64::NAN, 0.0, 0.0, 0.0], 0.0).gravity_free().is_none(), "NaN");
        assert!(imu([0.0; 4], 0.0).gravity_free().is_none(), "a zero quaternion");
    }
}
