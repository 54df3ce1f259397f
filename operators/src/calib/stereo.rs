//! `calibrate.stereo`: chessboard stereo calibration with OpenCV.

use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::imgproc;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{Cameras, StereoCalibration, values};
use crate::cv::gray_mat;

/// OpenCV calibration flags `calibrate.stereo` accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CalibFlag {
    /// CALIB_FIX_ASPECT_RATIO.
    FixAspectRatio,
    /// CALIB_ZERO_TANGENT_DIST.
    ZeroTangentDist,
    /// CALIB_SAME_FOCAL_LENGTH.
    SameFocalLength,
    /// CALIB_RATIONAL_MODEL (k4-k6).
    RationalModel,
    /// CALIB_FIX_K3.
    FixK3,
    /// CALIB_FIX_K4.
    FixK4,
    /// CALIB_FIX_K5.
    FixK5,
    /// CALIB_FIX_PRINCIPAL_POINT.
    FixPrincipalPoint,
}

impl CalibFlag {
    fn bits(self) -> i32 {
        match self {
            CalibFlag::FixAspectRatio => calib3d::CALIB_FIX_ASPECT_RATIO,
            CalibFlag::ZeroTangentDist => calib3d::CALIB_ZERO_TANGENT_DIST,
            CalibFlag::SameFocalLength => calib3d::CALIB_SAME_FOCAL_LENGTH,
            CalibFlag::RationalModel => calib3d::CALIB_RATIONAL_MODEL,
            CalibFlag::FixK3 => calib3d::CALIB_FIX_K3,
            CalibFlag::FixK4 => calib3d::CALIB_FIX_K4,
            CalibFlag::FixK5 => calib3d::CALIB_FIX_K5,
            CalibFlag::FixPrincipalPoint => calib3d::CALIB_FIX_PRINCIPAL_POINT,
        }
    }
}

/// Calibrates a stereo rig from views of a chessboard: finds the inner
/// corners in both images (subpixel), keeps only views where the board moved
/// less than `max_motion_px` since the previous frame (a still board cannot be
/// desynchronised: the dissertation's rule), then runs stereoCalibrate and
/// stereoRectify and writes OpenCV's FileStorage YAML (M1 D1 M2 D2 R T R1 R2
/// P1 P2 Q, image size, and the report: rms, epipolar error, views used and
/// rejected, baseline). Logs the same report when the stream ends.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateStereo {
    /// Where to write the calibration; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// Inner corners along the board's width.
    #[serde(default = "default_cols")]
    #[schemars(range(min = 2, max = 100))]
    pub board_cols: i32,
    /// Inner corners along the board's height.
    #[serde(default = "default_rows")]
    #[schemars(range(min = 2, max = 100))]
    pub board_rows: i32,
    /// Side of a square, m (the unit of T and of the baseline).
    #[serde(default = "default_square")]
    #[schemars(range(min = 0.0001, max = 10.0))]
    pub square_m: f64,
    /// Largest corner motion since the previous frame for a view to count, px; 0 accepts every view (still images).
    #[serde(default = "default_motion")]
    #[schemars(range(min = 0.0))]
    pub max_motion_px: f64,
    /// At most this many views are used, spread evenly over the accepted ones.
    #[serde(default = "default_views")]
    #[schemars(range(min = 3, max = 1000))]
    pub max_views: usize,
    /// OpenCV calibration flags.
    #[serde(default)]
    pub flags: Vec<CalibFlag>,
    /// stereoRectify's alpha: 0 keeps only valid pixels, 1 keeps every source pixel, -1 OpenCV's default.
    #[serde(default)]
    #[schemars(range(min = -1.0, max = 1.0))]
    pub alpha: f64,
}

fn default_cols() -> i32 {
    9
}
fn default_rows() -> i32 {
    6
}
fn default_square() -> f64 {
    0.025
}
fn default_motion() -> f64 {
    1.0
}
fn default_views() -> usize {
    40
}

impl BuiltinOperator for CalibrateStereo {
    const NAME: &'static str = "calibrate.stereo";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Raw stereo pairs showing the chessboard")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        crate::output::check(ctx, &self.path, "calibration/stereo.yaml")
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let path = ctx.resolve(&self.path);
        Ok(NodeImpl::Sink(Box::new(Calibrator {
            config: self,
            path,
            views: Vec::new(),
            previous: None,
            rejected_moving: 0,
            not_found: 0,
            size: None,
        })))
    }
}

/// One view: the board's corners in both images.
struct View {
    left: Vector<Point2f>,
    right: Vector<Point2f>,
}

struct Calibrator {
    config: CalibrateStereo,
    path: PathBuf,
    views: Vec<View>,
    previous: Option<Vector<Point2f>>,
    rejected_moving: u64,
    not_found: u64,
    size: Option<Size>,
}

/// The calibration's quality figures.
#[derive(Debug, Clone, Copy)]
pub struct Report {
    /// RMS reprojection error, px.
    pub rms: f64,
    /// Mean distance of a corner to its epipolar line, px.
    pub epipolar_error: f64,
    /// Views used.
    pub views_used: usize,
    /// Views rejected because the board moved.
    pub rejected_moving: u64,
    /// Frames where the board was not found in both images.
    pub not_found: u64,
    /// Distance between the camera centres, in the units of `square_m`.
    pub baseline: f64,
}

impl Calibrator {
    fn corners(
        &self,
        image: &(impl opencv::core::ToInputArray + opencv::prelude::MatTraitConst),
    ) -> Result<Option<Vector<Point2f>>, NodeError> {
        let pattern = Size::new(self.config.board_cols, self.config.board_rows);
        let mut corners = Vector::<Point2f>::new();
        let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
        if !calib3d::find_chessboard_corners(image, pattern, &mut corners, flags)? {
            return Ok(None);
        }
        let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 30, 0.01)?;
        imgproc::corner_sub_pix(image, &mut corners, Size::new(11, 11), Size::new(-1, -1), criteria)?;
        Ok(Some(corners))
    }

    fn calibrate(&self) -> Result<(StereoCalibration, Report), NodeError> {
        let size = self.size.ok_or("calibrate.stereo saw no frames")?;
        if self.views.len() < 3 {
            return Err(format!(
                "only {} usable views of the {}x{} board (not found in {} frames, moving in {}): at least 3 are needed",
                self.views.len(),
                self.config.board_cols,
                self.config.board_rows,
                self.not_found,
                self.rejected_moving
            )
            .into());
        }
        let step = (self.views.len() as f64 / self.config.max_views as f64).max(1.0);
        let chosen: Vec<&View> =
            (0..self.config.max_views.min(self.views.len())).map(|i| &self.views[(i as f64 * step) as usize]).collect();
        let board: Vector<Point3f> = (0..self.config.board_rows)
            .flat_map(|y| (0..self.config.board_cols).map(move |x| (x, y)))
            .map(|(x, y)| {
                Point3f::new(x as f32 * self.config.square_m as f32, y as f32 * self.config.square_m as f32, 0.0)
            })
            .collect();
        let objects: Vector<Vector<Point3f>> = chosen.iter().map(|_| board.clone()).collect();
        let lefts: Vector<Vector<Point2f>> = chosen.iter().map(|v| v.left.clone()).collect();
        let rights: Vector<Vector<Point2f>> = chosen.iter().map(|v| v.right.clone()).collect();
        let (mut m1, mut d1, mut m2, mut d2) = (Mat::default(), Mat::default(), Mat::default(), Mat::default());
        let (mut r, mut t, mut e, mut f) = (Mat::default(), Mat::default(), Mat::default(), Mat::default());
        let flags = self.config.flags.iter().fold(0, |bits, flag| bits | flag.bits());
        let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 100, 1e-5)?;
        let rms = calib3d::stereo_calibrate(
            &objects, &lefts, &rights, &mut m1, &mut d1, &mut m2, &mut d2, size, &mut r, &mut t, &mut e, &mut f, flags,
            criteria,
        )?;
        let epipolar_error = epipolar_error(&lefts, &rights, &m1, &d1, &m2, &d2, &f)?;
        let cameras = Cameras {
            image_size: (size.width as u32, size.height as u32),
            m1: values(&m1)?,
            d1: values(&d1)?,
            m2: values(&m2)?,
            d2: values(&d2)?,
            r: values(&r)?,
            t: values(&t)?,
        };
        let calibration = StereoCalibration::rectify(cameras, self.config.alpha)?;
        let baseline = calibration.cameras.t.iter().map(|v| v * v).sum::<f64>().sqrt();
        let report = Report {
            rms,
            epipolar_error,
            views_used: chosen.len(),
            rejected_moving: self.rejected_moving,
            not_found: self.not_found,
            baseline,
        };
        Ok((calibration, report))
    }
}

/// Mean distance of each corner to the epipolar line of its partner (both directions), px.
fn epipolar_error(
    lefts: &Vector<Vector<Point2f>>,
    rights: &Vector<Vector<Point2f>>,
    m1: &Mat,
    d1: &Mat,
    m2: &Mat,
    d2: &Mat,
    f: &Mat,
) -> opencv::Result<f64> {
    let (mut total, mut count) = (0.0, 0usize);
    for (left, right) in lefts.iter().zip(rights.iter()) {
        // Undistort into pixel coordinates (P = M) so the lines are straight.
        let (mut ul, mut ur) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        calib3d::undistort_points(&left, &mut ul, m1, d1, &opencv::core::no_array(), m1)?;
        calib3d::undistort_points(&right, &mut ur, m2, d2, &opencv::core::no_array(), m2)?;
        let (mut lines_right, mut lines_left) =
            (Vector::<opencv::core::Point3f>::new(), Vector::<opencv::core::Point3f>::new());
        calib3d::compute_correspond_epilines(&ul, 1, f, &mut lines_right)?;
        calib3d::compute_correspond_epilines(&ur, 2, f, &mut lines_left)?;
        for i in 0..ul.len() {
            let (pl, pr, ll, lr) = (ul.get(i)?, ur.get(i)?, lines_left.get(i)?, lines_right.get(i)?);
            total += (pr.x * lr.x + pr.y * lr.y + lr.z).abs() as f64 + (pl.x * ll.x + pl.y * ll.y + ll.z).abs() as f64;
            count += 2;
        }
    }
    Ok(total / count.max(1) as f64)
}

impl Sink for Calibrator {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("calibrate.stereo takes stereo pairs".into()) };
        let (left, right) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let size = Size::new(pair.left.width() as i32, pair.left.height() as i32);
        if *self.size.get_or_insert(size) != size {
            let first = self.size.expect("set above");
            return Err(format!(
                "a {}x{} pair among {}x{} ones: every view must have the capture size",
                size.width, size.height, first.width, first.height
            )
            .into());
        }
        let (Some(l), Some(r)) = (self.corners(&left)?, self.corners(&right)?) else {
            self.not_found += 1;
            self.previous = None;
            return Ok(());
        };
        let still = match (&self.previous, self.config.max_motion_px) {
            (_, limit) if limit <= 0.0 => true,
            (Some(previous), limit) => previous
                .iter()
                .zip(l.iter())
                .all(|(a, b)| ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() as f64 <= limit),
            (None, _) => false,
        };
        self.previous = Some(l.clone());
        if still {
            self.views.push(View { left: l, right: r });
        } else {
            self.rejected_moving += 1;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        let (calibration, report) = self.calibrate()?;
        let lines = [
            ("rms", report.rms),
            ("epipolar_error", report.epipolar_error),
            ("views_used", report.views_used as f64),
            ("views_rejected_moving", report.rejected_moving as f64),
            ("frames_without_board", report.not_found as f64),
            ("baseline", report.baseline),
        ];
        calibration.write(&self.path, &lines)?;
        tracing::info!(
            path = %self.path.display(),
            rms = report.rms,
            epipolar_error = report.epipolar_error,
            views_used = report.views_used,
            rejected_moving = report.rejected_moving,
            not_found = report.not_found,
            baseline = report.baseline,
            "stereo calibration written"
        );
        eprintln!(
            "calibration: rms {:.4} px, epipolar error {:.4} px, {} views used ({} moving and {} without the board rejected), baseline {:.4}; written to {}",
            report.rms,
            report.epipolar_error,
            report.views_used,
            report.rejected_moving,
            report.not_found,
            report.baseline,
            self.path.display()
        );
        Ok(())
    }
}
