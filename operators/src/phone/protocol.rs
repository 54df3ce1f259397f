//! The phone protocol (docs/phone.md): one sample per line, JSON or NMEA 0183.
//! Pure parsing, no I/O: the server and the fuzz target share it.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::Deserialize;

/// One decoded line.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// The device names itself (first line of a connection, optional).
    Hello {
        /// Device name.
        device: String,
    },
    /// A 3-axis or rotation reading on the device's clock.
    Sensor {
        /// What was measured.
        kind: SensorKind,
        /// Device time, ns (Android's SensorEvent.timestamp).
        device_ns: i64,
        /// The values (x, y, z).
        values: Vector3<f64>,
        /// Rotation vector only: the unit quaternion.
        rotation: Option<UnitQuaternion<f64>>,
        /// Reported accuracy (radians for the rotation vector), where given.
        accuracy: Option<f64>,
    },
    /// A position fix.
    Fix {
        /// Device time, ns, where the line carries it (JSON); NMEA has only time of day.
        device_ns: Option<i64>,
        /// Latitude, degrees.
        latitude_deg: f64,
        /// Longitude, degrees.
        longitude_deg: f64,
        /// Altitude, m.
        altitude_m: Option<f64>,
        /// Horizontal accuracy (1 sigma), m.
        accuracy_m: Option<f64>,
        /// Ground speed, m/s.
        speed_mps: Option<f64>,
        /// Bearing from true north, degrees.
        bearing_deg: Option<f64>,
        /// NMEA only: when the fix was taken, on the satellites' clock.
        utc: Option<UtcTime>,
    },
    /// NMEA GSA: the dilution of precision of the fixes that follow.
    Dilution {
        /// Horizontal dilution of precision.
        hdop: f64,
    },
    /// NMEA VTG: course and speed over ground, for the fixes that follow.
    Course {
        /// Ground speed, m/s.
        speed_mps: Option<f64>,
        /// Course from true north, degrees.
        bearing_deg: Option<f64>,
    },
    /// NMEA ZDA: the date and time, UTC.
    Date {
        /// The time: the date included.
        utc: UtcTime,
    },
}

/// A UTC time as NMEA gives it: always the time of day, the date where the
/// sentence carries one (RMC, ZDA).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UtcTime {
    /// Since midnight, ns.
    pub of_day_ns: i64,
    /// Days since 1970-01-01.
    pub days: Option<i64>,
}

impl UtcTime {
    /// Nanoseconds since the Unix epoch, given the date.
    pub fn unix_ns(self, days: i64) -> i64 {
        days * DAY_NS + self.of_day_ns
    }
}

/// One day, ns.
pub const DAY_NS: i64 = 86_400_000_000_000;

/// The sensors the protocol carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorKind {
    /// Android's TYPE_ROTATION_VECTOR.
    RotationVector,
    /// TYPE_LINEAR_ACCELERATION (gravity removed), m/s².
    LinearAcceleration,
    /// TYPE_ACCELEROMETER, m/s².
    Accelerometer,
    /// TYPE_GYROSCOPE, rad/s.
    Gyroscope,
    /// TYPE_MAGNETIC_FIELD, µT.
    Magnetometer,
}

/// Why a line was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    /// Not JSON or NMEA at all, or a JSON line of the wrong shape.
    #[error("not a sample: {0}")]
    Malformed(String),
    /// An NMEA sentence whose checksum does not match.
    #[error("NMEA checksum mismatch")]
    Checksum,
    /// A sentence type the protocol does not use (GSV, ...), or one that
    /// says the receiver has no fix: valid, and of no use.
    #[error("unsupported NMEA sentence `{0}`")]
    Unsupported(String),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HelloLine {
    #[serde(rename = "type")]
    _type: String,
    device: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GpsLine {
    #[serde(rename = "type")]
    _type: String,
    t: Option<i64>,
    lat: f64,
    lon: f64,
    alt: Option<f64>,
    accuracy: Option<f64>,
    speed: Option<f64>,
    bearing: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorLine {
    #[serde(rename = "type")]
    kind: SensorKind,
    t: i64,
    values: Vec<f64>,
    accuracy: Option<f64>,
}

fn malformed(message: impl Into<String>) -> ParseError {
    ParseError::Malformed(message.into())
}

/// Parses one line (without its newline).
pub fn parse_line(line: &str) -> Result<Sample, ParseError> {
    let line = line.trim();
    if line.starts_with('$') {
        return parse_nmea(line);
    }
    let value: serde_json::Value = serde_json::from_str(line).map_err(|e| malformed(e.to_string()))?;
    let kind = value
        .get("type")
        .and_then(|t| t.as_str())
        .map(str::to_owned)
        .ok_or_else(|| malformed("a JSON line needs a \"type\""))?;
    let decode = |e: serde_json::Error| malformed(format!("`{kind}`: {e}"));
    let finite =
        |v: f64, what: &str| if v.is_finite() { Ok(v) } else { Err(malformed(format!("{what} is not finite"))) };
    match kind.as_str() {
        "hello" => {
            let HelloLine { device, .. } = serde_json::from_value(value).map_err(decode)?;
            if device.is_empty() || device.len() > 64 {
                return Err(malformed("a device name has 1 to 64 characters"));
            }
            Ok(Sample::Hello { device })
        }
        "gps" => {
            let GpsLine { t, lat, lon, alt, accuracy, speed, bearing, .. } =
                serde_json::from_value(value).map_err(decode)?;
            if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
                return Err(malformed("lat must be within ±90° and lon within ±180°"));
            }
            if t.is_some_and(|t| t < 0) {
                return Err(malformed("t is a device time in ns and cannot be negative"));
            }
            let not_negative = |v: f64, what: &str| {
                if v >= 0.0 { Ok(v) } else { Err(malformed(format!("{what} cannot be negative"))) }
            };
            let accuracy = accuracy.map(|a| finite(a, "accuracy").and_then(|a| not_negative(a, "accuracy")));
            let speed = speed.map(|s| finite(s, "speed").and_then(|s| not_negative(s, "speed")));
            Ok(Sample::Fix {
                device_ns: t,
                latitude_deg: lat,
                longitude_deg: lon,
                altitude_m: alt.map(|a| finite(a, "alt")).transpose()?,
                accuracy_m: accuracy.transpose()?,
                speed_mps: speed.transpose()?,
                bearing_deg: bearing.map(|b| finite(b, "bearing")).transpose()?,
                utc: None,
            })
        }
        _ => {
            let SensorLine { kind, t, values, accuracy } = serde_json::from_value(value).map_err(decode)?;
            if values.iter().any(|v| !v.is_finite()) {
                return Err(malformed("values must be finite numbers"));
            }
            if t < 0 {
                return Err(malformed("t is a device time in ns and cannot be negative"));
            }
            let rotation = match (kind, values.as_slice()) {
                // Android gives x, y, z and optionally w (= cos θ/2).
                (SensorKind::RotationVector, [x, y, z, rest @ ..]) if rest.len() <= 1 => {
                    Some(unit_rotation([*x, *y, *z], rest.first().copied())?)
                }
                (SensorKind::RotationVector, _) => return Err(malformed("a rotation vector has 3 or 4 values")),
                (_, [_, _, _]) => None,
                _ => return Err(malformed("a 3-axis sensor has 3 values")),
            };
            Ok(Sample::Sensor {
                kind,
                device_ns: t,
                values: Vector3::new(values[0], values[1], values[2]),
                rotation,
                // Android reports an unknown accuracy as -1.
                accuracy: accuracy.filter(|a| a.is_finite() && *a >= 0.0),
            })
        }
    }
}

/// A rotation vector's quaternion from x, y, z and, where given, w (else
/// derived, as Android does), if it is (nearly) a unit one.
pub(super) fn unit_rotation([x, y, z]: [f64; 3], w: Option<f64>) -> Result<UnitQuaternion<f64>, ParseError> {
    let w = w.unwrap_or_else(|| (1.0 - x * x - y * y - z * z).max(0.0).sqrt());
    let q = Quaternion::new(w, x, y, z);
    if !q.coords.iter().all(|c| c.is_finite()) || (q.norm() - 1.0).abs() > 0.05 {
        return Err(malformed("a rotation vector must be (nearly) a unit quaternion"));
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// `ddmm.mmmm` + hemisphere to signed degrees.
fn nmea_angle(value: &str, hemisphere: &str, degree_digits: usize) -> Result<f64, ParseError> {
    if value.len() < degree_digits + 2 || !value.is_char_boundary(degree_digits) {
        return Err(malformed("bad NMEA coordinate"));
    }
    let degrees: f64 = value[..degree_digits].parse().map_err(|_| malformed("bad NMEA degrees"))?;
    let minutes: f64 = value[degree_digits..].parse().map_err(|_| malformed("bad NMEA minutes"))?;
    if !(0.0..60.0).contains(&minutes) {
        return Err(malformed("NMEA minutes out of range"));
    }
    let angle = degrees + minutes / 60.0;
    match hemisphere {
        "N" | "E" => Ok(angle),
        "S" | "W" => Ok(-angle),
        _ => Err(malformed("bad NMEA hemisphere")),
    }
}

/// `hhmmss` or `hhmmss.sss` to ns since midnight.
fn nmea_time(value: &str) -> Result<i64, ParseError> {
    let bad = || malformed("bad NMEA time of day");
    let (whole, fraction) = value.split_once('.').unwrap_or((value, ""));
    if whole.len() != 6 || !whole.bytes().all(|b| b.is_ascii_digit()) || !fraction.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad());
    }
    let part = |range: std::ops::Range<usize>| whole[range].parse::<i64>().map_err(|_| bad());
    let (h, m, s) = (part(0..2)?, part(2..4)?, part(4..6)?);
    // 60 s: a leap second.
    if h > 23 || m > 59 || s > 60 {
        return Err(bad());
    }
    let digits = &fraction[..fraction.len().min(9)];
    let nanos = if digits.is_empty() {
        0
    } else {
        digits.parse::<i64>().map_err(|_| bad())? * 10i64.pow(9 - digits.len() as u32)
    };
    Ok(((h * 60 + m) * 60 + s) * 1_000_000_000 + nanos)
}

/// Days since 1970-01-01 of a calendar date (proleptic Gregorian), if it is one.
fn days_from_civil(year: i64, month: i64, day: i64) -> Result<i64, ParseError> {
    let leap = year % 4 == 0 && (year % 100 != 0 || year % 400 == 0);
    let month_days = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    if !(1..=12).contains(&month) || day < 1 || day > month_days[(month - 1) as usize] || !(1980..=2200).contains(&year)
    {
        return Err(malformed("bad NMEA date"));
    }
    // Howard Hinnant's days_from_civil: years start in March, so the leap day ends one.
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let year_of_era = y - era * 400;
    let day_of_year = (153 * ((month + 9) % 12) + 2) / 5 + day - 1;
    let day_of_era = year_of_era * 365 + year_of_era / 4 - year_of_era / 100 + day_of_year;
    Ok(era * 146_097 + day_of_era - 719_468)
}

/// GGA, RMC and GLL (positions), VTG (course and speed), GSA (HDOP) and
/// ZDA (date) sentences from any talker (GP, GN, GL, ...), checksum verified
/// when present.
fn parse_nmea(line: &str) -> Result<Sample, ParseError> {
    let body = &line[1..];
    let body = match body.rsplit_once('*') {
        Some((body, checksum)) => {
            let expected = u8::from_str_radix(checksum.trim(), 16).map_err(|_| ParseError::Checksum)?;
            if body.bytes().fold(0u8, |x, b| x ^ b) != expected {
                return Err(ParseError::Checksum);
            }
            body
        }
        None => body,
    };
    let fields: Vec<&str> = body.split(',').collect();
    let name = fields[0];
    let kind = name.get(2..).unwrap_or_default();
    let field = |i: usize| fields.get(i).copied().unwrap_or_default();
    let number = |i: usize| -> Result<Option<f64>, ParseError> {
        match field(i) {
            "" => Ok(None),
            text => text
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .map(Some)
                .ok_or_else(|| malformed(format!("bad number in {kind}"))),
        }
    };
    let time = |i: usize| -> Result<Option<i64>, ParseError> {
        match field(i) {
            "" => Ok(None),
            text => nmea_time(text).map(Some),
        }
    };
    let no_fix = || ParseError::Unsupported(format!("{kind} without a fix"));
    let fix = |lat: usize, lon: usize, utc: Option<UtcTime>| -> Result<Sample, ParseError> {
        Ok(Sample::Fix {
            device_ns: None,
            latitude_deg: nmea_angle(field(lat), field(lat + 1), 2)?,
            longitude_deg: nmea_angle(field(lon), field(lon + 1), 3)?,
            altitude_m: None,
            accuracy_m: None,
            speed_mps: None,
            bearing_deg: None,
            utc,
        })
    };
    let of_day = |i: usize| -> Result<Option<UtcTime>, ParseError> {
        Ok(time(i)?.map(|of_day_ns| UtcTime { of_day_ns, days: None }))
    };
    match kind {
        "GGA" => {
            if field(6) == "0" || field(6).is_empty() {
                return Err(no_fix());
            }
            let mut sample = fix(2, 4, of_day(1)?)?;
            if let Sample::Fix { altitude_m, accuracy_m, .. } = &mut sample {
                *altitude_m = number(9)?;
                *accuracy_m = number(8)?.map(hdop_to_accuracy);
            }
            Ok(sample)
        }
        "RMC" => {
            if field(2) != "A" {
                return Err(no_fix());
            }
            let date = field(9);
            let days = match date.len() {
                0 => None,
                6 if date.bytes().all(|b| b.is_ascii_digit()) => {
                    let part = |r: std::ops::Range<usize>| date[r].parse::<i64>().unwrap_or_default();
                    // Two-digit years: GPS began in 1980.
                    let year = part(4..6) + if part(4..6) >= 80 { 1900 } else { 2000 };
                    Some(days_from_civil(year, part(2..4), part(0..2))?)
                }
                _ => return Err(malformed("bad RMC date")),
            };
            let utc = time(1)?.map(|of_day_ns| UtcTime { of_day_ns, days });
            let mut sample = fix(3, 5, utc)?;
            if let Sample::Fix { speed_mps, bearing_deg, .. } = &mut sample {
                *speed_mps = number(7)?.map(knots_to_mps);
                *bearing_deg = number(8)?;
            }
            Ok(sample)
        }
        "GLL" => {
            if field(6) != "A" {
                return Err(no_fix());
            }
            fix(1, 3, of_day(5)?)
        }
        "VTG" => {
            // NMEA 2.3 marks each value with its unit (T, M, N, K) and adds a mode; N: not valid.
            if field(9) == "N" {
                return Err(no_fix());
            }
            let (bearing, knots, kmh) = if field(2) == "T" { (1, 5, 7) } else { (1, 3, 4) };
            let speed = match number(kmh)? {
                Some(kmh) => Some(kmh / 3.6),
                None => number(knots)?.map(knots_to_mps),
            };
            Ok(Sample::Course { speed_mps: speed.filter(|s| *s >= 0.0), bearing_deg: number(bearing)? })
        }
        "GSA" => {
            if field(2) == "1" || field(2).is_empty() {
                return Err(no_fix());
            }
            // Mode, fix type, twelve satellite slots, then PDOP, HDOP, VDOP.
            match number(16)? {
                Some(hdop) if hdop > 0.0 => Ok(Sample::Dilution { hdop }),
                _ => Err(no_fix()),
            }
        }
        "ZDA" => {
            let of_day_ns = time(1)?.ok_or_else(|| malformed("ZDA without a time"))?;
            let part = |i: usize| field(i).parse::<i64>().map_err(|_| malformed("bad ZDA date"));
            let days = days_from_civil(part(4)?, part(3)?, part(2)?)?;
            Ok(Sample::Date { utc: UtcTime { of_day_ns, days: Some(days) } })
        }
        _ => Err(ParseError::Unsupported(name.chars().take(8).collect())),
    }
}

/// HDOP times a typical 5 m user range error: a rough 1-sigma.
pub fn hdop_to_accuracy(hdop: f64) -> f64 {
    hdop * 5.0
}

fn knots_to_mps(knots: f64) -> f64 {
    knots * 0.514_444
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn json_samples_of_every_kind() {
        let rv = parse_line(r#"{"type":"rotation_vector","t":1000,"values":[0,0,0.7071068,0.7071068],"accuracy":0.1}"#);
        let Ok(Sample::Sensor { kind: SensorKind::RotationVector, device_ns: 1000, rotation: Some(q), .. }) = rv else {
            panic!("{rv:?}")
        };
        assert!((q.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        // Without w, it is derived.
        assert!(matches!(
            parse_line(r#"{"type":"rotation_vector","t":1,"values":[0,0,0]}"#),
            Ok(Sample::Sensor { .. })
        ));
        for kind in ["linear_acceleration", "accelerometer", "gyroscope", "magnetometer"] {
            let line = format!(r#"{{"type":"{kind}","t":5,"values":[0.1,-9.8,0.3]}}"#);
            assert!(matches!(parse_line(&line), Ok(Sample::Sensor { device_ns: 5, .. })), "{kind}");
        }
        let fix = parse_line(r#"{"type":"gps","t":7,"lat":-29.7,"lon":-53.7,"alt":95,"accuracy":4.5,"speed":1.2}"#);
        assert!(matches!(fix, Ok(Sample::Fix { device_ns: Some(7), accuracy_m: Some(4.5), .. })), "{fix:?}");
        assert_eq!(parse_line(r#"{"type":"hello","device":"pixel"}"#), Ok(Sample::Hello { device: "pixel".into() }));
    }

    #[test]
    fn nmea_gga_and_rmc() {
        let gga = parse_line("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47").unwrap();
        let Sample::Fix { latitude_deg, longitude_deg, altitude_m, .. } = gga else { panic!() };
        assert!((latitude_deg - 48.1173).abs() < 1e-4 && (longitude_deg - 11.516_667).abs() < 1e-4);
        assert_eq!(altitude_m, Some(545.4));
        let rmc = parse_line("$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A").unwrap();
        assert!(matches!(rmc, Sample::Fix { bearing_deg: Some(b), .. } if (b - 84.4).abs() < 1e-9));
        assert_eq!(
            parse_line("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*48"),
            Err(ParseError::Checksum)
        );
        assert!(matches!(parse_line("$GPGSV,3,1,11*00"), Err(ParseError::Checksum | ParseError::Unsupported(_))));
    }

    #[test]
    fn nmea_gll_vtg_gsa_zda_and_no_fix_sentences() {
        let gll = parse_line("$GPGLL,4916.45,N,12311.12,W,225444.5,A").unwrap();
        let Sample::Fix { latitude_deg, longitude_deg, utc: Some(utc), .. } = gll else { panic!("{gll:?}") };
        assert!((latitude_deg - 49.274_166).abs() < 1e-5 && (longitude_deg + 123.185_333).abs() < 1e-5);
        assert_eq!(utc, UtcTime { of_day_ns: (22 * 3600 + 54 * 60 + 44) * 1_000_000_000 + 500_000_000, days: None });
        let vtg = parse_line("$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48").unwrap();
        assert!(
            matches!(vtg, Sample::Course { speed_mps: Some(s), bearing_deg: Some(54.7) } if (s - 10.2 / 3.6).abs() < 1e-12)
        );
        // NMEA before 2.3 has no unit letters.
        let old = parse_line("$GPVTG,054.7,034.4,005.5,010.2").unwrap();
        assert!(matches!(old, Sample::Course { bearing_deg: Some(54.7), .. }));
        assert_eq!(parse_line("$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39"), Ok(Sample::Dilution { hdop: 1.3 }));
        let zda = parse_line("$GPZDA,201530.00,04,07,2002,00,00*60").unwrap();
        // 2002-07-04 is day 11872 since 1970-01-01.
        assert!(matches!(zda, Sample::Date { utc: UtcTime { days: Some(11872), .. } }));
        let rmc = parse_line("$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A").unwrap();
        // 1994-03-23: day 8847.
        assert!(matches!(rmc, Sample::Fix { utc: Some(UtcTime { days: Some(8847), .. }), .. }));
        // No fix yet: valid sentences of no use, not malformed.
        for line in [
            "$GPGGA,123519,,,,,0,00,,,M,,M,,",
            "$GPGLL,,,,,225444,V,N",
            "$GPGSA,A,1,,,,,,,,,,,,,,,",
            "$GPVTG,,T,,M,,N,,K,N",
            "$GPRMC,123519,V,,,,,,,230394,,",
        ] {
            assert!(matches!(parse_line(line), Err(ParseError::Unsupported(_))), "{line}");
        }
        for line in [
            "$GPZDA,201530.00,31,02,2002,00,00",
            "$GPGLL,4916.45,N,12311.12,W,25444,A",
            "$GPGLL,4916.45,N,12311.12,W,246000,A",
        ] {
            assert!(matches!(parse_line(line), Err(ParseError::Malformed(_))), "{line}");
        }
    }

    /// `count` inputs made from `seeds`: valid lines with random bytes
    /// flipped, cut or spliced in, and every tenth pure noise.
    pub(crate) fn mutated(seeds: &[&str], count: usize, seed: u64) -> impl Iterator<Item = Vec<u8>> {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let seeds: Vec<Vec<u8>> = seeds.iter().map(|s| s.as_bytes().to_vec()).collect();
        (0..count).map(move |i| {
            if i % 10 == 0 {
                return (0..rng.random_range(0..200)).map(|_| rng.random()).collect();
            }
            let mut bytes = seeds[i % seeds.len()].clone();
            for _ in 0..rng.random_range(1..6) {
                let at = rng.random_range(0..bytes.len().max(1));
                match rng.random_range(0..3) {
                    0 if !bytes.is_empty() => bytes[at] = rng.random(),
                    1 => bytes.truncate(at),
                    _ => bytes.insert(at.min(bytes.len()), rng.random()),
                }
            }
            bytes
        })
    }

    #[test]
    fn random_bytes_never_panic() {
        let seeds = [
            r#"{"type":"rotation_vector","t":1000,"values":[0,0,0.7071068,0.7071068],"accuracy":0.1}"#,
            r#"{"type":"gps","t":7,"lat":-29.7,"lon":-53.7,"alt":95,"accuracy":4.5}"#,
            "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47",
            "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A",
            "$GPGLL,4916.45,N,12311.12,W,225444.5,A,A",
            "$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48",
            "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39",
            "$GPZDA,201530.00,04,07,2002,00,00*60",
        ];
        for bytes in mutated(&seeds, 20_000, 42) {
            let _ = parse_line(&String::from_utf8_lossy(&bytes));
        }
    }

    #[test]
    fn malformed_lines_are_refused_not_panicked_on() {
        for line in [
            "",
            "{",
            "null",
            r#"{"type":"rotation_vector","t":1,"values":[1,2]}"#,
            r#"{"type":"rotation_vector","t":1,"values":[3,3,3,3]}"#,
            r#"{"type":"gyroscope","t":"soon","values":[1,2,3]}"#,
            r#"{"type":"gps","lat":91,"lon":0}"#,
            r#"{"type":"teleport","t":1,"values":[1,2,3]}"#,
            "$GPGGA,1,99,N",
            "$GPGGA,123519,48é7.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,",
            "$",
            "$*",
        ] {
            assert!(parse_line(line).is_err(), "{line:?} was accepted");
        }
    }
}
