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
    Acceleration, Blob, Disparity, GpsFix, Image, Orientation, Payload, PixelFormat, PointCloud, PortType, Pose,
    StereoGeometry, StereoPair,
};
use crate::types::{MessageType, Typed};

/// The ABI code of a port type: written out, not derived from the enum's
/// order, so reordering [`PortType`] cannot change the ABI.
pub(super) fn port_code(ty: PortType) -> u32 {
    use abi::port_type as code;
    match ty {
        PortType::Stereo => code::STEREO,
        PortType::Image => code::IMAGE,
        PortType::Disparity => code::DISPARITY,
        PortType::Pose => code::POSE,
        PortType::Orientation => code::ORIENTATION,
        PortType::Acceleration => code::ACCELERATION,
        PortType::Gps => code::GPS,
        PortType::PointCloud => code::POINTCLOUD,
        PortType::Bytes => code::BYTES,
        PortType::Scalar => code::SCALAR,
        PortType::Any => code::ANY,
        PortType::Typed(_) => code::TYPED,
    }
}

/// The port type of an ABI code; `TYPED` needs the type's name, which must be declared.
pub(super) fn port_from_code(code: u32, type_name: Option<&str>) -> Result<PortType, String> {
    use abi::port_type as c;
    Ok(match code {
        c::STEREO => PortType::Stereo,
        c::IMAGE => PortType::Image,
        c::DISPARITY => PortType::Disparity,
        c::POSE => PortType::Pose,
        c::ORIENTATION => PortType::Orientation,
        c::ACCELERATION => PortType::Acceleration,
        c::GPS => PortType::Gps,
        c::POINTCLOUD => PortType::PointCloud,
        c::VERDICT => {
            return Err("port type 8 is ABI v1's verdict: ABI v2 carries verdicts as the TYPED `verdict`".into());
        }
        c::BYTES => PortType::Bytes,
        c::SCALAR => PortType::Scalar,
        c::ANY => PortType::Any,
        c::TYPED => {
            let name = type_name.filter(|n| !n.is_empty()).ok_or("a TYPED port or message has no type_name")?;
            PortType::Typed(MessageType::named(name).ok_or_else(|| {
                format!("type `{name}` is declared neither by flow nor by the plugin (list it in the plugin's types)")
            })?)
        }
        other => return Err(format!("unknown port type {other}")),
    })
}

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

fn format_from_code(code: u32) -> Result<PixelFormat, String> {
    PixelFormat::from_code(code).ok_or_else(|| format!("unknown pixel format {code}"))
}

fn image_view(image: &Image) -> abi::FlowImage {
    abi::FlowImage {
        width: image.width(),
        height: image.height(),
        stride: image.stride() as u64,
        format: PixelFormat::code(image.format()),
        reserved: 0,
        data: image.data().as_ptr(),
        len: image.data().len() as u64,
    }
}

const NO_GEOMETRY: abi::FlowStereoGeometry =
    abi::FlowStereoGeometry { focal_px: 0.0, cu: 0.0, cv: 0.0, baseline_m: 0.0 };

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

/// What a view of a message points to besides the message itself: its
/// strings, and the encoded bytes of a typed payload.
#[derive(Default)]
pub(super) struct Kept {
    strings: Vec<CString>,
    encoded: Vec<Bytes>,
}

/// A borrowed view of `msg`; what it points to is held in `kept`.
pub(super) fn to_abi(msg: &Message, kept: &mut Kept) -> Result<abi::FlowMessage, String> {
    let Kept { strings, encoded } = kept;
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
                has_geometry: p.geometry.is_some() as u32,
                skew_ns: p.skew_ns.unwrap_or(0),
                geometry: p.geometry.map_or(NO_GEOMETRY, |g| abi::FlowStereoGeometry {
                    focal_px: g.focal_px,
                    cu: g.cu,
                    cv: g.cv,
                    baseline_m: g.baseline_m,
                }),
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
        Payload::Bytes(b) => abi::FlowPayload {
            bytes: abi::FlowBytes { schema: keep(&b.schema), data: b.data.as_ptr(), len: b.data.len() as u64 },
        },
        Payload::Scalar(v) => abi::FlowPayload { scalar: *v },
        Payload::Typed(t) => {
            let data = t.encoded().map_err(|e| format!("cannot encode a {} message: {e}", t.message_type().name()))?;
            let typed = abi::FlowTyped {
                type_name: keep(t.message_type().name()),
                data: data.as_ptr(),
                len: data.len() as u64,
            };
            encoded.push(data);
            abi::FlowPayload { typed }
        }
    };
    Ok(abi::FlowMessage {
        header: abi::FlowHeader {
            stamp_ns: msg.header.stamp.nanos,
            clock: clock_code(msg.header.stamp.clock),
            flags: abi::header_flags::EXPLICIT_STAMP,
            seq: msg.header.seq,
        },
        payload_type: port_code(msg.payload.port_type()),
        reserved: 0,
        payload,
    })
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
    let p = &raw.payload;
    let type_name = if raw.payload_type == abi::port_type::TYPED {
        // SAFETY: a TYPED message has its `typed` field written.
        Some(unsafe { owned_text(p.typed.type_name) }?)
    } else {
        None
    };
    let ty = port_from_code(raw.payload_type, type_name.as_deref())?;
    // SAFETY: the plugin wrote the union field its payload_type names, and
    // the pointers in it (images, strings, arrays) are valid for the call:
    // the ABI's rules, which the caller promises.
    Ok(unsafe {
        match ty {
            PortType::Stereo => {
                let s = &p.stereo;
                Payload::Stereo(Arc::new(StereoPair {
                    left: image_from_abi(&s.left, buffers)?,
                    right: image_from_abi(&s.right, buffers)?,
                    skew_ns: (s.has_skew != 0).then_some(s.skew_ns),
                    geometry: (s.has_geometry != 0).then_some(StereoGeometry {
                        focal_px: s.geometry.focal_px,
                        cu: s.geometry.cu,
                        cv: s.geometry.cv,
                        baseline_m: s.geometry.baseline_m,
                    }),
                }))
            }
            PortType::Image => Payload::Image(image_from_abi(&p.image, buffers)?),
            PortType::Disparity => {
                let d = &p.disparity;
                let left = if d.has_left != 0 { Some(image_from_abi(&d.left, buffers)?) } else { None };
                Payload::Disparity(Arc::new(Disparity {
                    map: image_from_abi(&d.map, buffers)?,
                    density: d.density,
                    left,
                }))
            }
            PortType::Pose => {
                let pose = &p.pose;
                let [x, y, z] = pose.translation;
                let transform = Isometry3::from_parts(Translation3::new(x, y, z), unit_quaternion(pose.rotation));
                Payload::Pose(Arc::new(Pose { transform, frame: owned_text(pose.frame)?.into() }))
            }
            PortType::Orientation => {
                let o = &p.orientation;
                Payload::Orientation(Orientation {
                    rotation: unit_quaternion(o.rotation),
                    accuracy_rad: (o.has_accuracy != 0).then_some(o.accuracy_rad),
                })
            }
            PortType::Acceleration => Payload::Acceleration(Acceleration { linear: Vector3::from(p.acceleration) }),
            PortType::Gps => {
                let g = &p.gps;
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
                let c = &p.pointcloud;
                let count = c.count as usize;
                if count > 0 && (c.points.is_null() || c.colors.is_null()) {
                    return Err("an emitted point cloud has null arrays".into());
                }
                let (points, colors) = if count == 0 {
                    (Vec::new(), Vec::new())
                } else {
                    let xyz = std::slice::from_raw_parts(c.points, count * 3);
                    let rgb = std::slice::from_raw_parts(c.colors, count * 3);
                    (
                        xyz.chunks_exact(3).map(|v| Point3::new(v[0], v[1], v[2])).collect(),
                        rgb.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
                    )
                };
                Payload::PointCloud(Arc::new(PointCloud { points, colors }))
            }
            PortType::Bytes => {
                let b = &p.bytes;
                let data = emitted_bytes(b.data, b.len, buffers)?;
                Payload::Bytes(Blob { schema: owned_text(b.schema)?.into(), data })
            }
            PortType::Scalar => Payload::Scalar(p.scalar),
            PortType::Typed(ty) => {
                let t = &p.typed;
                let typed = Typed::from_encoded(ty, emitted_bytes(t.data, t.len, buffers)?);
                // A type flow knows must decode: a consumer would otherwise fail far from the cause.
                typed.validate().map_err(|e| format!("an emitted `{}` message: {e}", ty.name()))?;
                Payload::Typed(typed)
            }
            PortType::Any => return Err("a message cannot have type `any`".into()),
        }
    })
}

/// `len` emitted bytes at `data`: shared where they lie in a buffer we own, else copied.
///
/// # Safety
/// `data` must point to `len` readable bytes for the call.
unsafe fn emitted_bytes(data: *const u8, len: u64, buffers: &mut dyn Buffers) -> Result<Bytes, String> {
    // A corrupt length must not become a read across the plugin's memory.
    let len = usize::try_from(len)
        .ok()
        .filter(|&len| len <= super::MAX_ALLOC)
        .ok_or_else(|| format!("an emitted length of {len} bytes is beyond the 1 GiB limit"))?;
    if len == 0 {
        return Ok(Bytes::new());
    }
    if data.is_null() {
        return Err("emitted bytes are a null pointer".into());
    }
    Ok(match buffers.share(data, len) {
        Some(shared) => shared,
        // SAFETY: the caller promises `len` readable bytes.
        None => Bytes::copy_from_slice(unsafe { std::slice::from_raw_parts(data, len) }),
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
