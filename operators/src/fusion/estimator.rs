//! The fusion modes as a state machine over frames, independent of the
//! engine: VO motions in, the phone's rotation and GPS positions as they
//! apply to each frame, a camera pose in the local ENU frame out.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};

use super::heading::{HeadingCheck, with_heading};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// How the rig's pose is made (the dissertation's four modes, and ours).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// 1: visual odometry alone (started in the phone's orientation, when there is one).
    Vo,
    /// 2: the GPS fixes alone.
    Gps,
    /// 3 (eq. 4.2): the phone's rotation replaces the pose's, VO's translation is applied in it.
    VoRotation,
    /// 4: mode 3, the position reset to each new GPS fix (horizontally).
    Full,
    /// Ours: VO's rotation pulled toward the phone's by how uncertain each is (VO's grows
    /// with the distance travelled), the phone's heading only while it turns as VO does over
    /// the last frames (a disturbed magnetometer turns it alone), within what the two usually
    /// disagree by; GPS fixes weighted by their accuracy against VO's growing uncertainty
    /// instead of hard resets.
    #[default]
    Weighted,
}

/// Tuning of the `weighted` mode.
#[derive(Debug, Clone, Copy)]
pub struct Weights {
    /// How VO's orientation error grows: its variance per metre travelled, rad²/m (a random
    /// walk along the path).
    pub vo_rotation_variance_per_m: f64,
    /// The phone's orientation error's variance, rad².
    pub phone_rotation_variance: f64,
    /// How long the phone's orientation error stays the same, s.
    pub phone_correlation_s: f64,
    /// How long a GPS fix's error stays the same, s.
    pub gps_correlation_s: f64,
    /// The phone's heading is trusted while its turn over the window differs from VO's by
    /// less than this, radians, or less than several times their usual difference.
    pub rotation_gate_rad: f64,
    /// Frames over which the phone's and VO's turns are compared.
    pub rotation_window: usize,
    /// VO's position uncertainty grows by this share of each step (1 sigma).
    pub vo_drift: f64,
    /// Accuracy assumed for fixes that report none, m.
    pub default_accuracy_m: f64,
}

/// What one frame brings.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput {
    /// VO's motion: previous camera axes to current.
    pub motion: Isometry3<f64>,
    /// The frame's time, s.
    pub time_s: f64,
    /// The camera's orientation in ENU from the phone at this frame, if known.
    pub phone: Option<UnitQuaternion<f64>>,
    /// A GPS fix that arrived since the previous frame: ENU position and accuracy, m.
    pub fix: Option<(Vector3<f64>, Option<f64>)>,
}

/// The running estimate.
#[derive(Debug, Clone)]
pub struct Estimator {
    mode: Mode,
    weights: Weights,
    pose: Option<Isometry3<f64>>,
    /// Horizontal position variance of the weighted mode, m².
    variance: f64,
    /// Orientation variance of the weighted mode, rad².
    rotation_variance: f64,
    start: Option<Vector3<f64>>,
    /// VO's motions alone, chained from the start: what the phone's turns are checked against.
    vo_orientation: Option<UnitQuaternion<f64>>,
    heading_check: HeadingCheck,
    /// When the phone's orientation and a GPS fix last updated the weighted mode, s.
    phone_at_s: Option<f64>,
    fix_at_s: Option<f64>,
    /// Frames where the weighted mode refused the phone's heading.
    pub rejected_rotations: u64,
}

impl Estimator {
    /// An estimator that starts at `start` (ENU, m) when it is known; else
    /// the GPS modes start at the first fix and the others at the origin.
    pub fn new(mode: Mode, weights: Weights, start: Option<Vector3<f64>>) -> Self {
        Self {
            mode,
            weights,
            pose: None,
            variance: 0.0,
            // It starts in the phone's orientation.
            rotation_variance: weights.phone_rotation_variance,
            start,
            vo_orientation: None,
            heading_check: HeadingCheck::new(weights.rotation_gate_rad, weights.rotation_window),
            phone_at_s: None,
            fix_at_s: None,
            rejected_rotations: 0,
        }
    }

    /// The camera's pose after this frame.
    pub fn frame(&mut self, input: &FrameInput) -> Isometry3<f64> {
        let step = input.motion.inverse();
        let pose = match self.pose {
            None => {
                // The first frame: placed at the start (or the first fix) in the phone's orientation.
                let position = match (self.start, self.mode, input.fix) {
                    (Some(start), _, _) => start,
                    (None, Mode::Gps | Mode::Full | Mode::Weighted, Some((fix, accuracy))) => {
                        self.variance = self.accuracy(accuracy).powi(2);
                        self.fix_at_s = Some(input.time_s);
                        Vector3::new(fix.x, fix.y, 0.0)
                    }
                    (None, _, _) => Vector3::zeros(),
                };
                self.phone_at_s = input.phone.map(|_| input.time_s);
                Isometry3::from_parts(
                    Translation3::from(position),
                    input.phone.unwrap_or_else(UnitQuaternion::identity),
                )
            }
            Some(previous) => match self.mode {
                Mode::Vo | Mode::Gps => previous * step,
                Mode::VoRotation | Mode::Full => {
                    // Eq. 4.2: the previous pose with the phone's rotation, then VO's motion.
                    let rotation = input.phone.unwrap_or(previous.rotation);
                    let moved = Isometry3::from_parts(previous.translation, rotation) * step;
                    let mut pose = Isometry3::from_parts(moved.translation, rotation);
                    if let (Mode::Full, Some((fix, _))) = (self.mode, input.fix) {
                        pose.translation.vector.x = fix.x;
                        pose.translation.vector.y = fix.y;
                    }
                    pose
                }
                Mode::Weighted => self.weighted(previous, &step, input),
            },
        };
        self.pose = Some(pose);
        pose
    }

    fn accuracy(&self, reported: Option<f64>) -> f64 {
        reported.filter(|a| *a > 0.0).unwrap_or(self.weights.default_accuracy_m)
    }

    fn weighted(&mut self, previous: Isometry3<f64>, step: &Isometry3<f64>, input: &FrameInput) -> Isometry3<f64> {
        // VO's translation in the previous orientation (eq. 4.2), VO's rotation propagated.
        let mut pose = previous * step;
        let vo = *self.vo_orientation.insert(self.vo_orientation.unwrap_or(previous.rotation) * step.rotation);
        let travelled = step.translation.vector.norm();
        self.rotation_variance += self.weights.vo_rotation_variance_per_m * travelled;
        if let Some(phone) = input.phone {
            // The phone's tilt always (gravity); its heading unless the magnetometer is disturbed.
            let target = if self.heading_check.trusts(&phone, &vo, &pose.rotation) {
                phone
            } else {
                self.rejected_rotations += 1;
                with_heading(&phone, &pose.rotation)
            };
            // A scalar Kalman update of the orientation: the share of the way toward the phone.
            let measurement = self.weights.phone_rotation_variance
                * correlated(&mut self.phone_at_s, input.time_s, self.weights.phone_correlation_s);
            let gain = self.rotation_variance / (self.rotation_variance + measurement);
            pose.rotation = pose.rotation.slerp(&target, gain);
            self.rotation_variance *= 1.0 - gain;
        }
        self.variance += (self.weights.vo_drift * travelled).powi(2);
        if let Some((fix, accuracy)) = input.fix {
            // A scalar Kalman update of the horizontal position.
            let measurement = self.accuracy(accuracy).powi(2)
                * correlated(&mut self.fix_at_s, input.time_s, self.weights.gps_correlation_s);
            let gain = self.variance / (self.variance + measurement);
            let horizontal = Vector2::new(pose.translation.vector.x, pose.translation.vector.y);
            let corrected = horizontal + gain * (Vector2::new(fix.x, fix.y) - horizontal);
            pose.translation.vector.x = corrected.x;
            pose.translation.vector.y = corrected.y;
            self.variance *= 1.0 - gain;
        }
        pose
    }
}

/// How many times its own variance a reading at `now_s` counts with, when its error stays the
/// same over `correlation_s` and the last reading was at `last_s` (updated to now): readings
/// closer together than that share their error, so together they tell no more than one. The
/// first reading's error is the start's own.
fn correlated(last_s: &mut Option<f64>, now_s: f64, correlation_s: f64) -> f64 {
    match last_s.replace(now_s) {
        Some(last) if correlation_s > 0.0 => (correlation_s / (now_s - last).max(0.0)).max(1.0),
        _ => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const WEIGHTS: Weights = Weights {
        vo_rotation_variance_per_m: 0.01,
        phone_rotation_variance: 0.001,
        phone_correlation_s: 0.0,
        gps_correlation_s: 0.0,
        rotation_gate_rad: 0.05,
        rotation_window: 10,
        vo_drift: 0.05,
        default_accuracy_m: 5.0,
    };

    fn forward(m: f64) -> Isometry3<f64> {
        // The previous frame's points come `m` closer: the camera moved `m` along its z.
        Isometry3::translation(0.0, 0.0, -m)
    }

    fn run(mode: Mode, inputs: &[FrameInput]) -> Vec<Isometry3<f64>> {
        let mut estimator = Estimator::new(mode, WEIGHTS, Some(Vector3::zeros()));
        inputs.iter().map(|i| estimator.frame(i)).collect()
    }

    #[test]
    fn eq_4_2_applies_vo_translation_in_the_phones_rotation() {
        // The camera looks east (z → east) according to the phone; VO drives 1 m forward per frame.
        let east = crate::geo::camera_in_device(0.0) * UnitQuaternion::identity();
        let east = UnitQuaternion::from_euler_angles(0.0, 0.0, -std::f64::consts::FRAC_PI_2) * east;
        let inputs: Vec<FrameInput> =
            (0..4).map(|_| FrameInput { motion: forward(1.0), time_s: 0.0, phone: Some(east), fix: None }).collect();
        let poses = run(Mode::VoRotation, &inputs);
        let end = poses[3].translation.vector;
        assert!((end - Vector3::new(3.0, 0.0, 0.0)).norm() < 1e-9, "{end}");
    }

    #[test]
    fn full_mode_resets_to_fixes_and_weighted_mode_averages_them() {
        let north = crate::geo::camera_in_device(0.0);
        let mut inputs: Vec<FrameInput> =
            (0..11).map(|_| FrameInput { motion: forward(1.0), time_s: 0.0, phone: Some(north), fix: None }).collect();
        inputs[10].fix = Some((Vector3::new(4.0, 10.0, 0.0), Some(3.0)));
        let full = run(Mode::Full, &inputs)[10].translation.vector;
        assert!((full.x - 4.0).abs() < 1e-9 && (full.y - 10.0).abs() < 1e-9, "reset: {full}");
        let weighted = run(Mode::Weighted, &inputs)[10].translation.vector;
        // VO says (0, 10); after 10 m its sigma is 0.05·√10 m against the fix's 3 m: it barely moves.
        assert!(weighted.x > 0.0 && weighted.x < 0.1 && (weighted.y - 10.0).abs() < 1e-6, "weighted: {weighted}");
        let vo = run(Mode::Vo, &inputs)[10].translation.vector;
        assert!((vo - Vector3::new(0.0, 10.0, 0.0)).norm() < 1e-9, "{vo}");
    }

    #[test]
    fn the_phone_pulls_the_orientation_by_how_far_vo_travelled() {
        // The phone's heading 1° off where it started (within the heading check's gate): the
        // further VO went, the less its own orientation is worth against the phone's.
        let north = crate::geo::camera_in_device(0.0);
        let off = UnitQuaternion::from_euler_angles(0.0, 0.0, 1f64.to_radians()) * north;
        let pulled = |step_m: f64| {
            let mut inputs = vec![FrameInput { motion: forward(step_m), time_s: 0.0, phone: Some(north), fix: None }];
            inputs.extend((0..10).map(|_| FrameInput {
                motion: forward(step_m),
                time_s: 0.0,
                phone: Some(off),
                fix: None,
            }));
            run(Mode::Weighted, &inputs)[10].rotation.angle_to(&north).to_degrees()
        };
        let (still, walking, driving) = (pulled(0.0), pulled(0.05), pulled(1.0));
        assert!(still < walking && walking < driving && driving <= 1.0 + 1e-9, "{still} {walking} {driving}");
        // Standing still, the phone's readings are only averaged: ten of them against the first.
        assert!((still - 10.0 / 11.0).abs() < 1e-3, "{still:.4}°");
    }

    #[test]
    fn readings_whose_error_persists_count_as_one() {
        // 10 s of walking at 30 frames/s, the phone 1° off and a fix 5 m east every second;
        // first as if every error were fresh, then as errors that last a minute and 30 s.
        let north = crate::geo::camera_in_device(0.0);
        let off = UnitQuaternion::from_euler_angles(0.0, 0.0, 1f64.to_radians()) * north;
        let end = |phone_correlation_s, gps_correlation_s| {
            // VO's heading good to 0.5° per 100 m against the phone's 10°; its position poor
            // (all of each step), so that the fixes pull.
            let weights = Weights {
                vo_rotation_variance_per_m: 0.5f64.to_radians().powi(2) / 100.0,
                phone_rotation_variance: 10f64.to_radians().powi(2),
                vo_drift: 1.0,
                phone_correlation_s,
                gps_correlation_s,
                ..WEIGHTS
            };
            let mut estimator = Estimator::new(Mode::Weighted, weights, Some(Vector3::zeros()));
            let poses = (0..300).map(|i| {
                let phone = Some(if i == 0 { north } else { off });
                let fix = (i % 30 == 29).then(|| (Vector3::new(5.0, 0.05 * f64::from(i + 1), 0.0), Some(5.0)));
                estimator.frame(&FrameInput { motion: forward(0.05), time_s: f64::from(i) / 30.0, phone, fix })
            });
            let end = poses.last().unwrap();
            (end.rotation.angle_to(&north).to_degrees(), end.translation.vector.x)
        };
        let ((fresh_turn, fresh_east), (lasting_turn, lasting_east)) = (end(0.0, 0.0), end(60.0, 30.0));
        assert!(fresh_turn > 0.9, "fresh errors average out: pulled {fresh_turn:.3}° of 1°");
        // Ten seconds of a minute's error are a sixth of a reading, against the start's one.
        assert!(lasting_turn < 0.2, "a lasting error is one reading: {lasting_turn:.4}°");
        assert!(lasting_east < fresh_east / 10.0, "and one fix: {lasting_east:.4} m against {fresh_east:.4} m");
    }

    #[test]
    fn a_disturbed_phone_is_not_followed() {
        let north = crate::geo::camera_in_device(0.0);
        // The magnetometer swings 30° away while VO says the rig drives straight.
        let pulled = UnitQuaternion::from_euler_angles(0.0, 0.0, 30f64.to_radians()) * north;
        let mut inputs: Vec<FrameInput> =
            (0..20).map(|_| FrameInput { motion: forward(1.0), time_s: 0.0, phone: Some(north), fix: None }).collect();
        for input in &mut inputs[5..] {
            input.phone = Some(pulled);
        }
        let mut estimator = Estimator::new(Mode::Weighted, WEIGHTS, Some(Vector3::zeros()));
        let end = inputs.iter().map(|i| estimator.frame(i)).last().unwrap();
        assert!(
            end.rotation.angle_to(&north) < 1e-6,
            "kept heading north: {}",
            end.rotation.angle_to(&north).to_degrees()
        );
        assert_eq!(estimator.rejected_rotations, 15);
        let rotation_mode = run(Mode::VoRotation, &inputs)[19];
        assert!(rotation_mode.rotation.angle_to(&pulled) < 1e-9, "eq. 4.2 follows the phone");
    }
}
