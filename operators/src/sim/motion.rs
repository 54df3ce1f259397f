//! Where the rig (and, for calibration, the board) is at any time.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::scenario::{Board, PathSpec, Rig};

/// A closed curve through the waypoints, sampled densely by arc length.
pub struct Trajectory {
    /// Points along the loop and their cumulative distance.
    samples: Vec<(Vector3<f64>, f64)>,
    length: f64,
    speed: f64,
    bob: f64,
    shake: f64,
    step_hz: f64,
    height: f64,
}

/// Catmull-Rom interpolation of four points.
fn catmull_rom(p0: Vector3<f64>, p1: Vector3<f64>, p2: Vector3<f64>, p3: Vector3<f64>, t: f64) -> Vector3<f64> {
    let (t2, t3) = (t * t, t * t * t);
    0.5 * ((2.0 * p1)
        + (p2 - p0) * t
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
}

impl Trajectory {
    /// The rig's path; the rig starts at the first waypoint heading to the second.
    pub fn new(path: &PathSpec, rig: &Rig) -> Self {
        let points: Vec<Vector3<f64>> = path.waypoints.iter().map(|w| Vector3::new(w[0], w[1], 0.0)).collect();
        let n = points.len();
        let mut samples = Vec::new();
        let mut length = 0.0;
        let mut previous: Option<Vector3<f64>> = None;
        for i in 0..n {
            let (p0, p1, p2, p3) = (points[(i + n - 1) % n], points[i], points[(i + 1) % n], points[(i + 2) % n]);
            for k in 0..400 {
                let p = catmull_rom(p0, p1, p2, p3, k as f64 / 400.0);
                if let Some(q) = previous {
                    length += (p - q).norm();
                }
                samples.push((p, length));
                previous = Some(p);
            }
        }
        length += (samples[0].0 - previous.expect("samples")).norm();
        Self {
            samples,
            length,
            speed: path.speed_mps,
            bob: path.bob_m,
            shake: path.shake_deg.to_radians(),
            step_hz: path.step_hz,
            height: rig.height_m,
        }
    }

    /// Length of one lap, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// The ground point and direction of travel at distance `s` along the loop.
    fn at_distance(&self, s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let s = s.rem_euclid(self.length);
        let i = self.samples.partition_point(|(_, d)| *d <= s).clamp(1, self.samples.len());
        let (a, da) = self.samples[i - 1];
        let (b, db) = self.samples.get(i).copied().unwrap_or((self.samples[0].0, self.length));
        let t = if db > da { (s - da) / (db - da) } else { 0.0 };
        let direction = (b - a).try_normalize(1e-9).unwrap_or(Vector3::x());
        (a + (b - a) * t, direction)
    }

    /// The rig body's pose at time `t` (body axes: x right, y forward, z up).
    pub fn body(&self, t: f64) -> Isometry3<f64> {
        self.body_at(self.speed * t, t)
    }

    /// The rig body's pose `s` metres along the loop, at time `t` (for the gait).
    pub fn body_at(&self, s: f64, t: f64) -> Isometry3<f64> {
        let (ground, _) = self.at_distance(s);
        // Heading from a short chord: smooth through the spline's corners.
        let ahead = self.at_distance(s + 0.5).0 - self.at_distance(s - 0.5).0;
        let forward = ahead.try_normalize(1e-9).unwrap_or(Vector3::y());
        let yaw = forward.y.atan2(forward.x) - std::f64::consts::FRAC_PI_2;
        let phase = 2.0 * std::f64::consts::PI * self.step_hz * t;
        let up = self.height + self.bob * phase.sin();
        // Incommensurate harmonics of the gait, so the sway never quite repeats.
        let a = self.shake;
        let pitch = a * (0.7 * phase.sin() + 0.3 * (2.3 * phase + 1.0).sin());
        let sway = a * (0.6 * (phase / 2.0 + 0.5).sin() + 0.4 * (1.7 * phase).sin());
        let roll = 0.004 * (phase / 2.0).sin() * (self.bob / 0.02).min(1.0) + 0.5 * a * (phase / 2.0 + 2.0).sin();
        let rotation = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw + sway)
            * UnitQuaternion::from_euler_angles(pitch, roll, 0.0);
        Isometry3::from_parts(Translation3::new(ground.x, ground.y, up), rotation)
    }
}

/// How the calibration board moves: still poses joined by smooth moves.
pub struct BoardMotion {
    poses: Vec<Isometry3<f64>>,
    move_s: f64,
    still_s: f64,
}

impl BoardMotion {
    /// Random still poses in front of a rig at the origin looking north.
    pub fn new(board: &Board, camera_height: f64, seed: u64, duration_s: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb0a2d);
        let count = (duration_s / (board.move_s + board.still_s)).ceil() as usize + 2;
        let poses = (0..count)
            .map(|_| {
                let distance = board.distance_m[0] + rng.random::<f64>() * (board.distance_m[1] - board.distance_m[0]);
                let lateral = (rng.random::<f64>() - 0.5) * 0.5 * distance;
                let vertical = (rng.random::<f64>() - 0.5) * 0.3 * distance;
                let tilt = |range: f64, rng: &mut ChaCha8Rng| (rng.random::<f64>() - 0.5) * range.to_radians();
                // Board axes: x along its width, y up its height, z out of its face toward the rig.
                let facing = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, std::f64::consts::PI);
                let turn =
                    UnitQuaternion::from_euler_angles(tilt(50.0, &mut rng), tilt(50.0, &mut rng), tilt(30.0, &mut rng));
                Isometry3::from_parts(Translation3::new(lateral, distance, camera_height + vertical), facing * turn)
            })
            .collect();
        Self { poses, move_s: board.move_s, still_s: board.still_s }
    }

    /// The board's pose (board to world) at time `t`.
    pub fn at(&self, t: f64) -> Isometry3<f64> {
        let period = self.move_s + self.still_s;
        let k = ((t / period) as usize).min(self.poses.len() - 2);
        let within = t - k as f64 * period;
        if within < self.still_s {
            return self.poses[k];
        }
        let s = ((within - self.still_s) / self.move_s).clamp(0.0, 1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let (a, b) = (self.poses[k], self.poses[k + 1]);
        let translation = a.translation.vector.lerp(&b.translation.vector, s);
        Isometry3::from_parts(Translation3::from(translation), a.rotation.slerp(&b.rotation, s))
    }
}

/// Finite-difference acceleration of the body at `t`, world axes, m/s².
pub fn acceleration(body: impl Fn(f64) -> Isometry3<f64>, t: f64) -> Vector3<f64> {
    let h = 0.01;
    let p = |t: f64| body(t).translation.vector;
    (p(t + h) - 2.0 * p(t) + p(t - h)) / (h * h)
}
