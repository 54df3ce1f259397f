//! `vo.stereo`: stereo visual odometry on rectified pairs.
//!
//! Each frame: track the previous frame's features into the new left image
//! (checked forward and backward), find them again in the new right image,
//! estimate the motion that best explains where the previous frame's 3D
//! points are now seen (RANSAC + Gauss-Newton, [`motion`]), and top the
//! tracks up with fresh corners where the grid has room ([`tracker`]).

mod fading;
mod lucas_kanade;
pub mod motion;
pub mod offset;
pub mod skew;
pub mod tracker;

use std::path::PathBuf;
use std::sync::Arc;

use flow_engine::payload::{Pose, StereoGeometry};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, MessageKind, NodeError, NodeImpl, NodeKind, Outputs, Payload,
    PortSpec, PortType, Ports, Problems, Transform,
};
use nalgebra::{Isometry3, Point2, Translation3};
use opencv::core::Point2f;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use self::motion::{
    Camera, Correspondence, Estimator, Frames, Motion, Observation, RightNow, Skew, SkewFit, scaled, turn_between,
};
use self::offset::OffsetEstimate;
use self::skew::{PairSkew, RowShift, RowsMeter, SkewEstimate};
use self::tracker::{Pyramid, TrackerConfig};
use crate::calib::StereoCalibration;
use crate::cv::gray_mat;
use crate::stereo::Engine;

/// Stereo visual odometry in the manner of StereoScan (Geiger, Ziegler and
/// Stiller 2011), written from the paper: corners spread over a grid, tracked
/// frame to frame and matched left to right with pyramidal Lucas-Kanade
/// (each checked both ways), and the motion from a 3-point RANSAC with
/// Gauss-Newton on the reprojection error in both images. Outputs the
/// camera's pose in the first frame's axes (x right, y down, z forward, as
/// KITTI's ground truth), each frame's motion, and a status. Each pair's
/// right image is placed at its own time (its skew, from its stamps or read
/// off its rows), so the pairs of unsynchronised cameras measure the motion
/// too. The geometry
/// comes with the pairs from `rectify` or `kitti.replay`, or from `calibration`.
/// When tracking fails the pose holds, the status says why, and tracking
/// starts afresh on the next frame.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StereoVo {
    /// Calibration file (P1, P2) for pairs that do not carry their geometry; empty: from the pairs.
    pub calibration: PathBuf,
    /// FAST corner threshold, gray levels; halved (down to 3) on frames where fewer than half
    /// of `max_features` would be tracked (texture-poor scenes).
    #[schemars(range(min = 1, max = 255))]
    pub fast_threshold: i32,
    /// Features wanted per frame; they are spread over a grid sized for this many, and
    /// fresh corners are only looked for when fewer than 90% of them are still tracked.
    #[schemars(range(min = 16, max = 100000))]
    pub max_features: usize,
    /// Features per grid cell.
    #[schemars(range(min = 1, max = 64))]
    pub per_bucket: usize,
    /// Lucas-Kanade window side, px (odd).
    #[schemars(range(min = 5, max = 61))]
    pub window_px: i32,
    /// Pyramid levels above the full image.
    #[schemars(range(min = 0, max = 8))]
    pub levels: i32,
    /// flow's Lucas-Kanade (`native`: OpenCV's points to the bit, with AVX2; without it OpenCV's
    /// runs) or OpenCV's (`opencv`).
    pub engine: Engine,
    /// Largest forward-backward disagreement of a track, px; 0 skips the check.
    #[schemars(range(min = 0.0))]
    pub check_px: f32,
    /// Largest row difference of a left-right match, px.
    #[schemars(range(min = 0.0))]
    pub row_px: f32,
    /// Largest disparity, px.
    #[schemars(range(min = 1.0))]
    pub max_disparity: f32,
    /// RANSAC samples per frame.
    #[schemars(range(min = 1, max = 10000))]
    pub ransac_iterations: usize,
    /// Inlier threshold on the reprojection error (both images), px.
    #[schemars(range(min = 0.1, max = 100.0))]
    pub inlier_px: f64,
    /// Fewer inliers than this loses track.
    #[schemars(range(min = 3))]
    pub min_inliers: usize,
    /// A frame's translation above this is implausible and loses track, m.
    #[schemars(range(min = 0.0))]
    pub max_step_m: f64,
    /// Lost frames in a row over which the last good velocity is carried on (the rig keeps
    /// moving while tracking fails); beyond, a lost frame adds no motion. 0: never.
    #[schemars(range(min = 0, max = 1000))]
    pub coast_frames: u32,
    /// What every measured disparity lacks, px (the right principal point's error along the
    /// rows): the start of the online calibration, or the value used when it is off.
    pub disparity_offset_px: f64,
    /// Calibrate the disparity offset online from the motion (near and far points agree only
    /// under the right one), on pairs taken at the same instant (hardware sync). A tenth of a
    /// pixel is a scale error of about 1% on KITTI.
    pub calibrate_offset: bool,
    /// Where each pair's skew (right capture time less left) comes from. The right camera is
    /// modelled as the left one moved along the frame's motion by the skew, at constant
    /// velocity, in the motion's estimate and in triangulation, so software-synced pairs need
    /// no dropping. `measured`: the pair's stamps (the images' estimate for a pair without);
    /// `estimated`: read off the images for every pair (a late right image shows each point
    /// where its vertical flow carries it), for stamps that are missing or off; `ignored`:
    /// every pair is one instant. The images' estimate is reported, and checked against the
    /// stamps, in every mode.
    pub skew: SkewSource,
}

/// Where `vo.stereo` takes each pair's skew from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum SkewSource {
    /// The pair's stamps; the images' estimate for a pair without.
    Measured,
    /// The images' estimate, for every pair.
    Estimated,
    /// None: every pair is one instant.
    Ignored,
}

impl Default for StereoVo {
    fn default() -> Self {
        Self {
            calibration: PathBuf::new(),
            fast_threshold: 12,
            max_features: 800,
            per_bucket: 2,
            window_px: 11,
            levels: 3,
            engine: Engine::Native,
            check_px: 0.5,
            row_px: 1.0,
            max_disparity: 256.0,
            ransac_iterations: 100,
            inlier_px: 1.0,
            min_inliers: 12,
            max_step_m: 5.0,
            coast_frames: 5,
            disparity_offset_px: 0.0,
            calibrate_offset: true,
            skew: SkewSource::Measured,
        }
    }
}

/// Pairs further apart than this, ns, do not calibrate the offset: the rig's motion
/// during the skew shifts the right image, which would be taken for an offset (at 20°/s
/// and 460 px focal length, 0.1 ms is 0.02 px).
const SYNCHRONISED_NS: i64 = 100_000;

/// How far a motion may land from the constant-velocity prediction, m, beyond the
/// prediction's own length, while the velocity is fresh.
const SURPRISE_FLOOR_M: f64 = 0.5;

/// An estimated skew this well known (one standard deviation, ns) and within
/// [`SYNCHRONISED_NS`] makes its pair synchronised. Before the images have told it (the
/// cameras' prior is ±20 ms), a pair is not: a late right image taken as synchronised at the
/// second frame lost that frame's motion.
const SETTLED_SKEW_SIGMA_NS: f64 = 3e6;

flow_engine::ports! {
    /// What `vo.stereo` sends.
    enum Out {
        Pose => PortSpec::new("pose", PortType::Pose, "The left camera's pose in the first frame's axes"),
        Motion => PortSpec::new("motion", PortType::Pose, "This frame's motion: previous camera axes to current"),
        Status => PortSpec::new("status", PortType::of::<VoStatus>(), "ok or lost (why), tracks, inliers"),
    }
}

/// What `vo.stereo` says of each frame (its `status` output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct VoStatus {
    /// The frame's sequence number.
    pub frame: u64,
    /// `ok`, or `lost` when no motion was found.
    pub status: String,
    /// Why tracking was lost (or `first frame`).
    pub reason: Option<String>,
    /// Whether the pose moved on with the previous velocity.
    pub coasting: bool,
    /// Tracks followed from the previous frame.
    pub tracked: usize,
    /// Tracks matched left-right.
    pub matched: usize,
    /// RANSAC inliers.
    pub inliers: usize,
    /// Features carried to the next frame.
    pub features: usize,
    /// The disparity offset in use, px.
    pub disparity_offset_px: f64,
    /// The pair's skew as modelled (right capture time minus left), ms; 0 with `skew = "ignored"`.
    pub skew_ms: f64,
    /// The previous pair's skew as the images show it, ms, read once this frame shows where
    /// its points went (the cameras' running offset when its rows do not move enough to tell).
    pub previous_skew_estimated_ms: Option<f64>,
    /// The stamps' skew less the images', averaged over the pairs so far, ms: a clock offset
    /// between the cameras' stamps shows here. None until a pair has had both.
    pub skew_disagreement_ms: Option<f64>,
}

impl MessageKind for VoStatus {
    const NAME: &'static str = "vo.status";
    const SCHEMA: &'static str = "flow.VoStatus";
    const TOPIC: &'static str = "/vo/status";
}

impl BuiltinOperator for StereoVo {
    const NAME: &'static str = "vo.stereo";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Rectified gray stereo pairs")]
    }

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        problems.require(self.window_px % 2 == 1, || BuildError::param("window_px", "`window_px` must be odd"));
        problems.merge(self.geometry(ctx).map(|_| ()));
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        crate::stereo::share_cores(ctx)?;
        let fallback = self.geometry(ctx)?;
        let tracker = TrackerConfig {
            fast_threshold: self.fast_threshold,
            max_features: self.max_features,
            per_bucket: self.per_bucket,
            window_px: self.window_px,
            levels: self.levels,
            check_px: self.check_px,
            engine: self.engine,
            threads: ctx.threads,
        };
        let estimator = Estimator {
            iterations: self.ransac_iterations,
            inlier_px: self.inlier_px,
            seed: 0x5eed,
            measure_offset: self.calibrate_offset,
            skew_before: SkewFit::Held,
            surprise_m: f64::INFINITY,
        };
        Ok(NodeImpl::Transform(Box::new(Odometry {
            offset: OffsetEstimate::new(self.disparity_offset_px),
            skew: SkewEstimate::default(),
            rows: RowsMeter::default(),
            config: self,
            tracker,
            estimator,
            fallback,
            previous: None,
            pose: Isometry3::identity(),
            velocity: None,
            last_stamp_ns: None,
            last_synchronised: false,
            last_skew_ns: 0,
            lost_streak: 0,
            unrevised: None,
        })))
    }
}

impl StereoVo {
    fn geometry(&self, ctx: &BuildContext) -> Result<Option<StereoGeometry>, BuildError> {
        if self.calibration.as_os_str().is_empty() {
            return Ok(None);
        }
        let calibration = StereoCalibration::read(&ctx.resolve(&self.calibration))
            .map_err(|e| BuildError::param("calibration", e.to_string()))?;
        let (focal_px, cu, cv, baseline_m) = calibration.rectified();
        Ok(Some(StereoGeometry { focal_px, cu, cv, baseline_m }))
    }
}

/// A frame's tracks, ready to be followed into the next one.
struct Previous {
    left: Pyramid,
    tracks: Vec<Seen>,
    /// The skew its pair's stamps gave, ns.
    stamped_skew_ns: Option<i64>,
    /// The time from the frame before it, over which its tracks' `flow_px` were measured, ns.
    interval_ns: i64,
}

/// A feature as a pair saw it.
#[derive(Debug, Clone, Copy)]
struct Seen {
    at: Observation,
    /// How much lower its right row was than its left one, px: once the next frame shows
    /// where the point went, this measures the pair's skew.
    right_drop_px: f32,
    /// Its row's change into that frame, px (none for a fresh corner).
    flow_px: Option<f64>,
}

struct Odometry {
    config: StereoVo,
    tracker: TrackerConfig,
    estimator: Estimator,
    fallback: Option<StereoGeometry>,
    offset: OffsetEstimate,
    skew: SkewEstimate,
    /// Reads the previous pair's skew off its rows.
    rows: RowsMeter,
    previous: Option<Previous>,
    /// The left camera's pose in the first frame's axes.
    pose: Isometry3<f64>,
    /// The last good motion and the time it took, ns: the prior for the next.
    velocity: Option<(Isometry3<f64>, i64)>,
    last_stamp_ns: Option<i64>,
    /// Whether the previous pair was taken at one instant.
    last_synchronised: bool,
    /// The previous pair's skew as modelled, ns.
    last_skew_ns: i64,
    /// Lost frames in a row.
    lost_streak: u32,
    /// The last motion found without its pair's right image, to be revised with it.
    unrevised: Option<Estimated>,
}

/// A motion estimated, with what it was estimated from.
struct Estimated {
    /// The cameras as the estimate placed them (the previous pair's skew as adjusted).
    camera: Camera,
    /// How the estimate took the previous pair's skew (adjusted: as it left it).
    skew_fit: SkewFit,
    correspondences: Vec<Correspondence>,
    motion: Motion,
}

/// The median of `values` (0 for none).
fn median(values: Vec<f32>) -> f32 {
    skew::median(values.into_iter().map(f64::from).collect()).map_or(0.0, |m| m as f32)
}

/// When a pair was taken: its time since the previous pair's, and the skew its stamps give, ns.
#[derive(Clone, Copy)]
struct PairTime {
    interval_ns: i64,
    stamped_skew_ns: Option<i64>,
}

impl PairTime {
    /// `ns` as a fraction of the frame interval (0 on the first frame).
    fn of_interval(&self, ns: i64) -> f64 {
        if self.interval_ns > 0 { ns as f64 / self.interval_ns as f64 } else { 0.0 }
    }

    /// The skew the rows measure over this frame interval ([`RowsMeter::measure`]), and its
    /// variance (ns, ns²).
    fn measure(&self, meter: &mut RowsMeter, tracked: &[RowShift], fresh: &[RowShift]) -> Option<(f64, f64)> {
        let interval = self.interval_ns as f64;
        meter
            .measure(tracked, fresh)
            .filter(|_| self.interval_ns > 0)
            .map(|m| (m.fraction * interval, m.variance * interval * interval))
    }
}

/// The previous pair's skew as this frame's rows measured it (ns, ns²), and as its stamps gave it.
struct Settling {
    by_rows: Option<(f64, f64)>,
    stamped_ns: Option<i64>,
}

/// What happened to one frame.
struct Outcome {
    motion: Option<Isometry3<f64>>,
    lost: Option<&'static str>,
    tracked: usize,
    matched: usize,
    inliers: usize,
    /// The pair's skew as modelled, ns.
    skew_ns: i64,
    /// The images' estimate of the previous pair's skew.
    previous_skew: Option<PairSkew>,
    /// The previous frame's motion as found and as revised with its pair's right image.
    revised: Option<(Isometry3<f64>, Isometry3<f64>)>,
}

/// Whether a right match is on the row its left point's skewed pair predicts: the left row
/// moved by `shift` (its vertical flow times the skew), within `row_px` and twice the shift
/// (the motion changes within a frame: a walker's gait).
fn on_row(left_row: f32, right_row: f32, shift: f32, row_px: f32) -> bool {
    (right_row - (left_row + shift)).abs() <= row_px + 2.0 * shift.abs()
}

/// How far a skewed pair's right image has carried a point beyond where the left image
/// shows it, px (its last flow times the skew), and how much more it may have (an expected
/// skew's uncertainty times the flow).
#[derive(Debug, Clone, Copy)]
struct Carry {
    down: f32,
    right: f32,
    slack_down: f32,
    slack_right: f32,
}

impl Carry {
    /// Whether `r` in the right image can be left point `p`: on the row the carry predicts
    /// ([`on_row`]), and with a disparity below `max_disparity` that is positive once the
    /// carry to the right is given back (a far point seen while the rig turns can look
    /// behind the cameras).
    fn admits(&self, p: &Point2f, r: &Point2f, row_px: f32, max_disparity: f32) -> bool {
        let disparity = p.x - r.x;
        on_row(p.y, r.y, self.down, row_px + self.slack_down)
            && disparity + self.right + self.slack_right > 0.0
            && disparity < max_disparity
    }
}

/// A followed track's row change from its previous frame to this one, px.
fn vertical_flow(track: &Seen, now: &Point2f) -> f64 {
    f64::from(now.y) - track.at.v
}

/// A pair's matches in the right image.
struct RightMatches {
    /// Followed tracks: as the previous pair saw them, and as this one does.
    followed: Vec<(Observation, Seen)>,
    /// Fresh corners.
    fresh: Vec<Seen>,
}

impl Odometry {
    /// Where the stamps' skew is used: `skew = "measured"`, for a pair that has one.
    fn stamped(&self, skew_ns: Option<i64>) -> Option<i64> {
        skew_ns.filter(|_| self.config.skew == SkewSource::Measured)
    }

    /// Whether a pair whose skew is modelled as `skew_ns` was taken at one instant: by its
    /// stamps, or by an estimate settled that close.
    fn known_synchronised(&self, time: PairTime, skew_ns: i64) -> bool {
        let known = self.stamped(time.stamped_skew_ns).is_some() || self.skew.prior().1.sqrt() <= SETTLED_SKEW_SIGMA_NS;
        known && skew_ns.abs() <= SYNCHRONISED_NS
    }

    /// Follows the previous frame's tracks into this left image, from where the prior motion
    /// puts them.
    fn follow(
        &self,
        camera: &Camera,
        prior: Isometry3<f64>,
        left: &Pyramid,
    ) -> Result<Vec<(Seen, Point2f)>, NodeError> {
        let Some(previous) = &self.previous else { return Ok(Vec::new()) };
        let starts: Vec<Point2f> =
            previous.tracks.iter().map(|t| Point2f::new(t.at.ul as f32, t.at.v as f32)).collect();
        // Constant velocity: where each point should be now.
        let expected = Frames::new(camera, prior);
        let guesses: Vec<Point2f> = previous
            .tracks
            .iter()
            .zip(&starts)
            .map(|(t, s)| {
                expected.now(&expected.triangulate(&t.at)).map_or(*s, |p| Point2f::new(p.ul as f32, p.v as f32))
            })
            .collect();
        let tracked = self.tracker.track(&previous.left, left, &starts, &guesses, true)?;
        Ok(previous.tracks.iter().zip(tracked).filter_map(|(t, now)| now.map(|p| (*t, p))).collect())
    }

    /// The previous pair's skew, now that this frame shows where its points went: each right
    /// row lies between the point's left rows then and now (interpolation, not the
    /// extrapolation its own frame could only make). Unless its stamps are used, it places the
    /// previous right camera, and the tracks whose rows it does not explain are dropped as
    /// mismatched. The pair is folded into the running estimate once the motion has measured
    /// its skew too ([`Odometry::fold_previous_skew`]).
    fn settle_previous_skew(
        &mut self,
        time: PairTime,
        camera: &mut Camera,
        followed: &mut Vec<(Seen, Point2f)>,
    ) -> Option<Settling> {
        let previous = self.previous.as_ref()?;
        // Dropped frames space the three frames unevenly.
        let ratio = match (previous.interval_ns, time.interval_ns) {
            (before, now) if before > 0 && now > 0 => before as f64 / now as f64,
            _ => 1.0,
        };
        let path = |t: &Seen, p: &Point2f, shift_px| {
            let flow = vertical_flow(t, p);
            // A fresh corner's row is taken as moving at the same rate before.
            RowShift::between(t.flow_px.unwrap_or(flow * ratio), flow, ratio, shift_px)
        };
        let (tracked, fresh): (Vec<RowShift>, Vec<RowShift>) = {
            let rows = |tracked: bool| {
                let of_kind = followed.iter().filter(move |(t, _)| t.flow_px.is_some() == tracked);
                of_kind.map(|(t, p)| path(t, p, f64::from(t.right_drop_px))).collect()
            };
            (rows(true), rows(false))
        };
        let by_rows = time.measure(&mut self.rows, &tracked, &fresh);
        let settling = Settling { by_rows, stamped_ns: previous.stamped_skew_ns };
        if self.config.skew != SkewSource::Ignored && self.stamped(settling.stamped_ns).is_none() {
            camera.skew.before = time.of_interval(self.skew.estimate(settling.by_rows).round() as i64);
            let fraction = camera.skew.before;
            let row_px = self.config.row_px;
            followed.retain(|(t, p)| on_row(0.0, t.right_drop_px, path(t, p, 0.0).moved(fraction) as f32, row_px));
        }
        Some(settling)
    }

    /// How this frame's motion treats the previous pair's skew: with its stamps used, it
    /// measures it alongside, to check them; else it adjusts it with the motion. Either from
    /// the rows' measurement, or without one from the cameras' offset (fractions of this interval).
    fn skew_fit(&self, time: PairTime, settling: Option<&Settling>) -> SkewFit {
        let Some(settling) = settling.filter(|_| self.config.skew != SkewSource::Ignored && time.interval_ns > 0)
        else {
            return SkewFit::Held;
        };
        let interval = time.interval_ns as f64;
        let (ns, variance) = settling.by_rows.unwrap_or_else(|| self.skew.prior());
        let (fraction, variance) = (ns / interval, variance / (interval * interval));
        match self.stamped(settling.stamped_ns) {
            Some(_) => SkewFit::Measured(fraction, variance),
            None => SkewFit::Adjusted(fraction, variance),
        }
    }

    /// Folds the previous pair into the skew's running estimate: what the motion made of its
    /// skew (rows and disparities) where the rows measured it, else nothing (the motion's then
    /// leaned on the running estimate itself).
    fn fold_previous_skew(&mut self, time: PairTime, settling: Settling, by_motion: Option<(f64, f64)>) -> PairSkew {
        let interval = time.interval_ns as f64;
        let by_both = by_motion.map(|(fraction, variance)| (fraction * interval, variance * interval * interval));
        let measured = settling.by_rows.and(by_both).or(settling.by_rows);
        self.skew.update(measured, settling.stamped_ns.map(|ns| ns as f64))
    }

    /// Finds the followed tracks and the fresh corners in the right image in one pass, from
    /// the last disparity (or none), and keeps those on the row the pair's skew predicts: a
    /// skewed pair's right image shows each point where its image motion has carried it by
    /// then, its last vertical flow scaled by the skew. Returns the matches and the skew as
    /// modelled, ns: the stamps', or, until the next frame settles it, the cameras' mean.
    fn match_right(
        &self,
        time: PairTime,
        followed: &[(Seen, Point2f)],
        fresh: &[Point2f],
        left: &Pyramid,
        right: &Pyramid,
    ) -> Result<(RightMatches, i64), NodeError> {
        let stamped = self.stamped(time.stamped_skew_ns);
        let (expected_ns, expected_variance) = self.skew.prior();
        let skew_ns = match self.config.skew {
            SkewSource::Ignored => 0,
            _ => stamped.unwrap_or(expected_ns.round() as i64),
        };
        let fraction = time.of_interval(skew_ns);
        // How far an expected skew may be off (the stamps' is taken as right): its matches are
        // checked that much wider, and again next frame, once the skew is settled.
        let uncertainty = match stamped {
            None if self.config.skew != SkewSource::Ignored => {
                3.0 * time.of_interval(expected_variance.sqrt().round() as i64) as f32
            }
            _ => 0.0,
        };
        let flows: Vec<(f64, f64)> =
            followed.iter().map(|(t, p)| (f64::from(p.x) - t.at.ul, vertical_flow(t, p))).collect();
        let carries: Vec<Carry> = flows
            .iter()
            .map(|(sideways, down)| Carry {
                down: (fraction * down) as f32,
                right: (fraction * sideways) as f32,
                slack_down: uncertainty * down.abs() as f32,
                slack_right: uncertainty * sideways.abs() as f32,
            })
            .collect();
        let points: Vec<Point2f> = followed.iter().map(|(_, p)| *p).chain(fresh.iter().copied()).collect();
        let guesses: Vec<Point2f> = followed
            .iter()
            .zip(&carries)
            .map(|((t, p), carry)| Point2f::new(p.x - (t.at.ul - t.at.ur) as f32, p.y + carry.down))
            .chain(fresh.iter().copied())
            .collect();
        // No backward pass: the rows and disparities check each match.
        let matched = self.tracker.track(left, right, &points, &guesses, false)?;
        let (followed_now, fresh_now) = matched.split_at(followed.len());
        let (row_px, max_disparity) = (self.config.row_px, self.config.max_disparity);
        let seen = |p: &Point2f, r: &Point2f, flow_px| Seen {
            at: Observation { ul: p.x as f64, v: p.y as f64, ur: r.x as f64 },
            right_drop_px: r.y - p.y,
            flow_px,
        };
        let followed_matches = followed
            .iter()
            .zip(followed_now)
            .zip(carries.iter().zip(&flows))
            .filter_map(|(((before, p), r), (carry, (_, down)))| {
                let r = r.filter(|r| carry.admits(p, r, row_px, max_disparity))?;
                Some((before.at, seen(p, &r, Some(*down))))
            })
            .collect();
        let maybe_skewed = skew_ns != 0 || (stamped.is_none() && self.config.skew != SkewSource::Ignored);
        let fresh_carry = if followed.is_empty() && maybe_skewed {
            // Nothing followed, so no flow is known (the first frame, or every track lost): the
            // fresh matches' own typical row offset is the carry. Checked as if synchronised, a
            // skewed pair kept a handful of corners and the next frame's motion was lost.
            let drops = fresh.iter().zip(fresh_now).filter_map(|(p, r)| r.map(|r| r.y - p.y)).collect();
            // While the rig turns, a late right image shows the far points moved sideways: their
            // disparities, the lowest ones, come out below zero by the turn.
            let mut disparities: Vec<f32> =
                fresh.iter().zip(fresh_now).filter_map(|(p, r)| r.map(|r| p.x - r.x)).collect();
            disparities.sort_by(f32::total_cmp);
            let lowest = disparities.get(disparities.len() / 20).copied().unwrap_or(0.0);
            Carry { down: median(drops), right: (0.5 - lowest).max(0.0), slack_down: 0.0, slack_right: 0.0 }
        } else {
            // Fresh corners, whose flow is not known yet: the typical track's, its row within
            // twice the typical shift.
            let typical = |of: fn(&Carry) -> f32| median(carries.iter().map(of).collect());
            Carry {
                down: 0.0,
                right: typical(|c| c.right),
                slack_down: 2.0 * typical(|c| c.down.abs()) + typical(|c| c.slack_down),
                slack_right: typical(|c| c.slack_right),
            }
        };
        let fresh_matches = fresh
            .iter()
            .zip(fresh_now)
            .filter_map(|(p, r)| {
                r.filter(|r| fresh_carry.admits(p, r, row_px, max_disparity)).map(|r| seen(p, &r, None))
            })
            .collect();
        Ok((RightMatches { followed: followed_matches, fresh: fresh_matches }, skew_ns))
    }

    /// Follows the previous frame's tracks into this one, settles the pairs' skews and
    /// estimates the motion.
    fn step(
        &mut self,
        time: PairTime,
        prior: Isometry3<f64>,
        camera: &Camera,
        left: &Pyramid,
        right: &Pyramid,
        left_mat: &(impl opencv::core::ToInputArray + opencv::prelude::MatTraitConst),
    ) -> Result<(Outcome, Vec<Seen>), NodeError> {
        let mut camera = *camera;
        let mut followed = self.follow(&camera, prior, left)?;
        let tracked = followed.len();
        let settling = self.settle_previous_skew(time, &mut camera, &mut followed);
        // The left images' track pairs, for their own turn: only the first frame and a retry need them.
        let seen = || -> Vec<_> {
            followed
                .iter()
                .map(|(t, p)| (Point2::new(t.at.ul, t.at.v), Point2::new(f64::from(p.x), f64::from(p.y))))
                .collect()
        };
        // No velocity yet to predict the motion: the left images' turn is the better guess (a
        // car's 35°/s in a frame is 1.2°, and a skewed pair's right camera turns with it).
        let prior = if self.velocity.is_some() {
            prior
        } else {
            turn_between(&camera, &seen()).map_or(prior, |turn| Isometry3::from_parts(Translation3::identity(), turn))
        };
        let existing: Vec<Point2f> = followed.iter().map(|(_, p)| *p).collect();
        // Detection costs as much as tracking: only when the tracks have thinned.
        let fresh = if existing.len() * 10 < self.config.max_features * 9 {
            self.tracker.detect(left_mat, &existing)?
        } else {
            Vec::new()
        };
        let (matches, skew_ns) = self.match_right(time, &followed, &fresh, left, right)?;
        let pairs = matches.followed;
        let mut outcome = Outcome {
            motion: None,
            lost: None,
            tracked,
            matched: pairs.len(),
            inliers: 0,
            skew_ns,
            previous_skew: None,
            revised: None,
        };
        let mut skew_by_motion = None;
        let mut next = matches.fresh;
        let synchronised = match self.config.skew {
            SkewSource::Ignored => time.stamped_skew_ns.is_some_and(|skew| skew.abs() <= SYNCHRONISED_NS),
            _ => self.known_synchronised(time, skew_ns),
        };
        // Both frames' disparities enter the offset's measurement.
        let both = std::mem::replace(&mut self.last_synchronised, synchronised) && synchronised;
        if self.previous.is_some() {
            // A skewed right image lies beyond this frame's interval, where only extrapolation
            // would place it: it counts next frame, as the previous pair, and this frame's motion
            // is revised with it then.
            let counts = self.config.skew == SkewSource::Ignored || synchronised;
            camera.skew.now = if counts { RightNow::Along(time.of_interval(skew_ns)) } else { RightNow::LeftOut };
            // While the velocity is fresh, a motion far off its prediction is a blow-up, not
            // the rig (the pedestrian's or the car's acceleration moves a frame by centimetres).
            let gated = self.velocity.is_some() && self.lost_streak < self.config.coast_frames;
            let estimator = Estimator {
                measure_offset: self.estimator.measure_offset && both,
                skew_before: self.skew_fit(time, settling.as_ref()),
                surprise_m: if gated { SURPRISE_FLOOR_M + prior.translation.vector.norm() } else { f64::INFINITY },
                ..self.estimator
            };
            let plausible = |m: &Motion| estimator.admits(&m.transform, &prior);
            let estimate = |camera: &Camera, placed_under: Isometry3<f64>| {
                let expected = Frames::new(camera, placed_under);
                let correspondences: Vec<Correspondence> =
                    pairs.iter().map(|(before, now)| Correspondence::new(&expected, *before, now.at)).collect();
                let motion = estimator.estimate(camera, &correspondences, placed_under)?;
                // Where the motion adjusted the previous pair's skew, its cameras sit there, and
                // the revision adjusts it again from what this estimate made of it.
                let (mut camera, mut skew_fit) = (*camera, estimator.skew_before);
                if let (SkewFit::Adjusted(..), Some((fraction, variance))) = (skew_fit, motion.skew_before) {
                    camera.skew.before = fraction;
                    skew_fit = SkewFit::Adjusted(fraction, variance);
                }
                Some(Estimated { camera, skew_fit, correspondences, motion })
            };
            let mut estimated = estimate(&camera, prior);
            // Where the prediction missed a bump (the car's seed-22 frame 357: its turn 0.24° off
            // in pitch and in yaw, the previous pair 98% of a frame late), no point fitted under
            // it and the frame was lost: started from the left images' own turn, 188 did.
            let inliers = |e: &Option<Estimated>| e.as_ref().map_or(0, |e| e.motion.inliers.len());
            if self.velocity.is_some()
                && inliers(&estimated) < self.config.min_inliers
                && let Some(turn) = turn_between(&camera, &seen())
            {
                let again = estimate(&camera, Isometry3::from_parts(prior.translation, turn));
                if inliers(&again) > inliers(&estimated) {
                    estimated = again;
                }
            }
            // A skewed pair's points lie where its right camera was, which the motion (and an
            // adjusted skew) moves: placed under the prior they are off by its error, placed
            // again under what was found they tell it better. Where placing and motion feed each
            // other (a pair nearly a frame late), the second estimate runs off and the first holds.
            if camera.skew.before != 0.0
                && let Some(first) = &estimated
                && let Some(again) =
                    estimate(&first.camera, first.motion.transform).filter(|again| plausible(&again.motion))
            {
                estimated = Some(again);
            }
            let unrevised = self.unrevised.take();
            match estimated.as_ref().map(|e| (&e.motion, &e.camera)) {
                None => outcome.lost = Some("too few matches to estimate the motion"),
                Some((m, _)) if m.inliers.len() < self.config.min_inliers => {
                    outcome.inliers = m.inliers.len();
                    outcome.lost = Some("too few inliers");
                }
                Some((m, _)) if m.transform.translation.vector.norm() > self.config.max_step_m => {
                    outcome.inliers = m.inliers.len();
                    outcome.lost = Some("implausible motion (above max_step_m)");
                }
                Some((m, _)) if !plausible(m) => {
                    outcome.inliers = m.inliers.len();
                    outcome.lost = Some("implausible motion (far from the constant-velocity prediction)");
                }
                Some((m, placed)) => {
                    outcome.inliers = m.inliers.len();
                    outcome.motion = Some(m.transform);
                    if let Some((measured, variance)) = m.disparity_offset {
                        self.offset.update(measured, variance);
                    }
                    skew_by_motion = m.skew_before;
                    // Inliers carry on; outliers are dropped, fresh corners take their place.
                    next.extend(m.inliers.iter().map(|&i| pairs[i].1));
                    outcome.revised = unrevised.and_then(|previous| {
                        // The previous pair's right image lay beyond that frame's interval: a
                        // late one within this one, where this motion places it, an early one
                        // within the interval before, along its motion.
                        let right_now = placed.skew.right_before(&m.transform);
                        let found = previous.motion.transform;
                        let (all, inliers) = (&previous.correspondences, &previous.motion.inliers);
                        let estimator = Estimator { skew_before: previous.skew_fit, ..estimator };
                        estimator.revise(&previous.camera, all, inliers, found, right_now).map(|r| (found, r))
                    });
                    if camera.skew.now == RightNow::LeftOut {
                        self.unrevised = estimated;
                    }
                }
            }
        }
        outcome.previous_skew = settling.map(|settling| self.fold_previous_skew(time, settling, skew_by_motion));
        Ok((outcome, next))
    }
}

impl Transform for Odometry {
    fn process(&mut self, _input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        let Payload::Stereo(pair) = &msg.payload else { return Err("vo.stereo takes stereo pairs".into()) };
        let geometry = pair.geometry.or(self.fallback).ok_or(
            "the pairs carry no stereo geometry: wire vo.stereo after `rectify` (or `kitti.replay`), or set `calibration`",
        )?;
        let stamp = msg.header.stamp.nanos;
        let dt = self.last_stamp_ns.map_or(0, |last| stamp - last);
        self.last_stamp_ns = Some(stamp);
        let time = PairTime { interval_ns: dt, stamped_skew_ns: pair.skew_ns };
        // The last motion at this frame's rate; constant velocity makes it the prior, and the
        // motion of a lost frame.
        let previous_motion =
            self.velocity.filter(|(_, took)| *took > 0).map(|(v, took)| scaled(&v, dt as f64 / took as f64));
        let predicted = previous_motion.unwrap_or_else(Isometry3::identity);
        // The pair's own skew is settled in `step`, once its rows are seen.
        let camera = Camera {
            f: geometry.focal_px,
            cu: geometry.cu,
            cv: geometry.cv,
            baseline: geometry.baseline_m,
            disparity_offset: self.offset.value(),
            skew: Skew { before: time.of_interval(self.last_skew_ns), previous_motion, now: RightNow::LeftOut },
        };
        let (left_mat, right_mat) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let left = self.tracker.pyramid(&left_mat)?;
        let right = self.tracker.pyramid(&right_mat)?;
        let first = self.previous.is_none();
        let (outcome, tracks) = self.step(time, predicted, &camera, &left, &right, &left_mat)?;
        self.last_skew_ns = outcome.skew_ns;
        let coasting = outcome.motion.is_none()
            && !first
            && self.velocity.is_some()
            && self.lost_streak < self.config.coast_frames;
        let motion = match outcome.motion {
            Some(m) => {
                self.velocity = Some((m, dt));
                self.lost_streak = 0;
                // The previous pose was placed by the motion as first found: replaced by its
                // revision, through this frame's step, so that the motions still add up.
                outcome.revised.map_or(m, |(found, revised)| m * revised * found.inverse())
            }
            None => {
                // Start afresh from this frame's corners; the rig is assumed to keep moving for a while.
                self.lost_streak += u32::from(!first);
                if coasting { predicted } else { Isometry3::identity() }
            }
        };
        self.pose *= motion.inverse();
        self.previous = Some(Previous { left, tracks, stamped_skew_ns: pair.skew_ns, interval_ns: dt });
        let status = VoStatus {
            frame: msg.header.seq,
            status: if outcome.lost.is_some() { "lost" } else { "ok" }.into(),
            reason: outcome.lost.or(first.then_some("first frame")).map(Into::into),
            coasting,
            tracked: outcome.tracked,
            matched: outcome.matched,
            inliers: outcome.inliers,
            features: self.previous.as_ref().map_or(0, |p| p.tracks.len()),
            disparity_offset_px: self.offset.value(),
            skew_ms: outcome.skew_ns as f64 / 1e6,
            previous_skew_estimated_ms: outcome.previous_skew.map(|s| s.estimated_ns / 1e6),
            skew_disagreement_ms: outcome.previous_skew.and_then(|s| s.disagreement_ns).map(|ns| ns / 1e6),
        };
        out.send(Out::Pose, Payload::Pose(Arc::new(Pose { transform: self.pose, frame: "vo".into() })))?;
        out.send(Out::Motion, Payload::Pose(Arc::new(Pose { transform: motion, frame: "previous".into() })))?;
        Ok(out.send(Out::Status, Payload::typed(status))?)
    }

    fn finish(&mut self, _out: &mut Outputs) -> Result<(), NodeError> {
        if self.config.calibrate_offset {
            // Worth knowing: a rig's offset belongs in its calibration.
            tracing::info!(disparity_offset_px = self.offset.value(), "vo.stereo calibrated the disparity offset");
        }
        Ok(())
    }
}
