//! Messages across the plugin boundary: borrowed views of ours for the
//! plugin, and the plugin's emitted messages turned back into payloads
//! without copying pixel data that lives in buffers we own.

use std::ffi::{CString, c_char};
use std::sync::Arc;

use bytes::Bytes;
use flow_plugin_abi as abi;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::message::{Clock, Message};
use crate::payload::{
    Acceleration, Blob, Disparity, FrameVerdict, GpsFix, Image, Orientation, Payload, PixelFormat, PointCloud,
    PortType, Pose, StereoPair,
};

pub(super) fn clock_code(clock: Clock) -> u32 {
    match clock {
        Clock::Host => abi::clock::HOST,
        Clock::Unix => abi::clock::UNIX,
        Clock::Dataset => abi::clock::DATASET,
        Clock::Device(n) => abi::clock::DEVICE + u32::from(n),
    }
}

pub(super) fn clock_from_code(code: u32) -> Result<Clock, String> {
    match code {
        abi::clock::HOST => Ok(Clock::Host),
        abi::clock::UNIX => Ok(Clock::Unix),
        abi::clock::DATASET => Ok(Clock::Dataset),
        n if (abi::clock::DEVICE..abi::clock::DEVICE + u32::from(u16::MAX)).contains(&n) => {
            Ok(Clock::Device((n - abi::clock::DEVICE) as u16))
        }
        other => Err(format!("unknown clock {other}")),
    }
}

fn format_code(format: PixelFormat) -> u32 {
    match format {
        PixelFormat::Gray8 => abi::pixel_format::GRAY8,
        PixelFormat::Gray16 => abi::pixel_format::GRAY16,
        PixelFormat::Rgb8 => abi::pixel_format::RGB8,
        PixelFormat::Bgr8 => abi::pixel_format::BGR8,
    }
}

fn format_from_code(code: u32) -> Result<PixelFormat, String> {
    match code {
        abi::pixel_format::GRAY8 => Ok(PixelFormat::Gray8),
        abi::pixel_format::GRAY16 => Ok(PixelFormat::Gray16),
        abi::pixel_format::RGB8 => Ok(PixelFormat::Rgb8),
        abi::pixel_format::BGR8 => Ok(PixelFormat::Bgr8),
        other => Err(format!("unknown pixel format {other}")),
    }
}

fn image_view(image: &Image) -> abi::FlowImage {
    abi::FlowImage {
        width: image.width(),
        height: image.height(),
        stride: image.stride() as u64,
        format: format_code(image.format()),
        reserved: 0,
        data: image.data().as_ptr(),
        len: image.data().len() as u64,
    }
}

const NO_IMAGE: abi::FlowImage =
    abi::FlowImage { width: 0, height: 0, stride: 0, format: 0, reserved: 0, data: std::ptr::null(), len: 0 };

fn quaternion(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

fn unit_quaternion(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn nan_if_none(value: Option<f64>) -> f64 {
    value.unwrap_or(f64::NAN)
}

fn none_if_nan(value: f64) -> Option<f64> {
    (!value.is_nan()).then_some(value)
}

/// A borrowed view of `msg`; strings it points to are kept in `strings`.
pub(super) fn to_abi(msg: &Message, strings: &mut Vec<CString>) -> abi::FlowMessage {
    let mut keep = |s: &str| -> *const c_char {
        let c = CString::new(s.replace('\0', "")).expect("NULs removed");
        let ptr = c.as_ptr();
        strings.push(c);
        ptr
    };
    let payload = match &msg.payload {
        Payload::Stereo(p) => abi::FlowPayload {
            stereo: abi::FlowStereo {
                left: image_view(&p.left),
                right: image_view(&p.right),
                has_skew: p.skew_ns.is_some() as u32,
                reserved: 0,
                skew_ns: p.skew_ns.unwrap_or(0),
            },
        },
        Payload::Image(image) => abi::FlowPayload { image: image_view(image) },
        Payload::Disparity(d) => abi::FlowPayload {
            disparity: abi::FlowDisparity {
                map: image_view(&d.map),
                density: d.density,
                has_left: d.left.is_some() as u32,
                left: d.left.as_ref().map_or(NO_IMAGE, image_view),
            },
        },
        Payload::Pose(p) => abi::FlowPayload {
            pose: abi::FlowPose {
                translation: p.transform.translation.vector.into(),
                rotation: quaternion(&p.transform.rotation),
                frame: keep(&p.frame),
            },
        },
        Payload::Orientation(o) => abi::FlowPayload {
            orientation: abi::FlowOrientation {
                rotation: quaternion(&o.rotation),
                has_accuracy: o.accuracy_rad.is_some() as u32,
                reserved: 0,
                accuracy_rad: o.accuracy_rad.unwrap_or(0.0),
            },
        },
        Payload::Acceleration(a) => abi::FlowPayload { acceleration: a.linear.into() },
        Payload::Gps(g) => abi::FlowPayload {
            gps: abi::FlowGps {
                latitude_deg: g.latitude_deg,
                longitude_deg: g.longitude_deg,
                altitude_m: nan_if_none(g.altitude_m),
                accuracy_m: nan_if_none(g.accuracy_m),
                speed_mps: nan_if_none(g.speed_mps),
                bearing_deg: nan_if_none(g.bearing_deg),
            },
        },
        Payload::PointCloud(c) => abi::FlowPayload {
            pointcloud: abi::FlowPointCloud {
                // Point3<f32> is three packed f32, [u8; 3] three packed bytes.
                points: c.points.as_ptr().cast(),
                colors: c.colors.as_ptr().cast(),
                count: c.points.len().min(c.colors.len()) as u64,
            },
        },
        Payload::Verdict(v) => abi::FlowPayload {
            verdict: abi::FlowVerdict { frame_seq: v.frame_seq, density: v.density, kept: v.kept as u32 },
        },
        Payload::Bytes(b) => abi::FlowPayload {
            bytes: abi::FlowBytes { schema: keep(&b.schema), data: b.data.as_ptr(), len: b.data.len() as u64 },
        },
        Payload::Scalar(v) => abi::FlowPayload { scalar: *v },
    };
    abi::FlowMessage {
        header: abi::FlowHeader {
            stamp_ns: msg.header.stamp.nanos,
            clock: clock_code(msg.header.stamp.clock),
            flags: abi::header_flags::EXPLICIT_STAMP,
            seq: msg.header.seq,
        },
        payload_type: msg.payload.port_type() as u32,
        reserved: 0,
        payload,
    }
}

/// Finds the buffer we own that holds `len` bytes at `ptr`, as a shared slice.
pub(super) trait Buffers {
    /// A zero-copy slice of an owned buffer covering `ptr..ptr + len`, if any.
    fn share(&mut self, ptr: *const u8, len: usize) -> Option<Bytes>;
}

/// A slice of `bytes` covering `ptr..ptr + len`, if it lies inside.
pub(super) fn slice_of(bytes: &Bytes, ptr: *const u8, len: usize) -> Option<Bytes> {
    let start = (ptr as usize).checked_sub(bytes.as_ptr() as usize)?;
    (start + len <= bytes.len()).then(|| bytes.slice(start..start + len))
}

fn image_from_abi(raw: &abi::FlowImage, buffers: &mut dyn Buffers) -> Result<Image, String> {
    let format = format_from_code(raw.format)?;
    let row = raw.width as usize * format.bytes_per_pixel();
    let needed = if raw.height == 0 { 0 } else { raw.stride as usize * (raw.height as usize - 1) + row };
    if raw.data.is_null() || (raw.len as usize) < needed {
        return Err(format!(
            "an emitted {}x{} image needs {needed} bytes, got {} at {:?}",
            raw.width, raw.height, raw.len, raw.data
        ));
    }
    let data = match buffers.share(raw.data, needed) {
        Some(shared) => shared,
        // SAFETY: the plugin promises `len` readable bytes at `data` for the call.
        None => Bytes::copy_from_slice(unsafe { std::slice::from_raw_parts(raw.data, needed) }),
    };
    Image::new(raw.width, raw.height, raw.stride as usize, format, data).map_err(|e| e.to_string())
}

/// # Safety
/// `ptr` must be a NUL-terminated string.
unsafe fn owned_text(ptr: *const c_char) -> Result<String, String> {
    if ptr.is_null() {
        return Ok(String::new());
    }
    // SAFETY: the caller promises a NUL-terminated string.
    let text = unsafe { std::ffi::CStr::from_ptr(ptr) };
    text.to_str().map(str::to_owned).map_err(|_| "a string is not UTF-8".to_string())
}

/// Turns an emitted message into a payload.
///
/// # Safety
/// The union field named by `raw.payload_type` must be the one written, and
/// its pointers valid for the call, as the ABI requires.
pub(super) unsafe fn payload_from_abi(raw: &abi::FlowMessage, buffers: &mut dyn Buffers) -> Result<Payload, String> {
    let ty = PortType::ALL.get(raw.payload_type as usize).copied().ok_or("unknown payload type")?;
    let p = &raw.payload;
    // SAFETY (each arm): the plugin wrote the field its payload_type names.
    Ok(match ty {
        PortType::Stereo => {
            let s = unsafe { &p.stereo };
            Payload::Stereo(Arc::new(StereoPair {
                left: image_from_abi(&s.left, buffers)?,
                right: image_from_abi(&s.right, buffers)?,
                skew_ns: (s.has_skew != 0).then_some(s.skew_ns),
                // ABI v1 pairs carry no geometry.
                geometry: None,
            }))
        }
        PortType::Image => Payload::Image(image_from_abi(unsafe { &p.image }, buffers)?),
        PortType::Disparity => {
            let d = unsafe { &p.disparity };
            let left = if d.has_left != 0 { Some(image_from_abi(&d.left, buffers)?) } else { None };
            Payload::Disparity(Arc::new(Disparity { map: image_from_abi(&d.map, buffers)?, density: d.density, left }))
        }
        PortType::Pose => {
            let pose = unsafe { &p.pose };
            let [x, y, z] = pose.translation;
            let transform = Isometry3::from_parts(Translation3::new(x, y, z), unit_quaternion(pose.rotation));
            Payload::Pose(Arc::new(Pose { transform, frame: unsafe { owned_text(pose.frame) }?.into() }))
        }
        PortType::Orientation => {
            let o = unsafe { &p.orientation };
            Payload::Orientation(Orientation {
                rotation: unit_quaternion(o.rotation),
                accuracy_rad: (o.has_accuracy != 0).then_some(o.accuracy_rad),
            })
        }
        PortType::Acceleration => {
            Payload::Acceleration(Acceleration { linear: Vector3::from(unsafe { p.acceleration }) })
        }
        PortType::Gps => {
            let g = unsafe { &p.gps };
            Payload::Gps(Arc::new(GpsFix {
                latitude_deg: g.latitude_deg,
                longitude_deg: g.longitude_deg,
                altitude_m: none_if_nan(g.altitude_m),
                accuracy_m: none_if_nan(g.accuracy_m),
                speed_mps: none_if_nan(g.speed_mps),
                bearing_deg: none_if_nan(g.bearing_deg),
            }))
        }
        PortType::PointCloud => {
            let c = unsafe { &p.pointcloud };
            let count = c.count as usize;
            if count > 0 && (c.points.is_null() || c.colors.is_null()) {
                return Err("an emitted point cloud has null arrays".into());
            }
            let (points, colors) = if count == 0 {
                (Vec::new(), Vec::new())
            } else {
                // SAFETY: the plugin promises `count` points and colours.
                let xyz = unsafe { std::slice::from_raw_parts(c.points, count * 3) };
                let rgb = unsafe { std::slice::from_raw_parts(c.colors, count * 3) };
                (
                    xyz.chunks_exact(3).map(|v| Point3::new(v[0], v[1], v[2])).collect(),
                    rgb.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
                )
            };
            Payload::PointCloud(Arc::new(PointCloud { points, colors }))
        }
        PortType::Verdict => {
            let v = unsafe { &p.verdict };
            // ABI v1 verdicts carry no skew.
            Payload::Verdict(FrameVerdict {
                frame_seq: v.frame_seq,
                density: v.density,
                kept: v.kept != 0,
                skew_ns: None,
            })
        }
        PortType::Bytes => {
            let b = unsafe { &p.bytes };
            let len = b.len as usize;
            let data = if len == 0 {
                Bytes::new()
            } else if b.data.is_null() {
                return Err("emitted bytes are a null pointer".into());
            } else {
                match buffers.share(b.data, len) {
                    Some(shared) => shared,
                    // SAFETY: the plugin promises `len` readable bytes.
                    None => Bytes::copy_from_slice(unsafe { std::slice::from_raw_parts(b.data, len) }),
                }
            };
            Payload::Bytes(Blob { schema: unsafe { owned_text(b.schema) }?.into(), data })
        }
        PortType::Scalar => Payload::Scalar(unsafe { p.scalar }),
        PortType::Any => return Err("a message cannot have type `any`".into()),
    })
}

/// Every pixel or byte buffer of a payload, for finding forwarded data.
pub(super) fn buffers_of(payload: &Payload) -> Vec<&Bytes> {
    match payload {
        Payload::Stereo(p) => vec![p.left.data(), p.right.data()],
        Payload::Image(image) => vec![image.data()],
        Payload::Disparity(d) => std::iter::once(d.map.data()).chain(d.left.as_ref().map(Image::data)).collect(),
        Payload::Bytes(b) => vec![&b.data],
        _ => Vec::new(),
    }
}
