//! Borrowed views of messages, in and out.

use std::ffi::{CStr, CString, c_char};
use std::marker::PhantomData;

use flow_plugin_abi as abi;

use crate::Error;

/// Pixel layout of an [`Image`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit gray.
    Gray8 = abi::pixel_format::GRAY8,
    /// 16-bit gray.
    Gray16 = abi::pixel_format::GRAY16,
    /// 8-bit RGB.
    Rgb8 = abi::pixel_format::RGB8,
    /// 8-bit BGR.
    Bgr8 = abi::pixel_format::BGR8,
    /// 8-bit RGB and alpha.
    Rgba8 = abi::pixel_format::RGBA8,
    /// 8-bit BGR and alpha.
    Bgra8 = abi::pixel_format::BGRA8,
    /// YUV 4:2:2, Y0 U Y1 V.
    Yuyv = abi::pixel_format::YUYV,
    /// YUV 4:2:2, U Y0 V Y1.
    Uyvy = abi::pixel_format::UYVY,
    /// 8-bit Bayer, even rows red, green.
    BayerRggb8 = abi::pixel_format::BAYER_RGGB8,
    /// 8-bit Bayer, even rows blue, green.
    BayerBggr8 = abi::pixel_format::BAYER_BGGR8,
    /// 8-bit Bayer, even rows green, blue.
    BayerGbrg8 = abi::pixel_format::BAYER_GBRG8,
    /// 8-bit Bayer, even rows green, red.
    BayerGrbg8 = abi::pixel_format::BAYER_GRBG8,
}

impl PixelFormat {
    /// Bytes per pixel (YUV 4:2:2 shares its chroma between two pixels).
    pub fn bytes_per_pixel(self) -> usize {
        abi::pixel_format::bytes_per_pixel(self as u32).expect("every format has an ABI code")
    }

    fn from_code(code: u32) -> Result<Self, Error> {
        use abi::pixel_format::*;
        Ok(match code {
            GRAY8 => PixelFormat::Gray8,
            GRAY16 => PixelFormat::Gray16,
            RGB8 => PixelFormat::Rgb8,
            BGR8 => PixelFormat::Bgr8,
            RGBA8 => PixelFormat::Rgba8,
            BGRA8 => PixelFormat::Bgra8,
            YUYV => PixelFormat::Yuyv,
            UYVY => PixelFormat::Uyvy,
            BAYER_RGGB8 => PixelFormat::BayerRggb8,
            BAYER_BGGR8 => PixelFormat::BayerBggr8,
            BAYER_GBRG8 => PixelFormat::BayerGbrg8,
            BAYER_GRBG8 => PixelFormat::BayerGrbg8,
            other => return Err(format!("unknown pixel format {other}").into()),
        })
    }
}

/// An image borrowed for the duration of a call.
#[derive(Clone, Copy)]
pub struct Image<'a> {
    raw: abi::FlowImage,
    format: PixelFormat,
    _pixels: PhantomData<&'a [u8]>,
}

impl std::fmt::Debug for Image<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Image({}x{} {:?})", self.raw.width, self.raw.height, self.format)
    }
}

impl<'a> Image<'a> {
    /// An image over `pixels` (e.g. a buffer from [`crate::Emitter::alloc`]).
    pub fn new(width: u32, height: u32, stride: usize, format: PixelFormat, pixels: &'a [u8]) -> Result<Self, Error> {
        let row = width as usize * format.bytes_per_pixel();
        let needed = if height == 0 { 0 } else { stride * (height as usize - 1) + row };
        if stride < row || pixels.len() < needed {
            return Err(format!(
                "a {width}x{height} image with stride {stride} needs {needed} bytes, got {}",
                pixels.len()
            )
            .into());
        }
        let raw = abi::FlowImage {
            width,
            height,
            stride: stride as u64,
            format: format as u32,
            reserved: 0,
            data: pixels.as_ptr(),
            len: pixels.len() as u64,
        };
        Ok(Self { raw, format, _pixels: PhantomData })
    }

    /// # Safety
    /// `raw` must describe `len` readable bytes that outlive `'a`.
    unsafe fn from_abi(raw: abi::FlowImage) -> Result<Self, Error> {
        Ok(Self { raw, format: PixelFormat::from_code(raw.format)?, _pixels: PhantomData })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.raw.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.raw.height
    }

    /// Bytes from one row to the next.
    pub fn stride(&self) -> usize {
        self.raw.stride as usize
    }

    /// Pixel layout.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// All bytes.
    pub fn data(&self) -> &'a [u8] {
        if self.raw.len == 0 {
            return &[];
        }
        // SAFETY: the host (or `new`) guarantees `len` bytes alive for 'a.
        unsafe { std::slice::from_raw_parts(self.raw.data, self.raw.len as usize) }
    }

    /// One row, without padding.
    pub fn row(&self, y: u32) -> &'a [u8] {
        let start = y as usize * self.stride();
        &self.data()[start..start + self.width() as usize * self.format.bytes_per_pixel()]
    }

    pub(crate) fn raw(&self) -> abi::FlowImage {
        self.raw
    }
}

/// What a message carries, borrowed.
#[derive(Debug, Clone, Copy)]
pub enum Payload<'a> {
    /// A stereo pair; `skew_ns` is right minus left capture time.
    Stereo {
        /// Left image.
        left: Image<'a>,
        /// Right image.
        right: Image<'a>,
        /// Skew, where known.
        skew_ns: Option<i64>,
        /// Rectified pairs: focal length, principal point and baseline.
        geometry: Option<abi::FlowStereoGeometry>,
    },
    /// An image.
    Image(Image<'a>),
    /// A disparity map (16-bit fixed point) and its density in percent.
    Disparity {
        /// The map.
        map: Image<'a>,
        /// Matched pixels, percent.
        density: f32,
        /// The left rectified image.
        left: Option<Image<'a>>,
    },
    /// A pose: translation (m) and quaternion (w, x, y, z) in `frame`.
    Pose {
        /// Translation.
        translation: [f64; 3],
        /// Rotation w, x, y, z.
        rotation: [f64; 4],
        /// Reference frame.
        frame: &'a str,
    },
    /// An orientation quaternion (w, x, y, z).
    Orientation {
        /// Rotation w, x, y, z.
        rotation: [f64; 4],
        /// Heading accuracy, rad.
        accuracy_rad: Option<f64>,
    },
    /// Acceleration in m/s².
    Acceleration([f64; 3]),
    /// A GPS fix (NaN for unknown optional fields).
    Gps(abi::FlowGps),
    /// Points (m) and their colours.
    PointCloud {
        /// x, y, z.
        points: &'a [[f32; 3]],
        /// r, g, b.
        colors: &'a [[u8; 3]],
    },
    /// Bytes with a schema name.
    Bytes {
        /// Schema.
        schema: &'a str,
        /// Data.
        data: &'a [u8],
    },
    /// A number.
    Scalar(f64),
    /// A message of a declared type: bytes in that type's encoding (JSON
    /// for flow's own types).
    Typed {
        /// The type's name.
        type_name: &'a str,
        /// Its encoded bytes.
        data: &'a [u8],
    },
}

/// A message, borrowed for the duration of a call.
#[derive(Debug, Clone, Copy)]
pub struct Message<'a> {
    /// Capture time, ns.
    pub stamp_ns: i64,
    /// Sequence number on its stream.
    pub seq: u64,
    /// The data.
    pub payload: Payload<'a>,
}

/// # Safety
/// `ptr` must be null or NUL-terminated and outlive `'a`.
unsafe fn text<'a>(ptr: *const c_char) -> &'a str {
    if ptr.is_null() {
        return "";
    }
    // SAFETY: the caller promises a NUL-terminated string outliving 'a.
    unsafe { CStr::from_ptr(ptr) }.to_str().unwrap_or("")
}

/// # Safety
/// `ptr` must point to `count` items outliving `'a` (anything if `count` is 0).
unsafe fn items<'a, T>(ptr: *const T, count: usize) -> &'a [T] {
    if count == 0 || ptr.is_null() {
        return &[];
    }
    // SAFETY: the caller promises `count` items outliving 'a.
    unsafe { std::slice::from_raw_parts(ptr, count) }
}

impl<'a> Message<'a> {
    /// Reads a message the host passed in.
    ///
    /// # Safety
    /// `raw` must be a valid message whose pointers outlive `'a`.
    pub(crate) unsafe fn from_abi(raw: &'a abi::FlowMessage) -> Result<Self, Error> {
        let p = &raw.payload;
        // SAFETY: the host sets the union field payload_type names, and its
        // pointers outlive 'a (the caller promises a valid message).
        let payload = unsafe {
            match raw.payload_type {
                abi::port_type::STEREO => Payload::Stereo {
                    left: Image::from_abi(p.stereo.left)?,
                    right: Image::from_abi(p.stereo.right)?,
                    skew_ns: (p.stereo.has_skew != 0).then_some(p.stereo.skew_ns),
                    geometry: (p.stereo.has_geometry != 0).then_some(p.stereo.geometry),
                },
                abi::port_type::IMAGE => Payload::Image(Image::from_abi(p.image)?),
                abi::port_type::DISPARITY => Payload::Disparity {
                    map: Image::from_abi(p.disparity.map)?,
                    density: p.disparity.density,
                    left: if p.disparity.has_left != 0 { Some(Image::from_abi(p.disparity.left)?) } else { None },
                },
                abi::port_type::POSE => Payload::Pose {
                    translation: p.pose.translation,
                    rotation: p.pose.rotation,
                    frame: text(p.pose.frame),
                },
                abi::port_type::ORIENTATION => Payload::Orientation {
                    rotation: p.orientation.rotation,
                    accuracy_rad: (p.orientation.has_accuracy != 0).then_some(p.orientation.accuracy_rad),
                },
                abi::port_type::ACCELERATION => Payload::Acceleration(p.acceleration),
                abi::port_type::GPS => Payload::Gps(p.gps),
                abi::port_type::POINTCLOUD => {
                    let n = p.pointcloud.count as usize;
                    Payload::PointCloud {
                        points: items(p.pointcloud.points.cast(), n),
                        colors: items(p.pointcloud.colors.cast(), n),
                    }
                }
                abi::port_type::BYTES => {
                    Payload::Bytes { schema: text(p.bytes.schema), data: items(p.bytes.data, p.bytes.len as usize) }
                }
                abi::port_type::SCALAR => Payload::Scalar(p.scalar),
                abi::port_type::TYPED => Payload::Typed {
                    type_name: text(p.typed.type_name),
                    data: items(p.typed.data, p.typed.len as usize),
                },
                other => return Err(format!("unknown payload type {other}").into()),
            }
        };
        Ok(Self { stamp_ns: raw.header.stamp_ns, seq: raw.header.seq, payload })
    }
}

const NO_IMAGE: abi::FlowImage =
    abi::FlowImage { width: 0, height: 0, stride: 0, format: 0, reserved: 0, data: std::ptr::null(), len: 0 };

impl Payload<'_> {
    /// The ABI form, stamped like the input; strings it points to go in `strings`.
    pub(crate) fn to_abi(self, strings: &mut Vec<CString>) -> abi::FlowMessage {
        let mut keep = |s: &str| {
            let c = CString::new(s.replace('\0', "")).expect("NULs removed");
            let ptr = c.as_ptr();
            strings.push(c);
            ptr
        };
        let (ty, payload) = match self {
            Payload::Stereo { left, right, skew_ns, geometry } => (
                abi::port_type::STEREO,
                abi::FlowPayload {
                    stereo: abi::FlowStereo {
                        left: left.raw(),
                        right: right.raw(),
                        has_skew: skew_ns.is_some() as u32,
                        has_geometry: geometry.is_some() as u32,
                        skew_ns: skew_ns.unwrap_or(0),
                        geometry: geometry.unwrap_or(abi::FlowStereoGeometry {
                            focal_px: 0.0,
                            cu: 0.0,
                            cv: 0.0,
                            baseline_m: 0.0,
                        }),
                    },
                },
            ),
            Payload::Image(image) => (abi::port_type::IMAGE, abi::FlowPayload { image: image.raw() }),
            Payload::Disparity { map, density, left } => (
                abi::port_type::DISPARITY,
                abi::FlowPayload {
                    disparity: abi::FlowDisparity {
                        map: map.raw(),
                        density,
                        has_left: left.is_some() as u32,
                        left: left.map_or(NO_IMAGE, |l| l.raw()),
                    },
                },
            ),
            Payload::Pose { translation, rotation, frame } => (
                abi::port_type::POSE,
                abi::FlowPayload { pose: abi::FlowPose { translation, rotation, frame: keep(frame) } },
            ),
            Payload::Orientation { rotation, accuracy_rad } => (
                abi::port_type::ORIENTATION,
                abi::FlowPayload {
                    orientation: abi::FlowOrientation {
                        rotation,
                        has_accuracy: accuracy_rad.is_some() as u32,
                        reserved: 0,
                        accuracy_rad: accuracy_rad.unwrap_or(0.0),
                    },
                },
            ),
            Payload::Acceleration(a) => (abi::port_type::ACCELERATION, abi::FlowPayload { acceleration: a }),
            Payload::Gps(g) => (abi::port_type::GPS, abi::FlowPayload { gps: g }),
            Payload::PointCloud { points, colors } => (
                abi::port_type::POINTCLOUD,
                abi::FlowPayload {
                    pointcloud: abi::FlowPointCloud {
                        points: points.as_ptr().cast(),
                        colors: colors.as_ptr().cast(),
                        count: points.len().min(colors.len()) as u64,
                    },
                },
            ),
            Payload::Bytes { schema, data } => (
                abi::port_type::BYTES,
                abi::FlowPayload {
                    bytes: abi::FlowBytes { schema: keep(schema), data: data.as_ptr(), len: data.len() as u64 },
                },
            ),
            Payload::Scalar(v) => (abi::port_type::SCALAR, abi::FlowPayload { scalar: v }),
            Payload::Typed { type_name, data } => (
                abi::port_type::TYPED,
                abi::FlowPayload {
                    typed: abi::FlowTyped { type_name: keep(type_name), data: data.as_ptr(), len: data.len() as u64 },
                },
            ),
        };
        abi::FlowMessage {
            header: abi::FlowHeader { stamp_ns: 0, clock: 0, flags: 0, seq: 0 },
            payload_type: ty,
            reserved: 0,
            payload,
        }
    }
}
