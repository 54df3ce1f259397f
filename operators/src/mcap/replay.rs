//! `mcap.replay`: plays an MCAP recording (ours, or a ROS 2 bag) into a graph.

use std::cmp::{Ordering, Reverse};
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::{GpsFix, Image, PixelFormat, Pose, StereoGeometry, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec, PortType,
    Ports, Problems, Source, SourceStatus, Timestamp,
};
use foxglove::Decode;
use foxglove::messages::{CompressedImage, LocationFix, PoseInFrame, RawImage};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::read::{Located, McapReader, ReadOptions};
use super::read_ahead::ReadAhead;
use super::topics::{self as table, Carries, JsonRecord, LinearAcceleration, RotationVector};
use super::{bag, nanos, ros2};
use crate::view::frames;
use flow_engine::diagnostic::nearest;

/// Which time stamps replayed messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum StampSource {
    /// The recording's log time (for flow's recordings, the capture time); always in order.
    #[default]
    Log,
    /// The message's own header timestamp (ROS header stamp, Foxglove `timestamp`).
    Header,
}

/// Replays an MCAP recording: flow's own (see docs/recording.md) or a ROS 2
/// bag stored as MCAP (an .mcap file or a bag directory with its splits;
/// sensor_msgs/msg/Image in any encoding, CompressedImage, Imu and
/// NavSatFix in CDR). Each output reads the topic named by the parameter of
/// the same name; left and right images are paired into stereo messages,
/// with the difference of their capture times as the skew. As fast as the
/// graph takes it, or paced with `flow run --realtime`. A damaged or
/// truncated file replays every intact chunk (CRCs are checked), with a
/// warning saying what was lost: topics, message counts, log times, bytes.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct McapReplay {
    /// The recording: an .mcap file, or a rosbag2 directory (its metadata.yaml's splits
    /// are replayed in order as one stream); relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// Topic of left images (foxglove.RawImage/CompressedImage or sensor_msgs/msg/Image/CompressedImage).
    #[serde(default = "topics::left")]
    pub left: String,
    /// Topic of right images.
    #[serde(default = "topics::right")]
    pub right: String,
    /// Topic of single images.
    #[serde(default = "topics::image")]
    pub image: String,
    /// Topic of estimated poses (foxglove.PoseInFrame).
    #[serde(default = "topics::pose")]
    pub pose: String,
    /// Topic of ground-truth poses (foxglove.PoseInFrame).
    #[serde(default = "topics::truth")]
    pub truth: String,
    /// Topic of VO's poses (foxglove.PoseInFrame).
    #[serde(default = "topics::vo")]
    pub vo: String,
    /// Topic of rotation-vector samples (flow.RotationVector).
    #[serde(default = "topics::orientation")]
    pub orientation: String,
    /// Topic of linear-acceleration samples (flow.LinearAcceleration).
    #[serde(default = "topics::acceleration")]
    pub acceleration: String,
    /// Topic of GPS fixes (foxglove.LocationFix or sensor_msgs/msg/NavSatFix).
    #[serde(default = "topics::gps")]
    pub gps: String,
    /// Topic of the fused track as fixes (foxglove.LocationFix).
    #[serde(default = "topics::fused_fix")]
    pub fused_fix: String,
    /// Topic of sensor_msgs/msg/Imu, feeding `orientation` and `acceleration` (ROS 2 bags).
    #[serde(default)]
    pub imu: String,
    /// Topic of the left camera's sensor_msgs/msg/CameraInfo (or foxglove.CameraCalibration),
    /// for recordings of rectified images (`image_rect`): with `right_info`, every pair carries
    /// the stereo geometry of the two projections, so `vo.stereo` and `pointcloud` need no
    /// calibration file.
    #[serde(default)]
    pub left_info: String,
    /// Topic of the right camera's CameraInfo, likewise.
    #[serde(default)]
    pub right_info: String,
    /// Topic of true rotation samples (simulations; flow.RotationVector).
    #[serde(default = "topics::true_orientation")]
    pub true_orientation: String,
    /// Topic of true acceleration samples (simulations; flow.LinearAcceleration).
    #[serde(default = "topics::true_acceleration")]
    pub true_acceleration: String,
    /// Topic of true positions (simulations; foxglove.LocationFix).
    #[serde(default = "topics::true_gps")]
    pub true_gps: String,
    /// Largest capture-time difference of a left and a right image paired into one stereo
    /// message, ms (images logged at the same time, as flow records pairs, always pair).
    #[serde(default = "default_pair_tolerance")]
    #[schemars(range(min = 0.0, max = 10000.0))]
    pub pair_tolerance_ms: f64,
    /// Skip the recording's first seconds.
    #[serde(default)]
    #[schemars(range(min = 0.0))]
    pub start_s: f64,
    /// Stop this many seconds into the recording; 0 plays to the end.
    #[serde(default)]
    #[schemars(range(min = 0.0))]
    pub end_s: f64,
    /// How many times to play the recording; stamps keep increasing from one loop to the next.
    #[serde(default = "one")]
    #[schemars(range(min = 1))]
    pub loops: u32,
    /// Which time stamps the messages.
    #[serde(default)]
    pub stamp: StampSource,
    /// Messages are re-sorted by log time within this window, for files
    /// written slightly out of order (some ROS 2 recorders do), ms.
    #[serde(default = "default_reorder")]
    #[schemars(range(min = 0.0, max = 60000.0))]
    pub reorder_ms: f64,
    /// Check every chunk's CRC (and the data section's): corrupt chunks are
    /// skipped and reported instead of replaying wrong pixels.
    #[serde(default = "yes")]
    pub verify_crcs: bool,
    /// The largest chunk or record read, MiB: a corrupt length never makes
    /// the replay allocate more.
    #[serde(default = "default_max_chunk_mib")]
    #[schemars(range(min = 1, max = 65536))]
    pub max_chunk_mib: u64,
    /// How much message data a thread reads ahead of the replay, MiB: a
    /// paced replay sends each frame on time while the disk stalls.
    #[serde(default = "default_read_ahead_mib")]
    #[schemars(range(min = 1, max = 65536))]
    pub read_ahead_mib: u64,
}

/// The topics flow's recorder writes, as serde defaults.
mod topics {
    macro_rules! defaults {
        ($($name:ident = $topic:ident),* $(,)?) => {$(
            pub fn $name() -> String {
                super::super::topics::$topic.name.into()
            }
        )*};
    }

    defaults!(
        left = LEFT,
        right = RIGHT,
        image = IMAGE,
        pose = POSE,
        truth = TRUTH,
        vo = VO_POSE,
        orientation = ORIENTATION,
        acceleration = ACCELERATION,
        gps = GPS,
        fused_fix = FUSED_FIX,
        true_orientation = TRUE_ORIENTATION,
        true_acceleration = TRUE_ACCELERATION,
        true_gps = TRUE_GPS,
    );
}

fn default_pair_tolerance() -> f64 {
    20.0
}

fn one() -> u32 {
    1
}

fn yes() -> bool {
    true
}

fn default_max_chunk_mib() -> u64 {
    1024
}

fn default_read_ahead_mib() -> u64 {
    64
}

fn default_reorder() -> f64 {
    500.0
}

flow_engine::ports! {
    /// What `mcap.replay` sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Left and right images paired by capture time"),
        Image => PortSpec::new("image", PortType::Image, "Single images"),
        Pose => PortSpec::new("pose", PortType::Pose, "Estimated poses"),
        Truth => PortSpec::new("truth", PortType::Pose, "Ground-truth poses"),
        Vo => PortSpec::new("vo", PortType::Pose, "VO's poses"),
        Orientation => PortSpec::new("orientation", PortType::Orientation, "Rotation-vector samples"),
        Acceleration => PortSpec::new("acceleration", PortType::Acceleration, "Linear-acceleration samples"),
        Gps => PortSpec::new("gps", PortType::Gps, "GPS fixes"),
        FusedFix => PortSpec::new("fused_fix", PortType::Gps, "The fused track as fixes"),
        TrueOrientation => PortSpec::new("true_orientation", PortType::Orientation, "True rotation (simulations)"),
        TrueAcceleration => PortSpec::new("true_acceleration", PortType::Acceleration, "True linear acceleration (simulations)"),
        TrueGps => PortSpec::new("true_gps", PortType::Gps, "True position (simulations)"),
    }
}

impl BuiltinOperator for McapReplay {
    const NAME: &'static str = "mcap.replay";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        let path = ctx.resolve(&self.path);
        if path.exists() {
            match self.open_all(&path) {
                Ok(readers) => {
                    let topics = readers.iter().flat_map(|(_, reader)| reader.topics()).collect();
                    self.check_topics(&topics, &mut problems);
                }
                Err(e) => problems.push(e),
            }
        } else {
            problems.push(
                BuildError::param("path", format!("no recording at `{}`", path.display()))
                    .help("record one with `flow sim` or a graph with an `mcap.record` node"),
            );
        }
        problems.require(self.end_s <= 0.0 || self.end_s > self.start_s, || {
            BuildError::param("end_s", "`end_s` must come after `start_s` (or be 0 for the end)")
        });
        problems.finish()
    }

    fn build(mut self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        // Resolved once: the warnings name the file the user can find.
        self.path = ctx.resolve(&self.path);
        let readers = self.open_all(&self.path)?;
        let expected = readers.iter().map(|(_, reader)| expected_messages(reader, &self)).sum();
        Ok(NodeImpl::Source(Box::new(Replay {
            files: readers.into_iter().map(|(file, _)| file).collect(),
            routes: self.routes(),
            config: self,
            reading: None,
            loop_index: 0,
            loop_offset: 0,
            first_log: None,
            last_stamp: 0,
            pending_left: None,
            pending_right: None,
            window: BinaryHeap::new(),
            read: 0,
            latest_read: None,
            expected,
            undecodable: 0,
            unused: Unused::default(),
            projections: [None; 2],
        })))
    }
}

impl McapReplay {
    /// Each file `path` stands for (itself, or a bag directory's splits), opened.
    fn open_all(&self, path: &Path) -> Result<Vec<(PathBuf, McapReader)>, BuildError> {
        let files = bag::files(path).map_err(|e| BuildError::param("path", e.to_string()))?;
        files
            .into_iter()
            .map(|file| match McapReader::open(&file, self.read_options()) {
                Ok(reader) => Ok((file, reader)),
                Err(e) => Err(BuildError::param("path", e.to_string())),
            })
            .collect()
    }

    /// The topic parameters, with their defaults.
    fn topic_params<'a>(&'a self) -> [(&'static str, &'a str, &'static str); 16] {
        let param = |field: &'static str, topic: &'a str| (field, topic, table::by_param(field).map_or("", |t| t.name));
        [
            param("left", &self.left),
            param("right", &self.right),
            param("image", &self.image),
            param("pose", &self.pose),
            param("truth", &self.truth),
            param("vo", &self.vo),
            param("orientation", &self.orientation),
            param("acceleration", &self.acceleration),
            param("gps", &self.gps),
            param("fused_fix", &self.fused_fix),
            param("true_orientation", &self.true_orientation),
            param("true_acceleration", &self.true_acceleration),
            param("true_gps", &self.true_gps),
            param("imu", &self.imu),
            param("left_info", &self.left_info),
            param("right_info", &self.right_info),
        ]
    }

    /// Where each topic this replay reads goes; the first parameter naming a topic wins.
    fn routes(&self) -> HashMap<String, Route> {
        let mut routes = HashMap::new();
        for (param, topic, _) in self.topic_params() {
            let route = match param {
                "left" => Route::Left,
                "right" => Route::Right,
                "imu" => Route::Imu,
                "left_info" => Route::Projection(0),
                "right_info" => Route::Projection(1),
                _ => match (Out::ALL.iter().find(|o| o.spec().name == param), table::by_param(param)) {
                    (Some(out), Some(entry)) => Route::Read(*out, entry.carries),
                    _ => continue,
                },
            };
            if !topic.is_empty() {
                routes.entry(topic.to_owned()).or_insert(route);
            }
        }
        routes
    }

    /// A topic the graph names that the recording lacks is a mistake (a run
    /// of it would replay nothing from it), and so is a recording none of
    /// whose topics this replay reads. `known` is empty when the file has no
    /// summary to say (a recording cut short): then nothing is checked.
    fn check_topics(&self, known: &BTreeMap<String, String>, problems: &mut Problems) {
        if known.is_empty() {
            return;
        }
        let listing = || known.iter().map(|(t, schema)| format!("{t} ({schema})")).collect::<Vec<_>>().join(", ");
        let names = || known.keys().map(String::as_str);
        let params = self.topic_params();
        for (param, topic, default) in &params {
            if !topic.is_empty() && topic != default && !known.contains_key(*topic) {
                problems.push(BuildError::param(param, format!("the recording has no topic `{topic}`")).help(
                    match nearest(topic, names()) {
                        Some(near) => format!("did you mean `{near}`? The recording's topics: {}", listing()),
                        None => format!("the recording's topics: {}", listing()),
                    },
                ));
            }
        }
        if !params.iter().any(|(_, topic, _)| known.contains_key(*topic)) {
            problems.push(BuildError::param("path", "none of the topics this replay reads is in the recording").help(
                format!("name them with `left`, `right`, `image`, `imu`, ...; the recording's topics: {}", listing()),
            ));
        }
    }

    fn read_options(&self) -> ReadOptions {
        ReadOptions { verify_crcs: self.verify_crcs, max_record_bytes: self.max_chunk_mib << 20 }
    }
}

/// How many messages a finished recording will give, from its summary.
fn expected_messages(reader: &McapReader, config: &McapReplay) -> Option<u64> {
    let counts = reader.summary_counts()?;
    let per_loop: u64 = config
        .routes()
        .iter()
        .map(|(topic, route)| {
            let count = counts.get(topic).copied().unwrap_or(0);
            match route {
                // A pair is one message; an IMU sample two.
                Route::Right => 0,
                Route::Imu => 2 * count,
                Route::Projection(_) => 0,
                Route::Left | Route::Read(..) => count,
            }
        })
        .sum();
    Some(per_loop * config.loops as u64)
}

/// A decoded image and its capture time.
struct Captured {
    image: Image,
    capture_ns: i64,
    stamp_ns: i64,
    /// The recording's log time: flow's recorder gives both images of a pair the same one.
    log_time: u64,
}

/// Where a topic's messages go.
#[derive(Debug, Clone, Copy)]
enum Route {
    /// Left images, paired into `stereo`.
    Left,
    /// Right images, likewise.
    Right,
    /// ROS 2 Imu samples: `orientation` and `acceleration`.
    Imu,
    /// A camera's calibration (0 left, 1 right), whose projection gives the pairs' geometry.
    Projection(usize),
    /// Decoded as the table says, on this output.
    Read(Out, Carries),
}

struct Replay {
    /// The recording's files, read one after the other (a bag's splits).
    files: Vec<PathBuf>,
    config: McapReplay,
    /// Topic → where its messages go.
    routes: HashMap<String, Route>,
    /// This loop's reading, until its last message is in the window.
    reading: Option<ReadAhead>,
    loop_index: u32,
    /// Added to stamps so they keep increasing across loops.
    loop_offset: i64,
    first_log: Option<u64>,
    last_stamp: i64,
    pending_left: Option<Captured>,
    pending_right: Option<Captured>,
    /// Messages read but not yet replayed, earliest log time first.
    window: BinaryHeap<Reverse<Queued>>,
    /// Messages read so far in this loop (ties keep file order).
    read: u64,
    /// The latest log time read into the window in this loop.
    latest_read: Option<u64>,
    expected: Option<u64>,
    /// Messages that could not be decoded in this loop (each logged, the first few in full).
    undecodable: u64,
    /// Messages read but not used in this loop, by why.
    unused: Unused,
    /// The newest projection matrix (P, 3x4) of each camera, from `left_info` / `right_info`.
    projections: [Option<[f64; 12]>; 2],
}

/// Messages that decoded but were not replayed, counted for the loop's report.
#[derive(Debug, Default)]
struct Unused {
    /// Images that found no partner within `pair_tolerance_ms`.
    unpaired: u64,
    /// ROS IMU samples without an orientation (covariance -1), of which
    /// neither the orientation nor the gravity-free acceleration is known.
    imu_without_orientation: u64,
    /// ROS NavSatFix messages with status -1 (no fix).
    no_fix: u64,
}

impl Unused {
    /// One line per kind that occurred.
    fn report(&self, pair_tolerance_ms: f64) -> Vec<String> {
        let mut lines = Vec::new();
        if self.unpaired > 0 {
            lines.push(format!(
                "{} images found no partner within pair_tolerance_ms = {pair_tolerance_ms} and were not replayed",
                self.unpaired
            ));
        }
        if self.imu_without_orientation > 0 {
            lines.push(format!(
                "{} IMU samples had no orientation (orientation_covariance[0] = -1) and were not used",
                self.imu_without_orientation
            ));
        }
        if self.no_fix > 0 {
            lines.push(format!("{} NavSatFix messages had no fix (status -1) and were not used", self.no_fix));
        }
        lines
    }
}

/// Undecodable messages logged one by one; the rest are counted.
const LOGGED_DECODE_ERRORS: u64 = 5;

/// A message waiting in the reorder window.
struct Queued(u64, u64, Located);

impl PartialEq for Queued {
    fn eq(&self, other: &Self) -> bool {
        (self.0, self.1) == (other.0, other.1)
    }
}

impl Eq for Queued {}

impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Queued {
    fn cmp(&self, other: &Self) -> Ordering {
        (self.0, self.1).cmp(&(other.0, other.1))
    }
}

impl Source for Replay {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        if self.reading.is_none() && self.window.is_empty() {
            if self.loop_index == self.config.loops {
                return Ok(SourceStatus::End);
            }
            let budget = self.config.read_ahead_mib << 20;
            let reading = ReadAhead::start(self.files.clone(), self.config.read_options(), budget)?;
            if self.loop_index == 0 {
                // Read ahead before the first message starts the pacer's clock. A later loop goes
                // on at once: a pause there would send its first frames late, in a burst.
                reading.fill();
            }
            self.reading = Some(reading);
            self.loop_index += 1;
        }
        let window = (self.config.reorder_ms * 1e6) as u64;
        // Read until the earliest waiting message is a window older than the
        // latest read one, or the file ends.
        loop {
            let earliest = self.window.peek().map(|Reverse(q)| q.0);
            if matches!((earliest, self.latest_read), (Some(e), Some(l)) if l - e >= window) {
                break;
            }
            match self.reading.as_mut().and_then(Iterator::next) {
                Some(Ok(located)) => {
                    let log_time = located.message.log_time;
                    self.read += 1;
                    self.latest_read = Some(self.latest_read.map_or(log_time, |l| l.max(log_time)));
                    self.window.push(Reverse(Queued(log_time, self.read, located)));
                }
                Some(Err(error)) => return Err(error.into()),
                None => {
                    // A bag's splits are one stream: the window spans their seams.
                    self.reading = None;
                    break;
                }
            }
        }
        let Some(Reverse(Queued(_, _, located))) = self.window.pop() else {
            self.end_loop();
            return Ok(SourceStatus::Continue);
        };
        let status = match self.replay(&located.message, out) {
            Ok(status) => status,
            Err(error) => {
                self.undecodable += 1;
                if self.undecodable <= LOGGED_DECODE_ERRORS {
                    tracing::warn!(
                        file = %self.config.path.display(),
                        "skipped a message that cannot be replayed: topic `{}`, log time {:.6} s, record at byte {}: {error}",
                        located.message.channel.topic,
                        located.message.log_time as f64 / 1e9,
                        located.offset
                    );
                }
                SourceStatus::Continue
            }
        };
        if self.reading.is_none() && self.window.is_empty() {
            self.end_loop();
        }
        Ok(status)
    }

    fn expected_messages(&self) -> Option<u64> {
        self.expected
    }
}

impl Replay {
    fn end_loop(&mut self) {
        // Every message of the loop has been replayed now (the window is empty).
        for line in std::mem::take(&mut self.unused).report(self.config.pair_tolerance_ms) {
            tracing::warn!(file = %self.config.path.display(), "{line}");
        }
        if self.undecodable > 0 {
            let count = std::mem::take(&mut self.undecodable);
            tracing::warn!(file = %self.config.path.display(), "{count} messages could not be decoded and were skipped");
        }
        self.reading = None;
        self.window.clear();
        self.latest_read = None;
        self.pending_left = None;
        self.pending_right = None;
        // The next loop starts just after this one's last stamp.
        self.loop_offset = self.last_stamp + 1 - self.first_log.map_or(0, |f| f as i64);
        self.first_log = None;
    }

    /// The rectified pairs' geometry, once both cameras' projections are known.
    fn geometry(&self) -> Option<StereoGeometry> {
        let [Some(left), Some(right)] = &self.projections else { return None };
        geometry_of(left, right)
    }

    fn replay(&mut self, message: &mcap::Message<'_>, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let first = *self.first_log.get_or_insert(message.log_time);
        let offset_s = (message.log_time - first) as f64 / 1e9;
        if offset_s < self.config.start_s {
            return Ok(SourceStatus::Continue);
        }
        if self.config.end_s > 0.0 && offset_s > self.config.end_s {
            self.end_loop();
            return Ok(SourceStatus::Continue);
        }
        let topic = message.channel.topic.as_str();
        let schema = message.channel.schema.as_ref().map_or("", |s| s.name.as_str());
        let data: &[u8] = &message.data;
        let log_stamp = self.loop_offset + message.log_time as i64;
        let stamp_of = |header_ns: i64| match self.config.stamp {
            StampSource::Log => log_stamp,
            StampSource::Header => self.loop_offset + header_ns,
        };
        let wrong =
            |output: &str| format!("topic `{topic}` has schema `{schema}`, which mcap.replay cannot read as {output}");
        let Some(route) = self.routes.get(topic).copied() else { return Ok(SourceStatus::Continue) };
        let (port, carries) = match route {
            Route::Left | Route::Right => {
                let (image, capture_ns) = decode_image(schema, data).ok_or_else(|| wrong("an image"))??;
                let captured =
                    Captured { image, capture_ns, stamp_ns: stamp_of(capture_ns), log_time: message.log_time };
                let pending = match route {
                    Route::Left => &mut self.pending_left,
                    _ => &mut self.pending_right,
                };
                if pending.replace(captured).is_some() {
                    self.unused.unpaired += 1;
                }
                return self.pair(out);
            }
            Route::Imu => {
                if schema != "sensor_msgs/msg/Imu" {
                    return Err(wrong("an IMU sample").into());
                }
                let imu: ros2::Imu = ros2::decode(data)?;
                let Some((orientation, acceleration)) = imu.gravity_free() else {
                    self.unused.imu_without_orientation += 1;
                    return Ok(SourceStatus::Continue);
                };
                let stamp = self.stamp(stamp_of(imu.header.stamp.nanos()));
                out.send_at(Out::Orientation, stamp, Payload::Orientation(orientation))?;
                if let Some(acceleration) = acceleration {
                    out.send_at(Out::Acceleration, stamp, Payload::Acceleration(acceleration))?;
                }
                return Ok(SourceStatus::Continue);
            }
            Route::Projection(side) => {
                self.projections[side] =
                    Some(decode_projection(schema, data).ok_or_else(|| wrong("a camera calibration"))??);
                return Ok(SourceStatus::Continue);
            }
            Route::Read(port, carries) => (port, carries),
        };
        let (stamp, payload) = match carries {
            Carries::Image => {
                let (image, capture_ns) = decode_image(schema, data).ok_or_else(|| wrong("an image"))??;
                (stamp_of(capture_ns), Payload::Image(image))
            }
            Carries::Pose => {
                if schema != "foxglove.PoseInFrame" {
                    return Err(wrong("a pose").into());
                }
                let pose = PoseInFrame::decode(data)?;
                let header = pose.timestamp.as_ref().map_or(message.log_time as i64, nanos);
                // flow writes the rig's pose (`base`); others write the camera's.
                let of_rig = message.channel.metadata.get(frames::CHILD_KEY).is_some_and(|c| c == frames::BASE);
                (stamp_of(header), Payload::Pose(Arc::new(pose_from(&pose, of_rig))))
            }
            Carries::RotationVector => {
                if schema != RotationVector::SCHEMA {
                    return Err(wrong("a rotation vector").into());
                }
                let v: RotationVector = serde_json::from_slice(data)?;
                (stamp_of(v.timestamp_ns.unwrap_or(log_stamp)), Payload::Orientation(v.orientation()))
            }
            Carries::LinearAcceleration => {
                if schema != LinearAcceleration::SCHEMA {
                    return Err(wrong("a linear acceleration").into());
                }
                let v: LinearAcceleration = serde_json::from_slice(data)?;
                (stamp_of(v.timestamp_ns.unwrap_or(log_stamp)), Payload::Acceleration(v.acceleration()))
            }
            Carries::Fix => {
                let Some((fix, header)) = decode_gps(schema, data).ok_or_else(|| wrong("a GPS fix"))?? else {
                    self.unused.no_fix += 1;
                    return Ok(SourceStatus::Continue);
                };
                (stamp_of(header.unwrap_or(message.log_time as i64)), Payload::Gps(Arc::new(fix)))
            }
            // Not replayed: transforms and calibrations follow poses and pairs, and verdicts are a run's result.
            Carries::Transform | Carries::Calibration | Carries::Verdict => return Ok(SourceStatus::Continue),
        };
        let stamp = self.stamp(stamp);
        out.send_at(port, stamp, payload)?;
        Ok(SourceStatus::Continue)
    }

    /// A dataset-clock stamp, never below the previous one (downstream merges need order).
    fn stamp(&mut self, nanos: i64) -> Timestamp {
        self.last_stamp = self.last_stamp.max(nanos);
        Timestamp::dataset(self.last_stamp)
    }

    /// Emits a stereo message once a left and a right image close enough in time are both here.
    fn pair(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let tolerance = (self.config.pair_tolerance_ms * 1e6) as i64;
        let (Some(left), Some(right)) = (&self.pending_left, &self.pending_right) else {
            return Ok(SourceStatus::Continue);
        };
        let skew = right.capture_ns - left.capture_ns;
        if left.log_time != right.log_time && skew.abs() > tolerance {
            // Keep the newer of the two: it may still find its partner.
            self.unused.unpaired += 1;
            if left.capture_ns < right.capture_ns {
                self.pending_left = None;
            } else {
                self.pending_right = None;
            }
            return Ok(SourceStatus::Continue);
        }
        let (left, right) = (self.pending_left.take().expect("checked"), self.pending_right.take().expect("checked"));
        // A pair is stamped with its left image's capture, as live capture stamps it.
        let stamp = self.stamp(left.stamp_ns);
        let pair = StereoPair { left: left.image, right: right.image, skew_ns: Some(skew), geometry: self.geometry() };
        out.send_at(Out::Stereo, stamp, Payload::Stereo(Arc::new(pair)))?;
        Ok(SourceStatus::Continue)
    }
}

/// Rectified stereo geometry from the cameras' projections: P1 = [f 0 cu 0;
/// 0 f cv 0; 0 0 1 0], P2's fourth column -f·baseline. A calibration with NaN
/// or zero in it gives none (pairs then need a calibration file).
fn geometry_of(left: &[f64; 12], right: &[f64; 12]) -> Option<StereoGeometry> {
    let baseline_m = -right[3] / right[0];
    let finite = left.iter().chain(right).all(|v| v.is_finite());
    (finite && left[0] > 0.0 && baseline_m > 0.0).then_some(StereoGeometry {
        focal_px: left[0],
        cu: left[2],
        cv: left[6],
        baseline_m,
    })
}

/// A camera calibration's projection matrix P (3x4, row-major): ROS's
/// sensor_msgs/msg/CameraInfo or Foxglove's CameraCalibration; `None` for other schemas.
fn decode_projection(schema: &str, data: &[u8]) -> Option<Result<[f64; 12], NodeError>> {
    let result = match schema {
        "sensor_msgs/msg/CameraInfo" => {
            ros2::decode::<ros2::CameraInfo>(data).map(|info| info.p).map_err(NodeError::from)
        }
        "foxglove.CameraCalibration" => foxglove::messages::CameraCalibration::decode(data)
            .map_err(NodeError::from)
            .and_then(|c| <[f64; 12]>::try_from(c.p.as_slice()).map_err(|_| "P does not have 12 values".into())),
        _ => return None,
    };
    Some(result)
}

/// The camera's pose of a `PoseInFrame`: of the rig's (`base`) where `of_rig`.
pub(crate) fn pose_from(pose: &PoseInFrame, of_rig: bool) -> Pose {
    let p = pose.pose.as_ref();
    let t = p.and_then(|p| p.position.as_ref()).map_or([0.0; 3], |v| [v.x, v.y, v.z]);
    let q = p.and_then(|p| p.orientation.as_ref()).map_or([1.0, 0.0, 0.0, 0.0], |q| [q.w, q.x, q.y, q.z]);
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    let transform = Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rotation);
    if of_rig {
        frames::from_view(&pose.frame_id, transform)
    } else {
        Pose { transform, frame: pose.frame_id.as_str().into() }
    }
}

/// An image of a supported schema, with its capture time; `None` for other schemas.
pub(crate) fn decode_image(schema: &str, data: &[u8]) -> Option<Result<(Image, i64), NodeError>> {
    let result = match schema {
        "foxglove.RawImage" => RawImage::decode(data).map_err(NodeError::from).and_then(|raw| {
            let stamp = raw.timestamp.as_ref().map_or(0, nanos);
            Ok((raw_image(raw.width, raw.height, raw.step, &raw.encoding, false, raw.data)?, stamp))
        }),
        "foxglove.CompressedImage" => CompressedImage::decode(data)
            .map_err(NodeError::from)
            .and_then(|c| Ok((decode_compressed(&c.data)?, c.timestamp.as_ref().map_or(0, nanos)))),
        "sensor_msgs/msg/Image" => ros2::decode::<ros2::Image>(data).map_err(NodeError::from).and_then(|m| {
            let image = raw_image(m.width, m.height, m.step, &m.encoding, m.is_bigendian != 0, m.data.into())?;
            Ok((image, m.header.stamp.nanos()))
        }),
        "sensor_msgs/msg/CompressedImage" => ros2::decode::<ros2::CompressedImage>(data)
            .map_err(NodeError::from)
            .and_then(|m| Ok((decode_compressed(&m.data)?, m.header.stamp.nanos()))),
        _ => return None,
    };
    Some(result)
}

fn raw_image(
    width: u32,
    height: u32,
    step: u32,
    encoding: &str,
    big_endian: bool,
    data: bytes::Bytes,
) -> Result<Image, NodeError> {
    let Some(format) = PixelFormat::from_ros_encoding(encoding) else {
        let known: Vec<&str> = PixelFormat::ALL.iter().map(|f| f.ros_encoding()).collect();
        return Err(format!("images encoded `{encoding}` are not supported ({} are)", known.join(", ")).into());
    };
    let data = if format == PixelFormat::Gray16 && big_endian != cfg!(target_endian = "big") {
        data.chunks_exact(2).flat_map(|p| [p[1], p[0]]).collect::<Vec<u8>>().into()
    } else {
        data
    };
    Ok(Image::new(width, height, step as usize, format, data)?)
}

fn decode_compressed(data: &[u8]) -> Result<Image, NodeError> {
    let decoded = image::load_from_memory(data)?;
    let (w, h) = (decoded.width(), decoded.height());
    Ok(match decoded {
        image::DynamicImage::ImageLuma8(gray) => Image::packed(w, h, PixelFormat::Gray8, gray.into_raw())?,
        image::DynamicImage::ImageLuma16(gray) => {
            let bytes: Vec<u8> = gray.into_raw().iter().flat_map(|v| v.to_ne_bytes()).collect();
            Image::packed(w, h, PixelFormat::Gray16, bytes)?
        }
        other => Image::packed(w, h, PixelFormat::Rgb8, other.into_rgb8().into_raw())?,
    })
}

/// A GPS fix and its header time, if the message gives one.
pub(crate) type StampedFix = (GpsFix, Option<i64>);

/// A GPS fix of a supported schema (`None` inside for a message that says
/// it has no fix); `None` for other schemas.
pub(crate) fn decode_gps(schema: &str, data: &[u8]) -> Option<Result<Option<StampedFix>, NodeError>> {
    let accuracy = |covariance: &[f64]| covariance.first().filter(|v| **v > 0.0).map(|v| v.sqrt());
    let result = match schema {
        "foxglove.LocationFix" => LocationFix::decode(data).map_err(NodeError::from).map(|f| {
            let fix = GpsFix {
                latitude_deg: f.latitude,
                longitude_deg: f.longitude,
                altitude_m: Some(f.altitude),
                accuracy_m: accuracy(&f.position_covariance),
                speed_mps: None,
                // LocationFix headings are radians.
                bearing_deg: f.heading.map(f64::to_degrees),
            };
            Some((fix, f.timestamp.as_ref().map(nanos)))
        }),
        "sensor_msgs/msg/NavSatFix" => ros2::decode::<ros2::NavSatFix>(data).map_err(NodeError::from).map(|f| {
            if f.status.status == ros2::NavSatStatus::NO_FIX {
                return None;
            }
            let fix = GpsFix {
                latitude_deg: f.latitude,
                longitude_deg: f.longitude,
                altitude_m: Some(f.altitude),
                accuracy_m: accuracy(&f.position_covariance),
                speed_mps: None,
                bearing_deg: None,
            };
            Some((fix, Some(f.header.stamp.nanos())))
        }),
        _ => return None,
    };
    Some(result)
}

#[cfg(test)]
mod tests {
    use super::geometry_of;

    #[test]
    fn projections_give_a_geometry_unless_they_are_broken() {
        let left = [400.0, 0.0, 8.0, 0.0, 0.0, 400.0, 4.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let mut right = left;
        right[3] = -40.0;
        let g = geometry_of(&left, &right).unwrap();
        assert_eq!((g.focal_px, g.cu, g.cv, g.baseline_m), (400.0, 8.0, 4.0, 0.1));
        let mut nan = left;
        nan[2] = f64::NAN;
        assert!(geometry_of(&nan, &right).is_none(), "NaN");
        assert!(geometry_of(&left, &[0.0; 12]).is_none(), "an empty P");
        assert!(geometry_of(&left, &left).is_none(), "no baseline");
    }
}
