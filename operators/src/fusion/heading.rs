//! Whether the phone's heading can be trusted. A magnetometer near metal
//! turns the phone's heading where the rig did not turn; tilt comes from
//! gravity and is not affected. So the phone's turns about the vertical are
//! compared with VO's over a window of frames, against how much the two
//! usually disagree: VO's own heading drift differs from place to place
//! (grass and far landmarks drift degrees per metre, a textured street a
//! tenth of that), and a gate fixed for one is wrong for the other.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};

/// Disagreements beyond this many times the usual one are the magnetometer's:
/// about 3 sigma, the median of a normal's magnitude being 0.67 sigma.
const USUAL_TIMES: f64 = 4.5;

/// Windows of disagreements the usual one is the median of: long enough that
/// a disturbance passed through is a minority of them.
const HISTORY_WINDOWS: usize = 20;

/// Windows of disagreements needed before the usual one counts: a disturbance
/// met early must not pass for usual.
const LEAST_HISTORY_WINDOWS: usize = 5;

/// The heading of a camera orientation (camera to ENU, z forward), radians
/// counter-clockwise from east.
pub fn heading(orientation: &UnitQuaternion<f64>) -> f64 {
    let forward = orientation * Vector3::z();
    forward.y.atan2(forward.x)
}

/// `angle` wrapped into (-π, π].
fn wrapped(angle: f64) -> f64 {
    let a = angle.rem_euclid(std::f64::consts::TAU);
    if a > std::f64::consts::PI { a - std::f64::consts::TAU } else { a }
}

/// The phone's heading check.
#[derive(Debug, Clone)]
pub struct HeadingCheck {
    /// The smallest gate, radians: what the phone and VO may always disagree by.
    least_gate: f64,
    window: usize,
    /// Recent (phone, VO) headings, oldest first.
    recent: VecDeque<(f64, f64)>,
    /// Recent disagreements over a window, radians, oldest first.
    history: VecDeque<f64>,
    /// Frames the phone stays distrusted unless it comes back to the estimate.
    distrust: usize,
}

impl HeadingCheck {
    /// A check over `window` frames whose gate is never below `least_gate` radians.
    pub fn new(least_gate: f64, window: usize) -> Self {
        Self { least_gate, window, recent: VecDeque::new(), history: VecDeque::new(), distrust: 0 }
    }

    /// The gate now, radians: the usual disagreement's multiple, or the least gate.
    pub fn gate(&self) -> f64 {
        if self.history.len() < LEAST_HISTORY_WINDOWS * self.window {
            return self.least_gate;
        }
        let mut disagreements: Vec<f64> = self.history.iter().copied().collect();
        let middle = disagreements.len() / 2;
        let usual = *disagreements.select_nth_unstable_by(middle, f64::total_cmp).1;
        (USUAL_TIMES * usual).max(self.least_gate)
    }

    /// Takes this frame's orientations: the phone's, VO's alone (its motions
    /// chained, never corrected) and the estimate's before the phone is
    /// applied; says whether the phone's heading is trusted.
    pub fn trusts(
        &mut self,
        phone: &UnitQuaternion<f64>,
        vo: &UnitQuaternion<f64>,
        estimate: &UnitQuaternion<f64>,
    ) -> bool {
        let (phone, vo, estimate) = (heading(phone), heading(vo), heading(estimate));
        let gate = self.gate();
        if let Some(&(phone_then, vo_then)) = self.recent.front() {
            let disagreement = wrapped((phone - phone_then) - (vo - vo_then)).abs();
            if disagreement > gate {
                // Ten windows, or until the phone points where the estimate does again.
                self.distrust = 10 * self.window;
            } else if self.distrust > 0 && wrapped(phone - estimate).abs() < gate {
                self.distrust = 0;
            }
            if self.recent.len() == self.window {
                self.history.push_back(disagreement);
                if self.history.len() > HISTORY_WINDOWS * self.window {
                    self.history.pop_front();
                }
            }
        }
        self.recent.push_back((phone, vo));
        if self.recent.len() > self.window {
            self.recent.pop_front();
        }
        self.distrust = self.distrust.saturating_sub(1);
        self.distrust == 0
    }
}

/// `phone` turned about the vertical to `heading_of`'s heading: the phone's tilt, another heading.
pub fn with_heading(phone: &UnitQuaternion<f64>, heading_of: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let turn = wrapped(heading(heading_of) - heading(phone));
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn) * phone
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// A camera looking `degrees` left of north, level.
    fn looking(degrees: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), degrees.to_radians()) * crate::geo::camera_in_device(0.0)
    }

    /// Feeds `frames` frames of a phone looking `phone(frame)` and VO turning by `vo_step` a
    /// frame; the estimate takes the phone's heading when trusted, else turns as VO does.
    /// Returns how many of the last 200 frames trusted the phone.
    fn run(
        check: &mut HeadingCheck,
        frames: usize,
        vo_step: &mut impl FnMut() -> f64,
        phone: &dyn Fn(usize) -> f64,
    ) -> usize {
        let (mut vo, mut estimate) = (0.0, 0.0);
        (0..frames)
            .map(|i| {
                let step = vo_step();
                (vo, estimate) = (vo + step, estimate + step);
                let trusted = check.trusts(&looking(phone(i)), &looking(vo), &looking(estimate));
                if trusted {
                    estimate = phone(i);
                }
                trusted
            })
            .skip(frames.saturating_sub(200))
            .filter(|trusted| *trusted)
            .count()
    }

    #[test]
    fn headings_are_measured_from_east() {
        assert!((heading(&looking(0.0)).to_degrees() - 90.0).abs() < 1e-9, "north");
        let turned = with_heading(&looking(30.0), &looking(-10.0));
        assert!(turned.angle_to(&looking(-10.0)) < 1e-9);
    }

    #[test]
    fn a_vo_that_drifts_everywhere_widens_the_gate_and_the_phone_is_followed() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut drifting = || rng.random_range(-1.5..1.5);
        let mut check = HeadingCheck::new(3f64.to_radians(), 10);
        let trusted = run(&mut check, 1000, &mut drifting, &|_| 0.0);
        assert!(check.gate() > 3f64.to_radians(), "gate {:.1}°", check.gate().to_degrees());
        assert!(trusted > 190, "trusted {trusted} of 200");
    }

    #[test]
    fn a_disturbance_stands_out_against_the_usual_disagreement() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut steady = || rng.random_range(-0.1..0.1);
        let mut check = HeadingCheck::new(3f64.to_radians(), 10);
        // 300 frames undisturbed, then metal pulls the phone 20° over 10 frames, for 100 frames.
        let pulled = |i: usize| 20.0 * ((i - 300) as f64 / 10.0).min(1.0);
        let trusted = run(&mut check, 400, &mut steady, &|i| if i < 300 { 0.0 } else { pulled(i) });
        assert!(trusted <= 100 + 3, "trusted {trusted} of 200: the 100 disturbed frames are refused");
        assert!((check.gate().to_degrees() - 3.0).abs() < 1e-9, "VO agrees: the least gate holds");
    }
}
