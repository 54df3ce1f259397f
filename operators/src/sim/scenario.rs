//! Scenario files: the rig, the path, the world and the phone of a
//! simulated recording, in TOML (see scenarios/ for the built-in ones).

use std::path::Path;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::texture::Material;

/// A whole scenario.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name, seed, place and length.
    pub scenario: Meta,
    /// The stereo rig.
    #[serde(default)]
    pub rig: Rig,
    /// How the rig moves (absent: it stands still, as for calibration).
    pub path: Option<PathSpec>,
    /// What there is to see.
    #[serde(default)]
    pub world: World,
    /// A chessboard moved in front of a still rig (the calibration scenario).
    pub board: Option<Board>,
    /// The phone on the rig.
    #[serde(default)]
    pub phone: Phone,
}

/// Name, seed, place and length.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    /// The scenario's name.
    pub name: String,
    /// What it models.
    #[serde(default)]
    pub description: String,
    /// Seed of every random choice: the same seed gives the same recording.
    #[serde(default)]
    pub seed: u64,
    /// Length, s (0: one lap of the path).
    #[serde(default)]
    pub duration_s: f64,
    /// Latitude of the start, degrees.
    pub latitude_deg: f64,
    /// Longitude of the start, degrees.
    pub longitude_deg: f64,
    /// Altitude of the start, m.
    #[serde(default)]
    pub altitude_m: f64,
    /// Date of the recording (for the magnetic declination), YYYY-MM-DD.
    #[serde(default = "default_date")]
    pub date: String,
}

fn default_date() -> String {
    "2026-06-01".into()
}

/// How the right camera's capture lags the left one's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum SkewMode {
    /// Software sync: uniform between `min_skew_ms` and `max_skew_ms` (0 to one frame by default).
    #[default]
    Software,
    /// Hardware sync: no skew.
    Hardware,
}

/// The stereo rig.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Rig {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Frames per second.
    pub fps: f64,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Distance between the cameras, m.
    pub baseline_m: f64,
    /// Height of the cameras above the ground, m.
    pub height_m: f64,
    /// Downward tilt of the cameras, degrees.
    pub pitch_deg: f64,
    /// Lens distortion k1, k2, p1, p2, k3 (OpenCV's model) of the left camera.
    pub distortion: [f64; 5],
    /// The right camera's focal length relative to the left one's.
    pub right_focal_scale: f64,
    /// The right camera's rotation relative to the left one (roll, pitch, yaw about its own axes), degrees.
    pub right_rotation_deg: [f64; 3],
    /// Sensor noise, standard deviation in gray levels.
    pub noise: f64,
    /// Exposure: 1 is normal, more is brighter (bright sunlight saturates).
    pub exposure: f64,
    /// Synchronisation of the two cameras.
    pub skew: SkewMode,
    /// Largest software-sync skew, ms (0: one frame).
    pub max_skew_ms: f64,
    /// Smallest software-sync skew, ms: negative for right images taken before the left
    /// ones, as pairing each frame with its nearest gives (minus to plus half a frame).
    pub min_skew_ms: f64,
    /// Error of each reported skew, uniform within ± this, ms (cheap webcams' driver stamps);
    /// the images keep the true skew.
    pub skew_jitter_ms: f64,
    /// Constant error of every reported skew, ms.
    pub skew_bias_ms: f64,
}

impl Rig {
    /// The software-sync skews' range, ms: `min_skew_ms` to `max_skew_ms` (or one frame).
    pub fn skew_range_ms(&self) -> std::ops::Range<f64> {
        let max = if self.max_skew_ms > 0.0 { self.max_skew_ms } else { 1000.0 / self.fps };
        self.min_skew_ms..max
    }
}

impl Default for Rig {
    fn default() -> Self {
        Self {
            width: 1280,
            height: 720,
            fps: 30.0,
            hfov_deg: 70.0,
            baseline_m: 0.12,
            height_m: 1.5,
            pitch_deg: 3.0,
            distortion: [-0.18, 0.05, 0.0008, -0.0005, 0.0],
            right_focal_scale: 1.004,
            right_rotation_deg: [0.15, -0.25, 0.3],
            noise: 2.0,
            exposure: 1.0,
            skew: SkewMode::Software,
            max_skew_ms: 0.0,
            min_skew_ms: 0.0,
            skew_jitter_ms: 0.0,
            skew_bias_ms: 0.0,
        }
    }
}

/// A closed path through waypoints, driven or walked at a constant speed.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PathSpec {
    /// Corners of the loop, [east, north] m; the path is a smooth closed curve through them.
    pub waypoints: Vec<[f64; 2]>,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Vertical bob of a walking gait, m (0 for a car).
    #[serde(default)]
    pub bob_m: f64,
    /// Angular sway of the rig, degrees: a hand-held rig pitches with each
    /// step and yaws and rolls with each stride. This is what makes
    /// unsynchronised cameras see different views.
    #[serde(default)]
    pub shake_deg: f64,
    /// Steps per second of the gait (or the vibration of a mounted rig).
    #[serde(default = "default_step_hz")]
    pub step_hz: f64,
}

fn default_step_hz() -> f64 {
    1.8
}

/// Objects placed along the path, and the ground.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct World {
    /// The ground's material.
    pub ground: Material,
    /// Objects scattered along the path.
    pub scatter: Vec<Scatter>,
    /// Objects at fixed places.
    pub boxes: Vec<BoxSpec>,
}

impl Default for World {
    fn default() -> Self {
        Self { ground: Material::Asphalt, scatter: Vec::new(), boxes: Vec::new() }
    }
}

/// Objects of one kind scattered on both sides of the path.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Scatter {
    /// Their material.
    pub material: Material,
    /// Distance along the path between two objects on one side, m.
    pub spacing_m: f64,
    /// Lateral distance from the path, [min, max] m.
    pub distance_m: [f64; 2],
    /// Size [length, depth, height], each from min to max: [[min, max]; 3] m.
    pub size_m: [[f64; 2]; 3],
    /// Chance that a slot is empty.
    #[serde(default)]
    pub gap: f64,
}

/// One axis-aligned box.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    /// Centre of its base [east, north], m.
    pub at: [f64; 2],
    /// Size [east, north, up], m.
    pub size_m: [f64; 3],
    /// Its material.
    pub material: Material,
}

/// The calibration board and how it moves.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Board {
    /// Inner corners along the board's width (squares − 1).
    pub inner_cols: u32,
    /// Inner corners along its height.
    pub inner_rows: u32,
    /// Square side, m.
    pub square_m: f64,
    /// Distance from the rig, [min, max] m.
    pub distance_m: [f64; 2],
    /// Seconds the board moves between two still poses.
    pub move_s: f64,
    /// Seconds it holds still at each pose.
    pub still_s: f64,
}

/// The phone strapped to the rig.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Phone {
    /// Rotation-vector and acceleration rate, Hz.
    pub imu_hz: f64,
    /// Heading drift of the fused rotation vector, degrees per √minute (random walk).
    pub heading_drift_deg: f64,
    /// Accelerometer noise, m/s² (1 sigma).
    pub accel_noise: f64,
    /// Accelerometer bias, m/s², device axes.
    pub accel_bias: [f64; 3],
    /// GPS fixes per second.
    pub gps_hz: f64,
    /// GPS error, [best, worst] m (1 sigma; the error wanders between them).
    pub gps_error_m: [f64; 2],
    /// How long the GPS error stays correlated, s.
    pub gps_correlation_s: f64,
    /// The phone's clock minus the cameras', ms.
    pub clock_offset_ms: f64,
    /// Places where metal pulls the magnetometer toward a false north.
    pub disturbances: Vec<Disturbance>,
}

impl Default for Phone {
    fn default() -> Self {
        Self {
            imu_hz: 100.0,
            heading_drift_deg: 1.0,
            accel_noise: 0.05,
            accel_bias: [0.03, -0.02, 0.05],
            gps_hz: 1.0,
            gps_error_m: [3.0, 12.0],
            gps_correlation_s: 30.0,
            clock_offset_ms: 180.0,
            disturbances: Vec::new(),
        }
    }
}

/// A zone of magnetic disturbance.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// Centre [east, north], m; omit to disturb everywhere (a car's metal body).
    pub at: Option<[f64; 2]>,
    /// Radius, m.
    #[serde(default)]
    pub radius_m: f64,
    /// How far the heading is pulled, degrees.
    pub heading_deg: f64,
}

/// The scenarios that ship with flow.
pub const BUILT_IN: [(&str, &str); 4] = [
    ("parking-loop", include_str!("../../../scenarios/parking-loop.toml")),
    ("open-field", include_str!("../../../scenarios/open-field.toml")),
    ("car-loop", include_str!("../../../scenarios/car-loop.toml")),
    ("calibration", include_str!("../../../scenarios/calibration.toml")),
];

/// Why a scenario could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// Neither a built-in name nor a readable file.
    #[error("no scenario `{0}`: give a file or one of parking-loop, open-field, car-loop, calibration")]
    Unknown(String),
    /// The file cannot be read.
    #[error("scenario file {0}")]
    File(flow_engine::files::FileError),
    /// The file is not a valid scenario.
    #[error("scenario `{name}`: {message}")]
    Invalid {
        /// The scenario.
        name: String,
        /// What is wrong.
        message: String,
    },
}

impl Scenario {
    /// A built-in scenario by name, or a scenario file.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        let text = match BUILT_IN.iter().find(|(name, _)| *name == name_or_path) {
            Some((_, text)) => text.to_string(),
            None => match flow_engine::files::read_text(Path::new(name_or_path), flow_engine::files::MAX_TEXT_BYTES) {
                Ok(text) => text,
                Err(flow_engine::files::FileError::Missing { .. }) => {
                    return Err(ScenarioError::Unknown(name_or_path.into()));
                }
                Err(other) => return Err(ScenarioError::File(other)),
            },
        };
        let invalid = |message: String| ScenarioError::Invalid { name: name_or_path.into(), message };
        let scenario: Scenario = toml::from_str(&text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start].lines().count().max(1));
            invalid(format!("{}{}", e.message().trim(), line.map_or(String::new(), |l| format!(" (line {l})"))))
        })?;
        if let Some(path) = &scenario.path
            && (path.waypoints.len() < 3 || path.speed_mps <= 0.0)
        {
            return Err(invalid("a path needs at least 3 waypoints and a positive speed".into()));
        }
        if scenario.path.is_none() && scenario.board.is_none() {
            return Err(invalid("a scenario needs a [path] to move along or a [board] to film".into()));
        }
        Ok(scenario)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_scenario_loads() {
        for (name, _) in BUILT_IN {
            let scenario = Scenario::load(name).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(scenario.scenario.name, name);
        }
    }

    #[test]
    fn bad_scenarios_say_what_is_wrong() {
        assert!(matches!(Scenario::load("no-such-place"), Err(ScenarioError::Unknown(_))));
        let dir = std::env::temp_dir().join("flow-scenario-test.toml");
        std::fs::write(&dir, "[scenario]\nname = \"x\"\nlatitude_deg = 0.0\nlongitude_deg = 0.0\n").unwrap();
        let err = Scenario::load(dir.to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("needs a [path]"), "{err}");
    }
}
