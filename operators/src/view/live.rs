//! `foxglove.live`: the pipeline in Foxglove while it runs.
//!
//! The sink only hands messages over: each input keeps its newest message in
//! a slot (an older one not yet published is dropped and counted), and a
//! publisher thread encodes and sends what the slots hold. So a slow viewer,
//! or none, never slows the graph, and nothing is encoded for a channel no
//! viewer subscribes to. A viewer that subscribes late gets each input's
//! newest message at once.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use flow_engine::live::{LiveMetrics, LiveSnapshot};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Ports, Problems, Sink,
};
use foxglove::messages::{FrameTransforms, RawImage};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Context, Encode, PartialMetadata, RawChannel, Schema, SinkId, WebSocketServerHandle};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::calibration::RigModel;
use super::encode::{self, ImageEncoding, ImageMessage};
use super::frames::{CAMERA_LEFT, CAMERA_RIGHT, Link, Tree, camera_links};
use super::stall::StallWatch;
use crate::mcap::topics;

/// Publishes whatever is wired to it to the Foxglove app, live, over
/// Foxglove's WebSocket protocol (open the app, "Open connection", Foxglove
/// WebSocket, `ws://127.0.0.1:8765`): stereo images (JPEG by default), each
/// camera's calibration, the coloured disparity, VO's and the fused poses
/// with the transform tree (docs/recording.md), GPS fixes and the fused
/// track for the map, point clouds (decimated), declared messages
/// (statuses, verdicts) as JSON, and every node's rates, drops and latency
/// on `/flow/metrics`. Every input is newest-wins: a slow or absent viewer
/// never slows the graph; what it skipped is counted and reported at the end.
/// Several viewers may connect; one that connects late gets the newest of
/// each channel at once.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FoxgloveLive {
    /// false: the node takes its inputs and shows nothing, opens no port
    /// (graphs that ship with the view off, as graphs/offline.toml).
    pub enabled: bool,
    /// Address to listen on; 127.0.0.1 keeps the view on this machine,
    /// 0.0.0.0 opens it to the network.
    pub host: String,
    /// Port (8765 is the Foxglove app's default); 0: any free port (logged).
    pub port: u16,
    /// How images are sent.
    pub images: ImageEncoding,
    /// JPEG quality (1-100).
    #[schemars(range(min = 1, max = 100))]
    pub jpeg_quality: u8,
    /// The most images (pairs, single images, disparities) sent per second
    /// on each of their channels; the newest wins. Poses, fixes and
    /// statuses are not limited.
    #[schemars(range(min = 0.1, max = 1000.0))]
    pub max_image_hz: f64,
    /// The disparity that gets the warmest colour, px.
    #[schemars(range(min = 1.0, max = 1024.0))]
    pub max_disparity: f32,
    /// Send every n-th point of a cloud.
    #[schemars(range(min = 1, max = 1000))]
    pub cloud_step: usize,
    /// The frame point clouds are in (`enu` with `pointcloud`'s pose input, else `camera_left`).
    pub cloud_frame: String,
    /// The rig's calibration, for the cameras' `foxglove.CameraCalibration`
    /// beside raw images; rectified pairs carry their own.
    pub calibration: Option<PathBuf>,
    /// How often `/flow/metrics` is sent, Hz.
    #[schemars(range(min = 0.1, max = 100.0))]
    pub metrics_hz: f64,
    /// Messages the server queues per viewer before dropping its oldest.
    #[schemars(range(min = 1, max = 4096))]
    pub client_backlog: usize,
}

impl Default for FoxgloveLive {
    fn default() -> Self {
        Self {
            enabled: true,
            host: "127.0.0.1".into(),
            port: 8765,
            images: ImageEncoding::Jpeg,
            jpeg_quality: 80,
            max_image_hz: 15.0,
            max_disparity: 64.0,
            cloud_step: 4,
            cloud_frame: super::frames::ENU.into(),
            calibration: None,
            metrics_hz: 1.0,
            client_backlog: 32,
        }
    }
}

flow_engine::ports! {
    /// What `foxglove.live` shows; every input is optional and taken as it arrives.
    enum In {
        Stereo => PortSpec::new(
            "stereo",
            PortType::Stereo,
            "Stereo pairs: /camera/left/image, /camera/right/image, their camera_info, the cameras in /tf",
        ),
        Image => PortSpec::new("image", PortType::Image, "Single images: /camera/image"),
        Disparity => PortSpec::new("disparity", PortType::Disparity, "Disparity maps, coloured: /disparity"),
        Vo => PortSpec::new("vo", PortType::Pose, "VO's poses: /vo/pose, and odom → base in /tf"),
        Fused => PortSpec::new("fused", PortType::Pose, "Fused poses: /pose (as recordings have them), and enu → odom in /tf"),
        Truth => PortSpec::new("truth", PortType::Pose, "Ground truth: /ground_truth/pose"),
        Gps => PortSpec::new("gps", PortType::Gps, "GPS fixes: /phone/gps"),
        FusedFix => PortSpec::new("fused_fix", PortType::Gps, "The fused track as fixes: /fused/fix"),
        Cloud => PortSpec::new("cloud", PortType::PointCloud, "Point clouds: /pointcloud"),
        Messages => PortSpec::new(
            "messages",
            PortType::Any,
            "Declared types (verdicts, gyroscope, plugins' types, ...) as JSON, each on its type's topic",
        ),
        CameraStatus => PortSpec::new("camera_status", PortType::Any, "Like `messages`: for the cameras' status"),
        PhoneStatus => PortSpec::new("phone_status", PortType::Any, "Like `messages`: for the phone's status"),
        VoStatus => PortSpec::new("vo_status", PortType::Any, "Like `messages`: for VO's status"),
    }
}

impl In {
    /// Whether the input carries images (the costly kind, held to `max_image_hz`).
    fn is_image(self) -> bool {
        matches!(self, In::Stereo | In::Image | In::Disparity | In::Cloud)
    }
}

/// Topics of the inputs that always have one.
const DISPARITY_TOPIC: &str = "/disparity";
const CLOUD_TOPIC: &str = "/pointcloud";
const METRICS_TOPIC: &str = "/flow/metrics";
/// How long after a viewer's first subscription its catch-up waits for the rest of them.
const CATCH_UP_AFTER: Duration = Duration::from_millis(50);

impl BuiltinOperator for FoxgloveLive {
    const NAME: &'static str = "foxglove.live";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        In::specs().into_iter().map(|spec| spec.optional().unordered()).collect()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        problems.require(!self.host.trim().is_empty(), || BuildError::param("host", "give an address, e.g. 127.0.0.1"));
        if let Some(path) = &self.calibration {
            problems
                .merge(RigModel::load(&ctx.resolve(path)).map(|_| ()).map_err(|e| BuildError::param("calibration", e)));
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        if !self.enabled {
            return Ok(NodeImpl::Sink(Box::new(Off)));
        }
        let rig = match &self.calibration {
            Some(path) => Some(RigModel::load(&ctx.resolve(path)).map_err(|e| BuildError::param("calibration", e))?),
            None => None,
        };
        // One small runtime of its own: the server must not take a thread per core from the graph.
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name(format!("flow:{}:ws", ctx.node))
            .enable_all()
            .build()
            .map_err(|e| BuildError::new(format!("cannot start the viewer server's thread: {e}")))?;
        let shared = Arc::new(Shared::new(In::ALL.len()));
        let context = Context::new();
        let server = context
            .websocket_server()
            .name(format!("flow {}", ctx.node))
            .bind(self.host.clone(), self.port)
            .message_backlog_size(self.client_backlog)
            .listener(Arc::new(CatchUp(shared.clone())))
            .tokio_runtime(runtime.handle())
            .start_blocking()
            .map_err(|e| {
                BuildError::param(
                    "port",
                    format!(
                        "cannot listen on {}:{}: {e} (is another flow or viewer server using it? pick another port)",
                        self.host, self.port
                    ),
                )
            })?;
        tracing::info!(
            url = %format!("ws://{}:{}", self.host, server.port()),
            "foxglove.live: open the Foxglove app, Open connection → Foxglove WebSocket, this URL"
        );
        let wired: Vec<bool> = In::ALL.iter().map(|&port| ctx.is_wired(port)).collect();
        let mut publisher = Publisher {
            channels: Channels { context, made: HashMap::new() },
            config: self,
            rig,
            tree: Tree::default(),
            moving: BTreeMap::new(),
            described_at: None,
            metrics: ctx.metrics.clone(),
            previous: None,
            published: vec![0; In::ALL.len()],
            unread: 0,
            failed: 0,
            stall: StallWatch::new(server.port()),
        };
        publisher.advertise(&wired);
        let thread_shared = shared.clone();
        let thread = std::thread::Builder::new()
            .name(format!("flow:{}:publish", ctx.node))
            .spawn(move || publisher.run(&thread_shared))
            .map_err(|e| BuildError::new(format!("cannot start the publisher thread: {e}")))?;
        Ok(NodeImpl::Sink(Box::new(Live {
            shared,
            thread: Some(thread),
            server: Some(server),
            runtime: Some(runtime),
        })))
    }
}

/// A view turned off: takes everything, shows nothing.
struct Off;

impl Sink for Off {
    fn consume(&mut self, _input: usize, _msg: &Message) -> Result<(), NodeError> {
        Ok(())
    }
}

/// What the sink and the publisher share.
struct Shared {
    state: Mutex<Slots>,
    wake: Condvar,
}

/// Each input's newest message not yet published, and what else the publisher must do.
struct Slots {
    pending: Vec<Option<Message>>,
    dropped: Vec<u64>,
    /// Viewers that subscribed and want the newest of everything, since when.
    catch_up: Vec<(SinkId, Instant)>,
    closing: bool,
}

impl Shared {
    fn new(inputs: usize) -> Self {
        let slots =
            Slots { pending: vec![None; inputs], dropped: vec![0; inputs], catch_up: Vec::new(), closing: false };
        Self { state: Mutex::new(slots), wake: Condvar::new() }
    }

    fn lock(&self) -> MutexGuard<'_, Slots> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Asks the publisher to send a viewer that subscribed the newest of each channel.
struct CatchUp(Arc<Shared>);

impl ServerListener for CatchUp {
    fn on_subscribe(&self, client: Client, _channel: ChannelView) {
        let Some(sink) = client.sink_id() else { return };
        let mut slots = self.0.lock();
        if !slots.catch_up.iter().any(|(s, _)| *s == sink) {
            slots.catch_up.push((sink, Instant::now()));
        }
        self.0.wake.notify_one();
    }
}

struct Live {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Publisher>>,
    server: Option<WebSocketServerHandle>,
    runtime: Option<tokio::runtime::Runtime>,
}

impl Sink for Live {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        let mut slots = self.shared.lock();
        let slot = slots.pending.get_mut(input).ok_or("a message on an input foxglove.live lacks")?;
        if slot.replace(msg.clone()).is_some() {
            slots.dropped[input] += 1;
        }
        self.shared.wake.notify_one();
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        self.shared.lock().closing = true;
        self.shared.wake.notify_one();
        let publisher = self.thread.take().map(|t| t.join());
        if let (Some(server), Some(runtime)) = (self.server.take(), &self.runtime) {
            let shutdown = server.stop();
            // Viewers get a clean close, within a bound.
            let _ = runtime.block_on(async { tokio::time::timeout(Duration::from_secs(2), shutdown.wait()).await });
        }
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_timeout(Duration::from_secs(1));
        }
        let publisher = publisher.transpose().map_err(|_| "the foxglove.live publisher thread panicked")?;
        if let Some(publisher) = publisher {
            publisher.report(&self.shared.lock().dropped);
        }
        Ok(())
    }
}

impl Drop for Live {
    /// A node dropped without finishing (another node failed to build) still ends its publisher.
    fn drop(&mut self) {
        self.shared.lock().closing = true;
        self.shared.wake.notify_one();
    }
}

/// The channels made so far, by topic.
struct Channels {
    context: Arc<Context>,
    made: HashMap<String, Arc<RawChannel>>,
}

impl Channels {
    fn get(&mut self, topic: &str, schema: Schema, encoding: &str) -> Option<&Arc<RawChannel>> {
        if !self.made.contains_key(topic) {
            let channel = self.context.channel_builder(topic).schema(schema).message_encoding(encoding).build_raw();
            match channel {
                Ok(channel) => {
                    self.made.insert(topic.to_string(), channel);
                }
                Err(e) => {
                    tracing::warn!(topic, error = %e, "foxglove.live cannot make a channel");
                    return None;
                }
            }
        }
        self.made.get(topic)
    }

    fn of<T: Encode>(&mut self, topic: &str) -> Option<&Arc<RawChannel>> {
        let schema = T::get_schema()?;
        self.get(topic, schema, &T::get_message_encoding())
    }
}

/// Who a message goes to: every subscriber, or the one viewer catching up.
type Target = Option<SinkId>;

/// The publisher thread's state.
struct Publisher {
    channels: Channels,
    config: FoxgloveLive,
    rig: Option<RigModel>,
    tree: Tree,
    /// The newest link of each moving edge of the tree, sent together.
    moving: BTreeMap<(&'static str, &'static str), Link>,
    /// When the cameras were last described to every viewer (calibration, transforms).
    described_at: Option<Instant>,
    metrics: LiveMetrics,
    previous: Option<(Instant, LiveSnapshot)>,
    /// Messages published per input.
    published: Vec<u64>,
    /// Images not encoded because every viewer had stopped reading.
    unread: u64,
    /// Messages that could not be encoded.
    failed: u64,
    stall: StallWatch,
}

impl Publisher {
    /// Makes the channels of the wired inputs now, so viewers see them before data flows.
    fn advertise(&mut self, wired: &[bool]) {
        for (&port, _) in In::ALL.iter().zip(wired).filter(|(_, w)| **w) {
            match port {
                In::Stereo => {
                    for topic in [topics::LEFT.name, topics::RIGHT.name] {
                        self.image_channel(topic);
                    }
                    // Made now so a viewer is subscribed before the first pair describes the
                    // cameras (a channel made then would miss it until the next second's).
                    for topic in [topics::LEFT_CALIBRATION.name, topics::RIGHT_CALIBRATION.name] {
                        self.channels.of::<foxglove::messages::CameraCalibration>(topic);
                    }
                    self.channels.of::<FrameTransforms>(topics::TF.name);
                }
                In::Image => self.image_channel(topics::IMAGE.name),
                In::Disparity => drop(self.channels.of::<RawImage>(DISPARITY_TOPIC)),
                In::Vo | In::Fused | In::Truth => {
                    self.channels.of::<foxglove::messages::PoseInFrame>(pose_topic(port));
                    self.channels.of::<FrameTransforms>(topics::TF.name);
                }
                In::Gps | In::FusedFix => drop(self.channels.of::<foxglove::messages::LocationFix>(fix_topic(port))),
                In::Cloud => drop(self.channels.of::<foxglove::messages::PointCloud>(CLOUD_TOPIC)),
                In::Messages | In::CameraStatus | In::PhoneStatus | In::VoStatus => {}
            }
        }
        self.channels.get(METRICS_TOPIC, metrics_schema(), "json");
    }

    fn image_channel(&mut self, topic: &str) {
        match self.config.images {
            ImageEncoding::Raw => drop(self.channels.of::<RawImage>(topic)),
            _ => drop(self.channels.of::<foxglove::messages::CompressedImage>(topic)),
        }
    }

    fn run(mut self, shared: &Shared) -> Self {
        lower_priority();
        let period = Duration::from_secs_f64(1.0 / self.config.metrics_hz.clamp(0.1, 100.0));
        let image_period = Duration::from_secs_f64(1.0 / self.config.max_image_hz.clamp(0.1, 1000.0));
        let mut next_metrics = Instant::now();
        // When each input may publish next (images are held to `max_image_hz`; their slots keep the newest).
        let mut due: Vec<Instant> = vec![Instant::now(); In::ALL.len()];
        // The newest message of each input, for viewers that join late.
        let mut newest: Vec<Option<Message>> = vec![None; In::ALL.len()];
        loop {
            let (work, catch_up, closing) = {
                let mut slots = shared.lock();
                loop {
                    let now = Instant::now();
                    let ready = slots.pending.iter().zip(&due).any(|(m, due)| m.is_some() && *due <= now)
                        || slots.catch_up.iter().any(|(_, at)| at.elapsed() >= CATCH_UP_AFTER)
                        || slots.closing;
                    if ready || now >= next_metrics {
                        break;
                    }
                    let held = slots.pending.iter().zip(&due).filter(|(m, _)| m.is_some()).map(|(_, due)| *due);
                    let catching_up = slots.catch_up.iter().map(|(_, at)| *at + CATCH_UP_AFTER);
                    let until = held.chain(catching_up).chain([next_metrics]).min().unwrap_or(now + period);
                    let wait = until.saturating_duration_since(now);
                    slots = shared.wake.wait_timeout(slots, wait).unwrap_or_else(|p| p.into_inner()).0;
                }
                let (now, closing) = (Instant::now(), slots.closing);
                let work: Vec<(usize, Message)> = slots
                    .pending
                    .iter_mut()
                    .zip(&due)
                    .enumerate()
                    .filter(|(_, (_, due))| closing || **due <= now)
                    .filter_map(|(i, (m, _))| m.take().map(|m| (i, m)))
                    .collect();
                let (ready, waiting): (Vec<_>, Vec<_>) =
                    slots.catch_up.drain(..).partition(|(_, at)| at.elapsed() >= CATCH_UP_AFTER);
                slots.catch_up = waiting;
                (work, ready, closing)
            };
            for (input, msg) in work {
                let image = In::of(input).is_ok_and(In::is_image);
                if image && self.stall.all_stalled() {
                    self.unread += 1;
                } else {
                    self.publish(input, &msg, None);
                    self.published[input] += 1;
                }
                if image {
                    due[input] = Instant::now() + image_period;
                }
                newest[input] = Some(msg);
            }
            for (sink, _) in catch_up {
                for (input, msg) in newest.iter().enumerate().filter_map(|(i, m)| m.as_ref().map(|m| (i, m))) {
                    self.publish(input, msg, Some(sink));
                }
                self.send_tree(None, Some(sink));
            }
            if Instant::now() >= next_metrics {
                self.send_metrics();
                next_metrics = Instant::now() + period;
            }
            if closing {
                return self;
            }
        }
    }

    /// Logs what was shown and what was skipped.
    fn report(&self, dropped: &[u64]) {
        let per_input: Vec<String> = In::ALL
            .iter()
            .zip(self.published.iter().zip(dropped))
            .filter(|(_, (p, d))| **p + **d > 0)
            .map(|(port, (p, d))| format!("{} {p} sent, {d} skipped", port.spec().name))
            .collect();
        let skipped: u64 = dropped.iter().sum();
        let mut summary = per_input.join("; ");
        if self.unread > 0 {
            summary += &format!("; {} images not encoded while no viewer was reading", self.unread);
        }
        if skipped > 0 {
            tracing::info!(
                skipped,
                failed = self.failed,
                "foxglove.live: {summary} (newest-wins: the viewer skips what it cannot keep up with)"
            );
        } else {
            tracing::info!(failed = self.failed, "foxglove.live: {summary}");
        }
    }

    fn send<T: Encode>(&mut self, topic: &str, stamp_ns: i64, message: &T, target: Target) {
        let Some(channel) = self.channels.of::<T>(topic) else { return };
        send_raw(channel, stamp_ns, target, |buf| message.encode(buf).map_err(|e| e.to_string()));
    }

    /// Whether anyone would receive a message on `topic` (nothing is encoded for no one).
    fn wanted(&self, topic: &str) -> bool {
        self.channels.made.get(topic).is_some_and(|c| c.has_sinks())
    }

    fn publish(&mut self, input: usize, msg: &Message, target: Target) {
        let Ok(port) = In::of(input) else { return };
        let stamp = msg.header.stamp.recorded_ns();
        match (&msg.payload, port) {
            (Payload::Stereo(pair), In::Stereo) => {
                let right_ns = stamp + pair.skew_ns.unwrap_or(0);
                self.image(topics::LEFT.name, &pair.left, CAMERA_LEFT, stamp, target);
                self.image(topics::RIGHT.name, &pair.right, CAMERA_RIGHT, right_ns, target);
                let rig = RigModel::of_pair(pair, self.rig.as_ref());
                // A viewer catching up is described at once; everyone, once a second (a
                // viewer's catch-up does not put off the others').
                let due = target.is_some() || self.described_at.is_none_or(|at| at.elapsed() >= Duration::from_secs(1));
                if let Some(rig) = rig.filter(|_| due) {
                    if target.is_none() {
                        self.described_at = Some(Instant::now());
                    }
                    let [left, right] = rig.calibrations(stamp);
                    self.send(topics::LEFT_CALIBRATION.name, stamp, &left, target);
                    self.send(topics::RIGHT_CALIBRATION.name, stamp, &right, target);
                    for link in camera_links(rig.baseline_m) {
                        self.moving.insert((link.parent, link.child), link);
                    }
                    self.send_tree(Some(stamp), target);
                }
            }
            (Payload::Image(image), In::Image) => self.image(topics::IMAGE.name, image, CAMERA_LEFT, stamp, target),
            (Payload::Disparity(map), In::Disparity) => {
                if self.wanted(DISPARITY_TOPIC) {
                    let coloured = encode::disparity(map, self.config.max_disparity, CAMERA_LEFT, stamp);
                    self.send(DISPARITY_TOPIC, stamp, &coloured, target);
                }
            }
            (Payload::Pose(pose), In::Vo | In::Fused | In::Truth) => {
                self.send(pose_topic(port), stamp, &encode::pose_in_frame(pose, stamp), target);
                if port != In::Truth {
                    for link in self.tree.links(stamp, pose) {
                        self.moving.insert((link.parent, link.child), link);
                    }
                    self.send_tree(Some(stamp), target);
                }
            }
            (Payload::Gps(fix), In::Gps | In::FusedFix) => {
                self.send(fix_topic(port), stamp, &encode::location_fix(fix, stamp), target);
            }
            (Payload::PointCloud(cloud), In::Cloud) => {
                if self.wanted(CLOUD_TOPIC) {
                    let frame = self.config.cloud_frame.clone();
                    let message = encode::point_cloud(cloud, self.config.cloud_step, &frame, stamp);
                    self.send(CLOUD_TOPIC, stamp, &message, target);
                }
            }
            (Payload::Typed(typed), In::Messages | In::CameraStatus | In::PhoneStatus | In::VoStatus) => {
                let decl = typed.message_type().decl();
                let schema = Schema::new(decl.schema_name.clone(), decl.schema_encoding.clone(), decl.schema.clone());
                if let Some(channel) = self.channels.get(&decl.topic, schema, &decl.message_encoding) {
                    send_raw(channel, stamp, target, |buf| {
                        buf.extend_from_slice(&typed.encoded()?);
                        Ok(())
                    });
                }
            }
            (other, _) => {
                self.failed += 1;
                tracing::debug!(input = %port.spec().name, "foxglove.live cannot show a {} message", other.port_type());
            }
        }
    }

    fn image(&mut self, topic: &str, image: &flow_engine::payload::Image, frame: &str, stamp: i64, target: Target) {
        if !self.wanted(topic) {
            return;
        }
        match encode::image(image, self.config.images, self.config.jpeg_quality, frame, stamp) {
            Ok(ImageMessage::Raw(raw)) => self.send(topic, stamp, &raw, target),
            Ok(ImageMessage::Compressed(compressed)) => self.send(topic, stamp, &compressed, target),
            Err(e) => {
                self.failed += 1;
                tracing::debug!(topic, error = %e, "foxglove.live cannot encode an image");
            }
        }
    }

    /// The whole tree known so far, in one message: a viewer has every link from the newest.
    fn send_tree(&mut self, stamp: Option<i64>, target: Target) {
        if self.moving.is_empty() {
            return;
        }
        let stamp = stamp.unwrap_or_else(unix_now_ns);
        let transforms = self.moving.values().map(|link| encode::frame_transform(link, stamp)).collect();
        self.send(topics::TF.name, stamp, &FrameTransforms { transforms }, target);
    }

    fn send_metrics(&mut self) {
        let now = Instant::now();
        let snapshot = self.metrics.snapshot();
        let message = Metrics::between(self.previous.as_ref(), (now, &snapshot));
        self.previous = Some((now, snapshot));
        let stamp = unix_now_ns();
        if let Some(channel) = self.channels.get(METRICS_TOPIC, metrics_schema(), "json") {
            send_raw(channel, stamp, None, |buf| serde_json::to_writer(buf, &message).map_err(|e| e.to_string()));
        }
    }
}

/// Lowers the calling thread's priority (nice 10): under contention the
/// graph's threads get about ten times its share of a core, so encoding for
/// viewers yields to the pipeline, yet a busy machine still shows something.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority take and return plain integers; the
        // call changes only this thread's nice value.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 10) } != 0 {
            tracing::debug!(error = %std::io::Error::last_os_error(), "foxglove.live: cannot lower the publisher's priority");
        }
    }
}

/// Encodes into a buffer and logs it on `channel`, to `target` or every subscriber.
fn send_raw(
    channel: &RawChannel,
    stamp_ns: i64,
    target: Target,
    encode: impl FnOnce(&mut Vec<u8>) -> Result<(), String>,
) {
    if !channel.has_sinks() {
        return;
    }
    let mut buf = Vec::new();
    if let Err(e) = encode(&mut buf) {
        tracing::debug!(topic = channel.topic(), error = %e, "foxglove.live cannot encode a message");
        return;
    }
    let meta = PartialMetadata { log_time: Some(stamp_ns.max(0) as u64) };
    channel.log_with_meta_to_sink(&buf, meta, target);
}

/// Now, on the clock stamps are shown on.
fn unix_now_ns() -> i64 {
    flow_engine::message::engine_to_unix_ns(flow_engine::message::engine_now_ns() as i64)
}

fn pose_topic(port: In) -> &'static str {
    match port {
        In::Vo => topics::VO_POSE.name,
        In::Fused => topics::POSE.name,
        _ => topics::TRUTH.name,
    }
}

fn fix_topic(port: In) -> &'static str {
    if port == In::FusedFix { topics::FUSED_FIX.name } else { topics::GPS.name }
}

/// `/flow/metrics`: the run as plots want it, rates over the last period.
#[derive(Debug, Serialize, JsonSchema)]
#[schemars(title = "flow.Metrics")]
struct Metrics {
    /// Per node.
    nodes: Vec<NodeRates>,
    /// Per edge.
    edges: Vec<EdgeRates>,
}

/// A node's rates.
#[derive(Debug, Serialize, JsonSchema)]
struct NodeRates {
    name: String,
    op: String,
    /// Messages in per second.
    in_hz: f64,
    /// Messages out per second.
    out_hz: f64,
    /// Share of the period spent in the operator, %.
    busy_pct: f64,
    /// Capture-to-sink latency of the newest message (sinks), ms.
    latency_ms: Option<f64>,
    /// Errors skipped so far.
    errors: u64,
}

/// An edge's load.
#[derive(Debug, Serialize, JsonSchema)]
struct EdgeRates {
    from: String,
    to: String,
    queued: usize,
    capacity: usize,
    /// Dropped so far.
    dropped: u64,
    /// Dropped per second.
    dropped_hz: f64,
}

impl Metrics {
    fn between(previous: Option<&(Instant, LiveSnapshot)>, (now, snapshot): (Instant, &LiveSnapshot)) -> Self {
        let seconds = previous.map_or(0.0, |(at, _)| now.duration_since(*at).as_secs_f64());
        let rate = |new: f64, old: Option<f64>| match old {
            Some(old) if seconds > 0.0 => (new - old).max(0.0) / seconds,
            _ => 0.0,
        };
        let old_node = |i: usize| previous.and_then(|(_, s)| s.nodes.get(i));
        let old_edge = |i: usize| previous.and_then(|(_, s)| s.edges.get(i));
        let nodes = snapshot
            .nodes
            .iter()
            .enumerate()
            .map(|(i, n)| NodeRates {
                name: n.name.clone(),
                op: n.op.clone(),
                in_hz: rate(n.messages_in as f64, old_node(i).map(|o| o.messages_in as f64)),
                out_hz: rate(n.messages_out as f64, old_node(i).map(|o| o.messages_out as f64)),
                busy_pct: rate(n.busy_ms, old_node(i).map(|o| o.busy_ms)) / 10.0,
                latency_ms: n.latency_ms,
                errors: n.errors,
            })
            .collect();
        let edges = snapshot
            .edges
            .iter()
            .enumerate()
            .map(|(i, e)| EdgeRates {
                from: e.from.clone(),
                to: e.to.clone(),
                queued: e.queued,
                capacity: e.capacity,
                dropped: e.dropped,
                dropped_hz: rate(e.dropped as f64, old_edge(i).map(|o| o.dropped as f64)),
            })
            .collect();
        Self { nodes, edges }
    }
}

fn metrics_schema() -> Schema {
    Schema::new("flow.Metrics", "jsonschema", flow_engine::types::json_schema_of::<Metrics>())
}
