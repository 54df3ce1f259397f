//! `vo.stereo`: stereo visual odometry on rectified pairs.
//!
//! Each frame: track the previous frame's features into the new left image
//! (checked forward and backward), find them again in the new right image,
//! estimate the motion that best explains where the previous frame's 3D
//! points are now seen (RANSAC + Gauss-Newton, [`motion`]), and top the
//! tracks up with fresh corners where the grid has room ([`tracker`]).

pub mod motion;
pub mod offset;
pub mod tracker;

use std::path::PathBuf;
use std::sync::Arc;

use flow_engine::payload::{Pose, StereoGeometry};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, MessageKind, NodeError, NodeImpl, NodeKind, Outputs, Payload,
    PortSpec, PortType, Ports, Problems, Transform,
};
use nalgebra::Isometry3;
use opencv::core::Point2f;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use self::motion::{Camera, Correspondence, Estimator, Frames, Observation, Skew, scaled};
use self::offset::OffsetEstimate;
use self::tracker::{Pyramid, RightGuess, TrackerConfig};
use crate::calib::StereoCalibration;
use crate::cv::gray_mat;

/// Stereo visual odometry in the manner of StereoScan (Geiger, Ziegler and
/// Stiller 2011), written from the paper: corners spread over a grid, tracked
/// frame to frame and matched left to right with pyramidal Lucas-Kanade
/// (each checked both ways), and the motion from a 3-point RANSAC with
/// Gauss-Newton on the reprojection error in both images. Outputs the
/// camera's pose in the first frame's axes (x right, y down, z forward, as
/// KITTI's ground truth), each frame's motion, and a status. Each pair's
/// right image is placed at its own time (its skew), so the pairs of
/// unsynchronised cameras measure the motion too. The geometry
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
    /// Model each pair's right image as taken at its own time (the pair's measured skew): its
    /// camera is the left one moved along the frame's motion by the skew, at constant velocity,
    /// in the motion's estimate and in triangulation. Software-synced pairs then need no
    /// dropping. Off: every pair is taken as one instant.
    pub model_skew: bool,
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
            model_skew: true,
        }
    }
}

/// Pairs further apart than this, ns, do not calibrate the offset: the rig's motion
/// during the skew shifts the right image, which would be taken for an offset (at 20°/s
/// and 460 px focal length, 0.1 ms is 0.02 px).
const SYNCHRONISED_NS: i64 = 100_000;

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
    /// The pair's skew as modelled (right capture time minus left), ms; 0 with `model_skew` off.
    pub skew_ms: f64,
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
            row_px: self.row_px,
        };
        let estimator = Estimator {
            iterations: self.ransac_iterations,
            inlier_px: self.inlier_px,
            seed: 0x5eed,
            measure_offset: self.calibrate_offset,
        };
        Ok(NodeImpl::Transform(Box::new(Odometry {
            offset: OffsetEstimate::new(self.disparity_offset_px),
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
    tracks: Vec<Observation>,
}

struct Odometry {
    config: StereoVo,
    tracker: TrackerConfig,
    estimator: Estimator,
    fallback: Option<StereoGeometry>,
    offset: OffsetEstimate,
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
}

/// The median of `values` (0 for none).
fn median(mut values: Vec<f32>) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let middle = values.len() / 2;
    *values.select_nth_unstable_by(middle, f32::total_cmp).1
}

/// What happened to one frame.
struct Outcome {
    motion: Option<Isometry3<f64>>,
    lost: Option<&'static str>,
    tracked: usize,
    matched: usize,
    inliers: usize,
}

impl Odometry {
    /// Follows the previous frame's tracks into this one and estimates the motion.
    fn step(
        &mut self,
        synchronised: bool,
        prior: Isometry3<f64>,
        camera: &Camera,
        left: &Pyramid,
        right: &Pyramid,
        left_mat: &(impl opencv::core::ToInputArray + opencv::prelude::MatTraitConst),
    ) -> Result<(Outcome, Vec<Observation>), NodeError> {
        let mut outcome = Outcome { motion: None, lost: None, tracked: 0, matched: 0, inliers: 0 };
        let mut followed: Vec<(Observation, Point2f, f32)> = Vec::new();
        let expected = Frames::new(camera, prior);
        if let Some(previous) = &self.previous {
            let starts: Vec<Point2f> = previous.tracks.iter().map(|o| Point2f::new(o.ul as f32, o.v as f32)).collect();
            // Constant velocity: where each point should be now.
            let guesses: Vec<Point2f> = previous
                .tracks
                .iter()
                .zip(&starts)
                .map(|(o, s)| {
                    expected.now(&expected.triangulate(o)).map_or(*s, |p| Point2f::new(p.ul as f32, p.v as f32))
                })
                .collect();
            let tracked = self.tracker.track(&previous.left, left, &starts, &guesses, true)?;
            followed = previous
                .tracks
                .iter()
                .zip(tracked)
                .filter_map(|(o, now)| now.map(|p| (*o, p, (o.ul - o.ur) as f32)))
                .collect();
            outcome.tracked = followed.len();
        }
        let existing: Vec<Point2f> = followed.iter().map(|(_, p, _)| *p).collect();
        // Detection costs as much as tracking: only when the tracks have thinned.
        let fresh = if existing.len() * 10 < self.config.max_features * 9 {
            self.tracker.detect(left_mat, &existing)?
        } else {
            Vec::new()
        };
        // One left-right pass for the followed tracks and the fresh corners, from the last
        // disparity (or none). A skewed pair's right image shows each point where its image
        // motion has carried it by then: its last frame's vertical flow, scaled by the skew.
        // The motion changes within a frame (a walker's gait), so a match may be off that row
        // by twice the shift more than `row_px` (fresh corners, whose flow is not known yet:
        // twice the typical track's).
        let shifts: Vec<f32> =
            followed.iter().map(|(o, p, _)| (camera.skew.now * (f64::from(p.y) - o.v)) as f32).collect();
        let typical = median(shifts.iter().map(|s| s.abs()).collect());
        let points: Vec<Point2f> = existing.iter().chain(&fresh).copied().collect();
        let guesses: Vec<RightGuess> = followed
            .iter()
            .zip(&shifts)
            .map(|((_, p, d), shift)| RightGuess {
                at: Point2f::new(p.x - d, p.y + shift),
                slack_px: 2.0 * shift.abs(),
            })
            .chain(fresh.iter().map(|p| RightGuess { at: *p, slack_px: 2.0 * typical }))
            .collect();
        let matched = self.tracker.match_right(left, right, &points, &guesses, self.config.max_disparity)?;
        let (followed_now, fresh_now) = matched.split_at(followed.len());
        let pairs: Vec<(Observation, Observation)> =
            followed.iter().zip(followed_now).filter_map(|((before, _, _), now)| now.map(|n| (*before, n))).collect();
        outcome.matched = pairs.len();
        let mut next: Vec<Observation> = fresh_now.iter().flatten().copied().collect();
        if self.previous.is_some() {
            let correspondences: Vec<Correspondence> =
                pairs.iter().map(|(before, now)| Correspondence::new(&expected, *before, *now)).collect();
            let estimator =
                Estimator { measure_offset: self.estimator.measure_offset && synchronised, ..self.estimator };
            match estimator.estimate(camera, &correspondences, prior) {
                None => outcome.lost = Some("too few matches to estimate the motion"),
                Some(m) if m.inliers.len() < self.config.min_inliers => {
                    outcome.inliers = m.inliers.len();
                    outcome.lost = Some("too few inliers");
                }
                Some(m) if m.transform.translation.vector.norm() > self.config.max_step_m => {
                    outcome.inliers = m.inliers.len();
                    outcome.lost = Some("implausible motion (above max_step_m)");
                }
                Some(m) => {
                    outcome.inliers = m.inliers.len();
                    outcome.motion = Some(m.transform);
                    if let Some((measured, variance)) = m.disparity_offset {
                        self.offset.update(measured, variance);
                    }
                    // Inliers carry on; outliers are dropped, fresh corners take their place.
                    next.extend(m.inliers.iter().map(|&i| pairs[i].1));
                }
            }
        }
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
        let skew_ns = if self.config.model_skew { pair.skew_ns.unwrap_or(0) } else { 0 };
        let last_skew_ns = std::mem::replace(&mut self.last_skew_ns, skew_ns);
        let of_interval = |ns: i64| if dt > 0 { ns as f64 / dt as f64 } else { 0.0 };
        let camera = Camera {
            f: geometry.focal_px,
            cu: geometry.cu,
            cv: geometry.cv,
            baseline: geometry.baseline_m,
            disparity_offset: self.offset.value(),
            skew: Skew { before: of_interval(last_skew_ns), now: of_interval(skew_ns) },
        };
        let (left_mat, right_mat) = (gray_mat(&pair.left)?, gray_mat(&pair.right)?);
        let left = self.tracker.pyramid(&left_mat)?;
        let right = self.tracker.pyramid(&right_mat)?;
        let first = self.previous.is_none();
        // Constant velocity over this frame's time: the prior, and the motion of a lost frame.
        let predicted = self
            .velocity
            .filter(|(_, took)| *took > 0)
            .map(|(v, took)| scaled(&v, dt as f64 / took as f64))
            .unwrap_or_else(Isometry3::identity);
        // Both frames' disparities enter the offset's measurement.
        let synchronised = pair.skew_ns.is_some_and(|skew| skew.abs() <= SYNCHRONISED_NS);
        let both = std::mem::replace(&mut self.last_synchronised, synchronised) && synchronised;
        let (outcome, tracks) = self.step(both, predicted, &camera, &left, &right, &left_mat)?;
        let coasting = outcome.motion.is_none()
            && !first
            && self.velocity.is_some()
            && self.lost_streak < self.config.coast_frames;
        let motion = match outcome.motion {
            Some(m) => {
                self.velocity = Some((m, dt));
                self.lost_streak = 0;
                m
            }
            None => {
                // Start afresh from this frame's corners; the rig is assumed to keep moving for a while.
                self.lost_streak += u32::from(!first);
                if coasting { predicted } else { Isometry3::identity() }
            }
        };
        self.pose *= motion.inverse();
        self.previous = Some(Previous { left, tracks });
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
            skew_ms: skew_ns as f64 / 1e6,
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
