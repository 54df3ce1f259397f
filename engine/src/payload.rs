//! The data that travels on edges, and the port types that name it.
//!
//! Large payloads sit behind `Arc` (or `Bytes` for pixel data), so cloning a
//! [`Payload`] for a fan-out or a hop never copies the image itself.

use std::fmt;
use std::sync::Arc;

use bytes::Bytes;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::types::{MessageKind, MessageType, Typed};

/// The type of a port: what an edge carries. Edges only join equal types
/// (or an input declared [`PortType::Any`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PortType {
    /// A left/right image pair from a stereo rig.
    Stereo,
    /// A single image.
    Image,
    /// A disparity map with its density.
    Disparity,
    /// A 6-DoF pose.
    Pose,
    /// An orientation quaternion (e.g. a phone's rotation vector).
    Orientation,
    /// A 3-axis acceleration sample.
    Acceleration,
    /// A GPS fix.
    Gps,
    /// A coloured 3D point cloud.
    PointCloud,
    /// Opaque bytes with a schema name.
    Bytes,
    /// A single number.
    Scalar,
    /// Any type; only valid on inputs (and on outputs that follow an input).
    Any,
    /// A type declared outside the engine (see [`crate::types`]).
    Typed(MessageType),
}

impl Serialize for PortType {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl PortType {
    /// The engine's own port types (declared types come and go with operators and plugins).
    pub const ALL: [PortType; 11] = [
        PortType::Stereo,
        PortType::Image,
        PortType::Disparity,
        PortType::Pose,
        PortType::Orientation,
        PortType::Acceleration,
        PortType::Gps,
        PortType::PointCloud,
        PortType::Bytes,
        PortType::Scalar,
        PortType::Any,
    ];

    /// The lowercase name used in listings and graph files.
    pub fn name(self) -> &'static str {
        match self {
            PortType::Stereo => "stereo",
            PortType::Image => "image",
            PortType::Disparity => "disparity",
            PortType::Pose => "pose",
            PortType::Orientation => "orientation",
            PortType::Acceleration => "acceleration",
            PortType::Gps => "gps",
            PortType::PointCloud => "pointcloud",
            PortType::Bytes => "bytes",
            PortType::Scalar => "scalar",
            PortType::Any => "any",
            PortType::Typed(ty) => ty.name(),
        }
    }

    /// The port type of messages of `T`.
    pub fn of<T: MessageKind>() -> Self {
        PortType::Typed(MessageType::of::<T>())
    }

    /// Queue capacity of an edge of this type when the graph sets none:
    /// frames are large and stale quickly (8 is about a quarter second at
    /// 30 fps); samples are small and come at 100 Hz or more (256 is 2.5 s).
    pub fn default_capacity(self) -> usize {
        match self {
            PortType::Stereo
            | PortType::Image
            | PortType::Disparity
            | PortType::PointCloud
            | PortType::Bytes
            | PortType::Any => 8,
            PortType::Pose | PortType::Orientation | PortType::Acceleration | PortType::Gps | PortType::Scalar => 256,
            PortType::Typed(ty) => ty.decl().capacity,
        }
    }

    /// Whether an output of type `self` may feed an input of type `input`.
    pub fn feeds(self, input: PortType) -> bool {
        input == PortType::Any || self == input
    }
}

impl fmt::Display for PortType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How the bytes of an [`Image`] are laid out per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit gray.
    Gray8 = flow_plugin_abi::pixel_format::GRAY8,
    /// 16-bit gray, native endian (also OpenCV's fixed-point disparity).
    Gray16 = flow_plugin_abi::pixel_format::GRAY16,
    /// 8-bit RGB, interleaved.
    Rgb8 = flow_plugin_abi::pixel_format::RGB8,
    /// 8-bit BGR, interleaved (OpenCV's order).
    Bgr8 = flow_plugin_abi::pixel_format::BGR8,
    /// 8-bit RGB and alpha, interleaved.
    Rgba8 = flow_plugin_abi::pixel_format::RGBA8,
    /// 8-bit BGR and alpha, interleaved.
    Bgra8 = flow_plugin_abi::pixel_format::BGRA8,
    /// YUV 4:2:2 as Y0 U Y1 V (YUY2, what UVC cameras send; ROS's `yuv422_yuy2`).
    Yuyv = flow_plugin_abi::pixel_format::YUYV,
    /// YUV 4:2:2 as U Y0 V Y1 (ROS's `yuv422`).
    Uyvy = flow_plugin_abi::pixel_format::UYVY,
    /// 8-bit Bayer mosaic whose even rows start red, green.
    BayerRggb8 = flow_plugin_abi::pixel_format::BAYER_RGGB8,
    /// 8-bit Bayer mosaic whose even rows start blue, green.
    BayerBggr8 = flow_plugin_abi::pixel_format::BAYER_BGGR8,
    /// 8-bit Bayer mosaic whose even rows start green, blue.
    BayerGbrg8 = flow_plugin_abi::pixel_format::BAYER_GBRG8,
    /// 8-bit Bayer mosaic whose even rows start green, red.
    BayerGrbg8 = flow_plugin_abi::pixel_format::BAYER_GRBG8,
}

impl PixelFormat {
    /// Every format, in ABI code order.
    pub const ALL: [PixelFormat; 12] = [
        PixelFormat::Gray8,
        PixelFormat::Gray16,
        PixelFormat::Rgb8,
        PixelFormat::Bgr8,
        PixelFormat::Rgba8,
        PixelFormat::Bgra8,
        PixelFormat::Yuyv,
        PixelFormat::Uyvy,
        PixelFormat::BayerRggb8,
        PixelFormat::BayerBggr8,
        PixelFormat::BayerGbrg8,
        PixelFormat::BayerGrbg8,
    ];

    /// Bytes per pixel (YUV 4:2:2 shares its chroma between two pixels).
    pub fn bytes_per_pixel(self) -> usize {
        flow_plugin_abi::pixel_format::bytes_per_pixel(self.code()).expect("every format has an ABI code")
    }

    /// The format's code in the plugin ABI.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The format of an ABI code.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.code() == code)
    }

    /// The name ROS's `sensor_msgs/Image` and Foxglove's `RawImage` give it.
    pub fn ros_encoding(self) -> &'static str {
        match self {
            PixelFormat::Gray8 => "mono8",
            PixelFormat::Gray16 => "mono16",
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Bgr8 => "bgr8",
            PixelFormat::Rgba8 => "rgba8",
            PixelFormat::Bgra8 => "bgra8",
            PixelFormat::Yuyv => "yuv422_yuy2",
            PixelFormat::Uyvy => "yuv422",
            PixelFormat::BayerRggb8 => "bayer_rggb8",
            PixelFormat::BayerBggr8 => "bayer_bggr8",
            PixelFormat::BayerGbrg8 => "bayer_gbrg8",
            PixelFormat::BayerGrbg8 => "bayer_grbg8",
        }
    }

    /// The format a ROS or Foxglove encoding name stands for, with the
    /// aliases both accept (OpenCV's `8UC1`, `8UC3` as BGR, `8UC4` as BGRA,
    /// `16UC1`, and `yuyv` / `uyvy`).
    pub fn from_ros_encoding(name: &str) -> Option<Self> {
        let alias = match name {
            "8UC1" => PixelFormat::Gray8,
            "16UC1" => PixelFormat::Gray16,
            "8UC3" => PixelFormat::Bgr8,
            "8UC4" => PixelFormat::Bgra8,
            "yuyv" => PixelFormat::Yuyv,
            "uyvy" => PixelFormat::Uyvy,
            _ => return Self::ALL.into_iter().find(|f| f.ros_encoding() == name),
        };
        Some(alias)
    }

    /// Whether each pixel is its own colour, ready to show or save (not a
    /// mosaic, not chroma shared between pixels).
    pub fn is_plain(self) -> bool {
        matches!(
            self,
            PixelFormat::Gray8
                | PixelFormat::Gray16
                | PixelFormat::Rgb8
                | PixelFormat::Bgr8
                | PixelFormat::Rgba8
                | PixelFormat::Bgra8
        )
    }
}

/// Why an [`Image`] could not be made from a buffer.
#[derive(Debug, thiserror::Error)]
#[error("a {width}x{height} {format:?} image with stride {stride} needs {needed} bytes, got {got}")]
pub struct ImageSizeError {
    width: u32,
    height: u32,
    stride: usize,
    format: PixelFormat,
    needed: usize,
    got: usize,
}

/// An image whose pixels are shared, never copied, between the nodes that see it.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    width: u32,
    height: u32,
    stride: usize,
    format: PixelFormat,
    data: Bytes,
}

impl Image {
    /// Wraps `data` (rows of `stride` bytes) as an image, checking its size.
    pub fn new(
        width: u32,
        height: u32,
        stride: usize,
        format: PixelFormat,
        data: Bytes,
    ) -> Result<Self, ImageSizeError> {
        let row = width as usize * format.bytes_per_pixel();
        let needed = if height == 0 { 0 } else { stride * (height as usize - 1) + row };
        if stride < row || data.len() < needed {
            return Err(ImageSizeError { width, height, stride, format, needed, got: data.len() });
        }
        Ok(Self { width, height, stride, format, data })
    }

    /// Wraps a tightly packed buffer (stride = width × bytes per pixel).
    pub fn packed(
        width: u32,
        height: u32,
        format: PixelFormat,
        data: impl Into<Bytes>,
    ) -> Result<Self, ImageSizeError> {
        Self::new(width, height, width as usize * format.bytes_per_pixel(), format, data.into())
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Bytes from one row to the next.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The pixel layout.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// The shared pixel buffer.
    pub fn data(&self) -> &Bytes {
        &self.data
    }

    /// One row's pixels, without the stride padding.
    pub fn row(&self, y: u32) -> &[u8] {
        let start = y as usize * self.stride;
        &self.data[start..start + self.width as usize * self.format.bytes_per_pixel()]
    }

    /// The colour (red, green, blue) of pixel (`x`, `y`) of an 8-bit gray or
    /// colour image; `None` for other formats or outside the image.
    pub fn rgb_at(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let at = y as usize * self.stride + x as usize * self.format.bytes_per_pixel();
        let p = &self.data[at..at + self.format.bytes_per_pixel()];
        match self.format {
            PixelFormat::Gray8 => Some([p[0]; 3]),
            PixelFormat::Rgb8 | PixelFormat::Rgba8 => Some([p[0], p[1], p[2]]),
            PixelFormat::Bgr8 | PixelFormat::Bgra8 => Some([p[2], p[1], p[0]]),
            _ => None,
        }
    }
}

/// A stereo pair, with how far the right image's capture lagged the left one's.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoPair {
    /// The left image; the message timestamp is its capture time.
    pub left: Image,
    /// The right image.
    pub right: Image,
    /// Right capture time minus left capture time, in ns, where known (0 for hardware sync).
    pub skew_ns: Option<i64>,
    /// For rectified pairs: what depth from disparity needs.
    pub geometry: Option<StereoGeometry>,
}

/// The geometry of a rectified stereo pair (the dissertation's f, cu, cv, base).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoGeometry {
    /// Focal length, px.
    pub focal_px: f64,
    /// Principal point column, px.
    pub cu: f64,
    /// Principal point row, px.
    pub cv: f64,
    /// Baseline (the right camera's offset along x), m.
    pub baseline_m: f64,
}

/// A disparity map in OpenCV's 16-bit fixed point (4 fractional bits).
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    /// The map, [`PixelFormat::Gray16`] holding `i16` values.
    pub map: Image,
    /// Percentage (0-100) of matched pixels over the valid region.
    pub density: f32,
    /// The left rectified image the map belongs to, for colouring point clouds.
    pub left: Option<Image>,
}

/// A 6-DoF pose of `child` in `frame`.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// The transform from the child frame to `frame`.
    pub transform: Isometry3<f64>,
    /// The reference frame's name (e.g. `world`, `enu`).
    pub frame: Arc<str>,
}

/// An orientation sample, e.g. Android's rotation vector (x east, y north, z up).
#[derive(Debug, Clone, PartialEq)]
pub struct Orientation {
    /// Device-to-world rotation.
    pub rotation: UnitQuaternion<f64>,
    /// Estimated heading accuracy in radians, where the sensor reports it.
    pub accuracy_rad: Option<f64>,
}

/// A 3-axis acceleration sample in the device's axes, m/s².
#[derive(Debug, Clone, PartialEq)]
pub struct Acceleration {
    /// Acceleration in m/s².
    pub linear: Vector3<f64>,
}

/// A GPS fix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GpsFix {
    /// Latitude in degrees (WGS84).
    pub latitude_deg: f64,
    /// Longitude in degrees (WGS84).
    pub longitude_deg: f64,
    /// Altitude in metres above the ellipsoid, where known.
    pub altitude_m: Option<f64>,
    /// Reported horizontal accuracy (1 sigma), metres.
    pub accuracy_m: Option<f64>,
    /// Ground speed in m/s, where known.
    pub speed_mps: Option<f64>,
    /// Bearing in degrees from true north, where known.
    pub bearing_deg: Option<f64>,
}

/// A point cloud with one colour per point.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    /// Points in metres.
    pub points: Vec<Point3<f32>>,
    /// RGB colour per point (same length as `points`).
    pub colors: Vec<[u8; 3]>,
}

/// Opaque bytes tagged with the name of their schema.
#[derive(Debug, Clone, PartialEq)]
pub struct Blob {
    /// Schema name, e.g. `foxglove.CompressedImage`.
    pub schema: Arc<str>,
    /// The encoded bytes.
    pub data: Bytes,
}

/// What a message carries. Cloning is cheap: big variants are shared.
#[derive(Debug, Clone, PartialEq)]
pub enum Payload {
    /// See [`StereoPair`].
    Stereo(Arc<StereoPair>),
    /// See [`Image`].
    Image(Image),
    /// See [`Disparity`].
    Disparity(Arc<Disparity>),
    /// See [`Pose`].
    Pose(Arc<Pose>),
    /// See [`Orientation`].
    Orientation(Orientation),
    /// See [`Acceleration`].
    Acceleration(Acceleration),
    /// See [`GpsFix`].
    Gps(Arc<GpsFix>),
    /// See [`PointCloud`].
    PointCloud(Arc<PointCloud>),
    /// See [`Blob`].
    Bytes(Blob),
    /// A single number.
    Scalar(f64),
    /// A message of a declared type (see [`crate::types`]).
    Typed(Typed),
}

impl Payload {
    /// A message of a declared type.
    pub fn typed<T: MessageKind>(value: T) -> Self {
        Payload::Typed(Typed::new(value))
    }

    /// The port type this payload travels on.
    pub fn port_type(&self) -> PortType {
        match self {
            Payload::Stereo(_) => PortType::Stereo,
            Payload::Image(_) => PortType::Image,
            Payload::Disparity(_) => PortType::Disparity,
            Payload::Pose(_) => PortType::Pose,
            Payload::Orientation(_) => PortType::Orientation,
            Payload::Acceleration(_) => PortType::Acceleration,
            Payload::Gps(_) => PortType::Gps,
            Payload::PointCloud(_) => PortType::PointCloud,
            Payload::Bytes(_) => PortType::Bytes,
            Payload::Scalar(_) => PortType::Scalar,
            Payload::Typed(typed) => PortType::Typed(typed.message_type()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_rejects_short_buffers() {
        let err = Image::packed(4, 4, PixelFormat::Gray16, vec![0u8; 31]).unwrap_err();
        assert!(err.to_string().contains("needs 32 bytes, got 31"), "{err}");
        assert!(Image::packed(4, 4, PixelFormat::Gray16, vec![0u8; 32]).is_ok());
    }

    #[test]
    fn row_skips_stride_padding() {
        let data: Vec<u8> = (0..12).collect();
        let image = Image::new(2, 2, 6, PixelFormat::Gray8, Bytes::from(data)).unwrap();
        assert_eq!(image.row(1), &[6, 7]);
    }

    #[test]
    fn every_format_has_one_code_and_one_ros_name() {
        for format in PixelFormat::ALL {
            assert_eq!(PixelFormat::from_ros_encoding(format.ros_encoding()), Some(format));
            assert_eq!(PixelFormat::from_code(format.code()), Some(format));
            assert!((1..=4).contains(&format.bytes_per_pixel()));
        }
        assert_eq!(PixelFormat::from_ros_encoding("8UC3"), Some(PixelFormat::Bgr8));
        assert_eq!(PixelFormat::from_ros_encoding("yuyv"), Some(PixelFormat::Yuyv));
        assert_eq!(PixelFormat::from_ros_encoding("32FC1"), None);
    }

    #[test]
    fn colours_are_read_in_each_formats_channel_order() {
        let pixel = |format, bytes: &[u8]| Image::packed(1, 1, format, bytes.to_vec()).unwrap().rgb_at(0, 0);
        assert_eq!(pixel(PixelFormat::Gray8, &[9]), Some([9, 9, 9]));
        assert_eq!(pixel(PixelFormat::Rgb8, &[1, 2, 3]), Some([1, 2, 3]));
        assert_eq!(pixel(PixelFormat::Bgr8, &[1, 2, 3]), Some([3, 2, 1]));
        assert_eq!(pixel(PixelFormat::Rgba8, &[1, 2, 3, 4]), Some([1, 2, 3]));
        assert_eq!(pixel(PixelFormat::Bgra8, &[1, 2, 3, 4]), Some([3, 2, 1]));
        assert_eq!(pixel(PixelFormat::BayerRggb8, &[1]), None, "a mosaic is demosaiced first");
        assert_eq!(Image::packed(1, 1, PixelFormat::Gray8, vec![0]).unwrap().rgb_at(1, 0), None);
    }

    #[test]
    fn any_accepts_every_type() {
        for ty in PortType::ALL {
            assert!(ty.feeds(PortType::Any));
        }
        assert!(!PortType::Image.feeds(PortType::Stereo));
    }
}
