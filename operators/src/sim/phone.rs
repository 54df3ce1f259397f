//! The phone's sensors as Android reports them: a rotation vector whose
//! heading is relative to magnetic north and drifts, linear acceleration
//! with bias and noise, and GPS with a slowly wandering error.

use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::scenario::Phone;
use crate::geo::LocalFrame;

/// One phone sample, measured and true.
pub struct Reading<T> {
    /// What the phone reports.
    pub measured: T,
    /// What was really the case.
    pub truth: T,
}

/// A GPS fix.
#[derive(Debug, Clone, Copy)]
pub struct Fix {
    /// Latitude, longitude (degrees) and altitude (m).
    pub lla: (f64, f64, f64),
    /// The reported 1-sigma accuracy, m.
    pub accuracy_m: f64,
    /// Ground speed, m/s.
    pub speed_mps: f64,
}

/// The phone's sensor models and their random state.
pub struct PhoneModel {
    config: Phone,
    declination_deg: f64,
    frame: LocalFrame,
    rng: ChaCha8Rng,
    /// Heading drift so far, radians, and when it was last advanced.
    drift: (f64, f64),
    /// GPS error (east, north), its current scale, and when last advanced.
    gps_error: (Vector2<f64>, f64, f64),
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

impl PhoneModel {
    /// A phone at `frame`'s origin, where magnetic north is `declination_deg` east of true north.
    pub fn new(config: Phone, declination_deg: f64, frame: LocalFrame, seed: u64) -> Self {
        let best = config.gps_error_m[0];
        Self {
            config,
            declination_deg,
            frame,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x9407e),
            drift: (0.0, 0.0),
            gps_error: (Vector2::zeros(), best, 0.0),
        }
    }

    /// Heading offset of the magnetic reference at `position`, radians: the
    /// declination, the fusion's drift, and nearby metal pulling it.
    fn heading_error(&mut self, t: f64, position: &Vector3<f64>) -> f64 {
        let (drift, since) = self.drift;
        let dt = (t - since).max(0.0);
        // A random walk: sigma grows with the square root of time (deg per √minute).
        let step = self.config.heading_drift_deg.to_radians() * (dt / 60.0).sqrt() * normal(&mut self.rng);
        self.drift = (drift + step, t);
        let pull: f64 = self
            .config
            .disturbances
            .iter()
            .map(|d| match d.at {
                None => d.heading_deg,
                Some([e, n]) => {
                    let distance = ((position.x - e).powi(2) + (position.y - n).powi(2)).sqrt();
                    d.heading_deg * (-(distance / d.radius_m.max(1.0)).powi(2)).exp()
                }
            })
            .sum();
        self.declination_deg.to_radians() + self.drift.0 + pull.to_radians()
    }

    /// The rotation vector: device (= rig body) to the phone's east-north-up,
    /// whose north is the magnetometer's.
    pub fn orientation(&mut self, t: f64, body: &Isometry3<f64>) -> Reading<UnitQuaternion<f64>> {
        let error = self.heading_error(t, &body.translation.vector);
        let truth = body.rotation;
        let measured = UnitQuaternion::from_euler_angles(0.0, 0.0, error) * truth;
        Reading { measured, truth }
    }

    /// Linear acceleration (gravity removed) in device axes, from the world acceleration.
    pub fn acceleration(&mut self, body: &Isometry3<f64>, world_acceleration: Vector3<f64>) -> Reading<Vector3<f64>> {
        let truth = body.rotation.inverse() * world_acceleration;
        let bias = Vector3::from(self.config.accel_bias);
        let noise = Vector3::from_fn(|_, _| normal(&mut self.rng)) * self.config.accel_noise;
        Reading { measured: truth + bias + noise, truth }
    }

    /// A GPS fix of the phone at `position` (ENU, m) moving at `speed`.
    pub fn gps(&mut self, t: f64, position: &Vector3<f64>, speed_mps: f64) -> Reading<Fix> {
        let (error, scale, since) = self.gps_error;
        let dt = (t - since).max(0.0);
        let tau = self.config.gps_correlation_s.max(1.0);
        let keep = (-dt / tau).exp();
        // The error's scale wanders between best and worst; the error follows
        // an Ornstein-Uhlenbeck process of that scale.
        let [best, worst] = self.config.gps_error_m;
        let target = best + (worst - best) * self.rng.random::<f64>();
        let scale = (scale * keep + target * (1.0 - keep)).clamp(best, worst);
        let fresh = Vector2::new(normal(&mut self.rng), normal(&mut self.rng)) * scale * (1.0 - keep * keep).sqrt();
        let error = error * keep + fresh;
        self.gps_error = (error, scale, t);
        let up_error = 1.5 * scale * normal(&mut self.rng);
        let frame = self.frame;
        let fix = |e: f64, n: f64, up: f64, accuracy| Fix {
            lla: frame.to_geodetic(e, n, up),
            accuracy_m: accuracy,
            speed_mps,
        };
        Reading {
            measured: fix(position.x + error.x, position.y + error.y, position.z + up_error, scale),
            truth: fix(position.x, position.y, position.z, 0.0),
        }
    }
}
