//! `calibrate.stereo`: chessboard stereo calibration with OpenCV.

use std::io::Write as _;
use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Problems, Sink,
};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::imgproc;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{Cameras, StereoCalibration, matrix, read_intrinsics, values};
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
    /// CALIB_FIX_INTRINSIC: keep `intrinsics` as they are, find only the cameras' relative pose.
    FixIntrinsic,
    /// CALIB_USE_INTRINSIC_GUESS: start from `intrinsics` and refine them.
    UseIntrinsicGuess,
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
            CalibFlag::FixIntrinsic => calib3d::CALIB_FIX_INTRINSIC,
            CalibFlag::UseIntrinsicGuess => calib3d::CALIB_USE_INTRINSIC_GUESS,
        }
    }

    /// Whether the flag starts from given intrinsics.
    fn needs_intrinsics(self) -> bool {
        matches!(self, CalibFlag::FixIntrinsic | CalibFlag::UseIntrinsicGuess)
    }
}

/// Calibrates a stereo rig from views of a chessboard: finds the inner
/// corners in both images (subpixel), keeps only views where the board moved
/// less than `max_motion_px` since the previous frame (a still board cannot be
/// desynchronised: the dissertation's rule), then runs stereoCalibrate and
/// stereoRectify and writes OpenCV's FileStorage YAML (M1 D1 M2 D2 R T R1 R2
/// P1 P2 Q, image size, and the report: rms, epipolar error, views used and
/// rejected, baseline), and both cameras as ROS camera_info YAML beside it
/// (`NAME-left.yaml`, `NAME-right.yaml`). Logs the same report when the
/// stream ends.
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
    /// OpenCV calibration flags: fix_aspect_ratio, zero_tangent_dist, same_focal_length,
    /// rational_model, fix_k3, fix_k4, fix_k5, fix_principal_point, fix_intrinsic, use_intrinsic_guess.
    #[serde(default)]
    pub flags: Vec<CalibFlag>,
    /// Both cameras' intrinsics (M1 D1 M2 D2, from a calibration file or OpenCV's
    /// intrinsics.yml) to start from, with `fix_intrinsic` or `use_intrinsic_guess`:
    /// the usual recipe is to calibrate each camera alone, then the pair with them fixed.
    #[serde(default)]
    pub intrinsics: Option<PathBuf>,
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
        let mut problems = Problems::default();
        problems.merge(crate::output::check(ctx, &self.path, "calibration/stereo.yaml"));
        let starts_from_given = self.flags.iter().any(|f| f.needs_intrinsics());
        match &self.intrinsics {
            Some(path) => {
                problems.require(starts_from_given, || {
                    BuildError::param(
                        "intrinsics",
                        "given intrinsics need `fix_intrinsic` or `use_intrinsic_guess` in `flags`",
                    )
                });
                if let Err(e) = read_intrinsics(&ctx.resolve(path)) {
                    problems.push(BuildError::param("intrinsics", e.to_string()));
                }
            }
            None => problems.require(!starts_from_given, || {
                BuildError::param(
                    "flags",
                    "`fix_intrinsic` and `use_intrinsic_guess` start from `intrinsics`: give the file",
                )
            }),
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let path = ctx.resolve(&self.path);
        let intrinsics = match &self.intrinsics {
            Some(file) => {
                Some(read_intrinsics(&ctx.resolve(file)).map_err(|e| BuildError::param("intrinsics", e.to_string()))?)
            }
            None => None,
        };
        Ok(NodeImpl::Sink(Box::new(Calibrator {
            config: self,
            path,
            intrinsics,
            views: Vec::new(),
            previous: None,
            rejected_moving: 0,
            not_found: 0,
            size: None,
        })))
    }
}

/// Where the ROS camera_info files of calibration `path` go: `rig-left.yaml`
/// and `rig-right.yaml` beside `rig.yaml`.
pub fn camera_info_paths(path: &std::path::Path) -> [PathBuf; 2] {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    ["left", "right"].map(|side| path.with_file_name(format!("{stem}-{side}.yaml")))
}

/// One view: the board's corners in both images.
struct View {
    left: Vector<Point2f>,
    right: Vector<Point2f>,
}

struct Calibrator {
    config: CalibrateStereo,
    path: PathBuf,
    /// M1 D1 M2 D2 to start from.
    intrinsics: Option<[Vec<f64>; 4]>,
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
        let (mut m1, mut d1, mut m2, mut d2) = match &self.intrinsics {
            Some([m1, d1, m2, d2]) => (matrix(m1, 3)?, matrix(d1, 1)?, matrix(m2, 3)?, matrix(d2, 1)?),
            None => (Mat::default(), Mat::default(), Mat::default(), Mat::default()),
        };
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
        let [left_info, right_info] = camera_info_paths(&self.path);
        calibration.write_camera_info(&left_info, &right_info)?;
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
        let _ = writeln!(
            std::io::stderr(),
            "calibration: rms {:.4} px, epipolar error {:.4} px, {} views used ({} moving and {} without the board rejected), baseline {:.4}; written to {} (ROS camera_info: {}, {})",
            report.rms,
            report.epipolar_error,
            report.views_used,
            report.rejected_moving,
            report.not_found,
            report.baseline,
            self.path.display(),
            left_info.display(),
            right_info.display()
        );
        Ok(())
    }
}
