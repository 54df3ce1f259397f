//! The formats of the phone apps people already have (docs/phone.md), each
//! as the app's own documents describe it, decoded into flow's samples:
//!
//! - HyperIMU: CSV lines in the order of the app's sensor list, or JSON
//!   objects keyed by sensor name (ianovir.com's HyperIMU help; HIMUServer);
//! - SensorServer: one JSON object per WebSocket message (its README and
//!   `SensorWebSocketServer.kt`);
//! - Sensor Logger: JSON batches pushed over HTTP (awesome-sensor-logger's
//!   PUSHING.md and UNITS.md).
//!
//! Pure parsing, as [`super::protocol`]: no I/O.

use nalgebra::Vector3;
use serde::Deserialize;
use serde_json::Value;

use super::protocol::{ParseError, Sample, SensorKind, unit_rotation};

fn malformed(message: impl Into<String>) -> ParseError {
    ParseError::Malformed(message.into())
}

/// A 3-axis sample, its values checked.
fn sensor(kind: SensorKind, device_ns: i64, values: [f64; 3]) -> Result<Sample, ParseError> {
    if values.iter().any(|v| !v.is_finite()) {
        return Err(malformed("values must be finite numbers"));
    }
    Ok(Sample::Sensor { kind, device_ns, values: Vector3::from(values), rotation: None, accuracy: None })
}

/// A rotation vector from a quaternion's x, y, z and, where given, w.
fn rotation(device_ns: i64, xyz: [f64; 3], w: Option<f64>, accuracy: Option<f64>) -> Result<Sample, ParseError> {
    Ok(Sample::Sensor {
        kind: SensorKind::RotationVector,
        device_ns,
        values: Vector3::from(xyz),
        rotation: Some(unit_rotation(xyz, w)?),
        accuracy: accuracy.filter(|a| a.is_finite() && *a >= 0.0),
    })
}

/// A fix, its coordinates checked; negative accuracy, speed or bearing mean "unknown" (Android, Sensor Logger).
fn fix(
    device_ns: Option<i64>,
    latitude: f64,
    longitude: f64,
    altitude: Option<f64>,
    accuracy: Option<f64>,
    speed: Option<f64>,
    bearing: Option<f64>,
) -> Result<Sample, ParseError> {
    if !(-90.0..=90.0).contains(&latitude) || !(-180.0..=180.0).contains(&longitude) {
        return Err(malformed("latitude must be within ±90° and longitude within ±180°"));
    }
    let known = |v: Option<f64>| v.filter(|v| v.is_finite() && *v >= 0.0);
    Ok(Sample::Fix {
        device_ns,
        latitude_deg: latitude,
        longitude_deg: longitude,
        altitude_m: altitude.filter(|a| a.is_finite()),
        accuracy_m: known(accuracy),
        speed_mps: known(speed),
        bearing_deg: known(bearing),
        utc: None,
    })
}

/// Milliseconds since the epoch (as the apps give them) to ns, if plausible.
fn from_ms(ms: f64) -> Result<i64, ParseError> {
    // Up to the year 2200: beyond, ns overflow 64 bits soon after.
    if !(0.0..7.3e12).contains(&ms) {
        return Err(malformed("a timestamp must be ms since 1970"));
    }
    // Whole milliseconds and the fraction apart: ms × 10⁶ as one double would round to 256 ns.
    Ok(ms.trunc() as i64 * 1_000_000 + (ms.fract() * 1e6).round() as i64)
}

/// What one HyperIMU CSV column group holds, in the order of the app's sensor list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HyperImuColumn {
    /// The timestamp (ms since 1970), one value: HyperIMU's "Timestamp" option, first.
    Timestamp,
    /// The MAC address, one value (ignored).
    Mac,
    /// A sensor of three values.
    Sensor(SensorKind),
    /// GPS: latitude, longitude, altitude.
    Gps,
    /// A sensor flow does not use: three values skipped.
    Skip,
}

impl HyperImuColumn {
    /// The column named in the graph: `timestamp`, `mac`, `rotation_vector`,
    /// `linear_acceleration`, `accelerometer`, `gyroscope`, `magnetometer`,
    /// `gps` or `skip`.
    pub fn named(name: &str) -> Option<Self> {
        Some(match name {
            "timestamp" => Self::Timestamp,
            "mac" => Self::Mac,
            "rotation_vector" => Self::Sensor(SensorKind::RotationVector),
            "linear_acceleration" => Self::Sensor(SensorKind::LinearAcceleration),
            "accelerometer" => Self::Sensor(SensorKind::Accelerometer),
            "gyroscope" => Self::Sensor(SensorKind::Gyroscope),
            "magnetometer" => Self::Sensor(SensorKind::Magnetometer),
            "gps" => Self::Gps,
            "skip" => Self::Skip,
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Self::Timestamp | Self::Mac => 1,
            _ => 3,
        }
    }
}

/// One HyperIMU CSV line (without its end of line, `\r\n` or `#`), laid out
/// as `columns` (which start with the timestamp): a sample per sensor.
/// Header lines (`@ ...`) are valid and of no use.
pub fn hyperimu_csv(line: &str, columns: &[HyperImuColumn]) -> Result<Vec<Sample>, ParseError> {
    let line = line.trim();
    if line.starts_with('@') {
        return Err(ParseError::Unsupported("HyperIMU header".into()));
    }
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    let expected: usize = columns.iter().map(|c| c.width()).sum();
    if fields.len() != expected {
        return Err(malformed(format!(
            "a HyperIMU line of {} values where hyperimu_columns make {expected}",
            fields.len()
        )));
    }
    let number = |text: &str| text.parse::<f64>().map_err(|_| malformed(format!("`{text}` is not a number")));
    let mut samples = Vec::new();
    let mut device_ns = None;
    let mut at = 0;
    for column in columns {
        let group = &fields[at..at + column.width()];
        at += column.width();
        let three =
            || -> Result<[f64; 3], ParseError> { Ok([number(group[0])?, number(group[1])?, number(group[2])?]) };
        match *column {
            HyperImuColumn::Timestamp => device_ns = Some(from_ms(number(group[0])?)?),
            HyperImuColumn::Mac | HyperImuColumn::Skip => {}
            HyperImuColumn::Sensor(kind) => {
                let t = device_ns.ok_or_else(|| malformed("hyperimu_columns must start with `timestamp`"))?;
                let values = three()?;
                samples.push(match kind {
                    SensorKind::RotationVector => rotation(t, values, None, None)?,
                    _ => sensor(kind, t, values)?,
                });
            }
            HyperImuColumn::Gps => {
                let [latitude, longitude, altitude] = three()?;
                // HyperIMU sends zeros before the first fix.
                if latitude != 0.0 || longitude != 0.0 {
                    samples.push(fix(device_ns, latitude, longitude, Some(altitude), None, None, None)?);
                }
            }
        }
    }
    Ok(samples)
}

/// The sensor a HyperIMU JSON key names (the phone's own sensor names, e.g.
/// "BMI160 Gyroscope", "Rotation Vector Sensor"), if flow uses it.
fn hyperimu_sensor(name: &str) -> Option<HyperImuColumn> {
    let name = name.to_ascii_lowercase();
    if name.contains("uncalibrated") || name.contains("game") || name.contains("geomagnetic rotation") {
        return None;
    }
    let kind = if name.contains("rotation vector") || name.contains("rotation_vector") {
        SensorKind::RotationVector
    } else if name.contains("linear acceleration") || name.contains("linear_acceleration") {
        SensorKind::LinearAcceleration
    } else if name.contains("accelerometer") {
        SensorKind::Accelerometer
    } else if name.contains("gyroscope") {
        SensorKind::Gyroscope
    } else if name.contains("magnet") {
        SensorKind::Magnetometer
    } else if name == "gps" {
        return Some(HyperImuColumn::Gps);
    } else {
        return None;
    };
    Some(HyperImuColumn::Sensor(kind))
}

/// Whether a JSON line is HyperIMU's (`"os": "hyperimu"`).
pub fn is_hyperimu_json(value: &Value) -> bool {
    ["os", "op"].iter().any(|key| value.get(key).and_then(Value::as_str) == Some("hyperimu"))
}

/// One HyperIMU JSON object: `Timestamp` (ms since 1970) and an array of
/// three values per sensor, keyed by the phone's sensor names.
pub fn hyperimu_json(value: &Value) -> Result<Vec<Sample>, ParseError> {
    let t = value
        .get("Timestamp")
        .and_then(Value::as_f64)
        .ok_or_else(|| malformed("a HyperIMU object needs its Timestamp (turn it on in HyperIMU's settings)"))?;
    let t = from_ms(t)?;
    let object = value.as_object().ok_or_else(|| malformed("not a JSON object"))?;
    let mut samples = Vec::new();
    for (name, values) in object {
        let Some(column) = hyperimu_sensor(name) else { continue };
        let values: Vec<f64> =
            values.as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default();
        let [x, y, z] = values[..] else { return Err(malformed(format!("`{name}` needs three numbers"))) };
        samples.push(match column {
            HyperImuColumn::Sensor(SensorKind::RotationVector) => rotation(t, [x, y, z], None, None)?,
            HyperImuColumn::Sensor(kind) => sensor(kind, t, [x, y, z])?,
            _ if x == 0.0 && y == 0.0 => continue,
            _ => fix(Some(t), x, y, Some(z), None, None, None)?,
        });
    }
    Ok(samples)
}

/// A SensorServer sensor message (`/sensor/connect?type=...` gives no
/// `type`; `/sensors/connect?types=[...]` does).
#[derive(Deserialize)]
struct SensorServerEvent {
    #[serde(rename = "type")]
    kind: Option<String>,
    values: Vec<f64>,
    timestamp: i64,
}

/// A SensorServer `/gps` message (Android's `Location`; `time` in ms since 1970).
#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct SensorServerLocation {
    latitude: f64,
    longitude: f64,
    altitude: Option<f64>,
    accuracy: Option<f64>,
    speed: Option<f64>,
    bearing: Option<f64>,
    time: f64,
    /// SensorServer's own spelling: a cached fix, sent on connecting.
    #[serde(default)]
    last_know_location: bool,
}

/// The sensor an Android sensor type string names.
fn android_sensor(kind: &str) -> Option<SensorKind> {
    Some(match kind {
        "android.sensor.rotation_vector" => SensorKind::RotationVector,
        "android.sensor.linear_acceleration" => SensorKind::LinearAcceleration,
        "android.sensor.accelerometer" => SensorKind::Accelerometer,
        "android.sensor.gyroscope" => SensorKind::Gyroscope,
        "android.sensor.magnetic_field" => SensorKind::Magnetometer,
        _ => return None,
    })
}

/// The Android sensor types flow asks SensorServer for.
pub const SENSOR_SERVER_TYPES: [&str; 5] = [
    "android.sensor.rotation_vector",
    "android.sensor.linear_acceleration",
    "android.sensor.accelerometer",
    "android.sensor.gyroscope",
    "android.sensor.magnetic_field",
];

/// One SensorServer message: a sensor event (of `default_type` if the
/// message does not say) or, from `/gps`, a location.
pub fn sensor_server(text: &str, default_type: Option<&str>) -> Result<Sample, ParseError> {
    let value: Value = serde_json::from_str(text).map_err(|e| malformed(e.to_string()))?;
    if value.get("latitude").is_some() {
        let location: SensorServerLocation = serde_json::from_value(value).map_err(|e| malformed(e.to_string()))?;
        if location.last_know_location {
            return Err(ParseError::Unsupported("a cached location".into()));
        }
        let l = location;
        return fix(Some(from_ms(l.time)?), l.latitude, l.longitude, l.altitude, l.accuracy, l.speed, l.bearing);
    }
    let event: SensorServerEvent = serde_json::from_value(value).map_err(|e| malformed(e.to_string()))?;
    let kind_name = event.kind.as_deref().or(default_type).unwrap_or_default();
    let kind =
        android_sensor(kind_name).ok_or_else(|| ParseError::Unsupported(kind_name.chars().take(40).collect()))?;
    if event.timestamp < 0 {
        return Err(malformed("a timestamp cannot be negative"));
    }
    match (kind, event.values.as_slice()) {
        // Android: x, y, z, w and the heading accuracy (rad, -1: unknown).
        (SensorKind::RotationVector, [x, y, z, rest @ ..]) if rest.len() <= 2 => {
            rotation(event.timestamp, [*x, *y, *z], rest.first().copied(), rest.get(1).copied())
        }
        (_, [x, y, z, ..]) if kind != SensorKind::RotationVector => sensor(kind, event.timestamp, [*x, *y, *z]),
        _ => Err(malformed(format!("`{kind_name}` with {} values", event.values.len()))),
    }
}

/// A Sensor Logger push: its samples, in order.
#[derive(Deserialize)]
pub struct SensorLoggerPush {
    /// The phone (the same for all its pushes).
    #[serde(rename = "deviceId", default)]
    pub device_id: String,
    payload: Vec<SensorLoggerItem>,
}

#[derive(Deserialize)]
struct SensorLoggerItem {
    name: String,
    /// ns since 1970.
    time: Option<i64>,
    #[serde(default)]
    values: Value,
}

impl SensorLoggerPush {
    /// Decodes a push's body.
    pub fn parse(body: &[u8]) -> Result<Self, ParseError> {
        serde_json::from_slice(body).map_err(|e| malformed(format!("not a Sensor Logger push: {e}")))
    }

    /// Each item as a sample, or why not (sensors flow does not use are `Unsupported`).
    pub fn samples(&self) -> impl Iterator<Item = Result<Sample, ParseError>> + '_ {
        self.payload.iter().map(sensor_logger_item)
    }
}

fn sensor_logger_item(item: &SensorLoggerItem) -> Result<Sample, ParseError> {
    let t = item.time.filter(|t| *t >= 0).ok_or_else(|| malformed(format!("`{}` without its time", item.name)))?;
    let number = |key: &str| item.values.get(key).and_then(Value::as_f64);
    let xyz = || -> Result<[f64; 3], ParseError> {
        match (number("x"), number("y"), number("z")) {
            (Some(x), Some(y), Some(z)) => Ok([x, y, z]),
            _ => Err(malformed(format!("`{}` needs x, y and z", item.name))),
        }
    };
    let kind = match item.name.as_str() {
        // Without gravity on Android (and on iOS, in m/s² with "Standardise Units & Frames").
        "accelerometer" => SensorKind::LinearAcceleration,
        "totalacceleration" => SensorKind::Accelerometer,
        "gyroscope" => SensorKind::Gyroscope,
        "magnetometer" => SensorKind::Magnetometer,
        "orientation" => {
            return match (number("qx"), number("qy"), number("qz"), number("qw")) {
                (Some(x), Some(y), Some(z), Some(w)) => rotation(t, [x, y, z], Some(w), None),
                _ => Err(malformed("`orientation` needs qx, qy, qz and qw")),
            };
        }
        "location" => {
            let (Some(latitude), Some(longitude)) = (number("latitude"), number("longitude")) else {
                return Err(malformed("`location` needs latitude and longitude"));
            };
            let (altitude, accuracy) = (number("altitude"), number("horizontalAccuracy"));
            return fix(Some(t), latitude, longitude, altitude, accuracy, number("speed"), number("bearing"));
        }
        other => return Err(ParseError::Unsupported(other.chars().take(40).collect())),
    };
    sensor(kind, t, xyz()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kinds(samples: &[Sample]) -> Vec<&'static str> {
        samples
            .iter()
            .map(|s| match s {
                Sample::Sensor { kind: SensorKind::RotationVector, .. } => "rotation",
                Sample::Sensor { kind: SensorKind::LinearAcceleration, .. } => "linear",
                Sample::Sensor { kind: SensorKind::Accelerometer, .. } => "accelerometer",
                Sample::Sensor { kind: SensorKind::Gyroscope, .. } => "gyroscope",
                Sample::Sensor { kind: SensorKind::Magnetometer, .. } => "magnetometer",
                Sample::Fix { .. } => "fix",
                _ => "other",
            })
            .collect()
    }

    #[test]
    fn hyperimu_csv_lines_as_the_app_sends_them() {
        let columns: Vec<HyperImuColumn> =
            ["timestamp", "accelerometer", "linear_acceleration", "rotation_vector", "gps"]
                .iter()
                .map(|n| HyperImuColumn::named(n).unwrap())
                .collect();
        let line = "1518819953744,0.13322297,9.381591,0.8710387,0.36958146,-0.38709503,0.0040415954,0.01,0.02,0.38,-29.7196,-53.7148,95.0\r\n";
        let samples = hyperimu_csv(line, &columns).unwrap();
        assert_eq!(kinds(&samples), ["accelerometer", "linear", "rotation", "fix"]);
        let Sample::Sensor { device_ns, values, .. } = &samples[0] else { panic!() };
        assert_eq!(*device_ns, 1_518_819_953_744_000_000);
        assert_eq!(values.y, 9.381591);
        // The header of a recording, zeros before the first fix, a short line.
        assert!(matches!(
            hyperimu_csv("@Sensors: MPLAccelerometer - MPLLinearAcceleration", &columns),
            Err(ParseError::Unsupported(_))
        ));
        let no_fix = "1518819953744,0,0,0,0,0,0,0,0,0,0.0,0.0,0.0";
        assert_eq!(kinds(&hyperimu_csv(no_fix, &columns).unwrap()), ["accelerometer", "linear", "rotation"]);
        assert!(matches!(hyperimu_csv("1,2,3", &columns), Err(ParseError::Malformed(_))));
        assert!(matches!(hyperimu_csv("x,0,0,0,0,0,0,0,0,0,0,0,0", &columns), Err(ParseError::Malformed(_))));
    }

    #[test]
    fn hyperimu_json_objects_by_sensor_name() {
        let value: Value = serde_json::from_str(
            r#"{"os":"hyperimu","Timestamp":1518819953744,"BMI160 Accelerometer":[0.09279,0.14833,9.8061],"Rotation Vector Sensor":[0.0,0.0,0.3826834],"BMI160 Gyroscope Uncalibrated":[1,2,3],"Light":[5,0,0],"GPS":[-29.7196,-53.7148,95.0]}"#,
        )
        .unwrap();
        assert!(is_hyperimu_json(&value));
        let samples = hyperimu_json(&value).unwrap();
        assert_eq!(kinds(&samples), ["accelerometer", "rotation", "fix"]);
        let Sample::Sensor { rotation: Some(q), .. } = &samples[1] else { panic!() };
        assert!((q.angle() - std::f64::consts::FRAC_PI_4).abs() < 1e-6);
    }

    #[test]
    fn sensor_server_messages_as_its_websocket_sends_them() {
        // From its README, on a single-type connection.
        let one = r#"{"accuracy":2,"timestamp":3925657519043709,"values":[0.31892395,-0.97802734,10.049896]}"#;
        let sample = sensor_server(one, Some("android.sensor.accelerometer")).unwrap();
        assert!(matches!(sample, Sample::Sensor { kind: SensorKind::Accelerometer, device_ns: 3925657519043709, .. }));
        // A multi-type connection's rotation vector, with w and the heading accuracy.
        let rv = r#"{"values":[0.01,-0.02,0.38,0.9247,0.05],"timestamp":3925657529043709,"accuracy":3,"type":"android.sensor.rotation_vector"}"#;
        let Sample::Sensor { rotation: Some(_), accuracy: Some(a), .. } = sensor_server(rv, None).unwrap() else {
            panic!()
        };
        assert_eq!(a, 0.05);
        let gps = r#"{"longitude":-53.7148,"latitude":-29.7196,"altitude":95.0,"bearing":12.5,"accuracy":4.0,"speed":1.5,"time":1698501145514,"lastKnowLocation":false,"elapsedRealtimeNanos":3925657529043709}"#;
        assert!(matches!(
            sensor_server(gps, None).unwrap(),
            Sample::Fix { device_ns: Some(1_698_501_145_514_000_000), accuracy_m: Some(4.0), .. }
        ));
        let cached = gps.replace("\"lastKnowLocation\":false", "\"lastKnowLocation\":true");
        assert!(matches!(sensor_server(&cached, None), Err(ParseError::Unsupported(_))));
        let light = r#"{"values":[12.0],"timestamp":1,"accuracy":3,"type":"android.sensor.light"}"#;
        assert!(matches!(sensor_server(light, None), Err(ParseError::Unsupported(_))));
        assert!(matches!(sensor_server("{}", None), Err(ParseError::Malformed(_))));
    }

    #[test]
    fn random_bytes_in_every_format_never_panic() {
        let seeds = [
            "1518819953744,0.1,9.3,0.8,0.0,0.0,0.38,-29.7196,-53.7148,95.0",
            r#"{"os":"hyperimu","Timestamp":1518819953744,"BMI160 Gyroscope":[0.01,0.02,0.03],"GPS":[-29.7,-53.7,95.0]}"#,
            r#"{"values":[0.01,-0.02,0.38,0.9247,0.05],"timestamp":3925657529043709,"accuracy":3,"type":"android.sensor.rotation_vector"}"#,
            r#"{"longitude":-53.7148,"latitude":-29.7196,"altitude":95.0,"accuracy":4.0,"time":1698501145514}"#,
            r#"{"deviceId":"d","payload":[{"name":"orientation","time":1,"values":{"qx":0,"qy":0,"qz":0,"qw":1}},{"name":"location","time":1,"values":{"latitude":1,"longitude":2}}]}"#,
        ];
        let columns =
            [HyperImuColumn::Timestamp, HyperImuColumn::Sensor(SensorKind::RotationVector), HyperImuColumn::Gps];
        for bytes in crate::phone::protocol::tests::mutated(&seeds, 20_000, 7) {
            let text = String::from_utf8_lossy(&bytes);
            let _ = hyperimu_csv(&text, &columns);
            if let Ok(value) = serde_json::from_str::<Value>(&text) {
                let _ = hyperimu_json(&value);
            }
            let _ = sensor_server(&text, Some("android.sensor.gyroscope"));
            if let Ok(push) = SensorLoggerPush::parse(&bytes) {
                push.samples().for_each(drop);
            }
        }
    }

    #[test]
    fn sensor_logger_pushes_as_pushing_md_shows_them() {
        let body = br#"{"messageId":3,"sessionId":"s","deviceId":"d-1","payload":[
            {"name":"accelerometer","time":1698501144401773000,"values":{"x":0.1,"y":-0.2,"z":0.3}},
            {"name":"orientation","time":1698501144401773000,"values":{"qx":0.0,"qy":0.0,"qz":0.3826834,"qw":0.9238795,"roll":0,"pitch":0,"yaw":0.78}},
            {"name":"location","time":1698501145514000000,"values":{"latitude":-29.7196,"longitude":-53.7148,"altitude":95,"speed":-1,"bearing":-1,"horizontalAccuracy":4.5}},
            {"name":"barometer","time":1698501145514000000,"values":{"pressure":1013.2}},
            {"name":"gyroscope","time":1698501144401773000,"accuracy":3,"values":{"x":0.01,"y":0.02,"z":0.03}}]}"#;
        let push = SensorLoggerPush::parse(body).unwrap();
        assert_eq!(push.device_id, "d-1");
        let samples: Vec<_> = push.samples().collect();
        assert!(matches!(samples[3], Err(ParseError::Unsupported(_))));
        let samples: Vec<Sample> = samples.into_iter().filter_map(Result::ok).collect();
        assert_eq!(kinds(&samples), ["linear", "rotation", "fix", "gyroscope"]);
        // Negative speed and bearing mean "unknown".
        assert!(matches!(samples[2], Sample::Fix { speed_mps: None, bearing_deg: None, accuracy_m: Some(4.5), .. }));
        assert!(SensorLoggerPush::parse(b"{\"payload\":7}").is_err());
    }
}
