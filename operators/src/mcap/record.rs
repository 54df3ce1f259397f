//! `mcap.record`: writes its inputs into an MCAP file.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::thread::JoinHandle;

use crossbeam_channel::{Sender, TrySendError};
use flow_engine::payload::{Image, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Clock, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec,
    PortType, Problems, Sink, Typed,
};
use foxglove::Encode;
use mcap::records::{MessageHeader, Metadata};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::topics::{
    Carries, JsonRecord, LEFT, LEFT_CALIBRATION, LinearAcceleration, POSE, RIGHT, RIGHT_CALIBRATION, RotationVector,
    TF, TOPICS, TRUTH, Topic, VO_POSE, by_name,
};
use crate::output::OutputFile;
use crate::view::calibration::RigModel;
use crate::view::encode::{self, ImageEncoding, ImageMessage};
use crate::view::frames::{BASE, CAMERA_LEFT, CAMERA_RIGHT, CHILD_KEY, Tree, camera_links};

/// The largest file `attach` takes.
const MAX_ATTACHMENT_BYTES: u64 = 64 << 20;

/// What a full write buffer does.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum WhenFull {
    /// Drop for live graphs (capture never waits), wait for replayed ones (nothing lost).
    #[default]
    Auto,
    /// Wait for the writer.
    Wait,
    /// Drop the message and count it.
    Drop,
}

/// Records every input into an MCAP file (chunked, zstd-compressed, indexed)
/// with Foxglove schemas for images, GPS, poses and transforms and `flow.*`
/// JSON schemas for phone samples, so other MCAP tools open it. A writer
/// thread behind a bounded buffer does the encoding and I/O, so capture never
/// waits on the disk; drops are counted and stored in the file's
/// `flow.recording` metadata. Ctrl-C or the end of the stream finishes the
/// file properly; a recording killed mid-write replays up to its last chunk.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct McapRecord {
    /// Output file; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// How images are stored.
    #[serde(default)]
    pub images: ImageEncoding,
    /// JPEG quality (1-100) with `images = "jpeg"`.
    #[serde(default = "default_jpeg_quality")]
    #[schemars(range(min = 1, max = 100))]
    pub jpeg_quality: u8,
    /// The rig's calibration: each camera's `foxglove.CameraCalibration`
    /// is written beside its images, and the right camera's transform.
    /// Empty: rectified pairs are described from their own geometry, raw
    /// ones not at all.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    /// Messages the write buffer holds.
    #[serde(default = "default_buffer")]
    #[schemars(range(min = 1, max = 100000))]
    pub buffer: usize,
    /// What happens when the buffer is full.
    #[serde(default)]
    pub when_full: WhenFull,
    /// Target size of a compressed chunk, KiB: what a crash can lose at most.
    #[serde(default = "default_chunk_kib")]
    #[schemars(range(min = 16, max = 1048576))]
    pub chunk_kib: u64,
    /// Files to attach (a calibration, a rig description); relative to the graph file.
    #[serde(default)]
    pub attach: Vec<PathBuf>,
    /// Key-value description of the rig, stored as the `flow.rig` metadata record.
    #[serde(default)]
    pub rig: BTreeMap<String, String>,
    /// Write straight into `path` while recording, so a crash leaves the
    /// recording under its final name (replayable up to its last chunk).
    /// By default it is written as `path.partial` and renamed when finished.
    #[serde(default)]
    pub in_place: bool,
}

fn default_buffer() -> usize {
    256
}

fn default_chunk_kib() -> u64 {
    1024
}

fn default_jpeg_quality() -> u8 {
    90
}

/// What an input records to.
#[derive(Debug, Clone, Copy)]
enum Records {
    /// Stereo pairs: the left and right image topics.
    Pairs,
    /// One topic of the table.
    Topic(&'static Topic),
    /// Messages of declared types, each on its type's own topic.
    Declared,
}

/// The inputs, in order: pairs, every topic of the table that is not part
/// of another (the images of a pair, the transforms written with poses), and
/// declared types.
fn inputs() -> Vec<(PortSpec, Records)> {
    let pairs = PortSpec::new("stereo", PortType::Stereo, "Stereo pairs: /camera/left/image and /camera/right/image");
    let own = TOPICS.iter().filter(|t| t.carries.is_recorded_input() && ![LEFT, RIGHT].contains(t)).map(|topic| {
        let also = if topic.carries == Carries::Pose && topic != &TRUTH { " and /tf" } else { "" };
        let doc = format!("{}: {}{also}", topic.doc, topic.name);
        let spec = PortSpec::named(topic.param.into(), topic.carries.port_type(), doc.into());
        (spec, Records::Topic(topic))
    });
    let declared = PortSpec::new(
        "messages",
        PortType::Any,
        "Messages of declared types (statuses, gyroscope, magnetic field, plugins' types), each on its type's topic with its schema",
    );
    std::iter::once((pairs, Records::Pairs))
        .chain(own)
        .chain(std::iter::once((declared, Records::Declared)))
        .map(|(spec, records)| (spec.optional(), records))
        .collect()
}

impl BuiltinOperator for McapRecord {
    const NAME: &'static str = "mcap.record";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        inputs().into_iter().map(|(spec, _)| spec).collect()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        problems.merge(crate::output::check(ctx, &self.path, "recordings/run.mcap"));
        if let Some(path) = &self.calibration {
            problems
                .merge(RigModel::load(&ctx.resolve(path)).map(|_| ()).map_err(|e| BuildError::param("calibration", e)));
        }
        for file in &self.attach {
            problems.merge(
                flow_engine::files::open_regular(&ctx.resolve(file), MAX_ATTACHMENT_BYTES)
                    .map(|_| ())
                    .map_err(|e| BuildError::param("attach", format!("cannot attach {e}"))),
            );
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (output, file) = if self.in_place {
            OutputFile::create_in_place(ctx, &self.path)?
        } else {
            OutputFile::create(ctx, &self.path)?
        };
        let path = output.target().to_owned();
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(self.chunk_kib * 1024))
            .profile("")
            .library(concat!("flow ", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).map_err(|e| BuildError::new(e.to_string()))?;
        for attachment in &self.attach {
            let source = ctx.resolve(attachment);
            let data = flow_engine::files::read_limited(&source, MAX_ATTACHMENT_BYTES)
                .map_err(|e| BuildError::param("attach", e.to_string()))?;
            let name = source.file_name().map_or("attachment".into(), |n| n.to_string_lossy().into_owned());
            let media_type = if name.ends_with(".yaml") || name.ends_with(".yml") {
                "application/yaml"
            } else {
                "application/octet-stream"
            };
            let attachment = mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name,
                media_type: media_type.into(),
                data: data.into(),
            };
            writer.attach(&attachment).map_err(|e| BuildError::new(e.to_string()))?;
        }
        if !self.rig.is_empty() {
            writer
                .write_metadata(&Metadata { name: "flow.rig".into(), metadata: self.rig.clone() })
                .map_err(|e| BuildError::new(e.to_string()))?;
        }
        let rig = match &self.calibration {
            Some(path) => Some(RigModel::load(&ctx.resolve(path)).map_err(|e| BuildError::param("calibration", e))?),
            None => None,
        };
        let drop_when_full = match self.when_full {
            WhenFull::Auto => ctx.live,
            WhenFull::Wait => false,
            WhenFull::Drop => true,
        };
        let (tx, rx) = crossbeam_channel::bounded::<(usize, Message)>(self.buffer);
        let records = inputs().into_iter().map(|(_, records)| records).collect();
        let mut topics = TopicWriter {
            writer,
            channels: HashMap::new(),
            images: self.images,
            jpeg_quality: self.jpeg_quality,
            written: 0,
            records,
            rig,
            tree: Tree::default(),
            described_at: None,
            started_utc: crate::clock::utc_now(),
            clocks: Clocks::default(),
        };
        let thread = std::thread::Builder::new()
            .name(format!("flow:{}:writer", ctx.node))
            .spawn(move || {
                for (input, msg) in rx {
                    if let Err(e) = topics.write(input, &msg) {
                        return (topics, Err(format!("writing {}: {e}", path.display())));
                    }
                }
                (topics, Ok(()))
            })
            .map_err(|e| BuildError::new(format!("cannot start the writer thread: {e}")))?;
        Ok(NodeImpl::Sink(Box::new(Recorder {
            tx: Some(tx),
            thread: Some(thread),
            output,
            drop_when_full,
            dropped: 0,
        })))
    }
}

/// The writer thread's result: the file to finish, and the first write error.
type Written = (TopicWriter, Result<(), String>);

struct Recorder {
    tx: Option<Sender<(usize, Message)>>,
    thread: Option<JoinHandle<Written>>,
    output: OutputFile,
    drop_when_full: bool,
    dropped: u64,
}

impl Sink for Recorder {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        let tx = self.tx.as_ref().ok_or("the recorder has finished")?;
        let item = (input, msg.clone());
        let sent = if self.drop_when_full {
            match tx.try_send(item) {
                Err(TrySendError::Full(_)) => {
                    self.dropped += 1;
                    Ok(())
                }
                other => other.map_err(|_| ()),
            }
        } else {
            tx.send(item).map_err(|_| ())
        };
        // The writer only stops early on an error, which `finish` reports.
        if sent.is_err() {
            return self.finish();
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        drop(self.tx.take());
        let Some(thread) = self.thread.take() else { return Ok(()) };
        let (topics, written) = thread.join().map_err(|_| "the MCAP writer thread panicked")?;
        if self.dropped > 0 {
            tracing::warn!(
                dropped = self.dropped,
                written = topics.written,
                "mcap.record dropped messages: the write buffer was full"
            );
        }
        // Finish the file even after a write error: what was written stays readable.
        let finished = topics.finish(self.dropped);
        written?;
        Ok(self.output.finish(&finished?)?)
    }
}

/// The writer thread's state: the file and the channels made so far.
struct TopicWriter {
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<&'static str, u16>,
    images: ImageEncoding,
    jpeg_quality: u8,
    written: u64,
    /// What each input records to.
    records: Vec<Records>,
    /// The cameras, from the calibration file.
    rig: Option<RigModel>,
    /// The moving transforms, from the poses.
    tree: Tree,
    /// When the cameras' calibrations and transforms were last written.
    described_at: Option<i64>,
    /// The wall clock when recording began, for the file's metadata.
    started_utc: String,
    /// Which clocks the stamps came from.
    clocks: Clocks,
}

/// How many messages were stamped on the host clock (written as Unix time) and on others.
#[derive(Debug, Default)]
struct Clocks {
    host: u64,
    other: u64,
}

impl Clocks {
    /// What the file's log times are, for its metadata.
    fn time_base(&self) -> &'static str {
        match (self.host > 0, self.other > 0) {
            (true, false) => "unix",
            (false, _) => "source",
            (true, true) => "mixed",
        }
    }
}

/// How often the cameras' calibrations and transforms are repeated, so a
/// viewer that seeks finds them near: once per second of log time.
const DESCRIBE_EVERY_NS: i64 = 1_000_000_000;

impl TopicWriter {
    /// Writes the `flow.recording` metadata and the summary section, and
    /// hands back the file.
    fn finish(mut self, dropped: u64) -> Result<File, Box<dyn std::error::Error + Send + Sync>> {
        let stats = BTreeMap::from([
            ("messages".to_string(), self.written.to_string()),
            ("dropped".to_string(), dropped.to_string()),
            ("start_utc".to_string(), self.started_utc.clone()),
            ("time_base".to_string(), self.clocks.time_base().to_string()),
        ]);
        self.writer.write_metadata(&Metadata { name: "flow.recording".into(), metadata: stats })?;
        self.writer.finish()?;
        Ok(self.writer.into_inner().into_inner().map_err(|e| e.into_error())?)
    }

    fn channel(
        &mut self,
        topic: &'static str,
        schema: (String, String, Vec<u8>),
        encoding: &str,
    ) -> Result<u16, mcap::McapError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        let (name, schema_encoding, data) = schema;
        let schema = self.writer.add_schema(&name, &schema_encoding, &data)?;
        // Poses are the rig's (`base`), so readers know which axes they are in.
        let metadata = match by_name(topic).map(|t| t.carries) {
            Some(Carries::Pose) => BTreeMap::from([(CHILD_KEY.to_string(), BASE.to_string())]),
            _ => BTreeMap::new(),
        };
        let id = self.writer.add_channel(schema, topic, encoding, &metadata)?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    fn put<T: Encode>(
        &mut self,
        topic: &'static str,
        log_ns: i64,
        publish_ns: i64,
        message: &T,
    ) -> Result<(), Box<dyn std::error::Error>> {
        let schema = T::get_schema().ok_or("a Foxglove type without a schema")?;
        let id =
            self.channel(topic, (schema.name, schema.encoding, schema.data.into_owned()), &T::get_message_encoding())?;
        let mut data = Vec::new();
        message.encode(&mut data).map_err(|e| e.to_string())?;
        self.raw(id, log_ns, publish_ns, &data)
    }

    fn put_json<T: JsonRecord>(
        &mut self,
        topic: &'static str,
        log_ns: i64,
        record: &T,
    ) -> Result<(), Box<dyn std::error::Error>> {
        let id = self.channel(topic, (T::SCHEMA.into(), "jsonschema".into(), T::schema()), "json")?;
        self.raw(id, log_ns, log_ns, &serde_json::to_vec(record)?)
    }

    fn raw(
        &mut self,
        channel: u16,
        log_ns: i64,
        publish_ns: i64,
        data: &[u8],
    ) -> Result<(), Box<dyn std::error::Error>> {
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.written as u32,
            log_time: log_ns.max(0) as u64,
            publish_time: publish_ns.max(0) as u64,
        };
        self.writer.write_to_known_channel(&header, data)?;
        self.written += 1;
        Ok(())
    }

    fn image(
        &mut self,
        topic: &'static str,
        log_ns: i64,
        capture_ns: i64,
        image: &Image,
    ) -> Result<(), Box<dyn std::error::Error>> {
        let frame_id = if topic == RIGHT.name { CAMERA_RIGHT } else { CAMERA_LEFT };
        match encode::image(image, self.images, self.jpeg_quality, frame_id, capture_ns)? {
            ImageMessage::Raw(raw) => self.put(topic, log_ns, log_ns, &raw),
            ImageMessage::Compressed(compressed) => self.put(topic, log_ns, log_ns, &compressed),
        }
    }

    /// A stereo pair: both images at the pair's stamp (each with its own
    /// capture time inside), and, about once a second, the cameras'
    /// calibrations and where they sit on the rig.
    fn pair(&mut self, stamp: i64, pair: &StereoPair) -> Result<(), Box<dyn std::error::Error>> {
        self.image(LEFT.name, stamp, stamp, &pair.left)?;
        let right_ns = stamp + pair.skew_ns.unwrap_or(0);
        if right_ns < 0 {
            // Foxglove's stamps count from 0: the capture time is stored as 0, so the skew is lost.
            tracing::warn!(
                stamp_ns = stamp,
                right_ns,
                "mcap.record: a right image captured before its clock's zero is stored at 0; it replays with a skew of {} ms",
                -stamp as f64 / 1e6
            );
        }
        self.image(RIGHT.name, stamp, right_ns, &pair.right)?;
        if self.described_at.is_some_and(|at| (at..at + DESCRIBE_EVERY_NS).contains(&stamp)) {
            return Ok(());
        }
        let Some(rig) = RigModel::of_pair(pair, self.rig.as_ref()) else { return Ok(()) };
        self.described_at = Some(stamp);
        let [left, right] = rig.calibrations(stamp);
        self.put(LEFT_CALIBRATION.name, stamp, stamp, &left)?;
        self.put(RIGHT_CALIBRATION.name, stamp, stamp, &right)?;
        for link in camera_links(rig.baseline_m) {
            self.put(TF.name, stamp, stamp, &encode::frame_transform(&link, stamp))?;
        }
        Ok(())
    }

    fn pose(
        &mut self,
        topic: &'static str,
        stamp: i64,
        pose: &flow_engine::payload::Pose,
    ) -> Result<(), Box<dyn std::error::Error>> {
        self.put(topic, stamp, stamp, &encode::pose_in_frame(pose, stamp))?;
        if topic == POSE.name || topic == VO_POSE.name {
            for link in self.tree.links(stamp, pose) {
                self.put(TF.name, stamp, stamp, &encode::frame_transform(&link, stamp))?;
            }
        }
        Ok(())
    }

    /// A message of a declared type, on its topic, in its own encoding.
    fn typed(&mut self, stamp: i64, typed: &Typed) -> Result<(), Box<dyn std::error::Error>> {
        let decl = typed.message_type().decl();
        let schema = (decl.schema_name.clone(), decl.schema_encoding.clone(), decl.schema.clone());
        let channel = self.channel(&decl.topic, schema, &decl.message_encoding)?;
        self.raw(channel, stamp, stamp, &typed.encoded()?)
    }

    fn write(&mut self, input: usize, msg: &Message) -> Result<(), Box<dyn std::error::Error>> {
        let stamp = msg.header.stamp.recorded_ns();
        match msg.header.stamp.clock {
            Clock::Host => self.clocks.host += 1,
            _ => self.clocks.other += 1,
        }
        let records = self.records.get(input).copied().ok_or("a message on an input mcap.record lacks")?;
        let topic = match records {
            Records::Topic(topic) => topic.name,
            Records::Pairs | Records::Declared => "",
        };
        match &msg.payload {
            Payload::Stereo(pair) => self.pair(stamp, pair),
            Payload::Image(image) => self.image(topic, stamp, stamp, image),
            Payload::Pose(pose) => self.pose(topic, stamp, pose),
            Payload::Orientation(o) => self.put_json(topic, stamp, &RotationVector::of(o, stamp)),
            Payload::Acceleration(a) => self.put_json(topic, stamp, &LinearAcceleration::of(a, stamp)),
            Payload::Gps(fix) => self.put(topic, stamp, stamp, &encode::location_fix(fix, stamp)),
            Payload::Typed(typed) => self.typed(stamp, typed),
            other => Err(format!("input {input} cannot record a {} message", other.port_type()).into()),
        }
    }
}
