//! MCAP recording and replay: flow's topics and schemas, shared by
//! `mcap.record`, `mcap.replay` and `flow mcap-info`.
//!
//! Images, GPS fixes, poses and transforms use Foxglove's well-known
//! protobuf schemas, so Foxglove, the `mcap` CLI and any MCAP reader open
//! the files; phone samples use small JSON schemas named `flow.*`.
//! docs/recording.md lists the topics.

pub mod info;
pub mod read;
pub mod record;
pub mod replay;
mod ros2;

use std::time::Duration;

use foxglove::messages::Timestamp as FoxgloveTime;

/// Left camera images.
pub const LEFT: &str = "/camera/left/image";
/// Right camera images (their timestamp is the right capture time).
pub const RIGHT: &str = "/camera/right/image";
/// Single images.
pub const IMAGE: &str = "/camera/image";
/// Estimated poses.
pub const POSE: &str = "/pose";
/// Ground-truth poses.
pub const TRUTH: &str = "/ground_truth/pose";
/// Transforms of the estimated pose, for 3D views.
pub const TF: &str = "/tf";
/// Phone rotation vector.
pub const ORIENTATION: &str = "/phone/rotation_vector";
/// Phone linear acceleration.
pub const ACCELERATION: &str = "/phone/linear_acceleration";
/// Phone GPS.
pub const GPS: &str = "/phone/gps";
/// Density filter verdicts.
pub const VERDICT: &str = "/filter/verdict";
/// True rotation (simulations).
pub const TRUE_ORIENTATION: &str = "/ground_truth/rotation_vector";
/// True linear acceleration (simulations).
pub const TRUE_ACCELERATION: &str = "/ground_truth/linear_acceleration";
/// True position as a fix (simulations).
pub const TRUE_GPS: &str = "/ground_truth/gps";

/// JSON schema of `flow.RotationVector`.
pub const ROTATION_VECTOR_SCHEMA: &str = r#"{"title":"flow.RotationVector","description":"Device-to-world rotation (x east, y north, z up) as a unit quaternion","type":"object","properties":{"timestamp_ns":{"type":"integer"},"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"},"accuracy_rad":{"type":["number","null"]}},"required":["timestamp_ns","x","y","z","w"]}"#;
/// JSON schema of `flow.LinearAcceleration`.
pub const LINEAR_ACCELERATION_SCHEMA: &str = r#"{"title":"flow.LinearAcceleration","description":"Acceleration without gravity in the device's axes, m/s^2","type":"object","properties":{"timestamp_ns":{"type":"integer"},"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}},"required":["timestamp_ns","x","y","z"]}"#;
/// JSON schema of `flow.FrameVerdict`.
pub const VERDICT_SCHEMA: &str = r#"{"title":"flow.FrameVerdict","description":"The density filter's decision about a frame","type":"object","properties":{"frame_seq":{"type":"integer"},"density":{"type":"number"},"kept":{"type":"boolean"},"skew_ms":{"type":["number","null"],"description":"Right minus left capture time, ms, where known"}},"required":["frame_seq","density","kept"]}"#;

/// A stamp in ns as a Foxglove timestamp (stamps before the epoch clamp to 0).
fn foxglove_time(nanos: i64) -> FoxgloveTime {
    let d = Duration::from_nanos(nanos.max(0) as u64);
    FoxgloveTime::new(d.as_secs().min(u32::MAX as u64) as u32, d.subsec_nanos())
}

/// A Foxglove timestamp in ns.
fn nanos(time: &FoxgloveTime) -> i64 {
    time.sec() as i64 * 1_000_000_000 + time.nsec() as i64
}
