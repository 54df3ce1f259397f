//! `stereo.bm`: the block matcher (Konolige) of OpenCV, computed by flow's own
//! implementation (the same disparities, faster) or by OpenCV's.

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    Problems, Transform,
};
use opencv::calib3d::{StereoBM, StereoBMTrait, StereoMatcherTrait};
use opencv::core::{Ptr, Rect};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

pub use crate::block_match::PreFilter;
use crate::block_match::{BlockMatchError, BlockMatchParams, BlockMatcher};
use crate::cv::{gray_mat, gray_view};

use super::{Engine, Matcher, Window, check_window, matcher_inputs, matcher_outputs, share_cores};

/// Computes a disparity map with OpenCV's block matching algorithm (StereoBM)
/// from rectified pairs, and its density (percent of matched pixels over the
/// region BM can fill). Defaults are OpenCV's. BM is far more sensitive to bad
/// rectification (and so to desynchronised pairs) than SGBM, which is why the
/// density filter uses it. `engine` picks flow's implementation (default) or
/// OpenCV's; both give the same disparities.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StereoBm {
    /// Disparity search range, a positive multiple of 16.
    #[schemars(range(min = 16, max = 1024))]
    pub num_disparities: i32,
    /// Matched block side, odd, 5 to 255.
    #[schemars(range(min = 5, max = 255))]
    pub block_size: i32,
    /// Smallest disparity searched.
    pub min_disparity: i32,
    /// Prefilter.
    pub pre_filter_type: PreFilter,
    /// Prefilter window, odd, 5 to 255.
    #[schemars(range(min = 5, max = 255))]
    pub pre_filter_size: i32,
    /// Prefilter output clip, 1 to 63.
    #[schemars(range(min = 1, max = 63))]
    pub pre_filter_cap: i32,
    /// Minimum texture in a block for a match.
    #[schemars(range(min = 0))]
    pub texture_threshold: i32,
    /// Margin, percent, by which the best match must beat the second.
    #[schemars(range(min = 0))]
    pub uniqueness_ratio: i32,
    /// Largest speckle region (px) treated as noise; 0 disables speckle filtering.
    #[schemars(range(min = 0))]
    pub speckle_window_size: i32,
    /// Largest disparity variation within a connected component (with speckle filtering).
    #[schemars(range(min = 0))]
    pub speckle_range: i32,
    /// Largest left-right check difference, px; negative disables the check.
    pub disp12_max_diff: i32,
    /// Smaller block size (OpenCV's `smallerBlockSize`; unused by its CPU implementation).
    #[schemars(range(min = 0))]
    pub smaller_block_size: i32,
    /// Valid region of the left image [x, y, width, height] from stereoRectify (all 0: whole image).
    pub roi1: [i32; 4],
    /// Valid region of the right image.
    pub roi2: [i32; 4],
    /// flow's implementation (`native`) or OpenCV's (`opencv`).
    pub engine: Engine,
    /// Row bands the native matcher computes at once, each on its own thread
    /// (OpenCV's uses OpenCV's thread pool instead); 0: the node's share of
    /// the cores (cores / workers: 2 with one worker on two cores, 1 with two).
    #[schemars(range(min = 0, max = 64))]
    pub threads: usize,
}

impl Default for StereoBm {
    /// OpenCV's defaults, flow's matcher on the node's share of the cores.
    fn default() -> Self {
        Self {
            num_disparities: 64,
            block_size: 21,
            min_disparity: 0,
            pre_filter_type: PreFilter::Xsobel,
            pre_filter_size: 9,
            pre_filter_cap: 31,
            texture_threshold: 10,
            uniqueness_ratio: 15,
            speckle_window_size: 0,
            speckle_range: 0,
            disp12_max_diff: -1,
            smaller_block_size: 0,
            roi1: [0; 4],
            roi2: [0; 4],
            engine: Engine::Native,
            threads: 0,
        }
    }
}

impl BuiltinOperator for StereoBm {
    const NAME: &'static str = "stereo.bm";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        matcher_inputs()
    }

    fn outputs() -> Vec<PortSpec> {
        matcher_outputs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        check_window(&self.window(), &mut problems);
        problems.require(self.pre_filter_size % 2 == 1, || {
            BuildError::param("pre_filter_size", "`pre_filter_size` must be odd")
        });
        problems.require(self.threads <= 64, || BuildError::param("threads", "`threads` must be at most 64"));
        problems.finish()?;
        if self.engine == Engine::Native {
            if self.disp12_max_diff >= 0 {
                return Err(BuildError::param(
                    "disp12_max_diff",
                    "the left-right check needs `engine = \"opencv\"`: OpenCV's reads costs it never computed \
                     for unmatched pixels, so no other matcher can give its results",
                ));
            }
            return match self.block_match_params().check() {
                Err(e @ BlockMatchError::Param { name, .. }) => Err(BuildError::param(name, e.to_string())),
                Err(e) => Err(BuildError::new(e.to_string())),
                Ok(()) => Ok(()),
            };
        }
        Ok(())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        share_cores(ctx)?;
        let window = self.window();
        if self.engine == Engine::Native {
            let threads = if self.threads == 0 { ctx.threads } else { self.threads };
            let matcher =
                BlockMatcher::new(self.block_match_params(), threads).map_err(|e| BuildError::new(e.to_string()))?;
            return Ok(NodeImpl::Transform(Box::new(NativeMatcher { matcher, window })));
        }
        let matcher = self.matcher().map_err(|e| BuildError::new(format!("OpenCV refused the parameters: {e}")))?;
        Ok(NodeImpl::Transform(Box::new(Matcher { matcher, window })))
    }
}

/// `stereo.bm` with flow's matcher.
struct NativeMatcher {
    matcher: BlockMatcher,
    window: Window,
}

impl Transform for NativeMatcher {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("stereo matching takes stereo pairs".into()) };
        let (left, right) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let (width, height) = (pair.left.width(), pair.left.height());
        let mut disparity = vec![0i16; width as usize * height as usize];
        self.matcher.compute(gray_view(&left)?, gray_view(&right)?, &mut disparity).map_err(|e| e.to_string())?;
        let data = disparity.iter().flat_map(|d| d.to_ne_bytes()).collect();
        self.window.send(pair, data, out)
    }
}

impl StereoBm {
    /// The parameters flow's matcher takes from this node's.
    pub fn block_match_params(&self) -> BlockMatchParams {
        BlockMatchParams {
            min_disparity: self.min_disparity,
            num_disparities: self.num_disparities,
            block_size: self.block_size,
            pre_filter: self.pre_filter_type,
            pre_filter_size: self.pre_filter_size,
            pre_filter_cap: self.pre_filter_cap,
            texture_threshold: self.texture_threshold,
            uniqueness_ratio: self.uniqueness_ratio,
            speckle_window_size: self.speckle_window_size,
            speckle_range: self.speckle_range,
            roi1: self.roi1,
            roi2: self.roi2,
        }
    }

    fn window(&self) -> Window {
        Window { min_disparity: self.min_disparity, num_disparities: self.num_disparities, block_size: self.block_size }
    }

    fn matcher(&self) -> opencv::Result<Ptr<StereoBM>> {
        let rect = |r: [i32; 4]| Rect::new(r[0], r[1], r[2], r[3]);
        let mut bm = StereoBM::create(self.num_disparities, self.block_size)?;
        bm.set_min_disparity(self.min_disparity)?;
        bm.set_pre_filter_type(match self.pre_filter_type {
            PreFilter::NormalizedResponse => opencv::calib3d::StereoBM_PREFILTER_NORMALIZED_RESPONSE,
            PreFilter::Xsobel => opencv::calib3d::StereoBM_PREFILTER_XSOBEL,
        })?;
        bm.set_pre_filter_size(self.pre_filter_size)?;
        bm.set_pre_filter_cap(self.pre_filter_cap)?;
        bm.set_texture_threshold(self.texture_threshold)?;
        bm.set_uniqueness_ratio(self.uniqueness_ratio)?;
        bm.set_speckle_window_size(self.speckle_window_size)?;
        bm.set_speckle_range(self.speckle_range)?;
        bm.set_disp12_max_diff(self.disp12_max_diff)?;
        bm.set_smaller_block_size(self.smaller_block_size)?;
        bm.set_roi1(rect(self.roi1))?;
        bm.set_roi2(rect(self.roi2))?;
        Ok(bm)
    }
}
