//! `fusion`: visual odometry with the phone's rotation vector and GPS (eq. 4.2).
//!
//! The phone's samples are stamped on its own clock; each is moved onto the
//! camera clock by `phone_clock_offset_ms`. A frame waits until the phone's
//! orientation has passed its time (the engine delivers every input in
//! timestamp order), so it sees every sample up to its own moment and the
//! orientation interpolated at it.

pub mod estimator;
pub mod heading;

use std::collections::VecDeque;
use std::sync::Arc;

use flow_engine::payload::{GpsFix, Pose};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Header, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload,
    PortSpec, PortType, Ports, Problems, Timestamp, Transform,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use self::estimator::{Estimator, FrameInput, Mode, Weights};
use crate::geo::{LocalFrame, camera_in_device, declination_deg};

/// Fuses `vo.stereo`'s motions with a phone's rotation vector and GPS into
/// the camera's pose in a local east-north-up frame, in one of the
/// dissertation's modes (`vo`, `gps`, `vo_rotation` = eq. 4.2, `full` = eq.
/// 4.2 with GPS resets) or `weighted` (VO's rotation pulled toward the
/// phone's unless they disagree, GPS weighted by its reported accuracy). The
/// ENU frame is centred on `origin` or the first fix; the phone's heading
/// (magnetic) is turned to true north by the World Magnetic Model's
/// declination there, unless `declination_deg` is given.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Fusion {
    /// How the pose is made.
    pub mode: Mode,
    /// The phone's clock minus the camera's, ms: phone stamps minus this are camera time.
    pub phone_clock_offset_ms: f64,
    /// How far the camera is tilted down from the phone's plane (phone face up, top forward), degrees.
    pub mount_pitch_deg: f64,
    /// How far the camera is turned right of the phone's top, about the phone's up axis, degrees.
    pub mount_yaw_deg: f64,
    /// How far the camera is rolled clockwise about its own optical axis, degrees.
    pub mount_roll_deg: f64,
    /// The local frame's origin [latitude °, longitude °, altitude m]; empty: the first fix.
    pub origin: Option<[f64; 3]>,
    /// Where the camera starts in the local frame [east, north, up] m; empty: the origin
    /// (in the GPS modes, the first fix horizontally).
    pub start_enu_m: Option<[f64; 3]>,
    /// Magnetic declination, degrees east; empty: the World Magnetic Model at the origin on `date`.
    pub declination_deg: Option<f64>,
    /// Date for the magnetic model, YYYY-MM-DD; empty: today.
    pub date: String,
    /// `weighted`: how far VO's orientation wanders over 100 m of travel, degrees (1 sigma, a
    /// random walk along the path): with `phone_orientation_sigma_deg`, how far each frame
    /// pulls it toward the phone's.
    #[schemars(range(min = 0.0, max = 180.0))]
    pub vo_rotation_drift_deg: f64,
    /// `weighted`: how far the phone's orientation is off, degrees (1 sigma; a magnetometer's
    /// heading near metal and traffic is off by several degrees for minutes at a time).
    #[schemars(range(min = 0.001, max = 180.0))]
    pub phone_orientation_sigma_deg: f64,
    /// `weighted`: over how long the phone's orientation error stays the same, s (a
    /// magnetometer's heading wanders over minutes): its readings within that time count as
    /// one, not as independent measurements.
    #[schemars(range(min = 0.0, max = 100000.0))]
    pub phone_correlation_s: f64,
    /// `weighted`: the same for the GPS fixes' error, s (a phone's fix wanders over tens of
    /// seconds).
    #[schemars(range(min = 0.0, max = 100000.0))]
    pub gps_correlation_s: f64,
    /// `weighted`: the phone's heading is ignored (its tilt still used) while it turned about the
    /// vertical differently from VO by more than this over `rotation_window` frames, or by more
    /// than 4.5 times their usual difference where VO drifts more, degrees.
    #[schemars(range(min = 0.0, max = 180.0))]
    pub rotation_gate_deg: f64,
    /// `weighted`: frames over which the phone's and VO's turns are compared.
    #[schemars(range(min = 1, max = 10000))]
    pub rotation_window: usize,
    /// `weighted`: VO's position uncertainty grows by this share of each step.
    #[schemars(range(min = 0.0, max = 1.0))]
    pub vo_drift: f64,
    /// `weighted`: accuracy of fixes that report none, m.
    #[schemars(range(min = 0.1))]
    pub default_accuracy_m: f64,
}

impl Default for Fusion {
    fn default() -> Self {
        Self {
            mode: Mode::default(),
            phone_clock_offset_ms: 0.0,
            mount_pitch_deg: 0.0,
            mount_yaw_deg: 0.0,
            mount_roll_deg: 0.0,
            origin: None,
            start_enu_m: None,
            declination_deg: None,
            date: String::new(),
            vo_rotation_drift_deg: 0.5,
            phone_orientation_sigma_deg: 10.0,
            phone_correlation_s: 60.0,
            gps_correlation_s: 30.0,
            rotation_gate_deg: 3.0,
            rotation_window: 30,
            vo_drift: 0.02,
            default_accuracy_m: 5.0,
        }
    }
}

flow_engine::ports! {
    /// What `fusion` takes; which it needs depends on the mode.
    enum In {
        Motion => PortSpec::new("motion", PortType::Pose, "vo.stereo's per-frame motion").optional(),
        Orientation => PortSpec::new("orientation", PortType::Orientation, "The phone's rotation vector (magnetic north)")
            .optional(),
        Gps => PortSpec::new("gps", PortType::Gps, "The phone's GPS fixes").optional(),
    }
}

flow_engine::ports! {
    /// What `fusion` emits.
    enum Out {
        Pose => PortSpec::new(
            "pose",
            PortType::Pose,
            "The camera's pose in the local ENU frame (per frame; per fix in `gps` mode)",
        ),
        Fix => PortSpec::new(
            "fix",
            PortType::Gps,
            "The same position as latitude, longitude and altitude (for maps), once the frame is placed",
        ),
    }
}

impl BuiltinOperator for Fusion {
    const NAME: &'static str = "fusion";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        In::specs()
    }

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        let (mode, needed): (&str, &[In]) = match self.mode {
            Mode::Gps => ("gps", &[In::Gps]),
            Mode::Vo => ("vo", &[In::Motion]),
            Mode::VoRotation => ("vo_rotation", &[In::Motion, In::Orientation]),
            Mode::Full | Mode::Weighted => ("full/weighted", &[In::Motion, In::Orientation, In::Gps]),
        };
        for port in needed {
            problems.require(ctx.is_wired(*port), || {
                let name = port.spec().name;
                BuildError::param("mode", format!("mode `{mode}` needs the `{name}` input wired"))
            });
        }
        if !self.date.is_empty() {
            problems.merge(
                declination_deg(0.0, 0.0, 0.0, &self.date)
                    .map(|_| ())
                    .map_err(|e| BuildError::param("date", e.to_string())),
            );
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let weights = Weights {
            vo_rotation_variance_per_m: self.vo_rotation_drift_deg.to_radians().powi(2) / 100.0,
            phone_rotation_variance: self.phone_orientation_sigma_deg.to_radians().powi(2),
            phone_correlation_s: self.phone_correlation_s,
            gps_correlation_s: self.gps_correlation_s,
            rotation_gate_rad: self.rotation_gate_deg.to_radians(),
            rotation_window: self.rotation_window,
            vo_drift: self.vo_drift,
            default_accuracy_m: self.default_accuracy_m,
        };
        let start = self.start_enu_m.map(Vector3::from);
        let frame = self.origin.map(|[latitude_deg, longitude_deg, altitude_m]| LocalFrame {
            latitude_deg,
            longitude_deg,
            altitude_m,
        });
        let date = if self.date.is_empty() { crate::clock::today() } else { self.date.clone() };
        // With a configured origin the declination is known before any fix.
        let declination = match (self.declination_deg, frame) {
            (Some(d), _) => Some(d.to_radians()),
            (None, Some(f)) => Some(
                declination_deg(f.latitude_deg, f.longitude_deg, f.altitude_m, &date)
                    .map_err(|e| BuildError::param("origin", e.to_string()))?
                    .to_radians(),
            ),
            (None, None) => None,
        };
        Ok(NodeImpl::Transform(Box::new(Fuser {
            estimator: Estimator::new(self.mode, weights, start),
            waits_for_orientation: ctx.is_wired(In::Orientation),
            waits_for_fix: ctx.is_wired(In::Gps),
            mount: mount(self.mount_pitch_deg, self.mount_yaw_deg, self.mount_roll_deg),
            offset_ns: (self.phone_clock_offset_ms * 1e6) as i64,
            frame,
            declination,
            config: self,
            frames: VecDeque::new(),
            orientations: VecDeque::new(),
            fix: None,
        })))
    }
}

struct Fuser {
    config: Fusion,
    estimator: Estimator,
    waits_for_orientation: bool,
    waits_for_fix: bool,
    /// The camera's axes in the phone's.
    mount: UnitQuaternion<f64>,
    offset_ns: i64,
    /// The local ENU frame, once known.
    frame: Option<LocalFrame>,
    /// Declination, radians east, once known.
    declination: Option<f64>,
    /// Frames waiting for the phone to catch up: stamp and VO motion.
    frames: VecDeque<(Header, Isometry3<f64>)>,
    /// Recent phone orientations on the camera clock (magnetic north).
    orientations: VecDeque<(i64, UnitQuaternion<f64>)>,
    /// The newest fix not yet applied to a frame: camera-clock stamp, ENU, accuracy.
    fix: Option<(i64, Vector3<f64>, Option<f64>)>,
}

impl Fuser {
    /// The camera's orientation in true ENU at camera time `t`, from the phone.
    fn phone_at(&self, t: i64) -> Option<UnitQuaternion<f64>> {
        let declination = self.declination?;
        let after = self.orientations.iter().position(|(s, _)| *s >= t);
        let device = match after {
            Some(0) => self.orientations[0].1,
            Some(i) => {
                let ((s0, q0), (s1, q1)) = (self.orientations[i - 1], self.orientations[i]);
                q0.slerp(&q1, (t - s0) as f64 / (s1 - s0).max(1) as f64)
            }
            None => self.orientations.back()?.1,
        };
        // The phone's north is magnetic: turn it back by the declination.
        Some(UnitQuaternion::from_euler_angles(0.0, 0.0, -declination) * device * self.mount)
    }

    /// The local frame and declination, from the first fix if not configured.
    fn georeference(&mut self, fix: &flow_engine::payload::GpsFix) -> Result<LocalFrame, NodeError> {
        let altitude = fix.altitude_m.unwrap_or(0.0);
        let frame = *self.frame.get_or_insert(LocalFrame {
            latitude_deg: fix.latitude_deg,
            longitude_deg: fix.longitude_deg,
            altitude_m: altitude,
        });
        if self.declination.is_none() {
            let date = if self.config.date.is_empty() { crate::clock::today() } else { self.config.date.clone() };
            let degrees = declination_deg(frame.latitude_deg, frame.longitude_deg, frame.altitude_m, &date)
                .map_err(|e| e.to_string())?;
            tracing::info!(declination_deg = degrees, "magnetic declination from the World Magnetic Model");
            self.declination = Some(degrees.to_radians());
        }
        Ok(frame)
    }

    /// Emits a fused pose stamped like `of` (capture time and origin), and
    /// where the local frame is placed, its position as a fix.
    fn send(&self, out: &mut Outputs, of: &Header, pose: Isometry3<f64>) -> Result<(), NodeError> {
        out.send_as(Out::Pose, of, Payload::Pose(Arc::new(Pose { transform: pose, frame: "enu".into() })))?;
        if let Some(frame) = &self.frame {
            let t = pose.translation.vector;
            let (latitude_deg, longitude_deg, altitude_m) = frame.to_geodetic(t.x, t.y, t.z);
            let fix = GpsFix {
                latitude_deg,
                longitude_deg,
                altitude_m: Some(altitude_m),
                accuracy_m: None,
                speed_mps: None,
                bearing_deg: None,
            };
            out.send_as(Out::Fix, of, Payload::Gps(Arc::new(fix)))?;
        }
        Ok(())
    }

    /// Emits every waiting frame the phone has caught up with (all of them when `flush`).
    fn drain(&mut self, out: &mut Outputs, flush: bool) -> Result<(), NodeError> {
        while let Some(&(header, motion)) = self.frames.front() {
            let stamp = header.stamp;
            let caught_up = self.orientations.back().is_some_and(|(s, _)| *s >= stamp.nanos);
            // Without a declination the phone's heading is magnetic: wait for the first fix.
            let georeferenced = self.declination.is_some() || !self.waits_for_fix;
            if (self.waits_for_orientation && !caught_up || !georeferenced) && !flush {
                break;
            }
            self.frames.pop_front();
            let fix = self.fix.filter(|(s, _, _)| *s <= stamp.nanos).map(|(_, p, a)| (p, a));
            if fix.is_some() {
                self.fix = None;
            }
            let input = FrameInput { motion, time_s: stamp.nanos as f64 / 1e9, phone: self.phone_at(stamp.nanos), fix };
            let pose = self.estimator.frame(&input);
            self.send(out, &header, pose)?;
            // Orientations older than this frame's neighbours are no longer needed.
            while self.orientations.len() > 2 && self.orientations[1].0 <= stamp.nanos {
                self.orientations.pop_front();
            }
        }
        Ok(())
    }
}

/// The camera's axes in the phone's: yaw about the phone's up (turning right is
/// negative about z), the forward-looking camera tilted down, then roll about its optical axis.
fn mount(pitch_deg: f64, yaw_deg: f64, roll_deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw_deg.to_radians())
        * camera_in_device(pitch_deg)
        * UnitQuaternion::from_euler_angles(0.0, 0.0, roll_deg.to_radians())
}

impl Transform for Fuser {
    fn process(&mut self, input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        match (&msg.payload, In::of(input)?) {
            (Payload::Pose(motion), In::Motion) => self.frames.push_back((msg.header, motion.transform)),
            (Payload::Orientation(o), In::Orientation) => {
                self.orientations.push_back((msg.header.stamp.nanos - self.offset_ns, o.rotation));
            }
            (Payload::Gps(fix), In::Gps) => {
                let frame = self.georeference(fix)?;
                let (e, n, u) =
                    frame.to_local(fix.latitude_deg, fix.longitude_deg, fix.altitude_m.unwrap_or(frame.altitude_m));
                let t = msg.header.stamp.nanos - self.offset_ns;
                let position = Vector3::new(e, n, u);
                if self.config.mode == Mode::Gps {
                    let rotation = self.phone_at(t).unwrap_or_else(UnitQuaternion::identity);
                    let pose = Isometry3::from_parts(Translation3::from(position), rotation);
                    let stamp = Timestamp { nanos: t, ..msg.header.stamp };
                    self.send(out, &Header { stamp, ..msg.header }, pose)?;
                }
                self.fix = Some((t, position, fix.accuracy_m));
            }
            _ => return Err(format!("fusion: unexpected message on input {input}").into()),
        }
        if self.config.mode != Mode::Gps {
            self.drain(out, false)?;
        }
        Ok(())
    }

    /// Frames wait for the phone and go out with their own stamps.
    fn sends_input_stamps(&self) -> bool {
        false
    }

    fn finish(&mut self, out: &mut Outputs) -> Result<(), NodeError> {
        if self.config.mode != Mode::Gps {
            self.drain(out, true)?;
        }
        if self.estimator.rejected_rotations > 0 {
            tracing::info!(
                rejected = self.estimator.rejected_rotations,
                "phone headings that turned alone (a disturbed magnetometer) were ignored"
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::mount;

    #[test]
    fn the_mounting_turns_the_camera_as_named() {
        // The phone lies face up, top north (identity): where does the camera look?
        let look = |pitch, yaw, roll| mount(pitch, yaw, roll) * Vector3::z();
        assert!((look(0.0, 0.0, 0.0) - Vector3::y()).norm() < 1e-12, "forward: north");
        assert!((look(0.0, 90.0, 0.0) - Vector3::x()).norm() < 1e-12, "turned right: east");
        let down = look(10.0, 0.0, 0.0);
        assert!((down.z + 10f64.to_radians().sin()).abs() < 1e-12, "tilted down: {down}");
        // Roll keeps the optical axis; rolled clockwise (seen from behind), the image x points down.
        let right = mount(0.0, 0.0, 90.0) * Vector3::x();
        assert!(
            (look(0.0, 0.0, 90.0) - Vector3::y()).norm() < 1e-12 && (right + Vector3::z()).norm() < 1e-12,
            "{right}"
        );
    }
}
