//! # flow-plugin-abi
//!
//! The C ABI between flow and plugin libraries: `#[repr(C)]` types, mirrored
//! one for one by `include/flow_plugin.h` for C and C++ authors. A plugin
//! exports two symbols:
//!
//! - `uint32_t flow_plugin_abi_version(void)`, returning [`ABI_VERSION`];
//!   the host refuses a library whose version differs and calls nothing else;
//! - `const FlowPluginDecl *flow_plugin_declare(void)`, describing its
//!   operators; the declaration must live as long as the library.
//!
//! Ownership: everything the host passes in (messages, parameter values) is
//! borrowed for the duration of the call. Everything a plugin emits is copied
//! or adopted by the host before `emit` returns: pixel data that points into
//! an input message, or into a buffer from [`FlowEmitter::alloc`], is shared
//! without a copy; any other pointer is copied. Plugin state is created by
//! `create` and released by exactly one `destroy`.

#![warn(missing_docs)]

use std::ffi::{c_char, c_void};

/// The ABI version this crate describes; bump on any incompatible change.
pub const ABI_VERSION: u32 = 2;

/// Name of the exported version symbol.
pub const VERSION_SYMBOL: &[u8] = b"flow_plugin_abi_version\0";
/// Name of the exported declaration symbol.
pub const DECLARE_SYMBOL: &[u8] = b"flow_plugin_declare\0";

/// Port types; the numbers are the ABI and never change (a test holds them).
pub mod port_type {
    /// A stereo pair.
    pub const STEREO: u32 = 0;
    /// An image.
    pub const IMAGE: u32 = 1;
    /// A disparity map.
    pub const DISPARITY: u32 = 2;
    /// A pose.
    pub const POSE: u32 = 3;
    /// An orientation.
    pub const ORIENTATION: u32 = 4;
    /// An acceleration.
    pub const ACCELERATION: u32 = 5;
    /// A GPS fix.
    pub const GPS: u32 = 6;
    /// A point cloud.
    pub const POINTCLOUD: u32 = 7;
    /// Reserved: ABI v1's frame verdicts. Verdicts are a declared type since
    /// v2 (`TYPED`, type name `verdict`); the host refuses this code.
    pub const VERDICT: u32 = 8;
    /// Bytes with a schema name.
    pub const BYTES: u32 = 9;
    /// A number.
    pub const SCALAR: u32 = 10;
    /// Any type (inputs only, or outputs with `same_as`).
    pub const ANY: u32 = 11;
    /// A declared type (flow's own or a plugin's), named by the port's or
    /// the payload's `type_name`; its data are bytes in the type's encoding.
    pub const TYPED: u32 = 12;
}

/// Pixel formats; the numbers are the ABI and never change (a test holds them).
pub mod pixel_format {
    /// 8-bit gray.
    pub const GRAY8: u32 = 0;
    /// 16-bit gray.
    pub const GRAY16: u32 = 1;
    /// 8-bit RGB.
    pub const RGB8: u32 = 2;
    /// 8-bit BGR.
    pub const BGR8: u32 = 3;
    /// 8-bit RGB and alpha.
    pub const RGBA8: u32 = 4;
    /// 8-bit BGR and alpha.
    pub const BGRA8: u32 = 5;
    /// YUV 4:2:2, Y0 U Y1 V.
    pub const YUYV: u32 = 6;
    /// YUV 4:2:2, U Y0 V Y1.
    pub const UYVY: u32 = 7;
    /// 8-bit Bayer, even rows red, green.
    pub const BAYER_RGGB8: u32 = 8;
    /// 8-bit Bayer, even rows blue, green.
    pub const BAYER_BGGR8: u32 = 9;
    /// 8-bit Bayer, even rows green, blue.
    pub const BAYER_GBRG8: u32 = 10;
    /// 8-bit Bayer, even rows green, red.
    pub const BAYER_GRBG8: u32 = 11;

    /// Bytes per pixel of a format (YUV 4:2:2 shares its chroma between
    /// two pixels); `None` for a code this ABI does not define.
    pub const fn bytes_per_pixel(code: u32) -> Option<usize> {
        match code {
            GRAY8 | BAYER_RGGB8 | BAYER_BGGR8 | BAYER_GBRG8 | BAYER_GRBG8 => Some(1),
            GRAY16 | YUYV | UYVY => Some(2),
            RGB8 | BGR8 => Some(3),
            RGBA8 | BGRA8 => Some(4),
            _ => None,
        }
    }
}

/// Operator kinds.
pub mod kind {
    /// Inputs and outputs.
    pub const TRANSFORM: u32 = 1;
    /// Inputs only.
    pub const SINK: u32 = 2;
}

/// Parameter types.
pub mod param_type {
    /// `true`/`false`.
    pub const BOOL: u32 = 0;
    /// A 64-bit integer.
    pub const INTEGER: u32 = 1;
    /// A double.
    pub const NUMBER: u32 = 2;
    /// A UTF-8 string.
    pub const STRING: u32 = 3;
}

/// Clocks of a timestamp.
pub mod clock {
    /// Host monotonic.
    pub const HOST: u32 = 0;
    /// Unix time.
    pub const UNIX: u32 = 1;
    /// A dataset's own time.
    pub const DATASET: u32 = 2;
    /// A device's clock; the device index is added: `DEVICE + n`.
    pub const DEVICE: u32 = 16;
}

/// Status codes returned by plugin calls.
pub mod status {
    /// Success.
    pub const OK: i32 = 0;
    /// Failure; the plugin wrote a message into the [`super::FlowError`].
    pub const ERROR: i32 = 1;
}

/// Room for an error message, written by the plugin (NUL-terminated UTF-8).
#[repr(C)]
pub struct FlowError {
    /// The message.
    pub message: [c_char; 512],
}

/// A port of an operator.
#[repr(C)]
pub struct FlowPortDecl {
    /// Name (NUL-terminated).
    pub name: *const c_char,
    /// A [`port_type`].
    pub port_type: u32,
    /// Inputs: 1 if the graph must feed it.
    pub required: u32,
    /// Outputs of type `ANY`: the input whose type this output carries, or null.
    pub same_as: *const c_char,
    /// What it is for.
    pub doc: *const c_char,
    /// `TYPED` ports: the type's name (declared by this plugin or by flow); else null.
    pub type_name: *const c_char,
}

/// A message type a plugin declares, so its messages can cross between
/// plugins and be recorded. A name is one type: flow refuses a second
/// declaration of a name with a different schema.
#[repr(C)]
pub struct FlowTypeDecl {
    /// The type's name, as ports name it (NUL-terminated).
    pub name: *const c_char,
    /// The schema's name in recordings, e.g. `example.Brightness`.
    pub schema_name: *const c_char,
    /// How the schema is written (MCAP's names: `jsonschema`, `protobuf`, ...).
    pub schema_encoding: *const c_char,
    /// The schema, `schema_len` bytes.
    pub schema: *const u8,
    /// Its length.
    pub schema_len: u64,
    /// How each message is encoded (MCAP's names: `json`, `protobuf`, ...).
    pub message_encoding: *const c_char,
    /// The MCAP topic `mcap.record` writes it to.
    pub topic: *const c_char,
}

/// A parameter of an operator.
#[repr(C)]
pub struct FlowParamDecl {
    /// Name (NUL-terminated).
    pub name: *const c_char,
    /// A [`param_type`].
    pub param_type: u32,
    /// 1 if the graph must give it; otherwise `default_value` applies.
    pub required: u32,
    /// The default, for optional parameters.
    pub default_value: FlowParamValue,
    /// 1 if `minimum` applies (numbers).
    pub has_minimum: u32,
    /// 1 if `maximum` applies (numbers).
    pub has_maximum: u32,
    /// Smallest allowed value.
    pub minimum: f64,
    /// Largest allowed value.
    pub maximum: f64,
    /// What it does.
    pub doc: *const c_char,
}

/// A parameter's value; which field holds it follows the declared type.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowParamValue {
    /// `BOOL`: 0 or 1.
    pub boolean: u32,
    /// `INTEGER`.
    pub integer: i64,
    /// `NUMBER`.
    pub number: f64,
    /// `STRING` (NUL-terminated), or null.
    pub string: *const c_char,
}

/// One named value passed to `create`.
#[repr(C)]
pub struct FlowParam {
    /// The parameter's name.
    pub name: *const c_char,
    /// Its value (defaults filled in by the host).
    pub value: FlowParamValue,
}

/// Header flags.
pub mod header_flags {
    /// On an emitted message: use `stamp_ns` and `clock` as given. Without
    /// it (a zeroed header), the message is stamped like the input being processed.
    pub const EXPLICIT_STAMP: u32 = 1;
}

/// The envelope of a message.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowHeader {
    /// Capture time, ns.
    pub stamp_ns: i64,
    /// A [`clock`].
    pub clock: u32,
    /// [`header_flags`].
    pub flags: u32,
    /// Per-stream sequence number (set by the host on emitted messages).
    pub seq: u64,
}

/// A borrowed image.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: u64,
    /// A [`pixel_format`].
    pub format: u32,
    /// Padding, zero.
    pub reserved: u32,
    /// First byte.
    pub data: *const u8,
    /// Bytes available from `data`.
    pub len: u64,
}

/// A stereo pair.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowStereo {
    /// Left image.
    pub left: FlowImage,
    /// Right image.
    pub right: FlowImage,
    /// 1 if `skew_ns` is known.
    pub has_skew: u32,
    /// 1 if `geometry` is set (rectified pairs).
    pub has_geometry: u32,
    /// Right capture time minus left, ns.
    pub skew_ns: i64,
    /// What depth from disparity needs.
    pub geometry: FlowStereoGeometry,
}

/// The geometry of a rectified pair.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowStereoGeometry {
    /// Focal length, px.
    pub focal_px: f64,
    /// Principal point column, px.
    pub cu: f64,
    /// Principal point row, px.
    pub cv: f64,
    /// Baseline, m.
    pub baseline_m: f64,
}

/// A disparity map.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowDisparity {
    /// The 16-bit fixed-point map.
    pub map: FlowImage,
    /// Percent of matched pixels.
    pub density: f32,
    /// 1 if `left` is set.
    pub has_left: u32,
    /// The left rectified image.
    pub left: FlowImage,
}

/// A pose: translation and unit quaternion (w, x, y, z).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowPose {
    /// Translation, m.
    pub translation: [f64; 3],
    /// Rotation quaternion w, x, y, z.
    pub rotation: [f64; 4],
    /// Reference frame name (NUL-terminated).
    pub frame: *const c_char,
}

/// An orientation: unit quaternion (w, x, y, z).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowOrientation {
    /// Rotation quaternion w, x, y, z.
    pub rotation: [f64; 4],
    /// 1 if `accuracy_rad` is known.
    pub has_accuracy: u32,
    /// Padding, zero.
    pub reserved: u32,
    /// Heading accuracy, rad.
    pub accuracy_rad: f64,
}

/// A GPS fix; NaN marks unknown optional fields.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowGps {
    /// Latitude, degrees.
    pub latitude_deg: f64,
    /// Longitude, degrees.
    pub longitude_deg: f64,
    /// Altitude, m (NaN if unknown).
    pub altitude_m: f64,
    /// Accuracy, m (NaN if unknown).
    pub accuracy_m: f64,
    /// Speed, m/s (NaN if unknown).
    pub speed_mps: f64,
    /// Bearing, degrees (NaN if unknown).
    pub bearing_deg: f64,
}

/// A point cloud: `count` xyz triples and `count` rgb triples.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowPointCloud {
    /// x, y, z per point.
    pub points: *const f32,
    /// r, g, b per point.
    pub colors: *const u8,
    /// Points.
    pub count: u64,
}

/// Bytes with a schema name.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowBytes {
    /// Schema name (NUL-terminated).
    pub schema: *const c_char,
    /// First byte.
    pub data: *const u8,
    /// Length.
    pub len: u64,
}

/// A message of a declared type: bytes in the type's message encoding.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowTyped {
    /// The type's name (NUL-terminated).
    pub type_name: *const c_char,
    /// First byte.
    pub data: *const u8,
    /// Length.
    pub len: u64,
}

/// The payload; `FlowMessage::payload_type` says which field is valid.
#[repr(C)]
#[derive(Clone, Copy)]
pub union FlowPayload {
    /// `STEREO`.
    pub stereo: FlowStereo,
    /// `IMAGE`.
    pub image: FlowImage,
    /// `DISPARITY`.
    pub disparity: FlowDisparity,
    /// `POSE`.
    pub pose: FlowPose,
    /// `ORIENTATION`.
    pub orientation: FlowOrientation,
    /// `ACCELERATION`: x, y, z in m/s².
    pub acceleration: [f64; 3],
    /// `GPS`.
    pub gps: FlowGps,
    /// `POINTCLOUD`.
    pub pointcloud: FlowPointCloud,
    /// `BYTES`.
    pub bytes: FlowBytes,
    /// `SCALAR`.
    pub scalar: f64,
    /// `TYPED`.
    pub typed: FlowTyped,
}

/// A message.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FlowMessage {
    /// Timestamp and sequence.
    pub header: FlowHeader,
    /// A [`port_type`] (never `ANY`).
    pub payload_type: u32,
    /// Padding, zero.
    pub reserved: u32,
    /// The data.
    pub payload: FlowPayload,
}

/// A buffer the host allocated for a plugin to fill and emit without a copy.
#[repr(C)]
pub struct FlowBuffer {
    /// Writable bytes, `len` of them; null if allocation failed.
    pub data: *mut u8,
    /// Length.
    pub len: u64,
}

/// What a plugin sends through during a call; valid only during that call.
#[repr(C)]
pub struct FlowEmitter {
    /// Host context, passed back to the functions below.
    pub context: *mut c_void,
    /// Sends `message` on output `port` (see [`header_flags`] for its stamp).
    /// Returns a [`status`].
    pub emit: unsafe extern "C" fn(context: *mut c_void, port: u32, message: *const FlowMessage) -> i32,
    /// Allocates `len` bytes that a message emitted in this call may point
    /// into; the host frees them when no message needs them any more.
    pub alloc: unsafe extern "C" fn(context: *mut c_void, len: u64) -> FlowBuffer,
}

/// Creates an operator's state from its parameters; null on error.
pub type CreateFn = unsafe extern "C" fn(params: *const FlowParam, count: u32, error: *mut FlowError) -> *mut c_void;
/// Handles one message from input `input`; returns a [`status`].
pub type ProcessFn = unsafe extern "C" fn(
    state: *mut c_void,
    input: u32,
    message: *const FlowMessage,
    emitter: *mut FlowEmitter,
    error: *mut FlowError,
) -> i32;
/// Called once when every input has ended; may emit. Returns a [`status`].
pub type FinishFn = unsafe extern "C" fn(state: *mut c_void, emitter: *mut FlowEmitter, error: *mut FlowError) -> i32;
/// Releases the state made by `create`.
pub type DestroyFn = unsafe extern "C" fn(state: *mut c_void);

/// One operator of a plugin.
#[repr(C)]
pub struct FlowOperatorDecl {
    /// The name graphs use in `op = "..."`.
    pub name: *const c_char,
    /// What it does.
    pub doc: *const c_char,
    /// A [`kind`].
    pub kind: u32,
    /// Number of inputs.
    pub input_count: u32,
    /// Inputs.
    pub inputs: *const FlowPortDecl,
    /// Number of outputs.
    pub output_count: u32,
    /// Number of parameters.
    pub param_count: u32,
    /// Outputs.
    pub outputs: *const FlowPortDecl,
    /// Parameters.
    pub params: *const FlowParamDecl,
    /// See [`CreateFn`]; never null (the host refuses a declaration where it is).
    pub create: Option<CreateFn>,
    /// See [`ProcessFn`]; never null.
    pub process: Option<ProcessFn>,
    /// See [`FinishFn`]; may be null.
    pub finish: Option<FinishFn>,
    /// See [`DestroyFn`]; never null.
    pub destroy: Option<DestroyFn>,
}

/// What `flow_plugin_declare` returns.
#[repr(C)]
pub struct FlowPluginDecl {
    /// The plugin's name, for messages.
    pub name: *const c_char,
    /// Number of operators.
    pub operator_count: u32,
    /// Number of message types.
    pub type_count: u32,
    /// The operators.
    pub operators: *const FlowOperatorDecl,
    /// The message types it declares (may be null when `type_count` is 0).
    pub types: *const FlowTypeDecl,
}

/// The signature of `flow_plugin_abi_version`.
pub type VersionFn = unsafe extern "C" fn() -> u32;
/// The signature of `flow_plugin_declare`.
pub type DeclareFn = unsafe extern "C" fn() -> *const FlowPluginDecl;

// Declarations are immutable statics whose pointers lead only to more
// immutable static data, shared by every thread that uses the plugin.
// SAFETY: never written after the library is loaded (see above).
unsafe impl Sync for FlowPluginDecl {}
// SAFETY: as above.
unsafe impl Sync for FlowOperatorDecl {}
// SAFETY: as above.
unsafe impl Sync for FlowPortDecl {}
// SAFETY: as above.
unsafe impl Sync for FlowParamDecl {}
// SAFETY: as above.
unsafe impl Sync for FlowTypeDecl {}

#[cfg(test)]
mod tests {
    use super::*;

    /// The numbers are the ABI: a plugin built against any v2 header must
    /// keep meaning what it meant. Changing one is a new ABI version.
    #[test]
    fn codes_are_frozen() {
        use port_type::*;
        let ports = [STEREO, IMAGE, DISPARITY, POSE, ORIENTATION, ACCELERATION, GPS, POINTCLOUD, VERDICT, BYTES];
        assert_eq!(ports, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!([SCALAR, ANY, TYPED], [10, 11, 12]);
        use pixel_format::*;
        assert_eq!([GRAY8, GRAY16, RGB8, BGR8], [0, 1, 2, 3]);
        assert_eq!([RGBA8, BGRA8, YUYV, UYVY], [4, 5, 6, 7]);
        assert_eq!([BAYER_RGGB8, BAYER_BGGR8, BAYER_GBRG8, BAYER_GRBG8], [8, 9, 10, 11]);
        assert_eq!([kind::TRANSFORM, kind::SINK], [1, 2]);
        use param_type::*;
        assert_eq!([BOOL, INTEGER, NUMBER, STRING], [0, 1, 2, 3]);
        assert_eq!([clock::HOST, clock::UNIX, clock::DATASET, clock::DEVICE], [0, 1, 2, 16]);
        assert_eq!([status::OK, status::ERROR, header_flags::EXPLICIT_STAMP as i32], [0, 1, 1]);
        assert_eq!(ABI_VERSION, 2);
    }
}
