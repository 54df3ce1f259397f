//! The disparity offset, calibrated online: each frame's measurement (from
//! [`super::motion::refine_jointly`] with the offset free) folded into a
//! running mean weighted by how well the frame pins it down.

use super::fading::FadingMean;

/// Frames over which old measurements fade: the offset is the rig's
/// calibration, steady over minutes, so it is averaged long, yet a rig that
/// warms up or is knocked is followed.
const MEMORY_FRAMES: f64 = 500.0;

/// A frame's measurement this far from the estimate is a bad frame, not a
/// change of calibration, px (a good frame measures it within about 0.1 px).
const PLAUSIBLE_PX: f64 = 1.0;

/// How far the start value is trusted, px (1 sigma): it weighs as a measurement,
/// so a few poorly conditioned frames (slow motion, far points) cannot move it far.
const START_SIGMA_PX: f64 = 0.1;

/// The running estimate of a rig's disparity offset.
#[derive(Debug, Clone, Copy)]
pub struct OffsetEstimate(FadingMean);

impl OffsetEstimate {
    /// Starts at `start_px`.
    pub fn new(start_px: f64) -> Self {
        Self(FadingMean::new(start_px, START_SIGMA_PX.powi(2), MEMORY_FRAMES))
    }

    /// The estimate, px.
    pub fn value(&self) -> f64 {
        self.0.value()
    }

    /// Folds in one frame's measurement and its variance (px, px²); implausible ones are ignored.
    pub fn update(&mut self, measured: f64, variance: f64) {
        if (measured - self.value()).abs() < PLAUSIBLE_PX {
            self.0.add(measured, variance);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighs_measurements_by_their_precision_and_ignores_wild_ones() {
        let mut offset = OffsetEstimate::new(0.0);
        // The start weighs 100 (0.1 px); a poorly conditioned frame barely moves it.
        offset.update(0.9, 1.0);
        assert!((offset.value() - 0.9 / 101.0).abs() < 1e-4, "{}", offset.value());
        let mut offset = OffsetEstimate::new(0.0);
        offset.update(0.2, 0.0001);
        assert!((offset.value() - 0.2).abs() < 0.01, "a precise one all but sets it: {}", offset.value());
        let before = offset.value();
        offset.update(9.0, 0.0001);
        offset.update(f64::NAN, 0.01);
        offset.update(0.3, 0.0);
        assert_eq!(offset.value(), before, "wild, invalid and zero-variance measurements are ignored");
    }
}
