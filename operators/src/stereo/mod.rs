//! Stereo matching: `rectify`, `stereo.bm` (flow's block matcher or OpenCV's)
//! and `stereo.sgbm`, and what they share: the choice of implementation, the
//! matcher node and the density of a disparity map.

pub mod bm;
pub mod pointcloud;
pub mod rectify;
mod remap;
pub mod sgbm;

use std::sync::Arc;

use flow_engine::payload::{Disparity, Image, PixelFormat, StereoPair};
use flow_engine::{
    BuildContext, BuildError, Message, NodeError, Outputs, Payload, PortSpec, PortType, Problems, Transform,
};
use opencv::calib3d::StereoMatcherTrait;
use opencv::core::CV_16SC1;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::cv::{OutputPixels, gray_mat};

/// Which implementation of an operator runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// flow's own: OpenCV's output pixel for pixel, in a fraction of the time
    /// (SIMD where the CPU has it), on the node's share of the cores.
    #[default]
    Native,
    /// OpenCV's, on OpenCV's thread pool.
    Opencv,
}

/// The part of the image a matcher can compute, and what counts as a match.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Window {
    pub min_disparity: i32,
    pub num_disparities: i32,
    pub block_size: i32,
}

impl Window {
    /// Sends `pair`'s disparity map (16-bit fixed point, row-major bytes) with its density.
    pub(crate) fn send(&self, pair: &StereoPair, data: Vec<u8>, out: &mut Outputs) -> Result<(), NodeError> {
        let (width, height) = (pair.left.width(), pair.left.height());
        let density = self.density(&data, width, height);
        let map = Image::packed(width, height, PixelFormat::Gray16, data)?;
        let disparity = Disparity { map, density, left: Some(pair.left.clone()) };
        Ok(out.send(0, Payload::Disparity(Arc::new(disparity)))?)
    }

    /// Percentage of matched pixels over the region the matcher can fill: the
    /// left `min + num − 1` columns have no candidates in the right image, and a
    /// half block is lost at every border.
    pub(crate) fn density(&self, data: &[u8], width: u32, height: u32) -> f32 {
        let half = self.block_size / 2;
        let x0 = (self.min_disparity + self.num_disparities - 1 + half).max(half) as usize;
        let x1 = (width as i32 - half).max(0) as usize;
        let (y0, y1) = (half as usize, (height as i32 - half).max(0) as usize);
        if x0 >= x1 || y0 >= y1 {
            return 0.0;
        }
        // OpenCV marks unmatched pixels with (min_disparity − 1) × 16.
        let invalid = ((self.min_disparity - 1) * 16) as i16;
        let mut matched = 0usize;
        for y in y0..y1 {
            let row = &data[(y * width as usize) * 2..((y + 1) * width as usize) * 2];
            matched +=
                row[x0 * 2..x1 * 2].chunks_exact(2).filter(|p| i16::from_ne_bytes([p[0], p[1]]) > invalid).count();
        }
        100.0 * matched as f32 / ((x1 - x0) * (y1 - y0)) as f32
    }
}

/// The ports of both matchers.
pub(crate) fn matcher_inputs() -> Vec<PortSpec> {
    vec![PortSpec::new("stereo", PortType::Stereo, "Rectified gray stereo pairs")]
}

/// The ports of both matchers.
pub(crate) fn matcher_outputs() -> Vec<PortSpec> {
    vec![PortSpec::new(
        "disparity",
        PortType::Disparity,
        "16-bit fixed-point disparity (×16), its density, the left image",
    )]
}

/// The checks OpenCV would otherwise fail on at the first frame.
pub(crate) fn check_window(window: &Window, problems: &mut Problems) {
    problems.require(window.num_disparities % 16 == 0, || {
        BuildError::param("num_disparities", "`num_disparities` must be a multiple of 16")
    });
    problems.require(window.block_size % 2 == 1, || BuildError::param("block_size", "`block_size` must be odd"));
}

/// A running matcher (StereoBM or StereoSGBM).
pub(crate) struct Matcher<M> {
    pub(crate) matcher: M,
    pub(crate) window: Window,
}

impl<M: StereoMatcherTrait + Send> Transform for Matcher<M> {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("stereo matching takes stereo pairs".into()) };
        let (left, right) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let (width, height) = (pair.left.width(), pair.left.height());
        let data = OutputPixels::new(width, height, 2)
            .fill(CV_16SC1, |disparity| self.matcher.compute(&left, &right, disparity))?;
        self.window.send(pair, data, out)
    }
}

/// Sets how many threads OpenCV's parallel loops use (process-wide; 0 = OpenCV's default).
pub fn set_opencv_threads(threads: i32) -> Result<(), NodeError> {
    Ok(opencv::core::set_num_threads(threads)?)
}

/// Gives OpenCV's parallel loops the node's share of the cores
/// ([`BuildContext::threads`]), so that OpenCV's pool and the engine's
/// workers do not compete for the same cores. The setting is process-wide:
/// every OpenCV node of a run asks for the same.
pub(crate) fn share_cores(ctx: &BuildContext) -> Result<(), BuildError> {
    let threads = i32::try_from(ctx.threads).unwrap_or(i32::MAX);
    set_opencv_threads(threads).map_err(|e| BuildError::new(format!("setting OpenCV's threads: {e}")))
}
