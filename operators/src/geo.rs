//! Geodesy for the phone's sensors: a local east-north-up frame around a
//! reference point, and magnetic declination from the World Magnetic Model.

use world_magnetic_model::GeomagneticField;
use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::degree;
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;

/// Mean Earth radius, m (the local frames here span a few kilometres at most).
const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// A local east-north-up frame, tangent at a reference point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    /// Reference latitude, degrees.
    pub latitude_deg: f64,
    /// Reference longitude, degrees.
    pub longitude_deg: f64,
    /// Reference altitude, m.
    pub altitude_m: f64,
}

impl LocalFrame {
    /// Latitude, longitude and altitude of a point `east`, `north`, `up` metres from the reference.
    pub fn to_geodetic(&self, east: f64, north: f64, up: f64) -> (f64, f64, f64) {
        let lat = self.latitude_deg + (north / EARTH_RADIUS_M).to_degrees();
        let lon = self.longitude_deg + (east / (EARTH_RADIUS_M * self.latitude_deg.to_radians().cos())).to_degrees();
        (lat, lon, self.altitude_m + up)
    }

    /// East, north, up metres of a geodetic point from the reference.
    pub fn to_local(&self, latitude_deg: f64, longitude_deg: f64, altitude_m: f64) -> (f64, f64, f64) {
        let north = (latitude_deg - self.latitude_deg).to_radians() * EARTH_RADIUS_M;
        let east =
            (longitude_deg - self.longitude_deg).to_radians() * EARTH_RADIUS_M * self.latitude_deg.to_radians().cos();
        (east, north, altitude_m - self.altitude_m)
    }
}

/// A forward-looking camera's axes (x right, y down, z forward) in a device's
/// (x right, y forward, z up: a phone lying face up, top forward), the
/// camera tilted down by `pitch_deg`.
pub fn camera_in_device(pitch_deg: f64) -> nalgebra::UnitQuaternion<f64> {
    let axes = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0);
    let axes = nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(axes));
    axes * nalgebra::UnitQuaternion::from_euler_angles(-pitch_deg.to_radians(), 0.0, 0.0)
}

/// Why the declination could not be computed.
#[derive(Debug, thiserror::Error)]
#[error("no magnetic declination for {latitude_deg}°, {longitude_deg}° on {date}: {reason}")]
pub struct DeclinationError {
    latitude_deg: f64,
    longitude_deg: f64,
    date: String,
    reason: String,
}

/// Magnetic declination (degrees east of true north) from the World Magnetic
/// Model at a place and date (`YYYY-MM-DD`, within the model's validity).
pub fn declination_deg(
    latitude_deg: f64,
    longitude_deg: f64,
    altitude_m: f64,
    date: &str,
) -> Result<f64, DeclinationError> {
    let error = |reason: String| DeclinationError { latitude_deg, longitude_deg, date: date.into(), reason };
    let parts: Vec<u32> = date.split('-').filter_map(|p| p.parse().ok()).collect();
    let [year, month, day] = parts[..] else { return Err(error("dates are written YYYY-MM-DD".into())) };
    let month = Month::try_from(month as u8).map_err(|e| error(e.to_string()))?;
    let date = Date::from_calendar_date(year as i32, month, day as u8).map_err(|e| error(e.to_string()))?;
    let field = GeomagneticField::new(
        Length::new::<meter>(altitude_m as f32),
        Angle::new::<degree>(latitude_deg as f32),
        Angle::new::<degree>(longitude_deg as f32),
        date,
    )
    .map_err(|e| error(e.to_string()))?;
    Ok(field.declination().get::<degree>() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_frame_round_trips() {
        let frame = LocalFrame { latitude_deg: -29.72, longitude_deg: -53.72, altitude_m: 100.0 };
        let (lat, lon, alt) = frame.to_geodetic(120.0, -45.0, 3.0);
        let (e, n, u) = frame.to_local(lat, lon, alt);
        assert!((e - 120.0).abs() < 1e-6 && (n + 45.0).abs() < 1e-6 && (u - 3.0).abs() < 1e-9);
    }

    #[test]
    fn declination_matches_the_model_at_known_places() {
        // Santa Maria (RS, Brazil) sits in the South Atlantic anomaly's west: about 15-16° west.
        let santa_maria = declination_deg(-29.72, -53.72, 100.0, "2026-06-01").unwrap();
        assert!((-18.0..-13.0).contains(&santa_maria), "{santa_maria}");
        // Near the agonic line through Europe: close to zero, east.
        let rome = declination_deg(41.9, 12.5, 20.0, "2026-06-01").unwrap();
        assert!((2.0..6.0).contains(&rome), "{rome}");
        assert!(declination_deg(0.0, 0.0, 0.0, "1990-01-01").is_err(), "outside the model's years");
    }
}
