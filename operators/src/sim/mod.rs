//! `sim.rig`: a simulated stereo rig and phone, with ground truth.
//!
//! A scenario file (scenarios/) describes the rig, its path, the world and
//! the phone. Frames are rendered per pixel from exact rays through a
//! distorted lens; the right image is rendered at its own, skewed, capture
//! time; the phone's samples come on the phone's own clock.

mod motion;
mod phone;
mod render;
pub mod scenario;
mod texture;

use std::collections::BTreeMap;
use std::sync::Arc;

use flow_engine::payload::{Acceleration, GpsFix, Image, Orientation, PixelFormat, Pose, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Clock, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Ports, Source, SourceStatus, Timestamp,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::geo::{LocalFrame, declination_deg};
use motion::{BoardMotion, Trajectory, acceleration};
use phone::PhoneModel;
use render::{BoardSurface, Camera, Exposure, Scene, SceneBox, render};
use scenario::{Scenario, SkewMode};

/// Simulates the dissertation's rig: two unsynchronised cameras and a phone
/// on a path through a textured world (or a chessboard before a still rig),
/// deterministic from the scenario's seed. Emits the pairs (with their true
/// skew), the left camera's true pose, and the phone's rotation vector,
/// linear acceleration and GPS, both as measured and as they truly were.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimRig {
    /// A built-in scenario (parking-loop, open-field, car-loop, calibration) or a scenario file.
    pub scenario: String,
    /// Image width, px (default: the scenario's).
    pub width: Option<u32>,
    /// Image height, px (default: the scenario's).
    pub height: Option<u32>,
    /// Seconds to simulate (default: the scenario's, or one lap).
    pub duration_s: Option<f64>,
    /// Seed (default: the scenario's).
    pub seed: Option<u64>,
    /// Synchronisation (default: the scenario's).
    pub skew: Option<SkewMode>,
    /// Largest software-sync skew, ms (default: the scenario's, or one frame).
    #[schemars(range(min = 0.0, max = 1000.0))]
    pub max_skew_ms: Option<f64>,
    /// Smallest software-sync skew, ms (default: the scenario's, or 0); negative for right
    /// images taken before the left ones, as nearest-frame pairing gives.
    #[schemars(range(min = -1000.0, max = 1000.0))]
    pub min_skew_ms: Option<f64>,
    /// Error of each reported skew, uniform within ± this, ms (default: the scenario's, none);
    /// the images keep the true skew.
    #[schemars(range(min = 0.0, max = 1000.0))]
    pub skew_jitter_ms: Option<f64>,
    /// Constant error of every reported skew, ms (default: the scenario's, none).
    #[schemars(range(min = -1000.0, max = 1000.0))]
    pub skew_bias_ms: Option<f64>,
}

flow_engine::ports! {
    /// What `sim.rig` sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Gray stereo pairs (distorted, unrectified), with their true skew"),
        Truth => PortSpec::new("truth", PortType::Pose, "The left camera's true pose in the local east-north-up frame"),
        Orientation => PortSpec::new(
            "orientation",
            PortType::Orientation,
            "Rotation vector, heading relative to magnetic north (phone clock)",
        ),
        Acceleration => PortSpec::new("acceleration", PortType::Acceleration, "Linear acceleration, device axes (phone clock)"),
        Gps => PortSpec::new("gps", PortType::Gps, "GPS fixes with their reported accuracy (phone clock)"),
        TrueOrientation => PortSpec::new("true_orientation", PortType::Orientation, "The true device-to-world rotation (true north)"),
        TrueAcceleration => PortSpec::new("true_acceleration", PortType::Acceleration, "The true linear acceleration, device axes"),
        TrueGps => PortSpec::new("true_gps", PortType::Gps, "The phone's true position"),
    }
}

impl BuiltinOperator for SimRig {
    const NAME: &'static str = "sim.rig";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.scenario().map(|_| ())
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let scenario = self.scenario()?;
        Ok(NodeImpl::Source(Box::new(
            Simulation::new(scenario).map_err(|e| BuildError::param("scenario", e.to_string()))?,
        )))
    }
}

impl SimRig {
    /// The scenario with this node's overrides applied.
    pub fn scenario(&self) -> Result<Scenario, BuildError> {
        let mut scenario = Scenario::load(&self.scenario).map_err(|e| BuildError::param("scenario", e.to_string()))?;
        let rig = &mut scenario.rig;
        rig.width = self.width.unwrap_or(rig.width);
        rig.height = self.height.unwrap_or(rig.height);
        rig.skew = self.skew.unwrap_or(rig.skew);
        rig.max_skew_ms = self.max_skew_ms.unwrap_or(rig.max_skew_ms);
        rig.min_skew_ms = self.min_skew_ms.unwrap_or(rig.min_skew_ms);
        rig.skew_jitter_ms = self.skew_jitter_ms.unwrap_or(rig.skew_jitter_ms);
        rig.skew_bias_ms = self.skew_bias_ms.unwrap_or(rig.skew_bias_ms);
        if let Some(seed) = self.seed {
            scenario.scenario.seed = seed;
        }
        if let Some(duration) = self.duration_s {
            scenario.scenario.duration_s = duration;
        }
        // Here, not only in the graph's checks: a scenario file or `flow sim` may set them too.
        for (name, value, range) in [
            ("max_skew_ms", rig.max_skew_ms, 0.0..=1000.0),
            ("min_skew_ms", rig.min_skew_ms, -1000.0..=1000.0),
            ("skew_jitter_ms", rig.skew_jitter_ms, 0.0..=1000.0),
            ("skew_bias_ms", rig.skew_bias_ms, -1000.0..=1000.0),
        ] {
            if !range.contains(&value) {
                let rule = format!("`{name}` must be {} to {} ms, got {value}", range.start(), range.end());
                return Err(BuildError::param(name, rule));
            }
        }
        let skews = rig.skew_range_ms();
        if skews.start >= skews.end {
            let rule = format!(
                "`min_skew_ms` ({} ms) must be below the largest skew ({:.1} ms: `max_skew_ms`, 0 meaning one frame)",
                skews.start, skews.end
            );
            return Err(BuildError::param("min_skew_ms", rule));
        }
        if rig.width < 16 || rig.height < 16 || rig.width > 8192 || rig.height > 8192 {
            return Err(BuildError::param(
                "width",
                format!("{}x{} is not a usable image size (16 to 8192 px a side)", rig.width, rig.height),
            ));
        }
        Ok(scenario)
    }
}

/// The true geometry of the simulated rig, for checking a calibration.
#[derive(Debug, Clone)]
pub struct RigTruth {
    /// Left camera intrinsics fx, fy, cx, cy, px.
    pub left: [f64; 4],
    /// Right camera intrinsics, px.
    pub right: [f64; 4],
    /// Distortion k1 k2 p1 p2 k3 (both cameras).
    pub distortion: [f64; 5],
    /// Right camera pose in the left camera's axes.
    pub right_in_left: Isometry3<f64>,
    /// Magnetic declination at the scenario's place, degrees east.
    pub declination_deg: f64,
}

impl RigTruth {
    /// The true rig as a rectified calibration (what a perfect `calibrate.stereo` would write).
    #[cfg(feature = "opencv")]
    pub fn calibration(&self, scenario: &Scenario) -> opencv::Result<crate::calib::StereoCalibration> {
        let intrinsics = |[fx, fy, cx, cy]: [f64; 4]| vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0];
        // OpenCV's R, T take left-camera coordinates to the right camera's: the inverse of its pose.
        let left_to_right = self.right_in_left.inverse();
        let cameras = crate::calib::Cameras {
            image_size: (scenario.rig.width, scenario.rig.height),
            m1: intrinsics(self.left),
            d1: self.distortion.to_vec(),
            m2: intrinsics(self.right),
            d2: self.distortion.to_vec(),
            r: left_to_right.rotation.to_rotation_matrix().matrix().transpose().iter().copied().collect(),
            t: left_to_right.translation.vector.iter().copied().collect(),
        };
        crate::calib::StereoCalibration::rectify(cameras, 0.0)
    }

    /// As key-value metadata (for `mcap.record`'s `rig`).
    pub fn metadata(&self, scenario: &Scenario) -> BTreeMap<String, String> {
        let list = |v: &[f64]| v.iter().map(|x| format!("{x:.9}")).collect::<Vec<_>>().join(" ");
        let t = self.right_in_left.translation.vector;
        let q = self.right_in_left.rotation;
        BTreeMap::from([
            ("scenario".into(), scenario.scenario.name.clone()),
            ("seed".into(), scenario.scenario.seed.to_string()),
            ("image_size".into(), format!("{} {}", scenario.rig.width, scenario.rig.height)),
            ("fps".into(), scenario.rig.fps.to_string()),
            ("left_fx_fy_cx_cy".into(), list(&self.left)),
            ("right_fx_fy_cx_cy".into(), list(&self.right)),
            ("distortion_k1_k2_p1_p2_k3".into(), list(&self.distortion)),
            ("right_in_left_t".into(), list(&[t.x, t.y, t.z])),
            ("right_in_left_q_wxyz".into(), list(&[q.w, q.i, q.j, q.k])),
            ("baseline_m".into(), scenario.rig.baseline_m.to_string()),
            ("latitude_deg".into(), scenario.scenario.latitude_deg.to_string()),
            ("longitude_deg".into(), scenario.scenario.longitude_deg.to_string()),
            ("declination_deg".into(), format!("{:.4}", self.declination_deg)),
            ("phone_clock_offset_ms".into(), scenario.phone.clock_offset_ms.to_string()),
        ])
    }
}

/// The two cameras and where the right one sits.
struct RigCameras {
    left: Camera,
    right: Camera,
    body_to_left: Isometry3<f64>,
    left_to_right: Isometry3<f64>,
}

fn cameras(scenario: &Scenario) -> RigCameras {
    let rig = &scenario.rig;
    let (w, h) = (rig.width as f64, rig.height as f64);
    let f = (w / 2.0) / (rig.hfov_deg.to_radians() / 2.0).tan();
    let left = Camera::new(rig.width, rig.height, f, f, w / 2.0 + 0.5, h / 2.0 - 1.5, rig.distortion);
    let fr = f * rig.right_focal_scale;
    let right = Camera::new(rig.width, rig.height, fr, fr, w / 2.0 - 2.0, h / 2.0 + 1.0, rig.distortion);
    let [roll, pitch, yaw] = rig.right_rotation_deg.map(f64::to_radians);
    // The right camera: `baseline` along the left camera's x axis, slightly turned.
    let left_to_right = Isometry3::from_parts(
        Translation3::new(rig.baseline_m, 0.0, 0.0),
        UnitQuaternion::from_euler_angles(pitch, yaw, roll),
    );
    let body_to_left = Isometry3::from_parts(
        Translation3::new(-rig.baseline_m / 2.0, 0.0, 0.0),
        crate::geo::camera_in_device(rig.pitch_deg),
    );
    RigCameras { left, right, body_to_left, left_to_right }
}

/// The world of a scenario: its ground, scattered and fixed boxes.
fn scene(scenario: &Scenario, trajectory: Option<&Trajectory>) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(scenario.scenario.seed ^ 0x5ce7e);
    let mut boxes: Vec<SceneBox> = scenario
        .world
        .boxes
        .iter()
        .map(|b| SceneBox {
            min: Vector3::new(b.at[0] - b.size_m[0] / 2.0, b.at[1] - b.size_m[1] / 2.0, 0.0),
            max: Vector3::new(b.at[0] + b.size_m[0] / 2.0, b.at[1] + b.size_m[1] / 2.0, b.size_m[2]),
            material: b.material,
            offset: rng.random::<f32>() * 100.0,
        })
        .collect();
    if let Some(trajectory) = trajectory {
        let clearance = 1.2;
        for scatter in &scenario.world.scatter {
            let slots = (trajectory.length() / scatter.spacing_m) as usize;
            for slot in 0..slots {
                for side in [-1.0, 1.0] {
                    if rng.random::<f64>() < scatter.gap {
                        continue;
                    }
                    let s = (slot as f64 + rng.random::<f64>() * 0.5) * scatter.spacing_m;
                    let body = trajectory.body_at(s, 0.0);
                    let right = body.rotation * Vector3::x();
                    let between = |r: [f64; 2], rng: &mut ChaCha8Rng| r[0] + (r[1] - r[0]) * rng.random::<f64>();
                    let distance = between(scatter.distance_m, &mut rng);
                    let size = [
                        between(scatter.size_m[0], &mut rng),
                        between(scatter.size_m[1], &mut rng),
                        between(scatter.size_m[2], &mut rng),
                    ];
                    let centre = body.translation.vector + right * side * (distance + size[1] / 2.0);
                    let (half_x, half_y) = (size[0] / 2.0, size[1] / 2.0);
                    // Align long sides with the path's main direction (boxes are axis-aligned).
                    let (hx, hy) = if right.x.abs() > right.y.abs() { (half_y, half_x) } else { (half_x, half_y) };
                    let candidate = SceneBox {
                        min: Vector3::new(centre.x - hx, centre.y - hy, 0.0),
                        max: Vector3::new(centre.x + hx, centre.y + hy, size[2]),
                        material: scatter.material,
                        offset: rng.random::<f32>() * 100.0,
                    };
                    if !blocks_path(&candidate, trajectory, clearance) {
                        boxes.push(candidate);
                    }
                }
            }
        }
    }
    Scene { ground: scenario.world.ground, boxes }
}

/// Whether a box would stand on (or too near) the path somewhere.
fn blocks_path(b: &SceneBox, trajectory: &Trajectory, clearance: f64) -> bool {
    let steps = (trajectory.length() / 0.5) as usize;
    (0..steps).any(|i| {
        let p = trajectory.body_at(i as f64 * 0.5, 0.0).translation.vector;
        p.x > b.min.x - clearance && p.x < b.max.x + clearance && p.y > b.min.y - clearance && p.y < b.max.y + clearance
    })
}

/// A running simulation.
struct Simulation {
    scenario: Scenario,
    cameras: RigCameras,
    scene: Scene,
    trajectory: Option<Trajectory>,
    board: Option<BoardMotion>,
    phone: PhoneModel,
    rng: ChaCha8Rng,
    /// The reported skews' errors: their own stream, so that the true skews do not depend on them.
    stamp_rng: ChaCha8Rng,
    duration_s: f64,
    /// When the first pair is taken, s: late enough that no right image (taken up to
    /// `min_skew_ms` early) falls before the clock's zero, which recordings cannot hold.
    first_frame_s: f64,
    /// Magnetic declination at the scenario's place, degrees east.
    declination_deg: f64,
    frame: u64,
    imu_sample: u64,
    gps_sample: u64,
    frames: u64,
}

impl Simulation {
    fn new(scenario: Scenario) -> Result<Self, NodeError> {
        let meta = &scenario.scenario;
        let trajectory = scenario.path.as_ref().map(|p| Trajectory::new(p, &scenario.rig));
        let duration_s = match (meta.duration_s, &trajectory, &scenario.path) {
            (d, _, _) if d > 0.0 => d,
            (_, Some(t), Some(p)) => t.length() / p.speed_mps,
            _ => 30.0,
        };
        let board = scenario.board.as_ref().map(|b| BoardMotion::new(b, scenario.rig.height_m, meta.seed, duration_s));
        let frame = LocalFrame {
            latitude_deg: meta.latitude_deg,
            longitude_deg: meta.longitude_deg,
            altitude_m: meta.altitude_m,
        };
        let declination = declination_deg(meta.latitude_deg, meta.longitude_deg, meta.altitude_m, &meta.date)?;
        let phone = PhoneModel::new(scenario.phone.clone(), declination, frame, meta.seed);
        let frames = (duration_s * scenario.rig.fps).floor() as u64;
        Ok(Self {
            cameras: cameras(&scenario),
            scene: scene(&scenario, trajectory.as_ref()),
            rng: ChaCha8Rng::seed_from_u64(meta.seed ^ 0x5e3),
            stamp_rng: ChaCha8Rng::seed_from_u64(meta.seed ^ 0x57a),
            trajectory,
            board,
            phone,
            duration_s,
            first_frame_s: match scenario.rig.skew {
                SkewMode::Software => (-scenario.rig.skew_range_ms().start / 1000.0).max(0.0),
                SkewMode::Hardware => 0.0,
            },
            declination_deg: declination,
            frame: 0,
            imu_sample: 0,
            gps_sample: 0,
            frames,
            scenario,
        })
    }

    /// The rig body's pose at `t` (still at the origin, looking north, without a path).
    fn body(&self, t: f64) -> Isometry3<f64> {
        match &self.trajectory {
            Some(trajectory) => trajectory.body(t),
            None => Isometry3::from_parts(
                Translation3::new(0.0, 0.0, self.scenario.rig.height_m),
                UnitQuaternion::identity(),
            ),
        }
    }

    fn skew_ns(&mut self) -> i64 {
        let rig = &self.scenario.rig;
        match rig.skew {
            SkewMode::Hardware => 0,
            SkewMode::Software => {
                let range = rig.skew_range_ms();
                ((range.start + self.rng.random::<f64>() * (range.end - range.start)) * 1e6) as i64
            }
        }
    }

    /// How far the reported skew is off the true one.
    fn skew_error_ns(&mut self) -> i64 {
        let rig = &self.scenario.rig;
        let (jitter, bias) = (rig.skew_jitter_ms, rig.skew_bias_ms);
        let jitter = (self.stamp_rng.random::<f64>() * 2.0 - 1.0) * jitter;
        ((jitter + bias) * 1e6) as i64
    }

    fn render_pair(&mut self, t: f64) -> Result<(StereoPair, Isometry3<f64>), NodeError> {
        let skew = self.skew_ns();
        let t_right = t + skew as f64 / 1e9;
        let left_pose = self.body(t) * self.cameras.body_to_left;
        let right_pose = self.body(t_right) * self.cameras.body_to_left * self.cameras.left_to_right;
        let boards = [t, t_right].map(|time| {
            let (board, spec) = (self.board.as_ref()?, self.scenario.board.as_ref()?);
            Some(BoardSurface {
                pose: board.at(time),
                squares: (spec.inner_cols + 1, spec.inner_rows + 1),
                square_m: spec.square_m,
            })
        });
        let seed = self.scenario.scenario.seed.wrapping_mul(1_000_003).wrapping_add(self.frame * 2);
        let exposure = |seed| Exposure { gain: self.scenario.rig.exposure, noise: self.scenario.rig.noise, seed };
        let (cams, scene) = (&self.cameras, &self.scene);
        let (left, right) = std::thread::scope(|s| {
            let right = s.spawn(|| render(&cams.right, &right_pose, scene, boards[1].as_ref(), exposure(seed + 1)));
            let left = render(&cams.left, &left_pose, scene, boards[0].as_ref(), exposure(seed));
            (left, right.join().expect("rendering the right image"))
        });
        let (w, h) = (self.scenario.rig.width, self.scenario.rig.height);
        let pair = StereoPair {
            left: Image::packed(w, h, PixelFormat::Gray8, left)?,
            right: Image::packed(w, h, PixelFormat::Gray8, right)?,
            skew_ns: Some(skew + self.skew_error_ns()),
            geometry: None,
        };
        Ok((pair, left_pose))
    }

    /// The true rig geometry.
    fn truth(&self) -> RigTruth {
        let c = &self.cameras;
        RigTruth {
            left: [c.left.fx, c.left.fy, c.left.cx, c.left.cy],
            right: [c.right.fx, c.right.fy, c.right.cx, c.right.cy],
            distortion: c.left.distortion,
            right_in_left: c.left_to_right,
            declination_deg: self.declination_deg,
        }
    }
}

/// Builds the simulation of a `sim.rig` configuration and returns its true
/// rig geometry (what `flow sim` stores next to a recording).
pub fn rig_truth(config: &SimRig) -> Result<(Scenario, RigTruth), NodeError> {
    let scenario = config.scenario().map_err(|e| e.message)?;
    let simulation = Simulation::new(scenario.clone())?;
    Ok((scenario, simulation.truth()))
}

impl Source for Simulation {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let rig_fps = self.scenario.rig.fps;
        let phone = &self.scenario.phone;
        let offset_ns = (phone.clock_offset_ms * 1e6) as i64;
        // The next event of each stream, as (stamp on its own clock, true time).
        let frame_t = self.first_frame_s + self.frame as f64 / rig_fps;
        let imu_t = self.imu_sample as f64 / phone.imu_hz;
        let gps_t = self.gps_sample as f64 / phone.gps_hz;
        let candidates = [
            (frame_t < self.duration_s && self.frame < self.frames).then_some(((frame_t * 1e9) as i64, 0)),
            (imu_t < self.duration_s).then_some(((imu_t * 1e9) as i64 + offset_ns, 1)),
            (gps_t < self.duration_s).then_some(((gps_t * 1e9) as i64 + offset_ns, 2)),
        ];
        // Emit in stamp order across outputs, as a real recording would be read.
        let Some((stamp, which)) = candidates.into_iter().flatten().min() else { return Ok(SourceStatus::End) };
        match which {
            0 => {
                let (pair, left_pose) = self.render_pair(frame_t)?;
                let stamp = Timestamp::dataset(stamp);
                out.send_at(Out::Stereo, stamp, Payload::Stereo(Arc::new(pair)))?;
                out.send_at(
                    Out::Truth,
                    stamp,
                    Payload::Pose(Arc::new(Pose { transform: left_pose, frame: "enu".into() })),
                )?;
                self.frame += 1;
            }
            1 => {
                let body = self.body(imu_t);
                let stamp = Timestamp { nanos: stamp, clock: Clock::Device(0) };
                let orientation = self.phone.orientation(imu_t, &body);
                let world_acceleration = acceleration(|t| self.body(t), imu_t);
                let accel = self.phone.acceleration(&body, world_acceleration);
                let o = |rotation| Payload::Orientation(Orientation { rotation, accuracy_rad: None });
                let a = |linear| Payload::Acceleration(Acceleration { linear });
                out.send_at(Out::Orientation, stamp, o(orientation.measured))?;
                out.send_at(Out::Acceleration, stamp, a(accel.measured))?;
                out.send_at(Out::TrueOrientation, stamp, o(orientation.truth))?;
                out.send_at(Out::TrueAcceleration, stamp, a(accel.truth))?;
                self.imu_sample += 1;
            }
            _ => {
                let body = self.body(gps_t);
                let velocity =
                    (self.body(gps_t + 0.05).translation.vector - self.body(gps_t - 0.05).translation.vector) / 0.1;
                let speed = velocity.norm();
                // Phones report a bearing (degrees clockwise from north) only while moving.
                let bearing_deg = (speed > 0.5).then(|| velocity.x.atan2(velocity.y).to_degrees().rem_euclid(360.0));
                let position = body.translation.vector;
                let reading = self.phone.gps(gps_t, &position, speed);
                let stamp = Timestamp { nanos: stamp, clock: Clock::Device(0) };
                let g = |fix: phone::Fix| {
                    Payload::Gps(Arc::new(GpsFix {
                        latitude_deg: fix.lla.0,
                        longitude_deg: fix.lla.1,
                        altitude_m: Some(fix.lla.2),
                        accuracy_m: Some(fix.accuracy_m),
                        speed_mps: Some(fix.speed_mps),
                        bearing_deg,
                    }))
                };
                out.send_at(Out::Gps, stamp, g(reading.measured))?;
                out.send_at(Out::TrueGps, stamp, g(reading.truth))?;
                self.gps_sample += 1;
            }
        }
        Ok(SourceStatus::Continue)
    }

    fn expected_messages(&self) -> Option<u64> {
        let p = &self.scenario.phone;
        let imu = (self.duration_s * p.imu_hz).ceil() as u64;
        let gps = (self.duration_s * p.gps_hz).ceil() as u64;
        Some(2 * self.frames + 4 * imu + 2 * gps)
    }
}
