//! What crosses a Zenoh link, without Zenoh: each message's payload in the
//! schema `mcap.record` gives it (Foxglove protobuf for images, poses and
//! fixes, flow's JSON for phone samples and declared types), so any Zenoh
//! client decodes it, and flow's [`Envelope`] beside it in the sample's
//! attachment (JSON): stamp, clock, sequence number, and the values a schema
//! would round off, so a graph split across processes computes exactly what
//! it computes in one.

use std::collections::BTreeMap;
use std::sync::Arc;

use flow_engine::message::{engine_to_unix_ns, unix_to_engine_ns};
use flow_engine::payload::{GpsFix, Image, Pose, StereoGeometry, StereoPair};
use flow_engine::{Clock, Message, Payload, PortType, Timestamp};
use foxglove::{Decode, Encode};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::mcap::replay::{decode_gps, decode_image, pose_from};
use crate::mcap::topics::{JsonRecord, LinearAcceleration, RotationVector};
use crate::view::encode::{self, ImageEncoding, ImageMessage};
use crate::view::frames::{CAMERA_LEFT, CAMERA_RIGHT};

/// The envelope's version; a receiver refuses others.
pub const WIRE_VERSION: u32 = 1;

/// A port of both operators: `zenoh.publish`'s input and `zenoh.subscribe`'s
/// output of the same name (the names of `mcap.replay`'s outputs, so a
/// subscription can stand in for a replay).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Channel {
    /// The port's name, and its key below the prefix.
    pub name: &'static str,
    /// What it carries.
    pub ty: PortType,
    /// What it is.
    pub doc: &'static str,
}

/// Every channel, in port order.
pub const CHANNELS: [Channel; 12] = [
    Channel {
        name: "stereo",
        ty: PortType::Stereo,
        doc: "Stereo pairs (keys PREFIX/stereo/left and PREFIX/stereo/right)",
    },
    Channel { name: "image", ty: PortType::Image, doc: "Single images" },
    Channel { name: "pose", ty: PortType::Pose, doc: "Estimated poses" },
    Channel { name: "truth", ty: PortType::Pose, doc: "Ground-truth poses" },
    Channel { name: "vo", ty: PortType::Pose, doc: "VO's poses" },
    Channel { name: "orientation", ty: PortType::Orientation, doc: "Rotation-vector samples" },
    Channel { name: "acceleration", ty: PortType::Acceleration, doc: "Linear-acceleration samples" },
    Channel { name: "gps", ty: PortType::Gps, doc: "GPS fixes" },
    Channel { name: "fused_fix", ty: PortType::Gps, doc: "The fused track as fixes" },
    Channel { name: "true_orientation", ty: PortType::Orientation, doc: "True rotation (simulations)" },
    Channel { name: "true_acceleration", ty: PortType::Acceleration, doc: "True linear acceleration (simulations)" },
    Channel { name: "true_gps", ty: PortType::Gps, doc: "True position (simulations)" },
];

/// The key below the prefix on which a publisher announces its end.
pub const END_KEY: &str = "end";

/// Where a subscriber acknowledges a publisher's end: `PREFIX/ack/ID`. The
/// end follows every message on the same link, so its acknowledgement says
/// they all arrived, and the publisher may close.
pub fn ack_key(prefix: &str, publisher: &str) -> String {
    format!("{prefix}/ack/{publisher}")
}

/// The liveliness token a publisher holds while it runs: `PREFIX/publisher/ID`.
pub fn liveliness_key(prefix: &str, publisher: &str) -> String {
    format!("{prefix}/publisher/{publisher}")
}

/// The keys below the prefix of messages of declared types (`messages/<type>`).
pub const MESSAGES_KEY: &str = "messages";

/// Which image of a stereo pair a sample holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Half {
    /// The left image: its stamp is the pair's.
    Left,
    /// The right image.
    Right,
}

impl Half {
    /// The key of this half below the stereo channel's.
    pub fn key(self) -> &'static str {
        match self {
            Half::Left => "left",
            Half::Right => "right",
        }
    }
}

/// flow's envelope, the attachment of every sample flow publishes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    /// The wire format's version ([`WIRE_VERSION`]).
    pub flow: u32,
    /// The publishing node's run: a random id, new at each start, so a
    /// restarted publisher's sequence numbers are not taken for a gap.
    pub publisher: String,
    /// The message's number on its channel, from 0.
    pub seq: u64,
    /// Capture time, ns; host-clock stamps travel as Unix time.
    pub stamp_ns: i64,
    /// The clock of `stamp_ns`.
    pub clock: Clock,
    /// When the data entered the publishing graph, Unix ns (for latency).
    pub origin_unix_ns: i64,
    /// For stereo pairs: which image this is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub half: Option<Half>,
    /// For stereo pairs: right capture minus left capture, ns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skew_ns: Option<i64>,
    /// For rectified pairs: focal length, cu, cv (px) and baseline (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<[f64; 4]>,
    /// The value itself where the schema would change its bits (a pose in
    /// the viewer's axes, a fix's heading in radians).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exact: Option<Exact>,
}

/// A payload exactly as flow holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Exact {
    /// A pose: translation, rotation (x, y, z, w) and frame.
    Pose {
        /// Metres.
        translation: [f64; 3],
        /// Unit quaternion x, y, z, w.
        rotation: [f64; 4],
        /// The reference frame.
        frame: String,
    },
    /// A GPS fix.
    Gps(GpsFix),
}

/// How a sample's payload is encoded: Zenoh's encoding and its schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `application/protobuf` (Foxglove's schemas).
    Protobuf,
    /// `application/json` (flow's schemas).
    Json,
}

/// One sample to publish: its key below the prefix, payload and envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// Key below the prefix (`gps`, `stereo/left`, `messages/flow.VoStatus`).
    pub key: String,
    /// The payload's encoding.
    pub format: Format,
    /// The payload's schema name (`foxglove.RawImage`, `flow.RotationVector`).
    pub schema: String,
    /// The encoded payload.
    pub payload: Vec<u8>,
    /// flow's envelope.
    pub envelope: Envelope,
}

/// Why a message could not cross.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// The payload could not be encoded.
    #[error("cannot encode: {0}")]
    Encode(String),
    /// A received payload could not be decoded.
    #[error("cannot decode a `{schema}` payload: {reason}")]
    Decode {
        /// Its schema.
        schema: String,
        /// What went wrong.
        reason: String,
    },
    /// The channel's type has no schema that this payload is.
    #[error("a `{schema}` payload cannot be read as {ty}")]
    Schema {
        /// The payload's schema.
        schema: String,
        /// The channel's type.
        ty: PortType,
    },
}

/// How images are encoded on the wire.
#[derive(Debug, Clone, Copy)]
pub struct ImageOptions {
    /// Raw, PNG or JPEG.
    pub encoding: ImageEncoding,
    /// JPEG quality, 1-100.
    pub jpeg_quality: u8,
}

/// The samples that carry `message` on the channel keyed `key`, from the
/// publisher `publisher`.
pub fn encode(key: &str, message: &Message, publisher: &str, images: ImageOptions) -> Result<Vec<Part>, WireError> {
    let stamp = message.header.stamp;
    let envelope = Envelope {
        flow: WIRE_VERSION,
        publisher: publisher.into(),
        seq: message.header.seq,
        stamp_ns: stamp.recorded_ns(),
        clock: stamp.clock,
        origin_unix_ns: engine_to_unix_ns(message.header.origin_ns as i64),
        half: None,
        skew_ns: None,
        geometry: None,
        exact: None,
    };
    let stamp_ns = envelope.stamp_ns;
    let part = |key: String, (format, schema, payload): (Format, String, Vec<u8>), envelope: Envelope| Part {
        key,
        format,
        schema,
        payload,
        envelope,
    };
    let parts = match &message.payload {
        Payload::Stereo(pair) => {
            let geometry = pair.geometry.map(|g| [g.focal_px, g.cu, g.cv, g.baseline_m]);
            let half = |half: Half, image: &Image, frame: &str, capture_ns: i64| {
                let envelope = Envelope { half: Some(half), skew_ns: pair.skew_ns, geometry, ..envelope.clone() };
                Ok(part(format!("{key}/{}", half.key()), image_payload(image, images, frame, capture_ns)?, envelope))
            };
            let right_ns = stamp_ns + pair.skew_ns.unwrap_or(0);
            vec![
                half(Half::Left, &pair.left, CAMERA_LEFT, stamp_ns)?,
                half(Half::Right, &pair.right, CAMERA_RIGHT, right_ns)?,
            ]
        }
        Payload::Image(image) => vec![part(key.into(), image_payload(image, images, CAMERA_LEFT, stamp_ns)?, envelope)],
        Payload::Pose(pose) => {
            let q = pose.transform.rotation;
            let exact = Exact::Pose {
                translation: pose.transform.translation.vector.into(),
                rotation: [q.i, q.j, q.k, q.w],
                frame: pose.frame.to_string(),
            };
            let envelope = Envelope { exact: Some(exact), ..envelope };
            vec![part(key.into(), protobuf(&encode::pose_in_frame(pose, stamp_ns))?, envelope)]
        }
        Payload::Gps(fix) => {
            let envelope = Envelope { exact: Some(Exact::Gps(GpsFix::clone(fix))), ..envelope };
            vec![part(key.into(), protobuf(&encode::location_fix(fix, stamp_ns))?, envelope)]
        }
        Payload::Orientation(o) => vec![part(key.into(), json(&RotationVector::of(o, stamp_ns))?, envelope)],
        Payload::Acceleration(a) => vec![part(key.into(), json(&LinearAcceleration::of(a, stamp_ns))?, envelope)],
        Payload::Typed(typed) => {
            let decl = typed.message_type().decl();
            let payload = typed.encoded().map_err(WireError::Encode)?.to_vec();
            let key = format!("{key}/{}", typed.message_type().name());
            vec![part(key, (Format::Json, decl.schema_name.clone(), payload), envelope)]
        }
        other => return Err(WireError::Encode(format!("{} messages have no wire encoding", other.port_type()))),
    };
    Ok(parts)
}

fn image_payload(
    image: &Image,
    options: ImageOptions,
    frame: &str,
    capture_ns: i64,
) -> Result<(Format, String, Vec<u8>), WireError> {
    let message = encode::image(image, options.encoding, options.jpeg_quality, frame, capture_ns)
        .map_err(|e| WireError::Encode(e.to_string()))?;
    match message {
        ImageMessage::Raw(raw) => protobuf(&raw),
        ImageMessage::Compressed(compressed) => protobuf(&compressed),
    }
}

fn protobuf<T: Encode>(message: &T) -> Result<(Format, String, Vec<u8>), WireError> {
    let schema = T::get_schema().ok_or_else(|| WireError::Encode("a Foxglove type without a schema".into()))?;
    let mut data = Vec::with_capacity(message.encoded_len().unwrap_or(0));
    message.encode(&mut data).map_err(|e| WireError::Encode(e.to_string()))?;
    Ok((Format::Protobuf, schema.name, data))
}

fn json<T: JsonRecord>(record: &T) -> Result<(Format, String, Vec<u8>), WireError> {
    let data = serde_json::to_vec(record).map_err(|e| WireError::Encode(e.to_string()))?;
    Ok((Format::Json, T::SCHEMA.into(), data))
}

/// The schema a payload without one is taken to have: what flow publishes on the channel.
pub fn default_schema(ty: PortType) -> &'static str {
    match ty {
        PortType::Orientation => RotationVector::SCHEMA,
        PortType::Acceleration => LinearAcceleration::SCHEMA,
        PortType::Gps => "foxglove.LocationFix",
        PortType::Pose => "foxglove.PoseInFrame",
        _ => "foxglove.RawImage",
    }
}

/// The stamp a received envelope gives, on this process's clocks.
pub fn stamp_of(envelope: &Envelope) -> Timestamp {
    match envelope.clock {
        Clock::Host => Timestamp { nanos: unix_to_engine_ns(envelope.stamp_ns), clock: Clock::Host },
        clock => Timestamp { nanos: envelope.stamp_ns, clock },
    }
}

/// The engine-clock origin of a received envelope (for latency; 0 if it
/// predates this process).
pub fn origin_of(envelope: &Envelope) -> u64 {
    unix_to_engine_ns(envelope.origin_unix_ns).max(0) as u64
}

/// A payload of a channel of type `ty` (not stereo: see [`pair`]) from a
/// sample's schema and bytes, with flow's envelope where it came from flow.
/// Returns the payload and the capture time the payload itself gives, if any.
pub fn decode(
    ty: PortType,
    schema: &str,
    data: &[u8],
    envelope: Option<&Envelope>,
) -> Result<(Payload, Option<i64>), WireError> {
    let failed = |reason: String| WireError::Decode { schema: schema.into(), reason };
    if let Some(exact) = envelope.and_then(|e| e.exact.as_ref()) {
        return Ok((exact_payload(ty, exact).ok_or_else(|| WireError::Schema { schema: schema.into(), ty })?, None));
    }
    let wrong = || WireError::Schema { schema: schema.into(), ty };
    let decoded = match ty {
        PortType::Image => {
            let (image, capture) = decode_image(schema, data).ok_or_else(wrong)?.map_err(|e| failed(e.to_string()))?;
            (Payload::Image(image), Some(capture))
        }
        PortType::Pose if schema == "foxglove.PoseInFrame" => {
            let pose = foxglove::messages::PoseInFrame::decode(data).map_err(|e| failed(e.to_string()))?;
            let capture = pose.timestamp.as_ref().map(|t| t.sec() as i64 * 1_000_000_000 + t.nsec() as i64);
            (Payload::Pose(Arc::new(pose_from(&pose, false))), capture)
        }
        PortType::Gps => {
            let fix = decode_gps(schema, data).ok_or_else(wrong)?.map_err(|e| failed(e.to_string()))?;
            let (fix, capture) = fix.ok_or_else(|| failed("the message says it has no fix".into()))?;
            (Payload::Gps(Arc::new(fix)), capture)
        }
        PortType::Orientation if schema == RotationVector::SCHEMA => {
            let v: RotationVector = serde_json::from_slice(data).map_err(|e| failed(e.to_string()))?;
            let orientation = match envelope {
                // flow sent a unit quaternion: normalising again could change its last bits.
                Some(_) => flow_engine::payload::Orientation {
                    rotation: UnitQuaternion::new_unchecked(Quaternion::new(v.w, v.x, v.y, v.z)),
                    accuracy_rad: v.accuracy_rad,
                },
                None => v.orientation(),
            };
            (Payload::Orientation(orientation), v.timestamp_ns)
        }
        PortType::Acceleration if schema == LinearAcceleration::SCHEMA => {
            let v: LinearAcceleration = serde_json::from_slice(data).map_err(|e| failed(e.to_string()))?;
            (Payload::Acceleration(v.acceleration()), v.timestamp_ns)
        }
        _ => return Err(wrong()),
    };
    Ok(decoded)
}

fn exact_payload(ty: PortType, exact: &Exact) -> Option<Payload> {
    match (ty, exact) {
        (PortType::Pose, Exact::Pose { translation: t, rotation: q, frame }) => {
            let rotation = UnitQuaternion::new_unchecked(Quaternion::new(q[3], q[0], q[1], q[2]));
            let transform = Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rotation);
            Some(Payload::Pose(Arc::new(Pose { transform, frame: frame.as_str().into() })))
        }
        (PortType::Gps, Exact::Gps(fix)) => Some(Payload::Gps(Arc::new(fix.clone()))),
        _ => None,
    }
}

/// The stereo pair of a left and a right image received with their envelopes.
pub fn pair(left: Image, right: Image, envelope: &Envelope) -> StereoPair {
    let geometry =
        envelope.geometry.map(|[focal_px, cu, cv, baseline_m]| StereoGeometry { focal_px, cu, cv, baseline_m });
    StereoPair { left, right, skew_ns: envelope.skew_ns, geometry }
}

/// What a publisher says when its stream ends: how many messages it sent
/// on each channel, so the receiver knows what it missed at the end too.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EndOfStream {
    /// The publisher's id ([`Envelope::publisher`]).
    pub publisher: String,
    /// Messages sent, by channel name.
    pub sent: BTreeMap<String, u64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use flow_engine::Header;
    use flow_engine::payload::{Acceleration, Orientation, PixelFormat};
    use nalgebra::Vector3;

    fn message(stamp: i64, payload: Payload) -> Message {
        Message { header: Header { stamp: Timestamp::dataset(stamp), seq: 7, origin_ns: 0 }, payload }
    }

    const RAW: ImageOptions = ImageOptions { encoding: ImageEncoding::Raw, jpeg_quality: 90 };

    /// Encodes and decodes through JSON attachments, as a receiver would.
    fn round_trip(ty: PortType, payload: Payload) -> Payload {
        let parts = encode("k", &message(1_500_000_000, payload), "p", RAW).unwrap();
        assert_eq!(parts.len(), 1);
        let part = &parts[0];
        let envelope: Envelope = serde_json::from_slice(&serde_json::to_vec(&part.envelope).unwrap()).unwrap();
        assert_eq!((envelope.seq, stamp_of(&envelope)), (7, Timestamp::dataset(1_500_000_000)));
        decode(ty, &part.schema, &part.payload, Some(&envelope)).unwrap().0
    }

    #[test]
    fn every_channel_kind_crosses_bit_for_bit() {
        let rotation = UnitQuaternion::from_euler_angles(0.1, -0.7, 2.9);
        let pose = Pose {
            transform: Isometry3::from_parts(Translation3::new(1.0 / 3.0, -2e-9, 1e6 + 0.1), rotation),
            frame: "vo".into(),
        };
        let fix = GpsFix {
            latitude_deg: -29.719_6,
            longitude_deg: -53.714_800_000_001,
            altitude_m: None,
            accuracy_m: Some(3.7),
            speed_mps: Some(1.0 / 7.0),
            bearing_deg: Some(359.9),
        };
        let cases = [
            (PortType::Pose, Payload::Pose(Arc::new(pose))),
            (PortType::Gps, Payload::Gps(Arc::new(fix))),
            (PortType::Orientation, Payload::Orientation(Orientation { rotation, accuracy_rad: Some(0.1) })),
            (
                PortType::Acceleration,
                Payload::Acceleration(Acceleration { linear: Vector3::new(0.1, 1.0 / 3.0, -9.81) }),
            ),
            (
                PortType::Image,
                Payload::Image(
                    Image::packed(3, 2, PixelFormat::Gray16, vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]).unwrap(),
                ),
            ),
        ];
        for (ty, payload) in cases {
            assert_eq!(round_trip(ty, payload.clone()), payload, "{ty}");
        }
    }

    #[test]
    fn a_pair_crosses_as_two_images_with_its_skew_and_geometry() {
        let image = |v: u8| Image::packed(4, 2, PixelFormat::Gray8, vec![v; 8]).unwrap();
        let geometry = Some(StereoGeometry { focal_px: 700.125, cu: 320.5, cv: 180.25, baseline_m: 0.12 });
        let pair = StereoPair { left: image(1), right: image(2), skew_ns: Some(-16_000_000), geometry };
        let parts = encode("flow/stereo", &message(5, Payload::Stereo(Arc::new(pair.clone()))), "p", RAW).unwrap();
        let keys: Vec<&str> = parts.iter().map(|p| p.key.as_str()).collect();
        assert_eq!(keys, ["flow/stereo/left", "flow/stereo/right"]);
        let images: Vec<Image> = parts
            .iter()
            .map(|p| match decode(PortType::Image, &p.schema, &p.payload, None).unwrap() {
                (Payload::Image(image), Some(capture)) => {
                    let expected = if p.envelope.half == Some(Half::Left) { 5 } else { 5 - 16_000_000 };
                    assert_eq!(capture, expected.max(0));
                    image
                }
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(pair_of(images, &parts[1].envelope), pair);
    }

    fn pair_of(mut images: Vec<Image>, envelope: &Envelope) -> StereoPair {
        let right = images.pop().unwrap();
        pair(images.pop().unwrap(), right, envelope)
    }

    #[test]
    fn payloads_from_other_publishers_are_read_by_their_schema() {
        let record = br#"{"x":0.0,"y":0.0,"z":0.6,"w":0.8}"#;
        let (payload, capture) = decode(PortType::Orientation, RotationVector::SCHEMA, record, None).unwrap();
        assert!(matches!(payload, Payload::Orientation(o) if (o.rotation.w - 0.8).abs() < 1e-12));
        assert_eq!(capture, None);
        let err = decode(PortType::Gps, "flow.RotationVector", record, None).unwrap_err();
        assert_eq!(err.to_string(), "a `flow.RotationVector` payload cannot be read as gps");
        let err = decode(PortType::Pose, "foxglove.PoseInFrame", b"\xff\xff", None).unwrap_err();
        assert!(err.to_string().starts_with("cannot decode a `foxglove.PoseInFrame` payload"), "{err}");
    }

    #[test]
    fn host_stamps_travel_as_unix_time_and_come_back() {
        let now = flow_engine::message::engine_now_ns() as i64;
        let envelope = Envelope {
            flow: WIRE_VERSION,
            publisher: "p".into(),
            seq: 0,
            stamp_ns: Timestamp { nanos: now, clock: Clock::Host }.recorded_ns(),
            clock: Clock::Host,
            origin_unix_ns: engine_to_unix_ns(now),
            half: None,
            skew_ns: None,
            geometry: None,
            exact: None,
        };
        assert!(envelope.stamp_ns > 1_600_000_000_000_000_000, "Unix time on the wire");
        assert_eq!(stamp_of(&envelope), Timestamp { nanos: now, clock: Clock::Host });
        assert_eq!(origin_of(&envelope), now as u64);
    }
}
