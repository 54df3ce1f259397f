//! `v4l2.stereo`: two V4L2 cameras (the `v4l` crate) as a stereo source, and
//! the device listing behind `flow devices`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use flow_engine::message::engine_now_ns;
use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, Problems};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use v4l::buffer::Type;
use v4l::capability::Flags as Capabilities;
use v4l::control::{Control, Value};
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::video::capture::Parameters;
use v4l::{Device, Format, FourCC};

use super::rig::{CaptureRig, OnSkew, RigConfig};
use super::{Camera, CaptureError, FrameFormat, RawFrame};
use crate::layout::Layout;

/// Two USB cameras as a stereo rig, synchronised in software: each camera
/// has its own capture thread, frames are paired by the driver's capture
/// timestamps (CLOCK_MONOTONIC) and every pair carries its measured skew.
/// MJPEG is decoded off the capture threads; capture never waits on the
/// graph (a slow consumer costs counted drops). Unplugging a camera ends
/// the run with an error naming it; what was recorded stays valid.
/// A hardware-synchronised stereo module that delivers both views in one
/// frame is one `device` with a `layout`: its pairs carry skew 0.
/// `flow devices` lists the cameras, their formats and controls.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct V4l2Stereo {
    /// The left camera: a path (`/dev/video0`) or a `/dev/v4l/by-id` name (stable across reboots).
    #[serde(default)]
    pub left: String,
    /// The right camera, likewise.
    #[serde(default)]
    pub right: String,
    /// A one-device stereo camera (instead of `left` and `right`), named likewise.
    #[serde(default)]
    pub device: String,
    /// How a one-device camera's frames hold the views: `side-by-side` (e.g. 2560x720 for two 1280x720 views) or `top-bottom`.
    #[serde(default)]
    pub layout: Layout,
    /// Pixel format asked of both cameras.
    #[serde(default)]
    pub format: FrameFormat,
    /// Frame width asked of the camera (of a one-device camera, both views together), px.
    #[serde(default = "default_width")]
    #[schemars(range(min = 16, max = 8192))]
    pub width: u32,
    /// Frame height, px.
    #[serde(default = "default_height")]
    #[schemars(range(min = 16, max = 8192))]
    pub height: u32,
    /// Frames per second asked of both cameras.
    #[serde(default = "default_fps")]
    #[schemars(range(min = 1, max = 240))]
    pub fps: u32,
    /// Manual exposure for both cameras, ms (the same on both keeps their images alike); 0: the camera's automatic exposure.
    #[serde(default)]
    #[schemars(range(min = 0.0, max = 10000.0))]
    pub exposure_ms: f64,
    /// Switch autofocus on or off; unset: leave it as it is.
    #[serde(default)]
    pub focus_auto: Option<bool>,
    /// Fixed focus position (the camera's units, see `flow devices`); implies autofocus off.
    #[serde(default)]
    pub focus_absolute: Option<i64>,
    /// Any other control by its `flow devices` name, e.g. `{ white_balance_automatic = 0, gain = 10 }`.
    #[serde(default)]
    pub controls: BTreeMap<String, i64>,
    /// Decode to BGR instead of gray.
    #[serde(default)]
    pub color: bool,
    /// Pairs whose cameras fired further apart are over the limit, ms (11: a third of a frame at 30 fps).
    #[serde(default = "default_max_skew_ms")]
    #[schemars(range(min = 0.0))]
    pub max_skew_ms: f64,
    /// What happens to pairs over the limit.
    #[serde(default)]
    pub on_skew: OnSkew,
    /// Driver buffers per camera.
    #[serde(default = "default_buffers")]
    #[schemars(range(min = 2, max = 32))]
    pub buffers: u32,
    /// A camera silent this long has failed, s.
    #[serde(default = "default_timeout_s")]
    #[schemars(range(min = 0.2, max = 60.0))]
    pub timeout_s: f64,
}

fn default_width() -> u32 {
    1280
}

fn default_height() -> u32 {
    720
}

fn default_fps() -> u32 {
    30
}

fn default_max_skew_ms() -> f64 {
    11.0
}

fn default_buffers() -> u32 {
    4
}

fn default_timeout_s() -> f64 {
    3.0
}

impl BuiltinOperator for V4l2Stereo {
    const NAME: &'static str = "v4l2.stereo";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        super::rig::outputs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        problems.require(self.focus_auto != Some(true) || self.focus_absolute.is_none(), || {
            BuildError::param("focus_absolute", "a fixed focus needs `focus_auto = false` (or unset)")
        });
        if self.layout == Layout::Separate {
            problems.require(self.device.is_empty(), || {
                BuildError::param(
                    "device",
                    "one device holds both views only with a `layout` (side-by-side or top-bottom)",
                )
            });
            for (param, name) in [("left", &self.left), ("right", &self.right)] {
                problems.require(!name.is_empty(), || {
                    BuildError::param(
                        param,
                        format!("give the {param} camera (or `device` and `layout` for a one-device stereo camera)"),
                    )
                });
            }
            problems.require(self.left.is_empty() || self.left != self.right, || {
                BuildError::param("right", format!("both cameras are `{}`", self.left))
            });
        } else {
            problems.require(!self.device.is_empty(), || {
                BuildError::param("device", "a `layout` needs the one `device` whose frames hold both views")
            });
            problems.require(self.left.is_empty() && self.right.is_empty(), || {
                BuildError::param("left", "a one-device camera is named by `device`: drop `left` and `right`")
            });
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let config = RigConfig {
            fps: self.fps as f64,
            max_skew_ns: (self.max_skew_ms * 1e6) as i64,
            on_skew: self.on_skew,
            color: self.color,
            timeout: Duration::from_secs_f64(self.timeout_s),
        };
        if self.layout != Layout::Separate {
            let camera = V4l2Camera::open(&self.device, &self).map_err(|e| BuildError::param("device", e))?;
            return Ok(NodeImpl::Source(Box::new(CaptureRig::one_device(Box::new(camera), self.layout, config))));
        }
        let left = V4l2Camera::open(&self.left, &self).map_err(|e| BuildError::param("left", e))?;
        let right = V4l2Camera::open(&self.right, &self).map_err(|e| BuildError::param("right", e))?;
        Ok(NodeImpl::Source(Box::new(CaptureRig::new(Box::new(left), Box::new(right), config))))
    }
}

/// V4L2 control ids (linux/v4l2-controls.h, camera class): a stable kernel ABI.
mod cid {
    /// Exposure mode, a menu: 1 is manual.
    pub const EXPOSURE_AUTO: u32 = 0x009a_0901;
    /// Exposure time in 100 µs units.
    pub const EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
    /// Focus position.
    pub const FOCUS_ABSOLUTE: u32 = 0x009a_090a;
    /// Continuous autofocus on/off.
    pub const FOCUS_AUTO: u32 = 0x009a_090c;
    /// The manual value of EXPOSURE_AUTO.
    pub const EXPOSURE_MANUAL: i64 = 1;
}

/// Where a camera name points: a path as it is, else a `/dev/v4l/by-id` or `/dev` entry.
fn resolve(name: &str) -> Result<PathBuf, String> {
    if name.contains('/') {
        return Ok(PathBuf::from(name));
    }
    let candidates = [Path::new("/dev/v4l/by-id").join(name), Path::new("/dev").join(name)];
    candidates.iter().find(|p| p.exists()).cloned().ok_or_else(|| {
        format!("no camera `{name}` in /dev/v4l/by-id or /dev (`flow devices` lists the cameras and their names)")
    })
}

/// The monotonic clock's reading minus the engine clock's, ns: both count
/// CLOCK_MONOTONIC, from different origins.
fn monotonic_minus_engine_ns() -> i64 {
    let mut now = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    now.tv_sec * 1_000_000_000 + now.tv_nsec - engine_now_ns() as i64
}

/// A V4L2 capture device streaming through mmap'd driver buffers.
struct V4l2Camera {
    name: String,
    stream: Stream<'static>,
    format: FrameFormat,
    size: (u32, u32),
    stride: usize,
    clock_offset_ns: i64,
    warned_clock: bool,
}

impl V4l2Camera {
    /// Opens `name` and sets it up as `config` asks; every error says what to try.
    fn open(name: &str, config: &V4l2Stereo) -> Result<Self, String> {
        let path = resolve(name)?;
        let shown = path.display();
        let device = Device::with_path(&path).map_err(|e| {
            format!("cannot open camera {shown}: {e} (is it plugged in, and are you in the `video` group?)")
        })?;
        let caps = device.query_caps().map_err(|e| format!("{shown}: cannot query it: {e}"))?;
        if !caps.capabilities.contains(Capabilities::VIDEO_CAPTURE) {
            return Err(format!(
                "{shown} ({}) does not capture video; USB cameras also make a metadata node, use the other one",
                caps.card
            ));
        }
        let asked = Format::new(config.width, config.height, FourCC::new(&config.format.fourcc()));
        let got = device.set_format(&asked).map_err(|e| format!("{shown}: cannot set the format: {e}"))?;
        if (got.width, got.height, got.fourcc) != (asked.width, asked.height, asked.fourcc) {
            return Err(format!(
                "{shown} gives {}x{} {} when asked for {}x{} {} (`flow devices` lists what it supports)",
                got.width, got.height, got.fourcc, asked.width, asked.height, asked.fourcc
            ));
        }
        let params = device
            .set_params(&Parameters::with_fps(config.fps))
            .map_err(|e| format!("{shown}: cannot set {} fps: {e}", config.fps))?;
        let fps = params.interval.denominator as f64 / params.interval.numerator.max(1) as f64;
        if (fps - config.fps as f64).abs() > 0.01 * config.fps as f64 {
            tracing::warn!(camera = %shown, fps, asked = config.fps, "the camera runs at another frame rate");
        }
        set_controls(&device, config).map_err(|e| format!("{shown}: {e}"))?;
        let mut stream = Stream::with_buffers(&device, Type::VideoCapture, config.buffers)
            .map_err(|e| format!("{shown}: cannot map its buffers: {e}"))?;
        // Short waits, so the capture thread sees a stop request promptly.
        stream.set_timeout(Duration::from_millis(100));
        Ok(Self {
            name: name.to_string(),
            stream,
            format: config.format,
            size: (got.width, got.height),
            stride: got.stride as usize,
            clock_offset_ns: monotonic_minus_engine_ns(),
            warned_clock: false,
        })
    }
}

/// Applies exposure, focus and the named controls.
fn set_controls(device: &Device, config: &V4l2Stereo) -> Result<(), String> {
    let set = |id: u32, value: i64, what: &str| {
        device
            .set_control(Control { id, value: Value::Integer(value) })
            .map_err(|e| format!("cannot set {what} to {value}: {e} (`flow devices` shows its controls)"))
    };
    if config.exposure_ms > 0.0 {
        set(cid::EXPOSURE_AUTO, cid::EXPOSURE_MANUAL, "manual exposure")?;
        set(cid::EXPOSURE_ABSOLUTE, (config.exposure_ms * 10.0).round() as i64, "the exposure (100 µs units)")?;
    }
    let focus_auto = config.focus_auto.or(config.focus_absolute.map(|_| false));
    if let Some(on) = focus_auto {
        set(cid::FOCUS_AUTO, on as i64, "autofocus")?;
    }
    if let Some(position) = config.focus_absolute {
        set(cid::FOCUS_ABSOLUTE, position, "the focus")?;
    }
    if !config.controls.is_empty() {
        let known: BTreeMap<String, u32> =
            device.query_controls().unwrap_or_default().into_iter().map(|c| (control_name(&c.name), c.id)).collect();
        for (name, value) in &config.controls {
            let id = known.get(name).ok_or_else(|| {
                let names: Vec<&str> = known.keys().map(String::as_str).collect();
                format!("no control `{name}`; it has {}", names.join(", "))
            })?;
            set(*id, *value, name)?;
        }
    }
    Ok(())
}

/// A control's name as `flow devices` prints it: "Exposure, Auto" → `exposure_auto`.
pub fn control_name(label: &str) -> String {
    let mut name = String::new();
    for word in label.split(|c: char| !c.is_ascii_alphanumeric()).filter(|w| !w.is_empty()) {
        if !name.is_empty() {
            name.push('_');
        }
        name.push_str(&word.to_ascii_lowercase());
    }
    name
}

impl Camera for V4l2Camera {
    fn name(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self) -> Result<RawFrame, CaptureError> {
        let (buffer, meta) = match CaptureStream::next(&mut self.stream) {
            Ok(next) => next,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                return Err(CaptureError::Timeout(Duration::from_millis(100)));
            }
            Err(e) => return Err(CaptureError::Gone(e.to_string())),
        };
        // The driver's capture time where it gives one on the monotonic clock; else the read's.
        let monotonic = meta.flags.bits() & 0xe000 == 0x2000;
        let stamp_ns = if monotonic {
            meta.timestamp.sec * 1_000_000_000 + meta.timestamp.usec * 1000 - self.clock_offset_ns
        } else {
            if !std::mem::replace(&mut self.warned_clock, true) {
                tracing::warn!(camera = %self.name, "the driver gives no monotonic capture time: pairing by arrival");
            }
            engine_now_ns() as i64
        };
        let used = (meta.bytesused as usize).min(buffer.len());
        Ok(RawFrame {
            stamp_ns,
            sequence: meta.sequence as u64,
            width: self.size.0,
            height: self.size.1,
            stride: self.stride,
            format: self.format,
            data: buffer[..used].to_vec(),
        })
    }
}

/// What `flow devices` prints: every V4L2 device with its formats, sizes,
/// frame rates and controls, or how to get one listed.
pub fn describe_devices() -> String {
    let mut nodes = v4l::context::enum_devices();
    nodes.sort_by_key(|n| n.index());
    if nodes.is_empty() {
        return "No V4L2 devices (/dev/video*). Plug the cameras in; if they are, check that you are in the \
                `video` group (`groups`) and that the uvcvideo driver is loaded (`lsmod | grep uvc`).\n"
            .into();
    }
    let by_id = stable_names();
    let mut out = String::new();
    for node in nodes {
        let path = node.path().to_path_buf();
        let names = by_id.get(&path).map(|n| format!("  (by-id: {})", n.join(", "))).unwrap_or_default();
        let _ = writeln!(out, "{}{names}", path.display());
        match Device::with_path(&path) {
            Ok(device) => describe(&device, &mut out),
            Err(e) => {
                let _ = writeln!(out, "  cannot open it: {e}");
            }
        }
        out.push('\n');
    }
    out.push_str("Name cameras in a graph by their by-id name: /dev/videoN numbers change when they are replugged.\n");
    out
}

/// `/dev/v4l/by-id` entries by the device they point to.
fn stable_names() -> BTreeMap<PathBuf, Vec<String>> {
    let mut names: BTreeMap<PathBuf, Vec<String>> = BTreeMap::new();
    for entry in std::fs::read_dir("/dev/v4l/by-id").into_iter().flatten().flatten() {
        if let Ok(target) = std::fs::canonicalize(entry.path()) {
            names.entry(target).or_default().push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    names
}

fn describe(device: &Device, out: &mut String) {
    let Ok(caps) = device.query_caps() else { return };
    let _ = writeln!(out, "  {}  (driver {}, {})", caps.card, caps.driver, caps.bus);
    if !caps.capabilities.contains(Capabilities::VIDEO_CAPTURE) {
        let _ = writeln!(out, "  not a capture node (USB cameras also make a metadata node)");
        return;
    }
    for format in device.enum_formats().unwrap_or_default() {
        let _ = writeln!(out, "  {} ({})", format.fourcc, format.description);
        for size in device.enum_framesizes(format.fourcc).unwrap_or_default() {
            let sizes: Vec<(u32, u32)> = match size.size {
                FrameSizeEnum::Discrete(d) => vec![(d.width, d.height)],
                FrameSizeEnum::Stepwise(s) => vec![(s.min_width, s.min_height), (s.max_width, s.max_height)],
            };
            for (width, height) in sizes {
                let rates: Vec<String> = device
                    .enum_frameintervals(format.fourcc, width, height)
                    .unwrap_or_default()
                    .into_iter()
                    .map(|i| i.to_string())
                    .collect();
                let _ = writeln!(out, "    {width}x{height}  {}", rates.join(", "));
            }
        }
    }
    // The crate panics on control types it does not know; a listing must not.
    let controls = std::panic::catch_unwind(|| device.query_controls()).ok().and_then(Result::ok).unwrap_or_default();
    if !controls.is_empty() {
        let _ = writeln!(out, "  controls (set with `controls = {{ name = value }}`):");
    }
    for control in controls {
        let now = match device.control(control.id).map(|c| c.value) {
            Ok(Value::Integer(v)) => v.to_string(),
            Ok(Value::Boolean(b)) => (b as i64).to_string(),
            _ => "-".into(),
        };
        let _ = writeln!(
            out,
            "    {:<36} {:>8}..{:<8} default {:<6} now {now}",
            control_name(&control.name),
            control.minimum,
            control.maximum,
            control.default
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_are_the_labels_in_snake_case() {
        assert_eq!(control_name("Exposure, Auto"), "exposure_auto");
        assert_eq!(control_name("Focus (absolute)"), "focus_absolute");
        assert_eq!(control_name("White Balance Temperature, Auto"), "white_balance_temperature_auto");
    }

    #[test]
    fn a_missing_camera_is_an_error_that_points_at_flow_devices() {
        let error = resolve("usb-no-such-camera-video-index0").unwrap_err();
        assert!(error.contains("flow devices"), "{error}");
        let config: V4l2Stereo = toml::from_str("left = \"/dev/no-such-video\"\nright = \"/dev/video99\"").unwrap();
        let error = V4l2Camera::open(&config.left, &config).err().unwrap();
        assert!(error.contains("/dev/no-such-video") && error.contains("video"), "{error}");
    }
}
