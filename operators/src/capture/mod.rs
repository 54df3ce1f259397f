//! Live stereo capture from two free-running cameras (the dissertation's
//! software sync).
//!
//! [`Camera`] is the seam: `v4l2.stereo` puts V4L2 devices behind it and
//! `test.cameras` simulated ones; everything after it is shared: one capture
//! thread per camera that never waits on the graph ([`rig`]), decoding on
//! threads of its own ([`decode`]), and pairing by the driver's capture
//! timestamps ([`pairing`]).

pub mod decode;
pub mod fake;
pub mod pairing;
pub mod rig;
pub mod v4l2;

use std::time::Duration;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// The pixel format a camera delivers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
pub enum FrameFormat {
    /// Motion JPEG: what cheap USB cameras give at full resolution and frame rate.
    #[default]
    #[serde(rename = "MJPG")]
    Mjpeg,
    /// YUV 4:2:2, interleaved Y0 U Y1 V.
    #[serde(rename = "YUYV")]
    Yuyv,
    /// 8-bit gray.
    #[serde(rename = "GREY")]
    Grey,
}

impl FrameFormat {
    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            FrameFormat::Mjpeg => *b"MJPG",
            FrameFormat::Yuyv => *b"YUYV",
            FrameFormat::Grey => *b"GREY",
        }
    }
}

/// One frame as the camera delivered it, before decoding.
#[derive(Debug, Clone)]
pub struct RawFrame {
    /// Capture time on the engine's clock, ns: from the driver's
    /// CLOCK_MONOTONIC buffer timestamp, not from when the read returned.
    pub stamp_ns: i64,
    /// The driver's frame counter; a gap is frames the driver dropped.
    pub sequence: u64,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Bytes per row for uncompressed formats.
    pub stride: usize,
    /// How `data` is encoded.
    pub format: FrameFormat,
    /// The frame's bytes.
    pub data: Vec<u8>,
}

/// Why a camera gave no frame.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// Nothing arrived within the wait; the camera may still be there.
    #[error("no frame within {0:?}")]
    Timeout(Duration),
    /// The device is gone (unplugged, or its driver failed): the run cannot go on.
    #[error("{0}")]
    Gone(String),
    /// The camera has no more frames (simulated cameras with a set length).
    #[error("the camera's stream ended")]
    Ended,
}

/// A camera the capture rig reads from, one frame at a time.
pub trait Camera: Send {
    /// What to call it in logs and errors: the device path, or a fake's name.
    fn name(&self) -> &str;

    /// Blocks until the next frame, or returns [`CaptureError::Timeout`] after
    /// a short wait (so the capture thread can notice a stop).
    fn next_frame(&mut self) -> Result<RawFrame, CaptureError>;
}
