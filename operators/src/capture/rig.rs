//! The capture rig: the threads between two [`Camera`]s (or one camera that
//! sees both views in each frame) and the graph, shared by `v4l2.stereo` and
//! `test.cameras`.
//!
//! Each camera has a capture thread that only dequeues frames and hands them
//! on with `try_send`: when decoding or the graph falls behind, frames are
//! dropped and counted there, and the camera is never stalled. A decode
//! thread per camera turns MJPEG/YUYV into images; the source pairs them by
//! capture time and sends the pairs under the edge's policy.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TrySendError, bounded};
use flow_engine::message::engine_now_ns;
use flow_engine::payload::{Image, StereoPair};
use flow_engine::{
    Clock, MessageKind, NodeError, Outputs, Payload, PortSpec, PortType, Ports, Source, SourceStatus, StopToken,
    Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::decode::decode;
use super::pairing::{Pair, Pairer, Side, Stamped};
use super::{Camera, CaptureError, RawFrame};
use crate::layout::Layout;

/// What happens to a pair whose cameras fired further apart than `max_skew_ms`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum OnSkew {
    /// Drop it (counted).
    #[default]
    Drop,
    /// Keep it, counted; its skew travels with the pair for the density filter or a recording.
    Flag,
}

/// How the rig paces, pairs and decodes.
#[derive(Debug, Clone)]
pub struct RigConfig {
    /// The cameras' frame rate.
    pub fps: f64,
    /// Pairs further apart than this are over the limit, ns.
    pub max_skew_ns: i64,
    /// What happens to them.
    pub on_skew: OnSkew,
    /// Decode to BGR instead of gray.
    pub color: bool,
    /// A camera silent this long has failed.
    pub timeout: Duration,
}

flow_engine::ports! {
    /// What a camera rig sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Pairs stamped with the left capture time, carrying their skew"),
        Status => PortSpec::new("status", PortType::of::<CameraStatus>(), "Once a second: rates, drops, skew"),
    }
}

/// The rig's outputs.
pub fn outputs() -> Vec<PortSpec> {
    Out::specs()
}

/// The rig's status, once a second and when capture stops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraStatus {
    /// `running` or `stopped`.
    pub event: String,
    /// The left camera's counts.
    pub left: CameraReport,
    /// The right camera's.
    pub right: CameraReport,
    /// Pairs sent.
    pub pairs: u64,
    /// Pairs further apart than `max_skew_ms`.
    pub over_skew_limit: u64,
    /// The pairs' skew since the last status, ms (none without pairs).
    pub skew_ms: Option<SkewSummary>,
}

/// One camera's counts since capture started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraReport {
    /// The device.
    pub device: String,
    /// Frames captured.
    pub frames: u64,
    /// Frames per second since capture started.
    pub fps: f64,
    /// Frames the driver dropped (sequence gaps).
    pub driver_dropped: u64,
    /// Frames dropped because decoding fell behind.
    pub capture_dropped: u64,
    /// Frames that did not decode.
    pub decode_errors: u64,
    /// Frames that found no partner.
    pub unpaired: u64,
}

/// Skews over a window, ms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SkewSummary {
    /// Mean.
    pub mean: f64,
    /// Largest magnitude.
    pub max_abs: f64,
}

impl MessageKind for CameraStatus {
    const NAME: &'static str = "camera.status";
    const SCHEMA: &'static str = "flow.CameraStatus";
    const TOPIC: &'static str = "/camera/status";
}

/// Frames a decode thread may have waiting; more are dropped at capture.
const DECODE_QUEUE: usize = 2;

/// Counters of one camera, written by its threads.
#[derive(Default)]
struct CameraCounts {
    frames: AtomicU64,
    driver_dropped: AtomicU64,
    capture_dropped: AtomicU64,
    decode_errors: AtomicU64,
}

/// What a capture thread hands its decode thread.
enum Captured {
    Frame(RawFrame),
    Failed(String),
    Ended,
}

/// What a decode thread hands the source.
enum Event {
    Frame(Side, Stamped<Image>),
    Failed(String),
    Ended(Side),
}

/// The source: two cameras' threads, and the pairing.
pub struct CaptureRig {
    cameras: Vec<Box<dyn Camera>>,
    /// Where the views are: one camera each, or both in each frame of one.
    layout: Layout,
    names: [String; 2],
    config: RigConfig,
    counts: Arc<[CameraCounts; 2]>,
    stop: Arc<AtomicBool>,
    events: Option<Receiver<Event>>,
    threads: Vec<JoinHandle<()>>,
    pairer: Pairer<Image>,
    ended: [bool; 2],
    last_stamp: i64,
    pairs: u64,
    over_limit: u64,
    window: Window,
    started: Instant,
}

/// Skews since the last status message.
struct Window {
    since: Instant,
    skews_ns: Vec<i64>,
}

impl Window {
    fn new() -> Self {
        Self { since: Instant::now(), skews_ns: Vec::new() }
    }
}

impl CaptureRig {
    /// A rig reading `left` and `right`.
    pub fn new(left: Box<dyn Camera>, right: Box<dyn Camera>, config: RigConfig) -> Self {
        let names = [left.name().to_string(), right.name().to_string()];
        Self::of(vec![left, right], Layout::Separate, names, config)
    }

    /// A rig reading one camera whose frames hold both views as `layout`
    /// says (hardware-synchronised modules): pairs carry skew 0.
    pub fn one_device(camera: Box<dyn Camera>, layout: Layout, config: RigConfig) -> Self {
        let names = [camera.name().to_string(), camera.name().to_string()];
        Self::of(vec![camera], layout, names, config)
    }

    fn of(cameras: Vec<Box<dyn Camera>>, layout: Layout, names: [String; 2], config: RigConfig) -> Self {
        let period_ns = (1e9 / config.fps) as i64;
        Self {
            names,
            cameras,
            layout,
            config,
            counts: Arc::default(),
            stop: Arc::default(),
            events: None,
            threads: Vec::new(),
            pairer: Pairer::new(period_ns, 8),
            ended: [false; 2],
            last_stamp: i64::MIN,
            pairs: 0,
            over_limit: 0,
            window: Window::new(),
            started: Instant::now(),
        }
    }

    fn send_pair(&mut self, pair: Pair<Image>, out: &mut Outputs) -> Result<(), NodeError> {
        let skew_ns = pair.skew_ns();
        self.window.skews_ns.push(skew_ns);
        if skew_ns.abs() > self.config.max_skew_ns {
            self.over_limit += 1;
            if self.config.on_skew == OnSkew::Drop {
                return Ok(());
            }
        }
        // Driver stamps of one camera do not go back; this guards the engine's ordering anyway.
        self.last_stamp = pair.left.stamp_ns.max(self.last_stamp);
        let stamp = Timestamp { nanos: self.last_stamp, clock: Clock::Host };
        let stereo =
            StereoPair { left: pair.left.item, right: pair.right.item, skew_ns: Some(skew_ns), geometry: None };
        self.pairs += 1;
        Ok(out.send_at(Out::Stereo, stamp, Payload::Stereo(Arc::new(stereo)))?)
    }

    /// The counts so far and the rates and skews since the last status.
    fn status(&self, event: &str) -> CameraStatus {
        let running_s = self.started.elapsed().as_secs_f64().max(1e-3);
        let unpaired = self.pairer.unpaired();
        let camera = |side: Side| {
            // One device counts for both views.
            let counts = &self.counts[if self.cameras_are_one() { 0 } else { side.index() }];
            let frames = counts.frames.load(Ordering::Relaxed);
            CameraReport {
                device: self.names[side.index()].clone(),
                frames,
                fps: frames as f64 / running_s,
                driver_dropped: counts.driver_dropped.load(Ordering::Relaxed),
                capture_dropped: counts.capture_dropped.load(Ordering::Relaxed),
                decode_errors: counts.decode_errors.load(Ordering::Relaxed),
                unpaired: unpaired[side.index()],
            }
        };
        let skews = &self.window.skews_ns;
        let skew = (!skews.is_empty()).then(|| SkewSummary {
            mean: skews.iter().sum::<i64>() as f64 / skews.len() as f64 / 1e6,
            max_abs: skews.iter().map(|s| s.abs()).max().unwrap_or(0) as f64 / 1e6,
        });
        CameraStatus {
            event: event.into(),
            left: camera(Side::Left),
            right: camera(Side::Right),
            pairs: self.pairs,
            over_skew_limit: self.over_limit,
            skew_ms: skew,
        }
    }

    fn cameras_are_one(&self) -> bool {
        self.layout != Layout::Separate
    }

    fn send_status(&mut self, out: &mut Outputs, event: &str) -> Result<(), NodeError> {
        let status = self.status(event);
        self.window = Window::new();
        let stamp = Timestamp { nanos: self.last_stamp.max(engine_now_ns() as i64), clock: Clock::Host };
        self.last_stamp = stamp.nanos;
        Ok(out.send_at(Out::Status, stamp, Payload::typed(status))?)
    }

    fn handle(&mut self, event: Event, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        match event {
            Event::Frame(side, frame) => {
                for pair in self.pairer.push(side, frame) {
                    self.send_pair(pair, out)?;
                }
            }
            Event::Failed(message) => {
                self.send_status(out, "failed")?;
                return Err(format!(
                    "{message}; the {} pairs before it were delivered (a recording of them stays valid)",
                    self.pairs
                )
                .into());
            }
            Event::Ended(side) => {
                self.ended[side.index()] = true;
                if self.ended == [true; 2] {
                    self.send_status(out, "end")?;
                    return Ok(SourceStatus::End);
                }
            }
        }
        Ok(SourceStatus::Continue)
    }
}

/// Starts a named thread; a refusal (the system's thread limit) is an error, not a panic.
fn spawn(name: String, work: impl FnOnce() + Send + 'static) -> Result<JoinHandle<()>, NodeError> {
    std::thread::Builder::new()
        .name(name.clone())
        .spawn(work)
        .map_err(|e| format!("cannot start thread {name}: {e}").into())
}

impl Source for CaptureRig {
    fn start(&mut self, _stop: &StopToken) -> Result<(), NodeError> {
        let (events, receiver) = bounded(2 * DECODE_QUEUE);
        for (camera, side) in self.cameras.drain(..).zip([Side::Left, Side::Right]) {
            let (frames, decoder_input) = bounded::<Captured>(DECODE_QUEUE);
            let (counts, stop, timeout) = (self.counts.clone(), self.stop.clone(), self.config.timeout);
            let capture = move || capture_thread(camera, side, &counts, &stop, timeout, frames);
            self.threads.push(spawn(format!("flow:capture:{side:?}"), capture)?);
            let (counts, events, color, layout) = (self.counts.clone(), events.clone(), self.config.color, self.layout);
            let decode = move || decode_thread(side, &counts, color, layout, decoder_input, events);
            self.threads.push(spawn(format!("flow:decode:{side:?}"), decode)?);
        }
        self.events = Some(receiver);
        (self.window, self.started) = (Window::new(), Instant::now());
        Ok(())
    }

    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let received = self.events.as_ref().expect("started").recv_timeout(Duration::from_millis(100));
        let status = match received {
            Ok(event) => self.handle(event, out)?,
            Err(RecvTimeoutError::Timeout) => SourceStatus::Continue,
            Err(RecvTimeoutError::Disconnected) => return Err("the capture threads ended without a word".into()),
        };
        if status == SourceStatus::Continue && self.window.since.elapsed() >= Duration::from_secs(1) {
            self.send_status(out, "running")?;
        }
        Ok(status)
    }

    fn stop(&mut self) -> Result<(), NodeError> {
        self.stop.store(true, Ordering::Relaxed);
        // Decode threads blocked on a full event queue give up once it is gone.
        self.events = None;
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        tracing::info!(status = ?self.status("stopped"), "capture stopped");
        Ok(())
    }
}

/// One camera's capture thread. A driver binding that panics (some do on a
/// vanished device) ends this camera with an error, not the process.
fn capture_thread(
    camera: Box<dyn Camera>,
    side: Side,
    counts: &[CameraCounts; 2],
    stop: &AtomicBool,
    timeout: Duration,
    frames: Sender<Captured>,
) {
    let name = camera.name().to_string();
    let counts = &counts[side.index()];
    let ending = catch_unwind(AssertUnwindSafe(|| capture_loop(camera, counts, stop, timeout, &frames)))
        .unwrap_or_else(|_| Some(Captured::Failed(format!("camera `{name}`: its driver panicked (unplugged?)"))));
    if let Some(ending) = ending {
        // The end must arrive, after the frames already handed on.
        let _ = frames.send_timeout(ending, Duration::from_secs(1));
    }
}

/// Reads frames as fast as the camera gives them and hands them on without
/// waiting: a full decode queue drops the frame (counted). Returns how the
/// stream ended, or `None` when nobody listens any more.
fn capture_loop(
    mut camera: Box<dyn Camera>,
    counts: &CameraCounts,
    stop: &AtomicBool,
    timeout: Duration,
    frames: &Sender<Captured>,
) -> Option<Captured> {
    let mut last_frame = Instant::now();
    let mut last_sequence: Option<u64> = None;
    while !stop.load(Ordering::Relaxed) {
        let frame = match camera.next_frame() {
            Ok(frame) => frame,
            Err(CaptureError::Timeout(_)) if last_frame.elapsed() < timeout => continue,
            Err(CaptureError::Timeout(_)) => {
                return Some(Captured::Failed(format!(
                    "camera `{}` sent no frame for {:.1} s (unplugged, or held by another program?)",
                    camera.name(),
                    timeout.as_secs_f64()
                )));
            }
            Err(CaptureError::Gone(reason)) => {
                return Some(Captured::Failed(format!("camera `{}` is gone: {reason}", camera.name())));
            }
            Err(CaptureError::Ended) => return Some(Captured::Ended),
        };
        last_frame = Instant::now();
        counts.frames.fetch_add(1, Ordering::Relaxed);
        if let Some(previous) = last_sequence {
            counts.driver_dropped.fetch_add(frame.sequence.saturating_sub(previous + 1), Ordering::Relaxed);
        }
        last_sequence = Some(frame.sequence);
        match frames.try_send(Captured::Frame(frame)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                counts.capture_dropped.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => return None,
        }
    }
    Some(Captured::Ended)
}

/// Decodes one camera's frames and hands them to the source (both views of
/// each frame, cut as `layout` says, for a one-device camera).
fn decode_thread(
    side: Side,
    counts: &[CameraCounts; 2],
    color: bool,
    layout: Layout,
    input: Receiver<Captured>,
    events: Sender<Event>,
) {
    let counts = &counts[side.index()];
    let decode_error = |error: &dyn std::fmt::Display| {
        if counts.decode_errors.fetch_add(1, Ordering::Relaxed) < 5 {
            tracing::warn!(camera = side.name(), %error, "a frame did not decode");
        }
    };
    for captured in input {
        let out: Vec<Event> = match captured {
            Captured::Frame(frame) => {
                let image = match decode(&frame, color) {
                    Ok(image) => image,
                    Err(error) => {
                        decode_error(&error);
                        continue;
                    }
                };
                let stamped = |item| Stamped { stamp_ns: frame.stamp_ns, item };
                match layout.split(&image) {
                    Ok(None) => vec![Event::Frame(side, stamped(image))],
                    Ok(Some((left, right))) => {
                        vec![Event::Frame(Side::Left, stamped(left)), Event::Frame(Side::Right, stamped(right))]
                    }
                    Err(error) => {
                        decode_error(&error);
                        continue;
                    }
                }
            }
            Captured::Failed(message) => vec![Event::Failed(message)],
            Captured::Ended if layout != Layout::Separate => vec![Event::Ended(Side::Left), Event::Ended(Side::Right)],
            Captured::Ended => vec![Event::Ended(side)],
        };
        for event in out {
            if events.send(event).is_err() {
                return;
            }
        }
    }
}
