//! `stereo.sgbm`: OpenCV's semi-global block matcher (Hirschmüller), every parameter exposed.

use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, Problems};
use opencv::calib3d::StereoSGBM;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{Matcher, Window, check_window, matcher_inputs, matcher_outputs};

/// SGBM's cost aggregation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum SgbmMode {
    /// 5 directions, single pass (MODE_SGBM), OpenCV's default.
    #[default]
    Sgbm,
    /// The full 8-direction algorithm (MODE_HH): slower, more memory.
    Hh,
    /// 3-way parallel (MODE_SGBM_3WAY): fastest.
    Sgbm3way,
    /// 4 directions (MODE_HH4).
    Hh4,
}

/// Computes a disparity map with OpenCV's StereoSGBM from rectified gray
/// pairs, and its density. Defaults are OpenCV's `StereoSGBM::create`'s; the
/// usual choice of smoothness penalties is p1 = 8·block², p2 = 32·block².
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StereoSgbm {
    /// Smallest disparity searched.
    pub min_disparity: i32,
    /// Disparity search range, a positive multiple of 16.
    #[schemars(range(min = 16, max = 1024))]
    pub num_disparities: i32,
    /// Matched block side, odd, usually 3 to 11.
    #[schemars(range(min = 1, max = 255))]
    pub block_size: i32,
    /// Penalty on disparity changes of ±1 between neighbours.
    #[schemars(range(min = 0))]
    pub p1: i32,
    /// Penalty on larger disparity changes; must exceed `p1`.
    #[schemars(range(min = 0))]
    pub p2: i32,
    /// Largest left-right check difference, px; negative disables the check.
    pub disp12_max_diff: i32,
    /// Prefilter clip.
    #[schemars(range(min = 0, max = 63))]
    pub pre_filter_cap: i32,
    /// Margin, percent, by which the best match must beat the second.
    #[schemars(range(min = 0))]
    pub uniqueness_ratio: i32,
    /// Largest speckle region (px) treated as noise; 0 disables speckle filtering.
    #[schemars(range(min = 0))]
    pub speckle_window_size: i32,
    /// Largest disparity variation within a connected component.
    #[schemars(range(min = 0))]
    pub speckle_range: i32,
    /// Cost aggregation.
    pub mode: SgbmMode,
}

impl Default for StereoSgbm {
    fn default() -> Self {
        Self {
            min_disparity: 0,
            num_disparities: 16,
            block_size: 3,
            p1: 0,
            p2: 0,
            disp12_max_diff: 0,
            pre_filter_cap: 0,
            uniqueness_ratio: 0,
            speckle_window_size: 0,
            speckle_range: 0,
            mode: SgbmMode::Sgbm,
        }
    }
}

impl StereoSgbm {
    fn window(&self) -> Window {
        Window { min_disparity: self.min_disparity, num_disparities: self.num_disparities, block_size: self.block_size }
    }
}

impl BuiltinOperator for StereoSgbm {
    const NAME: &'static str = "stereo.sgbm";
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
        problems.require(self.p2 >= self.p1, || BuildError::param("p2", "`p2` must be at least `p1`"));
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        super::share_cores(ctx)?;
        let mode = match self.mode {
            SgbmMode::Sgbm => opencv::calib3d::StereoSGBM_MODE_SGBM,
            SgbmMode::Hh => opencv::calib3d::StereoSGBM_MODE_HH,
            SgbmMode::Sgbm3way => opencv::calib3d::StereoSGBM_MODE_SGBM_3WAY,
            SgbmMode::Hh4 => opencv::calib3d::StereoSGBM_MODE_HH4,
        };
        let matcher = StereoSGBM::create(
            self.min_disparity,
            self.num_disparities,
            self.block_size,
            self.p1,
            self.p2,
            self.disp12_max_diff,
            self.pre_filter_cap,
            self.uniqueness_ratio,
            self.speckle_window_size,
            self.speckle_range,
            mode,
        )
        .map_err(|e| BuildError::new(format!("OpenCV refused the parameters: {e}")))?;
        Ok(NodeImpl::Transform(Box::new(Matcher { matcher, window: self.window() })))
    }
}
