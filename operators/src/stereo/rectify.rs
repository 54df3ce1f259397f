//! `rectify`: undistorts and rectifies stereo pairs with a calibration's maps.

use std::path::PathBuf;
use std::sync::Arc;

use flow_engine::payload::{Image, PixelFormat, StereoGeometry, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Transform,
};
use opencv::core::{BORDER_CONSTANT, CV_16SC2, Mat, Scalar, Size};
use opencv::{calib3d, imgproc};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Engine;
use super::remap::{BilinearMap, accelerated};
use crate::block_match::GrayView;
use crate::calib::{StereoCalibration, matrix};
use crate::cv::{OutputPixels, mat_type, plain_mat};

/// Interpolation of the remap.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// Nearest neighbour: fastest.
    Nearest,
    /// Bilinear: OpenCV's usual choice.
    #[default]
    Linear,
    /// Bicubic.
    Cubic,
}

/// Undistorts and rectifies stereo pairs with a stereo calibration (OpenCV's
/// FileStorage YAML, as `calibrate.stereo` writes it; OpenCV's stereo
/// sample's intrinsics.yml + extrinsics.yml; or a ROS camera_info pair). The maps are computed
/// once, in OpenCV's fixed-point form; each frame is then only two remaps (flow's
/// for bilinear gray images on CPUs with AVX-512, the same pixels as OpenCV's in a
/// quarter of the time). `scale` below 1 downsizes the output (the
/// projections are scaled with it).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Rectify {
    /// The calibration file (OpenCV YAML), or the left camera's ROS camera_info YAML with
    /// `right_camera_info`; relative paths resolve from the graph file's folder.
    pub calibration: PathBuf,
    /// The right camera's ROS camera_info YAML, when `calibration` is the left one's.
    #[serde(default)]
    pub right_camera_info: Option<PathBuf>,
    /// OpenCV's stereo sample's extrinsics.yml (R T R1 R2 P1 P2 Q), when `calibration` is its intrinsics.yml (M1 D1 M2 D2).
    #[serde(default)]
    pub extrinsics: Option<PathBuf>,
    /// The calibration's image size `[width, height]`, for files that do not store it (OpenCV's stereo sample's).
    #[serde(default)]
    pub image_size: Option<[u32; 2]>,
    /// Output size relative to the calibration's image size.
    #[serde(default = "one")]
    #[schemars(range(min = 0.05, max = 1.0))]
    pub scale: f64,
    /// Interpolation.
    #[serde(default)]
    pub interpolation: Interpolation,
    /// flow's remap (`native`: bilinear gray images with AVX-512; others go to OpenCV's) or OpenCV's (`opencv`).
    #[serde(default)]
    pub engine: Engine,
}

fn one() -> f64 {
    1.0
}

impl BuiltinOperator for Rectify {
    const NAME: &'static str = "rectify";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Raw gray stereo pairs")]
    }

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Rectified pairs: corresponding points share a row")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        self.load(ctx).map(|_| ())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        super::share_cores(ctx)?;
        let calibration = self.load(ctx)?;
        let native = self.engine == Engine::Native && self.interpolation == Interpolation::Linear;
        let maps = Maps::new(&calibration, self.scale, native)
            .map_err(|e| BuildError::new(format!("computing the rectification maps: {e}")))?;
        let interpolation = match self.interpolation {
            Interpolation::Nearest => imgproc::INTER_NEAREST,
            Interpolation::Linear => imgproc::INTER_LINEAR,
            Interpolation::Cubic => imgproc::INTER_CUBIC,
        };
        let (f, cu, cv, baseline_m) = calibration.rectified();
        let s = self.scale;
        let geometry = StereoGeometry { focal_px: f * s, cu: cu * s, cv: cv * s, baseline_m };
        Ok(NodeImpl::Transform(Box::new(Rectifier {
            maps,
            interpolation,
            input_size: calibration.cameras.image_size,
            geometry,
        })))
    }
}

impl Rectify {
    fn load(&self, ctx: &BuildContext) -> Result<StereoCalibration, BuildError> {
        let calibration = ctx.resolve(&self.calibration);
        let loaded = match (&self.right_camera_info, &self.extrinsics) {
            (Some(_), Some(_)) => {
                return Err(BuildError::param(
                    "extrinsics",
                    "give either `right_camera_info` (ROS) or `extrinsics` (OpenCV), not both",
                ));
            }
            (Some(right), None) => StereoCalibration::read_ros_pair(&calibration, &ctx.resolve(right)),
            (None, Some(extrinsics)) => {
                if self.image_size.is_some_and(|[w, h]| w == 0 || h == 0) {
                    return Err(BuildError::param(
                        "image_size",
                        "the image size must be [WIDTH, HEIGHT], both above 0",
                    ));
                }
                let size = self.image_size.map(|[w, h]| (w, h));
                StereoCalibration::read_split(&calibration, &ctx.resolve(extrinsics), size)
            }
            (None, None) => StereoCalibration::read(&calibration),
        };
        loaded.map_err(|e| BuildError::param("calibration", e.to_string()))
    }
}

/// One camera's fixed-point remap tables: OpenCV's, and flow's copy of them.
struct CameraMap {
    opencv: (Mat, Mat),
    native: Option<BilinearMap>,
}

/// Both cameras' remap tables.
struct Maps {
    left: CameraMap,
    right: CameraMap,
    size: Size,
}

impl Maps {
    /// The tables for output `scale`; with `native`, flow's copies too.
    fn new(c: &StereoCalibration, scale: f64, native: bool) -> opencv::Result<Self> {
        let size = Size::new(
            (c.cameras.image_size.0 as f64 * scale).round() as i32,
            (c.cameras.image_size.1 as f64 * scale).round() as i32,
        );
        let scaled =
            |p: &[f64]| -> Vec<f64> { p.iter().enumerate().map(|(i, v)| if i < 8 { v * scale } else { *v }).collect() };
        let map = |m: &[f64], d: &[f64], r: &[f64], p: &[f64]| -> opencv::Result<CameraMap> {
            let (mut map1, mut map2) = (Mat::default(), Mat::default());
            let distortion = matrix(d, 1)?;
            calib3d::init_undistort_rectify_map(
                &matrix(m, 3)?,
                &distortion,
                &matrix(r, 3)?,
                &matrix(&scaled(p), 3)?,
                size,
                CV_16SC2,
                &mut map1,
                &mut map2,
            )?;
            let native = if native { Some(BilinearMap::from_opencv(&map1, &map2)?) } else { None };
            Ok(CameraMap { opencv: (map1, map2), native })
        };
        Ok(Self {
            left: map(&c.cameras.m1, &c.cameras.d1, &c.r1, &c.p1)?,
            right: map(&c.cameras.m2, &c.cameras.d2, &c.r2, &c.p2)?,
            size,
        })
    }
}

struct Rectifier {
    maps: Maps,
    interpolation: i32,
    input_size: (u32, u32),
    geometry: StereoGeometry,
}

impl Rectifier {
    fn remap(&self, image: &Image, map: &CameraMap) -> Result<Image, NodeError> {
        let (w, h) = (self.maps.size.width as u32, self.maps.size.height as u32);
        let source = GrayView {
            data: image.data(),
            width: image.width() as usize,
            height: image.height() as usize,
            stride: image.stride(),
        };
        if let Some(native) =
            map.native.as_ref().filter(|_| image.format() == PixelFormat::Gray8 && accelerated(&source))
        {
            let mut pixels = vec![0; w as usize * h as usize];
            native.apply(source, &mut pixels);
            return Ok(Image::packed(w, h, PixelFormat::Gray8, pixels)?);
        }
        // Colour stays colour (point clouds are coloured from it); matching converts to gray itself.
        let (src, format) = plain_mat(image)?;
        let (map1, map2) = &map.opencv;
        let pixels = OutputPixels::new(w, h, format.bytes_per_pixel()).fill(mat_type(format), |dst| {
            imgproc::remap(&src, dst, map1, map2, self.interpolation, BORDER_CONSTANT, Scalar::all(0.0))
        })?;
        Ok(Image::packed(w, h, format, pixels)?)
    }
}

impl Transform for Rectifier {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("rectify takes stereo pairs".into()) };
        let size = (pair.left.width(), pair.left.height());
        if size != self.input_size {
            return Err(format!(
                "the images are {}x{} but the calibration is for {}x{}: calibrate at the capture size",
                size.0, size.1, self.input_size.0, self.input_size.1
            )
            .into());
        }
        let rectified = StereoPair {
            left: self.remap(&pair.left, &self.maps.left)?,
            right: self.remap(&pair.right, &self.maps.right)?,
            skew_ns: pair.skew_ns,
            geometry: Some(self.geometry),
        };
        Ok(out.send(0, Payload::Stereo(Arc::new(rectified)))?)
    }
}
