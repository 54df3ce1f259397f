//! The message types the phone sources add to flow's: each declared once,
//! as [`MessageKind`]s (schema, recording topic and ABI form follow).

use flow_engine::MessageKind;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// A gyroscope sample: angular velocity about the device's axes (Android's
/// TYPE_GYROSCOPE), rad/s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Gyroscope {
    /// About x, rad/s.
    pub x: f64,
    /// About y, rad/s.
    pub y: f64,
    /// About z, rad/s.
    pub z: f64,
}

impl MessageKind for Gyroscope {
    const NAME: &'static str = "gyroscope";
    const SCHEMA: &'static str = "flow.Gyroscope";
    const TOPIC: &'static str = "/phone/gyroscope";
}

/// A magnetometer sample in the device's axes (Android's
/// TYPE_MAGNETIC_FIELD), µT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct MagneticField {
    /// Along x, µT.
    pub x: f64,
    /// Along y, µT.
    pub y: f64,
    /// Along z, µT.
    pub z: f64,
}

impl MessageKind for MagneticField {
    const NAME: &'static str = "magnetic_field";
    const SCHEMA: &'static str = "flow.MagneticField";
    const TOPIC: &'static str = "/phone/magnetic_field";
}

/// What a phone server reports: connections, clocks and counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum PhoneStatus {
    /// A phone connected.
    Connected {
        /// The name flow gave it (`phone0`, ...).
        device: String,
        /// Its address.
        peer: String,
    },
    /// A phone named itself.
    Hello {
        /// Its name.
        device: String,
    },
    /// A phone's clock offset was estimated (first, then on changes above 1 ms).
    Clock {
        /// The phone.
        device: String,
        /// Host minus phone clock, ms.
        offset_ms: f64,
        /// How far off the offset may be, ms, where the transport measured it
        /// (half the least round trip, `phone.web`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        uncertainty_ms: Option<f64>,
    },
    /// A phone went away.
    Disconnected {
        /// The phone.
        device: String,
        /// Why.
        reason: String,
        /// The server's counts so far.
        counts: PhoneCounts,
    },
    /// The source ended.
    End {
        /// The server's counts.
        counts: PhoneCounts,
    },
}

/// A phone server's counts since it started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PhoneCounts {
    /// Connections accepted.
    pub connections: u64,
    /// Lines read.
    pub lines: u64,
    /// Lines that were not samples.
    pub malformed: u64,
    /// NMEA sentences of types not used.
    pub unsupported: u64,
    /// Lines longer than the limit.
    pub oversize: u64,
    /// Samples dropped because the graph fell behind.
    pub dropped: u64,
    /// Connections refused (limits).
    pub refused: u64,
    /// Connections closed for silence.
    pub timed_out: u64,
    /// Samples that arrived more than `max_delay_ms` after they were taken,
    /// stamped at the latest time promised to the graph instead.
    #[serde(default)]
    pub late: u64,
    /// Requests for something the server does not serve (`phone.web`: wrong
    /// paths and methods, failed upgrades and TLS handshakes).
    #[serde(default)]
    pub bad_requests: u64,
}

impl MessageKind for PhoneStatus {
    const NAME: &'static str = "phone.status";
    const SCHEMA: &'static str = "flow.PhoneStatus";
    const TOPIC: &'static str = "/phone/status";
}
