//! `test.pattern`: synthetic stereo frames, until the simulator exists.

use bytes::Bytes;
use flow_engine::payload::{Image, PixelFormat, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec, PortType,
    Source, SourceStatus, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Emits gray stereo pairs of a moving test pattern at `fps` on the dataset
/// clock; the right image is the left one shifted by `disparity` pixels. With
/// `max_skew_ms`, each right image is taken a pseudo-random time (0 to that
/// bound, the same on every run) after its left one, as unsynchronised
/// cameras do, and the pattern has moved on accordingly.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Pattern {
    /// Image width, pixels.
    #[schemars(range(min = 1, max = 16384))]
    pub width: u32,
    /// Image height, pixels.
    #[schemars(range(min = 1, max = 16384))]
    pub height: u32,
    /// How many pairs to send.
    pub frames: u64,
    /// Frame rate of the stamps.
    #[schemars(range(min = 0.001, max = 10000.0))]
    pub fps: f64,
    /// Horizontal shift of the right image, pixels.
    pub disparity: u32,
    /// Largest capture delay of a right image after its left one, ms.
    #[schemars(range(min = 0.0, max = 1000.0))]
    pub max_skew_ms: f64,
}

impl Default for Pattern {
    fn default() -> Self {
        Self { width: 640, height: 360, frames: 90, fps: 30.0, disparity: 8, max_skew_ms: 0.0 }
    }
}

impl BuiltinOperator for Pattern {
    const NAME: &'static str = "test.pattern";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Gray 8-bit stereo pairs")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Source(Box::new(PatternSource { config: self, next: 0 })))
    }
}

struct PatternSource {
    config: Pattern,
    next: u64,
}

impl PatternSource {
    /// The pattern as seen `frames` frame periods into the sequence, moved by `shift` pixels.
    fn image(&self, frames: f64, shift: u32) -> Result<Image, NodeError> {
        let (w, h) = (self.config.width, self.config.height);
        // The pattern drifts 2 px right and 3 px down per frame, so a late
        // right image is also misaligned vertically, as a moving rig's is.
        let drift = (2.0 * frames).round() as u32;
        let drop = (3.0 * frames).round() as u32;
        let pixels: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x + shift + drift, y + drop)))
            .map(|(x, y)| ((x / 16 + y / 16) % 2 * 160) as u8 ^ ((x * 7 + y * 3) % 64) as u8)
            .collect();
        Ok(Image::packed(w, h, PixelFormat::Gray8, Bytes::from(pixels))?)
    }

    /// This frame's right-camera delay, ns: a hash of the frame number, so
    /// every run sees the same skews.
    fn skew_ns(&self) -> i64 {
        let mut x = self.next.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        x ^= x >> 31;
        let unit = (x >> 11) as f64 / (1u64 << 53) as f64;
        (unit * self.config.max_skew_ms * 1e6) as i64
    }
}

impl Source for PatternSource {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        if self.next >= self.config.frames {
            return Ok(SourceStatus::End);
        }
        let skew_ns = self.skew_ns();
        let frame = self.next as f64;
        let skew_frames = skew_ns as f64 * self.config.fps / 1e9;
        let pair = StereoPair {
            left: self.image(frame, self.config.disparity)?,
            right: self.image(frame + skew_frames, 0)?,
            skew_ns: Some(skew_ns),
            geometry: None,
        };
        let stamp = Timestamp::dataset((frame * 1e9 / self.config.fps) as i64);
        out.send_at(0, stamp, Payload::Stereo(Arc::new(pair)))?;
        self.next += 1;
        Ok(SourceStatus::Continue)
    }

    fn expected_messages(&self) -> Option<u64> {
        Some(self.config.frames)
    }
}
