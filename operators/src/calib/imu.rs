//! `calibrate.imu`: the accelerometer's bias from a stationary stretch.

use std::io::Write as _;
use std::path::PathBuf;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use nalgebra::Vector3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::StereoCalibration;

/// Estimates the linear accelerometer's bias as the mean of its samples while
/// the phone lies still (the calibration dataset's stationary phone), and
/// writes it as `accel_bias` into an existing calibration file. Samples whose
/// magnitude exceeds `max_motion` are taken as motion and left out.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateImu {
    /// The calibration file to add the bias to (made by `calibrate.stereo`).
    pub calibration: PathBuf,
    /// Largest linear acceleration of a still phone, m/s² (bias and noise are far below it).
    #[serde(default = "default_motion")]
    #[schemars(range(min = 0.01, max = 10.0))]
    pub max_motion: f64,
    /// Fewest still samples for an estimate.
    #[serde(default = "default_samples")]
    #[schemars(range(min = 1))]
    pub min_samples: u64,
}

fn default_motion() -> f64 {
    0.5
}

fn default_samples() -> u64 {
    100
}

impl BuiltinOperator for CalibrateImu {
    const NAME: &'static str = "calibrate.imu";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![PortSpec::new("acceleration", PortType::Acceleration, "Linear acceleration of the still phone")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        StereoCalibration::read(&ctx.resolve(&self.calibration))
            .map(|_| ())
            .map_err(|e| BuildError::param("calibration", e.to_string()))
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let path = ctx.resolve(&self.calibration);
        Ok(NodeImpl::Sink(Box::new(BiasEstimator { config: self, path, sum: Vector3::zeros(), still: 0, moving: 0 })))
    }
}

struct BiasEstimator {
    config: CalibrateImu,
    path: PathBuf,
    sum: Vector3<f64>,
    still: u64,
    moving: u64,
}

impl Sink for BiasEstimator {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let Payload::Acceleration(a) = &msg.payload else {
            return Err("calibrate.imu takes acceleration samples".into());
        };
        if a.linear.norm() > self.config.max_motion {
            self.moving += 1;
        } else {
            self.sum += a.linear;
            self.still += 1;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        if self.still < self.config.min_samples {
            return Err(format!(
                "only {} still samples ({} moving): the bias needs at least {}; record the phone lying still",
                self.still, self.moving, self.config.min_samples
            )
            .into());
        }
        let bias = self.sum / self.still as f64;
        let mut calibration = StereoCalibration::read(&self.path)?;
        calibration.accel_bias = Some([bias.x, bias.y, bias.z]);
        calibration.write(&self.path, &[("accel_bias_samples", self.still as f64)])?;
        let _ = writeln!(
            std::io::stderr(),
            "accelerometer bias {:.4} {:.4} {:.4} m/s² from {} still samples; written to {}",
            bias.x,
            bias.y,
            bias.z,
            self.still,
            self.path.display()
        );
        Ok(())
    }
}
